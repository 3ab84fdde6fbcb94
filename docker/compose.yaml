# classmap as containers: router, context-map, policy and N sim workers.
#
#   docker compose -f docker/compose.yaml up --build --scale sim-worker=8
#   docker compose -f docker/compose.yaml --profile gpu up --build --scale context-map=0 --scale sim-worker=8
#
# Configuration comes from environment variables (or a .env file next to this one);
# every one has a default. The healthchecks run a real health query over zenoh
# (`classmap query health`, `classmap status`): a service is healthy once it answers.
# Only the router publishes a host port; no service has a container name, so any of
# them scales. Written without anchors or merge keys (tests/test_docker.py parses it
# without PyYAML). See docs/docker.md.
name: classmap

services:
  router:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: ${CLASSMAP_IMAGE:-classmap:latest}
    restart: unless-stopped
    init: true
    stop_signal: SIGTERM
    stop_grace_period: 30s
    command: ["classmap", "router", "--listen", "tcp/0.0.0.0:7447", "--map", "${CLASSMAP_MAP:-default}"]
    ports:
      - "${CLASSMAP_ROUTER_PORT:-7447}:7447"
    healthcheck:
      test: ["CMD", "classmap", "query", "health", "--service", "router", "--connect", "tcp/127.0.0.1:7447", "--map", "${CLASSMAP_MAP:-default}", "--timeout", "5"]
      interval: 10s
      timeout: 10s
      retries: 5
      start_period: 30s

  context-map:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: ${CLASSMAP_IMAGE:-classmap:latest}
    restart: unless-stopped
    init: true
    stop_signal: SIGTERM
    stop_grace_period: 30s
    command: ["classmap", "map", "--connect", "tcp/router:7447", "--map", "${CLASSMAP_MAP:-default}", "--checkpoint", "/var/lib/classmap/checkpoints", "--checkpoint-every", "${CLASSMAP_CHECKPOINT_EVERY:-30}", "--max-points-per-action", "${CLASSMAP_MAX_POINTS_PER_ACTION:-2048}", "--refit-every", "${CLASSMAP_REFIT_EVERY:-2}", "--seed", "${CLASSMAP_SEED:-0}"]
    volumes:
      - checkpoints:/var/lib/classmap/checkpoints
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "classmap", "query", "health", "--service", "map", "--connect", "tcp/router:7447", "--map", "${CLASSMAP_MAP:-default}", "--timeout", "5"]
      interval: 10s
      timeout: 10s
      retries: 5
      start_period: 30s

  # The same map service with warp on an NVIDIA GPU (one map per map name, so run it with
  # `--profile gpu --scale context-map=0`). Needs the NVIDIA Container Toolkit on the host.
  context-map-gpu:
    profiles: ["gpu"]
    build:
      context: ..
      dockerfile: docker/Dockerfile.gpu
    image: ${CLASSMAP_GPU_IMAGE:-classmap-gpu:latest}
    restart: unless-stopped
    init: true
    stop_signal: SIGTERM
    stop_grace_period: 30s
    command: ["classmap", "map", "--connect", "tcp/router:7447", "--map", "${CLASSMAP_MAP:-default}", "--checkpoint", "/var/lib/classmap/checkpoints", "--checkpoint-every", "${CLASSMAP_CHECKPOINT_EVERY:-30}", "--max-points-per-action", "${CLASSMAP_MAX_POINTS_PER_ACTION:-2048}", "--refit-every", "${CLASSMAP_REFIT_EVERY:-2}", "--seed", "${CLASSMAP_SEED:-0}"]
    volumes:
      - checkpoints:/var/lib/classmap/checkpoints
    depends_on:
      router:
        condition: service_healthy
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: ["gpu"]
    healthcheck:
      test: ["CMD", "classmap", "query", "health", "--service", "map", "--connect", "tcp/router:7447", "--map", "${CLASSMAP_MAP:-default}", "--timeout", "5"]
      interval: 10s
      timeout: 10s
      retries: 5
      start_period: 30s

  policy:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: ${CLASSMAP_IMAGE:-classmap:latest}
    restart: unless-stopped
    init: true
    stop_signal: SIGTERM
    stop_grace_period: 30s
    command: ["classmap", "policy", "--connect", "tcp/router:7447", "--map", "${CLASSMAP_MAP:-default}", "--name", "policy", "--policy", "${CLASSMAP_POLICY:-class}", "--checkpoint", "/var/lib/classmap/checkpoints", "--checkpoint-every", "${CLASSMAP_CHECKPOINT_EVERY:-30}", "--seed", "${CLASSMAP_SEED:-0}"]
    volumes:
      - checkpoints:/var/lib/classmap/checkpoints
    depends_on:
      router:
        condition: service_healthy
      context-map:
        condition: service_healthy
        required: false
      context-map-gpu:
        condition: service_healthy
        required: false
    healthcheck:
      test: ["CMD", "classmap", "query", "health", "--service", "policy", "--connect", "tcp/router:7447", "--map", "${CLASSMAP_MAP:-default}", "--timeout", "5"]
      interval: 10s
      timeout: 10s
      retries: 5
      start_period: 30s

  # Scale with --scale sim-worker=N: each replica names itself after its container's
  # hostname (ids never collide) and its healthcheck looks for its own liveliness token.
  sim-worker:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: ${CLASSMAP_IMAGE:-classmap:latest}
    restart: unless-stopped
    init: true
    stop_signal: SIGTERM
    stop_grace_period: 30s
    command: ["sh", "-c", "exec classmap worker --connect tcp/router:7447 --map \"$$CLASSMAP_MAP\" --id \"sim-$$(hostname)\" --env \"$$CLASSMAP_ENV\" --envs \"$$CLASSMAP_ENVS\" --batch \"$$CLASSMAP_BATCH\" --mode \"$$CLASSMAP_MODE\""]
    environment:
      CLASSMAP_MAP: "${CLASSMAP_MAP:-default}"
      CLASSMAP_ENV: "${CLASSMAP_ENV:-classmap/ColorMaze-v0}"
      CLASSMAP_ENVS: "${CLASSMAP_ENVS:-4}"
      CLASSMAP_BATCH: "${CLASSMAP_BATCH:-256}"
      CLASSMAP_MODE: "${CLASSMAP_MODE:-explore}"
    depends_on:
      router:
        condition: service_healthy
      context-map:
        condition: service_healthy
        required: false
      context-map-gpu:
        condition: service_healthy
        required: false
      policy:
        condition: service_healthy
    healthcheck:
      test: ["CMD-SHELL", "classmap status --connect tcp/router:7447 --map \"$$CLASSMAP_MAP\" --json | grep -q \"\\\"sim-$$(hostname)\\\"\""]
      interval: 10s
      timeout: 10s
      retries: 5
      start_period: 30s

volumes:
  checkpoints: {}
