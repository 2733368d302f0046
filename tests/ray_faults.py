"""Test double for the Ray executor's fault tests: a worker whose process really dies on one frame.

:class:`KillingWorker` is :class:`annotate.executors.ray.AnnotateWorker` in every way, except that a
task holding the frame whose key is ``kill_key`` SIGKILLs its own process before answering, every
time: a frame that keeps killing its worker (what a corrupt image that crashes a native decoder, or
one that runs the GPU out of memory, does). Ray's handling of the death is real.
"""
import os
import signal

from annotate.executors.ray import AnnotateWorker


class KillingWorker(AnnotateWorker):
    kill_key = None  # set on a subclass made by killing_worker()

    def __call__(self, batch):
        if self.kill_key in batch.column("key").to_pylist():
            os.kill(os.getpid(), signal.SIGKILL)
        return super().__call__(batch)


def killing_worker(key: str) -> type:
    return type("KillingWorker", (KillingWorker,), {"kill_key": key})


class OtherModelWorker(AnnotateWorker):
    """A worker on a node whose model files differ from the driver's: stood in for by telling the
    real identity check that the driver expects another annotation set."""

    def __init__(self, spec: dict) -> None:
        spec = dict(spec, base=dict(spec["base"], annotation_set="0000000000000000"))
        super().__init__(spec)
