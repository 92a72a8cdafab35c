# The dpn-reward image: every `dpn` command (collect, train, serve, sim-worker, rl, zenoh-router).
#
#   docker build -t dpn-reward .                                  # CPU torch (default)
#   docker build -t dpn-reward:cuda \
#     --build-arg BASE_IMAGE=nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04 \
#     --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 .
#   deploy/build.sh --offline                                     # no registry (docs/deploy.md)
#
# Any base with python >= 3.11 (or an apt-based one where python3 can be installed) works. The
# Python environment is built in a first stage, so the wheelhouse of an offline build never reaches
# the image.
ARG BASE_IMAGE=python:3.11-slim-bookworm

FROM ${BASE_IMAGE} AS runtime
# EGL + Mesa for headless MuJoCo rendering (software llvmpipe when there is no GPU) and Python with
# venv: installed with apt only where the base lacks them (deploy/build.sh's base has them all).
ARG RUNTIME_PACKAGES="python3 python3-venv libegl1 libegl-mesa0 libgl1-mesa-dri libgles2"
ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    PATH=/opt/venv/bin:$PATH
RUN missing=""; \
    for p in $RUNTIME_PACKAGES; do \
      dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "ok installed" || missing="$missing $p"; \
    done; \
    if command -v python3 >/dev/null && python3 -c "import ensurepip, venv" 2>/dev/null; then \
      missing=$(echo "$missing" | tr ' ' '\n' | grep -v '^python3' | tr '\n' ' '); \
    fi; \
    if [ -n "$(echo $missing)" ]; then \
      apt-get update && apt-get install -y --no-install-recommends $missing && rm -rf /var/lib/apt/lists/*; \
    fi

FROM runtime AS venv
# Which torch wheels: the CPU build by default (no multi-GB CUDA download); a CUDA index for GPU boxes.
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
# 1: install from deploy/wheelhouse with --no-index (deploy/build.sh --offline fills it); 0: indexes.
ARG PIP_OFFLINE=0
COPY deploy/wheelhouse/ /wheelhouse/
COPY pyproject.toml /tmp/
# Dependencies from pyproject.toml alone, in their own layer: a code change does not reinstall them.
# The onnx extra too: `dpn serve --runtime auto` serves ONNX Runtime where it is faster (docs/service.md).
RUN python3 -m venv /opt/venv \
    && python -c "import tomllib; d = tomllib.load(open('/tmp/pyproject.toml', 'rb')); print('\n'.join(d['project']['dependencies'] + d['project']['optional-dependencies']['onnx'] + d['build-system']['requires']))" \
        > /tmp/requirements.txt \
    && if [ "$PIP_OFFLINE" = 1 ]; then \
         pip install --no-index --find-links /wheelhouse "torch==${TORCH_VERSION}" -r /tmp/requirements.txt; \
       else \
         pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}" \
         && pip install -r /tmp/requirements.txt; \
       fi

FROM runtime
COPY --from=venv /opt/venv /opt/venv
WORKDIR /app
# The packages and the scripts the stack runs, each on its own: `COPY . .` would bring the wheelhouse.
COPY pyproject.toml README.md ./
COPY dpn dpn
COPY metric metric
COPY sim sim
COPY trainer trainer
COPY service service
COPY clients clients
COPY deploy/*.py deploy/*.sh deploy/*.json5 deploy/
# --no-build-isolation: setuptools is in the venv already, so this step needs no index either.
RUN pip install --no-deps --no-build-isolation . \
    && useradd --create-home --uid 1000 dpn \
    && mkdir -p /models /data /runs /state \
    && chown dpn:dpn /models /data /runs /state

# Named volumes mounted on these folders start with their ownership, so the non-root user can write
# them (no VOLUME line: it would leave anonymous volumes behind every `docker run`).
USER dpn
EXPOSE 8000
CMD ["dpn", "--help"]
