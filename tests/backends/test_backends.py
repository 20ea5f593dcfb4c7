"""One way to find a backend: the ``lapp.simulators`` entry points, for lapp's own and third-party ones alike;
what a backend cannot build is its own ``check_supported``, asked when a task naming it is loaded."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import lapp_backends
import pytest

from lapp_cli.spec import SpecError
from lapp_cli.validate import load_task
from tests.conftest import LAPP, ROOT, TASKS

TOY = "layers_toysim"


def install_toy(site: Path) -> None:
    """A separately installed backend (the conformance suite's renamed MuJoCo backend) that builds flat
    ground only and says so in its ``check_supported``."""
    pkg = site / TOY
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(textwrap.dedent("""
        from lapp_backends.mujoco import MujocoBackend
        from lapp_cli.spec.errors import SpecProblem


        class ToySim(MujocoBackend):
            name = "toysim"

            @classmethod
            def check_supported(cls, sim):
                if sim.terrain.type != "plane":
                    return [SpecProblem(("sim", "terrain", "type"), "toysim builds flat ground only")]
                return []
    """), encoding="utf-8")
    dist = site / f"{TOY}-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {TOY}\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[{lapp_backends.GROUP}]\ntoysim = {TOY}:ToySim\n")


@pytest.mark.unit
def test_a_third_party_backend_refuses_what_it_cannot_build_when_the_task_loads(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    install_toy(tmp_path / "site")
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    flat = tmp_path / "flat.toml"
    flat.write_text(f'[task]\nname = "flat"\nextends = "{TASKS / "plane.toml"}"\n[sim]\nbackend = "toysim"\n')
    assert load_task(flat).sim.backend == "toysim"
    stairs = tmp_path / "stairs.toml"
    stairs.write_text(f'[task]\nname = "st"\nextends = "{TASKS / "stairs.toml"}"\n[sim]\nbackend = "toysim"\n')
    with pytest.raises(SpecError) as err:
        load_task(stairs)
    assert str(err.value) == f"{TASKS / 'stairs.toml'}: sim.terrain.type: toysim builds flat ground only"


@pytest.mark.e2e
def test_lapp_validate_refuses_for_the_third_party_backend_with_exit_2(tmp_path: Path) -> None:
    install_toy(tmp_path / "site")
    task = tmp_path / "st.toml"
    task.write_text(f'[task]\nname = "st"\nextends = "{TASKS / "stairs.toml"}"\n[sim]\nbackend = "toysim"\n')
    env = {"PYTHONPATH": str(tmp_path / "site"), "PATH": str(Path(sys.executable).parent)}
    out = subprocess.run([LAPP, "tasks", "validate", str(task)], capture_output=True, text=True, env=env,
                         timeout=120, cwd=ROOT)
    assert out.returncode == 2, out.stderr
    assert "sim.terrain.type: toysim builds flat ground only" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.unit
def test_the_builtin_backends_are_named_once_in_lapps_own_entry_points() -> None:
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["lapp.simulators"]
    assert set(declared) == {"mujoco", "pybullet", "warp"}
    assert {name: lapp_backends.available()[name] for name in declared} == declared
    for path in (ROOT / "backends" / "__init__.py", ROOT / "src" / "lapp_cli" / "validate.py",
                 *(ROOT / "src" / "lapp_cli" / "spec").glob("*.py")):
        text = path.read_text()
        assert '"pybullet"' not in text and '"warp"' not in text, f"{path} names a built-in backend"
