"""Secrets in task specs: never accepted as a variable name, redacted wherever a spec is shown or saved, never
echoed in an error, and a redacted spec refuses to send the marker."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from lapp_cli.spec import SpecError, resolved_dict
from lapp_cli.spec.loader import dumps_toml
from lapp_cli.spec.secrets import check_sendable
from lapp_cli.validate import load_task
from tests.conftest import LAPP, TASKS
from tests.conftest import run_lapp as lapp
from tests.conftest import write_file as write


@pytest.mark.unit
def test_api_key_is_never_accepted_as_the_variable_name(task_dir: Path) -> None:
    path = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[llm]\n'
                 'api_key_env = "sk-abcdefghijklmnop"\n')
    with pytest.raises(SpecError, match="NAME of an environment variable"):
        load_task(path)


@pytest.mark.unit
def test_resolved_spec_round_trips_and_redacts_secrets(tmp_path: Path) -> None:
    spec = load_task(TASKS / "bounding.toml", ["llm.extra={api_key = 'hunter2', top_p = 0.9}"])
    text = dumps_toml(spec)
    assert "hunter2" not in text and "<redacted>" in text
    assert resolved_dict(spec)["llm"]["extra"]["top_p"] == 0.9
    # The resolved spec is itself a valid, complete task file.
    out = write(tmp_path / "resolved.toml", text)
    (tmp_path / "prompts").mkdir()
    (tmp_path / "prompts" / "bounding.md").write_text("{{variables}}")
    again = load_task(out)
    assert again.model_dump(exclude={"llm", "task"}) == spec.model_dump(exclude={"llm", "task"})
    assert again.task.name == spec.task.name and again.task.extends is None


URL = "https://user:PASS1@llm.example.com:8443/v1?api-key=QKEY2&model=m&X-Amz-Signature=SIG3#access_token=FRAG4"


@pytest.mark.e2e
def test_credentials_in_api_base_are_redacted_everywhere_a_spec_is_shown() -> None:
    spec = load_task(TASKS / "plane.toml", [f"llm.api_base={URL}", "llm.extra={headers = {apiKey = 'HDR5'}}"])
    assert spec.llm.api_base == URL  # the run itself uses the real URL
    text = dumps_toml(spec)
    assert not any(s in text for s in ("PASS1", "QKEY2", "SIG3", "FRAG4", "HDR5", "user")), text
    assert ('api_base = "https://<redacted>@llm.example.com:8443/v1?api-key=<redacted>&model=m'
            '&X-Amz-Signature=<redacted>#access_token=<redacted>"') in text
    out = subprocess.run([LAPP, "tasks", "show", "plane", "--resolved", "--set", f"llm.api_base={URL}"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "llm.example.com:8443/v1" in out.stdout
    assert not any(s in out.stdout for s in ("PASS1", "QKEY2", "SIG3", "FRAG4"))
    plain = "http://127.0.0.1:8000/v1?model=m"  # nothing secret: unchanged
    assert resolved_dict(load_task(TASKS / "plane.toml", [f"llm.api_base={plain}"]))["llm"]["api_base"] == plain
    for path in TASKS.glob("*.toml"):  # no ordinary key is taken for a secret
        assert "<redacted>" not in dumps_toml(load_task(path)), path


@pytest.mark.unit
def test_a_redacted_spec_reloads_but_refuses_to_send_the_marker(tmp_path: Path) -> None:
    """A run's spec.toml has no credential: eval/play/export reload it; an LLM request must not go out with
    '<redacted>' in it, so check_sendable names every such key in one line each."""
    spec = load_task(TASKS / "plane.toml", [f"llm.api_base={URL}", "llm.extra={api_key = 'hunter2'}"])
    (tmp_path / "prompts").mkdir()
    (tmp_path / "prompts" / "plane.md").write_text("{{variables}}")
    again = load_task(write(tmp_path / "spec.toml", dumps_toml(spec)))
    with pytest.raises(SpecError) as err:
        check_sendable(again)
    assert [p.key for p in err.value.problems] == ["llm.api_base", "llm.extra.api_key"]
    assert "redacted when the spec was saved" in err.value.problems[0].message
    check_sendable(spec)  # the original spec holds the credential: nothing to say
    check_sendable(load_task(tmp_path / "spec.toml", [f"llm.api_base={URL}", "llm.extra={}"]))


SECRET = "sk-live-0123456789abcdefSECRET"


# --- secrets --------------------------------------------------------------------------------------------


@pytest.mark.e2e
def test_rejected_secret_values_are_never_echoed(task_dir: Path) -> None:
    path = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[llm]\n'
                 f'api_key_env = "{SECRET}"\nextra = "{SECRET}"\napi_base = ["https://me:{SECRET}@h/v1"]\n'
                 f'[sim]\nrobot = 5\nbackend = ["{SECRET}"]\n')
    out = lapp("tasks", "validate", str(path))
    assert out.returncode == 2 and out.stderr.count("error: ") == 5, out.stderr
    assert "llm.api_key_env" in out.stderr and "llm.extra" in out.stderr and "llm.api_base" in out.stderr
    assert "(got 5)" in out.stderr  # values that are not secrets are still shown
    assert "0123456789" not in out.stderr + out.stdout


@pytest.mark.e2e
def test_set_errors_never_echo_the_value() -> None:
    url = f"https://me:{SECRET}@host/v1?api-key={SECRET}"
    out = lapp("tasks", "show", "plane", "--set", f".api_base={url}", "--set", f'llm.api_base=["{url}"]',
               "--set", SECRET, "--set", f"llm.api_key_env={SECRET}")
    assert out.returncode == 2 and out.stderr.count("error: ") == 4, out.stderr
    assert "0123456789" not in out.stderr + out.stdout and "Traceback" not in out.stderr
