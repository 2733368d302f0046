"""Strategy-command contradictions: frames whose four commands say otherwise than their own strategy.

No reference is needed: the cue lexicon of :mod:`annotate.quality.lexicon` reads each distinct
strategy once (what it asserts, negates or only hedges, per category); each distinct combination
of (strategy, commands) is then judged, and the frames are counted from the rows table
(:mod:`annotate.quality.rows`) in one GROUP BY.

Per category:

- ``read``: frames with a valid command whose strategy says something of the category (an asserted
  or a negated cue);
- ``contradicting``: of those, frames whose command the strategy rules out ("turn left at the
  intersection" with RIGHT_TURN; "no need to brake" with EMERGENCY_BRAKE);
- ``rate``: contradicting / read; ``rate_of_frames``: contradicting / frames with a valid command.

Plus the frames listed (key, category, command, what the strategy allows or excludes, the cues
read) and ``mixed``: frames whose strategy asserts two incompatible options of one category
("slow down ... speed up"), which are never called contradicting.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc

from annotate.quality.lexicon import read_commands
from schemas import CATEGORIES
from store import Store

EXAMPLES = 5


@dataclass
class Contradictions:
    """The figures of one set; ``frames`` lists every contradicting (key, category)."""

    commanded: int  # frames with a valid command
    categories: dict[str, dict[str, Any]]
    frames: pa.Table  # key, category, command, verdict, options, cues
    mixed: int = 0
    examples: dict[str, list[dict[str, Any]]] = field(default_factory=dict)

    def to_dict(self, keys: bool = True) -> dict[str, Any]:
        out = {"commanded": self.commanded, "categories": self.categories, "mixed": self.mixed,
               "count": self.frames.num_rows, "examples": self.examples}
        if keys:
            out["frames"] = self.frames.to_pylist()
        return out


_FRAMES_SCHEMA = pa.schema([("key", pa.string()), ("category", pa.string()), ("command", pa.string()),
                            ("verdict", pa.string()), ("options", pa.list_(pa.string())), ("cues", pa.string())])


def contradictions(st: Store, rows_table: str, set_id: str) -> Contradictions:
    """The contradictions of ``set_id`` (see the module docstring)."""
    p = {"s": set_id}
    cats = ", ".join(CATEGORIES)
    combos = st.sql(f"SELECT text_id, any_value(strategy_text) AS t, {cats}, count(*) AS n FROM {rows_table} "
                    f"WHERE annotation_set = $s AND command_valid GROUP BY text_id, {cats} "
                    f"ORDER BY text_id, {cats}", p).to_pylist()
    readings: dict[int, Any] = {}
    stats = {c: {"read": 0, "contradicting": 0} for c in CATEGORIES}
    bad: list[dict[str, Any]] = []
    commanded = mixed = 0
    for c in combos:
        commanded += c["n"]
        r = readings.get(c["text_id"])
        if r is None:
            r = readings[c["text_id"]] = read_commands(c["t"])
        mixed += c["n"] if r.mixed else 0
        verdicts = r.verdicts()
        for cat in CATEGORIES:
            if cat not in verdicts:
                continue
            stats[cat]["read"] += c["n"]
            if r.contradicts(cat, c[cat]):
                stats[cat]["contradicting"] += c["n"]
                kind, opts = verdicts[cat]
                bad.append({"text_id": c["text_id"], **{k: c[k] for k in CATEGORIES}, "category": cat,
                            "verdict": kind, "options": sorted(opts),
                            "cues": "; ".join(f"{name} ({mode})" for name, mode in r.cues if mode in ("asserted", "negated")),
                            "n": c["n"]})
    for cat in CATEGORIES:
        s = stats[cat]
        s["rate"] = s["contradicting"] / s["read"] if s["read"] else None
        s["rate_of_frames"] = s["contradicting"] / commanded if commanded else None
    frames = _FRAMES_SCHEMA.empty_table()
    if bad:
        con = st.connection()
        con.register("_realad_contradicting", pa.Table.from_pylist(bad))
        try:
            match = " AND ".join(f"r.{c} IS NOT DISTINCT FROM b.{c}" for c in CATEGORIES)
            frames = st.sql(
                f"SELECT r.key, b.category, CASE b.category {' '.join(f'WHEN {c!r} THEN r.{c}' for c in CATEGORIES)} END "
                f"AS command, b.verdict, b.options, b.cues FROM {rows_table} AS r "
                f"JOIN _realad_contradicting AS b ON r.text_id = b.text_id AND {match} "
                f"WHERE r.annotation_set = $s AND r.command_valid ORDER BY r.key, b.category", p).cast(_FRAMES_SCHEMA)
        finally:
            con.unregister("_realad_contradicting")
    examples = {}
    for cat in CATEGORIES:
        of_cat = frames.filter(pc.equal(frames.column("category"), cat))
        if of_cat.num_rows:
            examples[cat] = of_cat.slice(0, EXAMPLES).to_pylist()
    shown = sorted({e["key"] for exs in examples.values() for e in exs})
    if shown:  # the strategy of each example, read for these few keys only
        text = dict(zip(*st.sql(f"SELECT key, strategy_text FROM {rows_table} WHERE annotation_set = $s "
                                "AND list_contains($k, key)", {**p, "k": shown}).to_pydict().values()))
        for exs in examples.values():
            for e in exs:
                e["strategy_text"] = text.get(e["key"])
    return Contradictions(commanded, stats, frames, mixed, examples)


__all__ = ["Contradictions", "contradictions"]
