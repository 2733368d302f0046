"""Benchmark: `realad annotate --executor ray --workers 2` against `--executor local`, and Ray's own cost.

    python -m bench.ray [--frames 48] [--workers 2] [--cpus-per-worker 0.5] [--frames-per-task 8]

On the same generated demo frames (nuScenes layout, the bundled demo model, CPU), in one run:

1. local: ``run_annotate`` in this process, model and encoder loaded once;
2. ray: the same config with the Ray executor on a local Ray started here (``ray.init`` timed apart),
   ``--workers`` actors each loading the model and the encoder once;
3. Ray's overhead: the same frames through the same ``map_batches`` actor pool with workers that
   load nothing and annotate nothing (they return empty results), so what is measured is Ray Data's
   scheduling, transfer of the records and of the Arrow results, and actor start-up, per frame.

Both annotate runs are timed end to end (``RunSummary.elapsed_s``: listing, loading, annotating,
writing); the stores are checked to hold the same strategy and command texts per key.

On a machine with 2 CPU cores the ratio ray/local shows Ray's overhead, not a speed-up: the two
workers share the cores the local run had alone, and each loads its own copy of the model. With N
GPUs and one worker per GPU, a run whose generation dominates (a 2B-7B VLM: hundreds of ms per
frame, against Ray's few ms) scales close to N times the local rate, less each worker's model
loading and the last tasks' tail.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

from annotate.executors.ray import INFO, ROWS, AnnotateWorker  # noqa: E402


class NullWorker(AnnotateWorker):
    """Loads nothing, annotates nothing: one empty result per task (what Ray alone costs)."""

    def __init__(self, spec: dict) -> None:
        self.spec = spec

    def __call__(self, batch):
        import io
        import json

        import pyarrow as pa

        import schemas

        table = schemas.rows_to_table([], self.spec["dim"], self.spec["encoder_id"])
        sink = io.BytesIO()
        with pa.ipc.new_stream(sink, table.schema) as w:
            w.write_table(table)
        info = {"worker": str(os.getpid()), "frames": 0, "stats": {}}
        return pa.table({ROWS: [sink.getvalue()], INFO: [json.dumps(info)]})


def _timed_execution_class():
    from annotate.executors.ray import RayExecution

    class Timed(RayExecution):
        """Notes when each task's result reaches the driver."""

        seen: list

        def _note(self, info: dict) -> None:
            self.__dict__.setdefault("seen", []).append(time.monotonic())
            super()._note(info)

    return Timed


def _texts(store_dir: Path) -> dict:
    import store

    with store.open_store(str(store_dir)) as st:
        t = st.sql("SELECT key, strategy_text, direction, lane, speed, emergency FROM annotations")
    return {r.pop("key"): r for r in t.to_pylist()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cpus-per-worker", type=float, default=0.5)
    ap.add_argument("--frames-per-task", type=int, default=8)
    ap.add_argument("--batch-size", type=int, default=8)
    args = ap.parse_args(argv)

    import ray

    from annotate.demo.run import write_demo_dataset
    from annotate.engine import AnnotateConfig, run_annotate, set_identity_for
    from annotate.executors.ray import RayExecutor
    from annotate.sources import open_source
    from store.encoder import load_encoder

    _Timed = _timed_execution_class()
    work = Path(tempfile.mkdtemp(prefix="bench-ray-"))
    root = work / "nuscenes"
    write_demo_dataset(root, args.frames)

    def cfg(store: str) -> AnnotateConfig:
        return AnnotateConfig(root=str(root), store=str(work / store), model="demo", source="nuscenes",
                              source_options={"version": "v1.0-mini"}, backend_options={"device": "cpu"},
                              batch_size=args.batch_size, progress=False)

    local = run_annotate(cfg("local"))
    t0 = time.monotonic()
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
    init_s = time.monotonic() - t0
    try:
        ex = RayExecutor(workers=args.workers, cpus_per_worker=args.cpus_per_worker,
                         frames_per_task=args.frames_per_task)
        remote = run_annotate(cfg("ray"), executor=ex)
        same = _texts(work / "local") == _texts(work / "ray")

        # Ray alone: the same frames through the same actor pool, workers that do nothing
        c = cfg("null")
        null = RayExecutor(workers=args.workers, cpus_per_worker=args.cpus_per_worker,
                           frames_per_task=args.frames_per_task, worker_class=NullWorker)
        null.prepare(c)
        encoder = load_encoder("default")
        base = dict(set_identity_for(c, encoder.id), run_id="bench")
        frames = list(open_source("nuscenes", str(root), version="v1.0-mini").frames())
        execution = _Timed(null, base, encoder, {})
        t0 = time.monotonic()
        for _ in execution._pass(frames, 1, 0):  # one frame per task: as many tasks as can be timed
            pass
        seen = execution.seen
    finally:
        ray.shutdown()
    assert execution.counts["tasks"] == len(frames)
    startup_s = seen[0] - t0  # pool start-up and the first task
    per_task_s = (seen[-1] - seen[0]) / max(1, len(seen) - 1)  # steady state, one frame per task

    n = len(frames)
    print(f"bench.ray: {n} demo frames, CPU, batch {args.batch_size}, {args.workers} workers x "
          f"{args.cpus_per_worker:g} CPU, {args.frames_per_task} frames per task (run end to end, model loading included)")
    print(f"  --executor local: {local.elapsed_s:.1f} s, {local.processed / local.elapsed_s:.2f} frames/s")
    print(f"  --executor ray:   {remote.elapsed_s:.1f} s, {remote.processed / remote.elapsed_s:.2f} frames/s "
          f"(ray.init {init_s:.1f} s not included)")
    print(f"  ratio ray/local: {local.elapsed_s / remote.elapsed_s:.2f}x frames/s; same texts per key: {same}")
    print(f"  Ray alone (workers that load and do nothing, one frame per task): pool start-up {startup_s:.1f} s, "
          f"then {1000 * per_task_s:.1f} ms per task = {1000 * per_task_s / args.frames_per_task:.2f} ms per frame "
          f"at {args.frames_per_task} frames per task ({1000 * per_task_s * n / args.frames_per_task / remote.elapsed_s / 1000:.1%} "
          f"of the ray run)")
    print("  on 2 shared CPU cores this ratio is Ray's overhead, not a speed-up; with one worker per GPU and a real "
          "VLM (hundreds of ms a frame) expect close to N x the local rate on N GPUs")
    if not same:
        print("  MISMATCH: the two stores differ")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
