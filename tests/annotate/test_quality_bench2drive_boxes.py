"""Bench2Drive boxes for grounding (annotate.quality.bench2drive_boxes), on anno files written here with
CARLA's conventions: a left-handed world, the ego's ``world2ego``, CAM_FRONT's ``world2cam`` in Unreal's
camera axes and its intrinsic, built from a pose and a mount as CARLA builds them."""
from __future__ import annotations

import gzip
import json
import math

import numpy as np
import pytest
from PIL import Image

from annotate.quality.bench2drive_boxes import bench2drive_boxes, bench2drive_class

CLIP = "v1/Accident_Town03_Route101_Weather23"
W, H, FOV = 1600, 900, 70.0


def _pose(x: float, y: float, z: float, yaw_deg: float) -> np.ndarray:
    """A 4x4 local-to-world of a CARLA transform (yaw about z, in CARLA's left-handed axes)."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    m = np.eye(4)
    m[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    m[:3, 3] = [x, y, z]
    return m


def _frame(ego_xy=(100.0, 50.0), yaw=30.0, actors=()) -> dict:
    """An anno whose ego stands at ``ego_xy`` heading ``yaw``; ``actors``: (type_id, class, ahead, right,
    extra fields) in the ego's frame, written as world centres as the release writes them."""
    ego2world = _pose(*ego_xy, 0.0, yaw)
    cam2world = ego2world @ _pose(0.8, 0.0, 1.6, 0.0)  # the front camera's mount
    f = W / (2 * math.tan(math.radians(FOV) / 2))
    boxes = [{"class": "ego_vehicle", "type_id": "vehicle.lincoln.mkz_2020", "location": [*ego_xy, 0.0],
              "world2ego": np.linalg.inv(ego2world).tolist()}]
    for type_id, cls, ahead, right, extra in actors:
        centre = (ego2world @ [ahead, right, 0.8, 1.0])[:3].tolist()
        boxes.append({"class": cls, "type_id": type_id, "center": centre, "location": centre, **extra})
    return {"x": ego_xy[0], "y": ego_xy[1], "theta": math.radians(yaw), "speed": 5.0, "bounding_boxes": boxes,
            "sensors": {"CAM_FRONT": {"intrinsic": [[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]],
                                      "world2cam": np.linalg.inv(cam2world).tolist()}}}


def _write(root, frames: dict[int, object]) -> None:
    clip = root / CLIP
    (clip / "anno").mkdir(parents=True)
    (clip / "camera" / "rgb_front").mkdir(parents=True)
    for i, anno in frames.items():
        Image.new("RGB", (16, 9)).save(clip / "camera" / "rgb_front" / f"{i:05d}.jpg")
        with gzip.open(clip / "anno" / f"{i:05d}.json.gz", "wt", encoding="utf-8") as f:
            f.write(anno if isinstance(anno, str) else json.dumps(anno))


def test_boxes_stand_where_carla_put_them_from_the_ego_and_the_camera(tmp_path):
    actors = [
        ("vehicle.tesla.model3", "vehicle", 12.0, 0.5, {"num_points": 40}),  # ahead, in the lane
        ("walker.pedestrian.0001", "walker", 8.0, 4.0, {}),  # ahead, to the right: in view, not in the lane
        ("vehicle.carlamotors.firetruck", "vehicle", -10.0, 0.0, {}),  # behind: not in the frustum
        ("vehicle.bh.crossbike", "vehicle", 10.0, -30.0, {}),  # far left: outside the 70 degree view
        ("static.prop.constructioncone", "static", 35.0, 1.0, {}),  # in the frustum, past the 30 m cone range
        ("vehicle.audi.tt", "vehicle", 6.0, -0.5, {"num_points": 0}),  # in view, but the LiDAR saw none of it
        ("traffic.traffic_light", "traffic_light", 20.0, 3.0, {}),  # not a detection class
    ]
    _write(tmp_path, {0: _frame(actors=actors), 1: _frame(ego_xy=(-40.0, 7.0), yaw=-120.0, actors=actors[:1])})
    boxes = bench2drive_boxes(tmp_path)
    assert boxes.source == "bench2drive" and boxes.samples == {f"{CLIP}_0", f"{CLIP}_1"}
    assert boxes.table.num_rows == 7  # six actors of frame 0 (the light is no detection class), the car of frame 1
    by_cls = [r for r in boxes.table.to_pylist() if r["key"] == f"{CLIP}_0"]
    got = {r["cls"]: r for r in by_cls if not (r["cls"] == "car" and r["visibility"] == 1)}
    car = got["car"]
    assert car["ahead_m"] == pytest.approx(12.0) and car["left_m"] == pytest.approx(-0.5)
    assert car["in_frustum"] and car["in_view"] and car["in_lane"]
    ped = got["pedestrian"]
    assert ped["left_m"] == pytest.approx(-4.0) and ped["in_view"] and not ped["in_lane"]
    assert not got["truck"]["in_frustum"] and not got["bicycle"]["in_frustum"]
    cone = got["traffic_cone"]
    assert cone["in_frustum"] and not cone["in_view"] and cone["distance_m"] == pytest.approx(math.hypot(35, 1))
    hidden = next(r for r in by_cls if r["cls"] == "car" and r["visibility"] == 1)
    assert hidden["in_view"] and not hidden["in_lane"]  # seen by the camera, not the closest in the lane
    # the same car from another pose and heading stands at the same place from the ego
    other = next(r for r in boxes.table.to_pylist() if r["key"] == f"{CLIP}_1")
    assert other["ahead_m"] == pytest.approx(12.0) and other["in_lane"]


def test_frames_without_calibration_or_readable_anno_are_not_samples(tmp_path):
    no_cam = _frame(actors=[("vehicle.tesla.model3", "vehicle", 12.0, 0.0, {})])
    del no_cam["sensors"]
    no_ego = _frame()
    no_ego["bounding_boxes"] = no_ego["bounding_boxes"][1:]
    _write(tmp_path, {0: no_cam, 1: no_ego, 2: "{not json", 3: _frame(), 4: [1, 2]})
    boxes = bench2drive_boxes(tmp_path)
    assert boxes.samples == {f"{CLIP}_3"} and boxes.table.num_rows == 0  # frame 3: calibrated, nobody around
    assert boxes.unplaced == {f"{CLIP}_{i}" for i in (0, 1, 2, 4)}
    assert bench2drive_boxes(tmp_path, keys=[f"{CLIP}_0"]).samples == set()


@pytest.mark.parametrize("type_id, cls, want", [
    ("vehicle.tesla.model3", "vehicle", "car"), ("walker.pedestrian.0041", "walker", "pedestrian"),
    ("vehicle.gazelle.omafiets", "vehicle", "bicycle"), ("vehicle.yamaha.yzf", "vehicle", "motorcycle"),
    ("vehicle.ford.ambulance", "vehicle", "truck"), ("vehicle.mitsubishi.fusorosa", "vehicle", "bus"),
    ("/Game/Carla/Static/Car/4Wheeled/ParkedVehicles/TeslaM3/SM_TeslaM3_parked.SM_TeslaM3_parked", "static", "car"),
    ("/Game/Carla/Static/Car/4Wheeled/ParkedVehicles/VolkswagenT2/SM_VolkswagenT2_2021_Parked.SM_VolkswagenT2_2021_Parked",
     "static", "truck"),
    ("static.prop.trafficwarning", "static", "traffic_cone"), ("static.prop.streetbarrier", "static", "barrier"),
    ("traffic.stop", "traffic_sign", None), ("static.prop.dirtdebris01", "static", None),
])
def test_actor_types_onto_detection_classes(type_id, cls, want):
    assert bench2drive_class(type_id, cls) == want


def _b2d_store(tmp_path, texts: dict[int, str]):
    """A real store of Bench2Drive rows (one per frame index of ``texts``), commands all 'keep going'."""
    import json as _json

    import prompts
    from schemas import format_command, onehot, rows_to_table, set_identity
    from store import StoreWriter

    commands = {"direction": "CONTINUE_STRAIGHT", "lane": "KEEP_LANE", "speed": "MAINTAIN_SPEED",
                "emergency": "NO_ACTION"}
    ident = set_identity(model_id="test/model", model_key="test/model", backend="hf", command_mode="free",
                         strategy_prompt_id="paper_strategy", strategy_prompt_sha256=prompts.load_prompt("paper_strategy").sha256,
                         command_prompt_id="paper_command", command_prompt_sha256="c" * 64, encoder_id="test/encoder")
    rows = []
    for i, text in texts.items():
        emb = np.random.default_rng(i).standard_normal(8).astype(np.float32)
        rows.append({"key": f"{CLIP}_{i}", "source": "bench2drive", "meta": _json.dumps({"clip": CLIP, "frame_idx": i}),
                     "image_path": str(tmp_path / "b2d" / CLIP / "camera" / "rgb_front" / f"{i:05d}.jpg"), **ident,
                     "run_id": "b2d", "strategy_text": text, "strategy_valid": True, "strategy_error": None,
                     "strategy_embedding": emb / np.linalg.norm(emb), "strategy_raw": [text], "strategy_attempts": 1,
                     "strategy_seeds": [None], "command_valid": True, "command_raw": [format_command(commands)],
                     "command_onehot": onehot(commands), "command_attempts": 1, "command_seeds": [None], **commands})
    store = tmp_path / "store"
    StoreWriter(store, embedding_dim=8, encoder_id="test/encoder", run_id="b2d").write(rows_to_table(rows, 8, "test/encoder"))
    return store


def test_realad_eval_grounds_a_bench2drive_store_against_its_anno_boxes(tmp_path):
    from typer.testing import CliRunner

    from annotate.cli import app

    car = [("vehicle.tesla.model3", "vehicle", 12.0, 0.3, {"num_points": 50})]
    no_cam = _frame(actors=car)
    del no_cam["sensors"]
    _write(tmp_path / "b2d", {0: _frame(actors=car), 1: _frame(actors=car), 2: no_cam, 3: _frame(actors=car)})
    p = "When driving in the current scenario, the driving decision-making thinking process is: "
    store = _b2d_store(tmp_path, {
        0: p + "a car drives ahead in the ego lane, so keep the lane and maintain the current speed.",  # grounded
        1: p + "a pedestrian is crossing ahead, so keep the lane and maintain the current speed.",  # hallucinated
        2: p + "a bus is ahead, so keep the lane and maintain the current speed.",  # no calibration: left out
        3: p + "the road is clear, so keep the lane and maintain the current speed.",  # misses the car in its lane
    })
    out = CliRunner().invoke(app, ["eval", str(store), "--reference-root", str(tmp_path / "b2d"),
                                   "--source", "bench2drive", "--json"])
    assert out.exit_code == 0, out.output
    (s,) = json.loads(out.output)["sets"]
    g = s["quality"]["grounding"]
    # frames 0, 1 and 3 have the car in their lane; only frame 0 names it
    assert (g["mentions"], g["grounded"], g["closest_frames"], g["closest_named"]) == (2, 1, 3, 1)
    assert g["hallucinations"] == [{"key": f"{CLIP}_1", "mention": "pedestrian"}]
    assert [(m["key"], m["cls"]) for m in g["missed"]] == [(f"{CLIP}_1", "car"), (f"{CLIP}_3", "car")]
    assert g["frames_without_boxes"] == 1
    # the notebook call gives the same figures, without a reference
    from annotate.evaluate import quality

    (nb,) = quality(store, dataset_root=tmp_path / "b2d", source="bench2drive").sets
    assert nb.quality.grounding.to_dict(keys=True)["hallucinations"] == g["hallucinations"]
    assert (nb.quality.grounding.mentions, nb.quality.grounding.closest_frames) == (2, 3)


def test_a_process_pool_reads_the_same_boxes(tmp_path, monkeypatch):
    import annotate.quality.bench2drive_boxes as b2d

    car = [("vehicle.tesla.model3", "vehicle", 12.0, 0.3, {}), ("walker.pedestrian.0001", "walker", 9.0, 3.0, {})]
    _write(tmp_path, {i: _frame(yaw=10.0 * i, actors=car) if i != 3 else "{cut" for i in range(7)})
    serial = bench2drive_boxes(tmp_path)
    monkeypatch.setattr(b2d, "POOL_FROM", 1)
    monkeypatch.setattr(b2d, "CHUNK", 2)  # 4 tasks over 2 spawned workers
    pooled = bench2drive_boxes(tmp_path, workers=2)
    assert pooled.table.equals(serial.table) and serial.table.num_rows == 12
    assert pooled.samples == serial.samples and pooled.unplaced == serial.unplaced == {f"{CLIP}_3"}
