"""Plug-ins end to end: reward terms, metrics, labellers and pair selectors from a task's own Python file or
from an installed package's entry points, used by name without editing lapp; broken ones are one line, exit 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from lapp_cli.pairs import PairSet
from tests.conftest import GAIT_TERMS, LAPP, ROOT, SMALL, TASKS

pytestmark = pytest.mark.e2e


def one_line_error(out: subprocess.CompletedProcess[str]) -> str:
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.returncode == 2, out.stderr + out.stdout
    assert "Traceback" not in out.stderr and len(lines) == 1, out.stderr
    return lines[0]


def lapp(*args: str, cwd: Path = ROOT, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([LAPP, *args], cwd=cwd, capture_output=True, text=True, timeout=300, env=env)


def site_env(site: Path | None) -> dict[str, str]:
    """This environment, with the package at ``site`` installed (None: as it is)."""
    env = dict(os.environ)
    if site:
        env["PYTHONPATH"] = os.pathsep.join([str(site), *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
    return env


def saved_pairs(path: Path) -> Path:
    """Pairs of segments whose second has more air time in pairs 0 and 2, less in pair 1."""
    rng = np.random.default_rng(0)
    names = {"command": 3, "base_lin_vel": 3, "base_ang_vel": 3, "base_height": 1, "base_rpy": 3,
             "feet_contacts": 4, "projected_gravity": 3, "feet_slip_speed": 4}
    segs = {name: rng.normal(0, 0.3, (3, 2, 24, size)) for name, size in names.items()}
    segs["projected_gravity"][..., 2] = -1.0
    air_steps = np.array([[2, 12], [20, 4], [0, 6]])  # (pair, segment): steps off the ground, then down
    down = np.arange(24)[None, None, :, None] >= air_steps[..., None, None]
    segs["feet_contacts"] = np.broadcast_to(down, (3, 2, 24, 4)).astype(np.float64)
    return PairSet.new(segs, meta={"dt": 0.02, "task": "plane"}).save(path)


def test_task_plugins_in_the_task_file_reach_validate_and_label(tmp_path: Path) -> None:
    """End to end through the real CLI: `[task] plugins` names the file; its metric is a [teacher] criterion and
    its term a [reward] term."""
    (tmp_path / "gait_terms.py").write_text(GAIT_TERMS)
    task = tmp_path / "airy.toml"
    task.write_text(textwrap.dedent(f"""
        [task]
        name = "airy"
        extends = "{TASKS / 'plane.toml'}"
        replace = ["teacher"]
        plugins = ["gait_terms.py"]

        [reward]
        air_ratio_reward = {{ weight = 0.5, target = 0.4 }}

        [teacher.criteria.air]
        metric = "feet_air_ratio"
        weight = 1.0
        order = 10
    """))
    out = lapp("tasks", "validate", str(task), cwd=tmp_path)
    assert out.returncode == 0, out.stderr + out.stdout
    pairs, labelled = saved_pairs(tmp_path / "pairs.npz"), tmp_path / "labelled.npz"
    out = lapp("label", str(task), "--segments", str(pairs), "--out", str(labelled), cwd=tmp_path)
    assert out.returncode == 0, out.stderr + out.stdout
    assert PairSet.load(labelled).label.tolist() == [1.0, 0.0, 1.0]  # more air time preferred

    (tmp_path / "gait_terms.py").write_text(GAIT_TERMS.replace("import numpy as np", "import numpyy as np"))
    line = one_line_error(lapp("tasks", "validate", str(task), cwd=tmp_path))
    assert "task.plugins[0]" in line and "gait_terms.py" in line and "No module named 'numpyy'" in line


def test_task_plugin_metric_in_lapp_eval(tmp_path: Path) -> None:
    """A 2-iteration run of a task with a plug-in file, then `lapp eval --metric feet_air_ratio`: the run's
    saved spec names the file by absolute path, eval imports it only when trusted and reports any registry
    metric by name."""
    (tmp_path / "gait_terms.py").write_text(GAIT_TERMS)
    task = tmp_path / "airy.toml"
    task.write_text(f'[task]\nname = "airy"\nextends = "{TASKS / "plane.toml"}"\nplugins = ["gait_terms.py"]\n'
                    "[reward]\nair_ratio_reward = { weight = 0.5 }\n")
    items = [*SMALL, "train.iterations=2", "train.save_interval=2", "preference.relabel_interval=3",
             "sim.episode_length_s=1.0"]
    out = lapp("train", str(task), "--run-dir", str(tmp_path / "runs"), *[a for i in items for a in ("--set", i)],
               cwd=tmp_path)
    assert out.returncode == 0, out.stderr + out.stdout
    (run,) = (tmp_path / "runs" / "airy").iterdir()
    marker = tmp_path / "imported"
    with (tmp_path / "gait_terms.py").open("a") as fh:  # importing the plug-in leaves a trace
        fh.write(f"\nimport pathlib\npathlib.Path({str(marker)!r}).touch()\n")
    out = lapp("eval", str(run), "--metric", "feet_air_ratio,fall_rate", "--episodes", "2", "--json", cwd=ROOT)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and "LAPP_TRUST_PLUGINS=1" in lines[0], out.stderr
    assert not marker.exists(), "a plug-in named by a run folder ran without the user's trust"
    out = lapp("eval", str(run), "--metric", "feet_air_ratio,fall_rate", "--episodes", "2", "--json", cwd=ROOT,
               env={**os.environ, "LAPP_TRUST_PLUGINS": "1"})
    assert out.returncode == 0, out.stderr + out.stdout
    assert marker.exists()
    metrics = json.loads(out.stdout)["metrics"]
    assert metrics["feet_air_ratio"]["n"] == 2 and 0.0 <= metrics["feet_air_ratio"]["mean"] <= 1.0


# --- (b) an installed package's entry points --------------------------------------------------------------


PACKAGE = {
    "metrics.py": '''
        import numpy as np
        from lapp_cli.metrics import METRICS

        @METRICS.register(requires=("feet_contacts",))
        def stance_symmetry(seg, dt):
            """1 - |front contact share - rear contact share|."""
            c = (np.asarray(seg["feet_contacts"]) > 0.5).mean(axis=1)
            return 1.0 - np.abs(c[:, :2].mean(axis=1) - c[:, 2:].mean(axis=1))
    ''',
    "plain.py": '''
        import numpy as np

        def feet_air_fraction(seg, dt, *, foot="mean"):
            """A plain function: registered under its entry point's name."""
            air = 1.0 - (np.asarray(seg["feet_contacts"]) > 0.5).mean(axis=1)
            return air.mean(axis=-1) if foot == "mean" else air[:, ["FL", "FR", "RL", "RR"].index(foot)]

        feet_air_fraction.requires = ("feet_contacts",)
    ''',
    "labellers.py": '''
        import numpy as np
        from lapp_cli.labels.base import LabelCounts, batch_from_votes

        class Always:
            def __init__(self, label):
                self.label_value = label

            def label(self, pairs, context=None):
                votes = np.zeros((len(pairs), 4), dtype=np.int32)
                votes[:, self.label_value] = 1
                return batch_from_votes(pairs, votes, np.random.default_rng(0), f"always:{self.label_value}",
                                        LabelCounts())[0]

        def always(spec, arg):
            """always:K labels every pair K."""
            return Always(int(arg or 0))
    ''',
    "selectors.py": '''
        import os
        import numpy as np

        def first_two(buffer, num_pairs):
            """Pairs of the first two latest segments, again and again."""
            if os.environ.get("SELECTOR_LOG"):
                with open(os.environ["SELECTOR_LOG"], "a") as f:
                    f.write(f"{num_pairs}\\n")
            n = buffer.latest_count
            chosen = np.tile([[0, 1]], (num_pairs if n >= 2 else 0, 1))
            return buffer.latest, chosen
    ''',
}
ENTRY_POINTS = """
[lapp.metrics]
gaitpkg = gaitpkg.metrics
feet_air_fraction = gaitpkg.plain:feet_air_fraction
[lapp.labellers]
always = gaitpkg.labellers:always
[lapp.pair_selectors]
first_two = gaitpkg.selectors:first_two
"""


def install(site: Path, name: str, files: dict[str, str], entry_points: str) -> Path:
    """A package as pip would leave it: the modules and a dist-info folder with entry_points.txt."""
    (site / name).mkdir(parents=True)
    (site / name / "__init__.py").write_text("")
    for file, text in files.items():
        (site / name / file).write_text(textwrap.dedent(text))
    dist = site / f"{name}-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(entry_points)
    return site


def gait_task(folder: Path, extra: str = "") -> Path:
    task = folder / "gaitpkg_task.toml"
    task.write_text(textwrap.dedent(f"""
        [task]
        name = "gaitpkg_task"
        extends = "{TASKS / 'plane.toml'}"
        replace = ["teacher"]

        [teacher.criteria.symmetry]
        metric = "stance_symmetry"
        weight = 1.0
        order = 10

        [teacher.criteria.air]
        metric = "feet_air_fraction"
        params = {{ foot = "FL" }}
        weight = 0.5
        order = 20
    """) + extra)
    return task


def test_entry_point_metric_labeller_and_selector_found_by_name(tmp_path: Path) -> None:
    site = install(tmp_path / "site", "gaitpkg", PACKAGE, ENTRY_POINTS)
    task = gait_task(tmp_path, '[llm]\nlabeller = "always:1"\n')
    out = lapp("tasks", "validate", str(task), env=site_env(site))
    assert out.returncode == 0, out.stderr + out.stdout
    pairs, labelled = saved_pairs(tmp_path / "pairs.npz"), tmp_path / "labelled.npz"
    out = lapp("label", str(task), "--segments", str(pairs), "--out", str(labelled), env=site_env(site))
    assert out.returncode == 0, out.stderr + out.stdout
    assert PairSet.load(labelled).label.tolist() == [1.0, 1.0, 1.0] and "always:1" in out.stdout
    out = lapp("label", str(task), "--segments", str(pairs), "--out", str(labelled), "--llm", "scripted",
               env=site_env(site))  # the package's metrics in the scripted teacher
    assert out.returncode == 0, out.stderr + out.stdout
    assert PairSet.load(labelled).label.tolist() == [1.0, 0.0, 1.0]  # equal symmetry: more FL air time wins

    code = textwrap.dedent("""
        import sys
        import numpy as np
        from lapp_cli.segments import PAIR_SELECTORS, SegmentBuffer
        from lapp_cli.metrics import METRICS
        buf = SegmentBuffer(["x"], 3, 4, dt=0.02)
        for step in range(4):
            buf.record({"x": np.arange(3.0)[:, None]})
        buf.end_iteration(0)
        pairs = buf.sample_pairs(2, "first_two")
        print(pairs.meta["source"], pairs.segments["x"][:, :, 0, 0].tolist(), PAIR_SELECTORS.get("first_two").source)
        print("feet_air_fraction" in METRICS, METRICS.get("feet_air_fraction").params)
        print("HEAVY", sorted(m for m in ("torch", "mujoco", "litellm") if m in sys.modules))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=site_env(site),
                         timeout=120)
    assert out.returncode == 0, out.stderr
    first, second, heavy = out.stdout.splitlines()
    assert first.startswith("first_two [[0.0, 1.0], [0.0, 1.0]] plug-in gaitpkg.selectors:first_two "
                            "(entry point 'first_two' in lapp.pair_selectors, package gaitpkg 0.1)")
    assert second == "True {'foot': 'mean'}" and heavy == "HEAVY []"

    out = lapp("tasks", "validate", str(task))  # not installed: the names are unknown
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "teacher.criteria.symmetry.metric: unknown metric 'stance_symmetry'" in out.stderr
    assert "unknown metric 'feet_air_fraction'" in out.stderr and "'always:1'" in out.stderr


def test_entry_point_pair_selector_drives_lapp_train(tmp_path: Path) -> None:
    """`preference.sampling` names a plug-in selector (checked against PAIR_SELECTORS, not a fixed list)."""
    site = install(tmp_path / "site", "gaitpkg", PACKAGE, ENTRY_POINTS)
    log = tmp_path / "selector.log"
    items = [*SMALL, "train.iterations=2", "train.save_interval=2", "preference.relabel_interval=3",
             "sim.episode_length_s=1.0", 'preference.sampling="first_two"']
    out = lapp("train", str(TASKS / "plane.toml"), "--run-dir", str(tmp_path / "runs"),
               *[arg for item in items for arg in ("--set", item)], env={**site_env(site), "SELECTOR_LOG": str(log)})
    assert out.returncode == 0, out.stderr + out.stdout
    assert log.read_text().split() == ["2", "2"]  # called once per iteration for pairs_per_iteration pairs
    line = one_line_error(lapp("tasks", "show", str(TASKS / "plane.toml"), "--set", 'preference.sampling="first_too"',
                               env=site_env(site)))
    assert "preference.sampling" in line and "first_too" in line and "first_two" in line


# --- (c) broken packages ------------------------------------------------------------------------------------


def test_broken_entry_points_are_one_line_and_only_when_needed(tmp_path: Path) -> None:
    broken = install(tmp_path / "broken", "gaitpkg", {"metrics.py": "import numpyy\n"}, ENTRY_POINTS)
    env = site_env(broken)
    for args in (["--help"], ["tasks", "validate", str(TASKS / "plane.toml")]):  # built-in names: never imported
        out = lapp(*args, env=env)
        assert out.returncode == 0, out.stderr
    line = one_line_error(lapp("tasks", "validate", str(gait_task(tmp_path)), env=env))
    assert line == ("error: plug-in gaitpkg.metrics (entry point 'gaitpkg' in lapp.metrics, package gaitpkg 0.1): "
                    "cannot import: ModuleNotFoundError: No module named 'numpyy'")

    clash = PACKAGE["metrics.py"].replace("stance_symmetry", "sync_error")
    dup = install(tmp_path / "dup", "gaitpkg", {"metrics.py": clash}, "[lapp.metrics]\ngaitpkg = gaitpkg.metrics\n")
    line = one_line_error(lapp("tasks", "validate", str(gait_task(tmp_path)), env=site_env(dup)))
    assert "plug-in gaitpkg.metrics (entry point 'gaitpkg'" in line
    assert "metric 'sync_error' is already defined by lapp (lapp_cli.metrics.library)" in line

    missing = install(tmp_path / "missing", "gaitpkg", {}, "[lapp.labellers]\nalways = gaitpkg.labellers:always\n")
    line = one_line_error(lapp("label", str(gait_task(tmp_path)), "--dry-run", "--llm", "always",
                               env=site_env(missing)))
    assert "plug-in gaitpkg.labellers:always (entry point 'always' in lapp.labellers" in line
    assert "ModuleNotFoundError: No module named 'gaitpkg.labellers'" in line
