"""``realad report``: one self-contained HTML page to look at a store.

:mod:`annotate.report.collect` gathers what the page shows (its queries), into the data classes of
:mod:`annotate.report.data`; :mod:`annotate.report.html` renders them (with ``report.css`` and
``report.js``, package files); :func:`write_report` does both and writes the page.
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from annotate.report.collect import ReportError, collect_report  # noqa: F401 - re-exported
from annotate.report.data import DEFAULT_PAIRS, DEFAULT_SAMPLE, ReportResult
from annotate.report.html import render
from store.outputs import write_output
from store.reader import Store


def write_report(st: Store, out: str | os.PathLike, **options: Any) -> ReportResult:
    """Collect, render and atomically write the page to ``out`` (options as :func:`collect_report`)."""
    t0 = time.perf_counter()
    data = collect_report(st, **options)
    page = render(data)
    text = page.html.encode()
    write_output(out, lambda fh: fh.write(text), "--out", [str(st.root)])
    return ReportResult(Path(out), len(text), sum(len(s.gallery) for s in data.sets), page.images,
                        page.missing_images, time.perf_counter() - t0, data.notes + page.notes,
                        len(data.review.rows) if data.review is not None else 0)


__all__ = ["DEFAULT_PAIRS", "DEFAULT_SAMPLE", "ReportError", "ReportResult", "collect_report", "write_report"]
