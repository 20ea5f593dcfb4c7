"""The zoo of pretrained policies: each shipped entry still does what its card claims, entries are refused when
their files do not match the card or their networks do not fit, `zoo:NAME` works wherever a run does, and
`lapp zoo add` makes entries from runs (real MuJoCo, real rsl_rl checkpoints, the real console script)."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from lapp_cli.training.rundir import RunDir
from lapp_cli.validate import load_task
from tests.conftest import LAPP, ROOT, SMALL, TASKS

ZOO = ROOT / "zoo"
SHIPPED = sorted(p.name for p in ZOO.iterdir() if (p / "card.toml").is_file())


def lapp(*args: str, cwd: Path | None = None, zoo_dir: Path | None = None,
         columns: int = 200) -> subprocess.CompletedProcess[str]:
    """The console script in the test's scratch working folder (no ./zoo there: the shipped zoo answers)."""
    env = {k: v for k, v in os.environ.items() if k not in ("LAPP_ZOO_DIR", "LAPP_TASKS_DIR")}
    if zoo_dir is not None:
        env["LAPP_ZOO_DIR"] = str(zoo_dir)
    env["COLUMNS"] = str(columns)
    return subprocess.run([LAPP, *args], cwd=cwd or Path.cwd(), capture_output=True, text=True, timeout=300, env=env)


def one_error_line(out: subprocess.CompletedProcess[str]) -> str:
    assert out.returncode == 2, out.stdout + out.stderr
    assert "Traceback" not in out.stdout + out.stderr
    lines = [line for line in (out.stdout + out.stderr).splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    return lines[0]


def copied_entry(tmp_path: Path, name: str = "plane-walk") -> Path:
    """A copy of a shipped entry in a zoo folder of its own (found first through $LAPP_ZOO_DIR)."""
    dest = tmp_path / "zoo" / name
    shutil.copytree(ZOO / name, dest)
    return dest


def rehash(entry: Path, rel: str) -> None:
    """Update the card's sha256 of ``rel`` as someone covering a change would."""
    card = entry / "card.toml"
    digest = hashlib.sha256((entry / rel).read_bytes()).hexdigest()
    text, n = re.subn(rf'^"?{re.escape(rel)}"? = "[0-9a-f]+"$', f'"{rel}" = "{digest}"', card.read_text(),
                      flags=re.MULTILINE)
    assert n == 1
    card.write_text(text)


@pytest.fixture
def no_zoo_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("LAPP_ZOO_DIR", raising=False)


# --- the shipped entries ------------------------------------------------------------------------------------

@pytest.mark.unit
def test_the_zoo_ships_plane_walk() -> None:
    assert "plane-walk" in SHIPPED


@pytest.mark.integration
@pytest.mark.parametrize("name", SHIPPED)
def test_each_shipped_policy_still_does_what_its_card_claims(name: str, no_zoo_env: None) -> None:
    from lapp_cli.evaluation import metrics as eval_metrics
    from lapp_cli.evaluation.commands import evaluate
    from lapp_cli.zoo.entries import claim_failures

    run = RunDir.find(f"zoo:{name}")
    claim = run.entry.card.claim  # type: ignore[attr-defined]
    assert claim.bounds, "an entry claims something CI can check"
    if name == "plane-walk":  # its headline: walks at 1.0 m/s, no fall, speed error within the tolerance
        assert claim.episodes == 2 and claim.command_m_s == 1.0
        assert claim.bounds["fall_rate"].max == 0.0 and claim.bounds["velocity_error"].max is not None
    spec = load_task(run.spec_file, from_run=True)
    result = evaluate(run, spec, eval_metrics.resolve(claim.metric, spec), "latest", claim.episodes,
                      claim.command_m_s, False)
    assert result["episodes"] == claim.episodes and result["run"] == f"zoo:{name}"
    assert claim_failures(claim, result) == []


@pytest.mark.unit
@pytest.mark.parametrize("name", SHIPPED)
def test_a_shipped_policy_file_is_small_weights_only_and_hashed_on_its_card(name: str) -> None:
    import torch

    from lapp_cli.io import load_tensors
    from lapp_cli.zoo.entries import check_policy_fits, read_card

    entry = ZOO / name
    card = read_card(entry / "card.toml")
    policy = entry / card.policy.file
    assert policy.stat().st_size < 1_000_000 and policy.stat().st_size == card.policy.bytes
    saved = torch.load(policy, map_location="cpu", weights_only=True)
    assert set(saved) == {"actor_state_dict", "critic_state_dict", "iter"}  # no optimizer state
    assert card.files[card.policy.file] == hashlib.sha256(policy.read_bytes()).hexdigest()
    spec = load_task(entry / card.spec, from_run=True)
    check_policy_fits(load_tensors(policy, "policy"), policy, spec, entry / card.spec)
    assert card.task == spec.task.name and card.training.seed == spec.sim.seed
    meta = json.loads((policy.parent / "meta.json").read_text())
    assert meta["iteration"] == card.policy.checkpoint == card.training.iterations
    assert meta["env_steps"] == card.training.env_steps
    evaluation = json.loads((entry / card.eval.file).read_text())
    assert evaluation["checkpoint"] == card.policy.checkpoint and evaluation["episodes"] == card.eval.episodes
    assert {k: round(v["mean"], 12) for k, v in evaluation["metrics"].items()} == pytest.approx(
        {k: m.mean for k, m in card.eval.metrics.items()}, rel=1e-3)


# --- lapp zoo list / show -----------------------------------------------------------------------------------

@pytest.mark.e2e
def test_zoo_list_shows_each_entry_and_whether_its_files_match() -> None:
    out = lapp("zoo", "list")
    assert out.returncode == 0, out.stderr
    row = next(line for line in out.stdout.splitlines() if "plane-walk" in line)
    assert "plane" in row and "shipped" in row and "match the card" in row and "300 it" in row


@pytest.mark.e2e
def test_zoo_list_never_cuts_a_name_on_a_narrow_terminal() -> None:
    out = lapp("zoo", "list", columns=60)
    assert out.returncode == 0, out.stderr
    assert any("plane-walk" in line for line in out.stdout.splitlines()), out.stdout
    assert max(len(line) for line in out.stdout.splitlines()) <= 60


@pytest.mark.e2e
def test_zoo_show_prints_the_card_and_checks_it() -> None:
    out = lapp("zoo", "show", "plane-walk")
    assert out.returncode == 0, out.stderr
    card = (ZOO / "plane-walk" / "card.toml").read_text()
    assert card in out.stdout
    assert out.stdout.rstrip().endswith("files: 6 match the card's sha256")


@pytest.mark.e2e
@pytest.mark.parametrize("args", [["zoo", "show", "plane-wlak"], ["eval", "zoo:plane-wlak"]])
def test_an_unknown_zoo_name_gets_a_suggestion_and_the_list(args: list[str]) -> None:
    line = one_error_line(lapp(*args))
    assert "zoo:plane-wlak: no such zoo entry; did you mean zoo:plane-walk?" in line
    assert "(entries: " in line and "plane-walk" in line.split("(entries: ")[1]


# --- refusals -----------------------------------------------------------------------------------------------

@pytest.mark.e2e
@pytest.mark.parametrize("rel", ["checkpoints/000300/policy.pt", "spec.toml"])
def test_a_file_that_does_not_match_its_card_is_refused(tmp_path: Path, rel: str) -> None:
    entry = copied_entry(tmp_path)
    data = bytearray((entry / rel).read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit: a damaged download
    (entry / rel).write_bytes(bytes(data))
    line = one_error_line(lapp("eval", "zoo:plane-walk", "--episodes", "1", zoo_dir=tmp_path / "zoo"))
    assert line.startswith(f"error: {entry / rel}: sha256 ") and "does not match" in line
    assert str(entry / "card.toml") in line and "refusing to load it" in line
    show = lapp("zoo", "show", "plane-walk", zoo_dir=tmp_path / "zoo")
    assert show.returncode == 2 and f"{entry / rel}: sha256" in show.stderr


@pytest.mark.unit
def test_a_file_the_card_does_not_list_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from lapp_cli.spec import SpecError

    entry = copied_entry(tmp_path)
    extra = entry / "checkpoints" / "000400"  # a newer checkpoint would become the entry's latest
    shutil.copytree(entry / "checkpoints" / "000300", extra)
    monkeypatch.setenv("LAPP_ZOO_DIR", str(tmp_path / "zoo"))
    with pytest.raises(SpecError, match=r"000400/meta\.json: is not listed in .*card\.toml"):
        RunDir.find("zoo:plane-walk")


@pytest.mark.e2e
def test_init_from_a_zoo_policy_into_another_observation_layout_names_both_layouts(tmp_path: Path) -> None:
    out = lapp("train", "plane", "--init-from", "zoo:plane-walk", "--run-dir", str(tmp_path / "runs"),
               "--set", "observation.policy.base_lin_vel.enabled=false")
    line = one_error_line(out)
    assert line.startswith("error: --init-from: train.init_from: the policy of zoo:plane-walk:300 does not fit")
    assert "observation.policy terms differ (the source also has base_lin_vel)" in line
    assert "source: observation.policy base_lin_vel 3, base_ang_vel 3" in line and "(48 values)" in line
    assert "this task: observation.policy base_ang_vel 3" in line and "(45 values)" in line
    assert not (tmp_path / "runs").exists()


@pytest.mark.e2e
def test_an_entry_whose_policy_does_not_fit_its_own_spec_names_both_layouts(tmp_path: Path) -> None:
    entry = copied_entry(tmp_path)
    spec = entry / "spec.toml"
    text = spec.read_text()
    assert text.count("[observation.policy.base_lin_vel]\nscale = 2.0\nnoise = 0.0\norder = 10\n") == 1
    spec.write_text(text.replace("order = 10\n", "order = 10\nenabled = false\n", 1))
    rehash(entry, "spec.toml")  # the hashes agree: only the layouts tell the card's spec from its weights
    line = one_error_line(lapp("eval", "zoo:plane-walk", "--episodes", "1", zoo_dir=tmp_path / "zoo"))
    policy = entry / "checkpoints" / "000300" / "policy.pt"
    assert line.startswith(f"error: {policy}: does not fit {spec}: the policy's actor takes 48 observation values")
    assert "the spec lays out observation.policy base_ang_vel 3" in line and "(45 values)" in line


@pytest.mark.e2e
def test_a_zoo_entry_is_never_resumed_or_written() -> None:
    line = one_error_line(lapp("train", "--resume", "zoo:plane-walk"))
    assert "zoo:plane-walk: is a pretrained policy, not a run" in line
    assert "lapp train TASK --init-from zoo:plane-walk" in line


# --- zoo:NAME wherever a run goes ---------------------------------------------------------------------------

@pytest.mark.e2e
def test_play_a_zoo_policy_writes_frames(tmp_path: Path) -> None:
    import numpy as np
    from PIL import Image

    frames = tmp_path / "frames"
    out = lapp("play", "zoo:plane-walk", "--frames", str(frames), "--seconds", "1", "--fps", "10",
               "--width", "64", "--height", "48", "--command", "1.0")
    assert out.returncode == 0, out.stderr
    assert "of plane checkpoint 300" in out.stdout and "fell" not in out.stdout
    files = sorted(frames.glob("frame_*.png"))
    assert len(files) == 1 + 10  # the start, then every fifth policy step of 50
    shots = [np.asarray(Image.open(f).convert("RGB"), dtype=np.int16) for f in files]
    assert all(s.shape == (48, 64, 3) and s.std() > 10 for s in shots)
    assert np.abs(shots[0] - shots[-1]).mean() > 1.0  # it moved


@pytest.mark.e2e
def test_eval_and_export_of_a_zoo_entry_name_it_and_write_outside_it(tmp_path: Path) -> None:
    before = {p: p.stat().st_mtime_ns for p in (ZOO / "plane-walk").rglob("*")}
    out = lapp("eval", "zoo:plane-walk", "--episodes", "1", "--command", "1.0", "--metric", "fall_rate", "--json",
               cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["run"] == "zoo:plane-walk" and result["checkpoint"] == 300
    assert result["metrics"]["fall_rate"]["mean"] == 0.0
    out = lapp("export", "zoo:plane-walk", cwd=tmp_path)  # default output: under ./runs/zoo, not the entry
    assert out.returncode == 0, out.stderr
    model = tmp_path / "runs" / "zoo" / "plane-walk" / "export" / "policy_000300.onnx"
    assert model.is_file() and json.loads(model.with_name(model.name + ".json").read_text())["run"] == \
        "zoo:plane-walk"
    assert {p: p.stat().st_mtime_ns for p in (ZOO / "plane-walk").rglob("*")} == before


@pytest.mark.e2e
def test_train_init_from_a_zoo_entry_starts_from_its_weights_and_records_it(tmp_path: Path) -> None:
    from lapp_cli.io import load_tensors

    sets = [s for s in SMALL if not s.startswith(("ppo.actor_hidden", "ppo.critic_hidden", "train."))]
    args = [arg for item in sets for arg in ("--set", item)]
    out = lapp("train", "plane", "--init-from", "zoo:plane-walk", "--iterations", "1", "--set",
               "train.save_interval=1", "--run-dir", str(tmp_path / "runs"), *args)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "initialised the actor (a fresh critic) from zoo:plane-walk:300" in out.stdout
    (run_path,) = (tmp_path / "runs" / "plane").iterdir()
    run = RunDir(run_path)
    assert load_task(run.spec_file, from_run=True).train.init_from == "zoo:plane-walk:300"
    new = load_tensors(run.checkpoint(1) / "policy.pt", "policy")["actor_state_dict"]
    zoo = load_tensors(ZOO / "plane-walk" / "checkpoints" / "000300" / "policy.pt", "policy")["actor_state_dict"]
    # one PPO update moved the weights a little from the zoo's, not from a fresh initialisation
    assert all((new[k] - v).abs().max() < 0.1 for k, v in zoo.items() if k.startswith("mlp."))


# --- lapp zoo add -------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> RunDir:
    from lapp_cli.training.loop import Trainer
    from lapp_cli.training.run import _new_run

    root = tmp_path_factory.mktemp("zooruns")
    spec = load_task(TASKS / "plane.toml", [*SMALL, "train.iterations=2", "train.save_interval=1",
                                            "sim.episode_length_s=1.0", "ppo.empirical_normalization=true",
                                            f"train.run_dir={str(root)!r}"])
    trainer = Trainer(spec, _new_run(spec), log=lambda _msg: None)
    trainer.train()
    return trainer.run


ADD = ["--trained-with", "lapp train plane --iterations 2", "--machine", "a test machine", "--episodes", "2",
       "--claim-episodes", "1", "--metric", "fall_rate", "--command", "0.5"]


@pytest.mark.e2e
@pytest.mark.xdist_group("zoo_tiny_run")
def test_zoo_add_makes_an_entry_from_a_run_checkpoint(tiny_run: RunDir, tmp_path: Path) -> None:
    import torch

    from lapp_cli.io import load_tensors
    from lapp_cli.zoo.entries import read_card

    zoo = tmp_path / "zoo"
    out = lapp("zoo", "add", str(tiny_run.path), "--name", "tiny", "--checkpoint", "1", "--zoo-dir", str(zoo),
               "--claim", "episode_length>=0.5", *ADD)
    assert out.returncode == 0, out.stdout + out.stderr
    entry = zoo / "tiny"
    assert sorted(p.relative_to(entry).as_posix() for p in entry.rglob("*") if p.is_file()) == [
        "card.toml", "checkpoints/000001/meta.json", "checkpoints/000001/policy.pt", "eval.json", "latest",
        "prompts/plane.md", "spec.toml"]
    card = read_card(entry / "card.toml")
    meta = json.loads((tiny_run.checkpoint(1) / "meta.json").read_text())
    assert card.training.iterations == 1 and card.training.env_steps == meta["env_steps"]
    assert card.training.seed == 0 and card.training.num_envs == 16 and card.training.machine == "a test machine"
    assert card.training.command == "lapp train plane --iterations 2" and card.training.wall_clock_s > 0
    assert card.claim.bounds["episode_length"].min == 0.5 and card.claim.episodes == 1
    assert (entry / "spec.toml").read_bytes() == tiny_run.spec_file.read_bytes()
    for rel, digest in card.files.items():
        assert hashlib.sha256((entry / rel).read_bytes()).hexdigest() == digest, rel
    source = load_tensors(tiny_run.checkpoint(1) / "policy.pt", "policy")
    shipped = load_tensors(entry / card.policy.file, "policy")
    assert "optimizer_state_dict" in source and set(shipped) == {"actor_state_dict", "critic_state_dict", "iter"}
    assert any(k.startswith("obs_normalizer.") for k in shipped["actor_state_dict"])  # normalisation is on
    for part in ("actor_state_dict", "critic_state_dict"):
        assert shipped[part].keys() == source[part].keys()
        assert all(torch.equal(shipped[part][k], v) for k, v in source[part].items())
    # the card's evaluation is what `lapp eval` says of the written entry
    again = lapp("eval", "zoo:tiny", "--episodes", "2", "--metric", "fall_rate", "--command", "0.5", "--json",
                 zoo_dir=zoo)
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout) == json.loads((entry / "eval.json").read_text())
    assert not [p for p in zoo.iterdir() if p.name.startswith(".")]  # no staging folder left
    line = one_error_line(lapp("zoo", "add", str(tiny_run.path), "--name", "tiny", "--zoo-dir", str(zoo),
                               "--claim", "fall_rate<=1", *ADD))
    assert f"{entry}: --name: exists already; give --force to replace it" in line


@pytest.mark.e2e
@pytest.mark.xdist_group("zoo_tiny_run")
def test_zoo_add_refuses_a_claim_its_evaluation_does_not_bear_out(tiny_run: RunDir, tmp_path: Path) -> None:
    zoo = tmp_path / "zoo"
    out = lapp("zoo", "add", str(tiny_run.path), "--name", "tiny", "--zoo-dir", str(zoo), "--claim",
               "episode_length>=5", *ADD)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    (line,) = out.stderr.splitlines()  # stdout has the progress lines
    assert line.startswith("error: --claim: the evaluation does not bear the claim out: 2 episodes: "
                           "episode_length is 1, the claim says >= 5"), line
    assert not zoo.exists() or not list(zoo.iterdir())  # nothing written, no staging folder left


@pytest.mark.e2e
@pytest.mark.xdist_group("zoo_tiny_run")
def test_zoo_add_refuses_a_run_whose_task_imports_plugins(tiny_run: RunDir, tmp_path: Path) -> None:
    from tests.conftest import GAIT_TERMS

    copy = tmp_path / "run"
    shutil.copytree(tiny_run.path, copy)
    (tmp_path / "gait_terms.py").write_text(GAIT_TERMS)
    spec = copy / "spec.toml"
    text = spec.read_text()
    assert text.count("plugins = []") == 1
    spec.write_text(text.replace("plugins = []", f"plugins = [{str(tmp_path / 'gait_terms.py')!r}]"))
    out = subprocess.run([LAPP, "zoo", "add", str(copy), "--name", "tiny", "--zoo-dir", str(tmp_path / "zoo"),
                          "--claim", "fall_rate<=1", *ADD], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "LAPP_TRUST_PLUGINS": "1"})
    line = one_error_line(out)
    assert line == (f"error: {spec}: task.plugins: a zoo entry is data only: a run whose task imports Python "
                    "plug-ins (gait_terms.py) cannot be one")
    assert not (tmp_path / "zoo").exists()


@pytest.mark.unit
@pytest.mark.parametrize(("claims", "expected"), [
    ([], "--claim: give at least one claim"),
    (["velocity_error<0.1"], "--claim: expected METRIC<=NUMBER or METRIC>=NUMBER, not 'velocity_error<0.1'"),
    (["fall_rate<=none"], "expected METRIC<=NUMBER"),
])
def test_a_malformed_claim_is_one_clear_error(claims: list[str], expected: str) -> None:
    from lapp_cli.spec import SpecError
    from lapp_cli.zoo.add import parse_claims

    with pytest.raises(SpecError) as info:
        parse_claims(claims)
    assert expected in str(info.value)
    bounds = parse_claims(["touchdown_rate_FL>=1.5", "touchdown_rate_FL<=4", "fall_rate<=0"])
    assert (bounds["touchdown_rate_FL"].min, bounds["touchdown_rate_FL"].max) == (1.5, 4.0)
    assert bounds["fall_rate"].max == 0.0 and bounds["fall_rate"].min is None


@pytest.mark.e2e
def test_the_zoo_commands_import_no_torch() -> None:
    code = ("import sys\nfrom typer.testing import CliRunner\nfrom lapp_cli.cli import app\n"
            "for args in (['--help'], ['zoo', 'list'], ['zoo', 'show', 'plane-walk']):\n"
            "    result = CliRunner().invoke(app, args)\n"
            "    assert result.exit_code == 0, (args, result.output)\n"
            "assert 'plane-walk' in result.output\n"
            "assert 'torch' not in sys.modules, 'torch imported'\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
