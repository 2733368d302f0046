"""``realad report``: one self-contained HTML page to look at a store.

What the page holds, per annotation set: the figures of ``realad stats`` (the same
:func:`store.stats.store_stats` object, embedded machine-readable too), the set's identity (model,
backend, prompts with their sha256, encoder) and its runs; the command distribution of each
category as bar charts; the most frequent failure reasons with example frames and the raw answer
of every attempt; a gallery of sampled frames (thumbnail, key, strategy, the four commands,
attempts, errors) filterable by command value. With a reference: agreement, kappa and confusion
matrices per category (:func:`annotate.evaluate.evaluate`) and gallery frames marked where they
disagree. With two or more sets: the same figures between each pair
(:func:`annotate.evaluate.compare_sets`) and their disagreeing frames side by side.

Cost: the aggregates are DuckDB queries over the whole store (no sampling, a few seconds on two
million rows); only the gallery and the example lists are samples, drawn by a seeded hash of the
key (``ORDER BY hash(key || ':' || seed)``), so the same store and options give the same page byte
for byte (with the same DuckDB, whose ``hash`` it is), and a set's gallery shows the same frames as another set's where they share keys. The page
size is bounded by the sample: thumbnails are about 320 px wide JPEGs (each image embedded once,
however many cards show it), so the default 200 frames give a page of a few MB.

The page's data classes are :mod:`annotate.report.data`; rendering (escaping, thumbnails) lives in
:mod:`annotate.report.html`, writing the page in :func:`annotate.report.write_report`.
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import duckdb
import pyarrow as pa
import pyarrow.compute as pc

from annotate.evaluate import EvalError, EvalReport, check_reference, compare_sets, evaluate, stored_reference
from annotate.quality import SECTIONS, add_health
from annotate.report.data import DEFAULT_PAIRS, DEFAULT_SAMPLE, Comparison, ReportData, ReviewPage, SetSection
from annotate.review import draw_sample
from schemas import CATEGORIES
from store.errors import StoreError
from store.reader import Store
from store.references import reference_path
from store.reviews import FIELDS, store_identity
from store.runs import RunRecord, run_records
from store.stats import store_stats

#: Example frames shown per failure reason.
EXAMPLES_PER_FAILURE = 2

#: What a gallery card and a failure example show of a row.
FRAME_COLUMNS = ("key", "annotation_set", "source", "image_path", "strategy_text", "strategy_valid", "strategy_error",
                 "command_valid", "command_error", *CATEGORIES, "strategy_attempts", "command_attempts",
                 "strategy_raw", "command_raw", "strategy_seeds", "command_seeds", "error", "run_id")


class ReportError(StoreError):
    """The report cannot be made as asked (bad ``--where``, bad sample size, unknown set, ...)."""


# -- sampling and rows --------------------------------------------------------------------------------


#: The report's one pass over the newest-wins window: what sampling, runs and failures need, per current row.
LIGHT = "_realad_report_rows"


def _light_rows(st: Store, sets: Sequence[str]) -> None:
    """Materialise :data:`LIGHT` for ``sets`` (later queries scan it, not the window over every shard)."""
    st.execute(f"CREATE OR REPLACE TEMP TABLE {LIGHT} AS SELECT key, annotation_set, run_id, created_at, error, "
           "strategy_error, command_error FROM annotations WHERE annotation_set IN (SELECT unnest($sets))",
           {"sets": list(sets)})


def _sampled(st: Store, relation: str, n: int, seed: int, *, where: str = "TRUE",
             params: dict[str, Any] | None = None) -> tuple[list[str], int]:
    """Up to ``n`` keys of ``relation`` satisfying ``where``, drawn by a seeded hash; and how many matched."""
    params = {**(params or {}), "salt": f":{int(seed)}"}
    table = st.sql(f"SELECT key, count(*) OVER () AS matching FROM {relation} WHERE ({where}) "
                   f"ORDER BY hash(key || $salt), key LIMIT {int(n)}", params)
    keys = table.column("key").to_pylist()
    return keys, (table.column("matching")[0].as_py() if keys else 0)


def _check_where(where: str) -> None:
    """One boolean expression, not empty and not several statements."""
    if not where.strip():
        raise ReportError("--where is empty; give a SQL condition such as \"speed = 'DECELERATE'\"")
    try:
        n = len(duckdb.extract_statements(f"SELECT 1 WHERE ({where})"))
    except duckdb.Error:
        n = 1  # a syntax error: the query itself will say where
    if n != 1:
        raise ReportError(f"--where {where!r} must be one SQL condition, not several statements")


def _fetch(st: Store, wanted: set[tuple[str, str]]) -> dict[tuple[str, str], dict[str, Any]]:
    """The current rows (FRAME_COLUMNS) of the (set, key) pairs ``wanted``, in one query for the whole page
    (each such query is a filtered scan of every shard's columns, so the report makes one)."""
    if not wanted:
        return {}
    table = st.sql(f"SELECT {', '.join(FRAME_COLUMNS)} FROM annotations WHERE annotation_set IN (SELECT unnest($s)) "
                   "AND key IN (SELECT unnest($k))",
                   {"s": sorted({sid for sid, _ in wanted}), "k": sorted({k for _, k in wanted})})
    rows = ((r["annotation_set"], r["key"], r) for r in table.to_pylist())
    return {(sid, k): r for sid, k, r in rows if (sid, k) in wanted}


def _gallery_keys(st: Store, set_id: str, n: int, seed: int, where: str | None) -> tuple[list[str], int]:
    """The keys the set's gallery shows, and how many frames satisfy ``where``."""
    if n == 0:
        return [], 0
    relation = "annotations" if where else LIGHT  # --where may name any column: the full view
    try:
        keys, matching = _sampled(st, relation, n, seed, where=f"annotation_set = $s AND ({where or 'TRUE'})",
                                  params={"s": set_id})
    except StoreError as exc:
        if where is None:
            raise
        first = str(exc).strip().splitlines()[0]
        raise ReportError(f"--where {where!r} cannot be run over the annotations view: {first}") from exc
    return keys, matching


def _failure_keys(st: Store, set_id: str, failures: list[dict[str, Any]], seed: int) -> list[dict[str, Any]]:
    """(kind, message, key) of up to EXAMPLES_PER_FAILURE example frames per failure of ``store_stats``."""
    if not failures:
        return []
    con = st.connection()
    top = pa.table({"kind": [f["kind"] for f in failures], "message": [f["message"] for f in failures]})
    con.register("_realad_report_failures", top)
    try:
        found = st.sql(
            f"WITH f AS MATERIALIZED (SELECT key, error, strategy_error, command_error FROM {LIGHT} "
            " WHERE annotation_set = $s AND (error IS NOT NULL OR strategy_error IS NOT NULL OR command_error IS NOT NULL)), "
            "u AS (SELECT 'error' AS kind, error AS message, key FROM f WHERE error IS NOT NULL "
            " UNION ALL SELECT 'strategy', strategy_error, key FROM f WHERE strategy_error IS NOT NULL "
            " UNION ALL SELECT 'command', command_error, key FROM f WHERE command_error IS NOT NULL) "
            "SELECT kind, message, key FROM (SELECT u.*, row_number() OVER (PARTITION BY u.kind, u.message "
            " ORDER BY hash(u.key || $salt), u.key) AS rn FROM u JOIN _realad_report_failures t "
            " ON u.kind = t.kind AND u.message = t.message) WHERE rn <= $n ORDER BY kind, message, rn",
            {"s": set_id, "salt": f":{int(seed)}", "n": EXAMPLES_PER_FAILURE}).to_pylist()
    finally:
        con.unregister("_realad_report_failures")
    return found


def _runs(st: Store, set_id: str, records: dict[str, RunRecord]) -> list[dict[str, Any]]:
    """The runs whose rows are current in ``set_id``, with what their run record says."""
    runs = st.sql("SELECT run_id, count(*) AS rows, min(created_at) AS first_row, max(created_at) AS last_row "
                  f"FROM {LIGHT} WHERE annotation_set = $s GROUP BY run_id ORDER BY first_row, run_id",
                  {"s": set_id}).to_pylist()
    for r in runs:
        for k in ("first_row", "last_row"):
            r[k] = r[k].isoformat(sep=" ", timespec="seconds") if r[k] is not None else None
        rec = records.get(r["run_id"])
        summary, backend, config = (rec.summary, rec.backend or {}, rec.config) if rec is not None else ({}, {}, {})
        r.update(status=rec.status if rec is not None else "no run record", elapsed_s=summary.get("elapsed_s"),
                 frames_per_s=summary.get("frames_per_s"), device=backend.get("device"), dtype=backend.get("dtype"),
                 part=config.get("part"), seed=config.get("seed"), source_root=config.get("root"))
    return runs


def _by_key(disagreements: pa.Table, keys: Sequence[str]) -> dict[str, dict[str, str]]:
    """key -> {category: the other side's option} for the disagreements of ``keys`` (filtered in Arrow)."""
    mine = disagreements.filter(pc.is_in(disagreements.column("key"), value_set=pa.array(list(keys), pa.string())))
    out: dict[str, dict[str, str]] = {}
    for r in mine.to_pylist():
        out.setdefault(r["key"], {})[r["category"]] = r["reference"]
    return out


def _comparison(report: Any, st: Store, set_id: str, against: str | None, n: int, seed: int) -> Comparison:
    """A :class:`Comparison` from the one-set EvalReport of annotate.evaluate, with ``n`` frames drawn."""
    s = report.sets[0]
    dis: pa.Table = s.disagreements
    con = st.connection()
    con.register("_realad_report_dis", dis)
    try:
        keys, n_keys = _sampled(st, "(SELECT DISTINCT key FROM _realad_report_dis)", n, seed)
    finally:
        con.unregister("_realad_report_dis")
    return Comparison(against, {c: r.to_dict() for c, r in s.categories.items()}, dict(s.not_compared),
                      s.with_reference, dis.num_rows, n_keys, keys=keys, theirs=_by_key(dis, keys))


# -- the whole report ---------------------------------------------------------------------------------


def collect_report(st: Store, *, sets: Sequence[str] | None = None, sample: int = DEFAULT_SAMPLE, seed: int = 0,
                   where: str | None = None, reference: pa.Table | None = None,
                   reference_info: dict[str, Any] | None = None, pairs: int = DEFAULT_PAIRS,
                   top: int = 10, review: int = 0) -> ReportData:
    """Gather what the page shows (aggregates over the whole store, samples for the frame lists);
    ``review``: cards in review mode (:mod:`annotate.review.sample`), none by default."""
    if sample < 0 or pairs < 0 or review < 0:
        raise ReportError(f"--sample, --review and the pair count must be >= 0, got {sample}, {review} and {pairs}")
    if where is not None:
        _check_where(where)
    stats = store_stats(st, top=top)
    by_id = {s["id"]: s for s in stats["annotation_sets"]}
    chosen = list(dict.fromkeys(st.resolve_set(s) for s in sets)) if sets else list(by_id)
    records = dict(run_records(st.root))
    _light_rows(st, chosen)
    notes: list[str] = [f"skipped (unreadable shard): {s}" for s in stats["skipped"]]
    evaluation, quality, blind = None, {}, []
    if chosen:  # agreement against the reference when one is given; the quality sections always
        only = chosen[0] if len(chosen) == 1 else None
        report = evaluate(st, reference, only, reference_info=reference_info,
                          sections=None if reference is not None else SECTIONS, required=(),
                          frames=False)  # the page says why a section is missing; it never refuses for one
        quality = {s.set_id: s.quality for s in report.sets if s.set_id in chosen}
        add_health(stats, {sid: q.health for sid, q in quality.items() if q is not None})  # as realad stats
        blind = [b for b in report.blind if b["set"] in chosen or b["blind_set"] in chosen]
        if reference is not None:
            evaluation = {s.set_id: s for s in report.sets if s.set_id in chosen}
    sections, found, gallery_keys = [], {}, {}
    for sid in chosen:
        info = by_id[sid]
        gallery_keys[sid], matching = _gallery_keys(st, sid, sample, seed, where)
        failures = [dict(f, examples=[]) for f in info["failures"]]  # the stats object stays as realad stats gives it
        found[sid] = _failure_keys(st, sid, failures, seed)
        section = SetSection(info, _runs(st, sid, records), failures, [], matching, quality=quality.get(sid))
        if evaluation is not None and sid in evaluation:
            one = EvalReport(str(st.root), {}, [evaluation[sid]])
            section.reference = _comparison(one, st, sid, None, pairs, seed)
            section.refdiff = _by_key(evaluation[sid].disagreements, gallery_keys[sid])
        sections.append(section)
    pair_list, pair_of = [], []
    if len(chosen) > 1:
        for i, a in enumerate(chosen):
            for b in chosen[i + 1:]:
                try:
                    pair_list.append(_comparison(compare_sets(st, a, b), st, a, b, pairs, seed))
                    pair_of.append(a)
                except EvalError as exc:
                    notes.append(f"sets {a} and {b} not compared: {exc}")
    # every row the page shows, fetched at once
    cards = {s_.stats["id"]: quality_examples(s_.quality) for s_ in sections}
    blind_keys = {(b["set"], b["blind_set"]): _blind_keys(st, b, pairs, seed) for b in blind}
    wanted = {(sid, k) for sid in chosen for k in gallery_keys[sid]}
    wanted |= {(sid, k) for sid, exs in cards.items() for _, _, k in exs}
    wanted |= {(sid, k) for (a, b), keys in blind_keys.items() for sid in (a, b) for k in keys}
    wanted |= {(sid, r["key"]) for sid in chosen for r in found[sid]}
    review_ref = _review_reference(st, reference) if review else None
    drawn = _review_sample(st, review, seed, chosen, review_ref) if review else None
    if drawn is not None:
        wanted |= {(c.annotation_set, c.key) for c in drawn.cards}
    comparisons = [(s.stats["id"], s.reference) for s in sections if s.reference is not None]
    comparisons += list(zip(pair_of, pair_list))
    for sid, c in comparisons:
        wanted |= {(sid, k) for k in c.keys} | ({(c.against, k) for k in c.keys} if c.against else set())
    rows = _fetch(st, wanted)
    for s_ in sections:
        sid = s_.stats["id"]
        s_.gallery = [rows[(sid, k)] for k in gallery_keys[sid] if (sid, k) in rows]
        by_reason = {(f["kind"], f["message"]): f for f in s_.failures}
        for r in found[sid]:
            if (sid, r["key"]) in rows:
                by_reason[(r["kind"], r["message"])]["examples"].append(rows[(sid, r["key"])])
    for sid, c in comparisons:
        c.frames = [(rows[(sid, k)], rows.get((c.against, k)) if c.against else None, c.theirs.get(k, {}))
                    for k in c.keys if (sid, k) in rows]
    if st.review_columns is not None:
        for s_ in sections:
            s_.reviewed = _stored_verdicts(st, s_.stats["id"], [r["key"] for r in s_.gallery])
    for s_ in sections:
        s_.quality_cards = [(what, why, rows[(s_.stats["id"], k)]) for what, why, k in cards[s_.stats["id"]]
                            if (s_.stats["id"], k) in rows]
    for b in blind:
        b["frames"] = [(rows[(b["set"], k)], rows[(b["blind_set"], k)]) for k in blind_keys[(b["set"], b["blind_set"])]
                       if (b["set"], k) in rows and (b["blind_set"], k) in rows]
    options = {"sets": chosen, "sample": sample, "seed": seed, "where": where, "pairs": pairs, "top": top,
               "review": review}
    page = _review_page(st, drawn, rows, review_ref, options) if drawn is not None else None
    return ReportData(stats, sections, pair_list, pair_of, options, reference_info, notes, page, blind)


#: Example cards per flagged kind in a set's "Text quality" section.
QUALITY_EXAMPLES = 3


def quality_examples(q: Any) -> list[tuple[str, str, str]]:
    """(kind, why, key) of the frames a set's "Text quality" section shows: the worst few of each
    health reason, contradiction category and hallucinated class."""
    if q is None:
        return []
    out: list[tuple[str, str, str]] = []
    if q.health is not None:
        for reason, exs in q.health.examples.items():
            for e in exs[:QUALITY_EXAMPLES]:
                extra = (f": {e['ngram']!r} x{e['repeats']}" if reason == "loop" and e.get("ngram") else
                         f": cosine {e['cosine']:.3f} with {e['neighbour_key']}" if reason == "near_duplicate" else
                         f": {e['words']} words" if "words" in e else "")
                out.append((reason.replace("_", " "), f"{reason.replace('_', ' ')}{extra}", e["key"]))
    if q.contradictions is not None:
        for cat, exs in q.contradictions.examples.items():
            for e in exs[:QUALITY_EXAMPLES]:
                out.append((f"contradiction ({cat})", f"{cat} {e['command']}, but the strategy {e['verdict']} "
                            f"{'/'.join(e['options'])} ({e['cues']})", e["key"]))
    if q.grounding is not None:
        seen: dict[str, int] = {}
        for h in q.grounding.hallucinations.to_pylist():
            if seen.get(h["mention"], 0) < QUALITY_EXAMPLES:
                seen[h["mention"]] = seen.get(h["mention"], 0) + 1
                out.append((f"hallucination ({h['mention']})", f"names {h['mention']}: no such box in view", h["key"]))
    return out


def _blind_keys(st: Store, b: dict[str, Any], n: int, seed: int) -> list[str]:
    """Frames of a blind pair to show side by side: drawn by seed among the keys both sets hold."""
    keys, _ = _sampled(st, f"(SELECT key FROM {LIGHT} WHERE annotation_set = $a INTERSECT "
                           f"SELECT key FROM {LIGHT} WHERE annotation_set = $b)", n, seed,
                       params={"a": b["set"], "b": b["blind_set"]})
    return keys


# -- review mode ----------------------------------------------------------------------------------------


def _review_reference(st: Store, reference: pa.Table | None) -> pa.Table | None:
    """The reference review cards show: the one given, else the one the store keeps, else none."""
    if reference is not None or not reference_path(st.root).is_file():
        return reference

    return stored_reference(st)[0]


def _review_sample(st: Store, n: int, seed: int, sets: list[str], reference: pa.Table | None) -> Any:
    return draw_sample(st, n, seed=seed, sets=sets, reference=reference)


def _review_page(st: Store, drawn: Any, rows: dict[tuple[str, str], dict[str, Any]], ref: pa.Table | None,
                 options: dict[str, Any]) -> ReviewPage:
    """The cards' rows and reference values, and the identities the download names."""
    keys = {c.key for c in drawn.cards}
    stated: dict[str, dict[str, str]] = {}
    if ref is not None:
        table = check_reference(ref)
        table = table.filter(pc.is_in(table.column("key"), value_set=pa.array(sorted(keys), pa.string())))
        stated = {r["key"]: {c: r[c] for c in CATEGORIES if r[c] is not None} for r in table.to_pylist()}
    ident = store_identity(st.root)
    cards = [[c.annotation_set, c.key] for c in drawn.cards]
    page_id = hashlib.sha256(json.dumps([ident["id"], options["seed"], options["review"], options["sets"], cards])
                             .encode()).hexdigest()[:16]
    return ReviewPage(drawn, [rows[(c.annotation_set, c.key)] for c in drawn.cards], stated,
                      {"id": page_id, "seed": options["seed"], "sample": options["review"]},
                      {**ident, "path": str(Path(st.root).resolve())},
                      {s["id"]: s.get("model_id") for s in st.annotation_sets()})


def _stored_verdicts(st: Store, set_id: str, keys: list[str]) -> dict[str, dict[str, str]]:
    """key -> {field: verdict} of the current verdicts the store keeps on these gallery keys."""
    if not keys:
        return {}
    cols = ", ".join(f"review_{f}" for f in FIELDS)
    found = st.sql(f"SELECT key, {cols} FROM annotations_reviewed WHERE annotation_set = $s AND reviewed "
                   "AND key IN (SELECT unnest($k))", {"s": set_id, "k": keys}).to_pylist()
    return {r["key"]: {f: r[f"review_{f}"] for f in FIELDS if r[f"review_{f}"] is not None} for r in found}
