"""Review mode in `realad report --review N`, in a real headless Chromium (Debian's, driven by playwright):
two reviewers judge cards with the keyboard only, the work survives a reload and a closed tab, the
download is a review file the strict reader takes, and `realad eval --human` on the two files gives the
figures computed here by hand (Wilson intervals and Cohen's kappa from their formulas). Injected text in
a note stays text; reviewed cards are marked once the store keeps the verdicts.

Run as a script, it writes the docs' picture of review mode from a store:
``PYTHONPATH=tests/fixtures python tests/annotate/test_review_page.py STORE docs/review.png [realad report options]``
(the demo store ``realad-demo/store`` with ``--reference-root realad-demo/nuscenes --source nuscenes
--version v1.0-mini``).
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pyarrow as pa
import pytest
from browser_fixtures import ARGS, CHROMIUM, Opened
from review_rows import SID_A, Reviewer, answer, build_store, reference_rows
from typer.testing import CliRunner

from annotate.cli import app
from annotate.review import read_review_file
from schemas import OPTIONS
from store.references import add_reference
from store.reviews import FIELDS

pytestmark = [pytest.mark.slow, pytest.mark.browser]
runner = CliRunner()
Z = 1.959963984540054
NOTE = '<img src=x onerror="window.__pwned = 1"></script><script>window.__pwned = 2</script> & "quoted"'


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    base = tmp_path_factory.mktemp("review-page")
    root = build_store(base / "store", base / "images")
    add_reference(root, pa.Table.from_pylist(reference_rows()))
    return root


@pytest.fixture(scope="module")
def page_file(store, tmp_path_factory):
    out = tmp_path_factory.mktemp("review-html") / "review.html"
    res = runner.invoke(app, ["report", str(store), "--out", str(out), "--review", "6", "--seed", "1", "--sample", "8"])
    assert res.exit_code == 0, res.output
    assert "6 frames to review" in res.output
    return out


def wilson(k: int, n: int) -> list[float]:
    p = k / n
    centre = (p + Z * Z / (2 * n)) / (1 + Z * Z / n)
    half = Z / (1 + Z * Z / n) * math.sqrt(p * (1 - p) / n + Z * Z / (4 * n * n))
    return [max(0.0, centre - half), min(1.0, centre + half)]


def kappa(a: list[str], b: list[str]) -> float | None:
    n = len(a)
    observed = sum(x == y for x, y in zip(a, b)) / n
    chance = sum((a.count(lab) / n) * (b.count(lab) / n) for lab in set(a) | set(b))
    return None if chance == 1 else (observed - chance) / (1 - chance)


def _expected(cards: list[dict], said: list[tuple[int, str, str, str | None, str]]) -> list[dict]:
    """The verdicts a file must hold for what was pressed: (card, field, verdict, corrected, note)."""
    return [{"key": cards[i]["key"], "annotation_set": cards[i]["annotation_set"], "field": f, "verdict": v,
             "corrected": c, "note": n, "annotation": cards[i]["answers"][f]} for i, f, v, c, n in said]


def test_review_by_keyboard_survives_reload_and_eval_human_gives_the_hand_computed_figures(browser, store, page_file,
                                                                                          tmp_path):
    ana = Reviewer(browser, page_file)
    try:
        cards = ana.data()["cards"]
        assert len(cards) == 6 and ana.page.is_hidden(".rcard")  # not in review mode yet
        for c in cards:  # each card shows the store's answer of its set
            salt = "" if c["annotation_set"] == SID_A else "b"
            assert c["answers"] == {f: answer(c["key"], f, salt) for f in FIELDS}
        ana.keys("r")  # review mode: the name field has the focus
        ana.page.keyboard.type("ana")
        ana.keys("Enter")
        ana.keys("y", "y", "y", "y", "y", "ArrowRight")  # frame 1: all right (y moves on to the next field)
        ana.keys("n", "c", "e")  # frame 2: direction wrong, the first other option, then a note
        ana.page.keyboard.type(NOTE)
        ana.keys("Enter", "3", "u", "ArrowRight")  # speed unsure
        ana.keys("2", "n", "5", "y")  # frame 3: lane wrong without a correction, strategy right
        fix = next(o for o in OPTIONS["direction"] if o != cards[1]["answers"]["direction"])
        said_ana = [*[(0, f, "right", None, "") for f in FIELDS], (1, "direction", "wrong", fix, NOTE),
                    (1, "speed", "unsure", None, ""), (2, "lane", "wrong", None, ""), (2, "strategy", "right", None, "")]
        shown = {(i, f): v for i, f, v, _, _ in said_ana}
        assert ana.verdicts_shown() == shown
        progress = "9 of 30 fields judged · 1 of 6 frames complete"
        assert ana.page.text_content(".progress-text") == progress
        width = ana.page.get_attribute(".progress-fill", "style").replace(" ", "")
        assert float(width.removeprefix("width:").removesuffix("%;")) == pytest.approx(100 * 9 / 30)
        ana.page.reload()  # nothing lost
        ana.page.wait_for_selector("#review[data-review-ready='1']")
        assert ana.verdicts_shown() == shown and ana.page.text_content(".progress-text") == progress
        ana.reopen()  # a closed tab loses nothing either
        assert ana.verdicts_shown() == shown and ana.page.input_value("#review-name") == "ana"
        ana.keys("r", "ArrowRight")
        note = ana.page.locator(".rcard[data-i='1'] .rfield[data-field=direction] input.note")
        assert note.input_value() == NOTE  # the note is text in a text field
        assert ana.page.evaluate("window.__pwned") is None
        assert ana.opened.errors == [] and all(u.startswith(("file:", "data:", "blob:")) for u in ana.opened.requests)
        file_ana = ana.download(tmp_path / "ana.json")
    finally:
        ana.close()

    ben = Reviewer(browser, page_file)  # another profile: an empty page
    try:
        assert ben.verdicts_shown() == {}
        ben.keys("r")
        ben.page.keyboard.type("ben")
        ben.keys("Enter", "y", "y", "n", "4", "y", "y", "ArrowRight")  # frame 1: speed wrong, the rest right
        ben.keys("y", "ArrowRight", "2", "y")  # frame 2: direction right; frame 3: lane right
        said_ben = [(0, "direction", "right", None, ""), (0, "lane", "right", None, ""), (0, "speed", "wrong", None, ""),
                    (0, "emergency", "right", None, ""), (0, "strategy", "right", None, ""),
                    (1, "direction", "right", None, ""), (2, "lane", "right", None, "")]
        file_ben = ben.download(tmp_path / "ben.json")
        assert ben.opened.errors == []
    finally:
        ben.close()

    # the downloads are review files the strict reader takes, holding exactly what was pressed
    data = json.loads(file_ana.read_text())
    ident = json.loads(page_file.read_text().split('id="realad-review-data">')[1].split("</script>")[0])
    assert data["store"] == ident["store"] and data["page"] == ident["page"] and data["reviewer"] == "ana"
    for path, said in ((file_ana, said_ana), (file_ben, said_ben)):
        rf = read_review_file(path)
        got = [{k: v for k, v in vars(x).items() if k != "time"} for x in rf.verdicts]
        assert got == _expected(cards, said), path

    # realad eval --human (a real subprocess), against figures computed here from what was pressed
    res = subprocess.run([sys.executable, "-m", "annotate.cli", "eval", str(store), "--human", str(file_ana),
                          "--human", str(file_ben), "--json"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    by = defaultdict(lambda: {"right": 0, "wrong": 0, "unsure": 0})
    for said in (said_ana, said_ben):
        for i, f, v, _, _ in said:
            by[(cards[i]["annotation_set"], f)][v] += 1
    for (sid, f), c in by.items():
        got = out["sets"][sid][f]
        assert (got["right"], got["wrong"], got["unsure"]) == (c["right"], c["wrong"], c["unsure"]), (sid, f)
        n = c["right"] + c["wrong"]
        if n:
            assert got["share_right"] == pytest.approx(c["right"] / n)
            assert got["ci95"] == pytest.approx(wilson(c["right"], n))
    a_by = {(i, f): v for i, f, v, _, _ in said_ana}
    b_by = {(i, f): v for i, f, v, _, _ in said_ben}
    kappas = {a["field"]: a for a in out["agreement"]}
    for f in FIELDS:
        both = sorted(k for k in a_by.keys() & b_by.keys() if k[1] == f)
        if not both:
            assert f not in kappas
            continue
        a, b = [a_by[k] for k in both], [b_by[k] for k in both]
        assert kappas[f]["frames"] == len(both)
        assert kappas[f]["agreement"] == pytest.approx(sum(x == y for x, y in zip(a, b)) / len(both))
        expected = kappa(a, b)
        assert (kappas[f]["kappa"] is None) if expected is None else kappas[f]["kappa"] == pytest.approx(expected)

    # kept with the store: the report marks the reviewed cards, and where= sees the verdicts
    res = runner.invoke(app, ["store", "add-reviews", str(store), str(file_ana), str(file_ben)])
    assert res.exit_code == 0, res.output
    assert "frame(s) reviewed" in res.output
    report = tmp_path / "after.html"
    res = runner.invoke(app, ["report", str(store), "--out", str(report), "--sample", "40"])
    assert res.exit_code == 0, res.output
    opened = Opened(browser, report)
    try:
        for i in range(3):
            c = cards[i]
            card = opened.page.locator(f"#g-{c['annotation_set']} .card[data-key='{c['key']}']")
            assert "reviewed" in card.get_attribute("data-flags").split()
            assert card.locator("[data-reviewed]").text_content().startswith("reviewed: ")
        wrong_keys = {cards[i]["key"] for i in (0, 1, 2)}  # each of the three has a 'wrong' (or mixed) verdict
        marked = opened.page.eval_on_selector_all(".card[data-flags~='judged-wrong']", "els => els.map(e => e.dataset.key)")
        assert set(marked) == wrong_keys
        assert opened.errors == []
    finally:
        opened.close()


def test_the_page_keeps_its_content_security_policy_and_one_script(page_file):
    html = page_file.read_text()
    assert "Content-Security-Policy" in html and "default-src 'none'" in html
    assert html.count("<script>") == 1 and "review-start" in html
    assert NOTE not in html  # nothing typed by a reviewer is ever in the file


def test_a_downloaded_file_cut_short_or_edited_is_one_error_line(browser, store, page_file, tmp_path):
    r = Reviewer(browser, page_file)
    try:
        r.keys("r")
        r.page.keyboard.type("cem")
        r.keys("Enter", "y")
        good = r.download(tmp_path / "cem.json")
    finally:
        r.close()
    text = good.read_text()
    cut = tmp_path / "cut.json"
    cut.write_text(text[: len(text) // 2])
    edited = tmp_path / "edited.json"
    edited.write_text(text.replace('"verdict": "right"', '"verdict": "maybe"'))
    for path, words in ((cut, "cut short"), (edited, "'maybe' is not one of right, wrong, unsure"),
                        (page_file, "not JSON")):
        res = subprocess.run([sys.executable, "-m", "annotate.cli", "eval", str(store), "--human", str(path)],
                             capture_output=True, text=True)
        assert res.returncode == 2 and res.stdout == "", res.stdout
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: {path}: ") and words in lines[0], res.stderr


def screenshot(browser, html: Path, png: Path, reviewer: str = "ana") -> Path:
    """Review mode with a few fields judged: what docs/quality.md shows."""
    context = browser.new_context(viewport={"width": 1400, "height": 860})
    try:
        page = context.new_page()
        page.goto(html.resolve().as_uri())
        page.wait_for_selector("#review[data-review-ready='1']")
        for k in ("r", *reviewer, "Enter", "y", "y", "n", "c"):
            page.keyboard.press(k)
        page.keyboard.press("e")
        page.keyboard.type("slows for the cyclist, not for the light")
        for k in ("Enter", "4", "y", "u"):
            page.keyboard.press(k)
        page.screenshot(path=str(png), full_page=False)
    finally:
        context.close()
    return png


def test_screenshot_of_review_mode(browser, page_file, tmp_path):
    from PIL import Image

    png = screenshot(browser, page_file, tmp_path / "review.png")
    with Image.open(png) as im:
        assert im.size == (1400, 860)
        assert len(im.convert("RGB").resize((140, 86)).getcolors(maxcolors=1 << 16) or []) > 100


if __name__ == "__main__":  # PYTHONPATH=tests/fixtures python tests/annotate/test_review_page.py STORE OUT.png [options]
    from PIL import Image
    from playwright.sync_api import sync_playwright

    store_dir, png_out = Path(sys.argv[1]), Path(sys.argv[2])
    html_out = png_out.with_suffix(".html")
    res = runner.invoke(app, ["report", str(store_dir), "--out", str(html_out), "--review", "12", *sys.argv[3:]])
    assert res.exit_code == 0, res.output
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        screenshot(b, html_out, png_out)
        b.close()
    html_out.unlink()
    with Image.open(png_out) as im:  # 256 colours keep text sharp at a third of the size
        im.convert("RGB").quantize(256, dither=Image.Dither.NONE).save(png_out, optimize=True)
    print(f"wrote {png_out} ({png_out.stat().st_size / 1e3:.0f} kB)")
