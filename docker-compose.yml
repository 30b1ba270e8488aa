# GMD Factory on one machine or a small cluster: a Ray head, N Ray workers, the coordinator
# and the REST API, all on one shared volume (/data: corpora, datasets, job store, cache).
#   docker compose build
#   GMD_API__TOKEN=... RAY_AUTH_TOKEN=... docker compose up --scale ray-worker=4
# (tokens of 32 characters or more, e.g. `openssl rand -hex 32`; the API refuses shorter.)
# Only the API (8000, bearer token) is published to the network. Ray's ports (GCS 6379,
# client 10001, dashboard 8265) stay on the compose network `ray`, the dashboard also on this
# host's loopback; every Ray process requires RAY_AUTH_TOKEN (token authentication).
# then POST jobs to http://localhost:8000/v1/jobs. The one-shot runner of the first release:
#   CORPUS=/data/corpus docker compose --profile oneshot up gmd-run
# Every container runs as the image's user gmd (1000:1000), without capabilities or a way to
# gain privileges, on a read-only root filesystem, within the CPU and memory limits below.

x-gmd-image: &gmd-image
  image: gmd-factory:${GMD_VERSION:-0.1.0}
  build:
    context: .
    dockerfile: deploy/Dockerfile
  # gmd in the image (deploy/Dockerfile); the gmd-data volume copies the image's /data,
  # owned by it, when it is first created.
  user: "1000:1000"
  read_only: true
  # The only writable places besides /data and /dev/shm. tmpfs lives in memory and counts
  # against the container's memory limit. /tmp holds Ray's sessions, logs and sockets.
  tmpfs:
    - /tmp:size=1g
    - /home/gmd/.cache:size=256m
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  volumes:
    - gmd-data:/data
  # Ray keeps its object store in /dev/shm; Docker's 64 MB default is far too small.
  shm_size: 2gb
  environment: &ray-auth
    # Token authentication on every Ray process: without the token nobody can submit
    # work to the cluster, even from inside the compose network.
    RAY_AUTH_MODE: token
    RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN, the shared secret of the Ray cluster}

services:
  ray-head:
    <<: *gmd-image
    # num-cpus 0: the head schedules, the workers work.
    command: >
      ray start --head --port=6379 --num-cpus=0 --dashboard-host=0.0.0.0
      --disable-usage-stats --block
    restart: unless-stopped
    networks: [ray]
    ports:
      # The dashboard can run code on the cluster: this host only, and it asks for the token.
      - "127.0.0.1:8265:8265"
    # Healthy while it answers and has a worker: a head whose workers never came back after
    # a restart reports unhealthy instead of accepting work it cannot run.
    healthcheck:
      test: ["CMD", "python", "-m", "gmd.services.ray_health", "--min-workers=1"]
      interval: 10s
      timeout: 15s
      retries: 3
      start_period: 60s
    deploy:
      resources:
        limits: {cpus: "2", memory: 4g}
        reservations: {cpus: "0.5", memory: 1g}

  ray-worker:
    <<: *gmd-image
    # --num-cpus: tasks at once, and the CPU limit below. The object store takes 1.5 GiB of
    # the 2 GiB /dev/shm (Ray falls back to /tmp when it does not fit).
    command: >
      ray start --address=ray-head:6379 --num-cpus=2 --object-store-memory=1610612736
      --disable-usage-stats --block
    # A worker whose head restarted is refused by the new one and exits, as does one that
    # started before the head answered: restarted, it joins (or rejoins) the head.
    restart: unless-stopped
    networks: [ray]
    # Started, not healthy: the head is healthy only once a worker has joined it.
    depends_on:
      ray-head:
        condition: service_started
    deploy:
      resources:
        # Each of the num-cpus tasks may use LoadLimits().sandbox_memory_bytes (4 GiB) in its
        # mesh sandbox on top of its ~1 GiB worker process: 2 x (4 + 1) GiB, plus what
        # /dev/shm (2 GiB) and the tmpfs mounts (1.25 GiB) can hold. tests/test_deploy.py
        # checks the sum against num-cpus.
        limits: {cpus: "2", memory: 14g}
        reservations: {cpus: "2", memory: 10g}

  # The Ray driver that runs queued jobs from the store and commits their shards on /data.
  coordinator:
    <<: *gmd-image
    command: gmd coordinator
    environment:
      <<: *ray-auth
      # Ray Client: this container runs no raylet, and a driver on a GCS address (6379)
      # needs one on its own node; the client port serves drivers from anywhere.
      RAY_ADDRESS: ray://ray-head:10001
      GMD_DATA_ROOT: /data
      GMD_DATABASE_URL: ${GMD_DATABASE_URL:-sqlite:////data/jobs.db}
    # A coordinator that lost its cluster (the head restarted) exits with status 3, having
    # given up its job's lease; restarted, it resumes the job from its committed shards.
    restart: unless-stopped
    # The only service on both networks: it drives Ray and reads the job store.
    networks: [ray, api]
    # A healthy head has workers: the coordinator's first job finds somewhere to run.
    depends_on:
      ray-head:
        condition: service_healthy
    deploy:
      resources:
        limits: {cpus: "2", memory: 4g}
        reservations: {cpus: "1", memory: 2g}

  api:
    <<: *gmd-image
    command: gmd serve --host 0.0.0.0 --port 8000
    restart: unless-stopped
    # Not on Ray's network: the API never talks to Ray, and a request that reached past it
    # would find no Ray port to try.
    networks: [api]
    environment:
      # No Ray token here: the API never talks to Ray, only to the job store.
      GMD_DATA_ROOT: /data
      GMD_DATABASE_URL: ${GMD_DATABASE_URL:-sqlite:////data/jobs.db}
      GMD_API__TOKEN: ${GMD_API__TOKEN:?set GMD_API__TOKEN, the bearer token of the API}
    ports:
      - "8000:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"]
      interval: 10s
      timeout: 5s
      retries: 12
    depends_on:
      coordinator:
        condition: service_started
    deploy:
      resources:
        limits: {cpus: "2", memory: 4g}
        reservations: {cpus: "1", memory: 2g}

  # Runs one job against the cluster and exits; the driver commits shards on /data.
  gmd-run:
    profiles: [oneshot]
    <<: *gmd-image
    command: >
      gmd run ${CORPUS:-/data/corpus}
      --address ray://ray-head:10001 --out ${DATASET:-/data/datasets/job}
      --shard-size ${SHARD_SIZE:-8} --no-progress
    networks: [ray]
    depends_on:
      ray-worker:
        condition: service_started
    deploy:
      resources:
        limits: {cpus: "2", memory: 4g}
        reservations: {cpus: "1", memory: 2g}

# Ray's ports (GCS, client, raylets, workers) on one network, the API and the job store on
# the other; only the coordinator joins both.
networks:
  ray:
  api:

volumes:
  gmd-data:
