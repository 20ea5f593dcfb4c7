"""Secrets in task specs: which keys and values are secret, redaction of saved specs and URLs, what an error
may echo, and the check that a resumed run does not send a redacted value.

Run folders hold the resolved spec; it must never hold a credential (issue: a key inside ``llm.api_base``).
"""

from __future__ import annotations

import re
from typing import Any
from urllib.parse import unquote_plus, urlsplit, urlunsplit

from lapp_cli.spec.errors import SpecError
from lapp_cli.spec.models import TaskSpec

REDACTED = "<redacted>"
# Keys whose values are secrets wherever they appear (llm.extra.api_key, a URL's ?api-key=, ?sig=, ...);
# *_env keys only name a variable.  Matched on the snake_case form, so apiKey and X-Amz-Signature count too.
SECRET_KEY = re.compile(r"(^|[_.-])(api[_-]?key|apikey|key|secret|password|passwd|pwd|token|sig|signature|auth|"
                        r"authorization|bearer|credentials?)$", re.IGNORECASE)
# Values that look like a credential whatever key they sit under (a key pasted into the wrong field).
SECRET_VALUE = re.compile(r"^(sk|pk|rk)[-_]|^(xox[abpr]|ghp|gho|github_pat|glpat|hf|AKIA|AIza)[-_A-Z0-9]")
Loc = tuple[Any, ...]


def is_secret_key(name: str) -> bool:
    return bool(SECRET_KEY.search(re.sub(r"(?<=[a-z0-9])(?=[A-Z])", "_", str(name))))


def looks_secret(value: str) -> bool:
    """A string that may be a credential: a known key prefix, or a long run of letters and digits."""
    long_token = len(value) >= 32 and re.fullmatch(r"[A-Za-z0-9_\-+/=]+", value) is not None \
        and re.search(r"\d", value) is not None and re.search(r"[A-Za-z]", value) is not None
    return bool(SECRET_VALUE.search(value)) or long_token


def redact_url(text: str) -> str:
    """``text`` with a URL's user:password and the values of secret-looking query (and fragment) parameters
    replaced by ``<redacted>``; scheme, host, port and path are kept.  Not a URL: unchanged."""
    try:
        parts = urlsplit(text)
    except ValueError:  # e.g. an unbalanced '[' in the host
        return REDACTED if "@" in text else text
    if not parts.scheme or not parts.netloc:
        return text
    netloc = parts.netloc
    if "@" in netloc:  # a user name alone is often a token (https://TOKEN@host): both go
        netloc = f"{REDACTED}@{netloc.rsplit('@', 1)[1]}"

    def params(query: str) -> str:
        out = []
        for pair in re.split(r"([&;])", query):
            name, eq, value = pair.partition("=")
            out.append(f"{name}={REDACTED}" if eq and value and is_secret_key(unquote_plus(name)) else pair)
        return "".join(out)

    return urlunsplit((parts.scheme, netloc, parts.path, params(parts.query), params(parts.fragment)))


def redact(value: Any) -> Any:
    """A copy with any value under a secret-looking key replaced, and credentials cut out of every URL
    (run directories store this; ``tasks show --resolved`` prints it)."""
    if isinstance(value, dict):
        return {k: (REDACTED if is_secret_key(k) else redact(v)) for k, v in value.items()}
    if isinstance(value, list):
        return [redact(v) for v in value]
    if isinstance(value, str) and "://" in value:
        return redact_url(value)
    return value


def _never_shown(loc: Loc) -> bool:
    """Keys whose rejected value an error must not echo: anything secret-like, the URL, the extra parameters."""
    names = [str(p) for p in loc if isinstance(p, str)]
    return any(is_secret_key(n) for n in names) or names[:2] in (["llm", "api_base"], ["llm", "api_key_env"],
                                                                  ["llm", "extra"])


def shown_value(loc: Loc, value: Any) -> str:
    """`` (got X)`` for an error message, or '' where X may be a secret (or is a whole table)."""
    if isinstance(value, dict) or _never_shown(loc):
        return ""
    value = redact(value)
    if isinstance(value, str) and looks_secret(value):
        return ""
    if isinstance(value, list) and any(isinstance(v, str) and looks_secret(v) for v in value):
        return ""
    return f" (got {value!r})"


def redacted_keys(spec: TaskSpec) -> list[str]:
    """Dotted keys under ``[llm]`` whose value holds ``<redacted>``: a resolved spec (a run's spec.toml)
    reloaded, its credentials cut out.  Sending them would send the marker to the server."""
    found: list[str] = []

    def walk(value: Any, key: str) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                walk(v, f"{key}.{k}")
        elif isinstance(value, list):
            for i, v in enumerate(value):
                walk(v, f"{key}[{i}]")
        elif isinstance(value, str) and REDACTED in value:
            found.append(key)

    walk(spec.llm.model_dump(mode="json"), "llm")
    return found


def check_sendable(spec: TaskSpec) -> None:
    """Raise one line per ``[llm]`` value that lost its credential to redaction.  Call before an LLM request
    (loading such a spec is fine: eval, play and export never talk to the LLM)."""
    keys = redacted_keys(spec)
    if keys:
        file = spec.source_file
        raise SpecError.many([SpecError(file, key, "holds a credential that was redacted when the spec was "
                                        f"saved; give it again (--set {key}=...) or keep credentials in the "
                                        "environment (llm.api_key_env names the variable)") for key in keys])
