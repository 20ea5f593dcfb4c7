"""Bad task files: every problem reported, each against the file that holds the key, never a secret, never a
traceback (a seeded fuzz of the shipped tasks included)."""

from __future__ import annotations

import os
import random
import re
import subprocess
import time
from pathlib import Path

import pytest

from lapp_cli.spec import SpecError
from lapp_cli.validate import load_task

from .conftest import LAPP, ROOT, TASKS

SECRET = "sk-live-0123456789abcdefSECRET"


def write(path: Path, text: str | bytes) -> Path:
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


def lapp(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run([LAPP, *args], cwd=cwd, capture_output=True, text=True, timeout=120)


def problems(path: Path, overrides: list[str] | None = None) -> list[tuple[str | None, str | None, str]]:
    with pytest.raises(SpecError) as err:
        load_task(path, overrides)
    return [(p.file, p.key, p.message) for p in err.value.problems]


# --- several problems -----------------------------------------------------------------------------------

def test_every_validation_problem_is_reported_with_its_key(task_dir: Path) -> None:
    path = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[sim]\nnum_envs = 0\nnum_env = 4\n'
                 '[preference]\nbeta = "x"\n[ppo]\nactivation = "swish"\n')
    found = problems(path)
    keys = [key for _, key, _ in found]
    assert keys == ["sim.num_envs", "sim.num_env", "preference.beta", "ppo.activation"], found
    messages = dict((key, msg) for _, key, msg in found)
    assert "(got 0)" in messages["sim.num_envs"] and "did you mean 'num_envs'" in messages["sim.num_env"]
    assert all(file == str(path) for file, _, _ in found)
    out = lapp("tasks", "validate", str(path))
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 4 and "more problem" not in out.stderr
    assert all(line.startswith(f"error: {path}: ") for line in lines) and "Traceback" not in out.stderr


def test_every_name_problem_is_reported(task_dir: Path) -> None:
    path = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n'
                 '[reward]\ntracking_lin_vell = { weight = 1.0 }\n'
                 '[state.predictor]\nbase_lin_vell = { order = 70 }\nfeet_contact = { order = 80 }\n'
                 '[teacher.criteria]\nsync = { metric = "sync_eror", weight = 1.0, order = 60 }\n')
    found = {key: msg for _, key, msg in problems(path)}
    assert set(found) == {"reward.tracking_lin_vell", "state.predictor.base_lin_vell",
                          "state.predictor.feet_contact", "teacher.criteria.sync.metric"}, found
    assert "did you mean 'tracking_lin_vel'" in found["reward.tracking_lin_vell"]
    assert "did you mean 'feet_contacts'" in found["state.predictor.feet_contact"]


def test_bad_overrides_are_reported_with_the_files_problems(task_dir: Path) -> None:
    path = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[preference]\nbeta = "x"\n')
    found = problems(path, ["sim.num_envs=zero", "nokeyvalue", "ppo.lam=2"])
    assert [(f, k) for f, k, _ in found] == [("--set", "nokeyvalue"), ("--set", "sim.num_envs"),
                                             (str(path), "preference.beta"), ("--set", "ppo.lam")]


# --- the file that holds the key ------------------------------------------------------------------------

def test_errors_name_the_file_that_holds_the_key(task_dir: Path) -> None:
    parent = write(task_dir / "parent.toml", '[task]\nname = "parent"\nextends = "plane.toml"\n'
                   '[sim]\nnum_envs = 0\n[sim.solver]\niteration = 4\n[state.llm.command]\ndecimals = "x"\n')
    child = write(task_dir / "child.toml", '[task]\nname = "child"\nextends = "parent.toml"\n'
                  '[sim]\ndt = -1\n[preference]\nbeta = "x"\n')
    plane = write(task_dir / "plane.toml", (TASKS / "plane.toml").read_text().replace(
        "num_envs = ", "num_envs = 4\nbogus_key = 1\n# num_envs = ", 1))
    found = {key: file for file, key, _ in problems(child, ["ppo.lam=2"])}
    assert found == {"sim.num_envs": str(parent), "sim.solver.iteration": str(parent),
                     "state.llm.command.decimals": str(parent),  # the file holding the entry's key
                     "sim.dt": str(child), "preference.beta": str(child),
                     "sim.bogus_key": str(plane),  # the grandparent
                     "ppo.lam": "--set"}
    out = lapp("tasks", "validate", str(child))
    assert out.returncode == 2 and f"error: {parent}: sim.num_envs: " in out.stderr
    assert f"error: {plane}: sim.bogus_key: unknown key" in out.stderr


def test_name_errors_in_a_parent_name_the_parent(task_dir: Path) -> None:
    parent = write(task_dir / "parent.toml", '[task]\nname = "parent"\nextends = "plane.toml"\n'
                   '[reward]\ntracking_lin_vell = { weight = 1.0 }\n')
    child = write(task_dir / "child.toml", '[task]\nname = "child"\nextends = "parent.toml"\n'
                  '[teacher.criteria.sync]\nmetric = "sync_eror"\nweight = 1.0\norder = 60\n')
    found = {key: file for file, key, _ in problems(child)}
    assert found == {"reward.tracking_lin_vell": str(parent), "teacher.criteria.sync.metric": str(child)}


def test_a_replaced_table_belongs_to_the_file_that_replaced_it(task_dir: Path) -> None:
    child = write(task_dir / "child.toml", '[task]\nname = "c"\nextends = "plane.toml"\nreplace = ["reward"]\n'
                  '[reward]\ntracking_lin_vel = { weight = "heavy" }\n')
    assert problems(child)[0][:2] == (str(child), "reward.tracking_lin_vel.weight")


# --- files that are not task files ----------------------------------------------------------------------

@pytest.mark.parametrize(("content", "byte"), [
    (b"\xff\xfe[\x00t\x00", 0xFF),  # UTF-16
    ('[task]\nname = "t"\ndescription = "café"\n'.encode("latin-1"), 0xE9),
])
def test_non_utf8_task_file_is_one_line(tmp_path: Path, content: bytes, byte: int) -> None:
    path = write(tmp_path / "t.toml", content)
    offset = content.index(bytes([byte]))
    [(file, key, message)] = problems(path)
    assert file == str(path) and key is None
    assert message.startswith(f"not UTF-8 text (byte 0x{byte:02x} at offset {offset})")
    out = lapp("tasks", "validate", str(path))
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "Traceback" not in out.stderr
    assert f"error: {path}: not UTF-8 text" in out.stderr


def test_non_utf8_parent_and_template_are_named(task_dir: Path) -> None:
    write(task_dir / "parent.toml", b'[task]\nname = "p\xe9"\n')
    child = write(task_dir / "child.toml", '[task]\nname = "c"\nextends = "parent.toml"\n')
    assert problems(child)[0][0] == str(task_dir / "parent.toml")
    write(task_dir.parent / "prompts" / "bad.md", b"{{variables}}\n\xff\n")
    task = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[prompt]\n'
                 'template = "prompts/bad.md"\n')
    [(file, _, message)] = problems(task)
    assert file == str(task_dir.parent / "prompts" / "bad.md") and message.startswith("not UTF-8 text (byte 0xff")


def test_a_utf8_bom_is_accepted(task_dir: Path) -> None:
    path = write(task_dir / "t.toml", "\ufeff" + (TASKS / "plane.toml").read_text())
    assert load_task(path).task.name == "plane"


def test_a_folder_or_unreadable_file_is_one_line(tmp_path: Path) -> None:
    folder = tmp_path / "dir.toml"
    folder.mkdir()
    assert problems(folder) == [(str(folder), None, "is a folder; expected a task file (TOML)")]
    out = lapp("tasks", "show", str(tmp_path))
    assert out.returncode == 2 and "is a folder" in out.stderr and "Traceback" not in out.stderr
    if os.geteuid() != 0:  # root reads anything
        locked = write(tmp_path / "locked.toml", '[task]\nname = "t"\n')
        locked.chmod(0)
        assert problems(locked) == [(str(locked), None, "cannot read: permission denied")]


# --- secrets --------------------------------------------------------------------------------------------

def test_rejected_secret_values_are_never_echoed(task_dir: Path) -> None:
    path = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[llm]\n'
                 f'api_key_env = "{SECRET}"\nextra = "{SECRET}"\napi_base = ["https://me:{SECRET}@h/v1"]\n'
                 f'[sim]\nrobot = 5\nbackend = ["{SECRET}"]\n')
    out = lapp("tasks", "validate", str(path))
    assert out.returncode == 2 and out.stderr.count("error: ") == 5, out.stderr
    assert "llm.api_key_env" in out.stderr and "llm.extra" in out.stderr and "llm.api_base" in out.stderr
    assert "(got 5)" in out.stderr  # values that are not secrets are still shown
    assert "0123456789" not in out.stderr + out.stdout


def test_set_errors_never_echo_the_value() -> None:
    url = f"https://me:{SECRET}@host/v1?api-key={SECRET}"
    out = lapp("tasks", "show", "plane", "--set", f".api_base={url}", "--set", f'llm.api_base=["{url}"]',
               "--set", SECRET, "--set", f"llm.api_key_env={SECRET}")
    assert out.returncode == 2 and out.stderr.count("error: ") == 4, out.stderr
    assert "0123456789" not in out.stderr + out.stdout and "Traceback" not in out.stderr


# --- the LLM provider -----------------------------------------------------------------------------------

def test_unknown_provider_is_rejected_offline(task_dir: Path) -> None:
    [(file, key, message)] = problems(TASKS / "plane.toml", ["llm.labeller=nosuchprovider/x"])
    assert (file, key) == ("--set", "llm.labeller") and "PROVIDER/MODEL" in message
    [(_, _, message)] = problems(TASKS / "plane.toml", ["llm.labeller=opnai/gpt-4o-mini"])
    assert "did you mean 'openai'" in message
    # An unprefixed name on a custom server fails in litellm too: say how to write it (or name the provider).
    base = ["llm.api_base=http://127.0.0.1:9/v1"]
    [(_, key, message)] = problems(TASKS / "plane.toml", [*base, "llm.labeller=my-local-model"])
    assert key == "llm.labeller" and "openai/MODEL" in message
    for model, more in (("openai/gpt-4o-mini", []), ("anthropic/claude-3-5-haiku-latest", []),
                        ("ollama/llama3.1", []), ("gpt-4o-mini", []), ("replay:labels.npz", []),
                        ("openai/my-local-model", base),
                        ("my-local-model", [*base, "llm.extra={custom_llm_provider = 'openai'}"])):
        assert load_task(TASKS / "plane.toml", [f"llm.labeller={model}", *more]).llm.labeller == model
    path = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[llm]\nlabeller = "nosuch/x"\n')
    out = lapp("tasks", "validate", str(path))
    assert out.returncode == 2 and f"error: {path}: llm.labeller: litellm cannot tell" in out.stderr


# --- fuzz -----------------------------------------------------------------------------------------------

JUNK = ["", "0", "-1", "1e400", "nan", "inf", "true", '"x"', "[]", "[1, 2]", "{}", '{a = 1}', "1979-05-27",
        '"\u00e9\u4e2d\U0001f600"', '"' + "a" * 300 + '"', "[[1], [2]]", '"{{var:nope}}"', "-0.0",
        "99999999999999999999"]


SET_KEYS = ["sim.num_envs", "sim", "sim.terrain.type", "reward.feet_air_time.weight", "prompt.template", "state.llm",
            "teacher.criteria", "llm.extra", "llm.api_base", "task.name", "a.b.c", "preference", ".x", "x..y", ""]


def mutate(text: str, rng: random.Random) -> bytes:
    """One random edit of a task file: bytes deleted, duplicated or replaced, lines dropped or repeated,
    values swapped for other types, random unicode."""
    data = bytearray(text.encode())
    lines = text.splitlines(keepends=True)
    kind = rng.randrange(7)
    if kind == 0 and data:
        i = rng.randrange(len(data))
        del data[i:i + rng.randint(1, 8)]
    elif kind == 1 and data:
        i = rng.randrange(len(data))
        data[i:i] = data[i:i + rng.randint(1, 16)]
    elif kind == 2 and data:
        for _ in range(rng.randint(1, 4)):
            data[rng.randrange(len(data))] = rng.randrange(256)
    elif kind == 3 and lines:
        del lines[rng.randrange(len(lines))]
        data = bytearray("".join(lines).encode())
    elif kind == 4 and lines:
        i = rng.randrange(len(lines))
        lines.insert(rng.randrange(len(lines)), lines[i])
        data = bytearray("".join(lines).encode())
    elif kind == 5:
        values = [m for m in re.finditer(r"(?m)^(\s*[\w.]+\s*=\s*)(.+)$", text)]
        if values:
            m = rng.choice(values)
            data = bytearray((text[:m.start(2)] + rng.choice(JUNK) + text[m.end(2):]).encode())
    else:
        i = rng.randrange(len(text) + 1)
        junk = "".join(chr(rng.choice([rng.randrange(32, 127), rng.randrange(0x80, 0x2FFF),
                                       rng.randrange(0x1F300, 0x1F6FF)])) for _ in range(rng.randint(1, 6)))
        data = bytearray((text[:i] + junk + text[i:]).encode())
    return bytes(data)


def test_fuzzed_task_files_give_a_spec_or_a_spec_error(task_dir: Path) -> None:
    rng = random.Random(20240611)
    sources = sorted(task_dir.glob("*.toml"))
    texts = {p.name: p.read_text() for p in sources}
    outcomes = {"ok": 0, "error": 0}
    end = time.monotonic() + 6.0
    samples: list[Path] = []
    case = 0
    while time.monotonic() < end and case < 400:
        name = rng.choice(sorted(texts))
        text = texts[name]
        content = mutate(text, rng)
        for _ in range(rng.randrange(3)):  # sometimes several edits on top of each other
            content = mutate(content.decode("utf-8", "replace"), rng)
        # A mutated parent is read by its children: write the fuzzed file under its own name sometimes.
        path = task_dir / (name if rng.random() < 0.2 else f"fuzz_{case}.toml")
        path.write_bytes(content)
        overrides = [f"{rng.choice(SET_KEYS)}={rng.choice(JUNK)}" for _ in range(rng.choice([0, 0, 0, 1, 2]))]
        try:
            load_task(path, overrides)
        except SpecError as exc:
            assert exc.lines() and all(line.strip() and "\n" not in line for line in exc.lines())
            outcomes["error"] += 1
            if len(samples) < 6 and rng.random() < 0.3:
                samples.append(path.rename(task_dir / f"sample_{case}.toml"))
        else:
            outcomes["ok"] += 1
        if path.name == name:
            path.write_text(text)  # restore the shipped file for the next case
        case += 1
    assert case >= 50 and outcomes["error"] >= 10 and outcomes["ok"] >= 1, (case, outcomes)
    out = subprocess.run([LAPP, "tasks", "validate", *map(str, samples)], capture_output=True, text=True,
                         timeout=120, cwd=task_dir.parent)
    assert out.returncode in (0, 2) and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert out.stderr.count("error: ") >= len(samples) > 0
