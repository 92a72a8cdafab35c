# docker-compose.yml on the host's network, every address a loopback one: for one host whose daemon
# runs without a bridge network (`dockerd --bridge=none`), and for tests/compose (`make test-compose`),
# which send traffic only to 127.0.0.1. No image is pulled: the router is `dpn zenoh-router` from our
# own image, built with deploy/build.sh (--offline where no registry answers).
#
#   export DPN_IMAGE=dpn-reward:latest DPN_HTTP_HOST=127.0.0.1 DPN_HTTP_PORT=8000 \
#          DPN_ROUTER_PORT=7447 DPN_ZENOH_ROUTER=tcp/127.0.0.1:7447
#   python deploy/loopback_config.py > /tmp/stack.yml
#   docker-compose -p dpn --project-directory . -f /tmp/stack.yml up -d serve
#
# Published ports mean nothing on the host's network (each process binds the host's ports itself)
# and Compose v1 refuses them there, but an override cannot remove the base file's `ports`:
# deploy/loopback_config.py renders the merged file without them. Containers share the host's name,
# so sim-worker replicas draw their keys at random instead of from their hostname. `serve-b` is a second replica on DPN_HTTP_PORT_B sharing the repository and
# the goal store: the stack's failover (docs/deploy.md, "Testing the stack").

services:
  router:
    image: ${DPN_IMAGE:-dpn-reward:latest}
    network_mode: host
    command: ["dpn", "zenoh-router", "--config", "/etc/zenoh/router.json5", "--listen", "tcp/127.0.0.1:${DPN_ROUTER_PORT:-7447}"]
    init: true

  trainer:
    network_mode: host

  serve:
    network_mode: host

  serve-b:
    # Written out: Compose cannot `extends` a service that has depends_on.
    image: ${DPN_IMAGE:-dpn-reward:latest}
    init: true
    network_mode: host
    command:
      - dpn
      - serve
      - --repo
      - /models
      - --model
      - reacher
      - --host
      - 127.0.0.1
      - --port
      - "${DPN_HTTP_PORT_B:-8001}"
      - --goals-db
      - /state/goals.sqlite
      - --poll-interval-s
      - "5"
      - --zenoh-mode
      - peer
      - --zenoh-connect
      - ${DPN_ZENOH_ROUTER:-tcp/127.0.0.1:7447}
      - --no-zenoh-scouting
      - --torch-threads
      - "1"
    environment:
      DPN_ADMIN_TOKEN: ${DPN_ADMIN_TOKEN:-}
      # The HTTP port is published on loopback only, and the sim workers write their goals without the
      # token: goal writes stay open unless asked, as on the first replica.
      DPN_ADMIN_GOAL_WRITES: ${DPN_ADMIN_GOAL_WRITES:-false}
    volumes:
      - models:/models:ro
      - state:/state
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:${DPN_HTTP_PORT_B:-8001}/readyz', timeout=3).status != 200)"
      interval: 5s
      timeout: 5s
      retries: 12
      start_period: 60s
    depends_on:
      router:
        condition: service_started
    restart: unless-stopped
    profiles: ["replicas"]

  sim-worker:
    network_mode: host
    command:
      - sh
      - -ec
      - exec dpn sim-worker --env reacher --task ${DPN_TASK:-0} --n-envs 4 --reward zenoh --model reacher --key "dpn/sim/$$(od -An -N4 -tx4 /dev/urandom | tr -d ' ')" --zenoh-connect ${DPN_ZENOH_ROUTER:-tcp/127.0.0.1:7447} --no-zenoh-scouting

  rl:
    network_mode: host
