"""Dataset sources on fixtures written here: nuScenes tables, Bench2Drive clips, folders, manifests, CLI."""
from __future__ import annotations

import csv
import gzip
import io
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image
from typer.testing import CliRunner

from annotate.cli import app
from annotate.demo.nuscenes_layout import write_nuscenes_layout
from annotate.sources import SOURCES, Frame, SourceError, open_source
from annotate.sources.nuscenes import official_splits

REPO = Path(__file__).resolve().parents[2]


def tiny_image(shade: int, size=(16, 9)) -> Image.Image:
    return Image.new("RGB", size, (shade % 256, 40, 200))


def save_image(path: Path, shade: int = 0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tiny_image(shade).save(path)
    return path


# ----------------------------------------------------------------------------------------------- nuscenes

@pytest.fixture
def nuscenes_root(tmp_path):
    """Three scenes written in name order scene-0003, scene-0001, scene-0002 (reader must sort them)."""
    root = tmp_path / "nus"
    scenes = [[tiny_image(10 * s + i) for i in range(n)] for s, n in enumerate((3, 2, 4))]
    tokens = write_nuscenes_layout(root, scenes, scene_names=["scene-0003", "scene-0001", "scene-0002"], seed=7)
    return root, tokens


def read_table(root: Path, name: str, version="v1.0-mini"):
    return json.loads((root / version / f"{name}.json").read_text())


def test_nuscenes_frames_are_cam_front_key_frames_in_scene_name_order(nuscenes_root):
    root, tokens = nuscenes_root
    src = open_source("nuscenes", root)
    frames = list(src.frames())
    # written order: scene-0003 (3), scene-0001 (2), scene-0002 (4); read order sorts by name
    assert [f.key for f in frames] == tokens[3:5] + tokens[5:9] + tokens[0:3]
    assert [f.meta["scene_name"] for f in frames] == ["scene-0001"] * 2 + ["scene-0002"] * 4 + ["scene-0003"] * 3
    assert src.problems == []
    sensors = {s["token"]: s["channel"] for s in read_table(root, "sensor")}
    calib = {c["token"]: sensors[c["sensor_token"]] for c in read_table(root, "calibrated_sensor")}
    sample_data = {d["token"]: d for d in read_table(root, "sample_data")}
    samples = {s["token"]: s for s in read_table(root, "sample")}
    for f in frames:
        sd = sample_data[f.meta["sample_data_token"]]
        assert calib[sd["calibrated_sensor_token"]] == "CAM_FRONT" and sd["is_key_frame"] is True
        assert sd["sample_token"] == f.key
        assert f.image_path == str(root / sd["filename"]) and os.path.isabs(f.image_path)
        assert "/samples/CAM_FRONT/" in f.image_path and os.path.isfile(f.image_path)
        assert f.meta["timestamp"] == samples[f.key]["timestamp"]
        assert f.meta["is_key_frame"] is True and f.source == "nuscenes"
    # the fixture really has decoys the reader had to pass over
    channels = {calib[d["calibrated_sensor_token"]] for d in sample_data.values()}
    assert channels == {"CAM_FRONT", "CAM_BACK", "LIDAR_TOP"}
    assert any(not d["is_key_frame"] for d in sample_data.values())


def test_nuscenes_frame_images_are_the_given_images(tmp_path):
    images = [tiny_image(0), tiny_image(120), tiny_image(250)]
    write_nuscenes_layout(tmp_path, [images])
    frames = list(open_source("nuscenes", tmp_path).frames())
    got = [Image.open(f.image_path).convert("RGB").getpixel((8, 4))[0] for f in frames]
    assert [abs(g - e) <= 3 for g, e in zip(got, (0, 120, 250))] == [True] * 3


def test_nuscenes_follows_sample_next_not_file_order(nuscenes_root):
    root, tokens = nuscenes_root
    path = root / "v1.0-mini" / "sample.json"
    path.write_text(json.dumps(list(reversed(read_table(root, "sample")))))
    assert [f.key for f in open_source("nuscenes", root).frames()] == tokens[3:5] + tokens[5:9] + tokens[0:3]


def test_nuscenes_split_forms(nuscenes_root, tmp_path):
    root, tokens = nuscenes_root
    by_list = open_source("nuscenes", root, split="scene-0003, scene-0001")
    assert [f.key for f in by_list.frames()] == tokens[3:5] + tokens[0:3]
    split_file = tmp_path / "val.txt"
    split_file.write_text("# my split\nscene-0002\n\n")
    assert [f.key for f in open_source("nuscenes", root, split=str(split_file)).frames()] == tokens[5:9]
    with pytest.raises(SourceError, match="scene-0009"):
        list(open_source("nuscenes", root, split="scene-0001,scene-0009").frames())
    with pytest.raises(SourceError, match="selects none"):
        list(open_source("nuscenes", root, split="mini_val").frames())
    with pytest.raises(SourceError, match="neither an official split"):
        list(open_source("nuscenes", root, split=str(tmp_path / "nope.txt")).frames())


def test_nuscenes_official_split_names_select_their_scenes(tmp_path):
    names = ["scene-0061", "scene-0103", "scene-0553"]  # mini_train, mini_val, mini_train
    tokens = write_nuscenes_layout(tmp_path, [[tiny_image(i)] for i in range(3)], scene_names=names)
    assert [f.key for f in open_source("nuscenes", tmp_path, split="mini_train").frames()] == [tokens[0], tokens[2]]
    assert [f.key for f in open_source("nuscenes", tmp_path, split="mini_val").frames()] == [tokens[1]]
    splits = official_splits()
    assert len(splits["train"]) == 700 and len(splits["val"]) == 150 and not set(splits["train"]) & set(splits["val"])


def test_nuscenes_version_option_and_missing_version(tmp_path):
    tokens = write_nuscenes_layout(tmp_path, [[tiny_image(1), tiny_image(2)]], version="v1.0-trainval")
    write_nuscenes_layout(tmp_path, [[tiny_image(3)]], version="v1.0-test", seed=1)
    assert [f.key for f in open_source("nuscenes", tmp_path, version="v1.0-trainval").frames()] == tokens
    with pytest.raises(SourceError) as err:
        open_source("nuscenes", tmp_path)  # default v1.0-mini is not there
    assert "v1.0-mini" in str(err.value) and "v1.0-test, v1.0-trainval" in str(err.value)


def test_nuscenes_missing_image_is_yielded_and_noted(nuscenes_root):
    root, tokens = nuscenes_root
    src = open_source("nuscenes", root)
    victim = next(iter(src.frames()))
    os.remove(victim.image_path)
    frames = list(src.frames())
    assert len(frames) == len(tokens) and frames[0].key == victim.key
    assert len(src.problems) == 1 and victim.image_path in src.problems[0] and "missing" in src.problems[0]


def test_nuscenes_sample_without_front_key_frame_is_skipped_and_noted(nuscenes_root):
    root, tokens = nuscenes_root
    sample_data = read_table(root, "sample_data")
    front_key = {s["token"] for s in read_table(root, "sensor") if s["channel"] == "CAM_FRONT"}
    front_calib = {c["token"] for c in read_table(root, "calibrated_sensor") if c["sensor_token"] in front_key}
    victim = tokens[4]
    kept = [d for d in sample_data if not (d["sample_token"] == victim and d["is_key_frame"]
                                           and d["calibrated_sensor_token"] in front_calib)]
    assert len(kept) == len(sample_data) - 1
    (root / "v1.0-mini" / "sample_data.json").write_text(json.dumps(kept))
    src = open_source("nuscenes", root)
    keys = [f.key for f in src.frames()]
    assert victim not in keys and len(keys) == len(tokens) - 1
    assert len(src.problems) == 1 and victim in src.problems[0] and "no CAM_FRONT key frame" in src.problems[0]


def test_nuscenes_corrupt_table_is_a_source_error(nuscenes_root):
    root, _ = nuscenes_root
    (root / "v1.0-mini" / "sample_data.json").write_text('[{"token": ')
    with pytest.raises(SourceError, match="sample_data.json: not valid JSON"):
        list(open_source("nuscenes", root).frames())


# -------------------------------------------------------------------------------------------- bench2drive

def write_anno(path: Path, **fields) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(path, "wt", encoding="utf-8") as f:
        json.dump({"x": 1.0, "y": 2.0, "theta": None, "speed": 3.5, "command_near": 4, "command_far": 4,
                   "bounding_boxes": [], **fields}, f)


@pytest.fixture
def b2d_root(tmp_path):
    root = tmp_path / "b2d"
    clip_a = root / "v1" / "Accident_Town03_Route101_Weather23"
    clip_b = root / "v1" / "HardBreakRoute_Town01_Route30_Weather3"
    for i in (0, 1, 2, 10):
        write_anno(clip_a / "anno" / f"{i:05d}.json.gz", speed=float(i))
        save_image(clip_a / "camera" / "rgb_front" / f"{i:05d}.jpg", i)
    save_image(clip_a / "camera" / "rgb_front" / "00099.jpg")  # image without anno: not a frame
    for i in (0, 1, 2):
        write_anno(clip_b / "anno" / f"{i:05d}.json.gz")
        if i != 1:  # clip B misses the image of frame 1
            save_image(clip_b / "camera" / "rgb_front" / f"{i:05d}.png", i)
    (root / "v1" / "notes").mkdir()  # not a clip
    (root / "v1" / "notes" / "readme.txt").write_text("hello")
    (root / "splits").mkdir()
    return root


def test_bench2drive_keys_match_bench2drivezoo_tokens(b2d_root):
    src = open_source("bench2drive", b2d_root)
    frames = list(src.frames())
    assert [f.key for f in frames] == [
        "v1/Accident_Town03_Route101_Weather23_0", "v1/Accident_Town03_Route101_Weather23_1",
        "v1/Accident_Town03_Route101_Weather23_2", "v1/Accident_Town03_Route101_Weather23_10",
        "v1/HardBreakRoute_Town01_Route30_Weather3_0", "v1/HardBreakRoute_Town01_Route30_Weather3_2"]
    # Bench2DriveZoo: token = folder + '_' + str(frame_idx), folder relative to the data root
    for f in frames:
        assert f.key == f"{f.meta['clip']}_{f.meta['frame_idx']}"
        assert os.path.isfile(f.image_path) and os.path.isabs(f.image_path)
        assert Path(f.image_path).stem == f"{f.meta['frame_idx']:05d}"
    assert frames[-1].image_path.endswith("00002.png")
    assert len(src.problems) == 1
    assert "HardBreakRoute_Town01_Route30_Weather3/anno/00001.json.gz" in src.problems[0]
    assert "frame skipped" in src.problems[0]
    assert "speed" not in frames[0].meta  # annos are not decompressed unless asked


def test_bench2drive_clips_directly_under_root(b2d_root):
    frames = list(open_source("bench2drive", b2d_root / "v1").frames())
    assert frames[0].key == "Accident_Town03_Route101_Weather23_0" and len(frames) == 6


def test_bench2drive_read_anno(b2d_root):
    bad = b2d_root / "v1" / "Accident_Town03_Route101_Weather23" / "anno" / "00002.json.gz"
    bad.write_bytes(b"not gzip")
    src = open_source("bench2drive", b2d_root, read_anno=True)
    frames = {f.key: f for f in src.frames()}
    assert frames["v1/Accident_Town03_Route101_Weather23_10"].meta["speed"] == 10.0
    assert frames["v1/Accident_Town03_Route101_Weather23_10"].meta["command_near"] == 4
    assert frames["v1/Accident_Town03_Route101_Weather23_1"].meta["theta"] is None
    assert "speed" not in frames["v1/Accident_Town03_Route101_Weather23_2"].meta
    assert any(str(bad) in p and "anno unreadable" in p for p in src.problems)


def test_bench2drive_bad_roots(tmp_path, b2d_root):
    with pytest.raises(SourceError, match="no Bench2Drive clip"):
        open_source("bench2drive", tmp_path / "b2d" / "splits")
    with pytest.raises(SourceError, match="single clip"):
        open_source("bench2drive", b2d_root / "v1" / "Accident_Town03_Route101_Weather23")


# ------------------------------------------------------------------------------------------------- folder

def test_folder_recursive_sorted_keys(tmp_path):
    for rel in ("b/2.PNG", "b/10.jpg", "a.jpeg", "c/d/e.webp", "z.bmp", ".hidden.jpg", "notes.txt", "a.png"):
        if rel.endswith(".txt"):
            (tmp_path / rel).write_text("x")
        else:
            save_image(tmp_path / rel)
    src = open_source("folder", tmp_path)
    frames = list(src.frames())
    assert [f.key for f in frames] == ["a", "b/10", "b/2", "c/d/e", "z"]
    assert frames[1].image_path == str(tmp_path / "b" / "10.jpg")
    assert len(src.problems) == 1 and "a.png" in src.problems[0] and "already used" in src.problems[0]


def test_folder_follows_symlinked_folders_without_looping(tmp_path):
    save_image(tmp_path / "data" / "x" / "1.jpg")
    (tmp_path / "data" / "link").symlink_to(tmp_path / "data" / "x", target_is_directory=True)
    (tmp_path / "data" / "x" / "loop").symlink_to(tmp_path / "data", target_is_directory=True)
    assert [f.key for f in open_source("folder", tmp_path / "data").frames()] == ["link/1", "x/1"]


def test_folder_bad_root(tmp_path):
    (tmp_path / "file.jpg").write_bytes(b"x")
    with pytest.raises(SourceError, match="not a folder"):
        open_source("folder", tmp_path / "file.jpg")
    with pytest.raises(SourceError, match="not found"):
        open_source("folder", tmp_path / "missing")


# ----------------------------------------------------------------------------------------------- manifest

ROWS = [{"key": "f1", "image_path": "img/1.jpg", "weather": "rain"},
        {"key": "f0", "image_path": "img/0.jpg", "weather": "sun"},
        {"key": "f2", "image_path": "", "weather": "fog"}]


def write_manifest(path: Path, rows, fmt: str) -> Path:
    if fmt == "csv":
        with open(path, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    elif fmt == "jsonl":
        path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    else:
        pq.write_table(pa.Table.from_pylist(rows), path)
    return path


@pytest.mark.parametrize("fmt", ["csv", "jsonl", "parquet"])
def test_manifest_formats(tmp_path, fmt):
    save_image(tmp_path / "img" / "1.jpg")
    absolute = save_image(tmp_path / "elsewhere" / "0.jpg")
    rows = [dict(ROWS[0]), dict(ROWS[1], image_path=str(absolute)), dict(ROWS[2], image_path="img/missing.jpg")]
    src = open_source("manifest", write_manifest(tmp_path / f"m.{fmt}", rows, fmt))
    frames = list(src.frames())
    assert frames == [
        Frame("f1", str(tmp_path / "img" / "1.jpg"), "manifest", {"weather": "rain"}),
        Frame("f0", str(absolute), "manifest", {"weather": "sun"}),
        Frame("f2", str(tmp_path / "img" / "missing.jpg"), "manifest", {"weather": "fog"})]
    assert len(src.problems) == 1 and "img/missing.jpg" in src.problems[0]


@pytest.mark.parametrize("fmt", ["csv", "jsonl", "parquet"])
def test_manifest_errors(tmp_path, fmt):
    no_path = [{"key": r["key"], "weather": r["weather"]} for r in ROWS]
    with pytest.raises(SourceError, match="lacks column.*image_path"):
        open_source("manifest", write_manifest(tmp_path / f"a.{fmt}", no_path, fmt))
    dup = [dict(r, image_path="x.jpg") for r in ROWS] + [dict(ROWS[0], image_path="y.jpg"),
                                                         dict(ROWS[1], image_path="y.jpg")]
    with pytest.raises(SourceError, match="duplicate keys 'f1', 'f0'"):
        open_source("manifest", write_manifest(tmp_path / f"b.{fmt}", dup, fmt))
    with pytest.raises(SourceError, match="(row|line) 3: image_path must be a non-empty string"):
        open_source("manifest", write_manifest(tmp_path / f"c.{fmt}", ROWS, fmt))


def test_manifest_bad_files(tmp_path):
    with pytest.raises(SourceError, match="unknown manifest format '.txt'"):
        (tmp_path / "m.txt").write_text("key,image_path\n")
        open_source("manifest", tmp_path / "m.txt")
    (tmp_path / "m.jsonl").write_text('{"key": "a", "image_path": "a.jpg"}\n{oops\n')
    with pytest.raises(SourceError, match="line 2: not valid JSON"):
        open_source("manifest", tmp_path / "m.jsonl")
    (tmp_path / "m.parquet").write_bytes(b"PAR1 not really")
    with pytest.raises(SourceError, match="cannot read Parquet"):
        open_source("manifest", tmp_path / "m.parquet")
    with pytest.raises(SourceError, match="manifest file not found"):
        open_source("manifest", tmp_path)


# ------------------------------------------------------------------------------------------ open_source

def test_open_source_errors(tmp_path):
    assert set(SOURCES) == {"nuscenes", "bench2drive", "folder", "manifest"}
    with pytest.raises(SourceError, match="unknown source 'kitti'; choose one of nuscenes"):
        open_source("kitti", tmp_path)
    with pytest.raises(SourceError, match="takes no option split"):
        open_source("folder", tmp_path, split="val")
    with pytest.raises(SourceError, match="not found"):
        open_source("nuscenes", tmp_path / "nope")


# ------------------------------------------------------------------------------------------------- CLI

def test_frames_cli_lists_frames_and_problems(nuscenes_root):
    root, tokens = nuscenes_root
    os.remove(next(iter(open_source("nuscenes", root).frames())).image_path)
    result = CliRunner().invoke(app, ["frames", str(root), "--source", "nuscenes", "--split", "scene-0001"])
    assert result.exit_code == 0, result.output
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    assert [r["key"] for r in lines] == tokens[3:5]
    assert lines[0]["source"] == "nuscenes" and lines[0]["meta"]["scene_name"] == "scene-0001"
    assert os.path.isabs(lines[1]["image_path"]) and os.path.isfile(lines[1]["image_path"])
    assert "image file missing" in result.stderr and "1 problem(s)" in result.stderr


def test_frames_cli_limit_and_errors(nuscenes_root, tmp_path):
    root, tokens = nuscenes_root
    runner = CliRunner()
    result = runner.invoke(app, ["frames", str(root), "--source", "nuscenes", "--limit", "4"])
    assert result.exit_code == 0 and [json.loads(x)["key"] for x in result.stdout.splitlines()] == \
        tokens[3:5] + tokens[5:7]
    result = runner.invoke(app, ["frames", str(root), "--source", "nuscenes", "--version", "v1.0-trainval"])
    assert result.exit_code == 2 and "versions found under" in result.stderr and "v1.0-mini" in result.stderr
    result = runner.invoke(app, ["frames", str(root), "--source", "waymo"])
    assert result.exit_code == 2 and "unknown source 'waymo'" in result.stderr
    result = runner.invoke(app, ["frames", str(tmp_path / "absent"), "--source", "folder"])
    assert result.exit_code == 2 and "not found" in result.stderr
    result = runner.invoke(app, ["frames", str(root), "--source", "nuscenes", "--read-anno"])
    assert result.exit_code == 2 and "takes no option read_anno" in result.stderr


def test_frames_cli_read_anno(b2d_root):
    result = CliRunner().invoke(app, ["frames", str(b2d_root), "--source", "bench2drive", "--read-anno", "--limit", "4"])
    assert result.exit_code == 0, result.output
    assert [json.loads(line)["meta"]["speed"] for line in result.stdout.splitlines()] == [0.0, 1.0, 2.0, 10.0]


def test_frames_cli_subprocess(b2d_root):
    proc = subprocess.run([sys.executable, "-m", "annotate.cli", "frames", str(b2d_root), "--source", "bench2drive"],
                          capture_output=True, text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 0, proc.stderr
    keys = [json.loads(line)["key"] for line in proc.stdout.splitlines()]
    assert keys[0] == "v1/Accident_Town03_Route101_Weather23_0" and len(keys) == 6
    assert "00001.json.gz" in proc.stderr and "1 problem(s)" in proc.stderr
    assert "speed" not in json.loads(proc.stdout.splitlines()[0])["meta"]
    bad = subprocess.run([sys.executable, "-m", "annotate.cli", "frames", str(b2d_root / "splits"),
                          "--source", "bench2drive"], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert bad.returncode == 2 and "no Bench2Drive clip" in bad.stderr and bad.stdout == ""


# ---------------------------------------------------------------------------------------- layout writer

def test_layout_is_deterministic_and_consistent(tmp_path):
    scenes = [[tiny_image(i) for i in range(3)], [tiny_image(9)]]
    a = write_nuscenes_layout(tmp_path / "a", scenes, seed=3)
    b = write_nuscenes_layout(tmp_path / "b", scenes, seed=3)
    c = write_nuscenes_layout(tmp_path / "c", scenes, seed=4)
    assert a == b and set(a).isdisjoint(c) and len(set(a)) == 4
    for name in ("sample", "sample_data", "ego_pose", "scene"):
        assert read_table(tmp_path / "a", name) == read_table(tmp_path / "b", name)
    root = tmp_path / "a"
    samples = {s["token"]: s for s in read_table(root, "sample")}
    stamps = [samples[t]["timestamp"] for t in a[:3]]
    assert [y - x for x, y in zip(stamps, stamps[1:])] == [500_000, 500_000]  # 2 Hz
    assert samples[a[0]]["prev"] == "" and samples[a[0]]["next"] == a[1] and samples[a[2]]["next"] == ""
    poses = {p["token"]: p for p in read_table(root, "ego_pose")}
    sample_data = read_table(root, "sample_data")
    for sd in sample_data:
        lidar = sd["filename"].startswith("samples/LIDAR_TOP/")
        assert (root / sd["filename"]).is_file() and (sd["width"], sd["height"]) == ((0, 0) if lidar else (16, 9))
        assert poses[sd["ego_pose_token"]]["timestamp"] == sd["timestamp"]
    # sample_data chains: each link points back, per camera, in time order
    by_token = {sd["token"]: sd for sd in sample_data}
    for sd in sample_data:
        if sd["next"]:
            nxt = by_token[sd["next"]]
            assert nxt["prev"] == sd["token"] and nxt["timestamp"] > sd["timestamp"]
            assert nxt["calibrated_sensor_token"] != "" and sd["filename"].split("/")[1] == nxt["filename"].split("/")[1]
    # ego moves forward along its heading between consecutive key frames
    front = [d for d in sample_data if d["is_key_frame"] and "/CAM_FRONT/" in d["filename"]][:3]
    for d0, d1 in zip(front, front[1:]):
        p0, p1 = poses[d0["ego_pose_token"]], poses[d1["ego_pose_token"]]
        w, _, _, z = p0["rotation"]
        yaw = 2 * math.atan2(z, w)
        dx, dy = p1["translation"][0] - p0["translation"][0], p1["translation"][1] - p0["translation"][1]
        assert dx * math.cos(yaw) + dy * math.sin(yaw) > 1.0  # at least 2 m/s forward


def test_layout_accepts_image_bytes_and_rejects_bad_input(tmp_path):
    buf = io.BytesIO()
    tiny_image(5, size=(20, 10)).save(buf, format="PNG")
    tokens = write_nuscenes_layout(tmp_path, [[buf.getvalue()]])
    (frame,) = open_source("nuscenes", tmp_path).frames()
    assert frame.key == tokens[0] and frame.image_path.endswith(".png")
    assert Path(frame.image_path).read_bytes() == buf.getvalue()
    with pytest.raises(ValueError, match="no scene"):
        write_nuscenes_layout(tmp_path / "x", [])
    with pytest.raises(ValueError, match="has no image"):
        write_nuscenes_layout(tmp_path / "x", [[tiny_image(1)], []])
    gif = io.BytesIO()
    tiny_image(1).save(gif, format="GIF")
    with pytest.raises(ValueError, match="expected JPEG or PNG"):
        write_nuscenes_layout(tmp_path / "x", [[gif.getvalue()]])
