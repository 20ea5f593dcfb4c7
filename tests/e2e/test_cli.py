"""The CLI through its real console script, in subprocesses."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests.conftest import LAPP, ROOT, TASKS

pytestmark = pytest.mark.e2e


HEAVY = ("torch", "mujoco", "litellm", "pybullet")


def lapp(*args: str, cwd: Path = ROOT, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([LAPP, *args], cwd=cwd, capture_output=True, text=True, timeout=120, env=env)


def test_help_and_version() -> None:
    out = lapp("--help")
    assert out.returncode == 0 and "tasks" in out.stdout
    out = lapp("--version")
    assert out.returncode == 0 and out.stdout.strip().startswith("lapp 0.")


def test_tasks_validate_all_shipped() -> None:
    out = lapp("tasks", "validate", *map(str, sorted(TASKS.glob("*.toml"))))
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("ok") == len(list(TASKS.glob("*.toml")))


def test_misspelt_key_exits_2_and_names_it(tmp_path: Path) -> None:
    (tmp_path / "t.toml").write_text(f'[task]\nname = "t"\nextends = "{TASKS / "plane.toml"}"\n'
                                     "[preference]\nbetta = 1.0\n")
    out = lapp("tasks", "validate", str(tmp_path / "t.toml"))
    assert out.returncode == 2
    assert "preference.betta" in out.stderr and "did you mean 'beta'" in out.stderr
    assert str(tmp_path / "t.toml") in out.stderr
    assert "Traceback" not in out.stderr + out.stdout


def test_show_by_name_and_resolved() -> None:
    out = lapp("tasks", "show", "bounding")
    assert out.returncode == 0 and "bounding" in out.stdout and "tracking_lin_vel" in out.stdout
    out = lapp("tasks", "show", "plane", "--resolved", "--set", "sim.num_envs=8")
    assert out.returncode == 0 and "num_envs = 8" in out.stdout and "[preference]" in out.stdout


def test_bad_set_and_unknown_task_exit_2() -> None:
    out = lapp("tasks", "show", "plane", "--set", "sim.num_envs=zero")
    assert out.returncode == 2 and "--set: sim.num_envs" in out.stderr and "Traceback" not in out.stderr
    out = lapp("tasks", "show", "no_such_task")
    assert out.returncode == 2 and "known tasks" in out.stderr


def test_tasks_list_names_every_task() -> None:
    out = lapp("tasks", "list")
    assert out.returncode == 0
    for path in TASKS.glob("*.toml"):
        assert path.stem in out.stdout


def test_help_and_tasks_do_not_import_heavy_libraries() -> None:
    code = textwrap.dedent(f"""
        import sys
        from lapp_cli import cli
        for argv in (["--help"], ["tasks", "validate", {str(TASKS / "backflip.toml")!r}], ["tasks", "list"]):
            sys.argv = ["lapp", *argv]
            try:
                cli.main()
            except SystemExit as exc:
                assert exc.code in (0, None), exc.code
        print("HEAVY", sorted(m for m in {HEAVY!r} if m in sys.modules))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "HEAVY []" in out.stdout


def test_third_party_backend_found_by_entry_point(tmp_path: Path) -> None:
    """A package that declares a `lapp.simulators` entry point is found without editing lapp."""
    site = tmp_path / "site"
    (site / "toysim").mkdir(parents=True)
    (site / "toysim" / "__init__.py").write_text("class ToySim:\n    name = 'toy'\n")
    dist = site / "toysim-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: toysim\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[lapp.simulators]\ntoysim = toysim:ToySim\n")
    task = tmp_path / "toy.toml"
    task.write_text(f'[task]\nname = "toy"\nextends = "{TASKS / "plane.toml"}"\n[sim]\nbackend = "toysim"\n')
    env = {"PYTHONPATH": str(site), "PATH": str(Path(sys.executable).parent)}
    out = lapp("tasks", "validate", str(task), env=env)
    assert out.returncode == 0, out.stderr
    code = "import lapp_backends; cls = lapp_backends.load_backend_class('toysim'); print(cls.__module__, cls.name)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert out.stdout.strip() == "toysim toy", out.stderr
    out = lapp("tasks", "validate", str(task))  # without the package: a clear error
    assert out.returncode == 2 and "unknown backend 'toysim'" in out.stderr


def test_a_missing_run_or_no_runs_at_all_is_said_plainly(tmp_path: Path) -> None:
    for command in ("eval", "play", "plot", "export", "compare"):
        out = lapp(command, str(tmp_path / "nowhere"), cwd=tmp_path)
        assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
        assert f"{tmp_path / 'nowhere'}: does not exist" in out.stderr and "spec.toml" not in out.stderr, command
        out = lapp(command, "latest", cwd=tmp_path)
        assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
        assert "no runs under runs/ yet" in out.stderr and "lapp train plane" in out.stderr, command
        assert "resume" not in out.stderr, command
    out = lapp("train", "--resume", "latest", cwd=tmp_path)
    assert out.returncode == 2 and "no runs under runs/ yet; train one first, e.g. lapp train plane" in out.stderr
