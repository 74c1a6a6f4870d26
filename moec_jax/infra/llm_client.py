"""A small OpenAI-compatible chat-completions client (standard library only).

Shared by the LLM judge (:mod:`moec_jax.control.judge`, the paper's GPT-4o judge of App. A.3,
Eq. 20, temperature 0) and the optional LLM planner (:mod:`moec_jax.scripted.plan_errors`).
It is built so that a run never crashes or hangs because the endpoint is down:

* every attempt has a socket timeout and a total deadline (``timeout_s``), the body
  is read in chunks against that deadline, and the attempt runs in a daemon thread
  with a hard deadline (``2 * timeout_s + 1``) that bounds anything else that blocks
  (e.g. name resolution);
* transient errors (connection refused / reset, timeouts, HTTP 429 and 5xx) are
  retried ``retries`` times with exponential backoff (``backoff_s * 2**k``, capped);
* after ``breaker_failures`` consecutive failed requests the client stops calling the
  endpoint for ``breaker_cooldown_s`` seconds (a circuit breaker) and fails fast;
* every failure surfaces as :class:`LLMError`, which callers turn into a logged
  fallback.

Configuration comes from :class:`LLMConfig` (explicit values, or ``MOEC_LLM_*``
environment variables, see :meth:`LLMConfig.from_env`).  :class:`ResponseCache` keys
replies by a hash of (model, messages) in memory, optionally persisted to a JSON
file written atomically.
"""
from __future__ import annotations

import dataclasses
import hashlib
import http.client
import json
import logging
import os
import socket
import tempfile
import threading
import time
import urllib.error
import urllib.request
from typing import Any, Mapping

log = logging.getLogger(__name__)

ENV_PREFIX = "MOEC_LLM_"


class LLMError(RuntimeError):
    """The endpoint could not produce a reply (down, timed out, bad protocol, breaker open)."""


@dataclasses.dataclass(frozen=True)
class LLMConfig:
    """Endpoint and robustness settings of an OpenAI-compatible chat endpoint.

    base_url: e.g. ``http://localhost:8000/v1`` (``/chat/completions`` is appended);
    model: the model name sent in the request; api_key: sent as a Bearer token when
    set (never printed); timeout_s: per-attempt limit; retries: extra attempts after
    the first; backoff_s / max_backoff_s: retry delays; temperature: 0 for
    determinism (App. A.3); json_mode: also send ``response_format={"type":
    "json_object"}`` (not every server accepts it); max_tokens: reply cap;
    cache_path: optional JSON file for the response cache; breaker_failures /
    breaker_cooldown_s: circuit breaker.
    """

    base_url: str
    model: str
    api_key: str | None = dataclasses.field(default=None, repr=False)
    # Defaults sized so that a dead or hung endpoint costs a run seconds, not minutes: at most
    # 2 x 5 s (+ 0.5 s backoff) per verdict, and the breaker opens after two such verdicts.
    timeout_s: float = 5.0
    retries: int = 1
    backoff_s: float = 0.5
    max_backoff_s: float = 8.0
    temperature: float = 0.0
    json_mode: bool = False
    max_tokens: int = 256
    cache_path: str | None = None
    breaker_failures: int = 2
    breaker_cooldown_s: float = 60.0

    def __post_init__(self):
        if not isinstance(self.base_url, str) or not self.base_url.startswith(("http://", "https://")):
            raise ValueError(f"LLMConfig.base_url={self.base_url!r} must be an http(s) URL "
                             f"(set it or {ENV_PREFIX}BASE_URL)")
        if not isinstance(self.model, str) or not self.model:
            raise ValueError(f"LLMConfig.model={self.model!r} must be a non-empty string (set it or {ENV_PREFIX}MODEL)")
        for name, lo in (("timeout_s", 0.0), ("backoff_s", 0.0), ("max_backoff_s", 0.0), ("breaker_cooldown_s", 0.0)):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or v < lo or (name == "timeout_s" and v <= 0):
                raise ValueError(f"LLMConfig.{name}={v!r} must be a number {'> 0' if name == 'timeout_s' else '>= 0'}")
        for name, lo in (("retries", 0), ("max_tokens", 1), ("breaker_failures", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"LLMConfig.{name}={v!r} must be an int >= {lo}")
        if not 0.0 <= float(self.temperature) <= 2.0:
            raise ValueError(f"LLMConfig.temperature={self.temperature!r} must be in [0, 2]")

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None, **overrides: Any) -> "LLMConfig":
        """Config from ``MOEC_LLM_BASE_URL``, ``MOEC_LLM_MODEL``, ``MOEC_LLM_API_KEY``,
        ``MOEC_LLM_TIMEOUT``, ``MOEC_LLM_RETRIES``, ``MOEC_LLM_CACHE`` (``overrides`` win)."""
        env = os.environ if env is None else env
        kw: dict[str, Any] = {}
        for key, field, conv in (("BASE_URL", "base_url", str), ("MODEL", "model", str), ("API_KEY", "api_key", str),
                                 ("TIMEOUT", "timeout_s", float), ("RETRIES", "retries", int),
                                 ("CACHE", "cache_path", str)):
            if ENV_PREFIX + key in env and env[ENV_PREFIX + key] != "":
                try:
                    kw[field] = conv(env[ENV_PREFIX + key])
                except ValueError:
                    raise ValueError(f"{ENV_PREFIX}{key}={env[ENV_PREFIX + key]!r}: cannot convert to {conv.__name__}") from None
        kw.update(overrides)
        kw.setdefault("base_url", None)
        kw.setdefault("model", None)
        return cls(**kw)


def prompt_hash(model: str, messages: list[dict]) -> str:
    """sha256 hex digest of the (model, messages) pair: the cache key."""
    blob = json.dumps({"model": model, "messages": messages}, sort_keys=True, ensure_ascii=False)
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()


class ResponseCache:
    """Prompt-hash -> JSON-serialisable value, in memory and optionally in a JSON file.

    The file is loaded once (a missing file is empty; a corrupt one is logged and
    ignored) and rewritten atomically (temporary file in the same folder, then
    ``os.replace``) on every :meth:`put`.
    """

    def __init__(self, path: str | os.PathLike | None = None):
        self.path = None if path is None else os.fspath(path)
        self._data: dict[str, Any] = {}
        self._lock = threading.Lock()
        if self.path and os.path.exists(self.path):
            try:
                with open(self.path, encoding="utf-8") as f:
                    data = json.load(f)
                if not isinstance(data, dict):
                    raise ValueError("top level is not an object")
                self._data = data
            except (OSError, ValueError) as e:
                log.warning("LLM response cache %s is unreadable (%s); starting empty", self.path, e)

    def __len__(self) -> int:
        return len(self._data)

    def __contains__(self, key: str) -> bool:
        return key in self._data

    def get(self, key: str, default=None):
        return self._data.get(key, default)

    def delete(self, key: str) -> None:
        """Forget ``key`` (e.g. a poisoned entry that does not parse as a verdict)."""
        with self._lock:
            if self._data.pop(key, None) is not None and self.path:
                self._write()

    def put(self, key: str, value: Any) -> None:
        with self._lock:
            self._data[key] = value
            if self.path:
                self._write()

    def _write(self) -> None:
        folder = os.path.dirname(os.path.abspath(self.path))
        try:
            os.makedirs(folder, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=".llm_cache.", suffix=".tmp", dir=folder)
            try:
                with os.fdopen(fd, "w", encoding="utf-8") as f:
                    json.dump(self._data, f, sort_keys=True, ensure_ascii=False)
                os.replace(tmp, self.path)
            except BaseException:
                if os.path.exists(tmp):
                    os.unlink(tmp)
                raise
        except OSError as e:  # a full disk must not stop the run
            log.warning("could not write LLM response cache %s: %s", self.path, e)


_RETRY_HTTP = {408, 409, 425, 429, 500, 502, 503, 504}


class ChatClient:
    """POSTs to ``{base_url}/chat/completions`` and returns ``choices[0].message.content``.

    Counters (host-side): ``requests`` HTTP attempts made, ``failures`` completions
    that ended in :class:`LLMError`.  Thread-safe enough for the single-threaded
    host callback; not meant for concurrent use.
    """

    def __init__(self, config: LLMConfig, sleep=time.sleep):
        self.config = config
        self.requests = 0
        self.failures = 0
        self._consecutive = 0
        self._open_until = 0.0
        self._sleep = sleep

    @property
    def url(self) -> str:
        return self.config.base_url.rstrip("/") + "/chat/completions"

    def complete(self, messages: list[dict]) -> str:
        """The assistant message text for ``messages``; raises :class:`LLMError`."""
        cfg = self.config
        now = time.monotonic()
        if now < self._open_until:
            self.failures += 1
            raise LLMError(f"circuit breaker open for {self._open_until - now:.1f} s more after "
                           f"{self._consecutive} consecutive failures of {self.url}")
        body = {"model": cfg.model, "messages": messages, "temperature": cfg.temperature, "max_tokens": cfg.max_tokens}
        if cfg.json_mode:
            body["response_format"] = {"type": "json_object"}
        data = json.dumps(body).encode("utf-8")
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if cfg.api_key:
            headers["Authorization"] = f"Bearer {cfg.api_key}"
        last = None
        for attempt in range(cfg.retries + 1):
            if attempt:
                self._sleep(min(cfg.max_backoff_s, cfg.backoff_s * 2 ** (attempt - 1)))
            try:
                text = self._post_bounded(data, headers)
                reply = _content(text)
                self._consecutive = 0
                return reply
            except _Retryable as e:
                last = e.args[0]
                log.info("LLM request %d/%d to %s failed: %s", attempt + 1, cfg.retries + 1, self.url, last)
            except LLMError as e:  # not worth retrying (4xx, bad protocol)
                last = str(e)
                break
            except Exception as e:  # anything else: never let it escape into the run
                last = f"{type(e).__name__}: {e}"
                break
        self.failures += 1
        self._consecutive += 1
        if self._consecutive >= cfg.breaker_failures:
            self._open_until = time.monotonic() + cfg.breaker_cooldown_s
        raise LLMError(f"{self.url}: {last}")

    def _post_bounded(self, data: bytes, headers: dict) -> str:
        """:meth:`_post` in a daemon thread with a hard deadline of ``2 * timeout_s + 1`` s.

        Socket timeouts do not cover everything (e.g. a slow DNS lookup); the thread
        bounds the wait whatever blocks.  A thread that overruns is abandoned.
        """
        box: dict = {}

        def work():
            try:
                box["text"] = self._post(data, headers)
            except BaseException as e:  # handed to the caller below
                box["error"] = e

        th = threading.Thread(target=work, name="llm-request", daemon=True)
        th.start()
        th.join(2 * self.config.timeout_s + 1.0)
        if th.is_alive():
            raise _Retryable(f"no reply within the hard deadline of {2 * self.config.timeout_s + 1.0:.1f} s")
        if "error" in box:
            raise box["error"]
        return box["text"]

    def _post(self, data: bytes, headers: dict) -> str:
        cfg = self.config
        self.requests += 1
        req = urllib.request.Request(self.url, data=data, headers=headers, method="POST")
        deadline = time.monotonic() + cfg.timeout_s
        try:
            with urllib.request.urlopen(req, timeout=cfg.timeout_s) as resp:
                chunks = []
                while True:
                    if time.monotonic() > deadline:
                        raise _Retryable(f"reply not complete within {cfg.timeout_s} s")
                    chunk = resp.read(65536)
                    if not chunk:
                        break
                    chunks.append(chunk)
                return b"".join(chunks).decode("utf-8", errors="replace")
        except urllib.error.HTTPError as e:
            msg = f"HTTP {e.code} {e.reason}"
            if e.code in _RETRY_HTTP:
                raise _Retryable(msg) from None
            raise LLMError(msg) from None
        except (urllib.error.URLError, socket.timeout, TimeoutError, ConnectionError, OSError,
                http.client.HTTPException) as e:
            reason = getattr(e, "reason", e)
            raise _Retryable(f"{type(e).__name__}: {reason}") from None


class _Retryable(Exception):
    pass


def _content(text: str) -> str:
    try:
        obj = json.loads(text)
        content = obj["choices"][0]["message"]["content"]
    except (ValueError, KeyError, IndexError, TypeError):
        raise LLMError(f"not a chat-completions reply: {text[:200]!r}") from None
    if not isinstance(content, str):
        raise LLMError(f"message content is not text: {content!r}"[:200])
    return content


def extract_json(text: str):
    """The first JSON value in ``text`` (plain, or inside a ```json fence); ValueError if none."""
    s = text.strip()
    if s.startswith("```"):
        s = s.split("\n", 1)[1] if "\n" in s else s[3:]
        s = s.rsplit("```", 1)[0]
    try:
        return json.loads(s)
    except ValueError:
        pass
    dec = json.JSONDecoder()
    for i, ch in enumerate(s):
        if ch in "{[":
            try:
                return dec.raw_decode(s[i:])[0]
            except ValueError:
                continue
    raise ValueError(f"no JSON value in reply {text[:200]!r}")
