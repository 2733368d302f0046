"""annotate.reference: every rule on hand-made ego trajectories at its thresholds, scene ends, missing
values, the Bench2Drive RoadOption mapping, the output files and the `realad reference` command.

The nuScenes trajectories are real layouts (``write_nuscenes_layout`` with a motion per scene) read
through the nuScenes source; the Bench2Drive ones are clips of gzip JSON annos.
"""
from __future__ import annotations

import gzip
import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from PIL import Image
from typer.testing import CliRunner

import schemas
from annotate.cli import app
from annotate.demo.nuscenes_layout import KEY_FRAME_INTERVAL_US, write_nuscenes_layout
from annotate.reference import (
    ROAD_OPTIONS,
    SCHEMA,
    ReferenceDataError,
    Rules,
    compute_reference,
    load_reference,
    reference_info,
    write_reference,
)

STEP_S = KEY_FRAME_INTERVAL_US / 1e6  # 0.5 s between nuScenes key frames


def path_through(xs, ys=None):
    """A motion through positions (x forward, y left) at the key frames 0, 0.5 s, 1 s, ... (heading fixed)."""
    ys = ys if ys is not None else [0.0] * len(xs)

    def motion(t):
        k = min(int(t / STEP_S), len(xs) - 2)
        u = (t - k * STEP_S) / STEP_S
        return xs[k] + u * (xs[k + 1] - xs[k]), ys[k] + u * (ys[k + 1] - ys[k]), 0.0
    return motion


def positions(step_speeds):
    """Positions at the key frames of a drive whose 0.5 s steps have these mean speeds."""
    xs = [0.0]
    for v in step_speeds:
        xs.append(xs[-1] + v * STEP_S)
    return xs


def nuscenes_reference(tmp_path, trajectories, lead_out=0, **constants):
    """The reference of the first frame of each scene; one scene per trajectory (a list of positions)."""
    motions, scenes = [], []
    for xs, ys in trajectories:
        motions.append(path_through(xs, ys))
        n_frames = len(xs) - lead_out
        scenes.append([Image.new("RGB", (16, 9), (40 * i, 90, 20)) for i in range(n_frames)])
    tokens = write_nuscenes_layout(tmp_path, scenes, motions=motions, lead_out_samples=lead_out)
    table = compute_reference(tmp_path, "nuscenes", constants=constants or None)
    rows = {r["key"]: r for r in table.to_pylist()}
    assert set(rows) == set(tokens)
    firsts, i = [], 0
    for s in scenes:
        firsts.append(rows[tokens[i]])
        i += len(s)
    return firsts, table


# -- nuScenes direction (VAD's rule) -------------------------------------------------------------------
def test_nuscenes_direction_at_the_2_m_threshold(tmp_path):
    """LIDAR_TOP x points right: a drift left is negative. 2.05 m turns, 1.95 m does not (either side)."""
    n = 7  # the frame and 6 samples = 3 s
    lateral = [2.05, 1.95, -2.05, -1.95, 0.0]
    trajs = [([0.0] * n, [0.0] * (n - 1) + [-d]) for d in lateral]  # ego y is left, so -d moves right by d
    rows, _ = nuscenes_reference(tmp_path, trajs)
    assert [r["direction"] for r in rows] == ["RIGHT_TURN", "CONTINUE_STRAIGHT", "LEFT_TURN", "CONTINUE_STRAIGHT",
                                              "CONTINUE_STRAIGHT"]
    for r, d in zip(rows, lateral):
        assert r["lateral_offset_3s_m"] == pytest.approx(d, abs=0.002)  # the lidar's 1-deg tilt
        assert r["lane"] is None  # nuScenes tables cannot tell a lane change


def test_nuscenes_direction_reads_the_sixth_sample_only(tmp_path):
    """A drift that comes back before 3 s is straight; one that starts after 3 s is not seen."""
    back = ([0.0] * 7, [0, -1, -3, -4, -3, -1, 0])
    late = ([0.0] * 9, [0.0] * 7 + [-5, -5])
    rows, _ = nuscenes_reference(tmp_path, [back, late])
    assert [r["direction"] for r in rows] == ["CONTINUE_STRAIGHT", "CONTINUE_STRAIGHT"]


def test_nuscenes_direction_at_a_scene_end_repeats_the_last_position_like_vad(tmp_path):
    """3 samples of future: VAD uses the last one (repeated), so the direction is still given;
    future_s says how short the future was. With direction_min_future_samples=6 it is null."""
    traj = ([0.0] * 4, [0, 0, 0, -2.5])
    rows, _ = nuscenes_reference(tmp_path / "a", [traj])
    assert rows[0]["direction"] == "RIGHT_TURN" and rows[0]["future_s"] == pytest.approx(1.5)
    rows, table = nuscenes_reference(tmp_path / "b", [traj], direction_min_future_samples=6)
    assert rows[0]["direction"] is None
    assert reference_info(table)["rules"]["direction_min_future_samples"] == 6
    # the last sample of a scene: no future at all, VAD says straight; speed and emergency are null
    last = [r for r in table.to_pylist() if r["future_s"] == 0.0]
    assert len(last) == 1 and last[0]["speed"] is None and last[0]["emergency"] is None


# -- speed -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("last_step, expected", [(6.01, "ACCELERATE"), (5.99, "MAINTAIN_SPEED"),
                                                 (3.99, "DECELERATE"), (4.01, "MAINTAIN_SPEED")])
def test_speed_change_at_the_1_mps_threshold(tmp_path, last_step, expected):
    """Mean speed over the first 0.5 s (5 m/s) against the last 0.5 s step of the 3 s horizon."""
    xs = positions([5.0, 5.0, 5.0, 5.0, 5.0, last_step])
    rows, _ = nuscenes_reference(tmp_path, [(xs, None)])
    r = rows[0]
    assert r["speed"] == expected
    assert r["speed_now_mps"] == pytest.approx(5.0) and r["speed_later_mps"] == pytest.approx(last_step)
    assert r["speed_change_mps"] == pytest.approx(last_step - 5.0)
    assert r["emergency"] == "NO_ACTION"


def test_speed_and_emergency_are_null_when_the_scene_ends_inside_the_horizon(tmp_path):
    xs = positions([5.0, 5.0, 5.0, 5.0, 9.0])  # 2.5 s of future: the 3 s speed is not recorded
    rows, _ = nuscenes_reference(tmp_path, [(xs, None)])
    r = rows[0]
    assert r["speed"] is None and r["speed_later_mps"] is None and r["speed_change_mps"] is None
    assert r["emergency"] is None  # a stop at 3 s cannot be ruled out
    assert r["peak_decel_mps2"] == pytest.approx(0.0) and r["direction"] == "CONTINUE_STRAIGHT"


# -- emergency -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("steps, expected", [
    ([10.0, 7.99, 6.0, 6.0, 6.0, 6.0], "EMERGENCY_BRAKE"),   # 4.02 m/s^2 in the first second
    ([10.0, 8.01, 6.1, 6.1, 6.1, 6.1], "NO_ACTION"),         # 3.98 m/s^2
    ([10.0, 10.0, 7.9, 5.8, 3.7, 1.6], "EMERGENCY_BRAKE"),   # 4.2 m/s^2 from 1.0 s: still inside 1.5 s
    ([10.0, 10.0, 10.0, 6.0, 2.0, 1.0], "NO_ACTION"),        # 8 m/s^2, but only after the 1.5 s brake horizon
    ([2.0, 1.6, 1.2, 0.8, 0.4, 0.19], "PARK"),               # a gentle stop: 0.19 m/s at 3 s
    ([2.0, 1.6, 1.2, 0.8, 0.4, 0.21], "NO_ACTION"),
    ([0.0, 0.0, 0.0, 0.0, 0.0, 0.0], "PARK"),                # standing still through the horizon
    ([12.0, 9.0, 6.0, 3.0, 0.0, 0.0], "EMERGENCY_BRAKE"),    # a hard stop is an emergency first
])
def test_emergency_at_its_thresholds(tmp_path, steps, expected):
    rows, _ = nuscenes_reference(tmp_path, [(positions(steps), None)])
    assert rows[0]["emergency"] == expected, rows[0]
    if steps == [0.0] * 6:
        assert rows[0]["speed"] == "MAINTAIN_SPEED"


def test_constants_change_the_rules_and_are_recorded(tmp_path):
    steps = [10.0, 8.5, 7.0, 7.0, 7.0, 7.0]  # 3 m/s^2
    rows, table = nuscenes_reference(tmp_path, [(positions(steps), None)], hard_brake_mps2=2.5)
    assert rows[0]["emergency"] == "EMERGENCY_BRAKE"
    assert reference_info(table)["rules"] == {**Rules().to_dict(), "hard_brake_mps2": 2.5}
    assert Rules.with_overrides(["horizon_s=2", "direction_samples=4"]) == Rules(horizon_s=2.0, direction_samples=4)
    for bad, msg in ((["nope=1"], "unknown constant 'nope'"), (["horizon_s"], "expected NAME=VALUE"),
                     (["horizon_s=fast"], "not a number"), (["direction_samples=2.5"], "not an int"),
                     (["hard_brake_mps2=-1"], "must be > 0"), (["horizon_s=nan"], "finite")):
        with pytest.raises(ReferenceDataError, match=msg):
            Rules.with_overrides(bad)


# -- missing values -----------------------------------------------------------------------------------
def _edit_table(root: Path, name: str, edit) -> None:
    path = root / "v1.0-mini" / f"{name}.json"
    path.write_text(json.dumps(edit(json.loads(path.read_text()))))


def test_a_missing_lidar_key_frame_or_ego_pose_gives_nulls_and_problems_not_guesses(tmp_path):
    xs = positions([5.0] * 10)
    tokens = write_nuscenes_layout(tmp_path, [[Image.new("RGB", (16, 9))] * 11, [Image.new("RGB", (16, 9))] * 11],
                                   motions=[path_through(xs), path_through(xs)])
    sd = json.loads((tmp_path / "v1.0-mini" / "sample_data.json").read_text())
    lidar = [r for r in sd if r["filename"].startswith("samples/LIDAR_TOP/")]
    gone_sd = next(r for r in lidar if r["sample_token"] == tokens[2])  # scene 1, 1 s ahead of its first frame
    gone_pose = next(r for r in lidar if r["sample_token"] == tokens[11 + 4])["ego_pose_token"]  # scene 2, 2 s
    _edit_table(tmp_path, "sample_data", lambda rs: [r for r in rs if r["token"] != gone_sd["token"]])
    _edit_table(tmp_path, "ego_pose", lambda rs: [r for r in rs if r["token"] != gone_pose])
    table = compute_reference(tmp_path, "nuscenes")
    rows = {r["key"]: r for r in table.to_pylist()}
    assert len(rows) == 22
    first, second = rows[tokens[0]], rows[tokens[11]]
    assert first["direction"] is None and first["speed"] is None and first["emergency"] is None
    assert first["speed_now_mps"] == pytest.approx(5.0)  # what could be measured still is
    assert second["direction"] is None and second["speed"] is None
    # the 1.5 s brake window is intact (no hard brake), but a stop by 3 s cannot be ruled out
    assert second["peak_decel_mps2"] == pytest.approx(0.0) and second["speed_later_mps"] is None
    assert second["emergency"] is None
    missing = rows[tokens[2]]
    assert all(missing[c] is None for c in ("direction", "speed", "emergency", "speed_now_mps"))
    assert rows[tokens[3]]["speed"] == "MAINTAIN_SPEED"  # after the gap the chain is whole again
    problems = reference_info(table)["problems"]
    assert any("no LIDAR_TOP key frame" in p and tokens[2] in p for p in problems)
    assert any(gone_pose in p and "ego_pose" in p for p in problems)


def test_emergency_needs_its_inputs():
    from annotate.reference import emergency_command, speed_profile_figures

    r = Rules()
    assert emergency_command(None, 0.0, r) is None
    assert emergency_command(4.0, None, r) == "EMERGENCY_BRAKE"
    assert emergency_command(1.0, None, r) is None
    # a None speed inside the brake window: a hard brake cannot be ruled out
    figs = speed_profile_figures([0.0, 0.5, 1.0, 1.5], [5.0, None, 5.0, 5.0], horizon_s=r.horizon_s,
                                 brake_horizon_s=r.brake_horizon_s, tolerance_s=r.time_tolerance_s)
    assert figs["peak_decel_mps2"] is None and figs["speed_now_mps"] == 5.0


# -- Bench2Drive -----------------------------------------------------------------------------------------
def write_clip(root: Path, clip: str, annos: list[dict]) -> None:
    base = root / "v1" / clip
    (base / "anno").mkdir(parents=True)
    (base / "camera" / "rgb_front").mkdir(parents=True)
    for i, anno in enumerate(annos):
        with gzip.open(base / "anno" / f"{i:05d}.json.gz", "wt", encoding="utf-8") as f:
            json.dump({"x": 0.0, "y": 0.0, "theta": 0.0, "throttle": 0.0, "steer": 0.0, "brake": 0.0,
                       "command_far": 4, "should_brake": 0, **anno}, f)
        Image.new("RGB", (16, 9)).save(base / "camera" / "rgb_front" / f"{i:05d}.jpg")


def test_bench2drive_direction_and_lane_for_every_road_option(tmp_path):
    options = [1, 2, 3, 4, 5, 6, -1, None, 7, 0, "LEFT", 2.0, 1.5, True]
    write_clip(tmp_path, "RouteOptions_Town01_Route1_Weather1", [{"command_near": c, "speed": 5.0} for c in options])
    rows = compute_reference(tmp_path, "bench2drive").to_pylist()
    assert [r["key"] for r in rows] == [f"v1/RouteOptions_Town01_Route1_Weather1_{i}" for i in range(len(options))]
    got = [(r["direction"], r["lane"]) for r in rows]
    assert got == [("LEFT_TURN", "KEEP_LANE"), ("RIGHT_TURN", "KEEP_LANE"), ("CONTINUE_STRAIGHT", "KEEP_LANE"),
                   ("CONTINUE_STRAIGHT", "KEEP_LANE"), ("CONTINUE_STRAIGHT", "CHANGE_LANE_LEFT"),
                   ("CONTINUE_STRAIGHT", "CHANGE_LANE_RIGHT")] + [(None, None)] * 3 + [(None, None)] * 2 \
        + [("RIGHT_TURN", "KEEP_LANE")] + [(None, None)] * 2
    assert set(ROAD_OPTIONS) == {1, 2, 3, 4, 5, 6}
    assert [r["command_near"] for r in rows[:7]] == [1, 2, 3, 4, 5, 6, -1]
    assert all(r["dataset"] == "bench2drive" and r["lateral_offset_3s_m"] is None for r in rows)


def test_bench2drive_speed_and_emergency_at_thresholds_and_gaps(tmp_path):
    def clip(name, speeds, **extra):
        write_clip(tmp_path, name, [{"command_near": 4, "speed": v, **{k: f(i) for k, f in extra.items()}}
                                    for i, v in enumerate(speeds)])

    clip("Acc_Town01_Route1_Weather1", [5.0] * 30 + [6.01] * 10)
    clip("Hold_Town01_Route1_Weather1", [5.0] * 30 + [5.99] * 10)
    clip("Dec_Town01_Route1_Weather1", [5.0] * 30 + [3.99] * 10)
    def brake_at(a):  # 0.6 s of braking at a m/s^2 from 0.3 s, within the 1.5 s brake horizon
        return [10.0] * 4 + [10.0 - a * k * 0.1 for k in range(1, 7)] + [10.0 - a * 0.6] * 30

    clip("Hard_Town01_Route1_Weather1", brake_at(4.02), brake=lambda i: 1.0 if 3 <= i < 10 else 0.0)
    clip("Soft_Town01_Route1_Weather1", brake_at(3.98))
    clip("Stop_Town01_Route1_Weather1", [3.0 - 0.1 * i for i in range(29)] + [0.2] * 11)
    clip("Gap_Town01_Route1_Weather1", [5.0] * 10 + [None] + [5.0] * 29)
    rows = {r["key"].split("_")[0]: r for r in compute_reference(tmp_path, "bench2drive").to_pylist()
            if r["key"].endswith("_0")}
    assert rows["v1/Acc"]["speed"] == "ACCELERATE" and rows["v1/Hold"]["speed"] == "MAINTAIN_SPEED"
    assert rows["v1/Dec"]["speed"] == "DECELERATE"
    assert rows["v1/Hard"]["emergency"] == "EMERGENCY_BRAKE" and rows["v1/Hard"]["brake_peak"] == 1.0
    assert rows["v1/Soft"]["emergency"] == "NO_ACTION" and rows["v1/Soft"]["peak_decel_mps2"] < 4.0
    assert rows["v1/Stop"]["emergency"] == "PARK" and rows["v1/Stop"]["speed"] == "DECELERATE"
    gap = rows["v1/Gap"]  # speed None at 1.0 s: inside the brake window, not at the ends
    assert gap["emergency"] is None and gap["peak_decel_mps2"] is None and gap["speed"] == "MAINTAIN_SPEED"
    assert all(r["future_s"] == pytest.approx(3.9) for r in rows.values())
    # the clip's last 3 s: no later speed, so speed and a stop are null; a None speed now: speed null
    tail = {r["key"]: r for r in compute_reference(tmp_path, "bench2drive").to_pylist()}
    assert tail["v1/Acc_Town01_Route1_Weather1_39"]["speed"] is None
    assert tail["v1/Acc_Town01_Route1_Weather1_39"]["emergency"] is None
    assert tail["v1/Gap_Town01_Route1_Weather1_10"]["speed"] is None
    assert tail["v1/Gap_Town01_Route1_Weather1_10"]["direction"] == "CONTINUE_STRAIGHT"


# -- files and the command --------------------------------------------------------------------------------
@pytest.fixture()
def demo_root(tmp_path):
    from annotate.demo.run import write_demo_dataset

    root = tmp_path / "nuscenes"
    write_demo_dataset(root, 24)
    return root


def test_the_demo_layout_tells_the_truth_about_every_frame(demo_root):
    """Each demo scene's motion gives back its own direction, speed and emergency, for every frame."""
    truth = json.loads((demo_root / "ground_truth.json").read_text())
    table = compute_reference(demo_root, "nuscenes", version="v1.0-mini")
    rows = table.to_pylist()
    assert sorted(r["key"] for r in rows) == sorted(truth)
    seen = {cat: set() for cat in ("direction", "speed", "emergency")}
    for r in rows:
        for cat in seen:
            assert r[cat] == truth[r["key"]]["commands"][cat], (cat, r, truth[r["key"]]["commands"])
            seen[cat].add(r[cat])
    assert len(seen["direction"]) == 3 and len(seen["speed"]) == 3 and len(seen["emergency"]) >= 2


def test_files_round_trip_with_their_rules(demo_root, tmp_path):
    table = compute_reference(demo_root, "nuscenes", constants={"turn_offset_m": 2.5})
    for name in ("ref.parquet", "ref.jsonl"):
        path = write_reference(table, tmp_path / name)
        back = load_reference(path)
        assert back.schema.remove_metadata() == SCHEMA.remove_metadata()
        assert back.to_pylist() == table.to_pylist()
        assert reference_info(back)["rules"]["turn_offset_m"] == 2.5
    assert json.loads(pq.read_schema(tmp_path / "ref.parquet").metadata[b"realad.reference"])["dataset"] == "nuscenes"
    first = json.loads((tmp_path / "ref.jsonl").read_text().splitlines()[0])
    assert first["realad_reference"]["format"] == "realad-reference/1"


def test_load_reference_names_what_is_wrong(tmp_path):
    (tmp_path / "a.jsonl").write_text('{"key": "k", "dataset": "nuscenes", "direction": "LEFT"}\n')
    (tmp_path / "b.jsonl").write_text('{"key": "k", "dataset": "nuscenes"}\nnot json\n')
    (tmp_path / "c.parquet").write_bytes(b"PAR1 nonsense")
    (tmp_path / "d.csv").write_text("key\n")
    for name, msg in (("a.jsonl", "non-canonical option"), ("b.jsonl", r"b.jsonl: line 2: not valid JSON"),
                      ("c.parquet", "not a readable Parquet"), ("d.csv", "must end in .parquet or .jsonl"),
                      ("e.jsonl", "no such reference file")):
        with pytest.raises(ReferenceDataError, match=msg):
            load_reference(tmp_path / name)


def test_realad_reference_command(demo_root, tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["reference", str(demo_root), "--source", "nuscenes", "--version", "v1.0-mini",
                              "--set-constant", "stop_speed_mps=0.5"])
    assert res.exit_code == 0, res.output
    lines = [json.loads(line) for line in res.stdout.splitlines()]
    assert lines[0]["realad_reference"]["rules"]["stop_speed_mps"] == 0.5
    frames = lines[1:]
    assert len(frames) == 24 and set(frames[0]) == set(SCHEMA.names)
    assert all(f[c] in schemas.OPTIONS[c] for f in frames for c in ("direction", "speed", "emergency"))
    assert "problem(s)" in res.stderr and "more problem(s)" in res.stderr  # the lead-out samples, summarised

    out = tmp_path / "ref.parquet"
    res = runner.invoke(app, ["reference", str(demo_root), "--source", "nuscenes", "--out", str(out)])
    assert res.exit_code == 0 and load_reference(out).num_rows == 24 and "24 frames" in res.stderr
    (tmp_path / "file").write_text("")
    for args, msg in ((["--out", str(tmp_path / "x.csv")], "must end in .parquet or .jsonl"),
                      (["--out", str(tmp_path / "no" / "x.jsonl")], "does not exist"),
                      (["--out", str(tmp_path / "file" / "x.jsonl")], "does not exist"),
                      (["--set-constant", "horizon=3"], "unknown constant 'horizon'"),
                      (["--source", "folder"], "no reference rules for source 'folder'"),
                      (["--version", "v1.0-trainval"], "no nuScenes tables for version")):
        argv = ["reference", str(demo_root), "--source", "nuscenes", *args]
        if "--source" in args:
            argv = ["reference", str(demo_root), *args]
        res = runner.invoke(app, argv)
        assert res.exit_code == 2, (args, res.output)
        assert res.stderr.startswith("error: ") and msg in res.stderr and len(res.stderr.splitlines()) == 1
    res = runner.invoke(app, ["reference", str(demo_root), "--source", "nuscenes", "--constants"])
    assert res.exit_code == 0 and "hard_brake_mps2 = 4.0" in res.stdout


def test_realad_reference_on_bench2drive(tmp_path):
    write_clip(tmp_path, "Clip_Town01_Route1_Weather1", [{"command_near": 1, "speed": 5.0}] * 35)
    res = CliRunner().invoke(app, ["reference", str(tmp_path), "--source", "bench2drive"])
    assert res.exit_code == 0, res.output
    frames = [json.loads(line) for line in res.stdout.splitlines()[1:]]
    assert len(frames) == 35 and frames[0]["direction"] == "LEFT_TURN" and frames[0]["speed"] == "MAINTAIN_SPEED"
    assert frames[0]["emergency"] == "NO_ACTION" and frames[-1]["speed"] is None


def test_malformed_pose_tables_give_nulls_and_problems(tmp_path):
    """A rotation that is not a quaternion: a problem naming the record, nulls, no traceback."""
    xs = positions([5.0] * 8)
    write_nuscenes_layout(tmp_path, [[Image.new("RGB", (16, 9))] * 9], motions=[path_through(xs)])
    _edit_table(tmp_path, "ego_pose", lambda rs: [{**r, "rotation": [0, 0, 0, 0]} for r in rs])
    table = compute_reference(tmp_path, "nuscenes")
    assert table.num_rows == 9
    assert all(r[c] is None for r in table.to_pylist() for c in ("direction", "speed", "emergency"))
    assert any("malformed" in p and "zero quaternion" in p for p in reference_info(table)["problems"])


def test_realad_reference_with_no_frame_exits_1(tmp_path):
    clip = tmp_path / "v1" / "Empty_Town01_Route1_Weather1"
    (clip / "anno").mkdir(parents=True)
    (clip / "camera" / "rgb_front").mkdir(parents=True)
    res = CliRunner().invoke(app, ["reference", str(tmp_path), "--source", "bench2drive"])
    assert res.exit_code == 1 and "no frame to give a reference for" in res.stderr
