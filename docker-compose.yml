# The whole loop on one machine (docs/deploy.md): a Zenoh router, a one-shot trainer that collects
# reacher data and exports a model into the shared `models` volume, the reward service, scalable sim
# workers and the SAC learner, all connected through the router by name (tcp/router:7447).
#
#   docker compose build
#   docker compose up -d serve                           # router + trainer (first run: minutes) + service
#   DPN_SIM_WORKERS=8 docker compose up --scale sim-worker=8 rl
#
# Variables (shell or .env): DPN_EPISODES, DPN_IMAGE_SIZE, DPN_PRESET, DPN_TRAIN_STEPS, DPN_RETRAIN,
# DPN_TASK, DPN_RL_STEPS, DPN_SIM_WORKERS, DPN_ADMIN_TOKEN, DPN_HTTP_BIND, DPN_ROUTER_BIND, and for
# other layouts DPN_IMAGE, DPN_HTTP_HOST, DPN_HTTP_PORT, DPN_ZENOH_ROUTER (deploy/compose.loopback.yml
# sets them). tests/deploy/test_compose.py checks this file against the real commands;
# tests/compose/ runs it (`make test-compose`).

x-dpn: &dpn
  image: ${DPN_IMAGE:-dpn-reward:latest}
  build:
    context: .
    args:
      # CUDA: see deploy/compose.gpu.yml. No registry: deploy/build.sh --offline (docs/deploy.md).
      BASE_IMAGE: python:3.11-slim-bookworm
  init: true # tini as PID 1: SIGTERM reaches dpn, and zombies are reaped

services:
  router:
    image: eclipse/zenoh:1.10.2 # the same Zenoh release as the eclipse-zenoh wheel
    command: ["--config", "/etc/zenoh/router.json5"]
    volumes:
      - ./deploy/zenoh-router.json5:/etc/zenoh/router.json5:ro
    ports:
      # Loopback unless set: other machines' routers and clients connect here (docs/deploy.md).
      - "${DPN_ROUTER_BIND:-127.0.0.1}:7447:7447"
    restart: unless-stopped

  trainer:
    <<: *dpn
    # One shot: collect and train unless the repository already holds a reacher model.
    command:
      - sh
      - -ec
      - |
        if [ -d /models/reacher ] && [ -n "$$(ls /models/reacher)" ] && [ "${DPN_RETRAIN:-0}" = 0 ]; then
          echo "models/reacher already holds a version; skipping training (DPN_RETRAIN=1 adds one)"
          exit 0
        fi
        if [ ! -f /data/reacher/dataset.json ]; then
          dpn collect --env reacher --episodes ${DPN_EPISODES:-3000} --size ${DPN_IMAGE_SIZE:-64} --workers 2 --out /data/reacher --overwrite
        fi
        exec dpn train --data /data/reacher --method dpn --preset ${DPN_PRESET:-cpu} --steps ${DPN_TRAIN_STEPS:-10000} --threads 2 --device auto --repo /models --name reacher --out /runs/train-reacher
    volumes:
      - data:/data
      - models:/models
      - runs:/runs
    restart: "no"

  serve:
    <<: *dpn
    command:
      - dpn
      - serve
      - --repo
      - /models
      - --model
      - reacher
      - --host
      - ${DPN_HTTP_HOST:-0.0.0.0}
      - --port
      - "${DPN_HTTP_PORT:-8000}"
      - --goals-db
      - /state/goals.sqlite
      - --poll-interval-s
      - "5"
      - --zenoh-mode
      - peer
      - --zenoh-connect
      - ${DPN_ZENOH_ROUTER:-tcp/router:7447}
      - --no-zenoh-scouting
      - --torch-threads
      - "2"
    environment:
      # Read from the environment only (never argv); unset: admin calls (activate) are refused.
      DPN_ADMIN_TOKEN: ${DPN_ADMIN_TOKEN:-}
      # The HTTP port is published on loopback only, and the sim workers write their goals without the
      # token: goal writes stay open unless asked (the service would close them on its 0.0.0.0 bind).
      DPN_ADMIN_GOAL_WRITES: ${DPN_ADMIN_GOAL_WRITES:-false}
      # The ONNX exports of the served versions (dpn serve --runtime auto), kept across restarts.
      DPN_ONNX_CACHE: /state/onnx
    volumes:
      - models:/models:ro
      - state:/state
    ports:
      - "${DPN_HTTP_BIND:-127.0.0.1}:${DPN_HTTP_PORT:-8000}:${DPN_HTTP_PORT:-8000}"
    healthcheck:
      # /readyz is 200 once a version is loaded, verified and warmed up (503 before).
      test:
        - CMD
        - python
        - -c
        - "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:${DPN_HTTP_PORT:-8000}/readyz', timeout=3).status != 200)"
      interval: 5s
      timeout: 5s
      retries: 12
      start_period: 60s
    depends_on:
      router:
        condition: service_started
      trainer:
        condition: service_completed_successfully
    restart: unless-stopped

  sim-worker:
    <<: *dpn
    # Scalable: each replica serves under its own key, dpn/sim/<container hostname>, and `rl` finds
    # them by their liveliness tokens.
    command:
      - sh
      - -ec
      - exec dpn sim-worker --env reacher --task ${DPN_TASK:-0} --n-envs 4 --reward zenoh --model reacher --key "dpn/sim/$$(hostname)" --zenoh-connect ${DPN_ZENOH_ROUTER:-tcp/router:7447} --no-zenoh-scouting
    depends_on:
      router:
        condition: service_started
      serve:
        condition: service_healthy
    restart: on-failure # `rl` closes its workers when it ends: a clean exit stays down

  rl:
    <<: *dpn
    command:
      - sh
      - -ec
      - |
        keys=$$(python deploy/find_workers.py --connect ${DPN_ZENOH_ROUTER:-tcp/router:7447} --prefix dpn/sim --expect ${DPN_SIM_WORKERS:-2} --wait-s 300)
        exec dpn rl --env reacher --task ${DPN_TASK:-0} --reward zenoh --model reacher --workers zenoh --worker-keys $$keys --zenoh-connect ${DPN_ZENOH_ROUTER:-tcp/router:7447} --steps ${DPN_RL_STEPS:-20000} --torch-threads 1 --out /runs/rl-reacher
    volumes:
      - runs:/runs
    depends_on:
      serve:
        condition: service_healthy
      sim-worker:
        condition: service_started
    restart: "no"

volumes:
  data: # the collected dataset (trainer)
  models: # the model repository: written by the trainer, read by the service
  runs: # training and SAC run folders (logs, TensorBoard, result.json)
  state: # the service's goal store (SQLite)
