"""Strategy-command contradictions: frames whose four commands say otherwise than their own strategy.

No reference is needed: the cue lexicon of :mod:`annotate.quality.lexicon` reads each distinct
strategy once (what it asserts, negates or only hedges, per category;
:func:`~annotate.quality.lexicon.read_commands_many`: each distinct sentence and clause once, and
strategies whose cues read the same share one reading); the frames are counted from the rows table
(:mod:`annotate.quality.rows`) in one GROUP BY per (reading, commands), and each distinct combination
is judged once.

Per category:

- ``read``: frames with a valid command whose strategy says something of the category (an asserted
  or a negated cue);
- ``contradicting``: of those, frames whose command the strategy rules out ("turn left at the
  intersection" with RIGHT_TURN; "no need to brake" with EMERGENCY_BRAKE);
- ``rate``: contradicting / read; ``rate_of_frames``: contradicting / frames with a valid command.

Plus the frames listed in storage order (key, category, command, what the strategy allows or
excludes, the cues read) and ``mixed``: frames whose strategy asserts two incompatible options of one category
("slow down ... speed up"), which are never called contradicting.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from annotate.quality.lexicon import CommandReader, Reading
from annotate.quality.rows import QualityRows, storage_order
from schemas import CATEGORIES

EXAMPLES = 5


@dataclass
class Contradictions:
    """The figures of one set; ``frames`` lists every contradicting (key, category) with ``rule``, an
    index into ``rules`` (what the strategy allows or excludes there, and the cues read)."""

    commanded: int  # frames with a valid command
    categories: dict[str, dict[str, Any]]
    frames: pa.Table  # key, category, command, rule
    rules: list[dict[str, Any]] = field(default_factory=list)  # verdict, options, cues
    mixed: int = 0
    examples: dict[str, list[dict[str, Any]]] = field(default_factory=dict)

    def rows(self, table: pa.Table | None = None) -> list[dict[str, Any]]:
        """Frames (all, or ``table``'s) as dicts: key, category, command, verdict, options, cues."""
        t = self.frames if table is None else table
        return [{k: v for k, v in r.items() if k != "rule"} | self.rules[r["rule"]] for r in t.to_pylist()]

    @property
    def count(self) -> int:
        """(frame, category) pairs that contradict (``frames`` lists them when asked for)."""
        return sum(v["contradicting"] for v in self.categories.values())

    def to_dict(self, keys: bool = True) -> dict[str, Any]:
        out = {"commanded": self.commanded, "categories": self.categories, "mixed": self.mixed,
               "count": self.count, "examples": self.examples}
        if keys and self.frames.num_rows == self.count:
            out["frames"] = self.rows()
        return out


_FRAMES_SCHEMA = pa.schema([("key", pa.string()), ("category", pa.string()), ("command", pa.string()),
                            ("rule", pa.int32())])


#: Strategies split into sentences in DuckDB: printable ASCII only (there DuckDB's lower-casing, regexes and
#: splits are Python's: spaces the only whitespace, no case folding beyond A-Z); the others are read in Python.
_PLAIN = "regexp_full_match(t, '[ -~]*')"
#: :func:`annotate.quality.lexicon.body` and the sentence split of :func:`~annotate.quality.lexicon.clauses`.
_BODY = "lower(regexp_replace(t, '^ *when driving in the current scenario\\b[^:]*:', '', 'i'))"
_SENTENCES = (f"string_split_regex(trim(CASE WHEN contains(t, '  ') THEN regexp_replace({_BODY}, ' +', ' ', 'g') "
              f"ELSE {_BODY} END), '[.;!?]+(?: |$)')")  # the regex only where two spaces meet: 5x faster


def text_readings(con: duckdb.DuckDBPyConnection, texts: str) -> tuple[pa.Table, list[Reading]]:
    """Each strategy of the table ``texts`` (``text_id``, ``t``) read by the lexicon: (``text_id``, ``rd``)
    with ``rd`` an index into the readings returned, which are what
    :func:`~annotate.quality.lexicon.read_commands` gives each text (tests/annotate/test_quality_lexicon_fast.py).

    DuckDB splits the texts into sentences; Python reads each distinct sentence once
    (:class:`~annotate.quality.lexicon.CommandReader`) and folds each distinct sequence of sentence
    readings once, so no Python runs per text."""
    reader = CommandReader()
    name = f"_realad_sentences_{id(reader)}"
    con.execute(f"CREATE OR REPLACE TEMP TABLE {name} AS SELECT text_id, unnest(sp) AS sentence, "
                f"generate_subscripts(sp, 1) AS pos FROM (SELECT text_id, {_SENTENCES} AS sp FROM {texts} "
                f"WHERE t IS NOT NULL AND {_PLAIN})")
    try:
        sentences = con.sql(f"SELECT DISTINCT sentence FROM {name}").to_arrow_table().column(0).to_pylist()
        events: list[tuple[tuple[int, str], ...]] = [()]  # by id; 0: no cue
        ids: dict[tuple[tuple[int, str], ...], int] = {(): 0}
        eid = []
        for sentence in sentences:
            ev = reader.sentence(sentence)
            if ev not in ids:
                ids[ev] = len(events)
                events.append(ev)
            eid.append(ids[ev])
        con.register(f"{name}_ids", pa.table({"sentence": pa.array(sentences, pa.string()), "eid": pa.array(eid, pa.int32())}))
        try:  # each text's sequence of sentence readings, then the texts of each distinct sequence
            seqs = con.sql(f"SELECT seq, list(text_id) AS ids FROM (SELECT s.text_id, "
                           f"coalesce(list(m.eid ORDER BY s.pos) FILTER (WHERE m.eid > 0), []) AS seq "
                           f"FROM {name} AS s JOIN {name}_ids AS m USING (sentence) GROUP BY s.text_id) "
                           "GROUP BY seq").to_arrow_table()
        finally:
            con.unregister(f"{name}_ids")
    finally:
        con.execute(f"DROP TABLE IF EXISTS {name}")
    rd = [reader.reading(tuple(e for i in seq for e in events[i])) for seq in seqs.column("seq").to_pylist()]
    text_ids = pc.list_flatten(seqs.column("ids"))
    reps = pc.list_value_length(seqs.column("ids")).to_numpy(zero_copy_only=False)
    plain = pa.table({"text_id": text_ids.cast(pa.int64()),
                      "rd": pa.array(np.repeat(np.asarray(rd, dtype=np.int32), reps), pa.int32())})
    rest = con.sql(f"SELECT text_id, t FROM {texts} WHERE t IS NULL OR NOT {_PLAIN}").to_arrow_table()
    others = pa.table({"text_id": rest.column("text_id").cast(pa.int64()),
                       "rd": pa.array([reader.text(t) for t in rest.column("t").to_pylist()], pa.int32())})
    return pa.concat_tables([plain, others]), reader.readings


def contradictions(rows: QualityRows, set_id: str, *, frames: bool = True) -> Contradictions:
    """The contradictions of ``set_id`` (see the module docstring); ``frames=False`` lists only the
    examples, not every contradicting frame."""
    st, p = rows.st, {"s": set_id}
    cats = ", ".join(CATEGORIES)
    # each distinct text read once; texts whose cues read the same share one reading (``rd``), and the
    # frames are counted per (reading, commands): a contradiction depends on nothing else
    con = st.connection()
    by_text, readings = text_readings(con, rows.texts(set_id))
    con.register("_realad_text_readings", by_text)
    try:
        combos = st.sql(f"SELECT x.rd, {cats}, count(*) AS n FROM {rows.table} AS r "
                        "JOIN _realad_text_readings AS x USING (text_id) "
                        f"WHERE r.annotation_set = $s AND r.command_valid GROUP BY ALL ORDER BY ALL", p).to_pylist()
        stats = {c: {"read": 0, "contradicting": 0} for c in CATEGORIES}
        rules: list[dict[str, Any]] = []
        bad: dict[str, list[dict[str, Any]]] = {c: [] for c in CATEGORIES}  # (reading, option) that contradict
        seen_rule: dict[tuple[int, str, str], int] = {}  # (reading, category, option) -> its rule
        commanded = mixed = 0
        verdicts_of: dict[int, dict[str, tuple[str, frozenset[str]]]] = {}
        for c in combos:
            commanded += c["n"]
            r = readings[c["rd"]]
            mixed += c["n"] if r.mixed else 0
            verdicts = verdicts_of.get(c["rd"])
            if verdicts is None:
                verdicts = verdicts_of[c["rd"]] = r.verdicts()
            for cat in CATEGORIES:
                if cat not in verdicts:
                    continue
                stats[cat]["read"] += c["n"]
                if r.contradicts(cat, c[cat]):
                    stats[cat]["contradicting"] += c["n"]
                    if (c["rd"], cat, c[cat]) not in seen_rule:
                        seen_rule[(c["rd"], cat, c[cat])] = len(rules)
                        kind, opts = verdicts[cat]
                        rules.append({"verdict": kind, "options": sorted(opts), "cues": "; ".join(
                            f"{name} ({mode})" for name, mode in r.cues if mode in ("asserted", "negated"))})
                        bad[cat].append({"rd": c["rd"], "option": c[cat], "rule": len(rules) - 1})
        for cat in CATEGORIES:
            s_ = stats[cat]
            s_["rate"] = s_["contradicting"] / s_["read"] if s_["read"] else None
            s_["rate_of_frames"] = s_["contradicting"] / commanded if commanded else None
        parts, first = [], {}
        for cat in CATEGORIES:
            if not bad[cat]:
                continue
            name = f"_realad_contradicting_{cat}"
            con.register(name, pa.Table.from_pylist(bad[cat]))
            try:  # one join on (reading, option) per category
                join = (f"FROM {rows.table} AS r JOIN _realad_text_readings AS x USING (text_id) "
                        f"JOIN {name} AS b ON x.rd = b.rd AND r.{cat} = b.option "
                        "WHERE r.annotation_set = $s AND r.command_valid")
                # examples: the smallest key of each contradicting (strategy, commands), the smallest first
                first[cat] = st.sql(f"SELECT min(r.key) AS key, '{cat}' AS category, r.{cat} AS command, "
                                    f"b.rule::INTEGER AS rule {join} GROUP BY r.text_id, {', '.join(f'r.{c}' for c in CATEGORIES)}, "
                                    f"b.rule ORDER BY 1 LIMIT {EXAMPLES}", p)
                if frames:
                    parts.append(st.sql(f"SELECT r.key, '{cat}' AS category, r.{cat} AS command, b.rule::INTEGER AS rule, "
                                        f"{CATEGORIES.index(cat)} AS o, r.shard, r.shard_row {join}", p))
            finally:
                con.unregister(name)
    finally:
        con.unregister("_realad_text_readings")
    listed = _FRAMES_SCHEMA.empty_table()
    if parts:  # in storage order, categories in canonical order
        both = pa.concat_tables(parts)
        order = storage_order(both, both.column("o").to_numpy())
        listed = both.select(["key", "category", "command", "rule"]).take(pa.array(order)).cast(_FRAMES_SCHEMA)
    result = Contradictions(commanded, stats, listed, rules, mixed)
    for cat, of_cat in first.items():  # examples: the smallest keys of the contradicting (strategy, commands)
        if of_cat.num_rows:
            result.examples[cat] = result.rows(of_cat.cast(_FRAMES_SCHEMA))
    examples = result.examples
    shown = sorted({e["key"] for exs in examples.values() for e in exs})
    if shown:  # the strategy of each example, for these few keys only
        text = dict(zip(*st.sql(f"SELECT r.key, x.t FROM {rows.table} AS r LEFT JOIN {rows.texts(set_id)} AS x "
                                "USING (text_id) WHERE r.annotation_set = $s AND list_contains($k, r.key)",
                                {**p, "k": shown}).to_pydict().values()))
        for exs in examples.values():
            for e in exs:
                e["strategy_text"] = text.get(e["key"])
    return result


__all__ = ["Contradictions", "contradictions"]
