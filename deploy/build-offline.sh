#!/usr/bin/env bash
# Builds the factory's image with nothing from a container registry: the base image comes
# from Debian's packages (debootstrap), the Python packages are the locked wheels that pip on
# this host fetches or builds into deploy/wheels. `make test-deploy` runs it; so can anyone
# whose machine reaches Debian's mirror and PyPI but no registry.
#   deploy/build-offline.sh [IMAGE]     (default gmd-factory:<version of pyproject.toml>)
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-.venv/bin/python}
BASE_IMAGE=${GMD_BASE_IMAGE:-gmd-base:bookworm}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
VERSION=$(sed -n 's/^version = "\(.*\)"/\1/p' pyproject.toml)
IMAGE=${1:-gmd-factory:$VERSION}

# Debian bookworm's minimal system with its Python 3.11 and venv, as an image. Built once
# per machine: later runs reuse it.
if ! docker image inspect "$BASE_IMAGE" >/dev/null 2>&1; then
    rootfs=$(mktemp -d /tmp/gmd-rootfs.XXXXXX)
    trap 'rm -rf "$rootfs"' EXIT
    debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
        bookworm "$rootfs" "$MIRROR" >"$rootfs.log" 2>&1 \
        || { tail -20 "$rootfs.log"; exit 1; }
    rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
    tar -C "$rootfs" -c . | docker import - "$BASE_IMAGE" >/dev/null
    rm -f "$rootfs.log"
fi

# The wheels of the runtime lock and of the build stage's tools; PyOpenGL 3.1.0 exists only
# as a source package, and pip builds its wheel here.
# (A machine whose pip config names index folders it lacks warns once a package: dropped.)
"$PYTHON" -m pip wheel --quiet --wheel-dir deploy/wheels \
    -r requirements-runtime.lock -r deploy/build-requirements.txt \
    2> >(grep -v "is ignored: it is neither a file nor a directory" >&2)

# --no-index: the image's pip may take nothing but deploy/wheels.
docker build --quiet --build-arg BASE="$BASE_IMAGE" --build-arg PIP_INDEX=--no-index \
    -f deploy/Dockerfile -t "$IMAGE" . >/dev/null
echo "$IMAGE"
