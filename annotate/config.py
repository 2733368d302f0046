"""The configuration of an annotation run and its checks: :class:`AnnotateConfig` (what
``realad annotate`` is given and a run record holds), :class:`RayOptions` (``--executor ray``), the
command modes and executor names, ``--part`` parsing, and the run's errors.

Everything here is checked when it is built, before anything loads, so the Python API, the CLI and
a replayed run refuse the same values with the same one-line :class:`AnnotateError`. The run's
context (:mod:`annotate.context`), the scheduler, the executors and the engine all build on it.
"""
from __future__ import annotations

import dataclasses
import hashlib
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import prompts as prompt_registry
from annotate.backends import BackendError, options_class
from annotate.backends.openai import redact_url
from annotate.images import DEFAULT_MAX_IMAGE_PIXELS
from schemas import IMAGE_POLICIES
from schemas.errors import RealadError
from schemas.fields import check_types

COMMAND_MODES = ("free", "constrained", "probs")
#: Where a run's per-frame work can run (``--executor``; :mod:`annotate.executors`).
EXECUTORS = ("local", "ray")


class AnnotateError(RealadError, RuntimeError):
    """A run that cannot start: bad option, unknown prompt, model or store mismatch."""


class BackendStopped(AnnotateError):
    """The backend became unavailable mid-run (every server down): finished frames were committed."""


def check_ray_address(address: str | None, flag: str = "--ray-address") -> None:
    """A one-line AnnotateError, the address redacted, when ``address`` carries a user name or password:
    Ray does not read one from the address, and the run record would keep it."""
    if address and redact_url(address) != address:
        raise AnnotateError(f"{flag} {redact_url(address)}: a user name or password in a Ray address is not "
                            "used by Ray and would be kept in the run record; give HOST:PORT or ray://HOST:PORT")


@dataclasses.dataclass(frozen=True)
class RayOptions:
    """The options of ``--executor ray`` (``AnnotateConfig.executor_options``; CLI flags of the same
    names, ``address`` being ``--ray-address``). ``None`` picks the default once the cluster is
    known (:meth:`RayExecutor.prepare`).

    Attributes:
        address: HOST:PORT of the Ray head, or ray://HOST:10001 (default: RAY_ADDRESS, a cluster
            `ray start` began on this machine, else a new local Ray).
        workers: Worker actors, each loading the model once (default: the cluster's GPUs /
            --gpus-per-worker, else 1).
        gpus_per_worker: GPUs per worker, fractions allowed (0.5: two small models per GPU; default 1
            for in-process models on a GPU cluster, else 0).
        cpus_per_worker: CPUs per worker (fractions allowed).
        frames_per_task: Frames per Ray task, redone whole if its worker dies (default 4 x
            --batch-size, or 2 x each worker's share of --concurrency).
    """

    address: str | None = None
    workers: int | None = None
    gpus_per_worker: float | None = None
    cpus_per_worker: float = 1.0
    frames_per_task: int | None = None

    #: Field -> the name a refusal gives it, where that is not ``--field-name``.
    FLAGS: ClassVar[dict[str, str]] = {"address": "--ray-address"}

    def __post_init__(self) -> None:
        check_types(self, AnnotateError, self.FLAGS)  # a run record's "x" for --workers is refused here
        check_ray_address(self.address)
        if self.workers is not None and self.workers < 1:
            raise AnnotateError(f"--workers must be >= 1, got {self.workers}")
        if self.gpus_per_worker is not None and not self.gpus_per_worker >= 0:
            raise AnnotateError(f"--gpus-per-worker must be >= 0, got {self.gpus_per_worker}")
        if not self.cpus_per_worker > 0:
            raise AnnotateError(f"--cpus-per-worker must be > 0, got {self.cpus_per_worker}")
        if self.frames_per_task is not None and self.frames_per_task < 1:
            raise AnnotateError(f"--frames-per-task must be >= 1, got {self.frames_per_task}")


@dataclass
class AnnotateConfig:
    """Everything a ``realad annotate`` run is given; ``STORE/runs/<run_id>.json`` records it and
    ``realad annotate --from-run`` builds it again from there. The CLI takes its defaults and help
    texts from here (:mod:`annotate.cli.fields`), and every value is checked when the config is
    built (:meth:`__post_init__`), so the Python API, the CLI and a replayed run refuse the same
    values with the same one-line :class:`AnnotateError`.

    Attributes:
        root: Dataset root (nuScenes root, Bench2Drive root, image folder, or manifest file).
        store: Store folder (created if absent).
        model: Local model folder, cached hub id, or 'demo' (the bundled demo model); with --backend
            openai the served model name (default: the only one the server lists).
        source: Where the frames come from: nuscenes | bench2drive | folder | manifest (the CLI asks
            for it, with no default: a nuScenes root read as a folder of images would be annotated
            without a word of warning).
        backend: hf | minicpm-v2.5 | qwen-vl-chat | openai (a served model: --server).
        command_mode: free (paper's one-hot prompt) | constrained | probs.
        strategy_prompt: Prompt id or .txt path.
        command_prompt: Prompt id or .txt path (default: the paper's prompt for the mode).
        prompt_dirs: Extra folder of NAME.txt prompts.
        encoder: 'default' (all-MiniLM-L6-v2, bundled) or a local encoder folder.
        max_attempts: Answers per prompt and frame at most (1 = no regeneration).
        seed: Run seed; regeneration seeds derive from (seed, key, prompt, attempt).
        batch_size: Frames per generation batch.
        limit: Annotate at most this many pending frames.
        part: i/N: annotate only this machine's deterministic part of the keys (a (i, N) pair in
            Python; --shard is an alias of --part).
        frames_per_shard: Frames per committed store shard (a Parquet file of the store).
        resume: Skip frames the store already has for this annotation set (--no-resume: annotate
            them again, newest wins).
        retry_errors: Annotate again the stored frames that had a data error.
        skip_bad: Resume past unreadable shards of the store (they are reported).
        source_options: The source's own options (nuscenes: version, split; bench2drive: read_anno).
        backend_options: The fields of BackendOptions (or ServedOptions for --backend openai) other
            than batch_size and trust_remote_code, which are fields here.
        image_workers: Threads decoding images ahead of the model.
        progress: Show the progress bar (--quiet: none).
        trust_remote_code: Allow the model's own hub code to run (minicpm-v2.5, qwen-vl-chat).
        run_id: The run's id (default: a new one, UTC time and a random suffix).
        image_policy: What image the VLM is sent: frame (the frame) | blank (a mid-grey image of the
            frame's size: the blind baseline, its own annotation set; docs/quality.md).
        max_image_pixels: Largest image size (width x height, as its header declares) decoded; a
            larger one is the frame's error (decompression bombs).
        executor: Where the model runs: local (this process) | ray (a pool of Ray workers; the store
            is written here).
        executor_options: The fields of RayOptions for --executor ray (empty for local).
    """

    root: str
    store: str
    model: str | None
    source: str = "folder"
    backend: str = "hf"
    command_mode: str = "free"
    strategy_prompt: str = prompt_registry.STRATEGY
    command_prompt: str | None = None
    prompt_dirs: Sequence[str] = ()
    encoder: str = "default"
    max_attempts: int = 5
    seed: int = 0
    batch_size: int = 8
    limit: int | None = None
    part: tuple[int, int] | None = None
    frames_per_shard: int = 256
    resume: bool = True
    retry_errors: bool = False
    skip_bad: bool = False
    source_options: dict = field(default_factory=dict)
    backend_options: dict = field(default_factory=dict)
    image_workers: int = 4
    progress: bool = True
    trust_remote_code: bool = False
    run_id: str | None = None
    max_image_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
    image_policy: str = "frame"
    executor: str = "local"
    executor_options: dict = field(default_factory=dict)

    #: Field -> the name a refusal gives it, where that is not ``--field-name``.
    FLAGS: ClassVar[dict[str, str]] = {"root": "ROOT", "store": "--store", "prompt_dirs": "--prompt-dir",
                                       "progress": "progress (--quiet)", "source_options": "source_options",
                                       "backend_options": "backend_options", "executor_options": "executor_options"}
    #: Fields that name files or folders: an ``os.PathLike`` is taken as its path string.
    PATH_FIELDS: ClassVar[tuple[str, ...]] = ("root", "store", "model", "strategy_prompt", "command_prompt", "encoder")

    def __post_init__(self) -> None:
        """Options are checked when the config is built, before anything loads: AnnotateError (or the
        backend options' BackendError) with one line naming the flag. First each field's type (a run
        record is JSON anyone may have edited: ``"5"``, ``2.5``, ``"no"``, ``null`` are refused there,
        not after the model has loaded), then the values."""
        for name in self.PATH_FIELDS:
            if isinstance(getattr(self, name), os.PathLike):
                setattr(self, name, os.fspath(getattr(self, name)))
        if isinstance(self.prompt_dirs, (list, tuple)):
            self.prompt_dirs = tuple(os.fspath(d) if isinstance(d, os.PathLike) else d for d in self.prompt_dirs)
        check_types(self, AnnotateError, self.FLAGS)
        if self.command_mode not in COMMAND_MODES:
            raise AnnotateError(f"--command-mode must be one of {', '.join(COMMAND_MODES)}, got {self.command_mode!r}")
        if self.max_attempts < 1:
            raise AnnotateError(f"--max-attempts must be >= 1, got {self.max_attempts}")
        if self.batch_size < 1:
            raise AnnotateError(f"--batch-size must be >= 1, got {self.batch_size}")
        if self.frames_per_shard < 1:
            raise AnnotateError(f"--frames-per-shard must be >= 1, got {self.frames_per_shard}")
        if self.image_workers < 1:
            raise AnnotateError(f"--image-workers must be >= 1, got {self.image_workers}")
        if self.limit is not None and self.limit < 0:
            raise AnnotateError(f"--limit must be >= 0, got {self.limit}")
        if self.max_image_pixels < 1:
            raise AnnotateError(f"--max-image-pixels must be >= 1, got {self.max_image_pixels}")
        if self.image_policy not in IMAGE_POLICIES:
            raise AnnotateError(f"--image-policy must be one of {', '.join(IMAGE_POLICIES)}, got {self.image_policy!r}")
        if self.part is not None:
            self.part = check_part(self.part)
        if self.executor not in EXECUTORS:
            raise AnnotateError(f"--executor must be one of {', '.join(EXECUTORS)}, got {self.executor!r}")
        if self.executor == "ray":
            unknown = sorted(set(self.executor_options) - set(RayOptions.__dataclass_fields__))
            if unknown:
                raise AnnotateError(f"unknown ray executor option(s) {', '.join(unknown)}")
            RayOptions(**self.executor_options)  # its __post_init__ checks the values
        for folder in self.prompt_dirs:
            if not Path(folder).is_dir():
                raise AnnotateError(f"--prompt-dir {folder}: {'not a folder' if Path(folder).exists() else 'not found'}")
        self.backend_options = dict(self.backend_options)
        if isinstance(self.backend_options.get("servers"), list):  # a run record's JSON list
            self.backend_options["servers"] = tuple(self.backend_options["servers"])
        try:
            opts_class = options_class(self.backend)  # an unknown backend is refused here; imports no model code
        except BackendError as exc:
            raise AnnotateError(str(exc)) from exc
        unknown = sorted(set(self.backend_options) - set(opts_class.__dataclass_fields__))
        if unknown:
            flags = ", ".join("--" + k.replace("_", "-") for k in unknown)
            raise AnnotateError(f"{flags}: not an option of --backend {self.backend}")
        common = {k: v for k, v in self.backend_options.items() if k in opts_class.__dataclass_fields__}
        opts_class(**dict(common, batch_size=self.batch_size))  # its __post_init__ checks the values


def part_of(key: str, n: int) -> int:
    """Deterministic part (machine index) of ``key`` among ``n`` (stable across runs, Python versions, hosts)."""
    return int.from_bytes(hashlib.sha256(key.encode("utf-8")).digest()[:8], "big") % n


def parse_part(spec: str) -> tuple[int, int]:
    """``"i/N"`` (``--part``, alias ``--shard``) -> (i, N) with 0 <= i < N."""
    try:
        i_s, n_s = spec.split("/")
        i, n = int(i_s), int(n_s)
    except ValueError:
        raise AnnotateError(f"--part must look like i/N (e.g. 0/4), got {spec!r}") from None
    return check_part((i, n))


def check_part(part) -> tuple[int, int]:
    """``(i, N)`` (a tuple, or the list a run record holds) checked: 0 <= i < N."""
    try:
        i, n = (int(v) for v in part)
    except (TypeError, ValueError):
        raise AnnotateError(f"--part must be i/N (e.g. 0/4), got {part!r}") from None
    if n < 1 or not 0 <= i < n:
        raise AnnotateError(f"--part {i}/{n}: need 0 <= i < N")
    return i, n


__all__ = ["COMMAND_MODES", "EXECUTORS", "AnnotateConfig", "AnnotateError", "BackendStopped", "RayOptions",
           "check_part", "check_ray_address", "parse_part", "part_of"]
