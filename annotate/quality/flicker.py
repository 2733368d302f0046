"""Flicker: do the commands jump from frame to frame more than the driving did?

Frames are put in time order within their scene: nuScenes rows by ``meta.scene_token`` and
``meta.timestamp`` (2 Hz key frames), Bench2Drive rows by ``meta.clip`` and ``meta.frame_idx``
(10 Hz; the clip as the scene). Sources without an order (folder, manifest) have no flicker.
Consecutive means consecutive among the set's stored frames of the scene.

Per category, over the set's ordered frames:

- ``change_rate``: of consecutive pairs with a valid command in both, the share whose option
  differs;
- ``aba_rate``: of consecutive triples valid in all three, the share that go A -> B -> A (the
  middle frame differs and the outer two agree): a flicker the driving rarely has at 2 Hz;
- the same two rates of the reference's commands on the same frames (``reference_change_rate``,
  ``reference_aba_rate``; with a reference), so a user sees whether the VLM is jumpier than the
  ego was; ``ratio``: the set's change rate over the reference's.

Flagged frames: the middle frame of every A -> B -> A, by key and category. One window query over
the rows table (:mod:`annotate.quality.rows`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import pyarrow as pa

from schemas import CATEGORIES
from store import Store


@dataclass
class Flicker:
    """The flicker figures of one set; ``frames``: the middle frames of A -> B -> A (key, category, options)."""

    ordered: int  # frames with a scene and a time
    scenes: int
    categories: dict[str, dict[str, Any]]
    frames: pa.Table

    def to_dict(self, keys: bool = True) -> dict[str, Any]:
        out = {"ordered_frames": self.ordered, "scenes": self.scenes, "categories": self.categories,
               "count": self.frames.num_rows}
        if keys:
            out["frames"] = self.frames.to_pylist()
        return out


def _rates(col: str) -> str:
    """SQL aggregates of one option column with its lag/lead columns ``{col}_p`` / ``{col}_n``."""
    return (f"count(*) FILTER (WHERE {col} IS NOT NULL AND {col}_p IS NOT NULL) AS {col}_pairs, "
            f"count(*) FILTER (WHERE {col} <> {col}_p) AS {col}_changes, "
            f"count(*) FILTER (WHERE {col} IS NOT NULL AND {col}_p IS NOT NULL AND {col}_n IS NOT NULL) AS {col}_triples, "
            f"count(*) FILTER (WHERE {col}_p = {col}_n AND {col} <> {col}_p) AS {col}_aba")


def flicker(st: Store, rows_table: str, set_id: str, *, reference: bool = False) -> Flicker:
    """The flicker of ``set_id``; ``reference``: the rows table has ``ref_<category>`` columns to compare."""
    cols = list(CATEGORIES) + ([f"ref_{c}" for c in CATEGORIES] if reference else [])
    lags = ", ".join(f"{c}, lag({c}) OVER w AS {c}_p, lead({c}) OVER w AS {c}_n" for c in cols)
    seq = (f"SELECT key, scene, {lags} FROM {rows_table} WHERE annotation_set = $s AND scene IS NOT NULL "
           "AND ord IS NOT NULL WINDOW w AS (PARTITION BY scene ORDER BY ord, key)")
    p = {"s": set_id}
    st.sql(f"CREATE OR REPLACE TEMP TABLE _realad_flicker AS {seq}", p)
    try:
        agg = st.sql("SELECT count(*) AS n, count(DISTINCT scene) AS scenes, "
                     + ", ".join(_rates(c) for c in cols) + " FROM _realad_flicker").to_pylist()[0]
        flips = " UNION ALL ".join(
            f"SELECT key, '{c}' AS category, {c}_p AS before, {c} AS option, {c}_n AS after, {i} AS o "
            f"FROM _realad_flicker WHERE {c}_p = {c}_n AND {c} <> {c}_p" for i, c in enumerate(CATEGORIES))
        frames = st.sql(f"SELECT key, category, before, option, after FROM ({flips}) ORDER BY key, o")
    finally:
        st.sql("DROP TABLE IF EXISTS _realad_flicker")

    def rate(a: int, b: int) -> float | None:
        return a / b if b else None

    out: dict[str, dict[str, Any]] = {}
    for c in CATEGORIES:
        fig = {"pairs": agg[f"{c}_pairs"], "changes": agg[f"{c}_changes"], "triples": agg[f"{c}_triples"],
               "aba": agg[f"{c}_aba"], "change_rate": rate(agg[f"{c}_changes"], agg[f"{c}_pairs"]),
               "aba_rate": rate(agg[f"{c}_aba"], agg[f"{c}_triples"])}
        if reference:
            r = f"ref_{c}"
            fig.update(reference_pairs=agg[f"{r}_pairs"], reference_change_rate=rate(agg[f"{r}_changes"], agg[f"{r}_pairs"]),
                       reference_aba_rate=rate(agg[f"{r}_aba"], agg[f"{r}_triples"]))
            ref_rate = fig["reference_change_rate"]
            fig["ratio"] = fig["change_rate"] / ref_rate if ref_rate and fig["change_rate"] is not None else None
        out[c] = fig
    return Flicker(int(agg["n"]), int(agg["scenes"]), out, frames)


__all__ = ["Flicker", "flicker"]
