"""The light nuScenes reader against the official nuscenes-devkit, on layouts written by write_nuscenes_layout.

The devkit is a declared dev dependency (pyproject ``dev`` extra): if it cannot be imported these tests fail,
they do not skip, so the check against the official reader can never silently stop running.
"""
from __future__ import annotations

import io
from collections import defaultdict

import pytest
from PIL import Image

from annotate.demo.nuscenes_layout import write_nuscenes_layout
from annotate.sources import open_source
from annotate.sources.nuscenes import official_splits


def devkit_frames(nusc):
    """(sample token -> CAM_FRONT image path, scene name -> sample tokens in sample.next order), per the devkit."""
    paths, order = {}, defaultdict(list)
    for scene in nusc.scene:
        token = scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            paths[token] = nusc.get_sample_data_path(sample["data"]["CAM_FRONT"])
            order[scene["name"]].append(token)
            token = sample["next"]
    return paths, dict(order)


def png_bytes(shade: int) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (24, 12), (shade, shade, 0)).save(buf, format="PNG")
    return buf.getvalue()


@pytest.mark.parametrize("version,sweeps,channels", [("v1.0-mini", 2, ("CAM_BACK",)),
                                                     ("v1.0-trainval", 5, ("CAM_BACK",)),
                                                     ("v1.0-mini", 0, ())])
def test_reader_matches_devkit(tmp_path, version, sweeps, channels, nuscenes_devkit):
    NuScenes = nuscenes_devkit
    scenes = [[Image.new("RGB", (32, 18), (i * 30, 0, s * 60)) for i in range(n)] for s, n in enumerate((4, 1, 3))]
    scenes.append([png_bytes(10), png_bytes(200)])
    tokens = write_nuscenes_layout(tmp_path, scenes, version=version, seed=11, sweeps_per_interval=sweeps,
                                   extra_channels=channels, scene_names=["scene-0200", "scene-0007", "scene-0100",
                                                                         "scene-0050"])
    nusc = NuScenes(version=version, dataroot=str(tmp_path), verbose=False)
    paths, order = devkit_frames(nusc)
    assert set(paths) == set(tokens) and len(tokens) == 10

    src = open_source("nuscenes", tmp_path, version=version)
    frames = list(src.frames())
    assert src.problems == []
    assert {f.key for f in frames} == set(paths)
    assert {f.key: f.image_path for f in frames} == paths
    ours = defaultdict(list)
    for f in frames:
        ours[f.meta["scene_name"]].append(f.key)
        assert f.meta["sample_data_token"] == nusc.get("sample", f.key)["data"]["CAM_FRONT"]
        assert f.meta["timestamp"] == nusc.get("sample", f.key)["timestamp"]
        assert f.meta["scene_token"] == nusc.get("sample", f.key)["scene_token"]
    assert dict(ours) == order
    assert list(ours) == sorted(order)  # scenes come in name order


def test_devkit_sees_a_complete_dataset(tmp_path, nuscenes_devkit):
    """Every table the devkit loads is there and linked: annotations, instances, logs, maps, sweeps."""
    NuScenes = nuscenes_devkit
    tokens = write_nuscenes_layout(tmp_path, [[Image.new("RGB", (32, 18))] * 3], seed=2)
    nusc = NuScenes(version="v1.0-mini", dataroot=str(tmp_path), verbose=False)
    for table in nusc.table_names:
        assert len(getattr(nusc, table)) > 0, table
    sample = nusc.get("sample", tokens[1])
    assert set(sample["data"]) == {"CAM_FRONT", "CAM_BACK", "LIDAR_TOP"}
    (ann,) = sample["anns"]
    assert nusc.get("sample_annotation", ann)["category_name"] == "vehicle.car"
    front = nusc.get("sample_data", sample["data"]["CAM_FRONT"])
    sweep = nusc.get("sample_data", front["next"])
    assert sweep["is_key_frame"] is False and sweep["filename"].startswith("sweeps/CAM_FRONT/")
    _, boxes, intrinsic = nusc.get_sample_data(front["token"])
    assert len(boxes) == 1 and intrinsic.shape == (3, 3)
    assert boxes[0].center[2] > 10  # the car 15 m ahead is in front of the front camera (camera z forward)
    scene = nusc.scene[0]
    log = nusc.get("log", scene["log_token"])
    assert nusc.get("map", log["map_token"])["mask"].mask().shape == (16, 16)


def test_vendored_official_splits_match_devkit(nuscenes_devkit):
    from nuscenes.utils.splits import create_splits_scenes

    assert official_splits() == create_splits_scenes()
