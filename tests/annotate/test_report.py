"""`realad report`: the page, opened in a real headless Chromium (Debian's /usr/bin/chromium, driven by
playwright; no browser is downloaded), over a real store with real JPEGs, hostile strings, a missing
and an unreadable image, two annotation sets and a reference.

Run as a script, it writes the README's picture from a store (the same browser code the tests use):
``PYTHONPATH=tests/fixtures python tests/annotate/test_report.py STORE docs/report.png`` (the demo store: ``realad-demo/store``).
"""
from __future__ import annotations

import base64
import datetime as dt
import io
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from browser_fixtures import CHROMIUM, Opened
from PIL import Image
from store_rows import ENCODER, expected_choices, make_rows, set_fields
from typer.testing import CliRunner

from annotate.cli import app
from annotate.evaluate import compare_sets, evaluate
from annotate.report.html import pct, script_json
from schemas import CATEGORIES, OPTIONS, rows_to_table
from store import StoreWriter, open_store

DIM = 8
KEYS = [f"frame-{i:03d}" for i in range(40)]
KEYS_B = KEYS[:30]
INVALID = ["frame-001", "frame-002", "frame-003"]
HOSTILE_KEY, MISSING_KEY, BROKEN_KEY, ERROR_KEY = "frame-005", "frame-006", "frame-007", "frame-008"
HOSTILE = ('</script><script>window.__pwned = 1</script><img src=x onerror="window.__pwned = 2"> '
           "\u2028line\u2029para & \"quotes\" 'single' <b>bold</b>")
HOSTILE_ERROR = "no Direction Control line </script><script>window.__pwned = 3</script>\u2028!"
SID_A = set_fields(model_id="test/model-a")["annotation_set"]
SID_B = set_fields(model_id="test/model-b")["annotation_set"]
T0 = dt.datetime(2026, 3, 1, tzinfo=dt.timezone.utc)
runner = CliRunner()


def _image(path: Path, i: int) -> None:
    img = Image.new("RGB", (640, 360), ((37 * i) % 256, (91 * i) % 256, (53 * i) % 256))
    img.paste((255, 255, 255), (40 + 10 * i % 500, 200, 120 + 10 * i % 500, 300))
    img.save(path, "JPEG", quality=85)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    """Two sets (A over 40 frames, B over 30 with other commands), real JPEGs, hostile text, bad images."""
    base = tmp_path_factory.mktemp("report")
    images = base / "images"
    images.mkdir()
    for i, k in enumerate(KEYS):
        _image(images / f"{k}.jpg", i)
    (images / f"{BROKEN_KEY}.jpg").write_bytes(b"\xff\xd8 this is not a JPEG")
    (images / f"{MISSING_KEY}.jpg").unlink()
    root = base / "store"
    w = StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="run-a")
    rows = make_rows(KEYS, DIM, invalid=INVALID, model_id="test/model-a", run_id="run-a", created_at=T0)
    for r in rows:
        r["image_path"] = str(images / f"{r['key']}.jpg")
        if r["key"] == HOSTILE_KEY:
            r["strategy_text"] = HOSTILE
            r["strategy_raw"] = [HOSTILE]
        if r["key"] == "frame-003":
            r["command_error"] = HOSTILE_ERROR
            r["command_raw"] = ["<script>window.__pwned = 4</script>", "Direction Control: <LEFT_TURN>"]
        if r["key"] == ERROR_KEY:
            r["error"] = f"cannot decode image {r['image_path']}: OSError: truncated"
    w.write(rows_to_table(rows, DIM, ENCODER))
    wb = StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="run-b")
    rows_b = make_rows(KEYS_B, DIM, salt="b", model_id="test/model-b", run_id="run-b", created_at=T0)
    for r in rows_b:
        r["image_path"] = str(images / f"{r['key']}.jpg")
    wb.write(rows_to_table(rows_b, DIM, ENCODER))
    return root


def report(store: Path, out: Path, *args: str) -> Path:
    result = runner.invoke(app, ["report", str(store), "--out", str(out), *args])
    assert result.exit_code == 0, result.output
    return out


def screenshot(browser, html: Path, png: Path, width: int = 1400, height: int = 2200) -> Path:
    """A picture of the top of the page (what the README shows)."""
    opened = Opened(browser, html, width, height)
    try:
        opened.page.screenshot(path=str(png), full_page=False)
    finally:
        opened.close()
    return png


# -- the page -------------------------------------------------------------------------------------------


def test_page_loads_without_script_errors_and_fetches_nothing(browser, store, tmp_path):
    out = report(store, tmp_path / "r.html")
    opened = Opened(browser, out)
    try:
        assert opened.errors == []
        # the page itself, nothing else: no CDN, no network, images are data URIs
        assert [u for u in opened.requests if not u.startswith("data:")] == [out.resolve().as_uri()]
        assert opened.page.title().startswith("realad report")
        assert len(opened.texts("section.set")) == 2
    finally:
        opened.close()


def test_figures_shown_equal_realad_stats_json(browser, store, tmp_path):
    stats = json.loads(subprocess.run([sys.executable, "-m", "annotate.cli", "stats", str(store), "--json"],
                                      capture_output=True, text=True, check=True).stdout)
    opened = Opened(browser, report(store, tmp_path / "r.html"))
    try:
        page = opened.page
        assert page.text_content("[data-stat=store_rows]") == str(stats["rows"])
        assert page.text_content("[data-stat=keys]") == str(stats["keys"])
        assert page.text_content("[data-stat=shadowed]") == str(stats["shadowed"])
        embedded = json.loads(page.text_content("#realad-report-data"))
        assert embedded["stats"] == stats
        assert len(stats["annotation_sets"]) == 2
        for a in stats["annotation_sets"]:
            sec = f"section.set[data-set='{a['id']}']"
            assert page.text_content(f"{sec} [data-stat=rows]") == str(a["rows"])
            assert page.text_content(f"{sec} [data-stat=errors]") == str(a["errors"])
            for k in ("strategy_valid", "command_valid", "both_valid", "strategy_first_try", "command_first_try"):
                assert page.text_content(f"{sec} [data-stat={k}]") == pct(a[k]), k
            for cat in CATEGORIES:
                shown = {b: int(n) for b, n in zip(
                    page.eval_on_selector_all(f"{sec} [data-category={cat}] .bar", "els => els.map(e => e.dataset.option)"),
                    opened.texts(f"{sec} [data-category={cat}] .bar [data-count]"))}
                assert shown == a["commands"][cat]
            for col, h in a["attempts"].items():
                assert opened.texts(f"{sec} [data-attempts={col}] .bar [data-count]") == [str(v) for v in h["histogram"].values()]
            assert [int(t) for t in opened.texts(f"{sec} .fail [data-count]")] == [f["count"] for f in a["failures"]]
        # the numbers are not trivially equal: set A has invalid frames and a data error
        a = next(s for s in stats["annotation_sets"] if s["id"] == SID_A)
        assert a["rows"] == 40 and a["errors"] == 1 and a["commands"]["direction"]["(invalid)"] == 3
    finally:
        opened.close()


def test_gallery_holds_the_sampled_frames_and_each_card_shows_its_row(browser, store, tmp_path):
    out = report(store, tmp_path / "r.html", "--sample", "12", "--set", SID_A[:6])
    opened = Opened(browser, out)
    try:
        keys = opened.page.eval_on_selector_all(f"#g-{SID_A} .card", "els => els.map(e => e.dataset.key)")
        assert len(keys) == len(set(keys)) == 12 and set(keys) <= set(KEYS)
        assert opened.texts("section.set") and len(opened.texts("section.set")) == 1  # --set chose one set
        with open_store(store) as st:
            rows = {r["key"]: r for r in st.sql("SELECT * FROM annotations WHERE annotation_set = $s",
                                                {"s": SID_A}).to_pylist()}
        for k in keys:
            card = f"#g-{SID_A} .card[data-key='{k}']"
            r = rows[k]
            chips = opened.texts(f"{card} .chip")
            assert chips == [r[c] if r[c] is not None else f"{c} (invalid)" for c in CATEGORIES]
            strategy = opened.page.text_content(f"{card} .strategy")
            assert strategy == (r["strategy_text"] if r["strategy_text"] is not None else "(no valid strategy)")
            for c in CATEGORIES:
                assert opened.page.get_attribute(card, f"data-{c}") == (r[c] or "(invalid)")
        assert opened.page.text_content("[data-gallery-drawn]").startswith("12 of 40 frames")
    finally:
        opened.close()
    # drawn with a seed: the same page again, another seed another draw, all frames when the sample covers them
    assert report(store, tmp_path / "again.html", "--sample", "12", "--set", SID_A[:6]).read_bytes() == out.read_bytes()
    other = report(store, tmp_path / "seed.html", "--sample", "12", "--set", SID_A, "--seed", "7").read_text()
    assert other != out.read_text()
    full = report(store, tmp_path / "all.html", "--sample", "200").read_text()
    assert all(f'data-key="{k}"' in full for k in KEYS)


def test_where_chooses_the_gallery_frames(browser, store, tmp_path):
    out = report(store, tmp_path / "r.html", "--where", "direction = 'LEFT_TURN'")
    opened = Opened(browser, out)
    try:
        for sid, keys, salt in ((SID_A, KEYS, ""), (SID_B, KEYS_B, "b")):
            want = {k for k in keys if k not in INVALID or sid == SID_B}
            want = {k for k in want if expected_choices(k, salt)["direction"] == "LEFT_TURN"}
            got = opened.page.eval_on_selector_all(f"#g-{sid} .card", "els => els.map(e => e.dataset.key)")
            assert set(got) == want and want
    finally:
        opened.close()


def test_command_filter_hides_and_shows_the_right_cards(browser, store, tmp_path):
    opened = Opened(browser, report(store, tmp_path / "r.html"))
    gallery = f"g-{SID_A}"
    bar = f".filters[data-gallery='{gallery}']"
    try:
        page = opened.page
        assert sorted(opened.visible_keys(gallery)) == KEYS
        for value in OPTIONS["speed"]:
            page.select_option(f"{bar} select[data-field=speed]", value)
            want = sorted(k for k in KEYS if k not in INVALID and expected_choices(k)["speed"] == value)
            assert sorted(opened.visible_keys(gallery)) == want and want
            assert page.text_content(f"{bar} .shown") == f"{len(want)} of {len(KEYS)} frames shown"
        page.select_option(f"{bar} select[data-field=lane]", "KEEP_LANE")  # two filters at once
        want = sorted(k for k in KEYS if k not in INVALID and expected_choices(k)["speed"] == OPTIONS["speed"][-1]
                      and expected_choices(k)["lane"] == "KEEP_LANE")
        assert sorted(opened.visible_keys(gallery)) == want
        page.click(f"{bar} button.reset")
        assert sorted(opened.visible_keys(gallery)) == KEYS
        page.select_option(f"{bar} select[data-field=flags]", "invalid")
        assert sorted(opened.visible_keys(gallery)) == INVALID
        page.select_option(f"{bar} select[data-field=flags]", "error")
        assert opened.visible_keys(gallery) == [ERROR_KEY]
        # a bar of the direction chart filters the gallery to its option; the other set's gallery is untouched
        page.click(f"section.set[data-set='{SID_A}'] [data-category=direction] .bar[data-option='(invalid)']")
        assert sorted(opened.visible_keys(gallery)) == INVALID
        assert page.input_value(f"{bar} select[data-field=direction]") == "(invalid)"
        assert page.input_value(f"{bar} select[data-field=flags]") == ""
        assert sorted(opened.visible_keys(f"g-{SID_B}")) == KEYS_B
    finally:
        opened.close()


def test_injected_script_in_store_text_stays_text(browser, store, tmp_path):
    out = report(store, tmp_path / "r.html")
    html = out.read_text()
    assert "<script>window.__pwned" not in html
    opened = Opened(browser, out)
    try:
        page = opened.page
        assert page.evaluate("typeof window.__pwned") == "undefined"
        assert opened.errors == []  # nothing was even attempted (a blocked script would log a CSP error)
        assert page.eval_on_selector_all("script", "els => els.length") == 2  # the data block and the page's own
        assert page.eval_on_selector_all("img", "els => els.length") == 0
        assert page.eval_on_selector_all("b", "els => els.length") == 0
        card = f"#g-{SID_A} .card[data-key='{HOSTILE_KEY}']"
        assert page.text_content(f"{card} .strategy") == HOSTILE
        assert page.text_content(f"{card} pre") == HOSTILE  # the raw answer too
        texts = opened.texts(f"section.set[data-set='{SID_A}'] .fail")
        assert any(HOSTILE_ERROR in t for t in texts)
        raws = opened.texts(f"#g-{SID_A} .card[data-key='frame-003'] pre")
        assert "<script>window.__pwned = 4</script>" in raws
        embedded = json.loads(page.text_content("#realad-report-data"))  # parsed back intact, U+2028 included
        a = next(s for s in embedded["stats"]["annotation_sets"] if s["id"] == SID_A)
        assert HOSTILE_ERROR in [f["message"] for f in a["failures"]]
    finally:
        opened.close()


def test_script_json_cannot_close_the_script_element():
    text = script_json({"m": "</script><!-- \u2028\u2029 & >"})
    assert "<" not in text and ">" not in text and "&" not in text and "\u2028" not in text and "\u2029" not in text
    assert json.loads(text) == {"m": "</script><!-- \u2028\u2029 & >"}


def test_failures_list_examples_with_the_raw_answer_of_every_attempt(browser, store, tmp_path):
    opened = Opened(browser, report(store, tmp_path / "r.html"))
    try:
        sec = f"section.set[data-set='{SID_A}']"
        fails = opened.page.eval_on_selector_all(f"{sec} .fail", "els => els.map(e => e.dataset.kind)")
        assert sorted(fails) == ["command", "command", "error", "strategy"]
        strategy = f"{sec} .fail[data-kind=strategy]"
        assert opened.texts(f"{strategy} .attempt")[:2] == ["attempt 1 (greedy)", "attempt 2 (seed 7)"]
        assert len(opened.texts(f"{strategy} .example")) == 2  # two examples of three frames
        assert set(opened.texts(f"{strategy} .example .key")) <= set(INVALID)
        error = opened.texts(f"{sec} .fail[data-kind=error] pre")
        assert error and "OSError: truncated" in error[0]
    finally:
        opened.close()


def test_missing_and_unreadable_images_get_a_placeholder_and_a_note(browser, store, tmp_path):
    result = runner.invoke(app, ["report", str(store), "--out", str(tmp_path / "r.html")])
    assert result.exit_code == 0, result.output
    assert "2 of 40 images could not be shown" in result.output
    opened = Opened(browser, tmp_path / "r.html")
    try:
        page = opened.page
        for k in (MISSING_KEY, BROKEN_KEY):
            text = page.text_content(f"#g-{SID_A} .card[data-key='{k}'] .thumb")
            assert text.startswith("image unavailable:") and k in text
        assert "image file not found" in page.text_content(f"#g-{SID_A} .card[data-key='{MISSING_KEY}'] .thumb")
        assert page.eval_on_selector_all(f"#g-{SID_A} .thumb.missing", "els => els.length") == 2
        assert "2 of 40 images could not be shown" in page.text_content(".notes")
        # a real thumbnail: about 320 px wide, 16:9 as its image
        box = page.eval_on_selector(f"#g-{SID_A} .card[data-key='frame-010'] .thumb",
                                    "e => [getComputedStyle(e).backgroundImage.slice(0, 40), e.getBoundingClientRect().width, "
                                    "e.getBoundingClientRect().height]")
        assert box[0].startswith('url("data:image/jpeg;base64,') and abs(box[1] / box[2] - 16 / 9) < 0.02
    finally:
        opened.close()
    uris = re.findall(r'url\("data:image/jpeg;base64,([A-Za-z0-9+/=]+)"\)', (tmp_path / "r.html").read_text())
    assert len(uris) == 38  # each readable image once, though both sets' galleries show 30 of them
    with Image.open(io.BytesIO(base64.b64decode(uris[0]))) as im:
        assert im.format == "JPEG" and im.size == (320, 180)


def test_two_sets_are_compared_with_evaluate_figures_and_disagreements_side_by_side(browser, store, tmp_path):
    opened = Opened(browser, report(store, tmp_path / "r.html", "--pairs", "100"))
    try:
        page = opened.page
        section = f"section.pair-section[data-pair='{SID_A} {SID_B}']"
        expected = compare_sets(store, SID_A, SID_B).sets[0]
        for cat, c in expected.categories.items():
            assert page.text_content(f"{section} tr[data-category={cat}] [data-agreement]") == pct(c.figures.agreement)
            assert page.text_content(f"{section} tr[data-category={cat}] [data-kappa]") == f"{c.figures.kappa:.3f}"
            cells = page.eval_on_selector_all(f"{section} table[data-confusion={cat}] td", "els => els.map(e => +e.textContent)")
            assert cells == c.figures.confusion.reshape(-1).tolist()
        shown = page.eval_on_selector_all(f"{section} .pair", "els => els.map(e => e.dataset.key)")
        differ = sorted(set(expected.disagreements.column("key").to_pylist()))
        assert sorted(shown) == differ and differ
        k = differ[0]
        chips = opened.texts(f"{section} .pair[data-key='{k}'] .side:nth-of-type(3) .chip")
        assert chips == [expected_choices(k, "b")[c] for c in CATEGORIES]  # the other set's commands
    finally:
        opened.close()


def test_with_a_reference_agreement_kappa_and_gallery_frames_marked_where_they_disagree(browser, store, tmp_path):
    import pyarrow as pa

    flipped = set(KEYS[10:16])
    ref_rows = []
    for k in KEYS:
        choice = dict(expected_choices(k))
        if k in flipped:
            choice["direction"] = next(o for o in OPTIONS["direction"] if o != choice["direction"])
        ref_rows.append({"key": k, **choice})
    ref_file = tmp_path / "ref.jsonl"  # the JSON-lines form `realad reference --out` writes
    ref_file.write_text("".join(json.dumps({"key": r["key"], "dataset": "nuscenes", **{c: r[c] for c in CATEGORIES}}) + "\n"
                                for r in ref_rows))
    report(store, tmp_path / "r.html", "--set", SID_A, "--reference", str(ref_file))
    expected = evaluate(store, pa.Table.from_pylist(ref_rows), SID_A).sets[0]
    opened = Opened(browser, tmp_path / "r.html")
    try:
        page = opened.page
        sec = f"section.set[data-set='{SID_A}']"
        for cat, c in expected.categories.items():
            assert page.text_content(f"{sec} tr[data-category={cat}] [data-agreement]") == pct(c.figures.agreement)
        marked = page.eval_on_selector_all(f"#g-{SID_A} .card.refdiff", "els => els.map(e => e.dataset.key)")
        assert sorted(marked) == sorted(flipped)  # flipped frames are valid ones
        k = sorted(flipped)[0]
        assert any(t.startswith("ref: ") for t in opened.texts(f"#g-{SID_A} .card[data-key='{k}'] .chip"))
        page.select_option(f".filters[data-gallery='g-{SID_A}'] select[data-field=flags]", "refdiff")
        assert sorted(opened.visible_keys(f"g-{SID_A}")) == sorted(flipped)
        assert opened.errors == []
    finally:
        opened.close()


def test_screenshot_shows_the_summary_charts_and_gallery(browser, store, tmp_path):
    png = screenshot(browser, report(store, tmp_path / "r.html"), tmp_path / "r.png")
    with Image.open(png) as im:
        assert im.size == (1400, 2200)
        colours = im.convert("RGB").resize((140, 220)).getcolors(maxcolors=1 << 16)
    assert colours is not None and len(colours) > 200  # text, bars and thumbnails, not a blank page


def test_realad_demo_writes_its_report_and_prints_the_path(browser, tmp_path):
    out = tmp_path / "demo"
    res = runner.invoke(app, ["demo", "--out", str(out), "--frames", "6", "--quiet"])
    assert res.exit_code == 0, res.output
    page = out / "report.html"
    assert f"A page to look at (figures, charts, failures, a gallery against the reference): {page}" in res.output
    with open_store(out / "store") as st:
        from store.stats import store_stats

        stats = store_stats(st)
    opened = Opened(browser, page)
    try:
        assert opened.errors == []
        (a,) = stats["annotation_sets"]
        assert opened.page.text_content(f"section.set[data-set='{a['id']}'] [data-stat=rows]") == str(a["rows"]) == "6"
        assert len(opened.texts(f"#g-{a['id']} .card")) == 6
        assert opened.page.eval_on_selector_all(".thumb.missing", "els => els.length") == 0
        assert "Against the reference" in opened.page.text_content(f"section.set[data-set='{a['id']}']")
    finally:
        opened.close()


# -- refusals -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("args, message", [
    (["--where", "no_such_column = 1"], "--where"),
    (["--where", "1=1; DROP TABLE x"], "--where"),
    (["--set", "ffffffffffff"], "annotation set"),
    (["--sample", "-1"], "--sample"),
    (["--source", "nuscenes"], "--reference-root"),
    (["--reference", "no-such-reference.jsonl"], "no-such-reference.jsonl"),
    (["--reference", "ref.jsonl", "--reference-root", "/data"], "--reference"),
])
def test_a_refused_report_is_one_error_line_and_exit_2(store, tmp_path, args, message):
    out = tmp_path / "r.html"
    result = runner.invoke(app, ["report", str(store), "--out", str(out), *args])
    assert result.exit_code == 2, result.output
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], result.output
    assert not out.exists()


def test_a_store_whose_shards_are_all_unreadable_reports_with_skip_bad(browser, store, tmp_path):
    root = tmp_path / "s"
    shutil.copytree(store, root)
    for shard in (root / "shards").glob("*.parquet"):
        shard.write_bytes(b"PAR1 not a shard")
    refused = runner.invoke(app, ["report", str(root), "--out", str(tmp_path / "no.html")])
    assert refused.exit_code == 2 and refused.output.startswith("error: ")
    out = report(root, tmp_path / "r.html", "--skip-bad")
    opened = Opened(browser, out)
    try:
        assert opened.errors == [] and "holds no annotations" in opened.page.text_content("main")
        assert "skipped (unreadable shard)" in opened.page.text_content(".notes")
    finally:
        opened.close()


if __name__ == "__main__":  # PYTHONPATH=tests/fixtures python tests/annotate/test_report.py STORE OUT.png [realad report options]: the README's picture
    from playwright.sync_api import sync_playwright

    store_dir, png_out = Path(sys.argv[1]), Path(sys.argv[2])
    html_out = png_out.with_suffix(".html")
    report(store_dir, html_out, *sys.argv[3:])
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu"])
        screenshot(b, html_out, png_out, height=2400)
        b.close()
    html_out.unlink()
    with Image.open(png_out) as im:  # 256 colours keep text and charts sharp at a third of the size
        im.convert("RGB").quantize(256, dither=Image.Dither.NONE).save(png_out, optimize=True)
    print(f"wrote {png_out} ({png_out.stat().st_size / 1e3:.0f} kB)")
