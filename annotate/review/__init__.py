"""Human review of annotations: the sample a page asks a person to judge, the file it downloads, the scores.

- :mod:`annotate.review.sample`: :func:`draw_sample`, the seeded sample stratified by set and by
  disagreement with the motion reference (``realad report --review N``).
- :mod:`annotate.review.fileformat`: the review file (``"format": "realad-reviews"``, versioned), its
  strict reader :func:`read_review_file` and :func:`check_against_store`.
- :mod:`annotate.review.score`: :func:`score_reviews`, what ``realad eval STORE --human FILE`` prints.

The store keeps verdicts with ``realad store add-reviews`` (:mod:`store.reviews`), where SQL and
``where=`` predicates see them (``review_accepted``, ``review_direction``, ...).
"""
from pathlib import Path

from annotate.review.fileformat import (
    FORMAT,
    VERSION,
    ReviewFile,
    ReviewFileError,
    Verdict,
    check_against_store,
    read_review_file,
    read_reviews,
    verdict_table,
)
from annotate.review.sample import Card, ReviewSample, allocate, draw_sample
from annotate.review.score import HumanReport, score_reviews


def page_asset(name: str) -> str:
    """``review.css`` or ``review.js``: review mode's style and script, which the report inlines into its page."""
    return (Path(__file__).parent / name).read_text()


__all__ = [
    "FORMAT", "VERSION", "Card", "HumanReport", "ReviewFile", "ReviewFileError", "ReviewSample", "Verdict",
    "allocate", "check_against_store", "page_asset", "draw_sample", "read_review_file", "read_reviews", "score_reviews",
    "verdict_table",
]
