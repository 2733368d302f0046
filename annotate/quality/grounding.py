"""Grounding against the 3D boxes: do the objects a strategy names stand in front of the camera?

The objects a strategy names are read by :func:`annotate.quality.lexicon.read_objects` (a
documented word list onto the nuScenes detection classes; "vehicle" names the vehicle group). The
objects a frame holds come from the dataset's own 3D boxes (:func:`nuscenes_boxes`: the
``sample_annotation`` records of the sample, with ``instance -> category`` mapped to detection
classes as the devkit's ``category_to_detection_name`` does).

A box is **in view** when its centre, moved into the CAM_FRONT camera of the sample's key frame
(ego pose and calibration of that ``sample_data``), lies in front of the camera and projects inside
the image, and it is within the class's range of the nuScenes detection benchmark
(:data:`CLASS_RANGE`: 50 m for cars, trucks, buses, trailers and construction vehicles, 40 m for
pedestrians, motorcycles and bicycles, 30 m for cones and barriers, measured on the ground plane
from the ego). A box is **in the lane** when in view, ahead of the ego and at most
:data:`LANE_HALF_WIDTH_M` (1.75 m: half a 3.5 m lane) to either side of the ego's heading (a
straight corridor: on a curve the car ahead may fall outside it), with a visibility of at least
:data:`MIN_VISIBILITY` (nuScenes level 2: 40-60 % visible).

Figures per set, over its frames the dataset has (a frame whose CAM_FRONT has no ego pose or no
camera calibration is left out: its boxes cannot be placed; ``frames_without_boxes`` counts them):

- ``mention_precision``: of the (frame, named class) mentions, the share with a box of that class
  in view (any visibility: a partly hidden car still grounds "car"); one minus it is the
  hallucination rate; each hallucinated mention is listed (key, class);
- ``closest_recall``: of the frames with an object in the lane, the share whose strategy names the
  class of the closest one (or "vehicle" for a vehicle);
- per class: mentions, grounded mentions, precision; frames where it is the closest in the lane,
  and how many of those name it.
"""
from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from annotate.quality.lexicon import DETECTION_CLASSES, MENTIONS, read_objects
from annotate.quality.rows import QualityRows
from annotate.reference import quaternion_matrix
from annotate.sources.nuscenes import CHANNEL, NuScenesSource, keep_tokens

#: nuScenes detection benchmark ranges (``detection_cvpr_2019`` config, ``class_range``), metres.
CLASS_RANGE: dict[str, float] = {"car": 50, "truck": 50, "bus": 50, "trailer": 50, "construction_vehicle": 50,
                                 "pedestrian": 40, "motorcycle": 40, "bicycle": 40, "traffic_cone": 30, "barrier": 30}
LANE_HALF_WIDTH_M = 1.75
MIN_VISIBILITY = 2
EXAMPLES = 5

_CATEGORY_TO_CLASS = {
    "movable_object.barrier": "barrier", "vehicle.bicycle": "bicycle", "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus", "vehicle.car": "car", "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle", "human.pedestrian.adult": "pedestrian", "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian", "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone", "vehicle.trailer": "trailer", "vehicle.truck": "truck",
}


def detection_class(category: str) -> str | None:
    """The nuScenes detection class of a category name (the devkit's mapping; None for the others)."""
    return _CATEGORY_TO_CLASS.get(category)


#: What :func:`nuscenes_boxes` returns: one row per box of a sample, plus ``samples``, every sample seen.
BOX_SCHEMA = pa.schema([("key", pa.string()), ("cls", pa.string()), ("ahead_m", pa.float64()),
                        ("left_m", pa.float64()), ("distance_m", pa.float64()), ("visibility", pa.int8()),
                        ("in_frustum", pa.bool_()), ("in_view", pa.bool_()), ("in_lane", pa.bool_())])


@dataclass
class Boxes:
    """The boxes of a dataset's frames (:data:`BOX_SCHEMA`) and the keys of all its frames whose boxes
    could be placed; ``unplaced``: the frames left out for want of an ego pose or a camera calibration
    (their boxes cannot be put in the camera: what they name is neither grounded nor hallucinated)."""

    table: pa.Table
    samples: set[str]
    source: str
    unplaced: set[str] = field(default_factory=set)


def nuscenes_boxes(root: str | os.PathLike, version: str = "v1.0-mini", keys: Iterable[str] | None = None) -> Boxes:
    """The detection-class boxes of every sample (or of ``keys``) with where they stand from CAM_FRONT."""
    src = NuScenesSource(root, version=version)
    fronts = src.key_frames((CHANNEL,))[CHANNEL]
    if keys is not None:
        wanted = set(keys)
        fronts = {k: v for k, v in fronts.items() if k in wanted}
    poses = {p["token"]: p for p in src.load_table("ego_pose", keep_tokens({r["ego_pose_token"] for r in fronts.values()}))
             if isinstance(p, dict) and "token" in p}
    cams = {c["token"]: c for c in src.load_table("calibrated_sensor")}
    classes = {c["token"]: detection_class(c.get("name", "")) for c in src.load_table("category")}
    instance_class = {i["token"]: classes.get(i.get("category_token")) for i in src.load_table("instance")}
    levels = {v["token"]: int(v["level"]) if str(v.get("level", "")).isdigit() else int(v["token"])
              for v in src.load_table("visibility") if str(v.get("token", "")).isdigit()}
    per_sample: dict[str, list[dict]] = {}
    for a in src.load_table("sample_annotation"):
        tok = a.get("sample_token")
        if tok in fronts and instance_class.get(a.get("instance_token")):
            per_sample.setdefault(tok, []).append(a)
    cols: dict[str, list] = {f.name: [] for f in BOX_SCHEMA}
    unplaced = set()
    for tok, sd in fronts.items():
        cs = cams.get(sd.get("calibrated_sensor_token"))
        if poses.get(sd.get("ego_pose_token")) is None or cs is None or not cs.get("camera_intrinsic"):
            unplaced.add(tok)
    for tok, anns in per_sample.items():
        if tok in unplaced:
            continue
        sd = fronts[tok]
        ep, cs = poses[sd["ego_pose_token"]], cams[sd["calibrated_sensor_token"]]
        p = np.asarray([a["translation"] for a in anns], dtype=float)
        ego = (p - np.asarray(ep["translation"], float)) @ quaternion_matrix(ep["rotation"])  # R^T (p - t)
        cam = (ego - np.asarray(cs["translation"], float)) @ quaternion_matrix(cs["rotation"])
        k = np.asarray(cs["camera_intrinsic"], float)
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = k[0, 0] * cam[:, 0] / z + k[0, 2]
            v = k[1, 1] * cam[:, 1] / z + k[1, 2]
        w, h = float(sd.get("width") or 2 * k[0, 2]), float(sd.get("height") or 2 * k[1, 2])
        frustum = (z > 0.1) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        dist = np.hypot(ego[:, 0], ego[:, 1])
        for i, a in enumerate(anns):
            cls = instance_class[a["instance_token"]]
            vis = levels.get(str(a.get("visibility_token")), 0)
            in_view = bool(frustum[i] and dist[i] <= CLASS_RANGE[cls])
            cols["key"].append(tok)
            cols["cls"].append(cls)
            cols["ahead_m"].append(float(ego[i, 0]))
            cols["left_m"].append(float(ego[i, 1]))
            cols["distance_m"].append(float(dist[i]))
            cols["visibility"].append(vis)
            cols["in_frustum"].append(bool(frustum[i]))
            cols["in_view"].append(in_view)
            cols["in_lane"].append(in_view and ego[i, 0] > 0 and abs(ego[i, 1]) <= LANE_HALF_WIDTH_M
                                   and vis >= MIN_VISIBILITY)
    return Boxes(pa.table(cols, schema=BOX_SCHEMA), set(fronts) - unplaced, "nuscenes", unplaced)


@dataclass
class Grounding:
    """The grounding figures of one set; ``hallucinations``: (key, mention) with no such box in view."""

    frames: int  # the set's frames the dataset has
    mentions: int
    grounded: int
    closest_frames: int
    closest_named: int
    classes: dict[str, dict[str, Any]]
    hallucinations: pa.Table
    missed: pa.Table  # key, cls, ahead_m: the closest in-lane object the strategy does not name
    without_boxes: int = 0  # the set's frames left out: no ego pose or calibration to place their boxes

    @property
    def mention_precision(self) -> float | None:
        return self.grounded / self.mentions if self.mentions else None

    @property
    def closest_recall(self) -> float | None:
        return self.closest_named / self.closest_frames if self.closest_frames else None

    def to_dict(self, keys: bool = True) -> dict[str, Any]:
        out = {"frames": self.frames, "frames_without_boxes": self.without_boxes, "mentions": self.mentions,
               "grounded": self.grounded,
               "mention_precision": self.mention_precision,
               "hallucination_rate": None if self.mention_precision is None else 1 - self.mention_precision,
               "closest_frames": self.closest_frames, "closest_named": self.closest_named,
               "closest_recall": self.closest_recall, "classes": self.classes,
               "hallucination_count": self.hallucinations.num_rows, "missed_count": self.missed.num_rows,
               "thresholds": {"class_range_m": CLASS_RANGE, "lane_half_width_m": LANE_HALF_WIDTH_M,
                              "min_visibility": MIN_VISIBILITY}}
        if keys:
            out["hallucinations"] = self.hallucinations.to_pylist()
            out["missed"] = self.missed.to_pylist()
        return out


def grounding(quality_rows: QualityRows, set_id: str, boxes: Boxes) -> Grounding:
    """The grounding of ``set_id`` against ``boxes`` (see the module docstring)."""
    st = quality_rows.st
    con = st.connection()
    con.register("_realad_samples", pa.table({"key": sorted(boxes.samples)}))
    con.register("_realad_unplaced", pa.table({"key": pa.array(sorted(boxes.unplaced), pa.string())}))
    try:
        unplaced = st.sql(f"SELECT count(*) AS n FROM {quality_rows.table} WHERE annotation_set = $s "
                          "AND key IN (SELECT key FROM _realad_unplaced)", {"s": set_id}).column("n")[0].as_py()
        rows = st.sql(f"SELECT r.key, r.text_id, x.t AS strategy_text FROM {quality_rows.table} AS r "
                      f"LEFT JOIN {quality_rows.texts(set_id)} AS x USING (text_id) "
                      "WHERE r.annotation_set = $s AND r.key IN (SELECT key FROM _realad_samples) ORDER BY r.key",
                      {"s": set_id})
    finally:
        con.unregister("_realad_samples")
        con.unregister("_realad_unplaced")
    b = boxes.table
    in_view: dict[str, set[str]] = {}
    closest: dict[str, tuple[float, str]] = {}
    for key, cls, ahead, view, lane in zip(*(b.column(c).to_pylist() for c in ("key", "cls", "ahead_m", "in_view", "in_lane"))):
        if view:
            in_view.setdefault(key, set()).add(cls)
        if lane and (key not in closest or ahead < closest[key][0]):
            closest[key] = (ahead, cls)
    labels = list(MENTIONS)
    per = {m: {"mentions": 0, "grounded": 0} for m in labels}
    per_cls = {c: {"closest_frames": 0, "closest_named": 0} for c in DETECTION_CLASSES}
    readings: dict[int, set[str]] = {}
    halluc: list[tuple[str, str]] = []
    missed: list[tuple[str, str, float]] = []
    mentions = grounded = closest_frames = closest_named = 0
    for key, tid, text in zip(*(rows.column(c).to_pylist() for c in ("key", "text_id", "strategy_text"))):
        named = readings.get(tid)
        if named is None:
            named = readings[tid] = read_objects(text)
        seen = in_view.get(key, set())
        for m in sorted(named):
            mentions += 1
            per[m]["mentions"] += 1
            if MENTIONS[m] & seen:
                grounded += 1
                per[m]["grounded"] += 1
            else:
                halluc.append((key, m))
        if key in closest:
            ahead, cls = closest[key]
            closest_frames += 1
            per_cls[cls]["closest_frames"] += 1
            if any(cls in MENTIONS[m] for m in named):
                closest_named += 1
                per_cls[cls]["closest_named"] += 1
            else:
                missed.append((key, cls, ahead))
    classes: dict[str, dict[str, Any]] = {}
    for m in labels:
        fig = dict(per[m])
        fig["precision"] = fig["grounded"] / fig["mentions"] if fig["mentions"] else None
        if m in per_cls:
            fig.update(per_cls[m])
            fig["recall"] = fig["closest_named"] / fig["closest_frames"] if fig["closest_frames"] else None
        if fig["mentions"] or fig.get("closest_frames"):
            classes[m] = fig
    h = pa.table({"key": [k for k, _ in halluc], "mention": [m for _, m in halluc]},
                 schema=pa.schema([("key", pa.string()), ("mention", pa.string())]))
    ms = pa.table({"key": [k for k, _, _ in missed], "cls": [c for _, c, _ in missed], "ahead_m": [a for _, _, a in missed]},
                  schema=pa.schema([("key", pa.string()), ("cls", pa.string()), ("ahead_m", pa.float64())]))
    return Grounding(rows.num_rows, mentions, grounded, closest_frames, closest_named, classes, h, ms, int(unplaced))


__all__ = ["BOX_SCHEMA", "Boxes", "CLASS_RANGE", "Grounding", "LANE_HALF_WIDTH_M", "MIN_VISIBILITY",
           "detection_class", "grounding", "nuscenes_boxes"]
