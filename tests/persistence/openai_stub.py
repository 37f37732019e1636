"""A tiny OpenAI-compatible chat-completions server for tests: real HTTP on 127.0.0.1, port 0.

It records every request (method, path, headers, JSON body, receive/finish times) and answers chat
requests with whatever ``responder(request)`` returns: a string (the assistant's text) or a
:class:`Reply` (text, HTTP status, delay, raw body). ``GET /v1/models`` lists ``models``, or
answers 404 when ``models`` is None (a server without the route).
"""
from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any


@dataclass
class Recorded:
    method: str
    path: str
    headers: dict[str, str]  # lower-case names
    body: Any
    t_start: float
    t_end: float = float("nan")

    @property
    def messages(self) -> list[dict[str, Any]]:
        return list((self.body or {}).get("messages", []))

    @property
    def images(self) -> list[str]:
        """Image URLs of every message, in order."""
        out = []
        for m in self.messages:
            if isinstance(m.get("content"), list):
                out += [p["image_url"]["url"] for p in m["content"] if p.get("type") == "image_url"]
        return out

    @property
    def text(self) -> str:
        """All text of all messages, joined."""
        parts = []
        for m in self.messages:
            c = m.get("content")
            if isinstance(c, str):
                parts.append(c)
            elif isinstance(c, list):
                parts += [p["text"] for p in c if p.get("type") == "text"]
        return "\n".join(parts)

    @property
    def first_user_text(self) -> str:
        for m in self.messages:
            if m.get("role") == "user":
                c = m["content"]
                return c if isinstance(c, str) else "\n".join(p["text"] for p in c if p.get("type") == "text")
        return ""

    @property
    def n_assistant(self) -> int:
        return sum(1 for m in self.messages if m.get("role") == "assistant")


@dataclass
class Reply:
    text: str | None = None
    status: int = 200
    delay_s: float = 0.0
    body: Any = None  # overrides the generated body
    usage: dict[str, int] = field(default_factory=lambda: {"prompt_tokens": 100, "completion_tokens": 20})


Responder = Callable[[Recorded], "Reply | str"]


class OpenAIStub:
    def __init__(self, responder: Responder, models: list[str] | None = ("test-model",)):  # type: ignore[assignment]
        self.responder = responder
        self.models = None if models is None else list(models)
        self.requests: list[Recorded] = []
        self._lock = threading.Lock()
        stub = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args: Any) -> None:  # keep test output clean
                pass

            def _send(self, status: int, doc: Any) -> None:
                data = json.dumps(doc).encode()
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (timeout test)

            def _record(self, body: Any) -> Recorded:
                rec = Recorded(self.command, self.path, {k.lower(): v for k, v in self.headers.items()}, body,
                               time.monotonic())
                with stub._lock:
                    stub.requests.append(rec)
                return rec

            def do_GET(self) -> None:
                rec = self._record(None)
                if self.path.rstrip("/") == "/v1/models" and stub.models is not None:
                    self._send(200, {"object": "list", "data": [{"id": m, "object": "model"} for m in stub.models]})
                else:
                    self._send(404, {"error": {"message": f"no route {self.path}"}})
                rec.t_end = time.monotonic()

            def do_POST(self) -> None:
                n = int(self.headers.get("Content-Length", 0))
                raw = self.rfile.read(n)
                try:
                    body = json.loads(raw)
                except ValueError:
                    body = None
                rec = self._record(body)
                if self.path != "/v1/chat/completions" or body is None:
                    self._send(404, {"error": {"message": f"no route {self.path}"}})
                    rec.t_end = time.monotonic()
                    return
                reply = stub.responder(rec)
                if isinstance(reply, str):
                    reply = Reply(reply)
                if reply.delay_s:
                    time.sleep(reply.delay_s)
                if reply.body is not None:
                    doc = reply.body
                elif reply.status != 200:
                    doc = {"error": {"message": f"scripted error {reply.status}", "type": "server_error"}}
                else:
                    doc = {
                        "id": f"chatcmpl-{len(stub.requests)}",
                        "object": "chat.completion",
                        "model": body.get("model"),
                        "choices": [
                            {"index": 0, "message": {"role": "assistant", "content": reply.text},
                             "finish_reason": "stop"}
                        ],
                        "usage": reply.usage,
                    }
                self._send(reply.status, doc)
                rec.t_end = time.monotonic()

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.server.handle_error = lambda request, client_address: None  # type: ignore[method-assign]
        self._thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.server.server_address[1]}/v1"

    @property
    def chat_requests(self) -> list[Recorded]:
        with self._lock:
            return [r for r in self.requests if r.method == "POST"]

    def reset(self) -> None:
        with self._lock:
            self.requests.clear()

    def __enter__(self) -> "OpenAIStub":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.shutdown()
        self.server.server_close()
        self._thread.join(timeout=5)


def free_port() -> int:
    """A port nothing listens on (bound, then closed) – for the unreachable-server case."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
