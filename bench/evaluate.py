"""Benchmark: ``realad eval`` (annotate.evaluate) on a large store, against pandas + scikit-learn in the same run,
and what the quality sections (annotate.quality) add to it.

    python -m bench.evaluate [--quick] [--frames N] [--distinct-texts]

A store of ``--frames`` synthetic nuScenes-like rows (bench.store's rows: 2% invalid, commands drawn
at random) and a reference over the same keys, in the shape ``realad reference`` writes: 5% of the
keys absent, 5% of the speeds null (scene ends), lane null throughout (nuScenes), and each other
value the annotation's in 70% of the frames, a random option otherwise.

Every row carries a nuScenes-like ``meta`` (40 frames a scene, 2 Hz timestamps), so flicker has
frames in order; strategies are bench.store's (64 distinct texts per 100k rows: a collapsed store), or
with ``--distinct-texts`` one of its own per frame (:func:`distinct_strategies`: the paper's opening,
then templated sentences with varied road, object, distance, manoeuvre, speed and caution, 30-50
words after the opening), which is what a VLM writes and what the quality sections' text work
(the lexicon once per distinct text, near-duplicates over every distinct embedding) pays for.

Ours: :func:`annotate.evaluate.evaluate` from an open store, agreement only (``--section
agreement``: every figure, confusion matrices and the sorted disagreement list), then with every
section there is data for (health with its near-duplicate search, contradictions, flicker), back to
back on the same open store: their ratio (wall and CPU time; the machine may be shared) is the cost
of the quality figures, as ``realad eval`` prints them and with every flagged frame listed
(``--json``). Baseline, what one writes by hand: the same rows through
``Store.sql(...).to_pandas()``, a pandas merge with the reference, options as integer codes, scikit-learn's
``confusion_matrix``, ``f1_score(average="macro")`` and ``cohen_kappa_score`` per category, and the
disagreements filtered and sorted in pandas. Both must give the same figures (checked here).
Default 1,000,000 frames; ``--quick`` 50,000.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
from sklearn.metrics import (  # imported before any timing
    cohen_kappa_score,
    confusion_matrix,
    f1_score,
)

from bench.store import ENCODER, synthetic_table
from schemas import OPTIONS
from store import StoreWriter, open_store

CHUNK = 100_000
DIM = 32  # the embedding plays no part in eval; a small one keeps the build short
CATS = ("direction", "speed", "emergency")  # nuScenes: no lane reference


#: ``--distinct-texts``: the parts of a templated strategy, one choice of each per frame (mixed radix of a
#: scrambled frame index, so no two frames of a store under 27.6M frames share a text): 30-50 words after the opening.
_PARTS: tuple[tuple[str, ...], ...] = (
    ("The road ahead is", "The street in front is", "The two-lane road is", "The urban road here is",
     "The multi-lane avenue is", "The narrow street is"),
    (" clear", " busy", " wet after rain", " lined with parked cars", " under construction"),
    (" and a car", " and a truck", " and a bus", " and a cyclist", " and a pedestrian", " and a motorcycle",
     " and a trailer", " and a traffic cone", " and a barrier", " and a van"),
    *[()],  # distance, filled below
    (" Keep the current lane", " Turn left at the intersection", " Turn right at the next junction",
     " Change to the left lane to pass it", " Change to the right lane", " Continue straight through the junction",
     " Prepare to turn left after the crosswalk", " Stay in the lane and follow the traffic"),
    (" and slow down to", " and maintain a steady speed of", " but do not brake, hold", " and accelerate gently to",
     " then reduce the speed to", " and keep the speed near", " while easing off to", " and come to a stop, then"
     " resume at"),
    *[()],  # speed, filled below
    (". Watch for pedestrians who may cross near the crosswalk.", ". No cyclists are on the right side.",
     ". Stay alert for vehicles merging from the left.", ". The traffic light ahead is green.",
     ". Leave a safe gap to the vehicle in front.", ". There are no obstacles in the lane."),
)
_DISTANCES = tuple(f" is about {d} metres ahead of the ego vehicle." for d in range(5, 65))
_SPEEDS = tuple(f" {v} km/h" for v in range(10, 50))


def distinct_strategies(start: int, n: int) -> pa.Array:
    """``--distinct-texts``: frame ``start + i``'s strategy, templated (see :data:`_PARTS`), the paper's opening first."""
    parts = [p or (_DISTANCES if k == 3 else _SPEEDS) for k, p in enumerate(_PARTS)]
    radix = np.array([len(p) for p in parts], dtype=np.int64)
    total = int(np.prod(radix))
    code = (np.arange(start, start + n, dtype=np.int64) * 1_000_003) % total  # a bijection: 1,000,003 is prime, not 2, 3, 5
    pieces = ["When driving in the current scenario, the driving decision-making thinking process is: "]
    for k in range(len(parts) - 1, -1, -1):
        code, digit = np.divmod(code, radix[k])
        pieces.insert(1, pa.array(parts[k]).take(pa.array(digit)))
    return pc.binary_join_element_wise(*pieces, "")


def build(root: Path, frames: int, distinct: bool = False) -> pa.Table:
    """Write the store; return the reference table."""
    writer = StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="bench")
    rng = np.random.default_rng(7)
    parts = []
    for start in range(0, frames, CHUNK):
        t = synthetic_table(start, min(CHUNK, frames - start), DIM)
        i = np.arange(start, start + t.num_rows)
        if distinct:
            j = t.schema.get_field_index("strategy_text")
            text = pc.if_else(t.column("strategy_valid"), distinct_strategies(start, t.num_rows), pa.nulls(t.num_rows, pa.string()))
            t = t.set_column(j, "strategy_text", text.cast(t.schema.field(j).type))
        meta = pc.binary_join_element_wise('{"scene_token": "scene-', pa.array((i // 40).astype(str)),
                                           '", "timestamp": ', pa.array((1_533_151_603_547_590 + (i % 40) * 500_000)
                                                                        .astype(str)), "}", "")
        t = t.set_column(t.schema.get_field_index("meta"), "meta", meta)
        writer.write(t)
        n = t.num_rows
        cols = {"key": t.column("key"), "dataset": pa.array(["nuscenes"] * n), "lane": pa.nulls(n, pa.string())}
        for cat in CATS:
            ann = t.column(cat).cast(pa.string()).combine_chunks()
            other = pa.array(np.array(OPTIONS[cat])[rng.integers(0, 3, n)])
            ref = pc.if_else(pa.array(rng.random(n) < 0.7), ann, other)
            ref = pc.if_else(pc.is_null(ref), other, ref)  # the reference has a value where the annotation is invalid
            if cat == "speed":
                ref = pc.if_else(pa.array(rng.random(n) < 0.05), pa.nulls(n, pa.string()), ref)
            cols[cat] = ref
        part = pa.table(cols)
        parts.append(part.filter(pa.array(rng.random(n) >= 0.05)))
    return pa.concat_tables(parts)


def baseline(st, ref: pa.Table) -> tuple[dict, int]:
    """pandas + scikit-learn: figures per category and the disagreement count."""
    sid = st.annotation_sets()[0]["id"]
    rows = st.sql("SELECT key, command_valid, direction::VARCHAR AS direction, speed::VARCHAR AS speed, "
                  "emergency::VARCHAR AS emergency FROM annotations WHERE annotation_set = $s", {"s": sid}).to_pandas()
    joined = rows.merge(ref.to_pandas(), on="key", how="left", suffixes=("", "_ref"))
    out, dis = {}, []
    for cat in CATS:
        both = joined[joined["command_valid"] & joined[cat].notna() & joined[f"{cat}_ref"].notna()]
        labels = list(OPTIONS[cat])  # integer codes: scikit-learn is far slower on string labels
        y_ref = pd.Categorical(both[f"{cat}_ref"], categories=labels).codes
        y_ann = pd.Categorical(both[cat], categories=labels).codes
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out[cat] = {"confusion": confusion_matrix(y_ref, y_ann, labels=[0, 1, 2]),
                        "macro_f1": f1_score(y_ref, y_ann, average="macro"), "kappa": cohen_kappa_score(y_ref, y_ann)}
        differ = both[y_ref != y_ann]
        dis.append(differ.assign(category=cat)[["key", "category", cat, f"{cat}_ref"]]
                   .rename(columns={cat: "annotation", f"{cat}_ref": "reference"}))
    listing = pd.concat(dis).sort_values(["key", "category"], kind="stable")
    return out, len(listing)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="50,000 frames instead of 1,000,000")
    ap.add_argument("--frames", type=int, help="frames in the store")
    ap.add_argument("--distinct-texts", action="store_true",
                    help="a strategy of its own for every frame (templated, 30-50 words: what a VLM writes), "
                         "instead of bench.store's 64 per 100k rows")
    args = ap.parse_args()
    frames = args.frames or (50_000 if args.quick else 1_000_000)
    from annotate.evaluate import (
        evaluate,  # imported before any timing, like the baseline's libraries
    )

    with tempfile.TemporaryDirectory(prefix="realad-bench-eval-") as tmp:
        t0 = time.perf_counter()
        ref = build(Path(tmp) / "store", frames, args.distinct_texts)
        print(f"store: {frames:,} frames ({'distinct' if args.distinct_texts else 'bench.store'} strategies), reference {ref.num_rows:,} keys, {os.cpu_count()} CPUs "
              f"(built in {time.perf_counter() - t0:.0f} s)", flush=True)
        with open_store(Path(tmp) / "store") as st:
            st.sql("SELECT count(*) FROM annotations")  # open the connection and views for both sides
            t = time.perf_counter()
            base, base_dis = baseline(st, ref)
            t_base = time.perf_counter() - t
            t = time.perf_counter()
            report = evaluate(st, ref, sections=["agreement"])
            t_ours = time.perf_counter() - t
            t, c = time.perf_counter(), time.process_time()
            evaluate(st, ref, sections=["agreement"])
            t_agree, c_agree = time.perf_counter() - t, time.process_time() - c
            t, c = time.perf_counter(), time.process_time()
            full = evaluate(st, ref, frames=False)  # what `realad eval` prints
            t_full, c_full = time.perf_counter() - t, time.process_time() - c
            t, c = time.perf_counter(), time.process_time()
            evaluate(st, ref)  # --json: every flagged frame listed
            t_json, c_json = time.perf_counter() - t, time.process_time() - c
        (s,) = report.sets
        for cat in CATS:
            f = s.categories[cat].figures
            assert (f.confusion == base[cat]["confusion"]).all(), cat
            assert abs(f.macro_f1 - base[cat]["macro_f1"]) < 1e-9 and abs(f.kappa - base[cat]["kappa"]) < 1e-9, cat
        assert s.disagreements.num_rows == base_dis
        print(f"pandas merge + scikit-learn (baseline, same store and reference): {t_base:.2f} s")
        print(f"realad eval (annotate.evaluate.evaluate): {t_ours:.2f} s = {t_ours / t_base:.2f}x the baseline; "
              f"{frames / t_ours:,.0f} frames/s; same confusion matrices, macro-F1, kappa and "
              f"{base_dis:,} disagreements")
        for cat in CATS:
            f = s.categories[cat].figures
            print(f"  {cat}: compared {f.compared:,}, agreement {f.agreement:.3f}, kappa {f.kappa:.3f}")
        (q,) = full.sets
        assert q.categories["direction"].figures.agreement == s.categories["direction"].figures.agreement
        h, c, fl = q.quality.health, q.quality.contradictions, q.quality.flicker
        print(f"realad eval with the quality sections (health, contradictions, flicker), back to back with agreement "
              f"alone ({t_agree:.2f} s, {c_agree:.2f} s CPU): {t_full:.2f} s = {t_full / t_agree:.2f}x "
              f"({c_full:.2f} s CPU = {c_full / c_agree:.2f}x); with every flagged frame listed (--json) {t_json:.2f} s "
              f"= {t_json / t_agree:.2f}x ({c_json / c_agree:.2f}x CPU)")
        print(f"  {h.collapse['distinct']:,} distinct strategies (near-duplicates: {h.collapse['method']}), "
              f"{c.count:,} contradicting (frame, category) pairs, {fl.count:,} A->B->A in {fl.ordered:,} frames of "
              f"{fl.scenes:,} scenes (random commands: far more than a real store flags)")


if __name__ == "__main__":
    main()
