"""How good are the annotations? Compare a store's commands with a reference, per category.

The reference is what the recorded ego motion implies (:mod:`annotate.reference`: one row per
frame key, canonical option names or null) or another annotation set of the same store (model vs
model, free vs constrained). For each annotation set and category the figures are:

- ``frames``: the set's frames in the store (one row per key, newest wins);
- ``compared``: frames with a valid annotation *and* a reference value in this category;
- ``coverage``: ``compared / frames``;
- ``agreement``: the fraction of compared frames whose option equals the reference's;
- ``macro_f1``: the mean per-option F1 over the options that occur in the reference or the
  annotation of the compared frames (scikit-learn's ``f1_score(average="macro")``; an option that
  is predicted but never in the reference, or the other way round, scores 0);
- ``kappa``: Cohen's kappa (agreement corrected for chance); ``None`` where it is undefined
  (reference and annotation both use one and the same option only);
- ``majority_option`` / ``majority_baseline``: the reference's most common option and the
  agreement that always answering it would reach (what a VLM must beat to be worth its cost);
- ``confusion``: counts, rows the reference, columns the annotation, both in the canonical
  option order of :data:`schemas.OPTIONS`;
- ``agreement_ci95``: the 95% Wilson score interval of the agreement, so that two sets scored on a
  few hundred frames are not told apart by noise.

Plus per option precision, recall, F1 and support, and the disagreements (key, category,
annotation, reference) for a closer look (``realad show STORE KEY``).

Everything is computed with numpy from the confusion matrix; ``tests/test_evaluate.py`` checks
the figures against scikit-learn. Store rows are read once per set through DuckDB
(:meth:`store.Store.sql` over the ``annotations`` view) and joined to the reference with Arrow,
so a few million frames cost seconds.
"""
from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from contextlib import closing
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from annotate.reference import DATASETS, load_reference, reference_info
from schemas import CATEGORIES, OPTIONS
from schemas.errors import RealadError
from store import Store, open_store
from store.references import reference_path


class EvalError(RealadError, ValueError):
    """The comparison cannot be made as asked (no shared keys, wrong dataset, bad reference, ...)."""


# -- metrics ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Figures:
    """The figures of one confusion matrix (rows reference, columns annotation)."""

    labels: tuple[str, ...]
    confusion: np.ndarray  # (k, k) int64
    compared: int
    agreement: float | None
    macro_f1: float | None
    kappa: float | None
    majority_option: str | None
    majority_baseline: float | None
    per_option: dict[str, dict[str, float | int]]
    agreement_ci95: tuple[float, float] | None = None


#: The normal quantile of a two-sided 95% interval.
_Z95 = 1.959963984540054


def wilson_interval(hits: int, n: int, z: float = _Z95) -> tuple[float, float] | None:
    """The Wilson score interval of the proportion ``hits / n`` (None for n = 0)."""
    if n <= 0:
        return None
    p, z2 = hits / n, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * np.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    low = 0.0 if hits == 0 else max(0.0, centre - half)  # exact ends: rounding must not leave p outside
    high = 1.0 if hits == n else min(1.0, centre + half)
    return float(low), float(high)


def mcnemar_p(only_a: int, only_b: int) -> float:
    """Two-sided p-value of McNemar's test on the discordant pairs: frames only A got right, frames only
    B got right. Exact (binomial, p = 1/2) up to 10,000 discordant frames, the continuity-corrected
    chi-square beyond (where the two agree to 3 digits)."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    if n <= 10_000:
        logs = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) - n * math.log(2) for i in range(k + 1)]
        top = max(logs)
        return min(1.0, 2 * math.exp(top) * sum(math.exp(v - top) for v in logs))
    chi2 = (abs(only_a - only_b) - 1) ** 2 / n
    return math.erfc(math.sqrt(chi2 / 2))


@dataclass(frozen=True)
class Paired:
    """Two sets against the same reference on the same frames (both valid, reference stated)."""

    category: str
    set_a: str
    set_b: str
    frames: int
    agreement_a: float | None
    agreement_b: float | None
    only_a: int  # frames A gets right and B wrong
    only_b: int  # frames B gets right and A wrong
    p_value: float  # McNemar, two-sided: how likely a difference this large is between equally good sets

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def figures(confusion: np.ndarray, labels: Sequence[str]) -> Figures:
    """Agreement, macro-F1, Cohen's kappa, majority baseline and per-option figures of a confusion matrix.

    ``confusion[i, j]`` counts frames whose reference is ``labels[i]`` and annotation ``labels[j]``.
    With no frames every ratio is ``None``.
    """
    c = np.asarray(confusion, dtype=np.int64)
    if c.shape != (len(labels), len(labels)):
        raise ValueError(f"confusion matrix of shape {c.shape} for {len(labels)} labels")
    n = int(c.sum())
    ref_counts, ann_counts, hits = c.sum(axis=1), c.sum(axis=0), np.diag(c)
    with np.errstate(divide="ignore", invalid="ignore"):
        precision = np.where(ann_counts > 0, hits / np.maximum(ann_counts, 1), 0.0)
        recall = np.where(ref_counts > 0, hits / np.maximum(ref_counts, 1), 0.0)
        denom = ref_counts + ann_counts  # 2tp + fp + fn
        f1 = np.where(denom > 0, 2 * hits / np.maximum(denom, 1), 0.0)
    per_option = {lab: {"precision": float(precision[i]), "recall": float(recall[i]), "f1": float(f1[i]),
                        "support": int(ref_counts[i]), "predicted": int(ann_counts[i])}
                  for i, lab in enumerate(labels)}
    if n == 0:
        return Figures(tuple(labels), c, 0, None, None, None, None, None, per_option)
    agreement = float(hits.sum() / n)
    present = denom > 0
    macro_f1 = float(f1[present].mean())
    chance = float((ref_counts * ann_counts).sum() / (n * n))
    kappa = None if chance >= 1.0 else float((agreement - chance) / (1.0 - chance))
    top = int(np.argmax(ref_counts))  # ties: the earlier option in canonical order
    return Figures(tuple(labels), c, n, agreement, macro_f1, kappa, labels[top], float(ref_counts[top] / n),
                   per_option, wilson_interval(int(hits.sum()), n))


def confusion_matrix(reference: Sequence[int] | np.ndarray, annotation: Sequence[int] | np.ndarray, k: int) -> np.ndarray:
    """(k, k) counts of (reference index, annotation index) pairs."""
    r = np.asarray(reference, dtype=np.int64)
    a = np.asarray(annotation, dtype=np.int64)
    return np.bincount(r * k + a, minlength=k * k).reshape(k, k)


# -- reports ----------------------------------------------------------------------------------------
@dataclass
class CategoryReport:
    """One category of one annotation set against the reference."""

    category: str
    frames: int  # the set's frames in the store
    no_reference: int  # frames without a reference value in this category
    invalid_annotation: int  # frames with a reference value but no valid annotation
    figures: Figures

    @property
    def compared(self) -> int:
        return self.figures.compared

    @property
    def coverage(self) -> float | None:
        return self.compared / self.frames if self.frames else None

    def to_dict(self) -> dict[str, Any]:
        f = self.figures
        return {"frames": self.frames, "compared": f.compared, "coverage": self.coverage,
                "no_reference": self.no_reference, "invalid_annotation": self.invalid_annotation,
                "agreement": f.agreement, "agreement_ci95": None if f.agreement_ci95 is None else list(f.agreement_ci95),
                "macro_f1": f.macro_f1, "kappa": f.kappa,
                "majority_option": f.majority_option, "majority_baseline": f.majority_baseline,
                "labels": list(f.labels), "confusion": f.confusion.tolist(), "per_option": f.per_option}


_DISAGREEMENT_SCHEMA = pa.schema([("key", pa.string()), ("category", pa.string()),
                                  ("annotation", pa.string()), ("reference", pa.string())])


@dataclass
class SetReport:
    """One annotation set: its identity, frame counts, figures per category and disagreements."""

    set_id: str
    info: dict[str, Any]  # model_id, command_mode, prompts, ... (from the store's manifest)
    frames: int
    with_reference: int  # frames whose key the reference has (any category)
    categories: dict[str, CategoryReport]
    not_compared: dict[str, str]  # category -> why it has no figures
    disagreements: pa.Table = field(default_factory=_DISAGREEMENT_SCHEMA.empty_table)

    def to_dict(self, disagreements: bool = False) -> dict[str, Any]:
        out = {"annotation_set": self.set_id,
               **{k: self.info.get(k) for k in ("model_id", "backend", "command_mode", "strategy_prompt_id",
                                                "command_prompt_id", "encoder_id")},
               "frames": self.frames, "with_reference": self.with_reference,
               "categories": {c: r.to_dict() for c, r in self.categories.items()},
               "not_compared": dict(self.not_compared), "disagreement_count": self.disagreements.num_rows}
        if disagreements:
            out["disagreements"] = self.disagreements.to_pylist()
        return out


@dataclass
class EvalReport:
    """What :func:`evaluate` and :func:`compare_sets` return: one :class:`SetReport` per set."""

    store: str
    reference: dict[str, Any]  # what the annotations were compared with
    sets: list[SetReport]
    #: with two or more sets against a reference: each pair, per category, on their shared frames
    paired: list[Paired] = field(default_factory=list)

    def set(self, set_id: str) -> SetReport:
        """The report of one set (a unique prefix of its id works)."""
        found = [s for s in self.sets if s.set_id.startswith(set_id)]
        if len(found) != 1:
            raise KeyError(f"{set_id!r} names {len(found)} of the sets {[s.set_id for s in self.sets]}")
        return found[0]

    def all_disagreements(self) -> pa.Table:
        """Every set's disagreements, with an ``annotation_set`` column first."""
        parts = [s.disagreements.add_column(0, "annotation_set", pa.array([s.set_id] * s.disagreements.num_rows, pa.string()))
                 for s in self.sets]
        if not parts:
            return _DISAGREEMENT_SCHEMA.insert(0, pa.field("annotation_set", pa.string())).empty_table()
        return pa.concat_tables(parts)

    def to_dict(self, disagreements: bool = False) -> dict[str, Any]:
        """Plain data (what ``realad eval --json`` prints); ``disagreements=True`` lists them per set."""
        return {"store": self.store, "reference": dict(self.reference),
                "sets": [s.to_dict(disagreements) for s in self.sets], "paired": [p.to_dict() for p in self.paired]}

    def to_text(self, confusion: bool = True) -> str:
        """A readable report: a table of figures per set, then its confusion matrices."""
        return "\n".join(_text(self, confusion))


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def _interval(ci: tuple[float, float] | None) -> str:
    return "n/a" if ci is None else f"{100 * ci[0]:.1f}-{100 * ci[1]:.1f}%"


def _num(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def _describe_reference(ref: dict[str, Any]) -> str:
    if ref.get("kind") == "annotation_set":
        return (f"annotation set {ref['annotation_set']} (model {ref.get('model_id')}, {ref.get('command_mode')} mode; "
                "it gives the rows of the confusion matrices)")
    what = f"{ref.get('dataset')} reference" if ref.get("dataset") else "reference"
    where = ref.get("path") or ref.get("stored") or ref.get("root")
    return f"{what}{' from ' + str(where) if where else ''} ({ref.get('keys', 0)} keys)"


def _text(report: EvalReport, confusion: bool) -> Iterable[str]:
    yield f"store {report.store}: compared with {_describe_reference(report.reference)}"
    against = report.reference.get("kind") == "annotation_set"
    head = ("category", "compared", "no ref", "invalid", "coverage", "agreement", "95% CI", "macro-F1", "kappa",
            "majority baseline")
    for s in report.sets:
        info = s.info
        yield ""
        yield (f"annotation set {s.set_id}: model {info.get('model_id')}, {info.get('command_mode')} mode, "
               f"prompts {info.get('strategy_prompt_id')} / {info.get('command_prompt_id')}")
        other = f"annotation set {report.reference['annotation_set']}" if against else "the reference"
        yield f"  {s.frames} frames in the store, {s.with_reference} of them in {other}"
        rows = [head]
        for cat, r in s.categories.items():
            f = r.figures
            base = "n/a" if f.majority_baseline is None else f"{_pct(f.majority_baseline)} {f.majority_option}"
            rows.append((cat, str(f.compared), str(r.no_reference), str(r.invalid_annotation), _pct(r.coverage),
                         _pct(f.agreement), _interval(f.agreement_ci95), _num(f.macro_f1), _num(f.kappa), base))
        widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
        for i, r in enumerate(rows):
            cells = [r[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(r[1:-1], widths[1:-1])] + [r[-1]]
            yield "  " + "  ".join(cells).rstrip()
            if i == 0:
                yield "  " + "  ".join("-" * w for w in widths)
        yield ("  (no ref: frames without a reference value; invalid: frames with one but no valid annotation; "
               "coverage: compared / frames)")
        for cat, why in s.not_compared.items():
            yield f"  {cat}: not compared ({why})"
        if confusion:
            for cat, r in s.categories.items():
                if r.compared:
                    yield from _confusion_text(cat, r.figures, against)
        yield (f"  {s.disagreements.num_rows} disagreement(s)"
               + (" (--disagreements FILE lists them; `realad show STORE KEY` shows a frame)" if s.disagreements.num_rows else ""))
    if report.paired:
        yield ""
        yield "set against set, on the frames both answered validly and the reference states (McNemar's test):"
        for p in report.paired:
            yield (f"  {p.category:<9} {p.set_a} {_pct(p.agreement_a)} vs {p.set_b} {_pct(p.agreement_b)} on {p.frames} "
                   f"frames: {p.only_a} right only in the first, {p.only_b} only in the second, p = {p.p_value:.3g}")


def _confusion_text(cat: str, f: Figures, against_set: bool) -> Iterable[str]:
    rows_are = "the other set" if against_set else "reference"
    yield ""
    yield f"  {cat}: rows {rows_are}, columns annotation"
    labels = list(f.labels)
    w0 = max(len(x) for x in labels)
    widths = [max(len(x), len(str(int(f.confusion[:, j].max())))) for j, x in enumerate(labels)]
    yield "    " + " " * w0 + "  " + "  ".join(x.rjust(w) for x, w in zip(labels, widths))
    for i, lab in enumerate(labels):
        yield "    " + lab.ljust(w0) + "  " + "  ".join(str(int(v)).rjust(w) for v, w in zip(f.confusion[i], widths))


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
_ROWS_TABLE = "_realad_eval_rows"


def _set_table(st: Store, set_id: str) -> pa.Table:
    """key, source and each category (null where the command is invalid) of one set, one row per key."""
    cats = ", ".join(f"CASE WHEN command_valid THEN {c}::VARCHAR END AS {c}" for c in CATEGORIES)
    return st.sql(f"SELECT key, source::VARCHAR AS dataset, {cats} FROM annotations WHERE annotation_set = $s",
                  {"s": set_id})


class _Joined:
    """The evaluated sets' rows joined to the reference, materialised once in a DuckDB temp table.

    One pass over the ``annotations`` view (its newest-wins window is the costly part) serves the
    dataset check and every set: each category is then a GROUP BY over (reference, annotation) and
    the disagreements one filtered scan. ``close()`` drops the table (``contextlib.closing``).
    """

    def __init__(self, st: Store, ids: Sequence[str], ref: pa.Table, categories: Sequence[str]) -> None:
        self.st, self.ref, self.categories = st, ref, tuple(categories)
        self._con = st.connection()
        self._con.register(_REF_TABLE, ref)
        try:
            ann = ", ".join(f"CASE WHEN a.command_valid THEN a.{c}::VARCHAR END AS {c}" for c in categories)
            refs = ", ".join(f"r.{c} AS ref_{c}" for c in categories)
            st.execute(f"CREATE OR REPLACE TEMP TABLE {_ROWS_TABLE} AS SELECT a.annotation_set::VARCHAR AS annotation_set, "
                   f"a.key, a.source::VARCHAR AS source, r.key IS NOT NULL AS in_ref, {ann}, {refs} "
                   f"FROM annotations AS a LEFT JOIN {_REF_TABLE} AS r ON a.key = r.key "
                   "WHERE list_contains($ids, a.annotation_set)", {"ids": list(ids)})
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        self.st.execute(f"DROP TABLE IF EXISTS {_ROWS_TABLE}")
        self._con.unregister(_REF_TABLE)

    def sources(self) -> set[str]:
        return set(self.st.sql(f"SELECT DISTINCT source FROM {_ROWS_TABLE}").column("source").to_pylist())

    def example_key(self) -> str | None:
        return self.st.sql(f"SELECT min(key) AS k FROM {_ROWS_TABLE}").column("k")[0].as_py()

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
                f"FROM {_ROWS_TABLE} AS x JOIN {_ROWS_TABLE} AS y ON x.key = y.key "
                f"WHERE x.annotation_set = $a AND y.annotation_set = $b AND x.{cat} IS NOT NULL "
                f"AND y.{cat} IS NOT NULL AND x.ref_{cat} IS NOT NULL", {"a": a, "b": b}).to_pylist()[0]
            n = int(t["n"])
            out.append(Paired(cat, a, b, n, t["right_a"] / n if n else None, t["right_b"] / n if n else None,
                              int(t["only_a"]), int(t["only_b"]), mcnemar_p(int(t["only_a"]), int(t["only_b"]))))
        return out

    def report(self, set_id: str, info: dict[str, Any], ref_name: str) -> SetReport:
        """One set's figures against the reference."""
        st, p = self.st, {"s": set_id}
        rows = f"{_ROWS_TABLE} WHERE annotation_set = $s"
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
            disagreements = dis.cast(_DISAGREEMENT_SCHEMA)
        else:
            disagreements = _DISAGREEMENT_SCHEMA.empty_table()
        return SetReport(set_id, info, frames, with_ref, reports, not_compared, disagreements)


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
        raise EvalError(f"store {st.root} keeps no reference: give --reference FILE or --reference-root ROOT "
                        "--source nuscenes|bench2drive, or keep one in the store with `realad store add-reference "
                        "STORE FILE`")
    table = load_reference(path)
    info = reference_info(table)
    return table, {"stored": str(path), **{k: info[k] for k in ("root", "source_options", "rules") if k in info}}


def evaluate(store: str | os.PathLike | Store, reference: pa.Table | None, set_id: str | None = None, *,
             categories: Sequence[str] | None = None, reference_info: dict[str, Any] | None = None) -> EvalReport:
    """Each annotation set of ``store`` (or only ``set_id``, a unique prefix works) against ``reference``.

    ``reference`` has ``key``, optionally ``dataset``, and ``direction``/``lane``/``speed``/
    ``emergency`` (canonical option names or null), as :func:`annotate.reference.compute_reference`
    and :func:`annotate.reference.load_reference` give it; a category the reference never states
    (nuScenes lane) is left out and said so in ``not_compared``. ``None``: the reference the store
    keeps (:func:`stored_reference`). ``reference_info`` describes it in the report (path or root,
    ...). ``store`` is a folder or an open :class:`store.Store`.

    Raises :class:`EvalError` when no key of the evaluated sets is in the reference, when the
    reference is for another dataset than the store's rows (their ``source``), for a bad reference,
    an unknown category or no reference at all; :class:`store.AnnotationSetError` (listing the sets)
    for an unknown set.
    """
    cats = _check_categories(categories)
    st, owned = _open(store)
    try:
        if reference is None:
            reference, stored = stored_reference(st)
            reference_info = {**stored, **(reference_info or {})}
        ref = check_reference(reference)
        datasets = sorted(set(pc.unique(ref.column("dataset").drop_null()).to_pylist()))
        info = {"kind": "reference", **(reference_info or {}), "dataset": ", ".join(datasets) or None,
                "keys": ref.num_rows}
        ids = _sets_to_evaluate(st, set_id)
        infos = {s["id"]: s for s in st.annotation_sets()}
        with closing(_Joined(st, ids, ref, cats)) as joined:
            _check_dataset(joined.sources(), datasets)
            reports = [joined.report(sid, infos.get(sid, {}), "the reference") for sid in ids]
            if not any(r.with_reference for r in reports):
                raise EvalError(f"no key of store {st.root} is in the reference ({sum(r.frames for r in reports)} "
                                f"store rows, {ref.num_rows} reference keys; e.g. store {joined.example_key()!r}, "
                                f"reference {ref.column('key')[0].as_py() if ref.num_rows else None!r}): was the "
                                "reference made from the dataset (version, split) that was annotated?")
            paired = [p for i, a in enumerate(ids) for b in ids[i + 1:] for p in joined.paired(a, b)]
        return EvalReport(str(st.root), info, reports, paired)
    finally:
        if owned:
            st.close()


def compare_sets(store: str | os.PathLike | Store, set_id: str, against_set: str, *,
                 categories: Sequence[str] | None = None) -> EvalReport:
    """The figures of ``set_id`` against ``against_set`` of the same store (which plays the reference:
    rows of the confusion matrices). Only frames both sets annotated validly are compared; coverage is
    out of ``set_id``'s frames."""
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
        return EvalReport(str(st.root), ref_info, [report])
    finally:
        if owned:
            st.close()
