"""Where a run's per-frame work runs: in this process (``local``) or on a Ray cluster (``ray``).

An executor decides only *where* :func:`annotate.scheduler.annotate_frames` runs, as datatrove's
``executor/local.py`` and ``executor/ray.py`` do for its steps. Everything else of a run is the
engine's and the same under every executor (:func:`annotate.engine.run_annotate`): the frames are
listed and chosen on the driver (``--part``, resume, ``--retry-errors``, ``--limit``), and the
driver alone writes the store with its :class:`store.writer.StoreWriter` (shards, manifest, run
record, progress bar, closing summary).

The engine drives an executor in three steps:

1. :meth:`Executor.prepare` once there is work (the ray executor connects to its cluster here, so a
   bad ``--ray-address`` stops the run before any model or encoder loads);
2. :meth:`Executor.start` with the run's prompts, set identity and, when the caller has them, a
   loaded backend and encoder; it returns an :class:`Execution`;
3. :meth:`Execution.rows` over the chosen frames: finished, embedded rows (dicts of store columns),
   each frame once, in completion order; then :meth:`Execution.close`.
"""
from __future__ import annotations

from annotate.config import EXECUTORS, AnnotateError
from annotate.executors.base import Execution, Executor
from annotate.executors.local import LocalExecutor
from annotate.executors.ray import RayExecutor


def get_executor(cfg) -> Executor:
    """The executor ``cfg.executor`` names, its options checked (AnnotateError in one line)."""
    if cfg.executor == "local":
        if cfg.executor_options:
            raise AnnotateError(f"{', '.join('--' + k.replace('_', '-') for k in sorted(cfg.executor_options))} "
                                f"are for --executor ray")
        return LocalExecutor()
    if cfg.executor == "ray":
        return RayExecutor(**cfg.executor_options)
    raise AnnotateError(f"--executor must be one of {', '.join(EXECUTORS)}, got {cfg.executor!r}")


__all__ = ["EXECUTORS", "Execution", "Executor", "get_executor"]
