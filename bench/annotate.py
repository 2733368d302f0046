"""Benchmark: `realad annotate`'s loop vs. a bare processor + model.generate loop, and resume.

    python -m bench.annotate [--model demo|PATH|tiny] [--frames 48] [--batch-size 8] [--device cpu]

(Run benchmarks with ``-m`` from the repo root: as ``python bench/annotate.py`` this file would
shadow the ``annotate`` package.)

1. Throughput: the same frames, model, batch size and greedy decoding with a fixed answer length
   (``--max-new-tokens``), measured in one run: (a) a bare loop that opens each image and calls
   ``processor`` + ``model.generate`` + ``batch_decode`` for the strategy and the command prompt;
   (b) ``run_annotate`` with one attempt per prompt (the same generation work), which adds image
   prefetching, validation, text encoding of valid strategies, and Parquet shards. Reports frames/s
   and our overhead = 1 - ours/bare. Model loading is excluded from both.
2. Resume: a store holding ``--resume-keys`` (default 100,000) done keys; a rerun of the same
   annotation set lists the frames, finds nothing pending and returns. Reports seconds.
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import numpy as np
import torch
from PIL import Image

import prompts
import schemas
from annotate.backends import get_backend
from annotate.engine import AnnotateConfig, run_annotate, set_identity_for
from annotate.images import load_image
from store.encoder import load_encoder


def make_frames(folder: Path, n: int, seed: int = 0) -> list[Path]:
    """Front-camera-like JPEGs (1600x900, like Bench2Drive) with some structure."""
    try:
        from annotate.demo.scenes import generate_scene
    except ImportError:  # the scene generator is optional for this benchmark
        generate_scene = None
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths = []
    for i in range(n):
        if generate_scene is not None:
            img = generate_scene(seed * 100_000 + i).image
        else:
            arr = rng.integers(0, 255, size=(90, 160, 3), dtype=np.uint8)
            img = Image.fromarray(arr).resize((1600, 900))
        p = folder / f"frame_{i:05d}.jpg"
        img.convert("RGB").save(p, "JPEG", quality=85)
        paths.append(p)
    return paths


def bare_loop(backend, paths: list[Path], batch_size: int, max_new_tokens: int, *, draft: bool = False) -> float:
    """The baseline: what a researcher would write by hand with transformers, nothing more.

    ``draft=True`` decodes the JPEGs as the engine does (reduced DCT scale, never below the
    processor's pixel budget), so the ratio isolates the engine's own overhead."""
    proc, model = backend.processor, backend.model
    texts = {}
    for pid in (prompts.STRATEGY, prompts.COMMAND):
        msgs = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompts.load_prompt(pid).text}]}]
        texts[pid] = proc.apply_chat_template(msgs, add_generation_prompt=True, tokenize=False)
    t0 = time.perf_counter()
    for i in range(0, len(paths), batch_size):
        if draft:
            images = [load_image(str(p), backend.pixel_budget).image for p in paths[i : i + batch_size]]
        else:
            images = [Image.open(p).convert("RGB") for p in paths[i : i + batch_size]]
        for pid in (prompts.STRATEGY, prompts.COMMAND):
            enc = proc(text=[texts[pid]] * len(images), images=images, padding=True, return_tensors="pt")
            enc = enc.to(backend.device, dtype=model.dtype)
            with torch.inference_mode():
                out = model.generate(**enc, max_new_tokens=max_new_tokens, do_sample=False,
                                     pad_token_id=backend.tokenizer.pad_token_id, eos_token_id=backend.eos_token_ids)
            proc.batch_decode(out[:, enc["input_ids"].shape[1]:], skip_special_tokens=True)
    return time.perf_counter() - t0


def ours(backend, encoder, root: Path, store: Path, model: str, batch_size: int, max_new_tokens: int,
         max_attempts: int = 1) -> tuple[float, object]:
    cfg = AnnotateConfig(root=str(root), store=str(store), model=model, source="folder", batch_size=batch_size,
                         max_attempts=max_attempts, progress=False,
                         backend_options={"device": str(backend.device), "max_new_tokens": max_new_tokens})
    t0 = time.perf_counter()
    summary = run_annotate(cfg, backend=backend, encoder=encoder)
    return time.perf_counter() - t0, summary


def resume_bench(encoder, n_keys: int, work: Path, model: str) -> float:
    """Seconds for a rerun over ``n_keys`` frames that are all stored already."""
    from store.writer import StoreWriter

    manifest = work / "frames.csv"
    with open(manifest, "w") as f:
        f.write("key,image_path\n")
        for i in range(n_keys):
            f.write(f"v1/Clip_{i // 1000:04d}_{i % 1000},img/{i}.jpg\n")
    store = work / "resume-store"
    cfg = AnnotateConfig(root=str(manifest), store=str(store), model=model, source="manifest", progress=False)
    base = dict(set_identity_for(cfg, encoder.id), source="manifest", run_id="bench")
    writer = StoreWriter(store, embedding_dim=encoder.dim, encoder_id=encoder.id, run_id="bench")
    chunk = 50_000
    for s in range(0, n_keys, chunk):
        rows = [dict(base, key=f"v1/Clip_{i // 1000:04d}_{i % 1000}", image_path=f"/img/{i}.jpg")
                for i in range(s, min(n_keys, s + chunk))]
        writer.write(schemas.rows_to_table(rows, encoder.dim, encoder.id))
    t0 = time.perf_counter()
    summary = run_annotate(cfg, encoder=encoder)
    dt = time.perf_counter() - t0
    assert summary.processed == 0 and summary.skipped_done == n_keys, summary
    return dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="demo", help="'demo', a model folder, or 'tiny' (random tiny Qwen2-VL)")
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--max-new-tokens", type=int, default=48)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="auto")
    ap.add_argument("--resume-keys", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=2, help="alternate bare/ours this many times, keep the best")
    args = ap.parse_args()

    work = Path(tempfile.mkdtemp(prefix="realad-bench-"))
    try:
        model = args.model
        if model == "tiny":
            from annotate.demo.tiny import build_tiny_vlm

            model = str(build_tiny_vlm(work / "tiny"))
        backend = get_backend("hf", model, device=args.device, dtype=args.dtype, batch_size=args.batch_size,
                              max_new_tokens=args.max_new_tokens)
        encoder = load_encoder("default", device="cpu" if args.device == "cpu" else args.device)
        paths = make_frames(work / "frames", args.frames)
        # warm-up: first calls pay one-off costs (kernel selection, allocator) for both loops alike
        bare_loop(backend, paths[: args.batch_size], args.batch_size, args.max_new_tokens)
        bare_t, draft_t, ours_t, summary = [], [], [], None
        for r in range(args.repeats):  # interleaved, best of each: the machine may be shared
            bare_t.append(bare_loop(backend, paths, args.batch_size, args.max_new_tokens))
            draft_t.append(bare_loop(backend, paths, args.batch_size, args.max_new_tokens, draft=True))
            t, summary = ours(backend, encoder, work / "frames", work / f"store{r}", model, args.batch_size,
                              args.max_new_tokens)
            ours_t.append(t)
        b, d, o = min(bare_t), min(draft_t), min(ours_t)
        print(f"device {backend.device}, dtype {backend.model.dtype}, model {model}, {args.frames} frames, "
              f"batch {args.batch_size}, max_new_tokens {args.max_new_tokens}, torch threads {torch.get_num_threads()}")
        print(f"{'loop':<34}{'seconds':>10}{'frames/s':>12}")
        print(f"{'bare processor+generate':<34}{b:>10.2f}{args.frames / b:>12.2f}")
        print(f"{'bare, JPEGs decoded as ours':<34}{d:>10.2f}{args.frames / d:>12.2f}")
        print(f"{'realad annotate (1 attempt)':<34}{o:>10.2f}{args.frames / o:>12.2f}")
        overhead = o / b - 1
        print(f"ratio ours/bare frames/s = {b / o:.3f}; overhead {100 * overhead:+.1f}% "
              f"(target <= +15%: {'PASS' if overhead <= 0.15 else 'MISS'})")
        print(f"ratio ours/bare-with-our-decoding = {d / o:.3f}; overhead of the loop itself (validation, "
              f"encoding, shards, prefetch) {100 * (o / d - 1):+.1f}%")
        print(f"  valid first try in that run: strategy {summary.strategy_valid_first_try}/{summary.processed}, "
              f"command {summary.command_valid_first_try}/{summary.processed}")
        t5, s5 = ours(backend, encoder, work / "frames", work / "store-regen", model, args.batch_size,
                      args.max_new_tokens, max_attempts=5)
        print(f"{'realad annotate (up to 5 attempts)':<34}{t5:>10.2f}{args.frames / t5:>12.2f}"
              f"   regenerations {s5.regenerations}, invalid after 5: {s5.invalid_final}")
        if args.resume_keys:
            dt = resume_bench(encoder, args.resume_keys, work, model)
            print(f"resume over {args.resume_keys:,} done keys: {dt:.2f} s (target < 2 s: {'PASS' if dt < 2 else 'MISS'})")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
