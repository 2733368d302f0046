"""The comparison behind ``realad eval``: a store's annotation sets against a reference table (or
another set of the same store), read once per set through DuckDB and joined to the reference with
Arrow; the figures come from :mod:`annotate.evaluate.metrics`, the report objects from
:mod:`annotate.evaluate.results`."""
from __future__ import annotations

import os
from collections.abc import Sequence
from contextlib import closing
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from annotate.evaluate.metrics import Paired, figures, mcnemar_p
from annotate.evaluate.results import DISAGREEMENT_SCHEMA, CategoryReport, EvalReport, SetReport
from annotate.quality.bench2drive_boxes import bench2drive_boxes
from annotate.quality.blind import blind_comparison
from annotate.quality.grounding import Boxes, nuscenes_boxes
from annotate.quality.rows import QualityRows
from annotate.quality.sections import (
    NO_BOXES,
    SECTIONS,
    QualityError,
    SetQuality,
    blind_pairs,
    check_sections,
    set_quality,
)
from annotate.reference import DATASETS, load_reference, reference_info
from schemas import CATEGORIES, OPTIONS
from schemas.errors import RealadError
from store import Store, open_store
from store.references import reference_path


class EvalError(RealadError, ValueError):
    """The comparison cannot be made as asked (no shared keys, wrong dataset, bad reference, ...)."""


class NoReference(EvalError):
    """The store keeps no reference and none was given (``evaluate`` then gives the figures that need none)."""


# -- the comparison ---------------------------------------------------------------------------------
def _as_strings(col: pa.ChunkedArray | pa.Array) -> pa.Array:
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if pa.types.is_dictionary(arr.type):
        arr = arr.cast(pa.string())
    if not (pa.types.is_string(arr.type) or pa.types.is_large_string(arr.type) or pa.types.is_null(arr.type)):
        raise EvalError(f"column of type {arr.type}, expected strings")
    return arr.cast(pa.string())


def _check_categories(categories: Sequence[str] | None) -> tuple[str, ...]:
    if not categories:
        return CATEGORIES
    unknown = [c for c in categories if c not in CATEGORIES]
    if unknown:
        raise EvalError(f"unknown categor{'y' if len(unknown) == 1 else 'ies'} {', '.join(map(repr, unknown))}; "
                        f"categories: {', '.join(CATEGORIES)}")
    return tuple(c for c in CATEGORIES if c in categories)  # canonical order


def check_reference(reference: pa.Table, where: str = "reference") -> pa.Table:
    """The reference as (key, dataset, one string column per category), checked.

    Raises :class:`EvalError` naming the first offending key: no ``key`` column, a null or repeated
    key, an option that is not canonical (``schemas.OPTIONS``). A category column that is absent
    counts as all null (nothing to compare); extra columns (measured quantities) are left out.
    """
    if "key" not in reference.column_names:
        raise EvalError(f"{where}: no 'key' column (columns: {', '.join(reference.column_names) or 'none'})")
    keys = _as_strings(reference.column("key"))
    if keys.null_count:
        raise EvalError(f"{where}: {keys.null_count} row(s) without a key")
    if pc.count_distinct(keys).as_py() != len(keys):
        counts = pc.value_counts(keys)
        dup = next(v["values"] for v in counts.to_pylist() if v["counts"] > 1)
        raise EvalError(f"{where}: key {dup!r} appears more than once; a reference has one row per frame")
    cols: dict[str, pa.Array] = {"key": keys}
    n = len(keys)
    cols["dataset"] = (_as_strings(reference.column("dataset")) if "dataset" in reference.column_names
                       else pa.nulls(n, pa.string()))
    for cat in CATEGORIES:
        if cat not in reference.column_names:
            cols[cat] = pa.nulls(n, pa.string())
            continue
        try:
            values = _as_strings(reference.column(cat))
        except EvalError as exc:
            raise EvalError(f"{where}: {cat} {exc}") from None
        bad = pc.and_(pc.is_valid(values), pc.invert(pc.is_in(values, value_set=pa.array(OPTIONS[cat]))))
        if pc.any(bad).as_py():
            i = int(pc.index(bad, True).as_py())
            raise EvalError(f"{where}: key {keys[i].as_py()!r} has {cat} {values[i].as_py()!r}, not one of "
                            f"{', '.join(OPTIONS[cat])}")
        cols[cat] = values
    return pa.table(cols)


_REF_TABLE = "_realad_eval_reference"


def _set_table(st: Store, set_id: str) -> pa.Table:
    """key, source and each category (null where the command is invalid) of one set, one row per key."""
    cats = ", ".join(f"CASE WHEN command_valid THEN {c}::VARCHAR END AS {c}" for c in CATEGORIES)
    return st.sql(f"SELECT key, source::VARCHAR AS dataset, {cats} FROM annotations WHERE annotation_set = $s",
                  {"s": set_id})


class _Joined:
    """The evaluated sets' rows joined to the reference, materialised once in a DuckDB temp table.

    One pass over the ``annotations`` view (its newest-wins window is the costly part) serves the
    dataset check, every set's agreement and every quality section: the table is
    :class:`annotate.quality.rows.QualityRows` with the reference's columns (``in_ref``,
    ``ref_<category>``); each category is then a GROUP BY over (reference, annotation) and the
    disagreements one filtered scan. ``close()`` drops the table (``contextlib.closing``).
    """

    def __init__(self, st: Store, ids: Sequence[str], ref: pa.Table, categories: Sequence[str]) -> None:
        self.st, self.ref, self.categories = st, ref, tuple(categories)
        self._con = st.connection()
        self._con.register(_REF_TABLE, ref)
        self.rows: QualityRows | None = None
        try:
            refs = ", ".join(f"r.{c} AS ref_{c}" for c in CATEGORIES)
            self.rows = QualityRows(st, ids, extra=f"r.key IS NOT NULL AS in_ref, {refs}",
                                    joins=f"LEFT JOIN {_REF_TABLE} AS r ON a.key = r.key")
            self.table = self.rows.table
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        if self.rows is not None:
            self.rows.close()
        self._con.unregister(_REF_TABLE)

    def sources(self) -> set[str]:
        return set(self.st.sql(f"SELECT DISTINCT source FROM {self.table}").column("source").to_pylist())

    def example_key(self) -> str | None:
        return self.st.sql(f"SELECT min(key) AS k FROM {self.table}").column("k")[0].as_py()

    def paired(self, a: str, b: str) -> list[Paired]:
        """Per compared category, the two sets' correctness on the frames both answered and the reference states."""
        out = []
        for cat in self.categories:
            if self.ref.column(cat).null_count == self.ref.num_rows:
                continue
            t = self.st.sql(
                f"SELECT count(*) AS n, count(*) FILTER (WHERE x.{cat} = x.ref_{cat}) AS right_a, "
                f"count(*) FILTER (WHERE y.{cat} = y.ref_{cat}) AS right_b, "
                f"count(*) FILTER (WHERE x.{cat} = x.ref_{cat} AND y.{cat} <> y.ref_{cat}) AS only_a, "
                f"count(*) FILTER (WHERE x.{cat} <> x.ref_{cat} AND y.{cat} = y.ref_{cat}) AS only_b "
                f"FROM {self.table} AS x JOIN {self.table} AS y ON x.key = y.key "
                f"WHERE x.annotation_set = $a AND y.annotation_set = $b AND x.{cat} IS NOT NULL "
                f"AND y.{cat} IS NOT NULL AND x.ref_{cat} IS NOT NULL", {"a": a, "b": b}).to_pylist()[0]
            n = int(t["n"])
            out.append(Paired(cat, a, b, n, t["right_a"] / n if n else None, t["right_b"] / n if n else None,
                              int(t["only_a"]), int(t["only_b"]), mcnemar_p(int(t["only_a"]), int(t["only_b"]))))
        return out

    def report(self, set_id: str, info: dict[str, Any], ref_name: str) -> SetReport:
        """One set's figures against the reference."""
        st, p = self.st, {"s": set_id}
        rows = f"{self.table} WHERE annotation_set = $s"
        totals = st.sql(f"SELECT count(*) AS frames, count(*) FILTER (WHERE in_ref) AS with_ref FROM {rows}", p)
        frames, with_ref = (int(totals.column(c)[0].as_py()) for c in ("frames", "with_ref"))
        reports: dict[str, CategoryReport] = {}
        not_compared: dict[str, str] = {}
        for cat in self.categories:
            if self.ref.column(cat).null_count == self.ref.num_rows:
                not_compared[cat] = f"{ref_name} has no {cat}"
                continue
            labels = OPTIONS[cat]
            counts = st.sql(f"SELECT ref_{cat} AS r, {cat} AS a, count(*) AS n FROM {rows} GROUP BY ALL", p).to_pylist()
            confusion = np.zeros((len(labels), len(labels)), dtype=np.int64)
            no_ref = invalid = 0
            for c in counts:
                if c["r"] is None:
                    no_ref += c["n"]
                elif c["a"] is None:
                    invalid += c["n"]
                else:
                    confusion[labels.index(c["r"]), labels.index(c["a"])] += c["n"]
            reports[cat] = CategoryReport(cat, frames, no_ref, invalid, figures(confusion, labels))
        compared = [c for c in self.categories if c in reports]
        if compared:
            scans = " UNION ALL ".join(
                f"SELECT key, '{cat}' AS category, {cat} AS annotation, ref_{cat} AS reference, {i} AS _order "
                f"FROM {rows} AND {cat} <> ref_{cat}" for i, cat in enumerate(compared))
            dis = st.sql(f"SELECT key, category, annotation, reference FROM ({scans}) ORDER BY key, _order", p)
            disagreements = dis.cast(DISAGREEMENT_SCHEMA)
        else:
            disagreements = DISAGREEMENT_SCHEMA.empty_table()
        return SetReport(set_id, info, frames, with_ref, reports, not_compared, disagreements)


def _recorded(reference: pa.Table) -> dict[str, Any]:
    """What a reference table records about itself (``evaluate``'s own ``reference_info`` hides the function)."""
    return reference_info(reference)


def _open(store: str | os.PathLike | Store) -> tuple[Store, bool]:
    return (store, False) if isinstance(store, Store) else (open_store(store), True)


def _sets_to_evaluate(st: Store, set_id: str | None) -> list[str]:
    ids = [s["id"] for s in st.annotation_sets()]
    if not ids:
        raise EvalError(f"store {st.root} holds no annotations")
    if set_id is None:
        return ids
    return [st.resolve_set(set_id)]  # AnnotationSetError lists the known sets


def _check_dataset(sources: set[str], datasets: Sequence[str]) -> None:
    """Refuse a reference for nuScenes on a store of Bench2Drive rows (or the other way round)."""
    known = sources & set(DATASETS)  # folder / manifest rows carry no dataset: the keys decide
    if datasets and known and not known & set(datasets):
        raise EvalError(f"the reference is for {', '.join(datasets)} but the store's rows come from "
                        f"{', '.join(sorted(known))} (their source column); give the reference of the "
                        "dataset that was annotated")


def stored_reference(st: Store) -> tuple[pa.Table, dict[str, Any]]:
    """The reference a store keeps (``realad store add-reference``) and what describes it in a report."""
    path = reference_path(st.root)
    if not path.is_file():
        raise NoReference(f"store {st.root} keeps no reference: give --reference FILE or --reference-root ROOT "
                        "--source nuscenes|bench2drive, or keep one in the store with `realad store add-reference "
                        "STORE FILE`")
    table = load_reference(path)
    info = reference_info(table)
    return table, {"stored": str(path), **{k: info[k] for k in ("root", "source_options", "rules") if k in info}}


def _grounding_boxes(root: str | os.PathLike | None, datasets: Sequence[str], recorded: str | None,
                     version: str | None, explicit: bool, st: Store | None = None) -> tuple[Boxes | None, str | None]:
    """The 3D boxes under ``root`` (the dataset the reference was computed from, or the one given), or
    None and why not: a one-line reason ``realad eval`` prints as the section's "not computed" line,
    or raises as a :class:`QualityError` when the user asked for grounding by name (``explicit``).

    nuScenes (the reference's dataset, or no reference): the version is the one the reference
    recorded (``recorded``) or the one given (``version``); never a default: a v1.0-trainval dataset
    read as v1.0-mini would ground nothing. Bench2Drive (a reference of that dataset): the anno files
    of the store's Bench2Drive frames (``st``), one gzip JSON each.
    """
    why = None
    b2d = list(datasets) == ["bench2drive"]
    if version and recorded and version != recorded:
        raise QualityError(f"--version {version} but the reference was computed from {recorded}; give the "
                           "reference's version or recompute the reference")
    if datasets and not b2d and list(datasets) != ["nuscenes"]:
        why = f"grounding reads the 3D boxes of nuScenes or Bench2Drive; the reference is for {', '.join(datasets)}"
    elif root is None:
        why = NO_BOXES
    elif not os.path.isdir(root):
        why = (f"the dataset root {root} is not a folder on this machine: give --reference-root ROOT --source "
               "nuscenes (or bench2drive)")
    elif b2d and st is not None:
        try:
            keys = st.sql("SELECT DISTINCT key FROM annotations WHERE source = 'bench2drive'").column("key")
            return bench2drive_boxes(root, keys.to_pylist()), None
        except RealadError as exc:  # no clip under the root, ...
            why = f"the dataset's 3D boxes cannot be read: {exc}"
    elif not (version or recorded):
        why = (f"the reference does not record which nuScenes version it read under {root}: give --version "
               "(e.g. v1.0-trainval)")
    else:
        try:
            return nuscenes_boxes(root, version or recorded), None
        except RealadError as exc:  # a layout without sample_annotation.json, ...
            why = f"the dataset's 3D boxes cannot be read: {exc}"
    if explicit:
        raise QualityError(f"grounding cannot be computed: {why}")
    return None, why


def _quality(rows: QualityRows, ids: Sequence[str], infos: dict[str, dict[str, Any]], secs: Sequence[str], *,
             reference: bool, boxes: Boxes | None, no_boxes: str | None, categories: Sequence[str],
             embeddings: bool, frames: bool) -> tuple[dict[str, SetQuality], list[dict[str, Any]]]:
    """Each set's asked quality sections and the blind pairs, from one rows table."""
    quality = {sid: set_quality(rows, sid, infos.get(sid, {}), secs, reference=reference, boxes=boxes,
                                no_boxes=no_boxes, categories=categories, embeddings=embeddings, frames=frames)
               for sid in ids} if secs else {}
    blind = [blind_comparison(rows, a, b, reference=reference) for a, b in blind_pairs(infos, ids)]
    return quality, blind


def evaluate(store: str | os.PathLike | Store, reference: pa.Table | None, set_id: str | None = None, *,
             categories: Sequence[str] | None = None, reference_info: dict[str, Any] | None = None,
             sections: Sequence[str] | None = None, boxes: Boxes | None = None,
             dataset_root: str | os.PathLike | None = None, version: str | None = None,
             required: Sequence[str] | None = None, embeddings: bool = True, frames: bool = True) -> EvalReport:
    """Each annotation set of ``store`` (or only ``set_id``, a unique prefix works) against ``reference``,
    and the quality sections of :mod:`annotate.quality`, from one pass over the store.

    ``reference`` has ``key``, optionally ``dataset``, and ``direction``/``lane``/``speed``/
    ``emergency`` (canonical option names or null), as :func:`annotate.reference.compute_reference`
    and :func:`annotate.reference.load_reference` give it; a category the reference never states
    (nuScenes lane) is left out and said so in ``not_compared``. ``None``: the reference the store
    keeps (:func:`stored_reference`); a store that keeps none gets the sections that need no
    reference (:data:`annotate.quality.NO_REFERENCE_SECTIONS`, and flicker where frames have a time).
    ``reference_info`` describes it in the report (path or root, ...). ``store`` is a folder or an
    open :class:`store.Store`.

    ``sections`` (``agreement``, ``health``, ``contradictions``, ``flicker``, ``grounding``; default all)
    picks what is computed; grounding needs ``boxes`` (:func:`annotate.quality.grounding.nuscenes_boxes`),
    read from ``dataset_root`` or else the reference's dataset root when it is a nuScenes folder on this
    machine, with the nuScenes ``version`` the reference records (or ``version``; never a default).
    When the boxes cannot be had, grounding is skipped with the reason in the set's ``skipped``, or
    refused (:class:`annotate.quality.QualityError`) when it is ``required``: a section that must be
    computed, for at least one set, or the call is refused saying why (default: the ``sections``
    named; ``realad eval --section flicker`` on frames without a time is an error, not a silence).
    ``categories`` narrows the agreement, contradictions and flicker alike.
    ``embeddings=False`` skips the near-duplicate search; ``frames=False`` keeps the quality sections to
    counts and examples (every flagged frame is listed only with ``frames``: ``--json``, ``--list``).

    Raises :class:`EvalError` when no key of the evaluated sets is in the reference, when the
    reference is for another dataset than the store's rows (their ``source``), for a bad reference,
    an unknown category or section; :class:`store.AnnotationSetError` (listing the sets) for an unknown set.
    """
    cats = _check_categories(categories)
    secs = check_sections(sections)
    quality_secs = [x for x in secs if x in SECTIONS]
    required = tuple(secs if sections is not None else ()) if required is None else tuple(required)
    explicit = "grounding" in required
    st, owned = _open(store)
    try:
        ids = _sets_to_evaluate(st, set_id)
        infos = {s["id"]: s for s in st.annotation_sets()}
        if reference is None:
            try:
                reference, stored = stored_reference(st)
            except NoReference:
                if "agreement" in secs and sections:
                    raise
                boxes, why = (boxes, None) if boxes is not None or "grounding" not in quality_secs else \
                    _grounding_boxes(dataset_root, [], None, version, explicit)
                report = _without_reference(st, ids, infos, quality_secs, cats, boxes, why, embeddings, frames)
                _check_required({r.set_id: r.quality for r in report.sets if r.quality is not None}, required)
                return report
            reference_info = {**stored, **(reference_info or {})}
        ref = check_reference(reference)
        datasets = sorted(set(pc.unique(ref.column("dataset").drop_null()).to_pylist()))
        info = {"kind": "reference", **(reference_info or {}), "dataset": ", ".join(datasets) or None,
                "keys": ref.num_rows}
        why = None
        if "grounding" in quality_secs and boxes is None:
            recorded = ((reference_info or {}).get("source_options")  # what describes it, else what it records
                        or _recorded(reference).get("source_options") or {}).get("version")
            boxes, why = _grounding_boxes(dataset_root or (reference_info or {}).get("root"), datasets,
                                          recorded, version, explicit, st)
        with closing(_Joined(st, ids, ref, cats)) as joined:
            _check_dataset(joined.sources(), datasets)
            reports = [joined.report(sid, infos.get(sid, {}), "the reference") for sid in ids]
            if not any(r.with_reference for r in reports):
                raise EvalError(f"no key of store {st.root} is in the reference ({sum(r.frames for r in reports)} "
                                f"store rows, {ref.num_rows} reference keys; e.g. store {joined.example_key()!r}, "
                                f"reference {ref.column('key')[0].as_py() if ref.num_rows else None!r}): was the "
                                "reference made from the dataset (version, split) that was annotated?")
            if "agreement" not in secs:
                reports = [SetReport(r.set_id, r.info, r.frames, r.with_reference, {}, {}) for r in reports]
            paired = [p for i, a in enumerate(ids) for b in ids[i + 1:] for p in joined.paired(a, b)] \
                if "agreement" in secs else []
            quality, blind = _quality(joined.rows, ids, infos, quality_secs, reference=True, boxes=boxes,
                                      no_boxes=why, categories=cats, embeddings=embeddings, frames=frames)
        _check_required(quality, required)
        for r in reports:
            r.quality = quality.get(r.set_id)
        return EvalReport(str(st.root), info, reports, paired, blind)
    finally:
        if owned:
            st.close()


def _check_required(quality: dict[str, SetQuality], required: Sequence[str]) -> None:
    """Refuse, in one line, a required section that no set could compute (each set said why in ``skipped``)."""
    for name in required:
        whys = [q.skipped[name] for q in quality.values() if name in q.skipped]
        if quality and len(whys) == len(quality):
            raise QualityError(f"{name} cannot be computed: {whys[0]}")


def _without_reference(st: Store, ids: Sequence[str], infos: dict[str, dict[str, Any]], secs: Sequence[str],
                       categories: Sequence[str], boxes: Boxes | None, no_boxes: str | None, embeddings: bool,
                       frames: bool) -> EvalReport:
    """The report of a store with no reference: the quality sections that need none (flicker without the
    reference's rates; grounding where the boxes were given, else skipped saying why)."""
    with closing(QualityRows(st, ids)) as rows:
        counts = dict(zip(*st.sql(f"SELECT annotation_set, count(*) AS n FROM {rows.table} GROUP BY 1")
                          .to_pydict().values()))
        quality, blind = _quality(rows, ids, infos, secs, reference=False, boxes=boxes, no_boxes=no_boxes,
                                  categories=categories, embeddings=embeddings, frames=frames)
    reports = [SetReport(sid, infos.get(sid, {}), int(counts.get(sid, 0)), 0, {}, {}, quality=quality.get(sid))
               for sid in ids]
    return EvalReport(str(st.root), {"kind": "none"}, reports, [], blind)


def quality(store: str | os.PathLike | Store, set_id: str | None = None, *, sections: Sequence[str] | None = None,
            reference: pa.Table | None = None, dataset_root: str | os.PathLike | None = None, source: str | None = None,
            version: str | None = None, embeddings: bool = True) -> EvalReport:
    """The quality figures of every set of ``store`` (or ``set_id``), for notebooks: :func:`evaluate` with
    the quality sections only (``sections`` picks among :data:`annotate.quality.SECTIONS`); each set's
    ``quality`` and the report's ``blind`` pairs hold them.

    ``reference`` (None: the store's own, if it keeps one) adds the reference's flicker beside the
    set's and the blind baseline's agreements; ``dataset_root`` with ``source="nuscenes"`` adds
    grounding against its boxes (:func:`annotate.quality.grounding.nuscenes_boxes`), read with the
    nuScenes ``version`` the reference records, or ``version`` (needed without such a reference);
    with ``source="bench2drive"``, against the anno files' boxes of the store's frames
    (:func:`annotate.quality.bench2drive_boxes.bench2drive_boxes`).
    """
    secs = [x for x in check_sections(sections) if x in SECTIONS]
    if "grounding" in secs and dataset_root is not None and source not in ("nuscenes", "bench2drive"):
        raise QualityError(f"grounding reads the boxes of nuScenes or Bench2Drive; source {source!r} has none")
    info = None if reference is None else \
        {k: v for k, v in reference_info(reference).items() if k in ("root", "source_options", "rules")}
    st, owned = _open(store)
    try:
        boxes = None
        if source == "bench2drive" and dataset_root is not None and "grounding" in secs:
            boxes, _ = _grounding_boxes(dataset_root, ["bench2drive"], None, None, True, st)
        return evaluate(st, reference, set_id, sections=secs, dataset_root=dataset_root, version=version,
                        reference_info=info, required=secs if sections else (), boxes=boxes,
                        embeddings=embeddings)
    finally:
        if owned:
            st.close()


def compare_sets(store: str | os.PathLike | Store, set_id: str, against_set: str, *,
                 categories: Sequence[str] | None = None, reference: pa.Table | None = None) -> EvalReport:
    """The figures of ``set_id`` against ``against_set`` of the same store (which plays the reference:
    rows of the confusion matrices). Only frames both sets annotated validly are compared; coverage is
    out of ``set_id``'s frames.

    When one of the two is a blank-image set (``image_policy`` blank, the blind baseline), the report's
    ``blind`` says per category how much of the agreement the image earns, against ``reference``
    (None: the store's own, if it keeps one; with neither, how often the blank image changes the answer).
    """
    cats = _check_categories(categories)
    st, owned = _open(store)
    try:
        a, b = st.resolve_set(set_id), st.resolve_set(against_set)
        if a is None:
            raise EvalError(f"store {st.root} holds no annotations")
        if a == b:
            raise EvalError(f"--set and --against-set both name annotation set {a}; give two different sets")
        ref = check_reference(_set_table(st, b), where=f"annotation set {b}")
        infos = {s["id"]: s for s in st.annotation_sets()}
        with closing(_Joined(st, [a], ref, cats)) as joined:
            report = joined.report(a, infos[a], f"annotation set {b}")
        if not report.with_reference:
            raise EvalError(f"annotation sets {a} and {b} share no key ({report.frames} and {ref.num_rows} frames)")
        ref_info = {"kind": "annotation_set", "annotation_set": b, "model_id": infos[b].get("model_id"),
                    "command_mode": infos[b].get("command_mode"), "keys": ref.num_rows}
        blind = []
        policies = {x: infos[x].get("image_policy", "frame") for x in (a, b)}
        if sorted(policies.values()) == ["blank", "frame"]:
            seeing, blank = (a, b) if policies[b] == "blank" else (b, a)
            if reference is None:
                try:
                    reference = stored_reference(st)[0]
                except NoReference:
                    reference = None
            blind = [_blind(st, seeing, blank, None if reference is None else check_reference(reference))]
        return EvalReport(str(st.root), ref_info, [report], blind=blind)
    finally:
        if owned:
            st.close()


def _blind(st: Store, seeing: str, blank: str, ref: pa.Table | None) -> dict[str, Any]:
    """The blind comparison of two sets, against ``ref`` when given (one more pass over their rows)."""
    if ref is None:
        with closing(QualityRows(st, [seeing, blank])) as rows:
            return blind_comparison(rows, seeing, blank, reference=False)
    with closing(_Joined(st, [seeing, blank], ref, CATEGORIES)) as joined:
        return blind_comparison(joined.rows, seeing, blank, reference=True)
