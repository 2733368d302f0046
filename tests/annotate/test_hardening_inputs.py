"""Hostile input, end to end: bombs and FIFOs among good frames, broken folders, manifests and tables, bad options.

Runs go through the real ``realad`` command (subprocess, with timeouts: a FIFO must not hang a run) and the
bundled demo model; sources through ``realad frames``. Issue 8, items 1-3 and 7-9.
"""
from __future__ import annotations

import csv
import gzip
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from image_files import fifo, good_jpeg, good_png, jpeg_bomb, png_bomb
from typer.testing import CliRunner

import store
from annotate.cli import app
from annotate.demo.nuscenes_layout import write_nuscenes_layout
from annotate.engine import AnnotateConfig, AnnotateError, RunSummary, count_row
from annotate.sources import open_source

REPO = Path(__file__).resolve().parents[2]


def _realad(*args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")
    return subprocess.run([sys.executable, "-m", "annotate.cli", *args], capture_output=True, text=True, env=env,
                          cwd=REPO, timeout=timeout, check=False)


def _one_error_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in stderr, stderr
    return lines[0]


# ------------------------------------------------------------------------- bombs and FIFOs in a real run

def _hostile_folder(root: Path) -> Path:
    root.mkdir()
    good_jpeg(root / "good_a.jpg")
    good_png(root / "good_b.png")
    png_bomb(root / "bomb_png.png")
    jpeg_bomb(root / "bomb_jpeg.jpg")
    fifo(root / "pipe.jpg")
    return root


@pytest.mark.slow  # a whole `realad annotate` run in a subprocess (torch, the encoder) of the demo model
@pytest.mark.parametrize("source", ["folder", "manifest"])
def test_bombs_and_a_fifo_among_good_frames_get_error_rows_and_the_run_finishes(tmp_path, source):
    root = _hostile_folder(tmp_path / "frames")
    extra: list[str] = []
    if source == "manifest":
        good_jpeg(root / "too_big.jpg", size=(200, 100))  # fine by default, over the cap given below
        keys = ["good_a", "good_b", "bomb_png", "bomb_jpeg", "pipe", "too_big"]
        names = dict(zip(keys, ["good_a.jpg", "good_b.png", "bomb_png.png", "bomb_jpeg.jpg", "pipe.jpg", "too_big.jpg"]))
        with open(tmp_path / "frames.csv", "w", newline="", encoding="utf-8") as f:
            csv.writer(f).writerows([["key", "image_path"]] + [[k, f"frames/{names[k]}"] for k in keys])
        extra = ["--max-image-pixels", "15000"]  # the good frames have 160x90 = 14,400 pixels
    target = root if source == "folder" else tmp_path / "frames.csv"
    st = tmp_path / "store"
    r = _realad("annotate", str(target), "--source", source, "--model", "demo", "--store", str(st), "--quiet",
                "--max-attempts", "1", "--batch-size", "2", "--json", *extra)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr and "none of the" not in r.stderr
    with store.open_store(st) as s:
        rows = {row["key"]: row for row in s.sql("SELECT key, error, strategy_raw, command_raw FROM annotations")
                .to_pylist()}
    for key in ("good_a", "good_b"):
        assert rows[key]["error"] is None and rows[key]["strategy_raw"] and rows[key]["command_raw"]
    for key in ("bomb_png", "bomb_jpeg"):
        assert "declares 20000x20000" in rows[key]["error"] and rows[key]["strategy_raw"] == []
    assert "a FIFO, not a regular file" in rows["pipe"]["error"]
    if source == "manifest":  # the option reached the loader
        assert "200x100 = 20,000 pixels, over the limit of 15,000" in rows["too_big"]["error"]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    bad = 4 if source == "manifest" else 3
    assert summary["processed"] == len(rows) and summary["data_errors"] == bad and summary["unanswered"] == bad
    (record,) = [json.loads(p.read_text()) for p in (st / "runs").glob("*.json")]
    assert record["status"] == "finished"
    assert any("pipe.jpg: image path is a FIFO" in p for p in summary["source_problems"])


# ----------------------------------------------------------------------------------------------- sources

def test_symlink_loops_and_dangling_links_are_problems_and_the_listing_goes_on(tmp_path):
    root = tmp_path / "imgs"
    (root / "sub").mkdir(parents=True)
    good_jpeg(root / "a.jpg")
    good_jpeg(root / "sub" / "b.jpg")
    os.symlink("loop2", root / "loop1")  # loop1 -> loop2 -> loop1
    os.symlink("loop1", root / "loop2")
    os.symlink("self.jpg", root / "self.jpg")
    os.symlink("nowhere.jpg", root / "dangling.jpg")
    os.symlink("no-such-folder", root / "gone")
    os.symlink("..", root / "sub" / "up")  # a link back up: walked once, not forever
    r = _realad("frames", str(root), "--source", "folder", timeout=60)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    keys = [json.loads(line)["key"] for line in r.stdout.splitlines()]
    assert keys == ["a", "dangling", "sub/b"]  # the dangling image is a frame: the run stores its error
    problems = [line for line in r.stderr.splitlines() if line.startswith("problem: ")]
    assert any("loop1: cannot be followed (Too many levels of symbolic links)" in p for p in problems)
    assert any("self.jpg: cannot be followed" in p for p in problems)
    assert any("dangling.jpg: symlink to a missing file (nowhere.jpg)" in p for p in problems)
    assert any("gone: dangling symlink (to no-such-folder)" in p for p in problems)
    assert r.stderr.strip().endswith(f"{len(problems)} problem(s)") and len(problems) == 5


def test_bench2drive_anno_names_differing_in_zero_padding_are_duplicates_one_kept(tmp_path):
    clip = tmp_path / "b2d" / "v1" / "Accident_Town03_Route101_Weather23"
    (clip / "anno").mkdir(parents=True)
    (clip / "camera" / "rgb_front").mkdir(parents=True)
    for stem in ("017", "00017", "0017", "00018", "18"):
        with gzip.open(clip / "anno" / f"{stem}.json.gz", "wt") as f:
            json.dump({"speed": 1.0}, f)
        if stem != "00018":  # frame 18: only the unpadded name has an image, so it is the one kept
            good_jpeg(clip / "camera" / "rgb_front" / f"{stem}.jpg")
    src = open_source("bench2drive", tmp_path / "b2d")
    frames = list(src.frames())
    assert [(f.key, Path(f.image_path).name) for f in frames] == [
        ("v1/Accident_Town03_Route101_Weather23_17", "00017.jpg"),
        ("v1/Accident_Town03_Route101_Weather23_18", "18.jpg")]
    dups = {Path(p.split(": ", 1)[0]).name: p.split(": ", 1)[1] for p in src.problems}
    assert len(src.problems) == 3 and set(dups) == {"0017.json.gz", "00018.json.gz", "017.json.gz"}
    assert dups["0017.json.gz"] == ("duplicate of frame 17 (key v1/Accident_Town03_Route101_Weather23_17), "
                                    "kept 00017.json.gz; skipped")
    assert dups["00018.json.gz"].startswith("duplicate of frame 18") and "kept 18.json.gz" in dups["00018.json.gz"]


def test_manifest_csv_with_a_byte_order_mark_is_accepted(tmp_path):
    good_jpeg(tmp_path / "a.jpg")
    (tmp_path / "m.csv").write_bytes("key,image_path,town\nfr\u00e8me,a.jpg,Town03\n".encode("utf-8-sig"))
    (frame,) = open_source("manifest", tmp_path / "m.csv").frames()
    assert frame.key == "fr\u00e8me" and frame.meta == {"town": "Town03"}
    (tmp_path / "m.jsonl").write_bytes(b'\xef\xbb\xbf{"key": "k", "image_path": "a.jpg"}\n')
    assert [f.key for f in open_source("manifest", tmp_path / "m.jsonl").frames()] == ["k"]


@pytest.mark.parametrize("suffix", [".csv", ".jsonl"])
def test_manifest_not_in_utf8_gets_one_line_naming_file_and_byte(tmp_path, suffix):
    path = tmp_path / f"latin1{suffix}"
    text = "key,image_path\nfr\u00e8me,a.jpg\n" if suffix == ".csv" else '{"key": "fr\u00e8me", "image_path": "a.jpg"}\n'
    path.write_bytes(text.encode("latin-1"))
    r = _realad("frames", str(path), "--source", "manifest", timeout=60)
    assert r.returncode == 2
    line = _one_error_line(r.stderr)
    assert str(path) in line and "not UTF-8" in line and "0xe8" in line and "save the manifest as UTF-8" in line


def test_manifest_csv_rows_with_extra_or_missing_fields_are_refused_naming_the_line(tmp_path):
    good_jpeg(tmp_path / "a.jpg")
    path = tmp_path / "m.csv"
    path.write_text("key,image_path,town\nok,a.jpg,T1\nshifted,a.jpg,Town 3, west\n")
    r = _realad("frames", str(path), "--source", "manifest", timeout=60)
    assert r.returncode == 2
    line = _one_error_line(r.stderr)
    assert "line 3: 4 field(s), the header has 3" in line and "null" not in line
    path.write_text("key,image_path,town\nok,a.jpg,T1\nshort,a.jpg\n")
    with pytest.raises(Exception, match="line 3: 2 field"):
        open_source("manifest", path)


def _nuscenes(tmp_path) -> Path:
    root = tmp_path / "nus"
    from PIL import Image

    write_nuscenes_layout(root, [[Image.new("RGB", (16, 9), (i, 40, 200)) for i in range(2)]], seed=3)
    return root


def _edit_table(root: Path, table: str, edit) -> None:
    path = root / "v1.0-mini" / f"{table}.json"
    records = json.loads(path.read_text())
    path.write_text(json.dumps(edit(records)))


@pytest.mark.parametrize("table,edit,expected", [
    ("scene", lambda rs: [{k: v for k, v in r.items() if k != "name"} for r in rs], "record 0 (token {tok}): field 'name' missing"),
    ("sample_data", lambda rs: [{k: v for k, v in r.items() if k != "sample_token"} for r in rs],
     "field 'sample_token' missing"),
    ("sample", lambda rs: [r["token"] for r in rs], "record 0 is a string, expected a JSON object"),
    ("sensor", lambda rs: {"records": rs}, "expected a JSON list of records, got an object"),
    ("sample", lambda rs: [dict(r, token=[r["token"]]) if i == 1 else r for i, r in enumerate(rs)],
     "record 1: field 'token' is a list, expected a string"),
])
def test_malformed_nuscenes_tables_give_one_line_naming_table_record_and_field(tmp_path, table, edit, expected):
    root = _nuscenes(tmp_path)
    token = json.loads((root / "v1.0-mini" / f"{table}.json").read_text())[0]["token"]
    _edit_table(root, table, edit)
    r = _realad("frames", str(root), "--source", "nuscenes", timeout=60)
    assert r.returncode == 2, r.stderr
    line = _one_error_line(r.stderr)
    assert f"{table}.json" in line and expected.format(tok=token) in line, line


# ----------------------------------------------------------------------------------------------- options

@pytest.mark.parametrize("args,flag", [
    (["--temperature", "0"], "--temperature must be > 0"),
    (["--temperature", "-1"], "--temperature must be > 0"),
    (["--top-p", "0"], "--top-p must be in (0, 1]"),
    (["--top-p", "1.5"], "--top-p must be in (0, 1]"),
    (["--max-pixels", "0"], "--max-pixels must be at least one 28x28 patch (784 pixels)"),
    (["--max-pixels", "783"], "--max-pixels must be at least one 28x28 patch"),
    (["--limit", "-1"], "--limit must be >= 0"),
    (["--prompt-dir", "/no/such/prompts"], "--prompt-dir /no/such/prompts: not found"),
    (["--max-image-pixels", "0"], "--max-image-pixels must be >= 1"),
])
def test_bad_options_are_refused_at_start_with_one_line(tmp_path, args, flag):
    good_jpeg(tmp_path / "a.jpg")
    # the model does not exist: a refusal about the option shows it was checked before any model load
    result = CliRunner().invoke(app, ["annotate", str(tmp_path), "--source", "folder", "--model",
                                      str(tmp_path / "no-model"), "--store", str(tmp_path / "st"), *args])
    assert result.exit_code == 2, result.output
    assert _one_error_line(result.stderr).startswith(f"error: {flag}")
    assert not (tmp_path / "st").exists()  # nothing was written


def test_options_are_checked_when_the_config_is_built():
    with pytest.raises(AnnotateError, match="--limit"):
        AnnotateConfig(root="r", store="s", model="m", limit=-3)
    from annotate.backends import BackendError

    with pytest.raises(BackendError, match="--temperature"):
        AnnotateConfig(root="r", store="s", model="m", backend_options={"temperature": float("nan")})
    AnnotateConfig(root="r", store="s", model="m", limit=0, backend_options={"temperature": 0.1, "top_p": 1.0,
                                                                             "max_pixels": 784})


def test_a_frame_with_stored_answers_and_a_failed_regeneration_is_not_unanswered():
    s = RunSummary(run_id="r", annotation_set="a")
    answered = {"error": "backend error on attempt 2: ValueError: bad", "strategy_raw": ["x"], "command_raw": ["y"],
                "strategy_attempts": 1, "command_attempts": 1, "strategy_valid": True, "command_valid": False}
    count_row(answered, s)
    count_row({"error": "cannot decode image /x.jpg", "strategy_raw": [], "command_raw": []}, s)
    assert s.data_errors == 2 and s.unanswered == 1  # the CLI's "none of the frames" needs unanswered == processed
