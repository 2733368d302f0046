"""Write a small but complete nuScenes v1.0 dataset whose CAM_FRONT key frames are given images.

Used by ``realad demo`` (to run the whole pipeline on a nuScenes-shaped root) and by the tests, which load
the result with the official devkit. All 13 tables the devkit's ``NuScenes(...)`` loads are written and
kept consistent: prev/next chains, 2 Hz key frames, camera sweeps between them, a second camera channel,
a LIDAR_TOP key frame per sample (calibrated as on the real car: mounted yawed -90 deg, so its x axis
points to the car's right), ego poses moving forward along their heading (or along a motion the caller
gives per scene), one annotated car per scene (or the objects the caller says each image shows) and a
map mask per location.
Tokens are 32-hex md5 digests of (seed, table, counter), so the same call writes the same dataset.
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import random
from collections.abc import Callable, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from PIL import Image

ImageLike = Image.Image | bytes

KEY_FRAME_INTERVAL_US = 500_000  # samples are annotated at 2 Hz
START_TIMESTAMP_US = 1_533_151_603_547_590
SCENE_SPACING_US = 3_600_000_000  # one hour between scenes: their timelines never overlap
# Rotation (w, x, y, z) of camera axes (x right, y down, z forward) into the ego frame (x forward, z up).
CAMERAS: dict[str, dict[str, Any]] = {
    "CAM_FRONT": {"translation": [1.70, 0.016, 1.51], "rotation": [0.5, -0.5, 0.5, -0.5]},
    "CAM_BACK": {"translation": [0.03, 0.0, 1.57], "rotation": [0.5, -0.5, -0.5, 0.5]},
}
CATEGORIES = [("vehicle.car", "Vehicle designed primarily for personal use, e.g. sedans, hatch-backs."),
              ("human.pedestrian.adult", "Adult subcategory."),
              ("movable_object.trafficcone", "All types of traffic cone."),
              ("movable_object.barrier", "Temporary road barrier placed in the scene in order to redirect traffic.")]
ATTRIBUTES = [("vehicle.moving", "Vehicle is moving."), ("vehicle.parked", "Vehicle is stationary, no driver."),
              ("pedestrian.moving", "The human is moving."), ("pedestrian.standing", "The human is standing.")]
#: What an object an image shows takes as attribute (categories without one take none).
_OBJECT_ATTRIBUTE = {"vehicle.car": "vehicle.moving", "human.pedestrian.adult": "pedestrian.standing"}
#: Default CAM_FRONT focal length in image widths (the nuScenes car's 1266.4 px at 1600 px).
FOCAL_PER_WIDTH = 1266.4 / 1600
VISIBILITIES = [("1", "v0-40", "visibility of whole object is between 0 and 40%"),
                ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
                ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
                ("4", "v80-100", "visibility of whole object is between 80 and 100%")]
#: LIDAR_TOP as calibrated on the nuScenes car (w, x, y, z): yawed about -90 deg, 1.84 m up.
LIDAR = {"channel": "LIDAR_TOP", "translation": [0.943713, 0.0, 1.84023],
         "rotation": [0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817]}
LOCATION = "singapore-onenorth"
#: A scene's ego motion: seconds since its first sample -> (x, y, yaw) relative to its start pose
#: (x forward, y left, metres; yaw in radians, counter-clockwise).
Motion = Callable[[float], tuple[float, float, float]]


class _Tokens:
    """Deterministic nuScenes-style tokens: md5 of (seed, table, running counter)."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.counts: dict[str, int] = {}

    def __call__(self, table: str) -> str:
        n = self.counts.get(table, 0)
        self.counts[table] = n + 1
        return hashlib.md5(f"realad-nuscenes:{self.seed}:{table}:{n}".encode()).hexdigest()


def write_nuscenes_layout(root: str | Path, scenes: Sequence[Sequence[ImageLike]],
                          version: str = "v1.0-mini", *, seed: int = 0,
                          scene_names: Sequence[str] | None = None, sweeps_per_interval: int = 2,
                          extra_channels: Sequence[str] = ("CAM_BACK",),
                          motions: Sequence[Motion | None] | None = None,
                          lead_out_samples: int = 0, objects: Sequence[Sequence[Sequence[Any]]] | None = None,
                          focal_per_width: float = FOCAL_PER_WIDTH) -> list[str]:
    """Write ``root/<version>/*.json``, ``root/samples/``, ``root/sweeps/`` and ``root/maps/``.

    scenes: one list of images per scene (PIL images, saved as JPEG, or encoded JPEG/PNG bytes, written
      as they are); image ``j`` of scene ``i`` becomes the CAM_FRONT key frame of the scene's ``j``-th sample.
    scene_names: defaults to ``scene-0001``, ``scene-0002``, ... in the given order.
    sweeps_per_interval: non-key camera frames written between consecutive key frames (they reuse the
      preceding key frame's image and point to the preceding sample, as sweeps are not annotated).
    extra_channels: other cameras (from :data:`CAMERAS`) recorded alongside, reusing the same images, so
      a reader has to pick the CAM_FRONT records.
    motions: per scene, the ego motion (:data:`Motion`) from a random start pose; None (or a None
      entry): constant speed along a slowly turning heading, drawn from ``seed``.
    lead_out_samples: samples appended to every scene after its images, recorded by LIDAR_TOP only
      (no camera), so the last image still has that many samples of recorded future ego motion.
    objects: per scene, per image, what the image shows: objects with ``category`` (a category of
      :data:`CATEGORIES`), ``right_m`` / ``ahead_m`` (from the CAM_FRONT camera), ``size`` (width,
      length, height, metres) and ``visibility`` (1-4), e.g. :class:`annotate.demo.scenes.DrawnObject`;
      each becomes an instance with one ``sample_annotation`` in the image's sample, standing on the
      ground, aligned with the ego. Given, the default car is not written.
    focal_per_width: the cameras' focal length in image widths (the renderer's, so boxes project
      where the objects were drawn).
    Returns the sample tokens of the images, scene by scene in the given order, samples in time order.
    """
    if not scenes:
        raise ValueError("write_nuscenes_layout: no scene given")
    names = list(scene_names) if scene_names is not None else [f"scene-{i + 1:04d}" for i in range(len(scenes))]
    if len(names) != len(scenes) or len(set(names)) != len(names):
        raise ValueError(f"write_nuscenes_layout: need {len(scenes)} distinct scene names, got {names}")
    channels = ["CAM_FRONT"] + [c for c in extra_channels if c != "CAM_FRONT"]
    unknown = [c for c in channels if c not in CAMERAS]
    if unknown:
        raise ValueError(f"write_nuscenes_layout: unknown channel(s) {unknown}; known: {list(CAMERAS)}")
    if motions is not None and len(motions) != len(scenes):
        raise ValueError(f"write_nuscenes_layout: {len(motions)} motions for {len(scenes)} scenes")
    if objects is not None and [len(o) for o in objects] != [len(s) for s in scenes]:
        raise ValueError("write_nuscenes_layout: objects must give one list per image of every scene")
    if lead_out_samples < 0:
        raise ValueError(f"write_nuscenes_layout: lead_out_samples must be >= 0, got {lead_out_samples}")

    root = Path(root)
    tokens = _Tokens(seed)
    rng = random.Random(seed)
    t: dict[str, list[dict[str, Any]]] = {name: [] for name in (
        "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
        "sample_annotation", "sample_data", "scene", "sensor", "visibility")}

    categories = {name: tokens("category") for name, _ in CATEGORIES}
    t["category"] = [{"token": categories[name], "name": name, "description": d} for name, d in CATEGORIES]
    attributes = {name: tokens("attribute") for name, _ in ATTRIBUTES}
    t["attribute"] = [{"token": attributes[name], "name": name, "description": d} for name, d in ATTRIBUTES]
    t["visibility"] = [{"token": tok, "level": level, "description": d} for tok, level, d in VISIBILITIES]
    sensors = {channel: tokens("sensor") for channel in channels + [LIDAR["channel"]]}
    t["sensor"] = [{"token": sensors[c], "channel": c, "modality": "camera"} for c in channels]
    t["sensor"].append({"token": sensors[LIDAR["channel"]], "channel": LIDAR["channel"], "modality": "lidar"})
    map_token = tokens("map")

    sample_tokens: list[str] = []
    for scene_index, (scene_name, images) in enumerate(zip(names, scenes)):
        if not images:
            raise ValueError(f"write_nuscenes_layout: scene {scene_name} has no image")
        start = START_TIMESTAMP_US + scene_index * SCENE_SPACING_US
        log_token = tokens("log")
        logfile = f"n000-{datetime.fromtimestamp(start / 1e6, tz=timezone.utc):%Y-%m-%d-%H-%M-%S}+0000"
        t["log"].append({"token": log_token, "logfile": logfile, "vehicle": "n000",
                         "date_captured": logfile[5:15], "location": LOCATION})
        encoded = [_encode(image) for image in images]
        calibrations = {}
        for channel in channels:
            calibrations[channel] = tokens("calibrated_sensor")
            width, height = encoded[0][2], encoded[0][3]
            focal = focal_per_width * width
            t["calibrated_sensor"].append({
                "token": calibrations[channel], "sensor_token": sensors[channel],
                "translation": CAMERAS[channel]["translation"], "rotation": CAMERAS[channel]["rotation"],
                "camera_intrinsic": [[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]]})
        lidar_calibration = tokens("calibrated_sensor")
        t["calibrated_sensor"].append({"token": lidar_calibration, "sensor_token": sensors[LIDAR["channel"]],
                                       "translation": LIDAR["translation"], "rotation": LIDAR["rotation"],
                                       "camera_intrinsic": []})
        trajectory = _Trajectory(rng, start, motions[scene_index] if motions is not None else None)

        scene_samples = [tokens("sample") for _ in range(len(images) + lead_out_samples)]
        scene_token = tokens("scene")
        for j, sample_token in enumerate(scene_samples):
            t["sample"].append({"token": sample_token, "timestamp": start + j * KEY_FRAME_INTERVAL_US,
                                "prev": scene_samples[j - 1] if j else "",
                                "next": scene_samples[j + 1] if j + 1 < len(scene_samples) else "",
                                "scene_token": scene_token})
        t["scene"].append({"token": scene_token, "log_token": log_token, "nbr_samples": len(scene_samples),
                           "first_sample_token": scene_samples[0], "last_sample_token": scene_samples[-1],
                           "name": scene_name, "description": f"Synthetic scene {scene_name} written by realad."})

        for channel_index, channel in enumerate(channels):
            offset = 12_000 + 25_000 * channel_index  # cameras fire slightly after the sample time
            chain: list[dict[str, Any]] = []
            for j, (data, ext, width, height) in enumerate(encoded):
                frames = [(0, True)] if j + 1 == len(encoded) else \
                    [(0, True)] + [(k + 1, False) for k in range(sweeps_per_interval)]
                for k, key_frame in frames:
                    stamp = start + j * KEY_FRAME_INTERVAL_US + offset + \
                        k * KEY_FRAME_INTERVAL_US // (sweeps_per_interval + 1)
                    folder = "samples" if key_frame else "sweeps"
                    filename = f"{folder}/{channel}/{logfile}__{channel}__{stamp}.{ext}"
                    path = root / filename
                    path.parent.mkdir(parents=True, exist_ok=True)
                    path.write_bytes(data)
                    chain.append({"token": tokens("sample_data"), "sample_token": scene_samples[j],
                                  "ego_pose_token": _ego_pose(t, tokens, trajectory, stamp),
                                  "calibrated_sensor_token": calibrations[channel], "timestamp": stamp,
                                  "fileformat": ext, "is_key_frame": key_frame, "height": height,
                                  "width": width, "filename": filename})
            _link(chain)
            t["sample_data"].extend(chain)
        lidar_chain = []
        for j, sample_token in enumerate(scene_samples):  # the lidar fires at the sample's timestamp
            stamp = start + j * KEY_FRAME_INTERVAL_US
            filename = f"samples/LIDAR_TOP/{logfile}__LIDAR_TOP__{stamp}.pcd.bin"
            (root / filename).parent.mkdir(parents=True, exist_ok=True)
            (root / filename).write_bytes(b"")  # no points: nothing here reads them
            lidar_chain.append({"token": tokens("sample_data"), "sample_token": sample_token,
                                "ego_pose_token": _ego_pose(t, tokens, trajectory, stamp),
                                "calibrated_sensor_token": lidar_calibration, "timestamp": stamp,
                                "fileformat": "pcd", "is_key_frame": True, "height": 0, "width": 0,
                                "filename": filename})
        _link(lidar_chain)
        t["sample_data"].extend(lidar_chain)

        if objects is None:
            _annotate_car(t, tokens, trajectory, scene_samples, start, categories, attributes)
        else:
            for j, shown in enumerate(objects[scene_index]):
                _annotate_objects(t, tokens, trajectory, scene_samples[j], start + j * KEY_FRAME_INTERVAL_US, shown,
                                  categories, attributes)
        sample_tokens.extend(scene_samples[:len(images)])

    map_file = f"maps/{map_token}.png"
    (root / "maps").mkdir(parents=True, exist_ok=True)
    Image.new("L", (16, 16), 255).save(root / map_file)
    t["map"] = [{"token": map_token, "log_tokens": [log["token"] for log in t["log"]],
                 "category": "semantic_prior", "filename": map_file}]

    table_dir = root / version
    table_dir.mkdir(parents=True, exist_ok=True)
    for name, records in t.items():
        (table_dir / f"{name}.json").write_text(json.dumps(records, indent=1) + "\n", encoding="utf-8")
    return sample_tokens


class _Trajectory:
    """Ego motion of one scene: a given :data:`Motion` from a random start pose, or by default
    constant speed along a slowly turning heading (closed form)."""

    def __init__(self, rng: random.Random, start_us: int, motion: Motion | None = None) -> None:
        self.start_us = start_us
        self.x0, self.y0 = rng.uniform(300.0, 1500.0), rng.uniform(300.0, 1500.0)
        self.yaw0 = rng.uniform(-math.pi, math.pi)
        self.speed = rng.uniform(3.0, 9.0)  # m/s
        self.yaw_rate = rng.uniform(-0.05, 0.05)  # rad/s
        self.motion = motion

    def pose(self, stamp_us: int) -> tuple[list[float], float]:
        """(translation [x, y, z], yaw) at a timestamp."""
        dt = (stamp_us - self.start_us) / 1e6
        if self.motion is not None:
            dx, dy, dyaw = self.motion(dt)
            c, s = math.cos(self.yaw0), math.sin(self.yaw0)
            return [self.x0 + c * dx - s * dy, self.y0 + s * dx + c * dy, 0.0], self.yaw0 + dyaw
        yaw = self.yaw0 + self.yaw_rate * dt
        if abs(self.yaw_rate) < 1e-9:
            x = self.x0 + self.speed * dt * math.cos(self.yaw0)
            y = self.y0 + self.speed * dt * math.sin(self.yaw0)
        else:
            r = self.speed / self.yaw_rate
            x = self.x0 + r * (math.sin(yaw) - math.sin(self.yaw0))
            y = self.y0 - r * (math.cos(yaw) - math.cos(self.yaw0))
        return [x, y, 0.0], yaw


def _yaw_quaternion(yaw: float) -> list[float]:
    """(w, x, y, z) of a rotation by ``yaw`` about the up axis."""
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _ego_pose(t: dict[str, list[dict[str, Any]]], tokens: _Tokens, trajectory: _Trajectory, stamp: int) -> str:
    """Append the ego pose at ``stamp`` and return its token."""
    translation, yaw = trajectory.pose(stamp)
    token = tokens("ego_pose")
    t["ego_pose"].append({"token": token, "timestamp": stamp, "rotation": _yaw_quaternion(yaw),
                          "translation": translation})
    return token


def _annotate_car(t: dict[str, list[dict[str, Any]]], tokens: _Tokens, trajectory: _Trajectory,
                  samples: list[str], start: int, categories: dict[str, str], attributes: dict[str, str]) -> None:
    """One car driving 15 m ahead of the ego, annotated in every sample of the scene."""
    instance = tokens("instance")
    chain = []
    for j, sample_token in enumerate(samples):
        (x, y, _), yaw = trajectory.pose(start + j * KEY_FRAME_INTERVAL_US)
        chain.append({"token": tokens("sample_annotation"), "sample_token": sample_token,
                      "instance_token": instance, "visibility_token": "4",
                      "attribute_tokens": [attributes["vehicle.moving"]],
                      "translation": [x + 15 * math.cos(yaw), y + 15 * math.sin(yaw), 0.85],
                      "size": [1.9, 4.6, 1.7], "rotation": _yaw_quaternion(yaw),
                      "num_lidar_pts": 40, "num_radar_pts": 3})
    _link(chain)
    t["sample_annotation"].extend(chain)
    t["instance"].append({"token": instance, "category_token": categories["vehicle.car"],
                          "nbr_annotations": len(chain), "first_annotation_token": chain[0]["token"],
                          "last_annotation_token": chain[-1]["token"]})


def _annotate_objects(t: dict[str, list[dict[str, Any]]], tokens: _Tokens, trajectory: _Trajectory, sample: str,
                      stamp: int, shown: Sequence[Any], categories: dict[str, str], attributes: dict[str, str]) -> None:
    """One instance and one ``sample_annotation`` per object an image shows (camera-relative position)."""
    (x0, y0, _), yaw = trajectory.pose(stamp)
    cam_x, cam_y, _ = CAMERAS["CAM_FRONT"]["translation"]
    c, s = math.cos(yaw), math.sin(yaw)
    for obj in shown:
        category = obj.category
        if category not in categories:
            raise ValueError(f"write_nuscenes_layout: object category {category!r} is not one of {list(categories)}")
        width, length, height = obj.size
        ahead, left = cam_x + obj.ahead_m, cam_y - obj.right_m  # ego frame: x forward, y left
        instance, ann = tokens("instance"), tokens("sample_annotation")
        attr = _OBJECT_ATTRIBUTE.get(category)
        t["sample_annotation"].append({
            "token": ann, "sample_token": sample, "instance_token": instance,
            "visibility_token": str(int(obj.visibility)), "attribute_tokens": [attributes[attr]] if attr else [],
            "translation": [x0 + c * ahead - s * left, y0 + s * ahead + c * left, height / 2],
            "size": [width, length, height], "rotation": _yaw_quaternion(yaw),
            "num_lidar_pts": 20, "num_radar_pts": 0, "prev": "", "next": ""})
        t["instance"].append({"token": instance, "category_token": categories[category], "nbr_annotations": 1,
                              "first_annotation_token": ann, "last_annotation_token": ann})


def _link(chain: list[dict[str, Any]]) -> None:
    """Set ``prev`` / ``next`` tokens along a time-ordered list of records ("" at the ends)."""
    for i, record in enumerate(chain):
        record["prev"] = chain[i - 1]["token"] if i else ""
        record["next"] = chain[i + 1]["token"] if i + 1 < len(chain) else ""


def _encode(image: ImageLike) -> tuple[bytes, str, int, int]:
    """(file bytes, extension, width, height): PIL images become JPEG, JPEG/PNG bytes are kept as they are."""
    if isinstance(image, (bytes, bytearray)):
        data = bytes(image)
        with Image.open(io.BytesIO(data)) as probe:
            ext = {"JPEG": "jpg", "PNG": "png"}.get(probe.format or "")
            if ext is None:
                raise ValueError(f"write_nuscenes_layout: image bytes are {probe.format}, expected JPEG or PNG")
            return data, ext, probe.width, probe.height
    buffer = io.BytesIO()
    image.convert("RGB").save(buffer, format="JPEG", quality=90)
    return buffer.getvalue(), "jpg", image.width, image.height
