"""``realad report``: one self-contained HTML page to look at a store.

:mod:`annotate.report.collect` gathers what the page shows (its queries and data classes);
:mod:`annotate.report.html` renders it (with ``report.css`` and ``report.js``, package files).
"""
from annotate.report.collect import DEFAULT_PAIRS, DEFAULT_SAMPLE, collect_report, write_report

__all__ = ["DEFAULT_PAIRS", "DEFAULT_SAMPLE", "collect_report", "write_report"]
