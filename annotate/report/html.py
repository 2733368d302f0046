"""The page of ``realad report``: HTML from :class:`annotate.report.data.ReportData`, thumbnails, escaping.

Everything that comes from a store is untrusted text (a VLM can answer ``<script>``): every such
string reaches the page through :func:`esc` (``html.escape`` with quotes) and the one JSON block
through :func:`script_json` (``<``, ``>``, ``&``, U+2028 and U+2029 written as ``\\uXXXX``, so no
string can close the ``<script>`` element or break a JavaScript parser). The CSS and the little
JavaScript (gallery filters) are package files (``annotate/report/report.css``, ``annotate/report/report.js``) inlined
into the page; nothing is fetched from the network when it opens.

Thumbnails are decoded by :func:`annotate.images.load_image` (JPEGs at a reduced DCT scale), cut to
320 px wide and embedded once each as a JPEG data URI in a CSS class, however many cards show the
frame. A missing or unreadable image gets a placeholder with the reason, and a note on top.
"""
from __future__ import annotations

import base64
import hashlib
import html
import io
import json
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from PIL import Image

from annotate.images import load_image
from annotate.report.data import Comparison, ReportData, ReviewPage, SetSection
from annotate.review import FORMAT, VERSION, page_asset
from schemas import CATEGORIES, OPTIONS
from store.reviews import FIELDS

THUMB_WIDTH = 320
#: Review mode shows one frame at a time, larger: its pictures are this wide.
REVIEW_WIDTH = 720
THUMB_QUALITY = 72
INVALID = "(invalid)"
_HERE = Path(__file__).parent


def esc(value: Any) -> str:
    """``value`` as HTML text or attribute content (None as an empty string)."""
    return "" if value is None else html.escape(str(value), quote=True)


def script_json(obj: Any) -> str:
    """``obj`` as JSON that is safe inside ``<script type="application/json">``."""
    text = json.dumps(obj, ensure_ascii=False, sort_keys=True, default=str)
    for ch, rep in (("&", "\\u0026"), ("<", "\\u003c"), (">", "\\u003e"), ("\u2028", "\\u2028"), ("\u2029", "\\u2029")):
        text = text.replace(ch, rep)
    return text


def _script_hash(js: str) -> str:
    """CSP source of the page's one script: no other script runs, even one that escaping had missed."""
    return "sha256-" + base64.b64encode(hashlib.sha256(js.encode()).digest()).decode("ascii")


def pct(v: float | None) -> str:
    """A rate as the page (and ``realad stats``) shows it."""
    return "n/a" if v is None else f"{100 * v:.1f}%"


# -- thumbnails -----------------------------------------------------------------------------------------


@dataclass
class Thumb:
    css_class: str | None  # None: no image, see error
    width: int = 0
    height: int = 0
    data: str = ""  # base64 JPEG
    error: str | None = None


def thumbnail(path: str, index: int, width: int = THUMB_WIDTH, prefix: str = "i") -> Thumb:
    """A ``width``-px JPEG of the image at ``path``, or the reason there is none (never raises)."""
    try:
        # the JPEG DCT scale is chosen to keep these pixels: 1/4 of a 1600x900 frame (400x225), not 1/2
        loaded = load_image(path, max_pixels=width * width // 2)
        if loaded.image is None:
            return Thumb(None, error=loaded.error)
        img = loaded.image
        img.thumbnail((width, width * 4), Image.Resampling.BILINEAR)
        buf = io.BytesIO()
        img.save(buf, "JPEG", quality=THUMB_QUALITY, optimize=True)
        return Thumb(f"{prefix}{index}", img.width, img.height, base64.b64encode(buf.getvalue()).decode("ascii"))
    except Exception as exc:  # noqa: BLE001 - one bad image must never stop a report
        return Thumb(None, error=f"cannot make a thumbnail of {path}: {type(exc).__name__}: {exc}")


def thumbnails(paths: Iterable[str], workers: int = 4, *, width: int = THUMB_WIDTH, prefix: str = "i") -> dict[str, Thumb]:
    """One :class:`Thumb` per distinct path (decoded in threads: PIL releases the GIL); CSS classes
    ``<prefix><n>``."""
    unique = list(dict.fromkeys(p for p in paths if p is not None))
    with ThreadPoolExecutor(max_workers=max(1, workers), thread_name_prefix="realad-thumb") as pool:
        return dict(zip(unique, pool.map(lambda p, i: thumbnail(p, i, width, prefix), unique, range(len(unique)))))


# -- pieces -----------------------------------------------------------------------------------------------


@dataclass
class Page:
    html: str
    images: int
    missing_images: int
    notes: list[str] = field(default_factory=list)


def _figure(label: str, value: str, stat: str, bad: bool = False) -> str:
    return (f'<div class="figure{" bad" if bad else ""}"><div class="v" data-stat="{esc(stat)}">{esc(value)}</div>'
            f'<div class="k">{esc(label)}</div></div>')


def _bars(counts: dict[str, int], *, cls: str, gallery: str | None, field_name: str) -> str:
    total = sum(counts.values()) or 1
    top = max(counts.values()) if counts else 1
    out = []
    for opt, n in counts.items():
        width = 100 * n / (top or 1)
        inv = " invalid" if opt == INVALID else ""
        attrs = (f' data-gallery="{esc(gallery)}" data-field="{esc(field_name)}" data-value="{esc(opt)}" '
                 f'title="show these frames in the gallery"') if gallery else ""
        tag = "button" if gallery else "div"
        out.append(f'<{tag} class="bar{inv}" data-option="{esc(opt)}"{attrs}><span class="label">{esc(opt)}</span>'
                   f'<span class="track"><span class="fill" style="width:{width:.1f}%;display:block"></span></span>'
                   f'<span class="n"><span data-count>{n}</span> · {100 * n / total:.1f}%</span></{tag}>')
    return f'<div class="chart {esc(cls)}">' + "".join(out) + "</div>"


def _attempts_text(raws: Sequence[str] | None, seeds: Sequence[Any] | None) -> str:
    raws, seeds = list(raws or []), list(seeds or [])
    parts = []
    for i, raw in enumerate(raws, 1):
        seed = seeds[i - 1] if i - 1 < len(seeds) else None
        how = "greedy" if seed is None else f"seed {seed}"
        parts.append(f'<div class="attempt">attempt {i} ({esc(how)})</div><pre>{esc(raw)}</pre>')
    return "".join(parts) or '<div class="attempt">no answer was generated</div>'


def _chips(row: dict[str, Any], differs: dict[str, str] | None = None, ref: dict[str, str] | None = None) -> str:
    out = []
    for cat in CATEGORIES:
        v = row.get(cat)
        cls = f"chip {cat}" + (" invalid" if v is None else "") + (" differs" if differs and cat in differs else "")
        out.append(f'<span class="{cls}" title="{esc(cat)}">{esc(v if v is not None else cat + " " + INVALID)}</span>')
        if ref and cat in ref:
            out.append(f'<span class="chip ref" title="reference {esc(cat)}">ref: {esc(ref[cat])}</span>')
    return '<div class="chips">' + "".join(out) + "</div>"


def _thumb_html(row: dict[str, Any], thumbs: dict[str, Thumb]) -> str:
    t = thumbs.get(row.get("image_path"))
    if t is None or t.css_class is None:
        why = t.error if t is not None else "no image path"
        return f'<div class="thumb missing" data-missing="1">image unavailable: {esc(why)}</div>'
    return (f'<div class="thumb {t.css_class}" role="img" aria-label="{esc(row.get("key"))}" '
            f'style="aspect-ratio:{t.width}/{t.height}"></div>')


def _answers(row: dict[str, Any]) -> str:
    n = len(row.get("strategy_raw") or []) + len(row.get("command_raw") or [])
    return (f'<details><summary>raw answers ({n})</summary><div class="meta">strategy</div>'
            f'{_attempts_text(row.get("strategy_raw"), row.get("strategy_seeds"))}<div class="meta">command</div>'
            f'{_attempts_text(row.get("command_raw"), row.get("command_seeds"))}</details>')


def _problems(row: dict[str, Any]) -> str:
    out = []
    if row.get("error"):
        out.append(f'<div class="err">error: {esc(row["error"])}</div>')
    if row.get("strategy_error"):
        out.append(f'<div class="err">strategy invalid: {esc(row["strategy_error"])}</div>')
    if row.get("command_error"):
        out.append(f'<div class="err">command invalid: {esc(row["command_error"])}</div>')
    return "".join(out)


def _strategy(row: dict[str, Any]) -> str:
    text = row.get("strategy_text")
    return (f'<div class="strategy">{esc(text)}</div>' if text is not None
            else '<div class="strategy muted">(no valid strategy)</div>')


def _review_chip(verdicts: dict[str, str] | None) -> str:
    """What reviewers said of a gallery frame (verdicts the store keeps: ``realad store add-reviews``)."""
    if not verdicts:
        return ""
    counts = {v: sum(1 for x in verdicts.values() if x == v) for v in ("right", "wrong", "unsure", "mixed")}
    said = " · ".join(f"{n} {v}" for v, n in counts.items() if n)
    detail = ", ".join(f"{f} {v}" for f, v in verdicts.items())
    cls = "chip review" + (" wrong" if counts["wrong"] or counts["mixed"] else "")
    return f'<div class="chips"><span class="{cls}" title="{esc(detail)}" data-reviewed>reviewed: {esc(said)}</span></div>'


def _card(row: dict[str, Any], thumbs: dict[str, Thumb], ref: dict[str, str] | None,
          reviewed: dict[str, str] | None = None) -> str:
    flags = []
    if not (row.get("strategy_valid") and row.get("command_valid")):
        flags.append("invalid")
    if row.get("error"):
        flags.append("error")
    if (row.get("strategy_attempts") or 0) > 1 or (row.get("command_attempts") or 0) > 1:
        flags.append("regenerated")
    if ref:
        flags.append("refdiff")
    if reviewed:
        flags.append("reviewed")
        if any(v in ("wrong", "mixed") for v in reviewed.values()):
            flags.append("judged-wrong")
    data = " ".join(f'data-{c}="{esc(row.get(c) if row.get(c) is not None else INVALID)}"' for c in CATEGORIES)
    return (f'<div class="card{" refdiff" if ref else ""}" data-key="{esc(row["key"])}" {data} data-flags="{" ".join(flags)}">'
            f'{_thumb_html(row, thumbs)}<div class="body"><div class="key">{esc(row["key"])}</div>'
            f'{_chips(row, ref=ref)}{_review_chip(reviewed)}{_strategy(row)}'
            f'<div class="meta">attempts: strategy {esc(row.get("strategy_attempts"))}, command {esc(row.get("command_attempts"))}'
            f' · run {esc(row.get("run_id"))}</div>{_problems(row)}{_answers(row)}</div></div>')


def _filters(gallery_id: str, with_reference: bool, with_reviews: bool = False) -> str:
    sels = []
    for cat in CATEGORIES:
        opts = "".join(f'<option value="{esc(o)}">{esc(o)}</option>' for o in (*OPTIONS[cat], INVALID))
        sels.append(f'<label>{esc(cat)} <select data-field="{cat}"><option value="">any</option>{opts}</select></label>')
    flags = [("invalid", "invalid answer"), ("error", "data error"), ("regenerated", "regenerated")]
    if with_reference:
        flags.append(("refdiff", "differs from reference"))
    if with_reviews:
        flags += [("reviewed", "reviewed"), ("judged-wrong", "judged wrong by a reviewer")]
    fopts = "".join(f'<option value="{v}">{esc(t)}</option>' for v, t in flags)
    sels.append(f'<label>frames <select data-field="flags"><option value="">all</option>{fopts}</select></label>')
    return (f'<div class="filters" data-gallery="{gallery_id}">{"".join(sels)}'
            f'<button class="reset" type="button">show all</button><span class="shown"></span></div>')


def _kv(rows: Iterable[tuple[str, str]]) -> str:
    return '<table class="kv">' + "".join(f"<tr><th>{esc(k)}</th><td>{v}</td></tr>" for k, v in rows) + "</table>"


def _runs_table(runs: list[dict[str, Any]]) -> str:
    head = "".join(f'<th class="l">{h}</th>' for h in ("run", "status", "current rows", "rows written", "frames/s",
                                                      "device", "part", "seed"))
    body = []
    for r in runs:
        span = f"{esc(r['first_row'])} .. {esc(r['last_row'])}" if r["first_row"] != r["last_row"] else esc(r["first_row"])
        fps = "" if r.get("frames_per_s") is None else f"{r['frames_per_s']:.2f}"
        body.append(f'<tr><td class="l mono">{esc(r["run_id"])}</td><td class="l">{esc(r["status"])}</td>'
                    f'<td>{r["rows"]}</td><td class="l">{span}</td><td>{fps}</td><td class="l">{esc(r.get("device"))}'
                    f' {esc(r.get("dtype"))}</td><td class="l">{esc(r.get("part"))}</td><td>{esc(r.get("seed"))}</td></tr>')
    return f'<table class="grid"><tr>{head}</tr>{"".join(body)}</table>'


def _failures(section: SetSection) -> str:
    if not section.failures:
        return '<p class="muted">No failures: every frame has a valid strategy and command and no data error.</p>'
    out = []
    for f in section.failures:
        examples = []
        for row in f.get("examples", []):
            raws = (row.get("strategy_raw"), row.get("strategy_seeds")) if f["kind"] == "strategy" else \
                (row.get("command_raw"), row.get("command_seeds"))
            body = (f'<pre>{esc(row.get("error"))}</pre><div class="meta">image {esc(row.get("image_path"))}</div>'
                    if f["kind"] == "error" else _attempts_text(*raws))
            examples.append(f'<div class="example"><div class="key">{esc(row["key"])}</div>{body}</div>')
        more = (f'<details><summary>examples ({len(examples)}), every attempt\'s raw answer</summary>'
                f'{"".join(examples)}</details>') if examples else ""
        out.append(f'<div class="fail" data-kind="{esc(f["kind"])}"><span class="count" data-count>{f["count"]}</span>'
                   f'<span class="kind {esc(f["kind"])}">{esc(f["kind"])}</span>{esc(f["message"])}{more}</div>')
    return "".join(out)


def _confusion(cat: str, fig: dict[str, Any], rows_are: str, cols_are: str) -> str:
    labels = fig.get("labels") or []
    matrix = fig.get("confusion") or []
    head = "".join(f"<th>{esc(lab).replace('_', '_<wbr>')}</th>" for lab in labels)  # wraps at _ when narrow
    body = "".join(f'<tr><th class="l">{esc(lab)}</th>' + "".join(f"<td>{v}</td>" for v in row) + "</tr>"
                   for lab, row in zip(labels, matrix))
    return (f'<div class="chart"><h4>{esc(cat)}</h4><table class="grid" data-confusion="{esc(cat)}">'
            f'<tr><th class="l" title="rows: {esc(rows_are)}, columns: {esc(cols_are)}">rows: {esc(rows_are)}</th>'
            f'{head}</tr>{body}</table></div>')


def _comparison_figures(c: Comparison, rows_are: str, cols_are: str) -> str:
    head = "".join(f"<th>{h}</th>" for h in ("compared", "coverage", "agreement", "kappa", "macro F1",
                                             "majority baseline"))
    rows, mats = [], []
    for cat, f in c.figures.items():
        kappa = "n/a" if f.get("kappa") is None else f"{f['kappa']:.3f}"
        mf1 = "n/a" if f.get("macro_f1") is None else f"{f['macro_f1']:.3f}"
        rows.append(f'<tr data-category="{esc(cat)}"><th class="l">{esc(cat)}</th><td>{f["compared"]}</td>'
                    f'<td>{pct(f.get("coverage"))}</td><td data-agreement>{pct(f.get("agreement"))}</td>'
                    f'<td data-kappa>{kappa}</td><td>{mf1}</td><td>{pct(f.get("majority_baseline"))}</td></tr>')
        mats.append(_confusion(cat, f, rows_are, cols_are))
    skipped = "".join(f'<li>{esc(cat)}: {esc(why)}</li>' for cat, why in c.not_compared.items())
    return (f'<table class="grid"><tr><th class="l">category</th>{head}</tr>{"".join(rows)}</table>'
            + (f'<ul class="muted">{skipped}</ul>' if skipped else "")
            + f'<div class="matrices">{"".join(mats)}</div>')


def _side(row: dict[str, Any] | None, title: str, differs: dict[str, str], key: str | None = None) -> str:
    head = (f'<div class="key">{esc(key)}</div>' if key is not None else "") + f'<div class="set">{esc(title)}</div>'
    if row is None:  # the reference: only its options where they differ
        chips = "".join(f'<span class="chip {c} differs">{esc(v)}</span>' for c, v in differs.items())
        return f'<div class="side">{head}<div class="chips">{chips}</div></div>'
    return (f'<div class="side">{head}{_chips(row, differs=differs)}{_strategy(row)}'
            f'<div class="meta">attempts: strategy {esc(row.get("strategy_attempts"))}, command '
            f'{esc(row.get("command_attempts"))}</div>{_problems(row)}</div>')


def _side_by_side(c: Comparison, own_title: str, other_title: str, thumbs: dict[str, Thumb]) -> str:
    if not c.frames:
        return '<p class="muted">No disagreement among the frames compared.</p>'
    return "".join(f'<div class="pair" data-key="{esc(own["key"])}">{_thumb_html(own, thumbs)}'
                   f'{_side(own, own_title, theirs, key=own["key"])}{_side(other, other_title, theirs)}</div>'
                   for own, other, theirs in c.frames)


# -- the page ---------------------------------------------------------------------------------------------


def _set_section(s: SetSection, data: ReportData, thumbs: dict[str, Thumb]) -> str:
    a = s.stats
    sid = a["id"]
    gid = f"g-{sid}"
    ident = _kv([
        ("model", esc(a.get("model_id"))), ("backend", esc(a.get("backend"))), ("command mode", esc(a.get("command_mode"))),
        ("strategy prompt", f'{esc(a.get("strategy_prompt_id"))} <code>sha256 {esc(a.get("strategy_prompt_sha256"))}</code>'),
        ("command prompt", f'{esc(a.get("command_prompt_id"))} <code>sha256 {esc(a.get("command_prompt_sha256"))}</code>'),
        ("encoder", esc(a.get("encoder_id"))),
        ("stored rows", f'{a["stored_rows"]} in {a.get("shards")} shard(s) (shadowed ones included)'),
    ])
    figs = "".join([
        _figure("current rows", str(a["rows"]), "rows"),
        _figure("strategy valid", pct(a["strategy_valid"]), "strategy_valid"),
        _figure("command valid", pct(a["command_valid"]), "command_valid"),
        _figure("both valid", pct(a["both_valid"]), "both_valid"),
        _figure("strategy valid first try", pct(a["strategy_first_try"]), "strategy_first_try"),
        _figure("command valid first try", pct(a["command_first_try"]), "command_first_try"),
        _figure("frames with data errors", str(a["errors"]), "errors", bad=bool(a["errors"])),
    ])
    attempts = "".join(
        f'<div class="chart" data-attempts="{esc(col)}"><h4>{esc(col)} ({esc(h["prompt"])})</h4>'
        + _bars(h["histogram"], cls="attempts", gallery=None, field_name=col) + "</div>"
        for col, h in a["attempts"].items())
    charts = "".join(f'<div class="chart {cat}" data-category="{cat}"><h4>{cat}</h4>'
                     + _bars(a["commands"][cat], cls=cat, gallery=gid, field_name=cat) + "</div>"
                     for cat in CATEGORIES)
    where = data.options.get("where")
    drawn = (f'{len(s.gallery)} of {s.gallery_matching} frames{" matching " + esc(where) if where else ""}, '
             f'drawn with seed {data.options["seed"]}')
    cards = "".join(_card(r, thumbs, s.refdiff.get(r["key"]), s.reviewed.get(r["key"])) for r in s.gallery)
    ref = ""
    if s.reference is not None:
        c = s.reference
        ref = (f'<h3>Against the reference</h3><p class="muted">{c.with_reference} frames have a reference; '
               f'{c.disagreements} disagreements in {c.disagreeing_keys} frames; rows of each matrix are the '
               f'reference, columns this set.</p>{_comparison_figures(c, "reference", "annotation")}'
               f'<h4>Frames that disagree with the reference ({len(c.frames)} of {c.disagreeing_keys})</h4>'
               + _side_by_side(c, "this set", "reference", thumbs))
    return (f'<section class="block set" id="set-{esc(sid)}" data-set="{esc(sid)}"><h2>Annotation set <code>{esc(sid)}</code>'
            f' · {esc(a.get("model_id"))}</h2><div class="head">{ident}<div class="figures">{figs}</div></div>'
            f'<h3>Attempts per frame</h3><div class="charts">{attempts}</div>'
            f'<h3>Commands (click a bar to filter the gallery)</h3><div class="charts">{charts}</div>'
            f'<h3>Runs</h3>{_runs_table(s.runs)}'
            f'<h3>Most frequent failures</h3><div class="failures">{_failures(s)}</div>{ref}'
            f'{_quality_section(s, thumbs)}'
            f'<h3>Gallery</h3><p class="muted" data-gallery-drawn>{drawn}</p>{_filters(gid, s.reference is not None, bool(s.reviewed))}'
            f'<div class="gallery" id="{gid}">{cards}</div></section>')


def _quality_section(s: SetSection, thumbs: dict[str, Thumb]) -> str:
    """A set's "Text quality": health, contradictions, flicker and grounding figures, then example cards."""
    q = s.quality
    if q is None:
        return ""
    figs, notes = [], []
    h = q.health
    if h is not None:
        c, t = h.collapse, h.truncated
        figs += [_figure("empty or placeholder", str(h.empty + h.placeholder + h.prompt_copy), "q_empty",
                         bad=bool(h.empty + h.placeholder + h.prompt_copy)),
                 _figure("generation loops", str(h.loops), "q_loops", bad=bool(h.loops)),
                 _figure("cut by max_new_tokens", str(t["final"]), "q_cut", bad=bool(t["final"])),
                 _figure("median words", f'{h.length["median"]:.0f}' if c["frames_with_text"] else "n/a", "q_words"),
                 _figure("distinct strategies", str(c["distinct"]), "q_distinct"),
                 _figure("top-10 strategies cover", pct(c["top10_share"]), "q_top10"),
                 _figure(f"near-duplicates (cos >= {c['near_threshold']})", pct(c["near_duplicate_share"]), "q_near")]
        if t["unknown"]:
            notes.append(f"{t['unknown']} frame(s) have no finish reason (a backend that does not say, or rows "
                         "written before schema 2)")
    k = q.contradictions
    if k is not None:
        figs += [_figure(f"{cat} contradicts strategy", f'{pct(v["rate"])} ({v["contradicting"]}/{v["read"]})',
                         f"q_contra_{cat}", bad=bool(v["contradicting"])) for cat, v in k.categories.items() if v["read"]]
    g = q.grounding
    if g is not None:
        figs += [_figure("mention precision", pct(g.mention_precision), "q_precision",
                         bad=bool(g.hallucinations.num_rows)),
                 _figure("closest in-lane object named", pct(g.closest_recall), "q_recall")]
    flicker = ""
    f = q.flicker
    if f is not None:
        rows = "".join(f'<tr><td>{esc(cat)}</td><td>{pct(v["change_rate"])}</td><td>{pct(v.get("reference_change_rate"))}</td>'
                       f'<td>{pct(v["aba_rate"])}</td><td>{pct(v.get("reference_aba_rate"))}</td></tr>'
                       for cat, v in f.categories.items() if v["pairs"])
        flicker = (f'<h4>Flicker ({f.ordered} frames in {f.scenes} scenes)</h4><table class="runs"><tr><th>category</th>'
                   f'<th>changes</th><th>reference changes</th><th>A→B→A</th><th>reference A→B→A</th></tr>{rows}</table>'
                   if rows else "")
        if not rows:
            notes.append(f"flicker: no two frames of a scene follow each other ({f.ordered} frames in {f.scenes} scenes)")
    for name, why in q.skipped.items():
        notes.append(f"{name}: not computed ({why})")
    cards = "".join(f'<div class="card quality" data-key="{esc(row["key"])}" data-kind="{esc(kind)}">'
                    f'{_thumb_html(row, thumbs)}<div class="body"><div class="key">{esc(row["key"])}</div>'
                    f'<div class="err">{esc(why)}</div>{_chips(row)}{_strategy(row)}{_answers(row)}</div></div>'
                    for kind, why, row in s.quality_cards)
    return (f'<h3>Text quality</h3><p class="muted">What the strategy text says and whether the commands and the '
            f'boxes agree with it (docs/quality.md explains every figure and its thresholds).</p>'
            f'<div class="figures">{"".join(figs)}</div>{flicker}'
            + (f'<ul class="muted">{"".join(f"<li>{esc(n)}</li>" for n in notes)}</ul>' if notes else "")
            + (f'<h4>Examples</h4><div class="gallery">{cards}</div>' if cards else
               '<p class="muted">No frame flagged.</p>'))


def _blind_section(b: dict[str, Any], thumbs: dict[str, Thumb]) -> str:
    """A blank-image set beside its seeing twin: what the image earns, per category, and frames side by side."""
    rows = "".join(
        f'<tr><td>{esc(cat)}</td><td>{v["frames"]}</td><td>{pct(v.get("agreement"))}</td>'
        f'<td>{pct(v.get("blind_agreement"))}</td><td>{pct(v.get("image_share"))}</td><td>{pct(v["same_answer"])}</td></tr>'
        for cat, v in b["categories"].items() if v["frames"])
    frames = "".join(f'<div class="pair" data-key="{esc(own["key"])}">{_thumb_html(own, thumbs)}'
                     f'{_side(own, "with the image", {}, key=own["key"])}{_side(blind, "blank image", {})}</div>'
                     for own, blind in b.get("frames", []))
    return (f'<section class="block blind" data-blind="{esc(b["set"])} {esc(b["blind_set"])}"><h2>Blind baseline: set '
            f'<code>{esc(b["set"])}</code> beside its blank-image twin <code>{esc(b["blind_set"])}</code></h2>'
            f'<p class="muted">Same model and prompts, a mid-grey image of the frame\'s size instead of the frame. '
            f'What the blind set still gets right comes from the prompt and the data\'s priors; the image earns the '
            f'rest (docs/quality.md, "The blind baseline").</p><table class="runs"><tr><th>category</th><th>frames</th>'
            f'<th>agreement with the image</th><th>without</th><th>share the image earns</th><th>same answer</th></tr>'
            f'{rows}</table><h3>Frames side by side</h3>{frames or "<p class=muted>No frame both sets hold.</p>"}</section>')


def _pair_section(c: Comparison, a: str, thumbs: dict[str, Thumb]) -> str:
    b = c.against
    return (f'<section class="block pair-section" data-pair="{esc(a)} {esc(b)}"><h2>Set <code>{esc(a)}</code> against set '
            f'<code>{esc(b)}</code></h2><p class="muted">{c.with_reference} frames in both sets; '
            f'{c.disagreements} disagreements in {c.disagreeing_keys} frames (frames valid in both); rows of each matrix '
            f'are set {esc(b)}, columns set {esc(a)}.</p>{_comparison_figures(c, b, a)}'
            f'<h3>Frames where they disagree ({len(c.frames)} of {c.disagreeing_keys}, drawn by seed)</h3>'
            + _side_by_side(c, f"set {a}", f"set {b}", thumbs) + "</section>")


_STRATUM_TEXT = {"disagrees": "differs from the reference", "agrees": "agrees with the reference",
                 "no_reference": "no reference"}


def _review_field(i: int, name: str, answer: str | None, ref: str | None) -> str:
    shown = answer if answer is not None else ("(no valid strategy)" if name == "strategy" else INVALID)
    extra = ""
    if name in OPTIONS:
        opts = "".join(f'<option value="{esc(o)}">{esc(o)}</option>' for o in OPTIONS[name] if o != answer)
        extra = f'<label>should be (c) <select tabindex="-1"><option value="">not given</option>{opts}</select></label>'
    return (f'<div class="rfield" data-field="{esc(name)}" data-verdict=""><span class="num">{i}</span>'
            f'<span class="name">{esc(name)}</span><span class="ans">{esc(shown)}</span><span class="verdict"></span>'
            + (f'<span class="refv">reference: {esc(ref)}</span>' if ref is not None and ref != answer else "")
            + f'<div class="extra">{extra}<input class="note" type="text" tabindex="-1" placeholder="note (e)" '
            f'maxlength="2000" autocomplete="off"></div></div>')


def _review_card(i: int, card: Any, row: dict[str, Any], ref: dict[str, str], thumbs: dict[str, Thumb],
                 model: str | None) -> str:
    answers = _review_answers(row)
    fields = "".join(_review_field(n, f, answers[f], ref.get(f)) for n, f in enumerate(FIELDS, 1))
    return (f'<div class="rcard" data-i="{i}" data-key="{esc(card.key)}" data-set="{esc(card.annotation_set)}" '
            f'data-stratum="{esc(card.stratum)}">{_thumb_html(row, thumbs)}<div class="rbody">'
            f'<div class="key">{esc(card.key)}</div><div class="meta">set <code>{esc(card.annotation_set)}</code> '
            f'({esc(model)}) · '
            f'<span class="stratum {esc(card.stratum)}">{esc(_STRATUM_TEXT.get(card.stratum, card.stratum))}</span></div>'
            f'<div class="rfields">{fields}</div>{_problems(row)}{_answers(row)}</div></div>')


def _review_answers(row: dict[str, Any]) -> dict[str, str | None]:
    """The answers a reviewer judges (null: no valid one), as the download names them."""
    valid = bool(row.get("command_valid"))
    return {**{c: row.get(c) if valid else None for c in CATEGORIES}, "strategy": row.get("strategy_text")}


_REVIEW_KEYS = ("<kbd>1</kbd>-<kbd>5</kbd> field · <kbd>y</kbd> right · <kbd>n</kbd> wrong · <kbd>u</kbd> unsure "
                "(y and u move on to the next field) · <kbd>c</kbd> what it should be · <kbd>e</kbd> note "
                "(<kbd>Enter</kbd> back) · <kbd>Backspace</kbd> clear · <kbd>&larr;</kbd> <kbd>&rarr;</kbd> frame · "
                "<kbd>&uarr;</kbd> <kbd>&darr;</kbd> field · <kbd>d</kbd> download · <kbd>Esc</kbd> leave")


def _review_section(r: ReviewPage, thumbs: dict[str, Thumb]) -> str:
    strata = "; ".join(f'set <code>{esc(sid)}</code>: ' + ", ".join(
        f'{v["drawn"]} of {v["frames"]} that {esc(_STRATUM_TEXT[x]).replace("differs", "differ").replace("agrees", "agree")}'
        for x, v in per.items()) for sid, per in r.sample.strata.items())
    cards = "".join(_review_card(i, c, row, r.reference.get(c.key, {}), thumbs, r.models.get(c.annotation_set))
                    for i, (c, row) in enumerate(zip(r.sample.cards, r.rows)))
    return (f'<section class="block review" id="review" tabindex="-1"><h2>Review</h2>'
            f'<p class="muted">{len(r.sample.cards)} frames to judge, drawn with seed {r.sample.seed} and stratified '
            f'by set and by the reference ({strata or "none"}). Judge each command and the strategy as right, wrong '
            'or unsure; the work stays in this browser until you download it, and <code>realad eval STORE --human '
            'FILE</code> scores it.</p><button type="button" class="review-start">Start reviewing (r)</button>'
            '<div class="review-bar"><label>reviewer <input id="review-name" type="text" autocomplete="off" '
            'maxlength="100" placeholder="your name, then Enter"></label><div class="progress"><div class="progress-fill">'
            '</div></div><span class="progress-text"></span><button type="button" class="review-download">'
            'Download reviews (d)</button><button type="button" class="review-exit">Leave review (Esc)</button></div>'
            f'<p class="review-help">{_REVIEW_KEYS}</p><p class="review-msg" role="status"></p>'
            f'<div class="deck">{cards}</div><div class="review-nav"><button type="button" class="review-prev" '
            'tabindex="-1">&larr; previous</button><span class="review-pos"></span><button type="button" '
            'class="review-next" tabindex="-1">next &rarr;</button></div></section>')


def _review_data(r: ReviewPage) -> dict[str, Any]:
    """What the script needs to write the review file (annotate.review.fileformat)."""
    return {"format": FORMAT, "version": VERSION, "page": r.page, "store": r.store, "fields": list(FIELDS),
            "cards": [{"key": c.key, "annotation_set": c.annotation_set, "answers": _review_answers(row)}
                      for c, row in zip(r.sample.cards, r.rows)]}


def _reference_text(info: dict[str, Any]) -> str:
    """The reference's plain facts (path or root, source, version, ...); rule tables stay in realad eval --json."""
    return esc(", ".join(f"{k} {v}" for k, v in info.items() if isinstance(v, (str, int, float)) and v != ""))


def render(data: ReportData) -> Page:
    """The page, with every image it shows embedded."""
    paths = [r["image_path"] for s in data.sets for r in s.gallery]
    for s in data.sets:
        if s.reference is not None:
            paths += [own["image_path"] for own, _, _ in s.reference.frames]
    paths += [own["image_path"] for c in data.pairs for own, _, _ in c.frames]
    paths += [row["image_path"] for s in data.sets for _, _, row in s.quality_cards]
    paths += [own["image_path"] for b in data.blind for own, _ in b.get("frames", [])]
    thumbs = thumbnails(paths)
    review_thumbs = (thumbnails([r["image_path"] for r in data.review.rows], width=REVIEW_WIDTH, prefix="r")
                     if data.review is not None else {})
    missing = {p: t.error for p, t in [*thumbs.items(), *review_thumbs.items()] if t.css_class is None}
    notes = list(data.notes)
    if missing:
        first = next(iter(missing.values()))
        notes.append(f"{len(missing)} of {len(thumbs)} images could not be shown (placeholders in the gallery); "
                     f"first: {first}")
    st = data.stats

    css = (_HERE / "report.css").read_text() + page_asset("review.css")
    js = (_HERE / "report.js").read_text()
    if data.review is not None:  # still one script, whose hash the content-security policy names
        js += "\n" + page_asset("review.js")
    image_css = "".join(f'.{t.css_class}{{background-image:url("data:image/jpeg;base64,{t.data}")}}\n'
                        for t in [*thumbs.values(), *review_thumbs.values()] if t.css_class)
    toc = ('<a href="#review">Review</a>' if data.review is not None else "") + "".join(f'<a href="#set-{esc(s.stats["id"])}">{esc(s.stats["id"])} ({esc(s.stats.get("model_id"))})</a>'
                  for s in data.sets)
    opts = data.options
    summary = _kv([
        ("store", f'<code>{esc(st["store"])}</code>'),
        ("rows", f'<span data-stat="store_rows">{st["rows"]}</span> (<span data-stat="shadowed">{st["shadowed"]}</span> '
                 f'shadowed by newer rows), <span data-stat="keys">{st["keys"]}</span> keys, '
                 f'{len(st["annotation_sets"])} annotation set(s)'),
        ("embedding", f'{st["embedding_dim"]}-d by {esc(st["encoder_id"])}, schema v{esc(st["schema_version"])}'),
        ("shards", f'{st["shards"]["count"]} ({st["shards"]["bytes"] / 1e6:.1f} MB)'),
        ("this report", f'sets {esc(", ".join(opts["sets"]) or "(none)")}; gallery sample {opts["sample"]} per set, '
                        f'seed {opts["seed"]}' + (f', where <code>{esc(opts["where"])}</code>' if opts["where"] else "")),
    ] + ([("reference", _reference_text(data.reference_info))] if data.reference_info else []))
    notes_html = ("<div class=\"notes\"><strong>Notes</strong><ul>" + "".join(f"<li>{esc(n)}</li>" for n in notes) + "</ul></div>"
                  if notes else "")
    body = "".join(_set_section(s, data, thumbs) for s in data.sets)
    if not data.sets:
        body = '<section class="block"><p>The store holds no annotations yet.</p></section>'
    body += "".join(_blind_section(b, thumbs) for b in data.blind)
    body += "".join(_pair_section(c, a, thumbs) for c, a in zip(data.pairs, data.pair_of))
    review, review_json = "", ""
    if data.review is not None:
        review = _review_section(data.review, review_thumbs)
        review_json = (f'<script type="application/json" id="realad-review-data">{script_json(_review_data(data.review))}'
                       "</script>")
    embedded = script_json({"stats": st, "options": opts, "notes": notes})
    page = (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        "<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; img-src data:; "
        f"style-src 'unsafe-inline'; script-src '{_script_hash(js)}'\">"
        f'<title>realad report: {esc(st["store"])}</title><style>{css}\n{image_css}</style></head><body>'
        f'<header class="top"><h1>realad report</h1><div class="sub"><code>{esc(st["store"])}</code> · '
        f'{st["rows"]} rows · {st["keys"]} keys · {len(st["annotation_sets"])} annotation set(s)</div></header>'
        f'<nav class="toc">{toc}</nav><main>{notes_html}{review}<section class="block"><h2>Store</h2>{summary}</section>'
        f'{body}</main><script type="application/json" id="realad-report-data">{embedded}</script>{review_json}'
        f'<script>{js}</script></body></html>\n')
    images = sum(1 for t in [*thumbs.values(), *review_thumbs.values()] if t.css_class)
    return Page(page, images, len(missing), notes)
