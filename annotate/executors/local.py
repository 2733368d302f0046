"""The local executor: the per-frame work runs in this process, on the backend loaded here."""
from __future__ import annotations

from collections.abc import Iterable, Iterator

from annotate.context import WorkContext, open_backend
from annotate.executors.base import Execution, Executor
from annotate.scheduler import annotate_frames


class LocalExecution(Execution):
    def __init__(self, ctx) -> None:
        self.ctx = ctx

    @property
    def settings(self) -> dict:
        return self.ctx.backend.settings

    def rows(self, frames: Iterable) -> Iterator[dict]:
        return annotate_frames(frames, self.ctx)

    def stats(self) -> dict:
        return self.ctx.backend.stats()

    def close(self) -> None:
        self.ctx.backend.close()


class LocalExecutor(Executor):
    """``--executor local`` (the default): one process, the backend loaded once (or passed in)."""

    name = "local"

    def start(self, cfg, prompts, base, *, backend=None, encoder) -> LocalExecution:
        if backend is None:
            backend = open_backend(cfg)
        return LocalExecution(WorkContext(cfg=cfg, prompts=prompts, backend=backend, encoder=encoder, base=base))


__all__ = ["LocalExecution", "LocalExecutor"]
