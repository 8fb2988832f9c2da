"""A client for OpenAI-compatible chat-completions endpoints with image input (OpenAI, vLLM, Ollama, LM Studio,
Gemini's OpenAI-compatible endpoint).

- The key comes from an environment variable named in the config and is sent only in the Authorization header;
  it never appears in reprs, logs, errors or the cache (error texts are scrubbed of it).
- Timeouts; retries with exponential backoff on 429, 5xx, timeouts and dropped connections (a Retry-After
  header is honoured, capped); other 4xx fail at once with the server's message.
- JSON mode (`response_format: {"type": "json_object"}`) where the server supports it: a 400 that names
  response_format turns it off for this client and the request is sent again without it.
- A reply cache on disk keyed by (model, prompt version, image hash, instruction, call), so a re-run costs
  nothing; entries are written atomically.
"""

from __future__ import annotations

import base64
import contextlib
import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np

from veritas_core.atomic_io import atomic_write_bytes
from veritas_core.hashing import content_hash
from veritas_core.images import encode_png

log = logging.getLogger(__name__)
MAX_RETRY_AFTER_S = 30.0


class VLMError(RuntimeError):
    """The endpoint could not give a reply (after retries); the message says why, never the key."""


@dataclass(frozen=True)
class VLMReply:
    text: str
    cached: bool
    attempts: int
    seconds: float
    cache_key: str


def image_sha256(rgb: np.ndarray) -> str:
    import hashlib

    return hashlib.sha256(np.ascontiguousarray(rgb).tobytes() + str(rgb.shape).encode()).hexdigest()[:16]


class ChatCompletionsClient:
    def __init__(
        self,
        base_url: str,
        model: str,
        *,
        api_key_env: str = "VERITAS_VLM_API_KEY",
        timeout_s: float = 60.0,
        max_retries: int = 3,
        json_mode: bool = True,
        cache_dir: str | Path | None = None,
        backoff_s: float = 0.5,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.model = model
        self.api_key_env = api_key_env
        self._api_key = os.environ.get(api_key_env, "")
        self.timeout_s = timeout_s
        self.max_retries = max_retries
        self.json_mode = json_mode
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self.backoff_s = backoff_s
        self._http = httpx.Client(timeout=timeout_s, transport=transport)

    def __repr__(self) -> str:  # the key is deliberately absent
        return f"ChatCompletionsClient(base_url={self.base_url!r}, model={self.model!r}, key from ${self.api_key_env})"

    def close(self) -> None:
        self._http.close()

    def _scrub(self, text: str) -> str:
        return text.replace(self._api_key, "***") if self._api_key else text

    def cache_key(self, call: str, prompt_version: str, image_hash: str, instruction: str, extra: str = "") -> str:
        return content_hash({"model": self.model, "base_url": self.base_url, "call": call, "prompt": prompt_version,
                             "image": image_hash, "instruction": instruction, "extra": extra})  # fmt: skip

    def complete(
        self, prompt: str, rgb: np.ndarray | None, *, call: str, prompt_version: str, instruction: str, extra: str = ""
    ) -> VLMReply:
        """One chat completion with the prompt and (optionally) the frame; from the cache when seen before."""
        key = self.cache_key(call, prompt_version, image_sha256(rgb) if rgb is not None else "", instruction, extra)
        start = time.perf_counter()
        path = self.cache_dir / f"{key}.json" if self.cache_dir else None
        if path is not None and path.is_file():
            try:
                entry = json.loads(path.read_text())
                return VLMReply(entry["text"], True, 0, time.perf_counter() - start, key)
            except (json.JSONDecodeError, KeyError, OSError):
                log.warning("ignoring an unreadable VLM cache entry %s", path)
        content: list[dict] = [{"type": "text", "text": prompt}]
        if rgb is not None:
            data = base64.b64encode(encode_png(rgb)).decode()
            content.append({"type": "image_url", "image_url": {"url": f"data:image/png;base64,{data}"}})
        text, attempts = self._post_with_retries(content)
        if path is not None:
            entry = {"model": self.model, "call": call, "prompt_version": prompt_version, "instruction": instruction,
                     "text": text}  # fmt: skip
            atomic_write_bytes(path, json.dumps(entry, indent=1).encode())
        return VLMReply(text, False, attempts, time.perf_counter() - start, key)

    def _post_with_retries(self, content: list[dict]) -> tuple[str, int]:
        url = f"{self.base_url}/chat/completions"
        headers = {"Content-Type": "application/json"}
        if self._api_key:
            headers["Authorization"] = f"Bearer {self._api_key}"
        attempt, last = 0, "no attempt made"
        while attempt <= self.max_retries:
            attempt += 1
            body: dict = {"model": self.model, "messages": [{"role": "user", "content": content}], "temperature": 0}
            if self.json_mode:
                body["response_format"] = {"type": "json_object"}
            try:
                response = self._http.post(url, json=body, headers=headers)
            except (httpx.TimeoutException, httpx.TransportError) as exc:
                last = f"{type(exc).__name__}: {self._scrub(str(exc))}"
                self._sleep(attempt, None)
                continue
            if response.status_code == 200:
                return self._reply_text(response), attempt
            detail = self._scrub(response.text[:300])
            if response.status_code == 400 and self.json_mode and "response_format" in response.text:
                log.info("%s refuses response_format: retrying without JSON mode", self.base_url)
                self.json_mode = False
                attempt -= 1  # not the server's fault; this retry is free
                continue
            if response.status_code == 429 or response.status_code >= 500:
                last = f"HTTP {response.status_code}: {detail}"
                self._sleep(attempt, response.headers.get("retry-after"))
                continue
            raise VLMError(f"{url} answered HTTP {response.status_code}: {detail}")
        raise VLMError(f"{url}: no reply after {attempt} attempt(s); last error: {last}")

    def _sleep(self, attempt: int, retry_after: str | None) -> None:
        if attempt > self.max_retries:
            return
        delay = self.backoff_s * 2 ** (attempt - 1)
        if retry_after:
            with contextlib.suppress(ValueError):  # an HTTP-date Retry-After: keep the backoff
                delay = max(delay, min(float(retry_after), MAX_RETRY_AFTER_S))
        time.sleep(delay)

    def _reply_text(self, response: httpx.Response) -> str:
        try:
            payload = response.json()
            message = payload["choices"][0]["message"]
            text = message.get("content")
        except (ValueError, KeyError, IndexError, TypeError) as exc:
            raise VLMError(
                f"the endpoint's reply is not a chat completion: {self._scrub(response.text[:300])}"
            ) from exc
        if isinstance(text, list):  # some servers return content parts
            text = "".join(part.get("text", "") for part in text if isinstance(part, dict))
        if not isinstance(text, str) or not text.strip():
            raise VLMError("the endpoint returned an empty message")
        return text
