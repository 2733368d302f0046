"""The annotation engine: frames in, validated and embedded annotations out, nothing lost.

For every frame the engine asks the VLM the strategy prompt and the command prompt on the same
decoded image (one load). Each answer goes through :mod:`annotate.parse`; an invalid answer is
regenerated with sampling and a seed derived from (run seed, key, prompt, attempt), up to
``max_attempts``. Every raw answer of every attempt is stored with its seed; a frame still invalid
after the last attempt is stored with its validity false and the reason. Rows reach the store in
atomic shards as the run goes, so a killed run loses at most the frames of the shard in progress,
and a rerun with the same arguments skips what is stored (resume is the default).

Structure (what a cluster executor reuses): :func:`run_annotate` is :func:`select_frames` (the
source's frames, this part of them, minus what the store has) -> :func:`annotate.scheduler.annotate_frames`
(the per-frame work over a loaded :class:`annotate.scheduler.WorkContext`: prompts, backend from
:func:`open_backend`, encoder, set identity from :func:`set_identity_for`) -> a
:class:`store.writer.StoreWriter`, counting rows with :func:`count_row` into a :class:`RunSummary`.
"""
from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import prompts as prompt_registry
import schemas
from annotate import parse
from annotate.images import DEFAULT_MAX_IMAGE_PIXELS
from schemas.errors import RealadError
from store.progress import Progress
from store.runs import new_run_id

COMMAND_MODES = ("free", "constrained", "probs")


class AnnotateError(RealadError, RuntimeError):
    """A run that cannot start: bad option, unknown prompt, model or store mismatch."""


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
    executor: str = "local"
    executor_options: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        """Options are checked when the config is built, before anything loads: AnnotateError (or the
        backend options' BackendError) with one line naming the flag."""
        from annotate.backends import BackendError, options_class
        from annotate.executors import EXECUTORS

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
        if self.part is not None:
            self.part = check_part(self.part)
        if self.executor not in EXECUTORS:
            raise AnnotateError(f"--executor must be one of {', '.join(EXECUTORS)}, got {self.executor!r}")
        if self.executor == "ray":
            from annotate.executors.ray import RayOptions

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


@dataclass
class RunSummary:
    run_id: str
    annotation_set: str
    frames_total: int = 0  # frames the source listed (after --part)
    skipped_done: int = 0  # already in the store (resume)
    processed: int = 0  # frames annotated by this run, invalid and errored ones included
    strategy_valid_first_try: int = 0
    command_valid_first_try: int = 0
    valid_first_try: int = 0  # both prompts valid on the first attempt
    regenerations: int = 0  # extra attempts, both prompts together
    strategy_invalid_final: int = 0
    command_invalid_final: int = 0
    invalid_final: int = 0  # frames with either answer still invalid after the last attempt
    data_errors: int = 0  # frames that could not be annotated (unreadable image, backend error)
    unanswered: int = 0  # frames with no answer stored at all (unreadable image, first attempts failed)
    shards: int = 0
    elapsed_s: float = 0.0
    frames_per_s: float = 0.0
    source_problems: list[str] = field(default_factory=list)
    backend_stats: dict = field(default_factory=dict)  # e.g. requests answered per server (served backends)
    stopped: str | None = None  # why the run stopped early (every server down), None when it ran to the end

    @property
    def ok(self) -> bool:
        return self.invalid_final == 0 and self.data_errors == 0

    def to_text(self) -> str:
        p = max(self.processed, 1)
        lines = [
            f"run {self.run_id}  annotation set {self.annotation_set}",
            f"frames listed {self.frames_total}, already stored {self.skipped_done}, annotated now {self.processed}"
            f" in {self.elapsed_s:.1f} s ({self.frames_per_s:.2f} frames/s), {self.shards} shard(s) written",
            f"valid first try: strategy {self.strategy_valid_first_try}/{self.processed} "
            f"({100 * self.strategy_valid_first_try / p:.1f}%), command {self.command_valid_first_try}/{self.processed} "
            f"({100 * self.command_valid_first_try / p:.1f}%); regenerations {self.regenerations}",
            f"still invalid after the last attempt: {self.invalid_final} frame(s) "
            f"(strategy {self.strategy_invalid_final}, command {self.command_invalid_final}); "
            f"data errors: {self.data_errors}",
        ]
        servers = self.backend_stats.get("servers") or {}
        if servers:
            lines.append("requests per server: " + ", ".join(
                f"{url} {st.get('answered', 0)} answered, {st.get('failed', 0)} failed" for url, st in servers.items()))
        if self.source_problems:
            lines.append(f"source problems: {len(self.source_problems)} (first: {self.source_problems[0]})")
        return "\n".join(lines)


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


def derive_seed(run_seed: int, key: str, prompt_sha256: str, attempt: int) -> int:
    """Seed of a regeneration: a pure function of (run seed, frame key, prompt, attempt), int63."""
    blob = f"{run_seed}|{key}|{prompt_sha256}|{attempt}".encode()
    return int.from_bytes(hashlib.sha256(blob).digest()[:8], "big") & 0x7FFF_FFFF_FFFF_FFFF


class Prompts:
    """The run's two prompts (id, text, sha256) and the command parser of its command mode."""

    def __init__(self, cfg: AnnotateConfig) -> None:
        try:
            self.strategy = prompt_registry.load_prompt(cfg.strategy_prompt, cfg.prompt_dirs)
            self.command = prompt_registry.load_prompt(
                cfg.command_prompt or prompt_registry.DEFAULTS[cfg.command_mode], cfg.prompt_dirs)
        except prompt_registry.PromptError as exc:
            raise AnnotateError(str(exc)) from exc
        self.mode = cfg.command_mode
        self.parse_command: Callable = parse.parse_command_probs if self.mode == "probs" else parse.parse_command


def _set_identity(cfg: AnnotateConfig, pr: Prompts, encoder_id: str, model_id: str, model_key: str) -> dict[str, str]:
    return schemas.set_identity(
        model_id=model_id, model_key=model_key, backend=cfg.backend, command_mode=cfg.command_mode,
        strategy_prompt_id=pr.strategy.id, strategy_prompt_sha256=pr.strategy.sha256,
        command_prompt_id=pr.command.id, command_prompt_sha256=pr.command.sha256, encoder_id=encoder_id)


def set_identity_for(cfg: AnnotateConfig, encoder_id: str, backend=None) -> dict[str, str]:
    """The set columns (and ``annotation_set`` id) a run of ``cfg`` writes in every row; resume
    matches stored rows against that id. A served backend's identity (served model name and server
    kind, not its URL) comes from ``backend``, built here when not given (that asks the servers)."""
    if backend is None and not _backend_class(cfg).loads_weights:
        backend = open_backend(cfg)
    return _set_identity(cfg, Prompts(cfg), encoder_id, *_model_identity(cfg, backend))


def _backend_class(cfg: AnnotateConfig):
    from annotate.backends import BackendError, backend_class

    try:
        return backend_class(cfg.backend)
    except BackendError as exc:
        raise AnnotateError(str(exc)) from exc


def _model_identity(cfg: AnnotateConfig, backend=None) -> tuple[str, str]:
    """(``model_id`` column, model key of the set id) for the run."""
    from annotate.backends import BackendError
    from annotate.identity import model_identity

    if backend is not None and backend.identity is not None:
        return backend.model_id, backend.identity
    if not cfg.model:
        raise AnnotateError(f"backend {cfg.backend!r} needs --model (a model folder, a cached hub id or 'demo')")
    try:
        return cfg.model, model_identity(cfg.model)
    except BackendError as exc:
        raise AnnotateError(str(exc)) from exc


def open_backend(cfg: AnnotateConfig):
    """Build the backend ``cfg`` names (loads the model; a served backend probes its servers) and
    check that it can run ``cfg``'s command mode."""
    from annotate.backends import get_backend

    backend = get_backend(cfg.backend, cfg.model, trust_remote_code=cfg.trust_remote_code,
                          batch_size=cfg.batch_size, **cfg.backend_options)
    check_backend(cfg, backend)
    return backend


def check_backend(cfg: AnnotateConfig, backend) -> None:
    if cfg.command_mode == "constrained" and not backend.supports_constrained:
        why = getattr(backend, "cannot_constrain_reason", None) or f"backend {cfg.backend!r} cannot constrain decoding"
        raise AnnotateError(f"{why}; use --command-mode free or probs")


def select_frames(cfg: AnnotateConfig, set_id: str, summary: RunSummary) -> list:
    """List the source's frames, keep this machine's part (``--part``), drop what the store has
    for ``set_id`` (resume; ``--retry-errors`` keeps errored ones), apply ``--limit``."""
    import store
    from annotate.sources import SourceError, open_source

    try:
        source = open_source(cfg.source, cfg.root, **cfg.source_options)
        frames = list(source.frames())
    except SourceError as exc:
        raise AnnotateError(str(exc)) from exc
    summary.source_problems = list(source.problems)
    if cfg.part is not None:
        i, n = cfg.part
        frames = [f for f in frames if part_of(f.key, n) == i]
    summary.frames_total = len(frames)
    if cfg.resume and Path(cfg.store).exists():
        todo = set(store.pending(cfg.store, [f.key for f in frames], set_id, skip_bad=cfg.skip_bad))
        if cfg.retry_errors:
            todo |= set(_errored_keys(cfg.store, set_id, cfg.skip_bad))
        summary.skipped_done = len(frames) - len(todo)
        frames = [f for f in frames if f.key in todo]
    if cfg.limit is not None:
        frames = frames[: max(0, cfg.limit)]
    return frames


def _errored_keys(store_path: str, set_id: str, skip_bad: bool) -> list[str]:
    import store

    with store.open_store(store_path, skip_bad=skip_bad) as st:
        t = st.sql("SELECT key FROM annotations WHERE annotation_set = $s AND error IS NOT NULL", {"s": set_id})
    return t.column("key").to_pylist()


def _write_run_record(cfg: AnnotateConfig, summary: RunSummary, status: str, extra: dict | None = None) -> None:
    """``STORE/runs/<run_id>.json``: the run's configuration and summary, written when the run starts
    (status ``running``; a crashed run is left so) and replaced when it ends (``finished``, or
    ``stopped`` with the reason when the backend became unavailable)."""
    from store.runs import RunRecord

    config = json.loads(json.dumps(asdict(cfg), default=str))  # JSON types: tuples become lists
    record = RunRecord.from_json(summary.run_id, {"status": status, "config": config, "summary": asdict(summary),
                                                  **(extra or {})})
    record.write(cfg.store)


def run_annotate(cfg: AnnotateConfig, *, backend=None, encoder=None, executor=None,
                 provenance: dict | None = None) -> RunSummary:
    """Annotate every pending frame of ``cfg.root`` into ``cfg.store``; see the module docstring.

    select_frames -> :func:`annotate.scheduler.annotate_frames`, run where the executor says
    (``cfg.executor``, :mod:`annotate.executors`) -> :class:`store.writer.StoreWriter`, here.
    ``backend`` and ``encoder`` may be passed already loaded (the demo and benchmarks reuse them);
    otherwise they are loaded from ``cfg``, after resume has found that there is work to do (a
    served backend is built first: it loads nothing, and an unreachable server stops the run there).
    ``executor`` replaces the one ``cfg.executor`` names (tests pass a Ray executor of their own).
    ``provenance`` goes into the run record as is (a replay: ``replayed_from``, ``overrides``;
    :mod:`annotate.replay`).
    """
    from annotate.backends import BackendUnavailable
    from annotate.executors import get_executor
    from store.encoder import EncoderError, encoder_id_for, load_encoder
    from store.writer import StoreWriter

    t0 = time.monotonic()
    pr = Prompts(cfg)
    executor = executor or get_executor(cfg)  # e.g. --executor ray without Ray installed stops here
    if backend is None and not _backend_class(cfg).loads_weights:
        backend = open_backend(cfg)  # asks the servers what they serve; nothing heavy is loaded yet
    elif backend is not None:
        check_backend(cfg, backend)
    try:
        encoder_id = encoder.id if encoder is not None else encoder_id_for(cfg.encoder)
    except EncoderError as exc:
        raise AnnotateError(str(exc)) from exc
    identity = _set_identity(cfg, pr, encoder_id, *_model_identity(cfg, backend))
    set_id = identity["annotation_set"]
    run_id = cfg.run_id or new_run_id()
    summary = RunSummary(run_id=run_id, annotation_set=set_id)
    frames = select_frames(cfg, set_id, summary)
    if not frames:
        summary.elapsed_s = time.monotonic() - t0
        if Path(cfg.store).exists():
            _write_run_record(cfg, summary, "finished", provenance)
        return summary

    if not cfg.progress:  # quiet runs (cluster logs, tests): no weight-loading bars either
        from transformers.utils import logging as hf_logging

        hf_logging.disable_progress_bar()
    executor.prepare(cfg)  # e.g. connects to the Ray cluster: a bad address stops the run before anything loads
    if encoder is None:
        try:
            encoder = load_encoder(cfg.encoder, device=executor.encoder_device(cfg))
        except EncoderError as exc:
            raise AnnotateError(str(exc)) from exc
    # the store refuses another encoder or embedding size here, before any VLM is loaded
    writer = StoreWriter(cfg.store, embedding_dim=encoder.dim, encoder_id=encoder.id, run_id=run_id)
    work = executor.start(cfg, pr, dict(identity, run_id=run_id), backend=backend, encoder=encoder)

    def record(status: str, **extra) -> None:
        summary.backend_stats = work.stats()
        _write_run_record(cfg, summary, status, {**(provenance or {}), "encoder": encoder.describe(),
                                                 "backend": dict(work.settings), **work.record(), **extra})

    record("running")
    progress = Progress(len(frames), enabled=cfg.progress)
    pending_rows: list[dict] = []

    def flush() -> None:
        if pending_rows:
            writer.write(schemas.rows_to_table(pending_rows, encoder.dim, encoder.id))
            summary.shards += 1
            pending_rows.clear()

    stopped: BackendUnavailable | None = None
    try:
        for row in work.rows(frames):
            count_row(row, summary)
            pending_rows.append(row)
            summary.processed += 1
            if len(pending_rows) >= cfg.frames_per_shard:
                flush()
            progress.update(1, {"valid_first_try": summary.valid_first_try, "regenerations": summary.regenerations,
                                "invalid_final": summary.invalid_final, "data_errors": summary.data_errors})
    except BackendUnavailable as exc:
        stopped = exc
    finally:
        work.close()
    flush()  # finished rows are kept, also when the backend stopped the run
    progress.close()
    summary.elapsed_s = time.monotonic() - t0
    summary.frames_per_s = summary.processed / summary.elapsed_s if summary.elapsed_s > 0 else 0.0
    if stopped is not None:
        summary.stopped = str(stopped)
        record("stopped", error=str(stopped))
        raise BackendStopped(
            f"{stopped}; the run stopped after {summary.processed} of {len(frames)} frames "
            f"({summary.shards} shard(s) kept in {cfg.store}); rerun the same command to resume") from stopped
    record("finished")
    return summary


class BackendStopped(AnnotateError):
    """The backend became unavailable mid-run (every server down): finished frames were committed."""


def _encoder_device(cfg: AnnotateConfig) -> str:
    """The text encoder runs where the VLM runs (CUDA when asked for and present), else on the CPU."""
    from annotate.backends import BackendOptions

    dev = str(cfg.backend_options.get("device") or BackendOptions.device)
    if dev == "cpu":
        return "cpu"
    import torch

    return dev if dev != "auto" and torch.cuda.is_available() else ("cuda" if torch.cuda.is_available() else "cpu")


def count_row(row: dict, s: RunSummary) -> None:
    """Add a finished row to the summary's counts (a cluster driver sums its workers' rows the same way)."""
    if row.get("error") and not row.get("strategy_raw") and not row.get("command_raw"):
        s.data_errors += 1
        s.unanswered += 1
        return
    if row.get("error"):
        s.data_errors += 1
    s.regenerations += max(0, row.get("strategy_attempts", 0) - 1) + max(0, row.get("command_attempts", 0) - 1)
    sv, cv = bool(row.get("strategy_valid")), bool(row.get("command_valid"))
    s1 = sv and row.get("strategy_attempts") == 1
    c1 = cv and row.get("command_attempts") == 1
    s.strategy_valid_first_try += s1
    s.command_valid_first_try += c1
    s.valid_first_try += s1 and c1
    s.strategy_invalid_final += not sv
    s.command_invalid_final += not cv
    s.invalid_final += (not sv) or (not cv)


__all__ = ["AnnotateConfig", "RunSummary", "AnnotateError", "BackendStopped", "Prompts", "run_annotate",
           "set_identity_for", "select_frames", "open_backend", "count_row", "part_of", "parse_part", "check_part",
           "derive_seed",
           "COMMAND_MODES"]
