"""docs/planner.md's "The modules" section, run: its Python blocks as written, its parameter counts recomputed."""
import contextlib
import io
import re
from pathlib import Path

import pytest
import torch

from planner import ReALADHead

DOC = (Path(__file__).resolve().parents[2] / "docs" / "planner.md").read_text()
SECTION = DOC.split("\n## The modules\n", 1)[1].split("\n## ", 1)[0]
BLOCKS = re.findall(r"```python\n(.*?)```", SECTION, flags=re.S)


def test_the_section_has_its_examples():
    assert len(BLOCKS) == 2


@pytest.mark.parametrize("block", range(len(BLOCKS)))
def test_python_blocks_run_and_print_what_their_comments_say(block):
    torch.manual_seed(0)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(BLOCKS[block], f"docs/planner.md block {block}", "exec"), {})
    printed = out.getvalue()
    for comment in re.findall(r"print\(.*?\)\s+# (.+)", BLOCKS[block]):
        expected = comment.split(":")[0].strip()
        assert expected in printed, (expected, printed)


def _count(text: str) -> list[int]:
    return [int(n.replace(",", "")) for n in re.findall(r"\d[\d,]*\d", text)]


def test_parameter_counts_are_the_default_heads():
    head = ReALADHead()
    n = {name: sum(p.numel() for p in head.get_submodule(name).parameters()) for name in (
        "sri.adapter", "sri.gt_encoder", "tri", "decoder.coarse_current", "decoder.coarse_future",
        "decoder.fine_current", "decoder.fine_future", "decoder.coarse_stream", "decoder.fine_stream")}
    rows = dict(re.findall(r"^\| (.+?) \| ([\d,/ ]+) \|$", SECTION, flags=re.M))
    assert _count(rows["SRI: strategy adapter"]) == [n["sri.adapter"]]
    assert _count(rows["SRI: GT trajectory encoder"]) == [n["sri.gt_encoder"]]
    assert _count(rows["TRI: four 3 x 8 embedding matrices"]) == [n["tri"]]
    assert _count(rows["HTD: coarse current / future distribution"]) == [n["decoder.coarse_current"],
                                                                         n["decoder.coarse_future"]]
    assert _count(rows["HTD: fine current / future distribution"]) == [n["decoder.fine_current"],
                                                                       n["decoder.fine_future"]]
    assert _count(rows["HTD: coarse / fine stream (GRU + MLP)"]) == [n["decoder.coarse_stream"],
                                                                     n["decoder.fine_stream"]]
    total = sum(p.numel() for p in head.parameters())
    assert f"{total:,} in all" in SECTION
    assert f"({n['decoder.coarse_future'] + n['decoder.fine_future']:,})" in SECTION
    rows_text = SECTION.split("The Table 3 rows with these sizes:", 1)[1]
    for row, (sri, tri, htd) in enumerate([(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1),
                                           (0, 1, 1), (1, 1, 1)]):
        count = sum(p.numel() for p in ReALADHead(use_sri=bool(sri), use_tri=bool(tri), use_htd=bool(htd)).parameters())
        assert re.search(rf"\b{row} \([^)]*\) {count:,}", rows_text), (row, count)
