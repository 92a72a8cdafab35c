# syntax=docker/dockerfile:1
# The dpn-reward image: every `dpn` command (collect, train, serve, sim-worker, rl) in one image.
#
#   docker build -t dpn-reward .                                  # CPU torch (default)
#   docker build -t dpn-reward:cuda \
#     --build-arg BASE_IMAGE=nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04 \
#     --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 .
#
# Any base with python >= 3.11 (or an apt-based one where python3 can be installed) works.
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

# Which torch wheels: the CPU build by default (no multi-GB CUDA download); a CUDA index for GPU boxes.
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    PATH=/opt/venv/bin:$PATH

# EGL + Mesa for headless MuJoCo rendering (software llvmpipe when there is no GPU); python3 only
# where the base lacks it (CUDA bases).
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 \
    && if ! command -v python3 >/dev/null; then \
         apt-get install -y --no-install-recommends python3 python3-venv; \
       elif ! python3 -c "import ensurepip" 2>/dev/null; then \
         apt-get install -y --no-install-recommends python3-venv; \
       fi \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -m venv /opt/venv

RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}"

# Dependencies in their own layer, from pyproject.toml alone: a code change does not reinstall them.
WORKDIR /app
COPY pyproject.toml ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt

COPY . .
RUN pip install --no-deps . \
    && useradd --create-home --uid 1000 dpn \
    && mkdir -p /models /data /runs /state \
    && chown dpn:dpn /models /data /runs /state

# Named volumes mounted on these folders start with their ownership, so the non-root user can write
# them (no VOLUME line: it would leave anonymous volumes behind every `docker run`).
USER dpn
EXPOSE 8000
CMD ["dpn", "--help"]
