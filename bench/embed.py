"""Benchmark: ``realad embed`` (re-embed a store's strategies with another encoder) against a bare
``SentenceTransformer.encode`` of the same texts, in one run.

    python -m bench.embed [--rows N] [--repeat R] [--encoder default|FOLDER] [--device cpu|cuda]

A source store of N synthetic rows (nuScenes-like keys, distinct ~200-character strategies, 2%
invalid, as annotate writes them) is re-embedded with the encoder into a fresh store, R times,
alternating with the baseline: ``SentenceTransformer.encode`` of the valid rows' texts with the same
batch size, normalised, to numpy, and nothing else (no store read, no shard written). Both use the
same loaded model, so the model's load time is in neither. Target: >= 0.9x the baseline's rate.

On a machine other jobs share, the two rates swing by tens of percent between runs, so the run also
reports the time ``realad embed`` spends outside the encoder's ``encode`` (reading the source store,
pending keys, building and writing shards, run records): that share does not depend on the load.
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.store import frame_keys
from schemas import rows_to_table
from store import StoreWriter
from store.reembed import reembed

_WORDS = ("slow down yield pedestrian crossing ahead keep lane maintain safe distance from the vehicle in front "
          "prepare to stop at the red light turn left at the intersection watch the cyclist on the right merge "
          "carefully bus truck parked door opening wet road low sun glare construction zone narrow").split()


def texts(n: int, seed: int = 0) -> list[str]:
    """N distinct strategy-like texts (~200 characters)."""
    rng = np.random.default_rng(seed)
    return [f"Frame {i}: " + " ".join(rng.choice(_WORDS, 30)).capitalize() + "." for i in range(n)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", type=int, default=4096)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--encoder", default="default")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--batch-size", type=int, default=64)
    args = ap.parse_args()
    from schemas import set_identity
    from store.encoder import load_encoder

    enc = load_encoder(args.encoder, device=args.device, batch_size=args.batch_size)
    if enc._st is None:
        raise SystemExit("the baseline is SentenceTransformer.encode: give a sentence-transformers encoder folder")
    with tempfile.TemporaryDirectory(prefix="realad-bench-embed-") as tmp:
        work = Path(tmp)
        keys = frame_keys(0, args.rows)
        all_texts = texts(args.rows)
        rng = np.random.default_rng(1)
        invalid = rng.random(args.rows) < 0.02
        ident = set_identity(model_id="bench/vlm", model_key="bench/vlm", backend="hf", command_mode="free",
                             strategy_prompt_id="paper_strategy", strategy_prompt_sha256="s" * 64,
                             command_prompt_id="paper_command", command_prompt_sha256="c" * 64, encoder_id="bench/src-8")
        src_dim = 8
        rows = []
        for k, t, bad in zip(keys, all_texts, invalid):
            row = {"key": k, "source": "nuscenes", "image_path": f"/data/{k}.jpg", **ident, "run_id": "bench",
                   "strategy_attempts": 1, "command_attempts": 1, "strategy_seeds": [None], "command_seeds": [None],
                   "strategy_raw": [t], "command_raw": ["x"], "strategy_text": t, "strategy_valid": not bad,
                   "command_valid": False, "command_error": "bench"}
            if not bad:
                row["strategy_embedding"] = np.eye(src_dim, dtype=np.float32)[0]
            rows.append(row)
        StoreWriter(work / "src", embedding_dim=src_dim, encoder_id="bench/src-8", run_id="bench").write(
            rows_to_table(rows, src_dim, "bench/src-8"))
        valid_texts = [t for t, bad in zip(all_texts, invalid) if not bad]
        enc.encode(valid_texts[:64])  # warm-up, both sides
        t_bare, t_ours, outside = float("inf"), float("inf"), float("inf")
        real_encode = enc.encode
        in_encode = [0.0]

        def timed_encode(texts):
            t = time.perf_counter()
            try:
                return real_encode(texts)
            finally:
                in_encode[0] += time.perf_counter() - t

        enc.encode = timed_encode
        for r in range(args.repeat):
            t0 = time.perf_counter()
            bare = enc._st.encode(valid_texts, batch_size=args.batch_size, normalize_embeddings=True,
                                  convert_to_numpy=True, show_progress_bar=False)
            t_bare = min(t_bare, time.perf_counter() - t0)
            out = work / f"out{r}"
            in_encode[0] = 0.0
            t0 = time.perf_counter()
            summary = reembed(work / "src", out, args.encoder, text_encoder=enc, progress=False,
                              batch_size=args.batch_size)
            took = time.perf_counter() - t0
            t_ours, outside = min(t_ours, took), min(outside, took - in_encode[0])
            assert summary.rows_written == args.rows and summary.texts_embedded == len(valid_texts)
            shutil.rmtree(out)
        assert bare.shape == (len(valid_texts), enc.dim)
    n = len(valid_texts)
    ratio = t_bare / t_ours
    print(f"realad embed: {args.rows} rows ({n} strategies), encoder {enc.id} ({enc.dim}-d) on {args.device}, "
          f"batch {args.batch_size}, best of {args.repeat}")
    print(f"{'':<36}{'seconds':>10}{'texts/s':>10}")
    print(f"{'bare SentenceTransformer.encode':<36}{t_bare:>10.2f}{n / t_bare:>10.1f}")
    print(f"{'realad embed (store to store)':<36}{t_ours:>10.2f}{n / t_ours:>10.1f}")
    print(f"ratio {ratio:.2f}x of the bare rate (target >= 0.9x): {'PASS' if ratio >= 0.9 else 'MISS'}")
    print(f"realad embed's own work outside encode(): {outside:.2f} s, {100 * outside / t_ours:.1f}% of its run "
          f"(so {t_bare / (t_bare + outside):.2f}x of the bare rate at equal encoder speed)")


if __name__ == "__main__":
    main()
