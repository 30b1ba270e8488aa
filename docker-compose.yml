# GMD Factory on one machine or a small cluster: a Ray head, N Ray workers and a job
# runner, all on one shared volume (/data: corpora, datasets, preparation cache).
#   docker compose build
#   CORPUS=/data/corpus docker compose up --scale ray-worker=4
# The coordinator and the REST API join this file when they land (DESIGN.md, Services).

x-gmd-image: &gmd-image
  image: gmd-factory:${GMD_VERSION:-0.1.0}
  build:
    context: .
    dockerfile: deploy/Dockerfile
  volumes:
    - gmd-data:/data
  # Ray keeps its object store in /dev/shm; Docker's 64 MB default is far too small.
  shm_size: 2gb

services:
  ray-head:
    <<: *gmd-image
    # num-cpus 0: the head schedules, the workers work.
    command: >
      ray start --head --port=6379 --num-cpus=0 --dashboard-host=0.0.0.0
      --disable-usage-stats --block
    ports:
      - "8265:8265"
    healthcheck:
      test: ["CMD", "ray", "status", "--address=127.0.0.1:6379"]
      interval: 10s
      timeout: 10s
      retries: 12

  ray-worker:
    <<: *gmd-image
    command: ray start --address=ray-head:6379 --disable-usage-stats --block
    depends_on:
      ray-head:
        condition: service_healthy

  # Runs one job against the cluster and exits; the driver commits shards on /data.
  gmd-run:
    <<: *gmd-image
    command: >
      gmd run ${CORPUS:?set CORPUS to a corpus path under /data}
      --address ray-head:6379 --out ${DATASET:-/data/datasets/job}
      --shard-size ${SHARD_SIZE:-8} --no-progress
    depends_on:
      ray-worker:
        condition: service_started

volumes:
  gmd-data:
