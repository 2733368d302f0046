"""``realad eval STORE --human FILE``: what people said of the annotations, per set and field.

From one or more review files (:mod:`annotate.review.fileformat`, each checked against the store),
per annotation set and field (the four commands and the strategy):

- ``judged`` / ``right`` / ``wrong`` / ``unsure``: verdicts (a frame two reviewers judged counts
  twice; how far they agree is the kappa below);
- ``share_right``: ``right / (right + wrong)`` (``unsure`` is no evidence either way), with its
  95% Wilson score interval (:func:`annotate.evaluate.wilson_interval`), and the same per stratum
  of the review sample (``disagrees`` / ``agrees`` / ``no_reference`` against the reference, see
  :mod:`annotate.review.sample`): the sample over-draws disagreements, so the whole-sample share
  is not the set's;
- ``confusion`` (commands): rows the annotation's option, columns the option the reviewer says it
  should be (the annotation itself when judged right, the corrected option when judged wrong,
  ``(none given)`` when judged wrong without one);
- against the motion reference (the one given, else the one the store keeps), on judged frames where
  it states a value: ``differs`` (annotation and reference differ), ``sided_with_annotation``
  (of those, judged right: the reference was wrong there) with its share and interval, and the
  reference's own error rate on the frames where the verdict settles what was right
  (``reference_wrong / (reference_wrong + reference_right)``; a verdict ``wrong`` without a
  correction on a frame where the two differ settles nothing).

With two or more reviewers: per field and pair of reviewers, on the (set, key) both judged
(``unsure`` included: it is a third answer), the observed agreement and Cohen's kappa over the three
verdicts (:func:`annotate.evaluate.figures`); with three or more, also their mean (Light's kappa).

A reviewer's verdicts in several files merge, the newer on the same key, set and field winning. A
verdict on an answer the store has since replaced (its ``annotation`` is not the current one) is
left out and counted in ``stale``.
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from itertools import combinations
from typing import Any

import numpy as np
import pyarrow as pa

from annotate.evaluate import check_reference, figures, stored_reference, wilson_interval
from annotate.review.fileformat import ReviewFile
from annotate.review.sample import STRATA
from schemas import CATEGORIES, OPTIONS
from store import Store
from store.references import reference_path
from store.reviews import FIELDS, VERDICTS

NONE_GIVEN = "(none given)"


@dataclass
class FieldScore:
    """One field of one annotation set, as reviewers judged it."""

    field: str
    right: int = 0
    wrong: int = 0
    unsure: int = 0
    by_stratum: dict[str, dict[str, int]] = field(default_factory=dict)  # stratum -> {"right": n, "wrong": n, ...}
    confusion: dict[tuple[str, str], int] = field(default_factory=dict)  # (annotation, said) -> count
    reference: dict[str, int] | None = None  # with_reference, differs, sided_with_annotation, ...

    @property
    def judged(self) -> int:
        return self.right + self.wrong + self.unsure

    def to_dict(self) -> dict[str, Any]:
        def share(right: int, wrong: int) -> dict[str, Any]:
            n = right + wrong
            ci = wilson_interval(right, n)
            return {"share_right": right / n if n else None, "ci95": None if ci is None else list(ci)}

        out: dict[str, Any] = {"judged": self.judged, "right": self.right, "wrong": self.wrong, "unsure": self.unsure,
                               **share(self.right, self.wrong),
                               "by_stratum": {s: {**c, **share(c["right"], c["wrong"])}
                                              for s, c in self.by_stratum.items()}}
        if self.field in OPTIONS:
            labels = list(OPTIONS[self.field])
            cols = labels + [NONE_GIVEN]
            out["confusion"] = {"rows": labels, "columns": cols,
                                "counts": [[self.confusion.get((a, b), 0) for b in cols] for a in labels]}
        if self.reference is not None:
            r = self.reference
            ci = wilson_interval(r["sided_with_annotation"], r["differs"])
            settled = r["reference_wrong"] + r["reference_right"]
            ci_ref = wilson_interval(r["reference_wrong"], settled)
            out["reference"] = {**r, "share_sided_with_annotation": r["sided_with_annotation"] / r["differs"]
                                if r["differs"] else None, "ci95": None if ci is None else list(ci),
                                "reference_error_rate": r["reference_wrong"] / settled if settled else None,
                                "reference_error_ci95": None if ci_ref is None else list(ci_ref)}
        return out


@dataclass(frozen=True)
class Agreement:
    """Two reviewers on the same frames, one field."""

    field: str
    reviewer_a: str
    reviewer_b: str
    frames: int
    agreement: float | None
    kappa: float | None

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class HumanReport:
    """What :func:`score_reviews` returns."""

    store: str
    files: list[dict[str, Any]]
    reference: str | None  # what the verdicts were set against, or None
    sets: dict[str, dict[str, FieldScore]]
    agreement: list[Agreement]
    light_kappa: dict[str, float | None]  # field -> mean pairwise kappa (3+ reviewers)
    stale: int

    def to_dict(self) -> dict[str, Any]:
        return {"store": self.store, "files": self.files, "reference": self.reference, "stale": self.stale,
                "sets": {sid: {f: s.to_dict() for f, s in fields.items()} for sid, fields in self.sets.items()},
                "agreement": [a.to_dict() for a in self.agreement], "light_kappa": self.light_kappa}

    def to_text(self) -> str:
        return "\n".join(_text(self))


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def _ci(ci: Sequence[float] | None) -> str:
    return "n/a" if ci is None else f"{100 * ci[0]:.1f}-{100 * ci[1]:.1f}%"


def _table(rows: list[tuple[str, ...]]) -> Iterable[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for i, r in enumerate(rows):
        yield "  " + "  ".join([r[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(r[1:], widths[1:])])
        if i == 0:
            yield "  " + "  ".join("-" * w for w in widths)


def _text(rep: HumanReport) -> Iterable[str]:
    reviewers = sorted({f["reviewer"] for f in rep.files})
    yield (f"store {rep.store}: human review from {len(rep.files)} file(s), reviewer(s) {', '.join(reviewers)}"
           + (f"; {rep.stale} verdict(s) left out: the store has since replaced the answer judged" if rep.stale else ""))
    yield f"  against {rep.reference}" if rep.reference else "  no motion reference (give --reference, or keep one with `realad store add-reference`)"
    for sid, fields in rep.sets.items():
        yield ""
        yield f"annotation set {sid}: share judged right = right / (right + wrong), 95% Wilson interval"
        rows = [("field", "judged", "right", "wrong", "unsure", "share right", "95% CI",
                 *(f"{s} (n)" for s in STRATA))]
        for f, s in fields.items():
            d = s.to_dict()
            strata = tuple(f"{_pct(d['by_stratum'][x]['share_right'])} ({d['by_stratum'][x]['right'] + d['by_stratum'][x]['wrong']})"
                           if x in d["by_stratum"] else "-" for x in STRATA)
            rows.append((f, str(s.judged), str(s.right), str(s.wrong), str(s.unsure), _pct(d["share_right"]),
                         _ci(d["ci95"]), *strata))
        yield from _table(rows)
        refs = [(f, s.to_dict()["reference"]) for f, s in fields.items() if s.reference is not None]
        if refs:
            yield "  against the reference, on judged frames where it states a value:"
            rows = [("field", "with ref", "differ", "sided with annotation", "95% CI", "reference wrong", "95% CI")]
            for f, r in refs:
                settled = r["reference_wrong"] + r["reference_right"]
                rows.append((f, str(r["with_reference"]), str(r["differs"]),
                             f"{r['sided_with_annotation']} ({_pct(r['share_sided_with_annotation'])})", _ci(r["ci95"]),
                             f"{r['reference_wrong']}/{settled} ({_pct(r['reference_error_rate'])})",
                             _ci(r["reference_error_ci95"])))
            yield from _table(rows)
        for f, s in fields.items():  # a field with no 'wrong' has only its diagonal (--json gives every matrix)
            if f not in OPTIONS or not s.wrong:
                continue
            c = s.to_dict()["confusion"]
            yield f"  {f}: rows annotation, columns what the reviewer says it should be"
            yield from _table([("", *c["columns"])] + [(a, *map(str, row)) for a, row in zip(c["rows"], c["counts"])])
    if rep.agreement:
        yield ""
        yield "agreement between reviewers on the frames both judged (Cohen's kappa over right / wrong / unsure):"
        rows = [("field", "reviewers", "frames", "agreement", "kappa")]
        for a in rep.agreement:
            rows.append((a.field, f"{a.reviewer_a} vs {a.reviewer_b}", str(a.frames), _pct(a.agreement),
                         "n/a" if a.kappa is None else f"{a.kappa:.3f}"))
        yield from _table(rows)
        for f, k in rep.light_kappa.items():
            yield f"  {f}: mean pairwise kappa (Light's) {'n/a' if k is None else f'{k:.3f}'}"


def _current(st: Store, pairs: set[tuple[str, str]]) -> dict[tuple[str, str], dict[str, str | None]]:
    """The store's current answer per (set, key) and field (null where the command is invalid)."""
    if not pairs:
        return {}
    cats = ", ".join(f"CASE WHEN command_valid THEN {c}::VARCHAR END AS {c}" for c in CATEGORIES)
    rows = st.sql(f"SELECT annotation_set::VARCHAR AS s, key, {cats}, strategy_text AS strategy FROM annotations "
                  "WHERE key IN (SELECT unnest($k))", {"k": sorted({k for _, k in pairs})}).to_pylist()
    return {(r["s"], r["key"]): r for r in rows if (r["s"], r["key"]) in pairs}


def _reference_judgment(v: dict[str, Any], ann: str | None, ref: str) -> str | None:
    """'wrong' / 'right' for the reference as this verdict settles it, None when it does not."""
    if v["verdict"] == "right":
        return "right" if ann == ref else "wrong"
    if v["corrected"] is not None:
        return "right" if v["corrected"] == ref else "wrong"
    return "wrong" if ann == ref else None  # the annotation is wrong: so is a reference equal to it


def score_reviews(st: Store, files: Sequence[ReviewFile], reference: pa.Table | None = None,
                  reference_name: str | None = None) -> HumanReport:
    """The figures of the module docstring for checked ``files`` (:func:`annotate.review.fileformat.read_reviews`).

    ``reference``: a checked reference table; None: the one the store keeps, if any.
    """
    if reference is None and reference_path(st.root).is_file():
        reference, info = stored_reference(st)
        reference_name = reference_name or f"the reference the store keeps ({info['stored']})"
    ref: dict[str, dict[str, Any]] = {}
    if reference is not None:
        ref = {r["key"]: r for r in check_reference(reference).to_pylist()}
        reference_name = reference_name or "the reference given"
    newest: dict[tuple[str, str, str, str], dict[str, Any]] = {}
    for rf in files:
        for v in rf.verdicts:
            ident = (rf.reviewer, v.annotation_set, v.key, v.field)
            if ident not in newest or v.time >= newest[ident]["time"]:
                newest[ident] = {**v.__dict__, "reviewer": rf.reviewer}
    current = _current(st, {(v["annotation_set"], v["key"]) for v in newest.values()})
    kept = [v for v in newest.values()
            if (v["annotation_set"], v["key"]) in current
            and current[(v["annotation_set"], v["key"])][v["field"]] == v["annotation"]]
    stale = len(newest) - len(kept)
    sets: dict[str, dict[str, FieldScore]] = {}
    for v in sorted(kept, key=lambda v: (v["annotation_set"], FIELDS.index(v["field"]), v["key"], v["reviewer"])):
        s = sets.setdefault(v["annotation_set"], {}).setdefault(v["field"], FieldScore(v["field"]))
        setattr(s, v["verdict"], getattr(s, v["verdict"]) + 1)
        r = ref.get(v["key"])
        ann = v["annotation"]
        stated = r is not None and any(r.get(c) is not None for c in CATEGORIES)
        cur = current[(v["annotation_set"], v["key"])]
        stratum = ("no_reference" if not stated else
                   "disagrees" if any(r[c] is not None and cur[c] != r[c] for c in CATEGORIES) else "agrees")
        counts = s.by_stratum.setdefault(stratum, {"right": 0, "wrong": 0, "unsure": 0})
        counts[v["verdict"]] += 1
        if v["verdict"] == "unsure":
            continue
        if v["field"] in OPTIONS and ann is not None:
            said = ann if v["verdict"] == "right" else (v["corrected"] or NONE_GIVEN)
            s.confusion[(ann, said)] = s.confusion.get((ann, said), 0) + 1
        if v["field"] in CATEGORIES and r is not None and r.get(v["field"]) is not None:
            if s.reference is None:
                s.reference = dict.fromkeys(("with_reference", "differs", "sided_with_annotation", "sided_with_reference",
                                             "reference_wrong", "reference_right"), 0)
            rr, refv = s.reference, r[v["field"]]
            rr["with_reference"] += 1
            if ann != refv:
                rr["differs"] += 1
                if v["verdict"] == "right":
                    rr["sided_with_annotation"] += 1
                elif v["corrected"] in (None, refv):
                    rr["sided_with_reference"] += 1
            judged = _reference_judgment(v, ann, refv)
            if judged is not None:
                rr[f"reference_{judged}"] += 1
    order = [s["id"] for s in st.annotation_sets()]  # sets in the store's order, fields in the page's
    sets = {sid: {f: sets[sid][f] for f in FIELDS if f in sets[sid]} for sid in order if sid in sets}
    agreement, light = [], {}
    reviewers = sorted({rf.reviewer for rf in files})
    by_item: dict[tuple[str, str, str], dict[str, str]] = {}
    for v in kept:
        by_item.setdefault((v["field"], v["annotation_set"], v["key"]), {})[v["reviewer"]] = v["verdict"]
    for f in FIELDS:
        kappas = []
        for a, b in combinations(reviewers, 2):
            both = [(d[a], d[b]) for (ff, _, _), d in by_item.items() if ff == f and a in d and b in d]
            if not both:
                continue
            c = np.zeros((len(VERDICTS), len(VERDICTS)), dtype=np.int64)
            for x, y in both:
                c[VERDICTS.index(x), VERDICTS.index(y)] += 1
            fig = figures(c, VERDICTS)
            agreement.append(Agreement(f, a, b, len(both), fig.agreement, fig.kappa))
            kappas.append(fig.kappa)
        if len(kappas) >= 2:
            light[f] = None if any(k is None for k in kappas) else float(np.mean(kappas))
    file_info = [{"path": str(rf.path), "reviewer": rf.reviewer, "verdicts": len(rf.verdicts), "sha256": rf.sha256}
                 for rf in files]
    return HumanReport(str(st.root), file_info, reference_name if ref else None, sets, agreement, light, stale)
