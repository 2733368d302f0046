"""The ``openai`` backend: a served VLM behind OpenAI-compatible chat-completions servers.

Any server that takes images as data URLs on ``POST /v1/chat/completions`` works: vLLM, SGLang,
LMDeploy, ``transformers serve``. ``--server URL`` (the ``/v1`` base) may be repeated; the
requests of a run spread over the servers, ``--concurrency`` of them in flight at once (the
scheduler's lanes), through the ``openai`` SDK's async client on one event loop thread.

At start (building the backend loads nothing), every server is asked ``GET /v1/models``: a
server that does not answer, refuses the API key or does not serve the model stops the run
there, in one line (exit 2). ``model=None`` takes the only model the servers list (several:
refused, naming them). The server's kind (``vllm``, ``sglang``, ``lmdeploy``, ``transformers``,
``generic``) comes from ``server_kind`` or from what it says about itself (``owned_by``, the
``status`` field only ``transformers serve`` adds, vLLM's ``GET /version``), and decides the
request dialect:

- every request: one user turn, the image first (a JPEG data URL, encoded once per frame and
  shrunk to ``max_pixels`` when given, so both prompts share it and vLLM's prefix cache can too),
  then the prompt text; ``temperature 0`` on the first attempt; ``seed``, ``temperature``,
  ``top_p`` on regenerations (seeds from :func:`annotate.engine.derive_seed`); ``max_tokens``.
  Nothing else, so servers that refuse unknown fields (``transformers serve``: 422) accept it.
- constrained commands: the 81 canonical answers as vLLM's ``structured_outputs: {"choice": ...}``
  (>= 0.10.2) or ``guided_choice`` (<= 0.10.1), SGLang's ``regex``. Other kinds cannot constrain:
  ``supports_constrained`` is False and the engine refuses constrained mode at start.

Failures: connection errors, timeouts, malformed answers (truncated JSON, no content), 429 and
5xx are retried with exponential backoff and jitter, ``Retry-After`` honoured, each time on the
least busy server that has not failed that request if there is one, up to ``max_retries``
retries (a timeout also halves what that server may have in flight, grown back as it answers, so
retries of an overloaded server never pile up on it); other 4xx are not retried (the frame's error says the status and the server's message),
and 401/403 stop the run (a key problem is no frame's fault). A server that fails 3 requests in a
row is set aside (0.5 s, doubling up to 30 s; then one probe request decides); requests wait for
a server rather than spend their retries while all are set aside; a server that has answered
nothing for ``server_down_after`` seconds while failing is down, and when all are down every
pending request gets :class:`annotate.backends.BackendUnavailable`: the run stops, keeping what
it committed. The API key (``api_key_env`` names the variable) is sent as a bearer token and
redacted from every message; it is in no option, setting or record. A ``--server`` URL with a user
name or password in it is refused (they would replace the bearer key on the wire and be written into
the run record); a key with a character no HTTP header can carry (a key file's trailing ``\r``) is
refused naming the character, never printing the key.

Bounds, whatever a server does: ``request_timeout`` is a wall-clock deadline for a whole request
(connection, headers and body; also for the start's ``GET /v1/models``), so a server that drips its
answer a byte at a time cannot hold a request longer; an answer may be ``max_answer_bytes`` long at
most (the model list: :data:`MODELS_MAX_BYTES`), read as it comes, so an endless body is cut there;
compressed answers are refused (the client asks for ``identity``: a compressed body would be read
past the cap by its decoder). Too long, compressed, not JSON, a ``content`` that is not a string or
holds a lone surrogate (text no store can write): a malformed answer, retried, then the frame's
error. Server text reaches messages (stderr, run records, the ``error`` column, the report) only
through :meth:`OpenAIBackend._redact`: the key, and any long prefix or suffix of it, redacted first,
then the text cut to :data:`MESSAGE_CHARS`.
"""
from __future__ import annotations

import asyncio
import base64
import io
import json
import math
import os
import random
import re
import threading
import time
from collections.abc import Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from PIL import Image

import schemas
from annotate.backends import Backend, BackendError, BackendOptions, BackendUnavailable, GenRequest
from annotate.backends.answer import Answer

SERVER_KINDS = ("vllm", "sglang", "lmdeploy", "transformers", "generic")
#: Consecutive failed requests that set a server aside.
FAILS_TO_SET_ASIDE = 3
SET_ASIDE_S, SET_ASIDE_MAX_S = 0.5, 30.0
BACKOFF_S, BACKOFF_MAX_S, RETRY_AFTER_MAX_S = 0.5, 30.0, 120.0
JPEG_QUALITY = 95
#: Characters of a server's text kept in a message (after the key is redacted).
MESSAGE_CHARS = 500
#: Bytes of a ``GET /v1/models`` (or ``/version``) answer read at most (300,000 models fit).
MODELS_MAX_BYTES = 64 << 20
#: Model names shown in a message at most (a server may list thousands).
NAMES_SHOWN = 10
#: Redacted pieces of the key: any prefix or suffix of at least this many characters (or the whole key).
KEY_PIECE_CHARS = 6
_VLLM_STRUCTURED_OUTPUTS = (0, 10, 2)  # first vLLM that takes structured_outputs: {"choice": [...]}


@dataclass(frozen=True)
class ServedOptions(BackendOptions):
    """:class:`BackendOptions` plus what a served backend needs (CLI flags of the same names). The
    API key itself is never an option: only the name of the variable holding it, so no run record,
    log or error message can carry it.

    Attributes:
        servers: --backend openai: the /v1 base URL of an OpenAI-compatible server (repeat for several).
        api_key_env: --backend openai: environment variable holding the API key (never on the command line).
        concurrency: --backend openai: requests in flight at once, over all servers.
        request_timeout: --backend openai: seconds a request may take before it is retried.
        max_retries: --backend openai: retries of a request after connection errors, timeouts, 429 and 5xx.
        server_kind: --backend openai: vllm | sglang | lmdeploy | transformers | generic (default: detected).
        server_down_after: --backend openai: seconds a failing server may answer nothing before it counts
            as down (all down: the run stops).
        max_answer_bytes: --backend openai: bytes one answer may have (1 MiB); a longer one is a malformed
            answer (retried, then the frame's error).
    """

    servers: tuple[str, ...] = ()
    api_key_env: str | None = None
    concurrency: int = 64
    request_timeout: float = 300.0
    max_retries: int = 5
    server_kind: str | None = None
    server_down_after: float = 20.0
    max_answer_bytes: int = 1 << 20

    FLAGS: ClassVar[dict[str, str]] = {"servers": "--server"}

    def __post_init__(self) -> None:
        """The common checks, then the served ones (one line naming the flag)."""
        super().__post_init__()
        if not self.servers:
            raise BackendError("backend 'openai' needs at least one --server URL (the /v1 base, "
                               "e.g. http://127.0.0.1:8000/v1)")
        for u in self.servers:
            if not re.match(r"^https?://[^/\s]+", u):
                raise BackendError(f"--server {redact_url(u)!r} is not an http(s) URL "
                                   "(give the /v1 base, e.g. http://127.0.0.1:8000/v1)")
            if redact_url(u) != u:
                raise BackendError(f"--server {redact_url(u)}: a user name or password in the URL is not used "
                                   "(it would replace the API key and be written into the run record); pass the "
                                   "key with --api-key-env VAR, VAR being the environment variable that holds it")
        if self.max_answer_bytes < 1024:
            raise BackendError(f"--max-answer-bytes must be >= 1024, got {self.max_answer_bytes}")
        if self.concurrency < 1:
            raise BackendError(f"--concurrency must be >= 1, got {self.concurrency}")
        if not self.request_timeout > 0:
            raise BackendError(f"--request-timeout must be > 0 seconds, got {self.request_timeout}")
        if self.max_retries < 0:
            raise BackendError(f"--max-retries must be >= 0, got {self.max_retries}")
        if self.server_kind is not None and self.server_kind not in SERVER_KINDS:
            raise BackendError(f"--server-kind must be one of {', '.join(SERVER_KINDS)}, got {self.server_kind!r}")
        if not self.server_down_after > 0:
            raise BackendError(f"--server-down-after must be > 0 seconds, got {self.server_down_after}")


class RequestRejected(BackendError):
    """A server refused a request for a reason retrying cannot fix (a 4xx other than 401/403/408/429)."""


class RequestFailed(BackendError):
    """A request failed on every attempt (connection errors, timeouts, 429, 5xx, malformed answers)."""


class MalformedAnswer(ValueError):
    """An answer no store may keep: too long, compressed, not JSON, or its content not text."""


def redact_url(url: str) -> str:
    """``url`` (a server URL, or a ``HOST:PORT`` / ``ray://HOST:PORT`` address) with its user info
    (``user:password@``), if any, shown as ``***@``."""
    m = re.match(r"^((?:[A-Za-z][A-Za-z0-9+.-]*://)?)([^/?#]*@)", url)
    return url if m is None else m.group(1) + "***@" + url[m.end():]


def redact_key(text: str, key: str | None) -> str:
    """``text`` with ``key``, and every prefix or suffix of it of at least :data:`KEY_PIECE_CHARS`
    characters (a message the server or someone cut), shown as ``***``."""
    if not key:
        return text
    text = text.replace(key, "***")
    for n in range(len(key) - 1, min(len(key), KEY_PIECE_CHARS) - 1, -1):
        text = text.replace(key[:n], "***").replace(key[-n:], "***")
    return text


def printable(text: str) -> str:
    """``text`` as valid Unicode: lone surrogates shown as ``\\udxxx`` (every store and terminal can take it)."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def _http_library():
    """The HTTP library the installed openai SDK is built on (``httpx2`` in recent releases, ``httpx`` before)."""
    import importlib

    import openai

    for klass in openai.DefaultAsyncHttpxClient.__mro__:
        if klass.__name__ == "AsyncClient":
            return importlib.import_module(klass.__module__.partition(".")[0])
    raise BackendError(f"openai {openai.__version__}: cannot tell which HTTP library it uses")


def _http_client(max_bytes: int, bound: str):
    """An HTTP client for the openai SDK whose every answer is read ``max_bytes`` at most (a longer
    one raises :class:`MalformedAnswer` as it arrives; ``bound`` names the limit), asking for no
    compression and refusing it."""
    import openai

    http = _http_library()

    class Capped(http.AsyncByteStream):
        def __init__(self, inner) -> None:
            self.inner = inner

        async def __aiter__(self):
            n = 0
            async for chunk in self.inner:
                n += len(chunk)
                if n > max_bytes:
                    raise MalformedAnswer(f"the answer is more than {max_bytes} bytes long ({bound})")
                yield chunk

        async def aclose(self) -> None:
            await self.inner.aclose()

    async def cap(response) -> None:
        encoding = response.headers.get("content-encoding", "identity").strip().lower()
        if encoding not in ("", "identity"):
            raise MalformedAnswer(f"the answer is compressed ({encoding}) although the request asked for none")
        length = response.headers.get("content-length", "")
        if length.isdigit() and int(length) > max_bytes:
            raise MalformedAnswer(f"the answer announces {int(length)} bytes, more than {max_bytes} bytes ({bound})")
        response.stream = Capped(response.stream)

    return openai.DefaultAsyncHttpxClient(headers={"Accept-Encoding": "identity"}, event_hooks={"response": [cap]})


@dataclass
class EncodedImage:
    """A frame's image as the servers receive it: a JPEG data URL, made once for all its requests."""

    url: str
    size: tuple[int, int]


def _version_tuple(version: str | None) -> tuple[int, ...] | None:
    nums = re.findall(r"\d+", version or "")
    return tuple(int(n) for n in nums[:3]) if nums else None


class _Server:
    """One server: its client, dialect, counters and health (set aside / probing / down)."""

    def __init__(self, index: int, url: str, kind: str, version: str | None, concurrency: int = 64) -> None:
        self.index, self.url, self.kind, self.version = index, url, kind, version
        self.client = None  # openai.AsyncOpenAI, made on the event loop thread
        self.in_flight = 0
        # requests it may have in flight: halved on a timeout (it is overloaded, and it still works on
        # what timed out), grown back by one per `limit` answers; so retries never pile up on it
        self.max_limit = float(concurrency)
        self.limit = float(concurrency)
        self.sent = self.answered = self.failed = self.retried = self.set_aside_count = 0
        self.fail_streak = 0
        self.set_asides_in_row = 0
        self.aside_until = 0.0
        self.probing = False
        self.last_success = time.monotonic()
        self.failing_since: float | None = None  # first failure since the last success
        self.last_error = ""

    # dialect ---------------------------------------------------------------------------------

    @property
    def constrain_fields(self) -> dict[str, Any] | None:
        """The request fields that restrict an answer to the 81 canonical ones, or None."""
        answers = [schemas.format_command(c) for c in schemas.ALL_COMBINATIONS]
        if self.kind == "vllm":
            v = _version_tuple(self.version)
            if v is not None and v < _VLLM_STRUCTURED_OUTPUTS:
                return {"guided_choice": answers}
            return {"structured_outputs": {"choice": answers}}
        if self.kind == "sglang":
            return {"regex": "(?:" + "|".join(re.escape(a) for a in answers) + ")"}
        return None

    # health ----------------------------------------------------------------------------------

    def available(self, now: float) -> bool:
        if self.in_flight >= max(1, int(self.limit)):
            return False
        if self.aside_until == 0.0:
            return True
        return now >= self.aside_until and not self.probing

    def down(self, now: float, after: float) -> bool:
        """Set aside, and failing without a single answer for ``after`` seconds."""
        return self.aside_until != 0.0 and self.failing_since is not None and now - self.failing_since >= after

    def succeeded(self) -> None:
        self.limit = min(self.max_limit, self.limit + 1.0 / self.limit)
        self.fail_streak = 0
        self.set_asides_in_row = 0
        self.aside_until = 0.0
        self.probing = False
        self.last_success = time.monotonic()
        self.failing_since = None

    def note_failure(self, why: str) -> None:
        self.failed += 1
        self.fail_streak += 1
        if self.failing_since is None:
            self.failing_since = time.monotonic()
        self.last_error = why
        probing, self.probing = self.probing, False
        # a failed probe doubles the wait; requests that were in flight when it was set aside do not
        if probing or (self.aside_until == 0.0 and self.fail_streak >= FAILS_TO_SET_ASIDE):
            self.set_asides_in_row += 1
            self.set_aside_count += 1
            wait = min(SET_ASIDE_MAX_S, SET_ASIDE_S * 2 ** (self.set_asides_in_row - 1))
            self.aside_until = time.monotonic() + wait

    def timed_out(self) -> None:
        self.limit = max(1.0, self.limit / 2)

    def stats(self) -> dict[str, Any]:
        return {"answered": self.answered, "failed": self.failed, "retried": self.retried, "sent": self.sent,
                "set_aside": self.set_aside_count, "kind": self.kind, "version": self.version}


class OpenAIBackend(Backend):
    """Served models over the OpenAI chat-completions API; see the module docstring."""

    name = "openai"
    loads_weights = False

    def __init__(self, model_id: str | None, model_path: Path | None, options: ServedOptions) -> None:
        super().__init__(model_id or "", model_path, options)  # type: ignore[arg-type]
        self.options: ServedOptions = options
        self._key = self._read_key(options.api_key_env)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._released: asyncio.Event | None = None  # set whenever a request finishes (a server has room)
        self._rng = random.Random()
        self.servers: list[_Server] = []
        urls = [u.rstrip("/") for u in options.servers]
        try:  # the start asks on the event loop too: under the same deadline and size bound as requests
            probed = [self._run(self._probe(u)) for u in urls]
            self.model_id = self._pick_model(model_id, probed)
            if redact_key(self.model_id, self._key) != self.model_id:  # it goes into every row and the set id
                raise BackendError(f"the served model's name holds (part of) the API key: "
                                   f"{self._redact(self.model_id, 100)}; is the server echoing it?")
            kinds = {self._kind(u, entries, self.model_id, options.server_kind) for u, entries in zip(urls, probed)}
            if len(kinds) > 1:
                raise BackendError(f"the servers are of different kinds ({', '.join(sorted(kinds))}); "
                                   "one run uses one kind (its decoding is part of the annotation set)")
            kind = kinds.pop()
            self.servers = [_Server(i, u, kind, self._run(self._version(u, kind)), options.concurrency)
                            for i, u in enumerate(urls)]
        except BaseException:
            self.close()
            raise
        self.server_kind = kind
        self.supports_constrained = self.servers[0].constrain_fields is not None  # type: ignore[misc]
        self.cannot_constrain_reason = None if self.supports_constrained else (
            f"{kind} servers cannot constrain decoding to the 81 command answers (vLLM and SGLang can; "
            f"--server-kind names the kind when it is not detected)")
        versions = sorted({s.version for s in self.servers if s.version})
        self.settings.update(
            served_model=self.model_id, server_kind=kind, server_version=versions[0] if len(versions) == 1 else versions or None,
            servers={s.url: {"kind": s.kind, "version": s.version} for s in self.servers},
            concurrency=options.concurrency, request_timeout=options.request_timeout, max_retries=options.max_retries,
            max_answer_bytes=options.max_answer_bytes, constrained_dialect=self._dialect_name(),
            api_key_env=options.api_key_env)

    # -- start: options, key, probes ------------------------------------------------------------

    @staticmethod
    def _read_key(env: str | None) -> str | None:
        """The key ``env`` holds; one that no HTTP header can carry is refused naming the character
        and where it is, never showing the key."""
        if env is None:
            return None
        key = os.environ.get(env)
        if not key:
            raise BackendError(f"--api-key-env {env}: the environment variable {env} is not set or empty")
        names = {"\r": "a carriage return (\\r)", "\n": "a line feed (\\n)", "\t": "a tab (\\t)", " ": "a space"}
        for i, ch in enumerate(key):
            if not "!" <= ch <= "~":  # a bearer token is visible ASCII
                what = names.get(ch, f"the character U+{ord(ch):04X}")
                hint = " (a key file saved on Windows?)" if ch in "\r\n" and i == len(key) - 1 else ""
                raise BackendError(f"--api-key-env {env}: the key holds {what} at character {i + 1} of {len(key)}"
                                   f"{hint}, which an HTTP header cannot carry; remove it from {env}")
        return key

    def _redact(self, text: Any, limit: int = MESSAGE_CHARS) -> str:
        """A server's (or the HTTP library's) text for a message: one line, the key redacted (whole, and
        any long prefix or suffix of it), valid Unicode, then cut to ``limit`` characters."""
        s = printable(redact_key(" ".join(str(text).split()), self._key))
        return s if len(s) <= limit else s[:limit] + "..."

    def _run(self, coro):
        """Run ``coro`` on the backend's event loop thread and wait for its result (the start's probes)."""
        return asyncio.run_coroutine_threadsafe(coro, self._ensure_loop()).result()

    def _probe_client(self, base_url: str):
        import openai

        # an explicit key always (never the SDK's OPENAI_API_KEY fallback); "EMPTY" when none, as vLLM expects
        return openai.AsyncOpenAI(base_url=base_url, api_key=self._key or "EMPTY", max_retries=0,
                                  timeout=self._probe_timeout,
                                  http_client=_http_client(MODELS_MAX_BYTES, "the bound on a model list"))

    @property
    def _probe_timeout(self) -> float:
        return min(10.0, self.options.request_timeout)

    async def _get_json(self, base_url: str, path: str) -> Any:
        """The JSON of ``GET base_url + path``, within the probe deadline; the SDK's errors, MalformedAnswer
        (too long, not JSON) or asyncio.TimeoutError."""
        async with self._probe_client(base_url) as client:
            try:
                response = await asyncio.wait_for(client.get(path, cast_to=_http_library().Response),
                                                  self._probe_timeout)
            except Exception as exc:
                raise _malformed(exc) or exc from None
            try:
                return json.loads(response.content)
            except (ValueError, RecursionError):
                raise MalformedAnswer(f"not JSON: {self._redact(response.content[:60], 60)}") from None

    async def _probe(self, url: str) -> list[dict]:
        """``GET /v1/models`` of ``url``: its model entries (dicts); one clear line when it cannot."""
        import openai

        try:
            listed = await self._get_json(url, "/models")
        except openai.APIStatusError as exc:
            if exc.status_code in (401, 403):
                raise BackendError(f"server {url} refused the API key: HTTP {exc.status_code} "
                                   f"{self._redact(_server_message(exc))}") from None
            raise BackendError(f"server {url} answered HTTP {exc.status_code} to GET /models "
                               f"({self._redact(_server_message(exc))}); is it the /v1 base of an "
                               "OpenAI-compatible server?") from None
        except asyncio.TimeoutError:
            raise BackendError(f"server {url} did not answer GET /models within {self._probe_timeout:g} s "
                               "(--request-timeout); is it running, and is this its /v1 base?") from None
        except openai.APIError as exc:
            raise BackendError(f"server {url} is not reachable ({type(exc).__name__}: {self._redact(exc)}); "
                               "is it running, and is this its /v1 base?") from None
        except MalformedAnswer as exc:
            raise BackendError(f"server {url} answered GET /models with no model list ({exc}); is it the /v1 "
                               "base of an OpenAI-compatible server?") from None
        why = _model_list_problem(listed)
        if why:
            raise BackendError(f"server {url} answered GET /models with no model list ({why}); is it the /v1 base "
                               "of an OpenAI-compatible server?")
        return listed["data"]

    @staticmethod
    def _pick_model(model: str | None, probed: list[list[dict]]) -> str:
        listed = [list(dict.fromkeys(e["id"] for e in entries)) for entries in probed]  # an id listed twice is one
        if model is not None:
            for names in listed:
                if model not in names:
                    raise BackendError(f"model {printable(model)!r} is not served (the server lists: "
                                       f"{_names(names)}); --model is the served model name")
            return model
        common = set(listed[0]).intersection(*listed[1:]) if listed else set()
        if len(common) == 1 and all(len(n) == 1 for n in listed):
            return common.pop()
        everything = sorted({n for names in listed for n in names})
        if not everything:
            raise BackendError("the server lists no model (GET /v1/models is empty)")
        raise BackendError(f"the servers list several models ({_names(everything)}); choose one with --model NAME")

    @staticmethod
    def _kind(url: str, entries: list[dict], model: str, given: str | None) -> str:
        if given is not None:
            return given
        entry = next((e for e in entries if e["id"] == model), {})
        owner = str(entry.get("owned_by") or "").lower()
        if owner in ("vllm", "sglang", "lmdeploy"):
            return owner
        if isinstance(entry.get("status"), dict):  # only transformers serve adds it (loaded / unloaded)
            return "transformers"
        return "generic"

    async def _version(self, url: str, kind: str) -> str | None:
        """The server's version where it tells (vLLM, SGLang: ``GET /version`` beside ``/v1``)."""
        if kind not in ("vllm", "sglang"):
            return None
        root = re.sub(r"/v1/?$", "", url)
        try:
            got = await self._get_json(root, "/version")
        except Exception:  # noqa: BLE001 - the version is provenance, not a requirement
            return None
        version = got.get("version") if isinstance(got, dict) else None
        return self._redact(version, 100) if version else None

    def _dialect_name(self) -> str | None:
        fields = self.servers[0].constrain_fields
        return None if fields is None else next(iter(fields))

    # -- what the engine uses -------------------------------------------------------------------

    @property
    def lanes(self) -> int:
        return self.options.concurrency

    @property
    def max_batch(self) -> int:
        return 1

    @property
    def identity(self) -> str:
        """Served model name and server kind (its decoding), never a URL: other servers resume the set."""
        return f"served:{self.model_id}@{self.server_kind}"

    def prepare_image(self, image: Image.Image) -> EncodedImage:
        """The frame's JPEG data URL, shrunk to ``max_pixels`` (aspect kept) when given."""
        mp = self.options.max_pixels
        w, h = image.size
        if mp is not None and w * h > mp:
            scale = math.sqrt(mp / (w * h))
            nw, nh = max(1, int(w * scale)), max(1, int(h * scale))
            while nw * nh > mp:
                nw, nh = (nw - 1, nh) if nw >= nh else (nw, nh - 1)
            image = image.resize((nw, nh), Image.Resampling.BICUBIC)
        buf = io.BytesIO()
        image.convert("RGB").save(buf, "JPEG", quality=JPEG_QUALITY)
        return EncodedImage("data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii"), image.size)

    def stats(self) -> dict[str, Any]:
        return {"servers": {s.url: s.stats() for s in self.servers}}

    def generate(self, requests: Sequence[GenRequest]) -> list[str]:
        """Synchronous form (one call, all requests concurrently); errors are raised."""
        outs = self.submit(requests).result()
        for o in outs:
            if isinstance(o, BaseException):
                raise o
        return outs  # type: ignore[return-value]

    def submit(self, requests: Sequence[GenRequest]) -> Future[list[str | BaseException]]:
        self._check(requests)
        loop = self._ensure_loop()
        return asyncio.run_coroutine_threadsafe(self._answer_all(list(requests)), loop)

    def close(self) -> None:
        loop, thread = self._loop, self._thread
        if loop is None:
            return
        asyncio.run_coroutine_threadsafe(self._close_clients(), loop).result(timeout=30)
        loop.call_soon_threadsafe(loop.stop)
        if thread is not None:
            thread.join(timeout=30)
        loop.close()
        self._loop = self._thread = None

    # -- requests -------------------------------------------------------------------------------

    def _check(self, requests: Sequence[GenRequest]) -> None:
        for i, req in enumerate(requests):
            if not isinstance(req, GenRequest):
                raise TypeError(f"request {i}: expected GenRequest, got {type(req).__name__}")
            if not isinstance(req.image, (EncodedImage, Image.Image)):
                raise TypeError(f"request {i}: image must be a PIL image or an EncodedImage, got {type(req.image).__name__}")
            if not isinstance(req.prompt, str) or not req.prompt:
                raise ValueError(f"request {i}: prompt must be a non-empty string")
            if req.constrained and not self.supports_constrained:
                raise BackendError(f"request {i}: {self.cannot_constrain_reason}")

    def _ensure_loop(self) -> asyncio.AbstractEventLoop:
        if self._loop is None:
            loop = asyncio.new_event_loop()
            thread = threading.Thread(target=loop.run_forever, name="realad-openai", daemon=True)
            thread.start()
            self._loop, self._thread = loop, thread
        return self._loop

    async def _close_clients(self) -> None:
        self._released = None
        for s in self.servers:
            if s.client is not None:
                await s.client.close()
                s.client = None

    def _client(self, server: _Server):
        if server.client is None:
            import openai

            server.client = openai.AsyncOpenAI(
                base_url=server.url, api_key=self._key or "EMPTY", max_retries=0, timeout=self.options.request_timeout,
                http_client=_http_client(self.options.max_answer_bytes, "--max-answer-bytes"))
        return server.client

    async def _answer_all(self, requests: list[GenRequest]) -> list[str | BaseException]:
        return list(await asyncio.gather(*(self._answer(r) for r in requests), return_exceptions=True))

    def _body(self, req: GenRequest, server: _Server) -> tuple[dict[str, Any], dict[str, Any]]:
        """(standard fields, vendor fields) of the request for ``server``; the same on every retry."""
        image = req.image if isinstance(req.image, EncodedImage) else self.prepare_image(req.image)
        body: dict[str, Any] = {
            "model": self.model_id,
            "messages": [{"role": "user", "content": [{"type": "image_url", "image_url": {"url": image.url}},
                                                      {"type": "text", "text": req.prompt}]}],
            "max_tokens": self._max_new_tokens(req),
        }
        if req.seed is None:
            body["temperature"] = 0.0
        else:
            body.update(seed=int(req.seed), temperature=self.options.temperature, top_p=self.options.top_p)
        extra = (server.constrain_fields or {}) if req.constrained else {}
        return body, extra

    async def _pick(self, tried: set[int]) -> _Server:
        """The least busy available server, preferring those this request has not failed on; waits
        while all are set aside; raises BackendUnavailable when all are down."""
        while True:
            now = time.monotonic()
            if all(s.down(now, self.options.server_down_after) for s in self.servers):
                raise BackendUnavailable("every server is down (" + "; ".join(
                    f"{s.url}: {s.last_error or 'no answer'}, failing for {now - (s.failing_since or now):.0f} s"
                    for s in self.servers) + ")")
            avail = [s for s in self.servers if s.available(now)]
            if avail:
                fresh = [s for s in avail if s.index not in tried] or avail
                server = min(fresh, key=lambda s: (s.in_flight, s.sent, s.index))
                if server.aside_until != 0.0:
                    server.probing = True  # set aside and due: this request is its probe
                return server
            due = [s.aside_until for s in self.servers if not s.probing and s.aside_until > now]
            if self._released is None:
                self._released = asyncio.Event()
            self._released.clear()
            try:  # until a request finishes or a set-aside server is due
                await asyncio.wait_for(self._released.wait(), max(0.01, min(due) - now) if due else 0.5)
            except asyncio.TimeoutError:
                pass

    async def _answer(self, req: GenRequest) -> str:
        import openai

        tried: set[int] = set()
        last = ""
        for attempt in range(self.options.max_retries + 1):
            server = await self._pick(tried)
            body, extra = self._body(req, server)
            retry_after: float | None = None
            server.in_flight += 1
            server.sent += 1
            if attempt:
                server.retried += 1
            try:
                try:  # the deadline bounds the whole request: the SDK's timeout is per read
                    completion = await asyncio.wait_for(
                        self._client(server).chat.completions.create(**body, extra_body=extra or None),
                        self.options.request_timeout)
                except Exception as exc:
                    raise _malformed(exc) or exc from None
                content = _content(completion)
            except MalformedAnswer as exc:
                last = f"malformed answer from {server.url}: {self._redact(exc)}"
                server.note_failure(last)
            except asyncio.TimeoutError:
                last = (f"timeout from {server.url}: no whole answer within {self.options.request_timeout:g} s "
                        "(--request-timeout)")
                server.timed_out()
                server.note_failure(last)
            except openai.APIStatusError as exc:
                status, msg = exc.status_code, self._redact(_server_message(exc))
                if status in (401, 403):
                    server.succeeded()  # it is alive; the key is wrong, for every request alike
                    raise BackendUnavailable(f"server {server.url} refused the API key: HTTP {status} {msg}") from None
                if status == 429:  # alive but busy: not a failure of the server; wait as it asks
                    retry_after = _retry_after(exc)
                    last = f"HTTP 429 from {server.url}: {msg}"
                    server.succeeded()
                elif status >= 500 or status == 408:
                    last = f"HTTP {status} from {server.url}: {msg}"
                    server.note_failure(last)
                else:
                    server.succeeded()
                    raise RequestRejected(f"HTTP {status} from {server.url}: {msg}") from None
            except (openai.APIError, ValueError, KeyError, IndexError, TypeError, AttributeError) as exc:
                # connection refused/reset/cut, timeouts, truncated or malformed JSON, no content
                last = f"{type(exc).__name__} from {server.url}: {self._redact(exc)}"
                if isinstance(exc, openai.APITimeoutError):
                    server.timed_out()
                server.note_failure(last)
            else:
                server.answered += 1
                server.succeeded()
                return content
            finally:
                server.in_flight -= 1
                if self._released is not None:
                    self._released.set()
            tried.add(server.index)
            if attempt < self.options.max_retries:
                backoff = min(BACKOFF_MAX_S, BACKOFF_S * 2 ** attempt) * self._rng.uniform(0.5, 1.0)
                await asyncio.sleep(max(backoff, min(retry_after or 0.0, RETRY_AFTER_MAX_S)))
        raise RequestFailed(f"{self.options.max_retries + 1} attempt(s) failed; last: {last}")


def _content(completion) -> Answer:
    """The answer text of a chat completion with its ``finish_reason``; a response without one, or whose
    content is not a string of valid Unicode, is malformed (retried)."""
    choices = getattr(completion, "choices", None)
    if not choices or not isinstance(choices, list):
        raise MalformedAnswer("the response has no choices")
    message = getattr(choices[0], "message", None)
    content = getattr(message, "content", None)
    if content is None:
        raise MalformedAnswer("the response's message has no content")
    if not isinstance(content, str):
        raise MalformedAnswer(f"the response's content is {_a(content)}, not a string")
    bad = schemas.unicode_problem(content)
    if bad:
        raise MalformedAnswer(f"the response's content is {bad}")
    reason = getattr(choices[0], "finish_reason", None)
    return Answer(content, reason if isinstance(reason, str) else None)


def _malformed(exc: BaseException) -> MalformedAnswer | None:
    """The MalformedAnswer ``exc`` is, or was raised from (the SDK may wrap what its HTTP client raised)."""
    while exc is not None:
        if isinstance(exc, MalformedAnswer):
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


def _a(value: Any) -> str:
    """``value``'s JSON type for a message: "an int", "a list", ..."""
    name = {"bool": "bool", "int": "int", "float": "float", "str": "str", "list": "list", "dict": "object",
            "NoneType": "null"}.get(type(value).__name__, type(value).__name__)
    return ("an " if name[0] in "aeiou" else "a ") + name


def _model_list_problem(listed: Any) -> str | None:
    """Why a ``GET /v1/models`` answer is not a model list (``{"data": [{"id": str}, ...]}``), or None."""
    if not isinstance(listed, dict):
        return f"{_a(listed)}, not an object with \"data\""
    if "data" not in listed:
        return 'no "data" in it'
    data = listed["data"]
    if not isinstance(data, list):
        return f'its "data" is {_a(data)}, not a list'
    for i, entry in enumerate(data):
        if not isinstance(entry, dict):
            return f'entry {i} of "data" is {_a(entry)}, not an object with an "id"'
        name = entry.get("id")
        if not isinstance(name, str) or not name:
            return f'entry {i} of "data" has an "id" that is not a non-empty string ({_a(name)})'
        bad = schemas.unicode_problem(name)
        if bad:
            return f'entry {i} of "data" has an "id" that is {bad}'
    return None


def _names(names: Sequence[str]) -> str:
    """Model names for a message: the first :data:`NAMES_SHOWN` (each cut to 100 characters), then how
    many more."""
    shown = ", ".join(printable(n if len(n) <= 100 else n[:100] + "...") for n in names[:NAMES_SHOWN])
    more = len(names) - NAMES_SHOWN
    return (shown or "nothing") + (f", ... and {more} more" if more > 0 else "")


def _server_message(exc) -> str:
    """The server's own message from an error response (OpenAI ``error.message``, FastAPI ``detail``),
    whole: :meth:`OpenAIBackend._redact` redacts the key, then cuts it."""
    body = getattr(exc, "body", None)
    if isinstance(body, dict):
        err = body.get("error", body)
        if isinstance(err, dict):
            msg = err.get("message") or err.get("detail") or body.get("detail")
            if msg:
                return str(msg)
        elif isinstance(err, str):
            return err
    response = getattr(exc, "response", None)
    text = getattr(response, "text", None) if response is not None else None
    return text or str(exc)


def _retry_after(exc) -> float | None:
    response = getattr(exc, "response", None)
    value = response.headers.get("retry-after") if response is not None else None
    if value is None:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        from email.utils import parsedate_to_datetime

        try:
            return max(0.0, parsedate_to_datetime(value).timestamp() - time.time())
        except (TypeError, ValueError):
            return None


__all__ = ["EncodedImage", "MalformedAnswer", "OpenAIBackend", "RequestFailed", "RequestRejected", "SERVER_KINDS",
           "ServedOptions", "printable", "redact_key", "redact_url"]
