"""docs/quality.md, its demo part run as written: `realad demo`, then the block the document says this test
runs (the blank-image run and the eval against it), in the folder where the demo was made; the demo's
figures the document quotes are what they print."""
from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # the demo model over 24 generated frames, twice
DOC = Path(__file__).resolve().parents[2] / "docs" / "quality.md"
ENV = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")


def realad(line: str, cwd: Path) -> subprocess.CompletedProcess:
    argv = shlex.split(line)
    return subprocess.run([sys.executable, "-m", "annotate.cli", *argv[1:]], capture_output=True, text=True, cwd=cwd,
                          env=ENV, timeout=1200)


def test_the_demo_figures_of_docs_quality_md_are_what_the_demo_gives(tmp_path):
    text = DOC.read_text()
    block = text.split("<!-- run by tests/docs/test_quality_doc.py -->\n```bash\n")[1].split("```")[0]
    lines = [" ".join(ln.split()) for ln in block.splitlines() if ln.startswith("realad ")]
    assert [ln.split()[1] for ln in lines] == ["annotate", "eval"]
    demo = realad("realad demo --out realad-demo --quiet", tmp_path)
    assert demo.returncode == 0, demo.stderr[-2000:]
    printed = demo.stdout
    for line in lines:
        res = realad(line, tmp_path)
        assert res.returncode == 0, f"{line}\n{res.stderr[-2000:]}"
        printed += res.stdout
    shown = text.split("<!-- quality:demo -->\n```text\n")[1].split("```")[0]
    missing = [ln for ln in shown.splitlines() if ln.strip() and ln not in printed]
    assert not missing, "the document quotes lines the demo did not print:\n" + "\n".join(missing)
    assert re.search(r"blind baseline: set \w+ against its blank-image twin \w+", printed)
