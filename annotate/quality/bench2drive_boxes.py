"""Bench2Drive's 3D boxes for grounding: the same :class:`~annotate.quality.grounding.Boxes` as nuScenes'.

Each Bench2Drive frame's ``anno/NNNNN.json.gz`` carries ``bounding_boxes`` (the ego first, class
``ego_vehicle``, with its ``world2ego``; then every actor with ``class``, ``type_id``, ``center``
or ``location``, and, for some, ``num_points``) and ``sensors.CAM_FRONT`` (``intrinsic``,
``world2cam``). Everything is in CARLA's left-handed world (x forward, y right, z up); nothing is
flipped here, since only where a box stands from the ego and from the camera is needed:

- the ego frame: ``world2ego @ [p; 1]``, x ahead and y to the right, so ``left_m = -y``;
- the camera: ``world2cam @ [p; 1]`` is in Unreal's camera axes (x along the optical axis, y right,
  z up), so the depth is x and the pixel ``u = fx y / x + cx``, ``v = -fy z / x + cy`` (what
  Bench2DriveZoo's ``prepare_B2D.py`` computes with its ``stand_to_ue4_rotate``); the image is
  ``2 cx`` by ``2 cy`` pixels (1600 x 900 in the release).

The actors' ``type_id`` maps onto the nuScenes detection classes (:func:`bench2drive_class`: the
blueprint families of CARLA 0.9.15, the version Bench2Drive was recorded with; vans count as
trucks, as the lexicon reads "van"); traffic lights and signs are not detection classes and are
left out. Bench2Drive has no visibility level: a box counts as fully visible (level 4) unless it
records ``num_points`` 0 (the LiDAR saw none of it: level 1, so it is never the closest object in
the lane). In view, in the lane and the ranges are then as for nuScenes
(:mod:`annotate.quality.grounding`).

A frame whose anno cannot be read, or has no ego ``world2ego`` or CAM_FRONT calibration, is left
out of ``samples`` (its mentions are not counted as hallucinations) and kept in ``unplaced``.
"""
from __future__ import annotations

import gzip
import json
import os
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from annotate.quality.grounding import BOX_SCHEMA, CLASS_RANGE, LANE_HALF_WIDTH_M, MIN_VISIBILITY, Boxes
from annotate.sources.bench2drive import Bench2DriveSource

_BICYCLES = {"vehicle.bh.crossbike", "vehicle.diamondback.century", "vehicle.gazelle.omafiets"}
_MOTORCYCLES = {"vehicle.harley-davidson.low_rider", "vehicle.kawasaki.ninja", "vehicle.vespa.zx125",
                "vehicle.yamaha.yzf"}
_TRUCKS = {"vehicle.carlamotors.firetruck", "vehicle.carlamotors.carlacola", "vehicle.carlamotors.european_hgv",
           "vehicle.ford.ambulance", "vehicle.mercedes.sprinter", "vehicle.volkswagen.t2",
           "vehicle.volkswagen.t2_2021"}
_BUSES = {"vehicle.mitsubishi.fusorosa"}
_CONES = ("static.prop.constructioncone", "static.prop.trafficcone", "static.prop.warningconstruction",
          "static.prop.warningaccident", "static.prop.trafficwarning")
_BARRIERS = ("static.prop.streetbarrier", "static.prop.chainbarrier")


def bench2drive_class(type_id: str, actor_class: str = "") -> str | None:
    """The nuScenes detection class of a Bench2Drive actor (``type_id``, e.g. ``vehicle.tesla.model3``,
    ``walker.pedestrian.0001``, ``static.prop.constructioncone``, or a parked car's asset path), or None."""
    t = (type_id or "").lower()
    if t.startswith("walker.") or actor_class == "walker":
        return "pedestrian"
    if t in _BICYCLES:
        return "bicycle"
    if t in _MOTORCYCLES:
        return "motorcycle"
    if t in _TRUCKS or "volkswagent2" in t:
        return "truck"
    if t in _BUSES:
        return "bus"
    if t.startswith("vehicle.") or "/car/4wheeled/" in t:
        return "car"
    if t.startswith(_CONES):
        return "traffic_cone"
    if t.startswith(_BARRIERS):
        return "barrier"
    return None


def _anno_path(image_path: str) -> Path:
    """``CLIP/anno/NNNNN.json.gz`` of the front image ``CLIP/camera/rgb_front/NNNNN.jpg`` (same stem)."""
    image = Path(image_path)
    return image.parents[2] / "anno" / (image.stem + ".json.gz")


def _frame_boxes(anno: Any) -> list[dict[str, Any]] | None:
    """The detection-class boxes of one anno with where they stand, or None without the calibration."""
    if not isinstance(anno, dict):
        return None
    boxes = anno.get("bounding_boxes")
    cam = (anno.get("sensors") or {}).get("CAM_FRONT") if isinstance(anno.get("sensors"), dict) else None
    if not isinstance(boxes, list) or not isinstance(cam, dict):
        return None
    ego = next((b for b in boxes if isinstance(b, dict) and b.get("class") == "ego_vehicle"), None)
    try:
        w2e = np.asarray(ego["world2ego"], dtype=float).reshape(4, 4)
        w2c = np.asarray(cam["world2cam"], dtype=float).reshape(4, 4)
        k = np.asarray(cam["intrinsic"], dtype=float).reshape(3, 3)
    except (TypeError, KeyError, ValueError):
        return None
    actors, points = [], []
    for b in boxes:
        if not isinstance(b, dict) or b is ego:
            continue
        cls = bench2drive_class(str(b.get("type_id") or ""), str(b.get("class") or ""))
        p = b.get("center") or b.get("location")
        if cls is None or not isinstance(p, list) or len(p) != 3:
            continue
        actors.append((cls, b.get("num_points")))
        points.append(p)
    if not actors:
        return []
    homo = np.c_[np.asarray(points, dtype=float), np.ones(len(points))]
    ego_xyz, cam_xyz = homo @ w2e.T, homo @ w2c.T
    depth = cam_xyz[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = k[0, 0] * cam_xyz[:, 1] / depth + k[0, 2]
        v = -k[1, 1] * cam_xyz[:, 2] / depth + k[1, 2]
    frustum = (depth > 0.1) & (u >= 0) & (u < 2 * k[0, 2]) & (v >= 0) & (v < 2 * k[1, 2])
    out = []
    for i, (cls, num_points) in enumerate(actors):
        ahead, left = float(ego_xyz[i, 0]), float(-ego_xyz[i, 1])
        dist = float(np.hypot(ahead, left))
        vis = 1 if num_points == 0 else 4
        in_view = bool(frustum[i] and dist <= CLASS_RANGE[cls])
        out.append({"cls": cls, "ahead_m": ahead, "left_m": left, "distance_m": dist, "visibility": vis,
                    "in_frustum": bool(frustum[i]), "in_view": in_view,
                    "in_lane": in_view and ahead > 0 and abs(left) <= LANE_HALF_WIDTH_M and vis >= MIN_VISIBILITY})
    return out


#: Frames read per task, and the frame count from which tasks go to a process pool (one per CPU): an
#: anno is a gzip JSON of every actor around the ego, so the 2M frames of the full set take hours in
#: one process.
CHUNK = 2000
POOL_FROM = 8000


def _read_chunk(items: list[tuple[str, str]]) -> list[tuple[str, list[dict[str, Any]] | None]]:
    """(key, its boxes or None) of each (key, front image path): what a pool worker does."""
    out = []
    for key, image_path in items:
        try:
            with gzip.open(_anno_path(image_path), "rt", encoding="utf-8") as f:
                out.append((key, _frame_boxes(json.load(f))))
        except (OSError, EOFError, ValueError):
            out.append((key, None))
    return out


def bench2drive_boxes(root: str | os.PathLike, keys: Iterable[str] | None = None, *,
                      workers: int | None = None) -> Boxes:
    """The detection-class boxes of every Bench2Drive frame under ``root`` (or of ``keys``, as
    ``v1/<clip>_<idx>``) with where they stand from the ego and CAM_FRONT (see the module docstring).
    From :data:`POOL_FROM` frames on, ``workers`` processes (default: one per CPU) read the anno files."""
    wanted = None if keys is None else set(keys)
    items = [(f.key, f.image_path) for f in Bench2DriveSource(root).frames() if wanted is None or f.key in wanted]
    chunks = [items[i:i + CHUNK] for i in range(0, len(items), CHUNK)]
    workers = workers or os.cpu_count() or 1
    if len(items) >= POOL_FROM and workers > 1:
        # spawned, not forked: the parent holds DuckDB's and BLAS's threads
        with ProcessPoolExecutor(min(workers, len(chunks)), mp_context=get_context("spawn")) as pool:
            results = list(pool.map(_read_chunk, chunks))
    else:
        results = [_read_chunk(c) for c in chunks]
    cols: dict[str, list] = {f.name: [] for f in BOX_SCHEMA}
    samples: set[str] = set()
    unplaced: set[str] = set()
    for key, found in (r for chunk in results for r in chunk):
        if found is None:
            unplaced.add(key)
            continue
        samples.add(key)
        for box in found:
            cols["key"].append(key)
            for name, value in box.items():
                cols[name].append(value)
    return Boxes(pa.table(cols, schema=BOX_SCHEMA), samples, "bench2drive", unplaced)


__all__ = ["CHUNK", "POOL_FROM", "bench2drive_boxes", "bench2drive_class"]
