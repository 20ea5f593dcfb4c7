# `make train` and `make test` set up what is missing by themselves (a .venv with a CPU torch), idempotently.
# `make train` installs lapp with its core dependencies only; `make test` adds the [dev] extras on top.
VENV ?= .venv
PY := $(VENV)/bin/python
CORE_STAMP := $(VENV)/.lapp-core
DEV_STAMP := $(VENV)/.lapp-dev
# The CPU build of torch is installed first so nothing pulls a multi-GB CUDA build. GPU users: README.md
# (Install) and docs/gpu.md.
TORCH ?= torch==2.13.0
PYTHON ?= python3
# Both cores for the suite; pytest prints the slowest tests at the end.
PYTEST_ARGS ?= -n 2 --dist loadgroup --durations=15

.PHONY: setup setup-dev test test-fast docs wheel-check train lint bench clean-venv

$(CORE_STAMP): pyproject.toml
	@echo "setup: a .venv with the CPU build of torch, then lapp and its core dependencies (pip install -e .)"
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e .
	@$(PY) -c "import torch, sys; v = torch.__version__; print('torch', v); \
	  sys.exit(0 if '$(TORCH)' != 'torch==2.13.0' or v.startswith('2.13.0') else 'torch was upgraded: ' + v)"
	@touch $(CORE_STAMP)

$(DEV_STAMP): $(CORE_STAMP)
	@echo "setup: the [dev] extras for the tests (pytest, xdist, ruff, Ray, MuJoCo Warp, gymnasium-robotics, onnxruntime, wandb)"
	$(PY) -m pip install -q -e '.[dev]'
	@$(PY) -c "import torch, sys; v = torch.__version__; \
	  sys.exit(0 if '$(TORCH)' != 'torch==2.13.0' or v.startswith('2.13.0') else 'torch was upgraded: ' + v)"
	@touch $(DEV_STAMP)

setup: $(CORE_STAMP)

setup-dev: $(DEV_STAMP)

# The whole suite (unit, integration and e2e tiers): what CI runs.
test: setup-dev
	$(VENV)/bin/pytest -q $(PYTEST_ARGS)

# The unit tier alone, for the edit loop.
test-fast: setup-dev
	$(VENV)/bin/pytest -q -n 2 -m unit

# Build the wheel, install it in a clean temporary venv ($(TORCH) first) and run lapp from an empty folder.
wheel-check: setup-dev
	BUILD_PYTHON=$(PY) PYTHON=$(PYTHON) TORCH="$(TORCH)" bash .ci/wheel_check.sh

# The plane task with the offline scripted teacher, at tasks/plane.toml's CPU-sized defaults: long enough to
# reach the stepping criterion (docs/experiments/plane.md). Shorter: `make train TRAIN_ARGS="--iterations 40"`.
TRAIN_ARGS ?= --iterations 300
TRAIN_SETS = --set train.save_interval=25  # a checkpoint to evaluate every 25 iterations

train: setup
	$(VENV)/bin/lapp train tasks/plane.toml $(TRAIN_SETS) $(TRAIN_ARGS)

# Fill the `<!-- lapp report ARGS -->` tables of README.md and docs/ from the kept results/ folders
# (lapp_cli/sweep/docs_tables.py; tests/sweep/test_docs_tables.py fails while one is stale).
.PHONY: docs
docs: setup
	$(PY) -m lapp_cli.sweep.docs_tables README.md $$(find docs -name '*.md' | sort)

lint: setup-dev
	$(VENV)/bin/ruff check src backends tests benchmarks
	$(VENV)/bin/lint-imports

bench: setup-dev
	for b in benchmarks/bench_*.py; do $(PY) $$b || exit 1; done

clean-venv:
	rm -rf $(VENV)
