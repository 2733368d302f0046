"""Benchmark: ``realad report`` on a large store, against ``realad stats`` on the same store in the same run.

    python -m bench.report [--quick] [--rows N]

A store of synthetic rows (bench.store's nuScenes-like rows, 384-d embeddings): 2,000,000 frames in
annotation set A plus 1,000,000 of them again in set B (other commands), or 100,000 + 50,000 with
``--quick``. Every row points at one of 200 real 1600x900 JPEG front-camera frames (generated scenes
of the demo, shifted and relit so each file differs), so the gallery decodes and embeds real images.

Figures: seconds of ``store_stats`` (what ``realad stats`` computes: the aggregate pass any report
needs) and of the quality sections as the report computes them (``evaluate`` without a reference,
counts and examples: the "Text quality" pass), the two baselines; seconds of ``write_report`` with
the defaults (200 gallery frames per set, the sets compared with ``compare_sets``, 24 disagreements
side by side), its ratios to the stats pass and to both passes together, and the size of the page.
Targets: the page < 10 MB; on the full store the report <= 2x the two passes together (the
samples, comparisons and thumbnails are a few cheap passes more).
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
from PIL import Image, ImageEnhance

from annotate.evaluate import evaluate
from annotate.quality import SECTIONS
from annotate.report import DEFAULT_SAMPLE, write_report
from bench.store import ENCODER, synthetic_table
from store import StoreWriter, open_store
from store.stats import store_stats

IMAGES = 200
CHUNK = 100_000


def write_images(folder: Path, n: int, scenes: int) -> list[str]:
    """``n`` distinct 1600x900 JPEGs made from ``scenes`` generated driving scenes."""
    from annotate.demo.scenes import generate_scene

    base = [generate_scene(5000 + i).image for i in range(scenes)]
    paths = []
    for i in range(n):
        img = base[i % scenes]
        shifted = Image.fromarray(np.roll(np.asarray(img), 37 * i, axis=1))
        ImageEnhance.Brightness(shifted).enhance(0.8 + 0.4 * (i % 7) / 6).save(folder / f"{i:04d}.jpg", quality=90)
        paths.append(str(folder / f"{i:04d}.jpg"))
    return paths


def _with(table: pa.Table, name: str, values: pa.Array) -> pa.Table:
    i = table.schema.get_field_index(name)
    return table.set_column(i, table.schema.field(i), values.cast(table.schema.field(i).type))


def build_store(root: Path, rows: int, images: list[str]) -> None:
    """Set A over ``rows`` keys, set B over the first half of them with other commands."""
    writer = StoreWriter(root, embedding_dim=384, encoder_id=ENCODER, run_id="bench")
    for set_name, n, seed in (("a", rows, 0), ("b", rows // 2, 1)):
        for start in range(0, n, CHUNK):
            t = synthetic_table(start, min(CHUNK, n - start), 384, seed=seed)
            paths = pa.array([images[(start + j) % len(images)] for j in range(t.num_rows)])
            t = _with(t, "image_path", paths)
            if set_name == "b":
                t = _with(t, "annotation_set", pa.array(["fedcba9876543210"] * t.num_rows))
                t = _with(t, "model_id", pa.array(["Qwen/Qwen2-VL-2B-Instruct"] * t.num_rows))
            writer.write(t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="100k + 50k rows instead of 2M + 1M")
    ap.add_argument("--rows", type=int, help="rows of set A (set B has half)")
    ap.add_argument("--work", type=Path, help="keep the images and the store in this folder and reuse them "
                    "when it holds them already (the 2M-row build takes minutes)")
    args = ap.parse_args()
    rows = args.rows or (100_000 if args.quick else 2_000_000)
    with tempfile.TemporaryDirectory(prefix="realad-bench-report-") as tmp:
        work = args.work or Path(tmp)
        t0 = time.perf_counter()
        if not (work / "store" / "manifest.json").exists():
            (work / "images").mkdir(parents=True, exist_ok=True)
            images = write_images(work / "images", IMAGES, 4 if args.quick else 12)
            build_store(work / "store", rows, images)
        print(f"store: {rows:,} + {rows // 2:,} rows, {IMAGES} distinct 1600x900 JPEGs, {os.cpu_count()} CPUs "
              f"(built in {time.perf_counter() - t0:.0f} s)", flush=True)
        with open_store(work / "store") as st:
            t = time.perf_counter()
            stats = store_stats(st)
            t_stats = time.perf_counter() - t
        with open_store(work / "store") as st:
            t = time.perf_counter()
            evaluate(st, None, sections=SECTIONS, required=(), frames=False)
            t_quality = time.perf_counter() - t
        with open_store(work / "store") as st:
            result = write_report(st, work / "report.html")
        assert stats["rows"] == rows + rows // 2
        ratio = result.seconds / t_stats
        both = result.seconds / (t_stats + t_quality)
        mb = result.bytes / 1e6
        print(f"realad stats (baseline, same store): {t_stats:.2f} s")
        print(f"the quality sections as the report computes them (baseline, same store): {t_quality:.2f} s")
        print(f"realad report, defaults ({DEFAULT_SAMPLE} frames per set, 2 sets compared): {result.seconds:.2f} s "
              f"= {ratio:.2f}x the stats pass, {both:.2f}x the two passes; page {mb:.2f} MB ({result.frames} cards, "
              f"{result.images} images embedded, {result.missing_images} unavailable)")
        print(f"target page < 10 MB: {'ok' if mb < 10 else 'MISSED'}", end="")
        if args.quick:  # thumbnails and page assembly, fixed costs, dominate a small store: no ratio target
            print()
        else:
            print(f"; report <= 2x the two passes: {'ok' if both <= 2 else 'MISSED'}")


if __name__ == "__main__":
    main()
