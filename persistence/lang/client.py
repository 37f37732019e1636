"""A small async client for OpenAI-compatible chat-completions servers (vLLM, Ollama, hosted APIs).

Only what the language prior needs: ``GET {base}/models`` to check the model name, and
``POST {base}/chat/completions`` with text and base64 JPEG data-URL image parts. Transient
failures (HTTP 5xx/429, timeouts, dropped connections) are retried with exponential back-off;
4xx answers that no retry can fix end the run with one clear line.

The API key travels only in the ``Authorization`` header: it is not part of any message, error,
repr or log line.
"""
from __future__ import annotations

import asyncio
import base64
import os
import time
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import httpx

__all__ = [
    "ChatClient",
    "ChatResult",
    "ClientConfig",
    "FatalRequestError",
    "LangError",
    "ModelNotFoundError",
    "RequestFailedError",
    "ServerUnreachableError",
    "api_key_from_env",
    "image_part",
    "jpeg_data_url",
    "text_part",
    "user_message",
]

API_KEY_ENV = ("PRESIST_API_KEY", "OPENAI_API_KEY")


class LangError(RuntimeError):
    """Base of the language-prior client errors; the message is one line meant for the user."""


class ServerUnreachableError(LangError):
    """No HTTP answer from the server (connection refused, DNS, timeouts on every try)."""


class ModelNotFoundError(LangError):
    """The server answered but does not serve the requested model."""

    def __init__(self, message: str, available: list[str] | None = None):
        super().__init__(message)
        self.available = available or []


class FatalRequestError(LangError):
    """An answer that every further request would get too (401/403/404): stop the whole run."""

    def __init__(self, message: str, status: int | None = None):
        super().__init__(message)
        self.status = status


class RequestFailedError(LangError):
    """One request failed for good (retries exhausted or a non-retryable 4xx such as 400)."""

    def __init__(self, message: str, status: int | None = None, attempts: int = 1):
        super().__init__(message)
        self.status = status
        self.attempts = attempts


def api_key_from_env(environ: dict[str, str] | None = None) -> str | None:
    """``PRESIST_API_KEY``, else ``OPENAI_API_KEY``, else None (local servers need none)."""
    env = os.environ if environ is None else environ
    for name in API_KEY_ENV:
        v = env.get(name, "").strip()
        if v:
            return v
    return None


def _redact_url(url: str) -> str:
    """The URL without any user:password part, for messages."""
    parts = urlsplit(url)
    if parts.username or parts.password:
        host = parts.hostname or ""
        if parts.port:
            host += f":{parts.port}"
        parts = parts._replace(netloc=host)
    return urlunsplit(parts)


def jpeg_data_url(jpeg: bytes) -> str:
    return "data:image/jpeg;base64," + base64.b64encode(jpeg).decode("ascii")


def text_part(text: str) -> dict[str, Any]:
    return {"type": "text", "text": text}


def image_part(data_url: str) -> dict[str, Any]:
    return {"type": "image_url", "image_url": {"url": data_url}}


def user_message(text: str, image_urls: list[str] | tuple[str, ...] = ()) -> dict[str, Any]:
    """A user turn; text only as a plain string (every server accepts that), else content parts."""
    if not image_urls:
        return {"role": "user", "content": text}
    return {"role": "user", "content": [text_part(text), *(image_part(u) for u in image_urls)]}


@dataclass
class ClientConfig:
    base_url: str  # API base, e.g. http://127.0.0.1:8000/v1 (vLLM) or http://127.0.0.1:11434/v1 (Ollama)
    model: str
    api_key: str | None = field(default=None, repr=False)
    timeout_s: float = 120.0  # per request (read); connecting gets min(10 s, this)
    retries: int = 3  # extra tries after a 5xx / 429 / timeout / dropped connection
    retry_base_delay_s: float = 1.0  # back-off: base * 2**i, capped below
    retry_max_delay_s: float = 30.0
    max_connections: int = 8
    trust_env: bool = True  # honour HTTP(S)_PROXY / NO_PROXY like other clients

    def __post_init__(self) -> None:
        if not self.base_url or not self.base_url.startswith(("http://", "https://")):
            raise ValueError(
                f"endpoint {self.base_url!r}: expected an http(s) API base such as http://127.0.0.1:8000/v1"
            )
        if not self.model:
            raise ValueError("model: a model name is required (e.g. google/gemma-3-12b-it or gemma3:12b)")
        if self.retries < 0 or self.timeout_s <= 0 or self.retry_base_delay_s < 0:
            raise ValueError("client: need retries >= 0, timeout_s > 0, retry_base_delay_s >= 0")
        self.base_url = self.base_url.rstrip("/")


@dataclass
class ChatResult:
    text: str
    request_s: float  # wall time of the successful try
    attempts: int  # HTTP tries it took (1 = no retry)
    finish_reason: str | None = None
    usage: dict[str, int] = field(default_factory=dict)


def _server_message(resp: httpx.Response) -> str:
    """The error text a server put in its body (OpenAI, vLLM and Ollama shapes), one line, short."""
    try:
        doc = resp.json()
    except ValueError:
        doc = None
    msg: Any = None
    if isinstance(doc, dict):
        err = doc.get("error", doc.get("detail", doc.get("message")))
        msg = err.get("message") if isinstance(err, dict) else err
    if not msg:
        msg = resp.text
    msg = " ".join(str(msg).split())
    return msg[:300] + ("…" if len(msg) > 300 else "")


class ChatClient:
    """Async chat-completions client; use as ``async with ChatClient(cfg) as c: await c.chat(...)``."""

    def __init__(self, config: ClientConfig):
        self.config = config
        self.url = _redact_url(config.base_url)
        headers = {"Accept": "application/json"}
        if config.api_key:
            headers["Authorization"] = f"Bearer {config.api_key}"
        self._http = httpx.AsyncClient(
            base_url=config.base_url,
            headers=headers,
            timeout=httpx.Timeout(config.timeout_s, connect=min(10.0, config.timeout_s)),
            limits=httpx.Limits(
                max_connections=max(1, config.max_connections),
                max_keepalive_connections=max(1, config.max_connections),
            ),
            trust_env=config.trust_env,
        )
        self.requests_sent = 0  # HTTP requests, every try counted
        self.retries_done = 0

    def __repr__(self) -> str:
        return f"ChatClient(url={self.url!r}, model={self.config.model!r})"

    async def __aenter__(self) -> "ChatClient":
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    def _delay(self, attempt: int, resp: httpx.Response | None) -> float:
        d = min(self.config.retry_base_delay_s * (2**attempt), self.config.retry_max_delay_s)
        if resp is not None and resp.status_code == 429:
            try:  # a server that says when to come back is right more often than our guess
                d = max(d, min(float(resp.headers.get("retry-after", "")), self.config.retry_max_delay_s))
            except ValueError:
                pass
        return d

    async def _send(self, method: str, path: str, what: str, json: Any = None) -> tuple[httpx.Response, float, int]:
        """One logical request with retries; returns the final response (any status < 500 except 429)."""
        tries = self.config.retries + 1
        last_exc: Exception | None = None
        last_resp: httpx.Response | None = None
        for attempt in range(tries):
            if attempt:
                self.retries_done += 1
                await asyncio.sleep(self._delay(attempt - 1, last_resp))
            t0 = time.perf_counter()
            self.requests_sent += 1
            try:
                resp = await self._http.request(method, path, json=json)
            except httpx.TimeoutException as e:
                last_exc, last_resp = e, None
                continue
            except httpx.TransportError as e:  # refused, reset, DNS
                last_exc, last_resp = e, None
                continue
            elapsed = time.perf_counter() - t0
            if resp.status_code >= 500 or resp.status_code == 429:
                last_exc, last_resp = None, resp
                continue
            return resp, elapsed, attempt + 1
        if last_resp is not None:
            raise RequestFailedError(
                f"{what}: HTTP {last_resp.status_code} after {tries} tries: {_server_message(last_resp)}",
                status=last_resp.status_code,
                attempts=tries,
            )
        assert last_exc is not None
        if isinstance(last_exc, httpx.TimeoutException):
            kind = "connect timeout" if isinstance(last_exc, httpx.ConnectTimeout) else "timed out"
            raise RequestFailedError(
                f"{what}: {kind} after {tries} tries ({self.config.timeout_s:g} s each; raise --timeout "
                "for slow models)",
                attempts=tries,
            )
        reason = " ".join(str(last_exc).split()) or type(last_exc).__name__
        raise ServerUnreachableError(
            f"cannot reach the server at {self.url} ({reason}) after {tries} tries; is vLLM/Ollama running "
            "and is --endpoint the API base (e.g. http://127.0.0.1:8000/v1)?"
        )

    async def list_models(self) -> list[str] | None:
        """Model ids from ``GET {base}/models``, or None when the server has no such route."""
        try:
            resp, _, _ = await self._send("GET", "/models", f"GET {self.url}/models")
        except RequestFailedError as e:
            if e.status is None:  # timeouts only: nobody is answering
                raise ServerUnreachableError(f"the server at {self.url} does not answer: {e}") from None
            raise
        if resp.status_code in (404, 405, 501):
            return None
        if resp.status_code in (401, 403):
            raise FatalRequestError(
                f"the server at {self.url} refused the API key (HTTP {resp.status_code}: "
                f"{_server_message(resp)}); set PRESIST_API_KEY or OPENAI_API_KEY",
                status=resp.status_code,
            )
        if resp.status_code >= 400:
            raise FatalRequestError(
                f"GET {self.url}/models: HTTP {resp.status_code}: {_server_message(resp)}", status=resp.status_code
            )
        try:
            data = resp.json()["data"]
            return [str(m["id"]) for m in data]
        except (ValueError, KeyError, TypeError):
            raise FatalRequestError(
                f"GET {self.url}/models did not return an OpenAI model list ({{\"data\": [{{\"id\": ...}}]}}); "
                "is --endpoint the API base of an OpenAI-compatible server?"
            ) from None

    async def check_model(self) -> list[str] | None:
        """Raise ModelNotFoundError unless the server lists the model (or cannot list at all)."""
        models = await self.list_models()
        # Ollama lists "gemma3:latest" but serves it as "gemma3" too.
        if models is not None and self.config.model not in models and f"{self.config.model}:latest" not in models:
            shown = ", ".join(models[:20]) + (f", … ({len(models)} in all)" if len(models) > 20 else "")
            raise ModelNotFoundError(
                f"model {self.config.model!r} is not served at {self.url}; available: {shown or '(none)'}",
                available=models,
            )
        return models

    async def chat(
        self,
        messages: list[dict[str, Any]],
        *,
        temperature: float = 0.0,
        max_tokens: int = 512,
        extra_body: dict[str, Any] | None = None,
    ) -> ChatResult:
        body: dict[str, Any] = {
            "model": self.config.model,
            "messages": messages,
            "temperature": temperature,
            "max_tokens": max_tokens,
            "stream": False,
            **(extra_body or {}),
        }
        what = f"POST {self.url}/chat/completions"
        resp, elapsed, attempts = await self._send("POST", "/chat/completions", what, json=body)
        if resp.status_code in (401, 403):
            raise FatalRequestError(
                f"the server at {self.url} refused the request (HTTP {resp.status_code}: "
                f"{_server_message(resp)}); set PRESIST_API_KEY or OPENAI_API_KEY",
                status=resp.status_code,
            )
        if resp.status_code == 404:
            raise FatalRequestError(
                f"{what}: HTTP 404: {_server_message(resp)} (unknown model {self.config.model!r}, or --endpoint "
                "is not the API base such as http://127.0.0.1:8000/v1)",
                status=404,
            )
        if resp.status_code >= 400:
            raise RequestFailedError(f"{what}: HTTP {resp.status_code}: {_server_message(resp)}",
                                     status=resp.status_code, attempts=attempts)
        try:
            doc = resp.json()
            choice = doc["choices"][0]
            text = choice["message"].get("content")
        except (ValueError, KeyError, IndexError, TypeError, AttributeError):
            raise RequestFailedError(
                f"{what}: not a chat-completions answer (no choices[0].message): {resp.text[:200]!r}",
                status=resp.status_code,
                attempts=attempts,
            ) from None
        if isinstance(text, list):  # some servers return content parts
            text = "".join(p.get("text", "") for p in text if isinstance(p, dict))
        usage = doc.get("usage") if isinstance(doc.get("usage"), dict) else {}
        return ChatResult(
            text=text or "",
            request_s=elapsed,
            attempts=attempts,
            finish_reason=choice.get("finish_reason"),
            usage={k: int(v) for k, v in usage.items() if isinstance(v, (int, float)) and not isinstance(v, bool)},
        )
