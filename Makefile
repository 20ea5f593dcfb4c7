# `make train` and `make test` set up what is missing by themselves (a .venv with a CPU torch), idempotently.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.lapp-installed
# The CPU build of torch is installed first so nothing pulls a multi-GB CUDA build. GPU users: see README.
TORCH ?= torch==2.13.0
PYTHON ?= python3

.PHONY: setup test wheel-check train lint bench clean-venv

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e '.[dev]'
	@$(PY) -c "import torch, sys; v = torch.__version__; print('torch', v); \
	  sys.exit(0 if '$(TORCH)' != 'torch==2.13.0' or v.startswith('2.13.0') else 'torch was upgraded: ' + v)"
	@touch $(STAMP)

setup: $(STAMP)

test: setup
	$(VENV)/bin/pytest -q

# Build the wheel, install it in a clean temporary venv ($(TORCH) first) and run lapp from an empty folder.
wheel-check: setup
	BUILD_PYTHON=$(PY) PYTHON=$(PYTHON) TORCH="$(TORCH)" bash .ci/wheel_check.sh

# The plane task with the offline scripted teacher, at tasks/plane.toml's CPU-sized defaults: long enough to
# reach the stepping criterion (README "Real runs"). Shorter: `make train TRAIN_ARGS="--iterations 40"`.
TRAIN_ARGS ?= --iterations 300
TRAIN_SETS = --set train.save_interval=25  # a checkpoint to evaluate every 25 iterations

train: setup
	$(VENV)/bin/lapp train tasks/plane.toml $(TRAIN_SETS) $(TRAIN_ARGS)

# Fill the `<!-- lapp report ARGS -->` tables of README.md and docs/ from the kept results/ folders
# (lapp_cli/sweep/docs_tables.py; tests/test_docs_tables.py fails while one is stale).
.PHONY: docs
docs: setup
	$(PY) -m lapp_cli.sweep.docs_tables README.md $$(find docs -name '*.md' | sort)

lint: setup
	$(VENV)/bin/ruff check src backends tests benchmarks

bench: setup
	for b in benchmarks/bench_*.py; do $(PY) $$b || exit 1; done

clean-venv:
	rm -rf $(VENV)
