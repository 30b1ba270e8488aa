# One image for the Ray head, the Ray workers and the gmd driver, so every process runs the
# same Ray and the same pipeline code. Build from the repository root:
#   docker build -f deploy/Dockerfile -t gmd-factory:0.1.0 .
# Offline (what `make test-deploy` does): a base image made by debootstrap from Debian's
# packages, and the locked wheels that pip on the host put in deploy/wheels:
#   docker build --build-arg BASE=gmd-base:bookworm --build-arg PIP_INDEX=--no-index ...
# BASE is any Debian bookworm with python3 3.11 and its venv module (python:3.11-slim, or
# debootstrap's minbase with python3 and python3-venv).
# It runs as the unprivileged user gmd (uid/gid 1000), never root: docker-compose.yml and the
# Kubernetes manifests (runAsUser 1000) name the same ids and mount a read-only root
# filesystem, with /data, /tmp and ~/.cache as the only writable places.
ARG BASE=python:3.11-slim-bookworm

# The build stage: the runtime lock into a virtual environment at /opt/gmd/venv, then the
# package. Only the environment leaves this stage, not the wheels or pip's build tools.
FROM ${BASE} AS build
# Empty: pip may ask PyPI for what deploy/wheels lacks. --no-index: deploy/wheels only.
ARG PIP_INDEX=""
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /opt/gmd
COPY deploy/wheels /tmp/wheels
COPY deploy/build-requirements.txt requirements-runtime.lock ./
RUN python3 -m venv /opt/gmd/venv \
    && /opt/gmd/venv/bin/pip install ${PIP_INDEX} --find-links /tmp/wheels -r build-requirements.txt \
    && /opt/gmd/venv/bin/pip install ${PIP_INDEX} --find-links /tmp/wheels -r requirements-runtime.lock
COPY pyproject.toml README.md ./
COPY services services
COPY workers workers
COPY evaluator evaluator
COPY schema schema
# The package's every folder (pyproject.toml's package-dir), or `pip install .` fails.
COPY benchmarks benchmarks
# A regular install, not editable: the environment carries the code, so the runtime stage
# needs nothing of this one but /opt/gmd/venv. setuptools leaves with it (a few MB).
RUN /opt/gmd/venv/bin/pip install --no-deps --no-build-isolation . \
    && find /opt/gmd/venv -name __pycache__ -prune -exec rm -rf {} +

FROM ${BASE}
# Mesa's EGL and llvmpipe for headless pyrender (a GPU node brings its NVIDIA EGL instead),
# and GLU, which pyglet loads when pyrender imports it (the Makefile's EGL_PACKAGES, the same).
# wget: KubeRay's default liveness and readiness probes on Ray pods run `wget ... | grep success`.
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libopengl0 libgbm1 libglu1-mesa curl wget \
    && rm -rf /var/lib/apt/lists/*

# The runtime user. Numeric ids on purpose: Kubernetes' runAsNonRoot can only verify a
# numeric USER, and uid 1000 is what the manifests and compose file run as.
RUN groupadd --gid 1000 gmd \
    && useradd --uid 1000 --gid 1000 --home-dir /home/gmd --create-home --shell /bin/bash gmd

# One data root for every container of the image (head, workers, coordinator, API): a
# corpus the API stored is where the coordinator looks for it.
ENV PATH=/opt/gmd/venv/bin:$PATH \
    PYOPENGL_PLATFORM=egl \
    GMD_DATA_ROOT=/data \
    GMD_CACHE_DIR=/data/cache \
    HOME=/home/gmd \
    PIP_NO_CACHE_DIR=1

# Root-owned: the code is read-only to the user that runs it.
COPY --from=build /opt/gmd/venv /opt/gmd/venv

# What the user must write, and nothing else:
# - /data, the shared volume (a fresh Docker volume copies this directory's owner);
# - ~/.cache (gmd's default cache ~/.cache/gmd, Mesa's shader cache);
# - /tmp with /tmp/ray, Ray's sessions, logs and sockets (sticky and world-writable, as usual).
# Where the root filesystem is read-only, compose and Kubernetes mount tmpfs or emptyDir
# volumes on ~/.cache, /tmp and /tmp/ray.
RUN mkdir -p /data /home/gmd/.cache/gmd /tmp/ray \
    && chown -R 1000:1000 /data /home/gmd /tmp/ray \
    && chmod 1777 /tmp

WORKDIR /data
USER 1000:1000
