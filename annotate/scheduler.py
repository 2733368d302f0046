"""The engine's scheduler: frames in, finished and embedded rows out, the backend kept busy.

:func:`annotate_frames` is the per-frame work of a run, apart from where it runs: it takes any
iterable of frames and a loaded :class:`annotate.context.WorkContext` (config, prompts, backend, encoder, set
identity) and yields one finished row per frame, embedded, ready for a
:class:`store.writer.StoreWriter`. ``run_annotate`` is select frames -> this -> writer; a cluster
executor calls it the same way on its part of the frames.

How it works. Every frame asks two prompts (strategy, command); each is a *task* whose attempts
are *requests* (:class:`annotate.backends.GenRequest`). Ready requests wait in a queue ordered by
frame (oldest frame first), one queue per group of requests that batch together (prompt kind,
greedy or seeded). The backend has ``lanes`` calls in flight at most, each of up to ``max_batch``
requests (:meth:`annotate.backends.Backend.submit`): an in-process model is one lane of
``--batch-size``, a served one ``--concurrency`` lanes of one request. When a call answers, each
answer is judged at once (:mod:`annotate.parse`); an invalid one queues the task's next attempt
(seeded, :func:`annotate.context.derive_seed`), so a regeneration or a slow request delays only its
own frame. New frames enter as others finish, at most ``window`` frames at a time (2 x lanes x
batch), so memory stays bounded whatever the dataset's size; their images are decoded (and
prepared by the backend, e.g. JPEG-encoded once; a mid-grey image of their size under
``--image-policy blank``) in threads ahead of use
(:func:`annotate.images.prefetch`, which bounds what decoding holds). Finished rows are
embedded by the text encoder in batches in a thread (:meth:`_Scheduler._embed_due`) and come out
in completion order; with several lanes, admission also pauses while 4 batches of finished rows
wait for the encoder, so a slow encoder slows intake instead of stalling requests in flight.

A backend error on a request is the frame's record (``error``) and its task stops there; a
:class:`annotate.backends.BackendUnavailable` (every server down) stops the run: the rows already
finished are still yielded, then the error is raised; unfinished frames are left for a rerun.

With one lane the dispatch order is a function of the frames alone, so an in-process run
reproduces its batches (and answers) exactly.
"""
from __future__ import annotations

import datetime as _dt
import heapq
import json
import time
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any

import schemas
from annotate import parse
from annotate.backends import BackendUnavailable, GenRequest
from annotate.backends.answer import finish_reason
from annotate.config import AnnotateError
from annotate.context import WorkContext, derive_seed
from annotate.images import LoadedImage, blank_like, prefetch

KINDS = ("strategy", "command")
#: Seconds a finished row waits for companions before it is embedded anyway.
EMBED_WAIT_S = 0.5


@dataclass
class _Task:
    """One prompt of one frame, across its attempts."""

    kind: str  # "strategy" | "command"
    raw: list[str] = field(default_factory=list)
    seeds: list[int | None] = field(default_factory=list)
    finish: list[str | None] = field(default_factory=list)  # why each attempt ended (annotate.backends.answer)
    result: Any = None
    error: str | None = None
    done: bool = False


@dataclass
class _Frame:
    seq: int
    frame: Any
    image: Any  # what the backend's requests carry (backend.prepare_image)
    error: str | None
    tasks: dict[str, _Task]


def annotate_frames(frames: Iterable, ctx: WorkContext) -> Iterator[dict]:
    """Annotate ``frames``; yield one finished, embedded row (a dict of store columns) per frame,
    in completion order. See the module docstring."""
    yield from _Scheduler(ctx).run(frames)


class _Scheduler:
    def __init__(self, ctx: WorkContext) -> None:
        self.ctx = ctx
        cfg, pr = ctx.cfg, ctx.prompts
        self.spec = {"strategy": (pr.strategy, parse.parse_strategy, False),
                     "command": (pr.command, pr.parse_command, pr.mode == "constrained")}
        self.lanes = max(1, int(ctx.backend.lanes))
        self.max_batch = max(1, int(ctx.backend.max_batch))
        self.max_attempts = cfg.max_attempts
        self.embed_batch = max(8, min(256, self.lanes * self.max_batch))
        self.queues: dict[tuple[str, bool], list] = {}  # group -> heap of (frame seq, kind index, n, item)
        self.n = 0
        self.in_flight: dict[Future, list] = {}
        self.active = 0
        self.finished: list[dict] = []  # rows waiting to be embedded
        self.finished_since = 0.0  # when the oldest of them finished
        self.unembedded = 0  # finished rows not yet yielded (waiting or being embedded)
        self.embedding: deque[tuple[list[dict], Future]] = deque()
        self.fatal: BaseException | None = None

    # -- input ----------------------------------------------------------------------------------

    def _loaded(self, frames: Iterable, pool: ThreadPoolExecutor) -> Iterator[tuple[Any, LoadedImage, Any]]:
        """(frame, loaded image, prepared image) in input order: images decoded by
        :func:`annotate.images.prefetch` and prepared by the backend in threads, up to 32 frames ahead."""
        backend = self.ctx.backend
        depth = min(self.ctx.window, 32)  # enough to keep admission fed; decoded images are the big items
        max_pixels = getattr(backend, "pixel_budget", None)  # decode no more pixels than the model sees
        listed: deque = deque()

        def paths() -> Iterator[list[str]]:
            for f in frames:
                listed.append(f)
                yield [f.image_path]

        blank = self.ctx.cfg.image_policy == "blank"

        def prepare(li: LoadedImage, path: str) -> tuple[LoadedImage, Any]:
            if li.image is None:
                return li, None
            try:  # the blind baseline: the frame's size, none of its content
                return li, backend.prepare_image(blank_like(li.image) if blank else li.image)
            except Exception as exc:  # noqa: BLE001 - a frame the backend cannot take is that frame's error
                return LoadedImage(None, f"cannot prepare image {path}: {type(exc).__name__}: {exc}"), None

        ahead: deque[tuple[Any, Future]] = deque()
        decoded = prefetch(paths(), workers=self.ctx.cfg.image_workers, depth=depth, max_pixels=max_pixels,
                           max_image_pixels=self.ctx.cfg.max_image_pixels)
        try:
            for (li,) in decoded:
                f = listed.popleft()
                ahead.append((f, pool.submit(prepare, li, f.image_path)))
                if len(ahead) >= depth:
                    f, fut = ahead.popleft()
                    yield (f, *fut.result())
            while ahead:
                f, fut = ahead.popleft()
                yield (f, *fut.result())
        finally:
            decoded.close()

    def _admit(self, seq: int, frame, li: LoadedImage, prepared) -> None:
        fr = _Frame(seq, frame, prepared, li.error, {k: _Task(k) for k in KINDS})
        self.active += 1
        if li.image is None:  # unreadable: recorded as the frame's error, no request
            self._finish(fr)
            return
        for kind in KINDS:
            self._queue(fr, fr.tasks[kind])

    # -- requests -------------------------------------------------------------------------------

    def _queue(self, fr: _Frame, task: _Task) -> None:
        attempt = len(task.raw) + 1
        prompt, _, constrained = self.spec[task.kind]
        seed = None if attempt == 1 else derive_seed(self.ctx.cfg.seed, fr.frame.key, prompt.sha256, attempt)
        req = GenRequest(image=fr.image, prompt=prompt.text, seed=seed, constrained=constrained)
        self.n += 1
        heapq.heappush(self.queues.setdefault((task.kind, seed is not None), []),
                       (fr.seq, KINDS.index(task.kind), self.n, (fr, task, attempt, seed, req)))

    def _dispatch(self) -> None:
        """Fill free lanes: the group of the oldest ready request, up to ``max_batch`` of it."""
        while len(self.in_flight) < self.lanes:
            heads = [(q[0][:3], g) for g, q in self.queues.items() if q]
            if not heads:
                return
            _, group = min(heads)
            q = self.queues[group]
            items = [heapq.heappop(q)[3] for _ in range(min(self.max_batch, len(q)))]
            fut = self.ctx.backend.submit([it[4] for it in items])
            self.in_flight[fut] = items

    def _answered(self, fut: Future) -> None:
        items = self.in_flight.pop(fut)
        try:
            outs = list(fut.result())
            if len(outs) != len(items):
                raise AnnotateError(f"backend returned {len(outs)} answers for {len(items)} requests")
        except Exception as exc:  # noqa: BLE001 - the lane itself failed: every request of it did
            outs = [exc] * len(items)
        for (fr, task, attempt, seed, _req), out in zip(items, outs):
            if isinstance(out, BackendUnavailable):
                self.fatal = self.fatal or out
                continue  # the frame stays unfinished: not stored, a rerun does it
            if isinstance(out, BaseException):
                task.error = f"backend error on attempt {attempt}: {type(out).__name__}: {out}"
                task.done = True  # a failing call is not retried with sampling: the error is the record
            else:
                task.raw.append(str(out))
                task.seeds.append(seed)
                task.finish.append(finish_reason(out))
                task.result = self.spec[task.kind][1](out)
                if task.result.ok or attempt >= self.max_attempts:
                    task.done = True
                elif self.fatal is None:
                    self._queue(fr, task)
                    continue
                else:
                    continue  # the run is stopping: an unfinished frame is left for the rerun
            if all(t.done for t in fr.tasks.values()):
                self._finish(fr)

    # -- output ---------------------------------------------------------------------------------

    def _finish(self, fr: _Frame) -> None:
        self.active -= 1
        s, c = fr.tasks["strategy"], fr.tasks["command"]
        asked = fr.error is None
        err = fr.error or next((t.error for t in (s, c) if t.error), None)
        if not self.finished:
            self.finished_since = time.monotonic()
        self.finished.append(frame_row(self.ctx.base, fr.frame, s if asked else None, c if asked else None, err))
        self.unembedded += 1

    def _embed_due(self, idle: bool) -> bool:
        """Whether the finished rows go to the encoder now: a full batch; or, when the encoder is free,
        nothing else coming soon (no request in flight) or the oldest having waited ``EMBED_WAIT_S``.
        So rows never wait long for companions, and while the encoder works the next batch grows
        (each encoder call has a fixed cost, and the encoder may share the machine with the server)."""
        if not self.finished:
            return False
        if len(self.finished) >= self.embed_batch:
            return True
        encoder_free = not self.embedding or self.embedding[-1][1].done()
        return encoder_free and (idle or time.monotonic() - self.finished_since >= EMBED_WAIT_S)

    def _embed_finished(self, pool: ThreadPoolExecutor, idle: bool) -> None:
        while self._embed_due(idle):
            rows, self.finished = self.finished[: self.embed_batch], self.finished[self.embed_batch :]
            self.finished_since = time.monotonic()
            self.embedding.append((rows, pool.submit(embed_rows, rows, self.ctx.encoder)))

    def _ready_rows(self, block: bool) -> Iterator[dict]:
        """Embedded rows, in order. With one lane the loop waits here when the encoder falls 3 batches
        behind (which keeps an in-process run's batches a function of its frames alone); with
        several, it never does: the window stops admitting frames instead, and requests keep flowing."""
        while self.embedding and (block or self.embedding[0][1].done()
                                  or (self.lanes == 1 and len(self.embedding) > 2)):
            rows, fut = self.embedding.popleft()
            fut.result()  # re-raises an encoder failure here
            self.unembedded -= len(rows)
            yield from rows

    def _may_admit(self, window: int) -> bool:
        if self.active >= window:
            return False
        return self.lanes == 1 or self.unembedded < 4 * self.embed_batch

    # -- the loop -------------------------------------------------------------------------------

    def run(self, frames: Iterable) -> Iterator[dict]:
        window = self.ctx.window
        with ThreadPoolExecutor(max_workers=2, thread_name_prefix="realad-prepare") as prep_pool, \
                ThreadPoolExecutor(max_workers=1, thread_name_prefix="realad-encode") as enc_pool:
            loaded = self._loaded(frames, prep_pool)
            exhausted, seq = False, 0
            try:
                while True:
                    while self.fatal is None and not exhausted and self._may_admit(window):
                        nxt = next(loaded, None)
                        if nxt is None:
                            exhausted = True
                            break
                        self._admit(seq, *nxt)
                        seq += 1
                    if self.fatal is None:
                        self._dispatch()
                    idle = not self.in_flight
                    self._embed_finished(enc_pool, idle)
                    yield from self._ready_rows(block=False)
                    if idle and not self.embedding:
                        if self.fatal is not None or (exhausted and self.active == 0):
                            break
                        continue
                    watch = list(self.in_flight)
                    if self.embedding:  # rows come out as soon as they are embedded, not at the next answer
                        watch.append(self.embedding[0][1])
                    timeout = (max(0.0, self.finished_since + EMBED_WAIT_S - time.monotonic())
                               if self.finished and not self.embedding else None)
                    done, _ = wait(watch, timeout=timeout, return_when=FIRST_COMPLETED)
                    for fut in done:
                        if fut in self.in_flight:
                            self._answered(fut)
                self._embed_finished(enc_pool, idle=True)
                yield from self._ready_rows(block=True)
            finally:
                loaded.close()
                for fut in list(self.in_flight):
                    fut.cancel()
        if self.fatal is not None:
            raise self.fatal


def frame_row(base: dict, frame, strat: _Task | None, cmd: _Task | None, error: str | None) -> dict:
    """The store row of a finished frame (not yet embedded): set identity, frame, both prompts'
    attempts, validity, parsed commands."""
    row = dict(base)
    row.update(key=frame.key, source=frame.source, image_path=frame.image_path,
               meta=json.dumps(frame.meta, sort_keys=True, default=str) if frame.meta else None,
               error=error, created_at=_dt.datetime.now(_dt.timezone.utc))
    if strat is not None:
        res = strat.result
        row.update(strategy_raw=strat.raw, strategy_seeds=strat.seeds, strategy_finish=strat.finish,
                   strategy_attempts=len(strat.raw),
                   strategy_valid=bool(res is not None and res.ok))
        if res is not None and res.ok:
            row["strategy_text"] = res.text
        else:
            row["strategy_text"] = (res.text if res is not None and res.text else (strat.raw[-1].strip() if strat.raw else None))
            row["strategy_error"] = strat.error or (res.error if res is not None else "no answer")
    if cmd is not None:
        res = cmd.result
        ok = bool(res is not None and res.ok)
        row.update(command_raw=cmd.raw, command_seeds=cmd.seeds, command_finish=cmd.finish, command_attempts=len(cmd.raw),
                   command_valid=ok)
        if ok:
            row.update({cat: res.choices[cat] for cat in schemas.CATEGORIES})
            row["command_onehot"] = res.onehot
            if getattr(res, "probs", None) is not None:
                row["command_probs"] = schemas.probs_vector(res.probs)
        else:
            row["command_error"] = cmd.error or (res.error if res is not None else "no answer")
    return row


def embed_rows(rows: list[dict], encoder) -> None:
    """Embed the valid strategies of ``rows`` in one encoder batch; invalid ones get none."""
    idx = [i for i, r in enumerate(rows) if r.get("strategy_valid")]
    if not idx:
        return
    emb = encoder.encode([rows[i]["strategy_text"] for i in idx])
    if emb.shape != (len(idx), encoder.dim):
        raise AnnotateError(f"encoder {encoder.id} returned shape {emb.shape}, expected ({len(idx)}, {encoder.dim})")
    for j, i in enumerate(idx):
        rows[i]["strategy_embedding"] = emb[j]


__all__ = ["annotate_frames", "embed_rows", "frame_row"]
