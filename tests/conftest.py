"""What the whole suite shares: the repo's folders, the small training settings, per-worker thread budgets, and
the helpers that tests in more than one folder use (tests/README.md has the layout and the tiers)."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
import zipfile
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
import torch
from torch.overrides import TorchFunctionMode

if TYPE_CHECKING:
    from lapp_cli.training.loop import Trainer

ROOT = Path(__file__).resolve().parents[1]
TASKS = ROOT / "tasks"
DATA = ROOT / "tests" / "data"
ARM = DATA / "arm"  # a fixed-base two-link arm of its own robot family
# the warp tests' device: cpu here; on a GPU machine LAPP_TEST_WARP_DEVICE=cuda runs them there
WARP_DEVICE = os.environ.get("LAPP_TEST_WARP_DEVICE", "cpu")
LAPP = shutil.which("lapp", path=str(Path(sys.executable).parent)) or "lapp"
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
TORCH_THREADS = 1  # torch's threads in a test: one per core of an xdist worker's share (pytest_configure)


def pytest_configure(config: pytest.Config) -> None:
    """Under ``pytest -n N`` each worker gets its own share of the cores (its CPU affinity, which MuJoCo's step
    threads, OpenMP and every process a test starts go by) and one torch thread per core of it: N workers never
    run more threads than there are cores."""
    worker = os.environ.get("PYTEST_XDIST_WORKER")  # gw0, gw1, ...: set in xdist's worker processes only
    if worker is None:
        return
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    cores = sorted(os.sched_getaffinity(0))
    mine = set(cores[int(worker.removeprefix("gw")) % len(cores)::count]) or set(cores)
    if count > 1 and len(cores) > 1:
        os.sched_setaffinity(0, mine)
    global TORCH_THREADS
    for name in THREAD_VARIABLES:
        os.environ[name] = str(len(mine))
    TORCH_THREADS = len(mine)
    torch.set_num_threads(TORCH_THREADS)


@pytest.fixture(scope="session", autouse=True)
def _scratch_working_folder(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Module and session fixtures run in a scratch folder: what MuJoCo or a library writes to the working
    folder (MUJOCO_LOG.TXT, wandb/, runs/) never lands in the checkout."""
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path_factory.mktemp("cwd"))
        yield


@pytest.fixture(autouse=True)
def _torch_threads_of_the_worker() -> Iterator[None]:
    """Each test starts and ends with the worker's torch threads: a trainer (a test's, or a shared fixture's)
    sets ``train.torch_threads`` (2), and two OpenMP threads spinning on a worker's one core made the next
    test's fits a hundred times slower."""
    torch.set_num_threads(TORCH_THREADS)
    yield
    torch.set_num_threads(TORCH_THREADS)


@pytest.fixture(autouse=True)
def _own_working_folder(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    """Each test in a fresh working folder of its own (not its tmp_path, whose contents some tests check)."""
    monkeypatch.chdir(tmp_path_factory.mktemp("cwd"))


def built_in(registry: Any) -> dict[str, Any]:
    """A registry's entries that lapp itself defines: a task plug-in that another test loaded in this worker
    (tests/data/arm's reach task, say) stays registered for the rest of the process."""
    return {name: entry for name, entry in registry.items() if entry.source.startswith("lapp (")}


DESELECTED: list[pytest.Item] = []  # what -m or -k left out: tests/repo/test_layout.py checks every collected test


def pytest_deselected(items: list[pytest.Item]) -> None:
    DESELECTED.extend(items)


def legged_task_files() -> list[Path]:
    """The shipped tasks of legged robots: the ones PyBullet builds (the Shadow Hands' run on MuJoCo only)."""
    from lapp_backends.robots import resolve_robot

    from lapp_cli.validate import load_task

    return [p for p in sorted(TASKS.glob("*.toml")) if resolve_robot(load_task(p).sim.robot).family == "legged"]


# Small but real training settings: every stage of the loop runs (initial labels, refits, FIFO turnover,
# PPO updates, checkpoints) in seconds.
SMALL = [
    "sim.num_envs=16", "train.iterations=6", "train.save_interval=2",
    "preference.initial_pairs=24", "preference.dataset_size=28", "preference.relabel_interval=2",
    "preference.pairs_per_iteration=2", "preference.layers=1", "preference.embed_dim=16", "preference.heads=2",
    "preference.ensemble_size=3", "preference.keep=2", "preference.n_min=2", "preference.n_max=4",
    "preference.background=false", "ppo.actor_hidden=[32, 32]", "ppo.critic_hidden=[32, 32]",
    "ppo.num_steps_per_env=12", "ppo.num_mini_batches=2",
]


@pytest.fixture
def task_dir(tmp_path: Path) -> Path:
    """A scratch folder with a copy of tasks/ and prompts/, for tests that write task files."""
    shutil.copytree(TASKS, tmp_path / "tasks")
    shutil.copytree(ROOT / "prompts", tmp_path / "prompts")
    return tmp_path / "tasks"


@pytest.fixture
def arm(tmp_path: Path) -> Path:
    """A scratch copy of tests/data/arm: the arm's robot, family and reach task files."""
    shutil.copytree(ARM, tmp_path / "arm")
    return tmp_path / "arm"


def run_lapp(*args: str, cwd: Path = ROOT, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """The `lapp` console script: its exit code, stdout and stderr."""
    return subprocess.run([LAPP, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def write_file(path: Path, text: str | bytes) -> Path:
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


def lapp_in_process(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], *args: str
                    ) -> tuple[int, str, str]:
    """The `lapp` entry point in this process: (exit code, stdout, stderr); a traceback raises here."""
    from lapp_cli import cli

    capsys.readouterr()
    monkeypatch.setattr(sys, "argv", ["lapp", *args])
    monkeypatch.setenv("COLUMNS", "250")
    try:
        cli.main()
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    out, err = capsys.readouterr()
    return code, out, err


def make_trainer(tmp_path: Path, *extra: str, task: str = "plane.toml") -> Trainer:
    """A Trainer of SMALL (and ``extra``) with its run folder under ``tmp_path``."""
    from lapp_cli.training.loop import Trainer
    from lapp_cli.training.run import _new_run
    from lapp_cli.validate import load_task

    spec = load_task(TASKS / task, [*SMALL, f"train.run_dir={str(tmp_path / 'runs')!r}", *extra])
    return Trainer(spec, _new_run(spec), log=lambda _msg: None)


# --- a saved pair file --------------------------------------------------------------------------------

NAMES = ("command", "base_lin_vel", "base_ang_vel", "base_height", "base_rpy", "feet_contacts",
         "projected_gravity", "feet_slip_speed")


def saved_pairs(path: Path, n: int = 12) -> Path:
    from lapp_cli.pairs import PairSet
    from lapp_cli.state import schema_for

    go2 = schema_for("go2")  # the legged family's state schema, as the Go2 has it
    rng = np.random.default_rng(0)
    segs = {name: rng.normal(0, 0.3, (n, 2, 24, *go2.describe(name).shape)) for name in NAMES}
    segs["projected_gravity"][..., 2] = -1.0
    return PairSet.new(segs, meta={"dt": 0.02, "task": "plane"}).save(path)


# --- host copies on the step path -----------------------------------------------------------------------

# calls that copy a tensor to the host (or read a value there, which waits for the device)
HOST_CALLS = {"cpu", "numpy", "tolist", "item", "__bool__", "__int__", "__float__", "__index__"}


class HostCopyCounter(TorchFunctionMode):
    """Counts host conversions while active and not paused (``.to("cpu")`` with a literal "cpu" too: the
    hard-coded host move the step path used to make)."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: Counter[str] = Counter()
        self.paused = 0

    def __torch_function__(self, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        kwargs = kwargs or {}
        name = getattr(func, "__name__", "")
        if not self.paused:
            if name in HOST_CALLS:
                self.calls[name] += 1
            elif name == "to" and any(isinstance(a, str) and a == "cpu" for a in (*args[1:], kwargs.get("device"))):
                self.calls["to('cpu')"] += 1
        return func(*args, **kwargs)

    @contextlib.contextmanager
    def pause(self) -> Iterator[None]:
        self.paused += 1
        try:
            yield
        finally:
            self.paused -= 1

    def total(self) -> int:
        return sum(self.calls.values())


# --- a task's plug-in file ------------------------------------------------------------------------------

GAIT_TERMS = '''
"""A gait metric and a reward term of one task."""
import numpy as np

from lapp_cli.metrics import METRICS
from lapp_cli.rewards import REWARD_TERMS

FEET = ("FL", "FR", "RL", "RR")


@METRICS.register(requires=("feet_contacts",), foot="mean")
def feet_air_ratio(seg, dt, foot):
    """Share of steps a foot (or, with foot='mean', the four) is off the ground."""
    air = 1.0 - (np.asarray(seg["feet_contacts"]) > 0.5).mean(axis=1)  # (B, 4)
    return air.mean(axis=-1) if foot == "mean" else air[:, FEET.index(foot)]


@REWARD_TERMS.register(requires=("feet_contacts",), target=0.5)
def air_ratio_reward(state, target):
    """1 - |share of feet off the ground - target|."""
    air = 1.0 - (state["feet_contacts"] > 0.5).float().mean(dim=1)
    return 1.0 - (air - target).abs()
'''


# --- sweep files ----------------------------------------------------------------------------------------

SWEEP_TINY = [*SMALL, "train.iterations=2", "preference.initial_pairs=8", "preference.dataset_size=12"]


def sweep_file(tmp_path: Path, body: str, name: str = "tiny") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(textwrap.dedent(body), encoding="utf-8")
    return path


def tiny_sweep(tmp_path: Path, settings: str, seeds: str = "[0]", iterations: int = 2, extra: str = "",
               parallel: int = 2) -> Path:
    sets = ", ".join(json.dumps(s) for s in [*SWEEP_TINY, f"train.iterations={iterations}"])
    return sweep_file(tmp_path, f"""
        [sweep]
        tasks = ["plane"]
        seeds = {seeds}
        set = [{sets}]
        threads = 1
        parallel = {parallel}
        {extra}

        [settings]
        {settings}

        [eval]
        metrics = ["velocity_tracking", "fall_rate"]
        command = 1.0
        episodes = 2
        """)


# --- fuzzing the readers of shared files ----------------------------------------------------------------

SECONDS_PER_READER = 3.0
MUTATIONS_PER_READER = 150


def mutate(data: bytes, rng: np.random.Generator) -> bytes:
    """One random edit of the kinds a truncated copy, a bad disk or a hand edit makes."""
    b = bytearray(data)
    kind = rng.integers(7)
    if kind == 0 or not b:  # truncate
        return bytes(b[: rng.integers(0, max(1, len(b)))])
    pos = int(rng.integers(len(b)))
    span = int(rng.integers(1, 64))
    if kind == 1:  # overwrite with random bytes
        b[pos:pos + span] = rng.integers(0, 256, min(span, len(b) - pos), dtype=np.uint8).tobytes()
    elif kind == 2:  # flip one bit
        b[pos] ^= 1 << int(rng.integers(8))
    elif kind == 3:  # delete a span
        del b[pos:pos + span]
    elif kind == 4:  # duplicate a span
        b[pos:pos] = b[pos:pos + span]
    elif kind == 5:  # random garbage of the same length
        return rng.integers(0, 256, len(b), dtype=np.uint8).tobytes()
    else:  # a zip member rewritten (keeps the container valid, breaks the content)
        return _rewrite_member(data, rng) or bytes(b)
    return bytes(b)


def _rewrite_member(data: bytes, rng: np.random.Generator) -> bytes | None:
    try:
        src = zipfile.ZipFile(io.BytesIO(data))
        names = src.namelist()
    except zipfile.BadZipFile:
        return None
    victim = names[int(rng.integers(len(names)))]
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as dst:
        for name in names:
            content = src.read(name)
            if name == victim:
                content = content[: int(rng.integers(len(content) + 1))] + rng.bytes(int(rng.integers(0, 32)))
            dst.writestr(name, content)
    return out.getvalue()


def digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def fuzz(original: bytes, target: Path, read: Callable[[Path], object], accepted: tuple[type[BaseException], ...],
         seed: int) -> int:
    """Write mutations of ``original`` to ``target`` and read each; returns how many were refused."""
    rng = np.random.default_rng(seed)
    refused = 0
    neighbour = target.parent / "untouched.bin"
    neighbour.write_bytes(b"a file beside the damaged one")
    before = digest(target.parent)
    deadline = time.monotonic() + SECONDS_PER_READER
    for _ in range(MUTATIONS_PER_READER):
        if time.monotonic() > deadline:
            break
        data = mutate(original, rng)
        target.write_bytes(data)
        before[target.name] = hashlib.sha256(data).hexdigest()
        try:
            read(target)
        except accepted as exc:
            refused += 1
            assert "\n" not in str(exc), f"a refusal must be one line: {exc!r}"
            assert str(target) in str(exc) or target.name in str(exc), f"the error must name the file: {exc}"
        assert digest(target.parent) == before, "reading a file must not change any file"
    return refused
