# GPU override: the service (and the one-shot trainer) on an NVIDIA GPU, everything else unchanged.
#
#   docker compose -f docker-compose.yml -f deploy/compose.gpu.yml build
#   docker compose -f docker-compose.yml -f deploy/compose.gpu.yml up -d serve
#
# Needs the NVIDIA driver and the NVIDIA Container Toolkit on the host. The CUDA base and torch index
# must match each other and the host driver (PyTorch's install matrix lists the published pairs).

x-cuda: &cuda
  image: dpn-reward:cuda
  build:
    context: .
    args:
      BASE_IMAGE: nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04
      TORCH_INDEX_URL: https://download.pytorch.org/whl/cu128
  deploy:
    resources:
      reservations:
        devices:
          - driver: nvidia
            count: 1
            capabilities: [gpu]

services:
  trainer:
    <<: *cuda

  serve:
    <<: *cuda
    # docker-compose.yml's command with the device pinned (a box without a usable GPU never becomes
    # ready, rather than silently serving from CPU) and bigger batches for the GPU.
    command:
      - dpn
      - serve
      - --repo
      - /models
      - --model
      - reacher
      - --host
      - 0.0.0.0
      - --port
      - "8000"
      - --goals-db
      - /state/goals.sqlite
      - --poll-interval-s
      - "5"
      - --zenoh-mode
      - peer
      - --zenoh-connect
      - tcp/router:7447
      - --no-zenoh-scouting
      - --device
      - cuda
      - --max-batch
      - "1024"
      - --max-delay-ms
      - "1.0"
