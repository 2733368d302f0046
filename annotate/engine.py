"""The annotation engine: frames in, validated and embedded annotations out, nothing lost.

For every frame the engine asks the VLM the strategy prompt and the command prompt on the same
decoded image (one load). Each answer goes through :mod:`annotate.parse`; an invalid answer is
regenerated with sampling and a seed derived from (run seed, key, prompt, attempt), up to
``max_attempts``. Every raw answer of every attempt is stored with its seed; a frame still invalid
after the last attempt is stored with its validity false and the reason. Rows reach the store in
atomic shards as the run goes, so a killed run loses at most the frames of the shard in progress,
and a rerun with the same arguments skips what is stored (resume is the default).
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import time
import uuid
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import prompts as prompt_registry
import schemas
from annotate import parse
from annotate.images import prefetch
from annotate.progress import Progress

COMMAND_MODES = ("free", "constrained", "probs")


class AnnotateError(RuntimeError):
    """A run that cannot start: bad option, unknown prompt, model or store mismatch."""


@dataclass
class AnnotateConfig:
    root: str
    store: str
    model: str
    source: str = "folder"
    backend: str = "hf"
    command_mode: str = "free"
    strategy_prompt: str = prompt_registry.STRATEGY
    command_prompt: str | None = None  # default: the paper's prompt for the command mode
    prompt_dirs: Sequence[str] = ()
    encoder: str = "default"
    max_attempts: int = 5
    seed: int = 0
    batch_size: int = 8
    limit: int | None = None
    shard: tuple[int, int] | None = None  # (i, n): this machine's share of the keys
    frames_per_shard: int = 256
    resume: bool = True
    retry_errors: bool = False
    skip_bad: bool = False  # resume past unreadable shards of the store (reported by the store)
    source_options: dict = field(default_factory=dict)
    backend_options: dict = field(default_factory=dict)
    image_workers: int = 4
    progress: bool = True
    trust_remote_code: bool = False
    run_id: str | None = None


@dataclass
class RunSummary:
    run_id: str
    annotation_set: str
    frames_total: int = 0  # frames the source listed (after --shard)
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
    shards: int = 0
    elapsed_s: float = 0.0
    frames_per_s: float = 0.0
    source_problems: list[str] = field(default_factory=list)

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
        if self.source_problems:
            lines.append(f"source problems: {len(self.source_problems)} (first: {self.source_problems[0]})")
        return "\n".join(lines)


def shard_of(key: str, n: int) -> int:
    """Deterministic machine index of ``key`` among ``n`` (stable across runs, Python versions, hosts)."""
    return int.from_bytes(hashlib.sha256(key.encode("utf-8")).digest()[:8], "big") % n


def parse_shard(spec: str) -> tuple[int, int]:
    """``"i/N"`` -> (i, N) with 0 <= i < N."""
    try:
        i_s, n_s = spec.split("/")
        i, n = int(i_s), int(n_s)
    except ValueError:
        raise AnnotateError(f"--shard must look like i/N (e.g. 0/4), got {spec!r}") from None
    if n < 1 or not 0 <= i < n:
        raise AnnotateError(f"--shard {spec!r}: need 0 <= i < N")
    return i, n


def derive_seed(run_seed: int, key: str, prompt_sha256: str, attempt: int) -> int:
    """Seed of a regeneration: a pure function of (run seed, frame key, prompt, attempt), int63."""
    blob = f"{run_seed}|{key}|{prompt_sha256}|{attempt}".encode("utf-8")
    return int.from_bytes(hashlib.sha256(blob).digest()[:8], "big") & 0x7FFF_FFFF_FFFF_FFFF


@dataclass
class _Task:
    """One prompt for one frame, across its attempts."""

    frame: int
    kind: str  # "strategy" | "command"
    raw: list[str] = field(default_factory=list)
    seeds: list[int | None] = field(default_factory=list)
    result: Any = None
    error: str | None = None


class _Prompts:
    def __init__(self, cfg: AnnotateConfig) -> None:
        if cfg.command_mode not in COMMAND_MODES:
            raise AnnotateError(f"--command-mode must be one of {', '.join(COMMAND_MODES)}, got {cfg.command_mode!r}")
        try:
            self.strategy = prompt_registry.load_prompt(cfg.strategy_prompt, cfg.prompt_dirs)
            self.command = prompt_registry.load_prompt(
                cfg.command_prompt or prompt_registry.DEFAULTS[cfg.command_mode], cfg.prompt_dirs)
        except prompt_registry.PromptError as exc:
            raise AnnotateError(str(exc)) from exc
        self.mode = cfg.command_mode
        self.parse_command: Callable = parse.parse_command_probs if self.mode == "probs" else parse.parse_command


def _set_identity(cfg: AnnotateConfig, pr: _Prompts, encoder_id: str, model_key: str) -> dict[str, str]:
    return schemas.set_identity(
        model_id=cfg.model, model_key=model_key, backend=cfg.backend, command_mode=cfg.command_mode,
        strategy_prompt_id=pr.strategy.id, strategy_prompt_sha256=pr.strategy.sha256,
        command_prompt_id=pr.command.id, command_prompt_sha256=pr.command.sha256, encoder_id=encoder_id)


def _frame_row(base: dict, frame, strat: _Task | None, cmd: _Task | None, error: str | None) -> dict:
    row = dict(base)
    row.update(key=frame.key, source=frame.source, image_path=frame.image_path,
               meta=json.dumps(frame.meta, sort_keys=True, default=str) if frame.meta else None,
               error=error, created_at=_dt.datetime.now(_dt.timezone.utc))
    if strat is not None:
        res = strat.result
        row.update(strategy_raw=strat.raw, strategy_seeds=strat.seeds, strategy_attempts=len(strat.raw),
                   strategy_valid=bool(res is not None and res.ok))
        if res is not None and res.ok:
            row["strategy_text"] = res.text
        else:
            row["strategy_text"] = (res.text if res is not None and res.text else (strat.raw[-1].strip() if strat.raw else None))
            row["strategy_error"] = strat.error or (res.error if res is not None else "no answer")
    if cmd is not None:
        res = cmd.result
        ok = bool(res is not None and res.ok)
        row.update(command_raw=cmd.raw, command_seeds=cmd.seeds, command_attempts=len(cmd.raw), command_valid=ok)
        if ok:
            row.update({cat: res.choices[cat] for cat in schemas.CATEGORIES})
            row["command_onehot"] = res.onehot
            if getattr(res, "probs", None) is not None:
                row["command_probs"] = schemas.probs_vector(res.probs)
        else:
            row["command_error"] = cmd.error or (res.error if res is not None else "no answer")
    return row


class _Runner:
    """Runs the prompts of one batch of frames through the backend until valid or out of attempts."""

    def __init__(self, cfg: AnnotateConfig, backend, pr: _Prompts, summary: RunSummary) -> None:
        self.cfg, self.backend, self.pr, self.summary = cfg, backend, pr, summary

    def _generate(self, requests: list) -> list[str | BaseException]:
        """Generate all requests; if the batch fails, retry one by one so one bad frame fails alone."""
        try:
            return list(self.backend.generate(requests))
        except Exception:  # noqa: BLE001 - any backend failure is recorded per frame below
            if len(requests) == 1:
                raise
        outs: list[str | BaseException] = []
        for req in requests:
            try:
                outs.extend(self.backend.generate([req]))
            except Exception as exc:  # noqa: BLE001
                outs.append(exc)
        return outs

    def run(self, frames: list, images: list) -> tuple[list[_Task], list[_Task]]:
        from annotate.backends import GenRequest

        cfg, pr = self.cfg, self.pr
        strat = [_Task(i, "strategy") for i in range(len(frames))]
        cmd = [_Task(i, "command") for i in range(len(frames))]
        spec = {"strategy": (pr.strategy, parse.parse_strategy, False),
                "command": (pr.command, pr.parse_command, pr.mode == "constrained")}
        active = [t for pair in zip(strat, cmd) for t in pair]  # both prompts of a frame, side by side
        for attempt in range(1, cfg.max_attempts + 1):
            if not active:
                break
            reqs, seeds = [], []
            for t in active:
                prompt, _, constrained = spec[t.kind]
                seed = None if attempt == 1 else derive_seed(cfg.seed, frames[t.frame].key, prompt.sha256, attempt)
                seeds.append(seed)
                reqs.append(GenRequest(image=images[t.frame], prompt=prompt.text, seed=seed, constrained=constrained))
            try:
                outs = self._generate(reqs)
            except Exception as exc:  # noqa: BLE001
                outs = [exc] * len(reqs)
            if attempt > 1:
                self.summary.regenerations += len(active)
            still = []
            for t, seed, out in zip(active, seeds, outs):
                if isinstance(out, BaseException):
                    t.error = f"backend error on attempt {attempt}: {type(out).__name__}: {out}"
                    continue  # a failing backend call is not retried with sampling: the error is the record
                t.raw.append(out)
                t.seeds.append(seed)
                t.result = spec[t.kind][1](out)
                if not t.result.ok:
                    still.append(t)
            active = still
        return strat, cmd


def set_identity_for(cfg: AnnotateConfig, encoder_id: str) -> dict[str, str]:
    """The set columns (and ``annotation_set`` id) a run of ``cfg`` writes in every row; resume
    matches stored rows against that id."""
    return _set_identity(cfg, _Prompts(cfg), encoder_id, _model_key(cfg))


def _model_key(cfg: AnnotateConfig) -> str:
    from annotate.backends import BackendError
    from annotate.identity import model_identity

    try:
        return model_identity(cfg.model)
    except BackendError as exc:
        raise AnnotateError(str(exc)) from exc


def _select_frames(cfg: AnnotateConfig, set_id: str, summary: RunSummary) -> list:
    """List the source's frames, keep this machine's shard, drop what is stored, apply --limit."""
    import store
    from annotate.sources import SourceError, open_source

    try:
        source = open_source(cfg.source, cfg.root, **cfg.source_options)
        frames = list(source.frames())
    except SourceError as exc:
        raise AnnotateError(str(exc)) from exc
    summary.source_problems = list(source.problems)
    if cfg.shard is not None:
        i, n = cfg.shard
        frames = [f for f in frames if shard_of(f.key, n) == i]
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
    (status ``running``; a crashed run is left so) and replaced when it ends (``finished``)."""
    from store.atomic import atomic_write_bytes

    runs = Path(cfg.store) / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    record = {"status": status,
              "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
              "summary": asdict(summary), **(extra or {}),
              "updated_at": _dt.datetime.now(_dt.timezone.utc).isoformat()}
    atomic_write_bytes(runs / f"{summary.run_id}.json", json.dumps(record, indent=2, default=str).encode())


def new_run_id() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:6]


def run_annotate(cfg: AnnotateConfig, *, backend=None, encoder=None) -> RunSummary:
    """Annotate every pending frame of ``cfg.root`` into ``cfg.store``; see the module docstring.

    ``backend`` and ``encoder`` may be passed already loaded (the demo and benchmarks reuse them);
    otherwise they are loaded from ``cfg``, after resume has found that there is work to do.
    """
    from annotate.backends import get_backend
    from annotate.encoder import EncoderError, encoder_id_for, load_encoder
    from store.writer import StoreWriter

    if cfg.max_attempts < 1:
        raise AnnotateError("--max-attempts must be at least 1")
    if cfg.batch_size < 1:
        raise AnnotateError("--batch-size must be at least 1")
    t0 = time.monotonic()
    pr = _Prompts(cfg)
    try:
        encoder_id = encoder.id if encoder is not None else encoder_id_for(cfg.encoder)
    except EncoderError as exc:
        raise AnnotateError(str(exc)) from exc
    identity = _set_identity(cfg, pr, encoder_id, _model_key(cfg))
    set_id = identity["annotation_set"]
    run_id = cfg.run_id or new_run_id()
    summary = RunSummary(run_id=run_id, annotation_set=set_id)
    frames = _select_frames(cfg, set_id, summary)
    if not frames:
        summary.elapsed_s = time.monotonic() - t0
        if Path(cfg.store).exists():
            _write_run_record(cfg, summary, "finished")
        return summary

    if not cfg.progress:  # quiet runs (cluster logs, tests): no weight-loading bars either
        from transformers.utils import logging as hf_logging

        hf_logging.disable_progress_bar()
    if encoder is None:
        try:
            encoder = load_encoder(cfg.encoder, device=_encoder_device(cfg))
        except EncoderError as exc:
            raise AnnotateError(str(exc)) from exc
    # the store refuses another encoder or embedding size here, before any VLM is loaded
    writer = StoreWriter(cfg.store, embedding_dim=encoder.dim, encoder_id=encoder.id, run_id=run_id)
    if backend is None:
        backend = get_backend(cfg.backend, cfg.model, trust_remote_code=cfg.trust_remote_code,
                              batch_size=cfg.batch_size, **cfg.backend_options)
    if cfg.command_mode == "constrained" and not backend.supports_constrained:
        raise AnnotateError(f"backend {cfg.backend!r} cannot constrain decoding; use --command-mode free or probs")
    base = dict(identity, run_id=run_id)
    _write_run_record(cfg, summary, "running", {"encoder": encoder.describe(), "backend": dict(backend.settings)})
    runner = _Runner(cfg, backend, pr, summary)
    progress = Progress(len(frames), enabled=cfg.progress)
    pending_rows: list[dict] = []

    def flush() -> None:
        if pending_rows:
            writer.write(schemas.rows_to_table(pending_rows, encoder.dim, encoder.id))
            summary.shards += 1
            pending_rows.clear()

    def finish(rows: list[dict], embedded: Future) -> None:
        embedded.result()  # re-raises an encoder failure here
        for row in rows:
            _count(row, summary)
        pending_rows.extend(rows)
        summary.processed += len(rows)
        if len(pending_rows) >= cfg.frames_per_shard:
            flush()
        progress.update(len(rows), {"valid_first_try": summary.valid_first_try, "regenerations": summary.regenerations,
                                    "invalid_final": summary.invalid_final, "data_errors": summary.data_errors})

    batches = [frames[i : i + cfg.batch_size] for i in range(0, len(frames), cfg.batch_size)]
    max_pixels = getattr(backend, "pixel_budget", None)  # decode no more pixels than the model will see
    in_flight: tuple[list[dict], Future] | None = None
    # the text encoder embeds batch i in a thread while the VLM generates batch i + 1
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="realad-encode") as encode_pool:
        for batch, loaded in zip(batches, prefetch(([f.image_path for f in b] for b in batches),
                                                   workers=cfg.image_workers, max_pixels=max_pixels)):
            ok_idx = [i for i, li in enumerate(loaded) if li.image is not None]
            strat_tasks, cmd_tasks = runner.run([batch[i] for i in ok_idx], [loaded[i].image for i in ok_idx])
            by_frame = {fi: (s, c) for fi, s, c in zip(ok_idx, strat_tasks, cmd_tasks)}
            rows = []
            for i, (frame, li) in enumerate(zip(batch, loaded)):
                s, c = by_frame.get(i, (None, None))
                err = li.error or next((t.error for t in (s, c) if t is not None and t.error), None)
                rows.append(_frame_row(base, frame, s, c, err))
            if in_flight is not None:
                finish(*in_flight)
            in_flight = (rows, encode_pool.submit(_embed, rows, encoder))
        if in_flight is not None:
            finish(*in_flight)
    flush()
    progress.close()
    summary.elapsed_s = time.monotonic() - t0
    summary.frames_per_s = summary.processed / summary.elapsed_s if summary.elapsed_s > 0 else 0.0
    _write_run_record(cfg, summary, "finished", {"encoder": encoder.describe(), "backend": dict(backend.settings)})
    return summary


def _encoder_device(cfg: AnnotateConfig) -> str:
    """The text encoder runs where the VLM runs (CUDA when asked for and present), else on the CPU."""
    dev = str(cfg.backend_options.get("device") or "cpu")
    if dev == "cpu":
        return "cpu"
    import torch

    return dev if dev != "auto" and torch.cuda.is_available() else ("cuda" if torch.cuda.is_available() else "cpu")


def _embed(rows: list[dict], encoder) -> None:
    """Embed the valid strategies of ``rows`` in one encoder batch; invalid ones get none."""
    idx = [i for i, r in enumerate(rows) if r.get("strategy_valid")]
    if not idx:
        return
    emb = encoder.encode([rows[i]["strategy_text"] for i in idx])
    if emb.shape != (len(idx), encoder.dim):
        raise AnnotateError(f"encoder {encoder.id} returned shape {emb.shape}, expected ({len(idx)}, {encoder.dim})")
    for j, i in enumerate(idx):
        rows[i]["strategy_embedding"] = emb[j]


def _count(row: dict, s: RunSummary) -> None:
    if row.get("error") and not row.get("strategy_raw") and not row.get("command_raw"):
        s.data_errors += 1
        return
    if row.get("error"):
        s.data_errors += 1
    sv, cv = bool(row.get("strategy_valid")), bool(row.get("command_valid"))
    s1 = sv and row.get("strategy_attempts") == 1
    c1 = cv and row.get("command_attempts") == 1
    s.strategy_valid_first_try += s1
    s.command_valid_first_try += c1
    s.valid_first_try += s1 and c1
    s.strategy_invalid_final += not sv
    s.command_invalid_final += not cv
    s.invalid_final += (not sv) or (not cv)


__all__ = ["AnnotateConfig", "RunSummary", "AnnotateError", "run_annotate", "set_identity_for", "shard_of", "parse_shard",
           "derive_seed", "new_run_id", "COMMAND_MODES"]
