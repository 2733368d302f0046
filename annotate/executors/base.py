"""The executor interface (:mod:`annotate.executors` says how the engine drives it)."""
from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

from annotate.context import encoder_device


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
        return encoder_device(cfg)

    def start(self, cfg, prompts, base: dict[str, str], *, backend=None, encoder) -> Execution:  # pragma: no cover
        raise NotImplementedError


__all__ = ["Execution", "Executor"]
