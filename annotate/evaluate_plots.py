"""PNG pictures of an :class:`annotate.evaluate.EvalReport`: confusion matrices and a bar chart per set.

Drawn with matplotlib's object API on the Agg canvas (no pyplot, so no global backend is switched
and nothing needs a display). matplotlib is an optional extra: ``pip install -e ".[plots]"``.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from schemas.errors import RealadError
from store.outputs import write_output

if TYPE_CHECKING:
    from annotate.evaluate import EvalReport, SetReport

PLOTS_EXTRA = 'pip install -e ".[plots]"'


class PlotsUnavailable(RealadError, ImportError):
    """matplotlib is not installed; the message names the install command."""


def _figure(width: float, height: float):
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise PlotsUnavailable(f"--plots needs matplotlib, which is not installed: {PLOTS_EXTRA}") from exc
    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    write_output(path, lambda fh: fig.savefig(fh, format="png"), "--plots")
    return path


def _confusion_png(s: SetReport, category: str, rows_are: str, path: Path) -> Path:
    f = s.categories[category].figures
    c = f.confusion
    fig = _figure(6.4, 5.2)
    ax = fig.add_subplot(1, 1, 1)
    share = c / np.maximum(c.sum(axis=1, keepdims=True), 1)  # colour: share of the reference row
    image = ax.imshow(share, cmap="Blues", vmin=0.0, vmax=1.0)
    for i in range(c.shape[0]):
        for j in range(c.shape[1]):
            ax.text(j, i, str(int(c[i, j])), ha="center", va="center",
                    color="white" if share[i, j] > 0.6 else "black", fontsize=11)
    ticks = np.arange(len(f.labels))
    ax.set_xticks(ticks, [x.replace("_", "\n") for x in f.labels], fontsize=8)
    ax.set_yticks(ticks, [x.replace("_", "\n") for x in f.labels], fontsize=8)
    ax.set_xlabel("annotation")
    ax.set_ylabel(rows_are)
    kappa = "n/a" if f.kappa is None else f"{f.kappa:.3f}"
    ax.set_title(f"{category}: agreement {100 * (f.agreement or 0):.1f}%, kappa {kappa}, n={f.compared}\n"
                 f"set {s.set_id}", fontsize=9)
    fig.colorbar(image, ax=ax, label=f"share of the {rows_are} row")
    fig.tight_layout()
    return _save(fig, path)


def _bars_png(s: SetReport, path: Path) -> Path:
    cats = [c for c, r in s.categories.items() if r.compared]
    series = [("agreement (95% CI)", [s.categories[c].figures.agreement for c in cats]),
              ("majority baseline", [s.categories[c].figures.majority_baseline for c in cats]),
              ("macro-F1", [s.categories[c].figures.macro_f1 for c in cats]),
              ("Cohen's kappa", [s.categories[c].figures.kappa for c in cats])]
    fig = _figure(7.2, 4.4)
    ax = fig.add_subplot(1, 1, 1)
    x = np.arange(len(cats))
    width = 0.8 / len(series)
    for k, (name, values) in enumerate(series):
        offsets = x + (k - (len(series) - 1) / 2) * width
        errors = None
        if k == 0:  # agreement: the 95% Wilson interval
            cis = [s.categories[c].figures.agreement_ci95 for c in cats]
            errors = np.clip([[v - lo, hi - v] for v, (lo, hi) in zip(values, cis)], 0, None).T if cats else None
        ax.bar(offsets, [np.nan if v is None else v for v in values], width, label=name, yerr=errors, capsize=3)
        for xo, v in zip(offsets, values):
            if v is None:  # e.g. kappa where both sides use one option only
                ax.text(xo, 0.02, "n/a", ha="center", va="bottom", fontsize=7, rotation=90)
    ax.set_xticks(x, [f"{c}\nn={s.categories[c].compared}" for c in cats])
    low = min([0.0] + [v for _, vs in series for v in vs if v is not None])
    ax.set_ylim(low, 1.0)
    ax.axhline(0.0, color="black", linewidth=0.6)
    ax.set_ylabel("figure (1 = perfect)")
    ax.set_title(f"set {s.set_id} ({s.info.get('model_id')}, {s.info.get('command_mode')})", fontsize=9, pad=24)
    ax.legend(fontsize=8, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=len(series), frameon=False)
    fig.tight_layout()
    return _save(fig, path)


def write_plots(report: EvalReport, out_dir: str | os.PathLike) -> list[Path]:
    """Write ``<set>_<category>_confusion.png`` per compared category and ``<set>_categories.png``
    per set into ``out_dir`` (created; ``<set>_vs_<other set>_...`` for ``--against-set``); returns
    the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    against = report.reference.get("kind") == "annotation_set"
    rows_are = "other set" if against else "reference"
    written = []
    for s in report.sets:
        name = f"{s.set_id}_vs_{report.reference['annotation_set']}" if against else s.set_id
        for cat, r in s.categories.items():
            if r.compared:
                written.append(_confusion_png(s, cat, rows_are, out / f"{name}_{cat}_confusion.png"))
        if s.categories:  # a set with no agreement figures (no reference) has no chart to draw
            written.append(_bars_png(s, out / f"{name}_categories.png"))
    return written
