"""The quality sections of one annotation set, their text and the blind pairs (what ``realad eval`` prints).

:func:`set_quality` computes the asked sections of a set from a rows table
(:class:`annotate.quality.rows.QualityRows`, or the one ``annotate.evaluate`` joined to a
reference); :func:`set_text` and :func:`blind_text` are the lines ``realad eval`` prints after a
set's agreement table.
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc

import prompts
from annotate.quality.contradictions import Contradictions, contradictions
from annotate.quality.flicker import Flicker, flicker
from annotate.quality.grounding import Boxes, Grounding, grounding
from annotate.quality.health import Health, health
from annotate.quality.rows import QualityRows
from schemas import CATEGORIES, SET_COLUMNS
from schemas.errors import RealadError

#: The quality sections, in the order they are printed after the agreement table.
SECTIONS: tuple[str, ...] = ("health", "contradictions", "flicker", "grounding")
#: What ``realad eval --section`` picks among: the agreement with the reference, then the quality sections.
ALL_SECTIONS: tuple[str, ...] = ("agreement", *SECTIONS)
#: Why grounding is not computed when no dataset root was given or recorded.
NO_BOXES = "needs the dataset's 3D boxes: give --reference-root ROOT --source nuscenes (or bench2drive)"
#: What needs no reference and no dataset (``realad eval`` on a folder or manifest store).
NO_REFERENCE_SECTIONS: tuple[str, ...] = ("health", "contradictions")


class QualityError(RealadError, ValueError):
    """A quality figure cannot be computed as asked (unknown section, a dataset without boxes, ...)."""


def check_sections(sections: Iterable[str] | None) -> tuple[str, ...]:
    """The sections asked for (:data:`ALL_SECTIONS`), in canonical order (all when None); an unknown one
    is refused naming the known ones."""
    if not sections:
        return ALL_SECTIONS
    sections = list(sections)
    unknown = [s for s in sections if s not in ALL_SECTIONS]
    if unknown:
        raise QualityError(f"unknown section{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}; "
                           f"sections: {', '.join(ALL_SECTIONS)}")
    return tuple(s for s in ALL_SECTIONS if s in sections)


@dataclass
class SetQuality:
    """The quality figures of one annotation set (a section not computed is None, with why in ``skipped``)."""

    set_id: str
    info: dict[str, Any]
    health: Health | None = None
    contradictions: Contradictions | None = None
    flicker: Flicker | None = None
    grounding: Grounding | None = None
    skipped: dict[str, str] = field(default_factory=dict)

    def to_dict(self, keys: bool = True) -> dict[str, Any]:
        out: dict[str, Any] = {"annotation_set": self.set_id,
                               "image_policy": self.info.get("image_policy", "frame")}
        for name in SECTIONS:
            part = getattr(self, name)
            if part is not None:
                out[name] = part.to_dict(keys)
        if self.skipped:
            out["skipped"] = dict(self.skipped)
        return out


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def set_text(s: SetQuality, indent: str = "  ") -> Iterable[str]:
    """The quality lines of one set (what ``realad eval`` prints after its agreement table)."""
    h = s.health
    if h is not None:
        L, c, t = h.length, h.collapse, h.truncated
        yield (f"{indent}strategy health ({h.frames} frames): empty {h.empty} ({_pct(h.share(h.empty))}), placeholder "
               f"{h.placeholder}, prompt copies {h.prompt_copy}, loops {h.loops} ({_pct(h.share(h.loops))}), cut by "
               f"max_new_tokens {t['final']} ({_pct(h.share(t['final']))}{_eg(h, 'truncated', '; ')}; any attempt "
               f"{t['any_attempt']}; no finish reason recorded for {t['unknown']})")
        if c["frames_with_text"]:
            yield (f"{indent}  length in words: median {L['median']:.0f} (p5 {L['p5']:.0f}, p95 {L['p95']:.0f}, "
                   f"max {L['max']:.0f}); outliers {L['short']} short (< {max(0, L['low_fence']):.0f}{_eg(h, 'short')}), "
                   f"{L['long']} long (> {L['high_fence']:.0f}{_eg(h, 'long')})")
            yield (f"{indent}  template collapse: {c['distinct']} distinct strategies for {c['frames_with_text']} frames; "
                   f"the 10 most common cover {_pct(c['top10_share'])}; exact duplicates {_pct(c['exact_duplicate_share'])}; "
                   f"near-duplicates (cosine >= {c['near_threshold']}, {c['method']}) {_pct(c['near_duplicate_share'])}"
                   + "".join(f"; e.g. {e['key']} ~ {e['neighbour_key']} (cosine {e['cosine']:.3f})"
                             for e in h.examples.get("near_duplicate", [])[:1]))
            if c["top"]:
                top = c["top"][0]
                yield f"{indent}  most common ({top['frames']} frames, e.g. {top['example_key']}): {_short(top['text'])}"
        for reason in ("empty", "placeholder", "prompt_copy", "loop"):
            for e in h.examples.get(reason, [])[:2]:
                yield f"{indent}  {reason}: {e['key']}: {_short(e['text'])}"
    k = s.contradictions
    if k is not None:
        parts = [f"{cat} {v['contradicting']}/{v['read']} ({_pct(v['rate'])})" for cat, v in k.categories.items()]
        yield (f"{indent}contradictions (commands against their own strategy; contradicting / frames whose strategy "
               f"says something): {', '.join(parts)}")
        for cat, exs in k.examples.items():
            for e in exs[:1]:
                yield (f"{indent}  {cat}: {e['key']}: {e['command']} but the strategy {e['verdict']} "
                       f"{'/'.join(e['options'])} ({e['cues']}): {_short(e['strategy_text'])}")
    f = s.flicker
    if f is not None:
        has_ref = any("reference_change_rate" in v for v in f.categories.values())
        parts = []
        for cat, v in f.categories.items():
            if not v["pairs"]:
                continue
            part = f"{cat} {_pct(v['change_rate'])} / {_pct(v['aba_rate'])}"
            if has_ref:
                part += f" (reference {_pct(v.get('reference_change_rate'))} / {_pct(v.get('reference_aba_rate'))})"
            parts.append(part)
        yield (f"{indent}flicker ({f.ordered} frames in {f.scenes} scenes; change rate / A->B->A rate between "
               f"consecutive frames): {', '.join(parts) or 'no consecutive frames'}")
        for cat, exs in f.examples.items():
            yield (f"{indent}  {cat} A->B->A: " + ", ".join(f"{e['key']} ({e['before']} -> {e['option']} -> {e['after']})"
                                                          for e in exs[:2]))
    g = s.grounding
    if g is not None:
        unplaced = f"; {g.without_boxes} frames without boxes (no ego pose or calibration), left out" \
            if g.without_boxes else ""
        yield (f"{indent}grounding against the 3D boxes ({g.frames} frames{unplaced}): mention precision "
               f"{_pct(g.mention_precision)} ({g.grounded}/{g.mentions}; {g.hallucinations.num_rows} hallucinated), "
               f"closest in-lane object named {_pct(g.closest_recall)} ({g.closest_named}/{g.closest_frames})")
        if g.hallucinations.num_rows:
            yield f"{indent}  hallucinated: " + ", ".join(f"{r['key']} ({r['mention']})"
                                                         for r in g.hallucinations.slice(0, 2).to_pylist())
        # mentions count the class's own words; "named" as the closest object counts its group's too
        # ("vehicle" names a car): a class with no mention of its own can still be named there
        per = [(f"{m}: {v['grounded']}/{v['mentions']} mentions grounded" if v["mentions"]
                else f"{m}: no mention of its own")
               + (f", closest in lane in {v['closest_frames']} frames, named in {v['closest_named']}"
                  if v.get("closest_frames") else "")
               for m, v in g.classes.items()]
        if per:
            yield f"{indent}  per class (\"named\": by its word or its group's, e.g. \"vehicle\" for a car): {'; '.join(per)}"
    for name, why in s.skipped.items():
        yield f"{indent}{name}: not computed ({why})"


def blind_text(pairs: Sequence[dict[str, Any]]) -> Iterable[str]:
    """The blind baseline lines: per category how much of the agreement the image earns."""
    for b in pairs:
        yield ""
        yield f"blind baseline: set {b['set']} against its blank-image twin {b['blind_set']} (same model and prompts)"
        for cat, v in b["categories"].items():
            if not v["frames"]:
                continue
            if "agreement" in v:
                yield (f"  {cat}: agreement {_pct(v['agreement'])} with the image, {_pct(v['blind_agreement'])} without; "
                       f"the image earns {_pct(v['image_share'])} of it; same answer on {_pct(v['same_answer'])} of "
                       f"{v['frames']} frames")
            else:
                yield f"  {cat}: the blank image gives the same answer on {_pct(v['same_answer'])} of {v['frames']} frames"


def _eg(h: Any, reason: str, sep: str = ", ") -> str:
    """", e.g. KEY, KEY": the first two example keys of a health reason (nothing when none)."""
    keys = [e["key"] for e in h.examples.get(reason, [])[:2]]
    return f"{sep}e.g. {', '.join(keys)}" if keys else ""


def _short(text: str | None, width: int = 160) -> str:
    if text is None:
        return "(no text)"
    text = " ".join(text.split())
    return text if len(text) <= width else text[:width - 3] + "..."


def prompt_text(info: dict[str, Any]) -> str | None:
    """The set's strategy prompt, when the registry holds the very text (same sha256)."""
    try:
        p = prompts.load_prompt(info.get("strategy_prompt_id") or "")
    except prompts.PromptError:
        return None
    return p.text if p.sha256 == info.get("strategy_prompt_sha256") else None


def set_quality(rows: QualityRows, set_id: str, info: dict[str, Any], sections: Sequence[str], *,
                reference: bool = False, boxes: Boxes | None = None, no_boxes: str | None = None,
                categories: Sequence[str] | None = None, embeddings: bool = True, frames: bool = True) -> SetQuality:
    """The asked ``sections`` of one set, from a rows table (``realad eval`` passes the one it joined);
    ``frames=False``: counts and examples, not every flagged frame (what the text output needs).
    ``no_boxes``: why there are no ``boxes`` (the grounding's "not computed" reason); ``categories``
    (default all) narrows contradictions and flicker to those categories."""
    q = SetQuality(set_id, info)
    if "health" in sections:
        q.health = health(rows, set_id, prompt=prompt_text(info), embeddings=embeddings, frames=frames)
    cats = tuple(categories or CATEGORIES)
    if "contradictions" in sections:
        q.contradictions = _narrowed(contradictions(rows, set_id, frames=frames), cats)
    if "flicker" in sections:
        fl = _narrowed(flicker(rows, set_id, reference=reference, frames=frames), cats)
        if fl.ordered:
            q.flicker = fl
        else:
            q.skipped["flicker"] = "no frame has a scene and a time (nuScenes meta.scene_token/timestamp, " \
                                   "Bench2Drive meta.clip/frame_idx)"
    if "grounding" in sections:
        if boxes is None:
            q.skipped["grounding"] = no_boxes or NO_BOXES
        else:
            q.grounding = grounding(rows, set_id, boxes)
    return q


def _narrowed(part: Any, cats: Sequence[str]) -> Any:
    """A contradictions or flicker result kept to ``cats`` (figures, examples and listed frames)."""
    if set(cats) >= set(CATEGORIES):
        return part
    part.categories = {c: v for c, v in part.categories.items() if c in cats}
    part.examples = {c: v for c, v in part.examples.items() if c in cats}
    part.frames = part.frames.filter(pc.is_in(part.frames.column("category"), value_set=pa.array(list(cats))))
    return part


def blind_pairs(infos: dict[str, dict[str, Any]], ids: Sequence[str]) -> list[tuple[str, str]]:
    """(seeing set, blind set) pairs among ``ids``: a blank-image set and the frame set of the same identity."""
    same = [c for c in SET_COLUMNS if c != "image_policy"]
    out = []
    for b in ids:
        if infos.get(b, {}).get("image_policy") != "blank":
            continue
        for a in ids:
            if a != b and infos.get(a, {}).get("image_policy", "frame") == "frame" and \
                    all(infos[a].get(c) == infos[b].get(c) for c in same):
                out.append((a, b))
    return out


__all__ = ["ALL_SECTIONS", "NO_BOXES", "NO_REFERENCE_SECTIONS", "QualityError", "SECTIONS", "SetQuality", "blind_pairs",
           "blind_text", "check_sections", "set_quality", "set_text"]
