#!/usr/bin/env bash
# The wheel works on its own: build it, install it in a clean venv (the CPU torch first, so nothing pulls a
# CUDA build), then from an EMPTY directory run `lapp tasks list`, `lapp label plane --dry-run` and a
# 1-iteration `lapp train plane`, and check the run wrote a checkpoint.  Stops at the first failure.
# Usage: .ci/wheel_check.sh   (PYTHON: the interpreter for the clean venv; BUILD_PYTHON: one with setuptools)
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
BUILD_PYTHON=${BUILD_PYTHON:-.venv/bin/python}
TORCH=${TORCH:-torch==2.13.0}
start=$SECONDS
work=$(mktemp -d "${TMPDIR:-/tmp}/lapp-wheel-check.XXXXXX")
trap 'rm -rf "$work"' EXIT
step() { printf '\n== wheel check (%ss): %s\n' "$((SECONDS - start))" "$*"; }
fail() { echo "wheel check FAILED: $*" >&2; exit 1; }

step "build the wheel from a clean copy of the sources (no stale build/ can leak in)"
mkdir "$work/src" "$work/dist"
tar --exclude=__pycache__ --exclude='*.pyc' --exclude='*.egg-info' -cf - \
  pyproject.toml README.md src backends tasks prompts zoo | tar -xf - -C "$work/src"
# setuptools >= 70.1 in BUILD_PYTHON builds offline; without it pip fetches setuptools into an isolated env.
isolation=()
if "$BUILD_PYTHON" -c "import setuptools as s, sys; sys.exit(tuple(map(int, s.__version__.split('.')[:2])) < (70, 1))" \
    2>/dev/null; then
  isolation=(--no-build-isolation)
fi
"$BUILD_PYTHON" -m pip wheel -q --no-deps ${isolation[@]+"${isolation[@]}"} -w "$work/dist" "$work/src"
wheel=$(ls "$work/dist"/lapp_cli-*.whl)
echo "built $(basename "$wheel")"

step "the wheel holds lapp_cli, lapp_backends and the data folders (no bare backends/, tasks/, prompts/)"
"$BUILD_PYTHON" - "$wheel" <<'EOF'
import sys, zipfile
from pathlib import Path
names = zipfile.ZipFile(sys.argv[1]).namelist()
tops = {n.split("/")[0] for n in names}
bad = tops & {"backends", "tasks", "prompts", "zoo", "src"}
assert not bad, f"top-level folders that must not be installed: {sorted(bad)}"
for folder, prefix, pattern in (("tasks", "lapp_cli/data/tasks", "*.toml"), ("prompts", "lapp_cli/data/prompts", "*.md")):
    missing = [p.name for p in Path(folder).glob(pattern) if f"{prefix}/{p.name}" not in names]
    assert not missing, f"{folder}/ files not in the wheel: {missing}"
    print(f"{prefix}: {sum(n.startswith(prefix + '/') for n in names)} files")
assert any(n.startswith("lapp_backends/mujoco/") for n in names), "lapp_backends.mujoco not in the wheel"
EOF

step "clean venv: $TORCH first, then the wheel"
"$PYTHON" -m venv "$work/venv"
vpy="$work/venv/bin/python"
# --no-compile: byte-compiling torch and the dependencies triples the install time; Python compiles on import.
"$vpy" -m pip install -q --no-compile "$TORCH"
"$vpy" -m pip install -q --no-compile "$wheel"
"$vpy" -m pip check
"$vpy" - "$TORCH" <<'EOF'
import sys, torch
want = sys.argv[1].partition("==")[2]
print("torch", torch.__version__)
assert not want or torch.__version__.split("+")[0] == want, f"installing the wheel changed torch to {torch.__version__}"
EOF

step "from an empty directory: imports come from the venv, tasks from the installed data folder"
empty="$work/empty"
mkdir "$empty"
cd "$empty"
unset LAPP_TASKS_DIR
export COLUMNS=200  # rich tables: full paths
lapp="$work/venv/bin/lapp"
"$vpy" - "$work/venv" <<'EOF'
import importlib.util, sys
import lapp_backends, lapp_cli
from lapp_cli.tasks import list_tasks, shipped_dir
venv = sys.argv[1]
for mod in (lapp_cli, lapp_backends):
    assert mod.__file__.startswith(venv), f"{mod.__name__} imported from {mod.__file__}, not the venv"
assert importlib.util.find_spec("backends") is None, "a bare `backends` package is importable"
assert shipped_dir().parts[-2:] == ("lapp_cli", "data"), shipped_dir()
tasks = list_tasks()
assert tasks and all(str(p).startswith(venv) for p in tasks), tasks
print(f"{len(tasks)} shipped tasks in {shipped_dir() / 'tasks'}")
EOF

step "lapp tasks list"
COLUMNS=400 "$lapp" tasks list | tee "$work/tasks.txt"  # wide: a long task name must not truncate the path column
grep -q "plane" "$work/tasks.txt" || fail "lapp tasks list does not list plane"
grep -qE "plane .*lapp_cli/data/tasks" "$work/tasks.txt" || fail "plane is not the shipped task file"

step "lapp zoo list: the shipped policies, their files matching their cards"
"$lapp" zoo list | tee "$work/zoo.txt"
grep -qE "plane-walk .*shipped.*match the card" "$work/zoo.txt" || fail "zoo:plane-walk is not shipped intact"

step "lapp label plane --dry-run"
"$lapp" label plane --dry-run | tee "$work/label.txt" | tail -n 8
grep -q "dry run: plane" "$work/label.txt" || fail "no dry-run summary"

step "lapp train plane, 1 iteration, small settings"
"$lapp" train plane --num-envs 16 --iterations 1 \
  --set preference.initial_pairs=24 --set preference.dataset_size=28 --set preference.layers=1 \
  --set preference.embed_dim=16 --set preference.heads=2 --set preference.ensemble_size=3 \
  --set preference.keep=2 --set preference.n_min=2 --set preference.n_max=4 --set preference.background=false \
  --set 'ppo.actor_hidden=[32,32]' --set 'ppo.critic_hidden=[32,32]' \
  --set ppo.num_steps_per_env=12 --set ppo.num_mini_batches=2
checkpoint=$(ls -d runs/plane/*/checkpoints/000001 2>/dev/null | head -n 1)
[ -n "$checkpoint" ] || fail "no checkpoint runs/plane/*/checkpoints/000001 in $empty"
for f in policy.pt trainer.pt meta.json; do
  [ -s "$checkpoint/$f" ] || fail "$checkpoint/$f missing or empty"
done
[ -s "$(dirname "$(dirname "$checkpoint")")/prompts/plane.md" ] || fail "the run has no copy of prompts/plane.md"
echo "checkpoint: $checkpoint"

step "passed in $((SECONDS - start)) s"
