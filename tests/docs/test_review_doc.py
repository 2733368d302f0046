"""docs/quality.md's "Human review" section, run as a user would: the demo, the review page, two reviewers
at it (keyboard only, in Debian's Chromium), then every `realad` line and the Python block of the
section (the blocks marked as run by this file), in order, in the folder where the demo was made; the
eval output the section shows is what the lines print."""
from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from review_rows import Reviewer

pytestmark = [pytest.mark.slow, pytest.mark.browser]
DOC = Path(__file__).resolve().parents[2] / "docs" / "quality.md"
MARK = "<!-- run by tests/docs/test_review_doc.py -->\n"
ENV = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")


def section(text: str) -> str:
    """The document's "Human review" section: from its heading to the next of the same level."""
    part = text.split("\n## Human review", 1)[1]
    return part.split("\n## ", 1)[0]


def bash_lines(text: str) -> list[str]:
    """The `realad` lines of the section's bash blocks marked as run here, in order."""
    blocks = re.findall(re.escape(MARK) + r"```bash\n(.*?)```", text, flags=re.S)
    return [" ".join(line.split()) for b in blocks for line in b.splitlines() if line.startswith("realad ")]


def realad(line: str, cwd: Path) -> subprocess.CompletedProcess:
    argv = shlex.split(line)
    return subprocess.run([sys.executable, "-m", "annotate.cli", *argv[1:]], capture_output=True, text=True, cwd=cwd,
                          env=ENV, timeout=600)


def review(browser, page: Path, name: str, steps: list[str | tuple[str]], out: Path) -> Path:
    """Keys pressed in review mode (a 1-tuple: text typed), then the download saved as ``out``."""
    r = Reviewer(browser, page)
    try:
        r.keys("r")
        r.page.keyboard.type(name)
        r.keys("Enter")
        for step in steps:
            r.page.keyboard.type(step[0]) if isinstance(step, tuple) else r.keys(step)
        return r.download(out)
    finally:
        r.close()


def test_the_human_review_loop_of_docs_quality_md_runs_as_written(browser, tmp_path):
    text = section(DOC.read_text())
    lines = bash_lines(text)
    assert [ln.split()[1] for ln in lines] == ["report", "eval", "store", "query", "report"]
    demo = realad("realad demo --out realad-demo --frames 12 --quiet", tmp_path)
    assert demo.returncode == 0, demo.stderr[-2000:]
    assert "with a review mode (press r in it) of 12 frames" in demo.stdout
    first = realad(lines[0], tmp_path)
    assert first.returncode == 0 and "12 frames to review" in first.stdout, first.stderr
    page = tmp_path / "review.html"
    # ana: frame 1 all right; frame 2: speed wrong, corrected, with a note. ben: frame 1 all right; frame 2:
    # the strategy unsure. Only frame 1 is accepted (every verdict on it right).
    review(browser, page, "ana", ["y"] * 5 + ["ArrowRight", "y", "y", "n", "c", "e", ("slows for the cyclist",),
                                              "Enter", "4", "y", "y"], tmp_path / "reviews-ana.json")
    review(browser, page, "ben", ["y"] * 5 + ["ArrowRight"] + ["y"] * 4 + ["u"], tmp_path / "reviews-ben.json")
    outputs = []
    for line in lines[1:]:
        res = realad(line, tmp_path)
        assert res.returncode == 0, f"{line}\n{res.stderr[-2000:]}"
        assert res.stdout.strip(), line
        outputs.append(res.stdout)
    # the eval output the document shows is this run's (its reference path aside)
    shown = text.split("<!-- review:eval -->\n```text\n")[1].split("```")[0]
    printed = re.sub(r"against the reference from \S+", "against the reference from ROOT", outputs[0])
    assert shown.strip() in printed, printed
    assert "2 frame(s) reviewed, 1 accepted" in outputs[1]
    assert (tmp_path / "report.html").is_file()
    code = re.findall(re.escape(MARK) + r"```python\n(.*?)```", text, flags=re.S)
    assert len(code) == 1
    res = subprocess.run([sys.executable, "-c", code[0]], capture_output=True, text=True, cwd=tmp_path, env=ENV,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip() == "1 of 12 frames a reviewer accepted"
