"""Quality beyond agreement: strategy health, contradictions, flicker, grounding, the blind baseline.

``realad eval`` scores the commands against what the ego did; this package looks at the rest
(``docs/quality.md`` explains every figure and its thresholds):

- :mod:`~annotate.quality.health`: empty, placeholder, looping, cut and collapsed strategies;
- :mod:`~annotate.quality.contradictions`: commands that say otherwise than their own strategy
  (the cue lexicon of :mod:`~annotate.quality.lexicon`);
- :mod:`~annotate.quality.flicker`: commands that jump between consecutive frames, beside the
  reference's own rate;
- :mod:`~annotate.quality.grounding`: objects the strategy names against the dataset's 3D boxes;
- :mod:`~annotate.quality.blind`: a blank-image run of the same model as a control.

All of them read one table of the evaluated rows (:mod:`~annotate.quality.rows`), made in one pass
over the store; ``realad eval`` (:func:`annotate.evaluate.evaluate`) reuses the table it joins to the
reference, so agreement and quality cost one pass together. For notebooks, one call::

    from annotate.evaluate import quality
    q = quality("STORE")                      # health and contradictions (and flicker where frames have a time)
    q = quality("STORE", reference=ref, dataset_root="/data/nuscenes", source="nuscenes")  # + grounding, blind
    q.sets[0].quality.health.collapse["top10_share"]
    print(q.to_text())                        # what `realad eval STORE --section health ...` prints
"""
from __future__ import annotations

from contextlib import closing
from typing import Any

from annotate.quality.health import health
from annotate.quality.rows import QualityRows
from annotate.quality.sections import (
    ALL_SECTIONS,
    NO_REFERENCE_SECTIONS,
    SECTIONS,
    QualityError,
    SetQuality,
    blind_pairs,
    blind_text,
    check_sections,
    prompt_text,
    set_quality,
    set_text,
)


def health_by_set(store: Any, *, embeddings: bool = True) -> dict[str, Any]:
    """The strategy health (:class:`~annotate.quality.health.Health`) of every set of an open store, from
    one pass over it: what ``realad stats`` adds to its figures."""
    infos = {s["id"]: s for s in store.annotation_sets()}
    if not infos:
        return {}
    with closing(QualityRows(store, list(infos))) as rows:
        return {sid: health(rows, sid, prompt=prompt_text(info), embeddings=embeddings)
                for sid, info in infos.items()}


def add_health(stats: dict[str, Any], healths: dict[str, Any], *, keys: bool = False) -> dict[str, Any]:
    """``stats`` (:func:`store.stats.store_stats`) with each set's ``health`` (``Health.to_dict``: figures,
    counts and worst examples; every flagged key too with ``keys``) added: the object ``realad stats
    --json`` prints and ``realad report`` embeds (without keys: a 2M-row store's would not fit a page)."""
    for a in stats["annotation_sets"]:
        if healths.get(a["id"]) is not None:
            a["health"] = healths[a["id"]].to_dict(keys=keys)
    return stats


__all__ = ["ALL_SECTIONS", "NO_REFERENCE_SECTIONS", "QualityError", "SECTIONS", "SetQuality", "blind_pairs",
           "add_health", "blind_text", "check_sections", "health_by_set", "set_quality", "set_text"]
