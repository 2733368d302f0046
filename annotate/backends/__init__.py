"""Generation backends: one interface over the VLMs that write strategies and commands.

A backend takes :class:`GenRequest` s (an image, a prompt, greedy or seeded sampling, optionally
constrained to the 81 canonical command answers) and returns one answer string per request, in
input order. Greedy requests are batched; seeded requests run one at a time after seeding the
RNGs, so a regeneration reproduces whatever else was in the call.

Backends (:data:`BACKENDS`):

- ``hf``: any image-text-to-text model transformers supports natively (Qwen2-VL, Qwen2.5-VL,
  Qwen3-VL, MiniCPM-V 4.x, ...), through ``AutoProcessor`` + ``AutoModelForImageTextToText`` and
  the model's chat template. Supports constrained decoding.
- ``minicpm-v2.5`` / ``qwen-vl-chat``: hub "remote code" models (the paper's MiniCPM-Llama3-V-2.5,
  Qwen-VL-Chat v1) through their own ``model.chat``. They run code shipped with the weights, so
  they refuse to start unless ``trust_remote_code`` is set (the ``--trust-remote-code`` flag).

- ``openai``: a served model behind any OpenAI-compatible chat-completions server (vLLM, SGLang,
  LMDeploy, ``transformers serve``), many requests in flight over one or several servers
  (:mod:`annotate.backends.openai`). Building it loads nothing: it asks the servers what they serve.

Models are resolved by :func:`resolve_model`: ``"demo"`` (the bundled demo model), a local folder,
or a hub id already in the local cache. Nothing is ever downloaded.

How the engine drives a backend (:mod:`annotate.scheduler`): ``lanes`` calls in flight at once,
each of up to ``max_batch`` requests, started with :meth:`Backend.submit`. An in-process model is one
lane of ``batch_size`` requests (``generate`` runs in a lane thread); a served backend is
``concurrency`` lanes of one request each.
"""
from __future__ import annotations

import abc
import importlib
import os
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

from PIL import Image

from schemas.errors import RealadError
from schemas.fields import check_types

#: The folder of the bundled demo model (package data, built by ``annotate.demo.train``).
DEMO_MODEL_DIR = Path(__file__).resolve().parent.parent / "demo" / "model"
DEMO_MODEL_HINT = "build it with `python -m annotate.demo.train` (about 20 minutes on 2 CPU cores)"


class BackendError(RealadError, RuntimeError):
    """A backend that cannot be built or cannot run a request; the message says what and why."""


class BackendUnavailable(BackendError):
    """The backend can answer no more requests (every server is down): the run stops, keeping what it
    committed; a rerun resumes."""


@dataclass
class GenRequest:
    """One generation: the frame's image, the prompt text and how to decode.

    ``seed=None`` decodes greedily (batched); an int samples with that seed (run alone, so the
    answer depends only on the request). ``constrained=True`` restricts the answer to the 81
    canonical command answers. ``max_new_tokens=None`` uses the backend's default.
    """

    image: Image.Image
    prompt: str
    seed: int | None = None
    constrained: bool = False
    max_new_tokens: int | None = None


#: The smallest image a VLM takes: one 28x28 patch (14-pixel ViT patches merged 2x2, as Qwen2-VL does).
PATCH_SIDE = 28
MIN_PIXELS = PATCH_SIDE * PATCH_SIDE


@dataclass(frozen=True)
class BackendOptions:
    """Options every backend receives (see :func:`get_backend`); the CLI flags of the same names
    take their defaults and help from here (:mod:`annotate.cli.fields`).

    ``device`` defaults to ``auto`` (CUDA when a GPU is visible, else the CPU) in the Python API as
    on the CLI: the same command or script then uses the GPU of a GPU node and still runs on a
    laptop, and the device actually used is recorded in the run record's backend settings. Pass
    ``cpu`` to keep a GPU box's GPU free (greedy answers can differ in the last float bits between
    devices, so a comparison run should name its device).

    Attributes:
        trust_remote_code: Allow the model's own hub code to run (minicpm-v2.5, qwen-vl-chat).
        device: cpu | cuda | cuda:N | auto (CUDA when a GPU is visible, else cpu).
        dtype: auto | float32 | bfloat16 | float16.
        attn_implementation: e.g. sdpa, flash_attention_2, eager.
        max_pixels: Pixel budget per image for the processor.
        max_new_tokens: Tokens per answer at most.
        batch_size: Frames per generation batch.
        temperature: Sampling temperature of regenerations.
        top_p: Nucleus sampling of regenerations.
    """

    trust_remote_code: bool = False
    device: str = "auto"
    dtype: str = "auto"
    attn_implementation: str | None = None
    max_pixels: int | None = None
    max_new_tokens: int = 256
    batch_size: int = 8
    temperature: float = 0.7
    top_p: float = 0.9

    #: Field -> the name a refusal gives it, where that is not ``--field-name``.
    FLAGS: ClassVar[dict[str, str]] = {}

    def __post_init__(self) -> None:
        """Values no backend can use are refused here, when the options are built (before any model
        loads), with one line naming the CLI flag: first a value of the wrong type (a run record's
        ``"5"``), then one out of range."""
        check_types(self, BackendError, self.FLAGS)
        if self.batch_size < 1:
            raise BackendError(f"--batch-size must be >= 1, got {self.batch_size}")
        if self.max_new_tokens < 1:
            raise BackendError(f"--max-new-tokens must be >= 1, got {self.max_new_tokens}")
        if not self.temperature > 0:  # also NaN; regenerations sample, and sampling needs a temperature > 0
            raise BackendError(f"--temperature must be > 0 (regenerations sample), got {self.temperature}")
        if not 0 < self.top_p <= 1:
            raise BackendError(f"--top-p must be in (0, 1], got {self.top_p}")
        if self.max_pixels is not None and self.max_pixels < MIN_PIXELS:
            raise BackendError(f"--max-pixels must be at least one {PATCH_SIDE}x{PATCH_SIDE} patch "
                               f"({MIN_PIXELS} pixels), got {self.max_pixels}")


class Backend(abc.ABC):
    """A loaded model that answers :class:`GenRequest` s.

    ``name`` is the backend's registry name, ``model_id`` what the user asked for (``"demo"``, a
    folder, a hub id) and ``model_path`` the folder it was loaded from. ``supports_constrained``
    says whether ``GenRequest.constrained`` can be honoured; callers that need it check at start.
    ``settings`` holds the resolved generation settings, for provenance records.
    """

    name: ClassVar[str]
    supports_constrained: ClassVar[bool] = False
    needs_remote_code: ClassVar[bool] = False
    #: False for backends that talk to servers: building them is cheap (it probes the servers), so
    #: the engine builds them first and a server that is not there stops the run before anything loads.
    loads_weights: ClassVar[bool] = True

    def __init__(self, model_id: str, model_path: Path, options: BackendOptions) -> None:
        self.model_id = model_id
        self.model_path = model_path
        self.options = options
        self.settings: dict[str, Any] = {
            "backend": self.name,
            "max_new_tokens": options.max_new_tokens,
            "temperature": options.temperature,
            "top_p": options.top_p,
            "max_pixels": options.max_pixels,
        }
        #: Pixels the model's processor resizes every image down to (None: unknown). The engine
        #: decodes large JPEGs at a reduced DCT scale that still keeps this many pixels.
        self.pixel_budget: int | None = options.max_pixels

    @abc.abstractmethod
    def generate(self, requests: Sequence[GenRequest]) -> list[str]:
        """One answer per request, in the order of ``requests``."""

    # -- what the scheduler (annotate.scheduler) uses --------------------------------------------

    @property
    def lanes(self) -> int:
        """Calls the scheduler keeps in flight at once (an in-process model: one)."""
        return 1

    @property
    def max_batch(self) -> int:
        """Requests per call at most."""
        return self.options.batch_size

    @property
    def identity(self) -> str | None:
        """The model identity the annotation set records, when the backend knows it better than the
        model folder does (a served model: its name and server kind); None: from the folder."""
        return None

    def prepare_image(self, image: Image.Image) -> Any:
        """What the requests of a frame carry as their image (run once per frame, in a decoding
        thread): the PIL image itself here; a served backend encodes it once for both prompts."""
        return image

    def submit(self, requests: Sequence[GenRequest]) -> Future[list[str | BaseException]]:
        """Start answering ``requests`` (one lane); the future gives one answer or exception per
        request, in order. Here: ``generate`` in a lane thread; if the whole call fails, the requests
        are retried one by one so that one bad frame fails alone."""
        if getattr(self, "_lane_pool", None) is None:
            self._lane_pool = ThreadPoolExecutor(max_workers=self.lanes, thread_name_prefix=f"realad-{self.name}")
        return self._lane_pool.submit(self._generate_each, list(requests))

    def _generate_each(self, requests: list[GenRequest]) -> list[str | BaseException]:
        try:
            return list(self.generate(requests))
        except Exception as exc:  # noqa: BLE001 - recorded per request by the scheduler
            if len(requests) == 1:
                return [exc]
        outs: list[str | BaseException] = []
        for req in requests:
            try:
                outs.extend(self.generate([req]))
            except Exception as exc:  # noqa: BLE001
                outs.append(exc)
        return outs

    def stats(self) -> dict[str, Any]:
        """Counters for the run's summary and record (a served backend: requests per server)."""
        return {}

    def close(self) -> None:
        """Release lane threads and connections (the backend may be used again afterwards)."""
        pool = getattr(self, "_lane_pool", None)
        if pool is not None:
            pool.shutdown(wait=True)
            self._lane_pool = None

    def _check_requests(self, requests: Sequence[GenRequest]) -> None:
        """Reject malformed requests up front, naming the request (index) and the problem."""
        for i, req in enumerate(requests):
            if not isinstance(req, GenRequest):
                raise TypeError(f"request {i}: expected GenRequest, got {type(req).__name__}")
            if not isinstance(req.image, Image.Image):
                raise TypeError(f"request {i}: image must be a PIL image, got {type(req.image).__name__}")
            if not isinstance(req.prompt, str) or not req.prompt:
                raise ValueError(f"request {i}: prompt must be a non-empty string")
            if req.max_new_tokens is not None and req.max_new_tokens < 1:
                raise ValueError(f"request {i}: max_new_tokens must be >= 1, got {req.max_new_tokens}")
            if req.constrained and not self.supports_constrained:
                raise BackendError(
                    f"request {i}: constrained decoding is not supported by the {self.name!r} backend; "
                    "use command mode 'free' or 'probs' with it, or the 'hf' backend"
                )

    def _max_new_tokens(self, req: GenRequest) -> int:
        return req.max_new_tokens if req.max_new_tokens is not None else self.options.max_new_tokens


class Registered(NamedTuple):
    """Where a backend's class and its options' dataclass live, as ``"module:Class"`` (imported on use)."""

    backend: str
    #: the options dataclass, when it extends :class:`BackendOptions` (``None``: BackendOptions itself)
    options: str | None = None


#: Registry: backend name -> where its class and options live. Both are imported only on use, and
#: apart, so that checking a config's options imports no model code (``hf`` imports torch and
#: transformers) and unused backends cost nothing.
BACKENDS: dict[str, Registered] = {
    "hf": Registered("annotate.backends.hf:HFBackend"),
    "minicpm-v2.5": Registered("annotate.backends.remote:MiniCPMV25Backend"),
    "qwen-vl-chat": Registered("annotate.backends.remote:QwenVLChatBackend"),
    "openai": Registered("annotate.backends.openai:OpenAIBackend", "annotate.backends.openai:ServedOptions"),
}


def _registered(name: str) -> Registered:
    if name not in BACKENDS:
        raise BackendError(f"unknown backend {name!r}; known: {', '.join(BACKENDS)}")
    return BACKENDS[name]


def _load(where: str) -> Any:
    module, cls = where.split(":")
    return getattr(importlib.import_module(module), cls)


def options_class(name: str) -> type[BackendOptions]:
    """The options dataclass of backend ``name`` (clear error listing the known backends)."""
    options = _registered(name).options
    return BackendOptions if options is None else _load(options)


def backend_class(name: str) -> type[Backend]:
    """The class registered under ``name`` (clear error listing the known names)."""
    return _load(_registered(name).backend)


def resolve_model(model: str | os.PathLike) -> Path:
    """The local folder holding ``model``; never downloads.

    ``"demo"`` is the bundled demo model; an existing folder is used as is; anything else is a hub
    id looked up in the local Hugging Face cache only (``local_files_only``).
    """
    s = str(model)
    if s == "demo":
        if not (DEMO_MODEL_DIR / "config.json").is_file():
            raise BackendError(f"demo model not found at {DEMO_MODEL_DIR}; {DEMO_MODEL_HINT}")
        return DEMO_MODEL_DIR
    path = Path(s).expanduser()
    if path.is_dir():
        if not (path / "config.json").is_file():
            raise BackendError(f"model folder {path} has no config.json; is it a transformers model folder?")
        return path.resolve()
    if path.exists():
        raise BackendError(f"model path {path} is a file; expected a model folder or a hub id")
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HFValidationError, LocalEntryNotFoundError

    try:
        return Path(snapshot_download(s, local_files_only=True))
    except HFValidationError:
        raise BackendError(f"model {s!r} is not a folder and not a valid hub id") from None
    except (LocalEntryNotFoundError, FileNotFoundError, OSError):
        raise BackendError(
            f"model {s!r} is neither a local folder nor in the local Hugging Face cache "
            f"({os.environ.get('HF_HUB_CACHE') or os.environ.get('HF_HOME') or '~/.cache/huggingface'}); "
            f"nothing is downloaded at run time: fetch it beforehand (`hf download {s}`) or pass its folder"
        ) from None


def get_backend(name: str, model: str | os.PathLike | None, **options: Any) -> Backend:
    """Load ``model`` with backend ``name``; ``options`` are the fields of :class:`BackendOptions`."""
    cls = backend_class(name)
    opts_class = options_class(name)
    known = opts_class.__dataclass_fields__
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise BackendError(f"unknown backend option(s) {', '.join(unknown)}; known: {', '.join(known)}")
    opts = opts_class(**options)
    if cls.needs_remote_code and not opts.trust_remote_code:
        raise BackendError(
            f"backend {name!r} runs the model's own Python code (hub remote code); refusing without "
            "trust_remote_code (CLI: --trust-remote-code). Only pass it for model folders you trust."
        )
    if not cls.loads_weights:  # a served model: ``model`` is the served name (None: ask the server)
        return cls(None if model is None else str(model), None, opts)
    if model is None:
        raise BackendError(f"backend {name!r} needs a model (--model: a folder, a cached hub id or 'demo')")
    return cls(str(model), resolve_model(model), opts)


__all__ = [
    "BACKENDS",
    "Backend",
    "BackendError",
    "BackendOptions",
    "BackendUnavailable",
    "DEMO_MODEL_DIR",
    "GenRequest",
    "backend_class",
    "options_class",
    "get_backend",
    "resolve_model",
]
