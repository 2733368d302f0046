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

The package: :mod:`annotate.evaluate.metrics` (the figures of a confusion matrix),
:mod:`annotate.evaluate.results` (the report objects and their text), :mod:`annotate.evaluate.compare`
(the comparison, and the quality sections of :mod:`annotate.quality` from the same one pass).
Everything is computed with numpy from the confusion matrix; ``tests/annotate/test_evaluate.py`` checks
the figures against scikit-learn. Store rows are read once per set through DuckDB
(:meth:`store.Store.sql` over the ``annotations`` view) and joined to the reference with Arrow,
so a few million frames cost seconds.
"""
from annotate.evaluate.compare import (
    EvalError,
    NoReference,
    check_reference,
    compare_sets,
    evaluate,
    quality,
    stored_reference,
)
from annotate.evaluate.metrics import Figures, Paired, confusion_matrix, figures, mcnemar_p, wilson_interval
from annotate.evaluate.results import DISAGREEMENT_SCHEMA, LIST_KINDS, CategoryReport, EvalReport, SetReport

__all__ = ["CategoryReport", "DISAGREEMENT_SCHEMA", "EvalError", "EvalReport", "Figures", "LIST_KINDS", "NoReference",
           "Paired", "SetReport", "check_reference", "compare_sets", "confusion_matrix", "evaluate", "figures",
           "mcnemar_p", "quality", "stored_reference", "wilson_interval"]
