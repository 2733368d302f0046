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
(the per-frame work over a loaded :class:`annotate.context.WorkContext`: prompts, backend from
:func:`annotate.context.open_backend`, encoder, set identity from
:func:`annotate.context.set_identity_for`) -> a
:class:`store.writer.StoreWriter`, counting rows with :func:`count_row` into a :class:`RunSummary`.

The run's configuration is :mod:`annotate.config`, its context (prompts, backend, identity)
:mod:`annotate.context`; this module, on top of both, re-exports what a caller of
:func:`run_annotate` needs from them (``from annotate.engine import AnnotateConfig, run_annotate``).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import schemas
from annotate.backends import BackendUnavailable
from annotate.config import (
    COMMAND_MODES,
    AnnotateConfig,
    AnnotateError,
    BackendStopped,
    check_part,
    parse_part,
    part_of,
)
from annotate.context import (
    Prompts,
    backend_class_of,
    check_backend,
    derive_seed,
    identity_columns,
    model_identity_of,
    open_backend,
    set_identity_for,
)
from annotate.executors import get_executor
from annotate.sources import SourceError, open_source
from store.encoder import EncoderError, encoder_id_for, load_encoder
from store.progress import Progress
from store.reader import open_store, pending
from store.runs import RunRecord, new_run_id
from store.writer import StoreWriter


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


def select_frames(cfg: AnnotateConfig, set_id: str, summary: RunSummary) -> list:
    """List the source's frames, keep this machine's part (``--part``), drop what the store has
    for ``set_id`` (resume; ``--retry-errors`` keeps errored ones), apply ``--limit``."""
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
        todo = set(pending(cfg.store, [f.key for f in frames], set_id, skip_bad=cfg.skip_bad))
        if cfg.retry_errors:
            todo |= set(_errored_keys(cfg.store, set_id, cfg.skip_bad))
        summary.skipped_done = len(frames) - len(todo)
        frames = [f for f in frames if f.key in todo]
    if cfg.limit is not None:
        frames = frames[: max(0, cfg.limit)]
    return frames


def _errored_keys(store_path: str, set_id: str, skip_bad: bool) -> list[str]:
    with open_store(store_path, skip_bad=skip_bad) as st:
        t = st.sql("SELECT key FROM annotations WHERE annotation_set = $s AND error IS NOT NULL", {"s": set_id})
    return t.column("key").to_pylist()


def _write_run_record(cfg: AnnotateConfig, summary: RunSummary, status: str, extra: dict | None = None) -> None:
    """``STORE/runs/<run_id>.json``: the run's configuration and summary, written when the run starts
    (status ``running``; a crashed run is left so) and replaced when it ends (``finished``, or
    ``stopped`` with the reason when the backend became unavailable)."""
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
    t0 = time.monotonic()
    pr = Prompts(cfg)
    executor = executor or get_executor(cfg)  # e.g. --executor ray without Ray installed stops here
    if backend is None and not backend_class_of(cfg).loads_weights:
        backend = open_backend(cfg)  # asks the servers what they serve; nothing heavy is loaded yet
    elif backend is not None:
        check_backend(cfg, backend)
    try:
        encoder_id = encoder.id if encoder is not None else encoder_id_for(cfg.encoder)
    except EncoderError as exc:
        raise AnnotateError(str(exc)) from exc
    identity = identity_columns(cfg, pr, encoder_id, *model_identity_of(cfg, backend))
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
