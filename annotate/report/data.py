"""What ``realad report`` collects (:mod:`annotate.report.collect`) and renders
(:mod:`annotate.report.html`): the page's data classes and defaults."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: Frames in each set's gallery unless ``--sample`` says otherwise.
DEFAULT_SAMPLE = 200
#: Disagreeing frames shown side by side per pair of sets (and per set against a reference).
DEFAULT_PAIRS = 24


@dataclass
class Comparison:
    """One annotation set against something: a reference or another set (``against`` is its set id)."""

    against: str | None  # another set's id, or None for the reference
    figures: dict[str, Any]  # category -> CategoryReport.to_dict() of annotate.evaluate
    not_compared: dict[str, str]
    with_reference: int
    disagreements: int  # (key, category) pairs
    disagreeing_keys: int
    frames: list[tuple[dict[str, Any], dict[str, Any] | None, dict[str, str]]] = field(default_factory=list)
    #: per shown key: (row of the set, row of the other set or None, {category: other's option})
    keys: list[str] = field(default_factory=list)  # the keys drawn for ``frames``
    theirs: dict[str, dict[str, str]] = field(default_factory=dict)  # key -> {category: other's option}


@dataclass
class SetSection:
    """What the page shows of one annotation set."""

    stats: dict[str, Any]  # the set's entry of store_stats
    runs: list[dict[str, Any]]
    failures: list[dict[str, Any]]  # store_stats failures, each with "examples": [row, ...]
    gallery: list[dict[str, Any]]
    gallery_matching: int  # rows that satisfy --where (all rows without it)
    reference: Comparison | None = None
    refdiff: dict[str, dict[str, str]] = field(default_factory=dict)  # key -> {category: reference option}
    reviewed: dict[str, dict[str, str]] = field(default_factory=dict)  # key -> {field: verdict} the store keeps
    #: health, contradictions, flicker, grounding (annotate.quality.SetQuality) of the set, when computed
    quality: Any = None
    #: the "Text quality" example cards: (kind, why, row)
    quality_cards: list[tuple[str, str, dict[str, Any]]] = field(default_factory=list)


@dataclass
class ReviewPage:
    """What review mode shows (``--review N``): the cards drawn and what the download names."""

    sample: Any  # annotate.review.ReviewSample
    rows: list[dict[str, Any]]  # the current row of each card, in the sample's order
    reference: dict[str, dict[str, str]]  # key -> {category: reference option} (stated values only)
    page: dict[str, Any]  # id, seed, sample
    store: dict[str, Any]  # store.reviews.store_identity and the store's path
    models: dict[str, str] = field(default_factory=dict)  # set id -> model id, for the cards


@dataclass
class ReportData:
    """Everything :func:`annotate.report.html.render` turns into the page."""

    stats: dict[str, Any]
    sets: list[SetSection]
    pairs: list[Comparison]  # each pair once; ``against`` set, the other in ``pair_of``
    pair_of: list[str]
    options: dict[str, Any]
    reference_info: dict[str, Any] | None = None
    notes: list[str] = field(default_factory=list)
    review: ReviewPage | None = None
    #: each blank-image set against its seeing twin (annotate.quality.blind), with ``frames`` side by side
    blind: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class ReportResult:
    """What :func:`annotate.report.write_report` did."""

    path: Path
    bytes: int
    frames: int  # gallery cards
    images: int  # distinct thumbnails embedded
    missing_images: int
    seconds: float
    notes: list[str]
    review: int = 0  # cards in review mode


__all__ = ["DEFAULT_PAIRS", "DEFAULT_SAMPLE", "Comparison", "ReportData", "ReportResult", "ReviewPage", "SetSection"]
