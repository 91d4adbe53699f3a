"""A client for an OpenAI-compatible chat-completions endpoint, with retries and a disk cache.

The landmark annotation (docs/REFERENCE.md, "Data construction") asks a vision-language model
(the paper: Qwen2.5-VL-72B; here any model served behind ``POST {base}/v1/chat/completions``,
e.g. by vLLM) about frames sent as ``data:image/jpeg;base64,...`` URLs. Standard library only.

- **Retries.** A timeout, a connection error, HTTP 429 or 5xx, or a reply the caller's parser
  rejects (:class:`ReplyError`) is tried again, up to ``retries`` more times, after a wait of
  ``min(backoff_max_s, backoff_s * 2**attempt)`` times a jitter factor drawn from [0.5, 1]
  (a 429's ``Retry-After`` header, capped the same way, wins when longer). Other 4xx codes
  (a wrong model name, a bad key) fail at once: retrying cannot fix them.
- **Cache.** A reply that parsed is stored under the SHA-256 of the request body (model,
  messages with the image bytes, sampling parameters), atomically, in ``cache_dir``; the same
  request later is answered from disk without a request, so an interrupted run resumes without
  paying twice. A reply that never parsed is not cached: a later run asks again.
- **Concurrency** is the caller's thread pool (``settings.concurrency`` workers); this client
  is thread-safe and counts what it did in :class:`ClientStats`.
- **Preflight.** :meth:`VlmClient.preflight` asks ``GET {base}/v1/models`` once before any work:
  an endpoint that cannot be reached, refuses the key or does not serve the configured model is
  one line up front, not a failure per question after the whole dataset was tried. A server
  without that route (404) or with a passing error (5xx) is left to the per-question retries.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import random
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

from urbannav_jax import atomic
from urbannav_jax.config import CurateConfig
from urbannav_jax.errors import UserError

T = TypeVar("T")
CACHE_SCHEMA = "urbannav-vlm-cache/1"


class VlmConfigError(UserError, ValueError):
    """A VLM setting that cannot work (no URL, a missing API key variable)."""


class VlmUnavailable(UserError, RuntimeError):
    """The endpoint cannot answer at all (unreachable, key refused, model not served)."""


class ReplyError(ValueError):
    """A reply that does not say what the prompt asked for (not JSON, a box outside the image...)."""


class VlmFailure(RuntimeError):
    """A request that failed every try; ``reason`` is the last failure, ``attempts`` the tries."""

    def __init__(self, reason: str, attempts: int, reply: str | None = None):
        super().__init__(f"{reason} (after {attempts} tries)")
        self.reason, self.attempts, self.reply = reason, attempts, reply


class _Transient(Exception):
    """A failure worth retrying; ``wait_s`` is a server-requested delay (Retry-After) or None."""

    def __init__(self, reason: str, wait_s: float | None = None):
        super().__init__(reason)
        self.wait_s = wait_s


@dataclass(frozen=True)
class VlmSettings:
    url: str  # base URL, e.g. http://127.0.0.1:8000 (a trailing /v1 is accepted)
    model: str
    api_key: str = ""
    timeout_s: float = 120.0
    retries: int = 4
    backoff_s: float = 1.0
    backoff_max_s: float = 30.0
    max_tokens: int = 512
    temperature: float = 0.0
    concurrency: int = 8

    @property
    def endpoint(self) -> str:
        base = self.url.rstrip("/")
        base = base[: -len("/v1")] if base.endswith("/v1") else base
        return f"{base}/v1/chat/completions"

    @property
    def models_endpoint(self) -> str:
        return self.endpoint[: -len("/chat/completions")] + "/models"

    @classmethod
    def from_config(cls, cfg: CurateConfig, url: str | None = None) -> VlmSettings:
        url = url if url else cfg.vlm_url
        if not url:
            raise VlmConfigError("curate.vlm_url: no VLM endpoint given (pass --vlm URL or set curate.vlm_url)")
        if not url.startswith(("http://", "https://")):
            raise VlmConfigError(f"curate.vlm_url: expected an http:// or https:// URL, got {url!r}")
        key = ""
        if cfg.vlm_api_key_env:
            key = os.environ.get(cfg.vlm_api_key_env, "")
            if not key:
                raise VlmConfigError(f"curate.vlm_api_key_env: environment variable {cfg.vlm_api_key_env} is not set")
        return cls(url=url, model=cfg.vlm_model, api_key=key, timeout_s=cfg.vlm_timeout_s, retries=cfg.vlm_retries,
                   backoff_s=cfg.vlm_backoff_s, backoff_max_s=cfg.vlm_backoff_max_s, max_tokens=cfg.vlm_max_tokens,
                   temperature=cfg.vlm_temperature, concurrency=cfg.vlm_concurrency)


def image_part(jpeg: bytes) -> dict:
    """One image of a user message, as the OpenAI vision API takes it (a base64 data URL)."""
    return {"type": "image_url", "image_url": {"url": "data:image/jpeg;base64," + base64.b64encode(jpeg).decode()}}


def user_message(text: str, jpeg: bytes) -> list[dict]:
    """The messages of a one-image question: the image first, then the text (Qwen2.5-VL's order)."""
    return [{"role": "user", "content": [image_part(jpeg), {"type": "text", "text": text}]}]


def request_body(settings: VlmSettings, messages: list[dict]) -> dict:
    return {"model": settings.model, "messages": messages, "max_tokens": settings.max_tokens,
            "temperature": settings.temperature}


def request_key(body: dict) -> str:
    """SHA-256 of the canonical JSON of a request body: what the cache is keyed by."""
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


class ResponseCache:
    """Replies on disk, one small JSON file a request: ``<dir>/<key[:2]>/<key>.json``."""

    def __init__(self, directory: str | os.PathLike[str]):
        self.directory = Path(directory)

    def _path(self, key: str) -> Path:
        return self.directory / key[:2] / f"{key}.json"

    def get(self, key: str) -> str | None:
        try:
            data = json.loads(self._path(key).read_text(encoding="utf-8"))
        except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
            return None  # absent, or a file from outside atomic writes: ask again
        return data.get("reply") if isinstance(data, dict) and data.get("schema") == CACHE_SCHEMA else None

    def put(self, key: str, reply: str) -> None:
        atomic.write_text(self._path(key), json.dumps({"schema": CACHE_SCHEMA, "reply": reply}))


@dataclass
class ClientStats:
    requests: int = 0  # HTTP requests sent (every try counts)
    cache_hits: int = 0
    retries: int = 0
    failures: int = 0  # questions that failed every try
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def add(self, **counts: int) -> None:
        with self.lock:
            for name, n in counts.items():
                setattr(self, name, getattr(self, name) + n)


def reply_text(raw: bytes) -> str:
    """``choices[0].message.content`` of a chat-completions response; ReplyError when absent."""
    try:
        content = json.loads(raw)["choices"][0]["message"]["content"]
    except (ValueError, KeyError, IndexError, TypeError) as e:
        raise ReplyError(f"response is not a chat completion ({type(e).__name__}: {e})") from None
    if not isinstance(content, str):
        raise ReplyError(f"message content is {type(content).__name__}, expected a string")
    return content


class VlmClient:
    """``ask(messages, parse)``: the parsed reply, from the cache or the endpoint (with retries)."""

    def __init__(self, settings: VlmSettings, cache_dir: str | os.PathLike[str] | None = None, *,
                 sleep: Callable[[float], None] = time.sleep, seed: int | None = None):
        self.settings = settings
        self.cache = ResponseCache(cache_dir) if cache_dir is not None else None
        self.stats = ClientStats()
        self._sleep = sleep
        self._rng = random.Random(seed)
        self._rng_lock = threading.Lock()

    def backoff_s(self, attempt: int, requested_s: float | None = None) -> float:
        s = self.settings
        with self._rng_lock:
            jitter = self._rng.uniform(0.5, 1.0)
        wait = min(s.backoff_max_s, s.backoff_s * 2.0 ** attempt) * jitter
        return max(wait, min(requested_s, s.backoff_max_s)) if requested_s is not None else wait

    def _headers(self) -> dict[str, str]:
        headers = {"Content-Type": "application/json"}
        if self.settings.api_key:
            headers["Authorization"] = f"Bearer {self.settings.api_key}"
        return headers

    def preflight(self, timeout_s: float = 10.0) -> None:
        """One ``GET /v1/models``; raises :class:`VlmUnavailable` when no question could be answered."""
        s = self.settings
        request = urllib.request.Request(s.models_endpoint, headers=self._headers(), method="GET")
        try:
            with urllib.request.urlopen(request, timeout=min(timeout_s, s.timeout_s)) as response:
                raw = response.read()
        except urllib.error.HTTPError as e:
            if e.code in (401, 403):
                raise VlmUnavailable(f"curate.vlm_api_key_env: {s.models_endpoint} refused the request "
                                     f"(HTTP {e.code}): check the API key") from None
            return  # no such route, or a passing server error: the questions' own retries decide
        except (urllib.error.URLError, ConnectionError, OSError) as e:  # TimeoutError included
            reason = getattr(e, "reason", e)
            reason = f"no reply within {min(timeout_s, s.timeout_s)} s" if isinstance(reason, TimeoutError) else reason
            raise VlmUnavailable(f"curate.vlm_url: cannot reach {s.models_endpoint} ({reason})") from None
        try:
            served = [m["id"] for m in json.loads(raw)["data"]]
        except (ValueError, KeyError, TypeError):
            return  # not an OpenAI model list: nothing to check the model name against
        if served and s.model not in served:
            listed = ", ".join(repr(m) for m in served[:5]) + (", ..." if len(served) > 5 else "")
            raise VlmUnavailable(f"curate.vlm_model: {s.model!r} is not served at {s.url} (it serves {listed})")

    def _post(self, body: bytes) -> str:
        s = self.settings
        request = urllib.request.Request(s.endpoint, data=body, headers=self._headers(), method="POST")
        self.stats.add(requests=1)
        try:
            with urllib.request.urlopen(request, timeout=s.timeout_s) as response:
                raw = response.read()
        except urllib.error.HTTPError as e:
            detail = e.read()[:200].decode("utf-8", "replace")
            if e.code == 429 or e.code >= 500:
                retry_after = e.headers.get("Retry-After", "")
                wait = float(retry_after) if retry_after.replace(".", "", 1).isdigit() else None
                raise _Transient(f"HTTP {e.code}: {detail}", wait) from None
            raise VlmFailure(f"{s.endpoint}: HTTP {e.code}: {detail}", 1) from None
        except TimeoutError:
            raise _Transient(f"no reply within {s.timeout_s} s") from None
        except (urllib.error.URLError, ConnectionError, OSError) as e:
            reason = getattr(e, "reason", e)
            if isinstance(reason, TimeoutError):
                raise _Transient(f"no reply within {s.timeout_s} s") from None
            raise _Transient(f"connection failed: {reason}") from None
        return reply_text(raw)

    def ask(self, messages: list[dict], parse: Callable[[str], T]) -> T:
        """Ask one question; ``parse`` turns the reply text into a value or raises ReplyError.

        Raises :class:`VlmFailure` after ``1 + retries`` failed tries (the last reason in it).
        """
        body = request_body(self.settings, messages)
        key = request_key(body)
        if self.cache is not None and (cached := self.cache.get(key)) is not None:
            try:
                value = parse(cached)
            except ReplyError:
                pass  # parsed when stored; a stricter parser now rejects it: ask again
            else:
                self.stats.add(cache_hits=1)
                return value
        data = json.dumps(body).encode()
        reason, reply = "no try made", None
        tries = 1 + self.settings.retries
        for attempt in range(tries):
            if attempt:
                self.stats.add(retries=1)
            wait = None
            try:
                reply = self._post(data)
                value = parse(reply)
            except _Transient as e:
                reason, wait = str(e), e.wait_s
            except ReplyError as e:
                reason = f"malformed reply: {e}"
            except VlmFailure:
                self.stats.add(failures=1)
                raise
            else:
                if self.cache is not None:
                    self.cache.put(key, reply)
                return value
            if attempt + 1 < tries:
                self._sleep(self.backoff_s(attempt, wait))
        self.stats.add(failures=1)
        raise VlmFailure(reason, tries, reply)
