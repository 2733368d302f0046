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

Flagged frames: the middle frame of every A -> B -> A, by key and category, in scene and time order. One scan of the rows
table (:mod:`annotate.quality.rows`), ordered and compared in numpy.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from annotate.quality.rows import QualityRows
from schemas import CATEGORIES, OPTIONS

EXAMPLES = 5


@dataclass
class Flicker:
    """The flicker figures of one set; ``frames``: the middle frames of A -> B -> A (key, category, options),
    when asked for; ``examples``: the first few of each category."""

    ordered: int  # frames with a scene and a time
    scenes: int
    categories: dict[str, dict[str, Any]]
    frames: pa.Table
    examples: dict[str, list[dict[str, Any]]] = field(default_factory=dict)

    @property
    def count(self) -> int:
        return sum(v["aba"] for v in self.categories.values())

    def to_dict(self, keys: bool = True) -> dict[str, Any]:
        out = {"ordered_frames": self.ordered, "scenes": self.scenes, "categories": self.categories,
               "count": self.count, "examples": self.examples}
        if keys and self.frames.num_rows == self.count:
            out["frames"] = self.frames.to_pylist()
        return out


def _codes(col: str) -> str:
    """SQL: a category column as its option index (``schemas.OPTIONS`` order), -1 where null."""
    cat = col.removeprefix("ref_")
    return f"coalesce(list_position({list(OPTIONS[cat])!r}, {col}) - 1, -1)::TINYINT AS {col}"


def flicker(rows: QualityRows, set_id: str, *, reference: bool = False, frames: bool = True) -> Flicker:
    """The flicker of ``set_id``; ``reference``: the rows table has ``ref_<category>`` columns to compare;
    ``frames=False``: the counts and a few examples, not every flagged frame.

    One scan of the rows table (options as small integers, rows named by where they are stored); the
    time order and the comparisons of consecutive frames are numpy over the scan (a sort by scene and
    time, then vectorised compares); keys are read for the frames listed only.
    """
    cols = list(CATEGORIES) + ([f"ref_{c}" for c in CATEGORIES] if reference else [])
    t = rows.st.sql(f"SELECT scene, ord, (hash(shard) >> 1)::BIGINT AS sh, shard_row, "
                    f"{', '.join(_codes(c) for c in cols)} FROM {rows.table} "
                    "WHERE annotation_set = $s AND scene IS NOT NULL AND ord IS NOT NULL", {"s": set_id})
    n = t.num_rows
    scene, ord_ = t.column("scene").to_numpy(), t.column("ord").to_numpy()
    sh, srow = t.column("sh").to_numpy(), t.column("shard_row").to_numpy()
    order = np.lexsort((ord_, scene))  # by scene, then time
    sc, od = scene[order], ord_[order]
    if n > 1 and ((sc[1:] == sc[:-1]) & (od[1:] == od[:-1])).any():  # equal times: by where they are stored
        order = np.lexsort((srow, sh, ord_, scene))
        sc = scene[order]
    same = sc[1:] == sc[:-1]  # (i, i+1) in one scene
    same3 = same[1:] & same[:-1]  # (i, i+1, i+2) in one scene

    def rate(a: int, b: int) -> float | None:
        return a / b if b else None

    figures: dict[str, dict[str, int]] = {}
    flips: list[tuple[str, np.ndarray, np.ndarray]] = []  # per category: middle positions, options (sorted order)
    for col in cols:
        a = t.column(col).to_numpy()[order].astype(np.int16)
        ok = a >= 0
        pairs = same & ok[1:] & ok[:-1]
        triples = same3 & ok[:-2] & ok[1:-1] & ok[2:]
        aba = triples & (a[:-2] == a[2:]) & (a[1:-1] != a[:-2])
        figures[col] = {"pairs": int(pairs.sum()), "changes": int((pairs & (a[1:] != a[:-1])).sum()),
                        "triples": int(triples.sum()), "aba": int(aba.sum())}
        if col in CATEGORIES and aba.any():
            mid = np.flatnonzero(aba) + 1
            flips.append((col, mid if frames else mid[:EXAMPLES], a))
    out: dict[str, dict[str, Any]] = {}
    for c in CATEGORIES:
        f = figures[c]
        fig = {**f, "change_rate": rate(f["changes"], f["pairs"]), "aba_rate": rate(f["aba"], f["triples"])}
        if reference:
            r = figures[f"ref_{c}"]
            fig.update(reference_pairs=r["pairs"], reference_change_rate=rate(r["changes"], r["pairs"]),
                       reference_aba_rate=rate(r["aba"], r["triples"]))
            ref_rate = fig["reference_change_rate"]
            fig["ratio"] = fig["change_rate"] / ref_rate if ref_rate and fig["change_rate"] is not None else None
        out[c] = fig
    listed = _FRAMES_SCHEMA.empty_table()
    if flips:  # in scene and time order, categories in canonical order
        pos = np.concatenate([m for _, m, _ in flips])
        keys = _keys_at(rows, set_id, sh[order[pos]], srow[order[pos]])
        parts, at = [], 0
        for col, mid, a in flips:
            names = pa.array(OPTIONS[col])
            parts.append(pa.table({"key": keys.slice(at, len(mid)), "category": pa.array(np.full(len(mid), col)),
                                   "before": names.take(pa.array(a[mid - 1])), "option": names.take(pa.array(a[mid])),
                                   "after": names.take(pa.array(a[mid + 1]))}, schema=_FRAMES_SCHEMA))
            at += len(mid)
        rank = np.concatenate([np.full(len(m), i) for i, (_, m, _) in enumerate(flips)])
        listed = pa.concat_tables(parts).take(pa.array(np.lexsort((rank, pos))))
    examples = {c: listed.filter(pc.equal(listed.column("category"), c)).slice(0, EXAMPLES).to_pylist()
                for c in CATEGORIES if figures[c]["aba"]}
    return Flicker(n, len(np.unique(scene)), out, listed if frames else _FRAMES_SCHEMA.empty_table(), examples)


def _keys_at(rows: QualityRows, set_id: str, sh: np.ndarray, srow: np.ndarray) -> pa.Array:
    """The keys of the set's rows stored at (shard hash ``sh``, ``shard_row``), in the given order."""
    con = rows.st.connection()
    con.register("_realad_flicker_at", pa.table({"sh": sh, "shard_row": srow, "i": np.arange(len(sh))}))
    try:
        t = rows.st.sql(f"SELECT p.i, r.key FROM _realad_flicker_at AS p JOIN {rows.table} AS r "
                        "ON r.shard_row = p.shard_row AND (hash(r.shard) >> 1)::BIGINT = p.sh "
                        "WHERE r.annotation_set = $s", {"s": set_id})
    finally:
        con.unregister("_realad_flicker_at")
    return t.column("key").combine_chunks().take(pc.sort_indices(t.column("i")))


_FRAMES_SCHEMA = pa.schema([("key", pa.string()), ("category", pa.string()), ("before", pa.string()),
                            ("option", pa.string()), ("after", pa.string())])


__all__ = ["Flicker", "flicker"]
