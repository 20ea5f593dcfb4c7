"""A small OpenAI-compatible chat server on 127.0.0.1, for offline tests, benchmarks and trying a setup.

It answers ``POST /v1/chat/completions`` over a real socket.  By default each choice is a valid label
list for the number of pairs in the user message (``Pair N`` lines); ``answer`` changes that, and
``faults`` queues per-request misbehaviour: ``("status", code, headers)``, ``"hang"`` (never answers
until the server closes), ``("reply", text)`` (every choice says ``text``).  Requests and their
Authorization headers are kept in memory only (``requests``, ``authorization``), never written anywhere.

    with LoopbackServer(latency=0.5) as server:
        ...  # llm.labeller = "openai/test-model", llm.api_base = server.url
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

Answer = Callable[[int, int], "list[int] | str"]  # (pairs in the prompt, choice index) -> labels or raw text


def _text(answer: list[int] | str) -> str:
    return answer if isinstance(answer, str) else "[" + ", ".join(map(str, answer)) + "]"


def default_answer(n_pairs: int, choice: int) -> list[int]:
    return [(i + choice) % 2 if choice % 3 else i % 2 for i in range(n_pairs)]


class _QuietServer(ThreadingHTTPServer):
    def handle_error(self, request: Any, client_address: Any) -> None:
        # a client that hung up (a cancelled request, a timeout) is normal here: no traceback on stderr
        import sys

        if not isinstance(sys.exc_info()[1], ConnectionError):
            super().handle_error(request, client_address)


class LoopbackServer:
    def __init__(self, answer: Answer = default_answer, latency: float = 0.0, usage_prompt_tokens: int = 1000,
                 usage_completion_tokens_per_choice: int = 15, usage_cached_tokens: int = 0) -> None:
        self.answer, self.latency = answer, latency
        self.usage = (usage_prompt_tokens, usage_completion_tokens_per_choice)
        self.cached_tokens = usage_cached_tokens  # reported as prompt_tokens_details.cached_tokens, as OpenAI does
        self.faults: deque[Any] = deque()
        self.requests: list[dict[str, Any]] = []
        self.authorization: list[str] = []  # Authorization headers seen (memory only), to check the key was sent
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._httpd = _QuietServer(("127.0.0.1", 0), self._handler())
        self._httpd.daemon_threads = True
        self._thread = threading.Thread(target=self._httpd.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self._httpd.server_address[1]}/v1"

    def __enter__(self) -> LoopbackServer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._closing.set()
        self._httpd.shutdown()
        self._httpd.server_close()

    def _next_fault(self) -> Any:
        with self._lock:
            return self.faults.popleft() if self.faults else None

    def _handler(self) -> type[BaseHTTPRequestHandler]:
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args: Any) -> None:  # keep test output quiet
                pass

            def _send(self, code: int, payload: dict[str, Any], headers: dict[str, str] | None = None) -> None:
                data = json.dumps(payload).encode()
                self.send_response(code)
                self.send_header("content-type", "application/json")
                self.send_header("content-length", str(len(data)))
                for k, v in (headers or {}).items():
                    self.send_header(k, v)
                self.end_headers()
                self.wfile.write(data)

            def do_POST(self) -> None:
                body = json.loads(self.rfile.read(int(self.headers.get("content-length", 0))) or b"{}")
                with server._lock:
                    server.requests.append(body)
                    server.authorization.append(self.headers.get("authorization", ""))
                fault = server._next_fault()
                if fault == "hang":
                    server._closing.wait(60.0)
                    return
                if server.latency:
                    time.sleep(server.latency)
                if isinstance(fault, tuple) and fault[0] == "status":
                    code, headers = fault[1], (fault[2] if len(fault) > 2 else {})
                    self._send(code, {"error": {"message": f"loopback fault {code}", "type": "loopback",
                                                "code": code}}, headers)
                    return
                n = int(body.get("n") or 1)
                user = next((m["content"] for m in reversed(body.get("messages", [])) if m["role"] == "user"), "")
                n_pairs = sum(1 for line in user.splitlines() if line.startswith("Pair "))
                texts = [fault[1] if isinstance(fault, tuple) and fault[0] == "reply"
                         else _text(server.answer(n_pairs, i)) for i in range(n)]
                p_tok, c_tok = server.usage
                self._send(200, {
                    "id": f"loopback-{len(server.requests)}", "object": "chat.completion", "created": int(time.time()),
                    "model": body.get("model", "test-model"),
                    "choices": [{"index": i, "message": {"role": "assistant", "content": t}, "finish_reason": "stop"}
                                for i, t in enumerate(texts)],
                    "usage": {"prompt_tokens": p_tok, "completion_tokens": c_tok * n,
                              "total_tokens": p_tok + c_tok * n,
                              **({"prompt_tokens_details": {"cached_tokens": server.cached_tokens}}
                                 if server.cached_tokens else {})}})

        return Handler
