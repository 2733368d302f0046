"""What ``realad eval`` reports: per category (:class:`CategoryReport`), per annotation set
(:class:`SetReport`) and for the whole comparison (:class:`EvalReport`), as JSON-able dicts and as
the text the command prints."""
from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import pyarrow as pa

from annotate.evaluate.metrics import Figures, Paired
from annotate.quality.sections import QualityError, SetQuality, blind_text, set_text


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


DISAGREEMENT_SCHEMA = pa.schema([("key", pa.string()), ("category", pa.string()),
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
    disagreements: pa.Table = field(default_factory=DISAGREEMENT_SCHEMA.empty_table)
    #: health, contradictions, flicker, grounding (annotate.quality), when asked for
    quality: SetQuality | None = None

    def to_dict(self, disagreements: bool = False) -> dict[str, Any]:
        out = {"annotation_set": self.set_id,
               **{k: self.info.get(k) for k in ("model_id", "backend", "command_mode", "strategy_prompt_id",
                                                "command_prompt_id", "encoder_id")},
               "frames": self.frames, "with_reference": self.with_reference,
               "categories": {c: r.to_dict() for c, r in self.categories.items()},
               "not_compared": dict(self.not_compared), "disagreement_count": self.disagreements.num_rows}
        if disagreements:
            out["disagreements"] = self.disagreements.to_pylist()
        if self.quality is not None:  # with every flagged frame by key, where they were listed
            out["quality"] = self.quality.to_dict(keys=True)
        return out


#: What ``realad eval --disagreements FILE --list KIND`` can list besides the disagreements.
LIST_KINDS: tuple[str, ...] = ("disagreement", "contradiction", "flicker", "hallucination", "health")
_LIST_SCHEMA = pa.schema([("annotation_set", pa.string()), ("kind", pa.string()), ("key", pa.string()),
                          ("category", pa.string()), ("annotation", pa.string()), ("reference", pa.string()),
                          ("detail", pa.string())])


@dataclass
class EvalReport:
    """What :func:`evaluate` and :func:`compare_sets` return: one :class:`SetReport` per set."""

    store: str
    reference: dict[str, Any]  # what the annotations were compared with
    sets: list[SetReport]
    #: with two or more sets against a reference: each pair, per category, on their shared frames
    paired: list[Paired] = field(default_factory=list)
    #: each blank-image set against its seeing twin (annotate.quality.blind)
    blind: list[dict[str, Any]] = field(default_factory=list)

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
            return DISAGREEMENT_SCHEMA.insert(0, pa.field("annotation_set", pa.string())).empty_table()
        return pa.concat_tables(parts)

    def listed(self, kinds: Sequence[str] = ("disagreement",)) -> pa.Table:
        """Every set's flagged frames of ``kinds`` (:data:`LIST_KINDS`) in one table: annotation_set, kind,
        key, category, annotation (the set's option, or the named object), reference, detail."""
        unknown = [k for k in kinds if k not in LIST_KINDS]
        if unknown:
            raise QualityError(f"--list {', '.join(unknown)}: not one of {', '.join(LIST_KINDS)}")
        rows: list[dict[str, Any]] = []
        for s in self.sets:
            base = {"annotation_set": s.set_id}
            if "disagreement" in kinds:
                rows += [{**base, "kind": "disagreement", **d, "detail": None} for d in s.disagreements.to_pylist()]
            q = s.quality
            if q is None:
                continue
            if "contradiction" in kinds and q.contradictions is not None:
                rows += [{**base, "kind": "contradiction", "key": f["key"], "category": f["category"],
                          "annotation": f["command"], "reference": None,
                          "detail": f"the strategy {f['verdict']} {'/'.join(f['options'])} ({f['cues']})"}
                         for f in q.contradictions.rows()]
            if "flicker" in kinds and q.flicker is not None:
                rows += [{**base, "kind": "flicker", "key": f["key"], "category": f["category"], "annotation": f["option"],
                          "reference": None, "detail": f"{f['before']} -> {f['option']} -> {f['after']}"}
                         for f in q.flicker.frames.to_pylist()]
            if "hallucination" in kinds and q.grounding is not None:
                rows += [{**base, "kind": "hallucination", "key": h["key"], "category": None, "annotation": h["mention"],
                          "reference": None, "detail": f"no {h['mention']} box in view"}
                         for h in q.grounding.hallucinations.to_pylist()]
            if "health" in kinds and q.health is not None:
                rows += [{**base, "kind": "health", "key": k, "category": None, "annotation": None, "reference": None,
                          "detail": reason} for reason, keys in q.health.flagged.items() for k in keys.to_pylist()]
        return pa.Table.from_pylist(rows, schema=_LIST_SCHEMA) if rows else _LIST_SCHEMA.empty_table()

    def to_dict(self, disagreements: bool = False) -> dict[str, Any]:
        """Plain data (what ``realad eval --json`` prints); ``disagreements=True`` lists them per set."""
        return {"store": self.store, "reference": dict(self.reference),
                "sets": [s.to_dict(disagreements) for s in self.sets], "paired": [p.to_dict() for p in self.paired],
                "blind": list(self.blind)}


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
    if ref.get("kind") == "none":
        return ("no reference (none given and the store keeps none): no agreement; the figures that need none "
                "follow (give --reference FILE or --reference-root ROOT --source S for the rest)")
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
        policy = info.get("image_policy", "frame")
        yield (f"annotation set {s.set_id}: model {info.get('model_id')}, {info.get('command_mode')} mode, "
               f"prompts {info.get('strategy_prompt_id')} / {info.get('command_prompt_id')}"
               + (f", image policy {policy}" if policy != "frame" else ""))
        if not s.categories and not s.not_compared:  # no reference, or agreement not asked for
            yield f"  {s.frames} frames in the store"
            if s.quality is not None:
                yield from set_text(s.quality)
            continue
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
        if s.quality is not None:
            yield ""
            yield from set_text(s.quality)
    yield from blind_text(report.blind)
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


__all__ = ["DISAGREEMENT_SCHEMA", "CategoryReport", "EvalReport", "SetReport"]
