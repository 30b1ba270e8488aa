# Set-up is code: `make demo` and `make test` create or reuse .venv, install the pinned
# dependencies and the system libraries for headless EGL rendering, then run.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# Mesa's EGL and software OpenGL (llvmpipe): pyrender renders offscreen with these.
EGL_PACKAGES := libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libopengl0 libgbm1 libglu1-mesa
# Debian's Chromium: the browser tests of the dashboard and labelling page drive it.
TEST_PACKAGES := chromium
# Docker's engine, Compose and debootstrap: `make test-deploy` builds the image offline (a
# base from Debian's packages, the locked wheels) and runs the compose stack.
DEPLOY_PACKAGES := docker.io docker-compose debootstrap
DEMO_OUT ?= demo-dataset
# A 1 cm grid and 10 angles keep the demo to minutes on two cores; the paper's density is
# `gmd run --demo` (5 mm, 20 angles), about 8x the candidates. Unlike a job's default (24
# of each object's coarse positives labelled, README "Two commands"), the demo labels every
# coarse positive, so that its few objects show their positives.
DEMO_FLAGS ?= --grid-step 0.01 --angles 10 --fill-in-budget 0

.PHONY: demo test test-fast test-deploy docker-daemon lint format system-deps test-system-deps clean

demo: system-deps $(STAMP)
	$(BIN)/gmd run --demo $(DEMO_FLAGS) --out $(DEMO_OUT)

# Both cores (pytest-xdist); tests that share the session's small dataset run in one worker.
test: system-deps test-system-deps lint
	$(BIN)/pytest -n 2 --dist loadgroup --durations=15

# Everything but the slow families (the markers of pyproject.toml), on both cores.
test-fast: system-deps lint
	$(BIN)/pytest -m "not slow" -n 2 --dist loadgroup

# The compose stack for real (tests/test_compose_stack.py): the image built offline, the
# stack up with two workers, jobs over REST, a worker killed and the head restarted mid-job.
test-deploy: docker-daemon $(STAMP)
	deploy/build-offline.sh
	$(BIN)/pytest -m deploy --durations=10 tests/test_compose_stack.py

# Starts Docker's daemon when none answers (CI and a fresh machine have none running).
docker-daemon:
	$(call apt_install,$(DEPLOY_PACKAGES))
	@docker info >/dev/null 2>&1 || { \
		echo "starting dockerd (log: /tmp/gmd-dockerd.log)"; \
		nohup dockerd --storage-driver=overlay2 >/tmp/gmd-dockerd.log 2>&1 & \
		for i in $$(seq 60); do docker info >/dev/null 2>&1 && exit 0; sleep 1; done; \
		tail -20 /tmp/gmd-dockerd.log; exit 1; }

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

# apt-get only when a package is missing, so a provisioned machine needs no root.
define apt_install
	@missing=""; for pkg in $(1); do \
		dpkg-query -W -f='$${Status}' $$pkg 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$pkg"; \
	done; \
	if [ -n "$$missing" ]; then \
		echo "installing system packages:$$missing"; \
		SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
		$$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing; \
	fi
endef

system-deps:
	$(call apt_install,$(EGL_PACKAGES))

test-system-deps:
	$(call apt_install,$(TEST_PACKAGES))

# requirements.lock is the exact, tested set (pip freeze of a working .venv).
$(STAMP): requirements.lock pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip==25.3"
	$(BIN)/python -m pip install --quiet -r requirements.lock
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $@

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache .ruff_cache $(DEMO_OUT)
