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

from collections.abc import Iterable, Iterator
from typing import Any

EXECUTORS = ("local", "ray")


class Execution:
    """A started run's source of finished rows (see the module docstring)."""

    #: The backend's resolved settings, for the run record.
    settings: dict[str, Any]

    def rows(self, frames: Iterable) -> Iterator[dict]:  # pragma: no cover - interface
        raise NotImplementedError

    def stats(self) -> dict[str, Any]:
        """Backend counters so far (a served backend: requests per server), for the summary and record."""
        return {}

    def record(self) -> dict[str, Any]:
        """Extra fields of the run record (the ray executor: its cluster and workers)."""
        return {}

    def close(self) -> None:
        """Release what :meth:`Executor.start` took (backend lanes, the cluster's workers)."""


class Executor:
    """Where the work runs; subclasses: :class:`annotate.executors.local.LocalExecutor`,
    :class:`annotate.executors.ray.RayExecutor`."""

    name = ""

    def prepare(self, cfg) -> None:
        """Called once the run has work, before the encoder and the backend load."""

    def encoder_device(self, cfg) -> str:
        """Where the driver's text encoder runs."""
        from annotate.engine import _encoder_device

        return _encoder_device(cfg)

    def start(self, cfg, prompts, base: dict[str, str], *, backend=None, encoder) -> Execution:  # pragma: no cover
        raise NotImplementedError


def get_executor(cfg) -> Executor:
    """The executor ``cfg.executor`` names, its options checked (AnnotateError in one line)."""
    from annotate.engine import AnnotateError

    if cfg.executor == "local":
        from annotate.executors.local import LocalExecutor

        if cfg.executor_options:
            raise AnnotateError(f"{', '.join('--' + k.replace('_', '-') for k in sorted(cfg.executor_options))} "
                                f"are for --executor ray")
        return LocalExecutor()
    if cfg.executor == "ray":
        from annotate.executors.ray import RayExecutor

        return RayExecutor(**cfg.executor_options)
    raise AnnotateError(f"--executor must be one of {', '.join(EXECUTORS)}, got {cfg.executor!r}")


__all__ = ["EXECUTORS", "Execution", "Executor", "get_executor"]
