# One image for the Ray head, the Ray workers and the gmd driver, so every process runs the
# same Ray and the same pipeline code. Build from the repository root:
#   docker build -f deploy/Dockerfile -t gmd-factory:0.1.0 .
FROM python:3.11-slim-bookworm

# Mesa's EGL and llvmpipe for headless pyrender (a GPU node brings its NVIDIA EGL instead).
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libopengl0 libgbm1 curl \
    && rm -rf /var/lib/apt/lists/*

ENV PYOPENGL_PLATFORM=egl \
    GMD_CACHE_DIR=/data/cache \
    PIP_NO_CACHE_DIR=1

WORKDIR /opt/gmd
COPY requirements.lock ./
RUN pip install -r requirements.lock
COPY pyproject.toml README.md ./
COPY services services
COPY workers workers
COPY evaluator evaluator
COPY schema schema
RUN pip install --no-deps --no-build-isolation .

WORKDIR /data
