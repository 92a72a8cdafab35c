# Every target creates .venv and installs what it needs first, so each works on a fresh machine.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: venv demo test test-compose lint type format bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	# The CPU wheel first: otherwise a dependency pulls a multi-GB CUDA build of torch.
	$(BIN)/pip install -q --disable-pip-version-check torch==2.13.0
	$(BIN)/pip install -q --disable-pip-version-check -e '.[dev,onnx,ray]'
	touch $(STAMP)

venv: $(STAMP)

demo: venv
	$(BIN)/dpn demo

# tests/ui drive a headless Chromium: deploy/browser.sh installs Debian's where it is missing (root and
# apt); where it cannot, those tests skip and name why.
test: venv
	-deploy/browser.sh
	$(BIN)/python -m pytest -q -m "not compose"

# The docker-compose stack in containers (tests/compose): starts a Docker daemon first where none
# answers, builds the image offline (deploy/build.sh --offline), about ten minutes.
test-compose: venv
	-deploy/dockerd.sh
	$(BIN)/python -m pytest -q -s -m compose tests/compose

lint: venv
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

type: venv
	$(BIN)/mypy

format: venv
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

bench: venv
	$(BIN)/python bench/sim_speed.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
