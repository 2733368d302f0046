"""The nuScenes direction against VAD's rule computed through the official nuscenes-devkit.

``vad_command`` below follows hustvl/VAD ``tools/data_converter/vad_nuscenes_converter.py``
(``get_global_sensor_pose`` and the ``gt_ego_fut_cmd`` block) line by line, with the devkit's
``NuScenes``, ``transform_matrix`` and pyquaternion, on a generated layout whose ego paths turn
left and right, drift, stop and end early. The devkit is a dev dependency: the test fails, not
skips, without it.
"""
from __future__ import annotations

import math
import random

import numpy as np
import pytest
from PIL import Image

from annotate.demo.nuscenes_layout import write_nuscenes_layout
from annotate.reference import compute_reference


def get_global_sensor_pose(rec, nusc):
    from nuscenes.utils.geometry_utils import transform_matrix
    from pyquaternion import Quaternion

    lidar_sample_data = nusc.get("sample_data", rec["data"]["LIDAR_TOP"])
    sd_ep = nusc.get("ego_pose", lidar_sample_data["ego_pose_token"])
    sd_cs = nusc.get("calibrated_sensor", lidar_sample_data["calibrated_sensor_token"])
    global_from_ego = transform_matrix(sd_ep["translation"], Quaternion(sd_ep["rotation"]), inverse=False)
    ego_from_sensor = transform_matrix(sd_cs["translation"], Quaternion(sd_cs["rotation"]), inverse=False)
    return global_from_ego.dot(ego_from_sensor)


def vad_command(nusc, sample, fut_ts=6):
    """(command one-hot as VAD writes it, final x in the current LIDAR_TOP frame)."""
    from pyquaternion import Quaternion

    sd_rec = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    cs_record = nusc.get("calibrated_sensor", sd_rec["calibrated_sensor_token"])
    pose_record = nusc.get("ego_pose", sd_rec["ego_pose_token"])
    ego_fut_trajs = np.zeros((fut_ts + 1, 3))
    sample_cur = sample
    for i in range(fut_ts + 1):
        pose_mat = get_global_sensor_pose(sample_cur, nusc)
        ego_fut_trajs[i] = pose_mat[:3, 3]
        if sample_cur["next"] == "":
            ego_fut_trajs[i + 1:] = ego_fut_trajs[i]
            break
        sample_cur = nusc.get("sample", sample_cur["next"])
    ego_fut_trajs = ego_fut_trajs - np.array(pose_record["translation"])
    rot_mat = Quaternion(pose_record["rotation"]).inverse.rotation_matrix
    ego_fut_trajs = np.dot(rot_mat, ego_fut_trajs.T).T
    ego_fut_trajs = ego_fut_trajs - np.array(cs_record["translation"])
    rot_mat = Quaternion(cs_record["rotation"]).inverse.rotation_matrix
    ego_fut_trajs = np.dot(rot_mat, ego_fut_trajs.T).T
    if ego_fut_trajs[-1][0] >= 2:
        command = [1, 0, 0]  # Turn Right
    elif ego_fut_trajs[-1][0] <= -2:
        command = [0, 1, 0]  # Turn Left
    else:
        command = [0, 0, 1]  # Go Straight
    return command, float(ego_fut_trajs[-1][0])


VAD_COMMANDS = {(1, 0, 0): "RIGHT_TURN", (0, 1, 0): "LEFT_TURN", (0, 0, 1): "CONTINUE_STRAIGHT"}


def turning_path(rng: random.Random):
    """A drive of random speed whose heading turns at a rate that changes along the scene."""
    v = rng.uniform(0.0, 12.0)
    rates = [rng.choice([-0.35, -0.15, -0.05, 0.0, 0.05, 0.15, 0.35]) for _ in range(4)]

    def motion(t):
        x = y = yaw = 0.0
        dt = 0.05
        for k in range(int(round(t / dt))):
            yaw += rates[min(3, int(k * dt / 2.5))] * dt
            x += v * dt * math.cos(yaw)
            y += v * dt * math.sin(yaw)
        return x, y, yaw
    return motion


def test_direction_matches_vads_rule_through_the_devkit(tmp_path, nuscenes_devkit):
    NuScenes = nuscenes_devkit
    rng = random.Random(5)
    lengths = [12, 9, 7, 4, 1, 15, 10, 8]
    scenes = [[Image.new("RGB", (16, 9), (20 * i, 40, 90)) for i in range(n)] for n in lengths]
    tokens = write_nuscenes_layout(tmp_path, scenes, motions=[turning_path(rng) for _ in lengths], seed=3)
    nusc = NuScenes(version="v1.0-mini", dataroot=str(tmp_path), verbose=False)
    ours = {r["key"]: r for r in compute_reference(tmp_path, "nuscenes").to_pylist()}
    assert set(ours) == set(tokens)
    seen = set()
    for token in tokens:
        command, x = vad_command(nusc, nusc.get("sample", token))
        assert ours[token]["direction"] == VAD_COMMANDS[tuple(command)], token
        assert ours[token]["lateral_offset_3s_m"] == pytest.approx(x, abs=1e-6)
        seen.add(VAD_COMMANDS[tuple(command)])
    assert seen == {"LEFT_TURN", "RIGHT_TURN", "CONTINUE_STRAIGHT"}  # the paths really turn both ways
