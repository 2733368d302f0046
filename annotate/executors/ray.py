"""The Ray executor: the per-frame work runs on a pool of Ray actors, the driver writes the store.

``realad annotate --executor ray`` lists and chooses frames on the driver exactly as a local run
does, then streams them through Ray Data: ``map_batches`` with :class:`AnnotateWorker`, an actor
class (``ActorPoolStrategy(size=--workers)``) that loads the backend and the text encoder once per
worker (``hf`` on the GPU Ray gives it, a remote-code model, or ``openai`` against servers) and runs
:func:`annotate.scheduler.annotate_frames` (regeneration included) on each task's frames. A task's
finished rows come back as one Arrow IPC stream in the store's schema; the driver alone writes
the store (:func:`annotate.engine.run_annotate`), so the store needs no shared filesystem. Frames
cross to workers as plain records (key, source, image_path, meta): workers read the images, so
every node needs the dataset at the same path (images are the bulk of the data; shipping them
from the driver would make its disk and network the bottleneck of the cluster).

Faults. Actors are created with ``max_restarts=-1`` and tasks with ``max_task_retries``
(:data:`TASK_RETRIES`): a worker process that dies (killed, out of memory, a crash in native code)
is replaced and its task redone on the new one. A task that still has no result after that many
retries is dropped by Ray Data (``DataContext.max_errored_blocks = -1``, so the rest of the run
goes on); the driver, which knows which frames it sent, sends the frames that did not come back
again one per task (:data:`ALONE_RETRIES` retries), so a frame that kills its worker fails alone,
and stores each frame that still kills its worker with an ``error`` row (``--retry-errors`` tries
it again on a later run). The driver keeps the first row of each key it receives and drops any
other (a task Ray ran twice), so no frame is stored twice. A driver that dies takes its actors
with it (they belong to its Ray job); a rerun resumes from the store as locally.
"""
from __future__ import annotations

import dataclasses
import io
import json
import logging
import math
import os
import re
import sys
import warnings
from collections.abc import Iterable, Iterator
from typing import Any

import pyarrow as pa

import schemas
from annotate.backends import BackendUnavailable
from annotate.config import AnnotateError, RayOptions, check_ray_address
from annotate.context import (
    Prompts,
    WorkContext,
    backend_class_of,
    encoder_device,
    open_backend,
    set_identity_for,
)
from annotate.executors.base import Execution, Executor
from annotate.scheduler import annotate_frames, frame_row
from annotate.sources.base import Frame
from store.encoder import load_encoder

#: How the extra is installed (printed when Ray is missing).
INSTALL = 'pip install "realad-annotate[ray]"  (from a checkout: pip install -e ".[ray]")'
#: Retries of a task whose worker process died, before its frames go again one by one.
TASK_RETRIES = 3
#: Retries of a one-frame task whose worker died, before the frame is stored with an error.
ALONE_RETRIES = 1
#: Columns of a task's output block: the rows (Arrow IPC stream, store schema) and what the worker reports.
ROWS, INFO = "rows", "info"


def import_ray():
    """The ``ray`` module with Ray Data, or an AnnotateError naming the install command."""
    try:
        import ray
        import ray.data
    except ImportError as exc:
        raise AnnotateError(f"--executor ray needs Ray Data ({exc.name or 'ray'} is not installed): {INSTALL}") from None
    return ray


class RayExecutor(Executor):
    """``--executor ray``: options as the CLI flags (``--ray-address``, ``--workers``,
    ``--gpus-per-worker``, ``--cpus-per-worker``, ``--frames-per-task``); ``None`` picks the default
    when the cluster is known (:meth:`prepare`). ``worker_class`` replaces :class:`AnnotateWorker`
    (tests use a subclass that kills its own process on a chosen frame)."""

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None, gpus_per_worker: float | None = None,
                 cpus_per_worker: float = RayOptions.cpus_per_worker, frames_per_task: int | None = None,
                 task_retries: int = TASK_RETRIES,
                 worker_class: type | None = None) -> None:
        RayOptions(address=address, workers=workers, gpus_per_worker=gpus_per_worker,
                   cpus_per_worker=cpus_per_worker, frames_per_task=frames_per_task)  # checks the values
        if task_retries < 0:
            raise AnnotateError(f"task retries must be >= 0, got {task_retries}")
        import_ray()  # a missing Ray stops the run before anything else
        self.address = address
        self.workers = workers
        self.gpus_per_worker = gpus_per_worker
        self.cpus_per_worker = float(cpus_per_worker)
        self.frames_per_task = frames_per_task
        self.task_retries = task_retries
        self.worker_class = worker_class or AnnotateWorker
        self._connected_here = False
        self.cluster: dict[str, Any] = {}

    # -- the cluster ------------------------------------------------------------------------------

    def prepare(self, cfg) -> None:
        """Connect (``--ray-address``; else ``RAY_ADDRESS``, a cluster ``ray start`` began on this
        machine, or a new local Ray), then size the pool against the cluster's resources."""
        ray = import_ray()
        if not ray.is_initialized():
            address = self.address or os.environ.get("RAY_ADDRESS") or None
            if address:
                check_ray_address(address, "--ray-address" if self.address else "RAY_ADDRESS")
                check_reachable(address, "--ray-address" if self.address else "RAY_ADDRESS")
            try:
                ray.init(address=address, include_dashboard=False, logging_level=logging.WARNING,
                         log_to_driver=cfg.progress)
            except Exception as exc:  # noqa: BLE001 - any failure to connect is the address's problem
                first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                where = f"--ray-address {address}" if self.address else (f"RAY_ADDRESS={address}" if address else "a local Ray")
                raise AnnotateError(f"{where}: cannot connect to a Ray cluster ({first[:300]})") from None
            self._connected_here = True
        res = ray.cluster_resources()
        cpus, gpus = float(res.get("CPU", 0)), float(res.get("GPU", 0))
        in_process = backend_class_of(cfg).loads_weights
        device = str(cfg.backend_options.get("device") or "auto")
        g = self.gpus_per_worker
        if g is None:
            g = 1.0 if in_process and device != "cpu" and gpus > 0 else 0.0
        if g > 0 and gpus == 0:
            self.close_connection()
            raise AnnotateError(f"--gpus-per-worker {g:g}: the Ray cluster has no GPU (`ray status` lists its resources)")
        if g == 0 and in_process and device.startswith("cuda"):
            self.close_connection()
            raise AnnotateError(f"--device {device} with no GPU per worker: give --gpus-per-worker (the cluster has {gpus:g} GPUs)")
        n = self.workers or (max(1, int(gpus // g)) if g > 0 else 1)
        if n * g > gpus + 1e-9 or n * self.cpus_per_worker > cpus + 1e-9:
            self.close_connection()
            raise AnnotateError(f"{n} worker(s) x (--gpus-per-worker {g:g}, --cpus-per-worker {self.cpus_per_worker:g}) need "
                         f"{n * g:g} GPUs and {n * self.cpus_per_worker:g} CPUs; the Ray cluster has {gpus:g} GPUs and "
                         f"{cpus:g} CPUs (`ray status`)")
        per_worker = _per_worker_cfg(cfg, n)
        lanes = int(per_worker.backend_options.get("concurrency", 1)) if not in_process else 1
        k = self.frames_per_task or (max(16, 4 * cfg.batch_size) if in_process else max(16, 2 * lanes))
        self.cluster = {"address": ray.get_runtime_context().gcs_address, "nodes": len(ray.nodes()),
                        "cluster_cpus": cpus, "cluster_gpus": gpus, "workers": n, "gpus_per_worker": g,
                        "cpus_per_worker": self.cpus_per_worker, "frames_per_task": k, "task_retries": self.task_retries}
        self._per_worker = per_worker

    def close_connection(self) -> None:
        if self._connected_here:
            import ray

            ray.shutdown()
            self._connected_here = False

    def encoder_device(self, cfg) -> str:
        return "cpu"  # the driver's encoder only tells the store its id and size; workers embed

    def start(self, cfg, prompts, base, *, backend=None, encoder) -> RayExecution:
        settings: dict[str, Any] = {}
        if backend is not None:
            if backend.loads_weights:
                self.close_connection()
                raise AnnotateError("a backend loaded in this process cannot run on Ray workers: let each worker load it")
            settings = dict(backend.settings)  # a served backend: what the driver's probe found
            backend.close()
        return RayExecution(self, base, encoder, settings)


def check_reachable(address: str, flag: str = "--ray-address", timeout: float = 5.0) -> None:
    """AnnotateError in one line unless something listens at ``address`` (``host:port`` of a Ray
    head's GCS, or ``ray://host:port`` of a Ray Client server): ``ray.init`` itself would retry for
    minutes before it gives up on a wrong port."""
    import socket

    if address in ("auto", "local"):
        return
    hostport = address.split("://", 1)[1] if "://" in address else address
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise AnnotateError(f"{flag} {address}: expected HOST:PORT of a Ray head (e.g. 10.0.0.1:6379), ray://HOST:PORT or auto")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as exc:
        raise AnnotateError(f"{flag} {address}: no Ray head answers there ({exc.strerror or exc}); start one with "
                     f"`ray start --head --port {port}`") from None


def _per_worker_cfg(cfg, workers: int):
    """The config a worker runs: the local executor, no progress bar, and ``--concurrency`` split
    over the workers (it counts requests in flight over all servers, as in a local run)."""
    opts = dict(cfg.backend_options)
    if "concurrency" in opts:
        opts["concurrency"] = max(1, math.ceil(int(opts["concurrency"]) / workers))
    return dataclasses.replace(cfg, backend_options=opts, progress=False, executor="local", executor_options={})


# -- the driver's side of a run -------------------------------------------------------------------


class RayExecution(Execution):
    def __init__(self, ex: RayExecutor, base: dict, encoder, settings: dict) -> None:
        self.ex = ex
        self.base = base
        self.encoder_id, self.dim = encoder.id, encoder.dim
        self.settings = settings
        self._stats: dict[str, Any] = {}
        self.workers: dict[str, dict[str, Any]] = {}
        self.counts = {"tasks": 0, "duplicates_dropped": 0, "frames_sent_alone": 0, "frames_lost": 0}
        self.stopped: str | None = None

    def stats(self) -> dict[str, Any]:
        return self._stats

    def record(self) -> dict[str, Any]:
        return {"executor": {"name": "ray", **self.ex.cluster, **self.counts, "worker_processes": self.workers}}

    def rows(self, frames: Iterable) -> Iterator[dict]:
        frames = list(frames)
        pending = {f.key: f for f in frames}
        k = self.ex.cluster["frames_per_task"]
        for row in self._pass(frames, k, self.ex.task_retries):
            if pending.pop(row["key"], None) is None:
                self.counts["duplicates_dropped"] += 1
                continue
            yield row
        if self.stopped is None and pending:
            self.counts["frames_sent_alone"] += len(pending)
            _say(f"realad: {len(pending)} frame(s) got no result: their task's worker died {self.ex.task_retries + 1} "
                 f"times; each is sent again alone")
            for row in self._pass(list(pending.values()), 1, ALONE_RETRIES):
                if pending.pop(row["key"], None) is None:
                    self.counts["duplicates_dropped"] += 1
                    continue
                yield row
        if self.stopped is not None:
            raise BackendUnavailable(self.stopped)  # unfinished frames are left for the rerun
        for f in pending.values():
            self.counts["frames_lost"] += 1
            yield frame_row(self.base, f, None, None,
                            f"the Ray worker process died on this frame {ALONE_RETRIES + 1} times when it ran alone "
                            f"(after {self.ex.task_retries + 1} deaths in its task): killed, out of memory or crashed; "
                            f"not retried again in this run (--retry-errors tries it again)")

    def _pass(self, frames: list, per_task: int, retries: int) -> Iterator[dict]:
        """Stream ``frames`` through the actor pool in tasks of ``per_task`` frames; yield the rows that
        came back (a task whose worker kept dying yields none)."""
        ray = import_ray()
        if not frames:
            return
        tables = [_records(frames[i : i + per_task]) for i in range(0, len(frames), per_task)]
        dctx = ray.data.DataContext.get_current()
        saved = (dctx.max_errored_blocks, dctx.enable_progress_bars)
        dctx.max_errored_blocks, dctx.enable_progress_bars = -1, False
        quiet = [logging.getLogger(n) for n in ("ray.data", "ray.data._internal")]
        levels = [lg.level for lg in quiet]
        for lg in quiet:
            lg.setLevel(logging.CRITICAL)  # its tracebacks of dropped tasks; we say what happened ourselves
        spec = {"cfg": self.ex._per_worker, "base": self.base, "encoder_id": self.encoder_id, "dim": self.dim}
        c = self.ex.cluster
        try:
            ds = ray.data.from_arrow(tables)  # one block per task
            with warnings.catch_warnings():
                # Ray 2.61 takes max_restarts / max_task_retries only as ray_remote_args, which it calls
                # deprecated (removed in 2.64, hence the pin in pyproject.toml); without them a task whose
                # worker keeps dying is retried forever
                warnings.filterwarnings("ignore", message=".*ray_remote_args.*deprecated")
                out = ds.map_batches(
                    self.ex.worker_class, fn_constructor_kwargs={"spec": spec}, batch_size=None, batch_format="pyarrow",
                    # one task per actor at a time: a dead actor charges a retry to every task queued on it
                    # (inputs are small records, so nothing is lost by not prefetching them)
                    compute=ray.data.ActorPoolStrategy(size=max(1, min(c["workers"], len(tables))),
                                                       max_tasks_in_flight_per_actor=1),
                    num_cpus=c["cpus_per_worker"], num_gpus=c["gpus_per_worker"] or None,
                    max_restarts=-1, max_task_retries=retries)
            for block in out.iter_batches(batch_size=None, batch_format="pyarrow"):
                for blob, info in zip(block.column(ROWS).to_pylist(), block.column(INFO).to_pylist()):
                    self._note(json.loads(info))
                    yield from pa.ipc.open_stream(blob).read_all().to_pylist()
                if self.stopped is not None:  # every server down: no task would get further
                    return
        except Exception as exc:
            if isinstance(exc, AnnotateError):
                raise
            raise AnnotateError(f"the Ray workers failed: {_cause(exc)}") from exc
        finally:
            dctx.max_errored_blocks, dctx.enable_progress_bars = saved
            for lg, lv in zip(quiet, levels):
                lg.setLevel(lv)

    def _note(self, info: dict) -> None:
        """Fold a task's report into the run's: backend counters, worker, a backend that stopped."""
        self.counts["tasks"] += 1
        w = self.workers.setdefault(info["worker"], {"node": info.get("node"), "device": info.get("device"),
                                                     "tasks": 0, "frames": 0})
        w["tasks"] += 1
        w["frames"] += info.get("frames", 0)
        if info.get("settings") and not self.settings:
            self.settings = info["settings"]
        _add_into(self._stats, info.get("stats") or {})
        if info.get("stopped") and self.stopped is None:
            self.stopped = info["stopped"]

    def close(self) -> None:
        self.ex.close_connection()


def _records(frames: list):
    """Frames as the plain records that cross to workers."""
    return pa.table({
        "key": [f.key for f in frames], "source": [f.source for f in frames],
        "image_path": [f.image_path for f in frames],
        "meta": [json.dumps(f.meta, sort_keys=True, default=str) if f.meta else None for f in frames],
    })


_ERROR_LINE = re.compile(r"^\s*(?:[A-Za-z_][\w]*\.)*([A-Za-z_]\w*(?:Error|Exception)): (\S.*)$")


def _cause(exc: BaseException) -> str:
    """The innermost message of a Ray error chain, on one line: the last ``SomeError: message`` line
    of its texts (Ray wraps a worker's exception, traceback included, in its own errors)."""
    texts, seen = [], set()
    todo = [exc]
    while todo:
        e = todo.pop()
        if e is None or id(e) in seen:
            continue
        seen.add(id(e))
        texts.append(str(e))
        todo += [e.__cause__, e.__context__, getattr(e, "cause", None)]
    found = [m for t in texts for line in t.splitlines() if (m := _ERROR_LINE.match(line))]
    if found:
        name, msg = found[-1].groups()
        return f"{name}: {msg.strip()[:400]}"
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return f"{type(exc).__name__}: {(lines[0] if lines else '')[:400]}"


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _numeric_delta(now: Any, before: Any) -> Any:
    """``now - before`` over the numeric leaves of nested dicts; other leaves as they are now."""
    if isinstance(now, dict):
        b = before if isinstance(before, dict) else {}
        return {k: _numeric_delta(v, b.get(k)) for k, v in now.items()}
    if isinstance(now, (int, float)) and not isinstance(now, bool):
        return now - (before if isinstance(before, (int, float)) and not isinstance(before, bool) else 0)
    return now


def _add_into(total: dict, delta: dict) -> None:
    """Sum ``delta``'s numeric leaves into ``total`` (other leaves: the latest value)."""
    for k, v in delta.items():
        if isinstance(v, dict):
            _add_into(total.setdefault(k, {}), v)
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            total[k] = total.get(k, 0) + v
        else:
            total[k] = v


# -- the worker's side ------------------------------------------------------------------------------


class AnnotateWorker:
    """One Ray actor: the backend and the text encoder loaded once; each call annotates one task's
    frames with :func:`annotate.scheduler.annotate_frames` and returns the rows as Arrow."""

    def __init__(self, spec: dict) -> None:
        from transformers.utils import logging as hf_logging

        hf_logging.disable_progress_bar()
        cfg = spec["cfg"]
        self.dim, self.encoder_id = spec["dim"], spec["encoder_id"]
        encoder = load_encoder(cfg.encoder, device=encoder_device(cfg))
        if (encoder.id, encoder.dim) != (self.encoder_id, self.dim):
            raise AnnotateError(f"the text encoder on this worker is {encoder.id} ({encoder.dim}-d), the driver's is "
                         f"{self.encoder_id} ({self.dim}-d): give every node the same --encoder")
        backend = open_backend(cfg)
        mine = set_identity_for(cfg, encoder.id, backend)["annotation_set"]
        if mine != spec["base"]["annotation_set"]:
            raise AnnotateError(f"the model on this worker gives annotation set {mine}, the driver's gives "
                         f"{spec['base']['annotation_set']}: give every node the same --model files")
        self.ctx = WorkContext(cfg=cfg, prompts=Prompts(cfg), backend=backend, encoder=encoder, base=spec["base"])
        import ray

        self.worker = f"{ray.util.get_node_ip_address()}:{os.getpid()}"
        self.node = ray.get_runtime_context().get_node_id()
        self._told_settings = False
        self._last_stats = backend.stats()

    def __call__(self, batch):
        frames = [Frame(key=r["key"], image_path=r["image_path"], source=r["source"],
                        meta=json.loads(r["meta"]) if r["meta"] else {}) for r in batch.to_pylist()]
        rows, stopped = [], None
        try:
            for row in annotate_frames(frames, self.ctx):
                rows.append(row)  # noqa: PERF402 - rows finished before a BackendUnavailable are kept
        except BackendUnavailable as exc:  # every server down: the finished rows go back, the driver stops
            stopped = str(exc)
        table = schemas.rows_to_table(rows, self.dim, self.encoder_id)
        sink = io.BytesIO()
        with pa.ipc.new_stream(sink, table.schema) as w:
            w.write_table(table)
        stats = self.ctx.backend.stats()
        info = {"worker": self.worker, "node": self.node, "frames": len(rows), "stopped": stopped,
                "stats": _numeric_delta(stats, self._last_stats),
                "device": str(self.ctx.backend.settings.get("device", "")) or None}
        self._last_stats = stats
        if not self._told_settings:
            info["settings"] = dict(self.ctx.backend.settings)
            self._told_settings = True
        return pa.table({ROWS: [sink.getvalue()], INFO: [json.dumps(info, default=str)]})


__all__ = ["ALONE_RETRIES", "INSTALL", "TASK_RETRIES", "AnnotateWorker", "RayExecution", "RayExecutor", "RayOptions",
           "check_reachable", "import_ray"]
