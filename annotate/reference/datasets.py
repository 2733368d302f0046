"""Per-dataset extraction of the reference: the measured quantities of each nuScenes sample
(LIDAR_TOP poses, VAD's navigation command) and each Bench2Drive frame (its recorded speed, brake
and ``command_near``), put through the rules of :mod:`annotate.reference.rules`."""
from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

import schemas
from annotate.reference.fileformat import FORMAT, make_table
from annotate.reference.rules import (
    DATASETS,
    DECEL_STEP_S,
    MEASURED,
    ReferenceDataError,
    Rules,
    direction_from_offset,
    emergency_command,
    road_option_commands,
    speed_command,
    speed_profile_figures,
)
from annotate.sources import open_source
from annotate.sources.nuscenes import CHANNEL, keep_tokens


# -- nuScenes ----------------------------------------------------------------------------------------
def quaternion_matrix(q: Sequence[float]) -> np.ndarray:
    """3x3 rotation of a (w, x, y, z) quaternion (normalised first, as pyquaternion does)."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n == 0:
        raise ValueError("zero quaternion")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@dataclass
class _Pose:
    """A sample's LIDAR_TOP key frame: time, ego pose and sensor calibration."""

    t_s: float
    ego_t: np.ndarray
    ego_r: np.ndarray
    cs_t: np.ndarray
    cs_r: np.ndarray

    def sensor_global(self) -> np.ndarray:
        return self.ego_r @ self.cs_t + self.ego_t

    def to_sensor(self, p_global: np.ndarray) -> np.ndarray:
        """VAD's order: minus ego translation, inverse ego rotation, minus sensor translation, inverse sensor rotation."""
        return self.cs_r.T @ (self.ego_r.T @ (p_global - self.ego_t) - self.cs_t)


def nuscenes_rows(src, rules: Rules) -> list[dict[str, Any]]:
    """Reference rows of a :class:`~annotate.sources.nuscenes.NuScenesSource`, one per frame."""
    lidar = "LIDAR_TOP"
    walked = list(src.walk((CHANNEL, lidar)))
    table_dir = src.table_dir
    needed_poses = {r[lidar].get("ego_pose_token") for _, _, r in walked if lidar in r}
    needed_cs = {r[lidar].get("calibrated_sensor_token") for _, _, r in walked if lidar in r}
    # records that are not objects with a token cannot be looked up: they end up "not in the table"
    poses = {p["token"]: p for p in src.load_table("ego_pose", keep_tokens(needed_poses))
             if isinstance(p, dict) and p.get("token") is not None}
    calibrations = {c["token"]: c for c in src.load_table("calibrated_sensor")
                    if isinstance(c, dict) and c.get("token") in needed_cs}

    def pose_of(sample: dict, records: dict) -> _Pose | None:
        rec = records.get(lidar)
        if rec is None:
            src._problem(table_dir / "sample_data.json", f"sample {sample['token']}: no {lidar} key frame; "
                                                         f"its motion is unknown (reference null where needed)")
            return None
        ep, cs = poses.get(rec.get("ego_pose_token")), calibrations.get(rec.get("calibrated_sensor_token"))
        for table, record, token in (("ego_pose", ep, rec.get("ego_pose_token")),
                                     ("calibrated_sensor", cs, rec.get("calibrated_sensor_token"))):
            if record is None:
                src._problem(table_dir / f"{table}.json", f"sample {sample['token']}: {lidar} {table} {token} "
                                                          f"not in the table; reference null where needed")
                return None
        try:
            pose = _Pose(t_s=float(ep["timestamp"]) / 1e6, ego_t=np.asarray(ep["translation"], float),
                         ego_r=quaternion_matrix(ep["rotation"]), cs_t=np.asarray(cs["translation"], float),
                         cs_r=quaternion_matrix(cs["rotation"]))
            if pose.ego_t.shape != (3,) or pose.cs_t.shape != (3,):
                raise ValueError("translation is not 3 numbers")
            return pose
        except (KeyError, TypeError, ValueError) as exc:
            src._problem(table_dir / "ego_pose.json", f"sample {sample['token']}: {lidar} ego_pose {ep.get('token')} "
                                                      f"or calibrated_sensor {cs.get('token')} malformed "
                                                      f"({exc.__class__.__name__}: {exc}); reference null where needed")
            return None

    rows: list[dict[str, Any]] = []
    scenes: dict[str, list] = {}
    for scene, sample, records in walked:
        scenes.setdefault(scene["token"], []).append((scene, sample, records, pose_of(sample, records)))
    for chain in scenes.values():
        for i, (scene, sample, records, _) in enumerate(chain):
            frame = src.frame_of(scene, sample, records.get(CHANNEL))
            if frame is None:
                continue
            rows.append(_nuscenes_row(frame.key, chain, i, rules))
    return rows


def _nuscenes_row(key: str, chain: list, i: int, rules: Rules) -> dict[str, Any]:
    row: dict[str, Any] = {"key": key, "dataset": "nuscenes", **{cat: None for cat in schemas.CATEGORIES},
                           **{m: None for m in MEASURED}}
    now = chain[i][3]
    if now is None:
        return row
    future = chain[i:]
    n = rules.direction_samples
    reach = max(rules.horizon_s, rules.brake_horizon_s) + rules.time_tolerance_s  # what the speed rules read
    # the poses from the frame on, up to the first missing one or as far as the rules look
    known: list[_Pose] = []
    for j, (_, _, _, p) in enumerate(future):
        if p is None or (j > n and p.t_s - now.t_s > reach):
            break
        known.append(p)
    complete = len(known) == len(future)  # the poses reach the scene's end
    stamps = (chain[i][1].get("timestamp"), chain[-1][1].get("timestamp"))
    if all(isinstance(s, (int, float)) and not isinstance(s, bool) for s in stamps):
        row["future_s"] = (stamps[1] - stamps[0]) / 1e6
    # direction: VAD's rule on the next direction_samples samples, the last one repeated at a scene end
    future_samples = len(future) - 1
    if (len(known) > n or complete) and future_samples >= rules.direction_min_future_samples:
        steps = known[: n + 1]
        last = steps[-1].sensor_global()
        offset = now.to_sensor(last)
        row["lateral_offset_3s_m"], row["forward_offset_3s_m"] = float(offset[0]), float(offset[1])
        row["direction"] = direction_from_offset(row["lateral_offset_3s_m"], rules)
    # speed and emergency: mean speeds over the 0.5 s steps between consecutive key frames
    step_speeds, step_times = [], []
    for a, b in zip(known, known[1:]):
        dt = b.t_s - a.t_s
        if dt <= 0:
            break
        step_speeds.append(float(np.linalg.norm((b.ego_t - a.ego_t)[:2]) / dt))
        step_times.append(a.t_s - now.t_s)
    # a step's speed is indexed by its start, so the horizon's last step starts one step before its end
    figs = speed_profile_figures(step_times, step_speeds, horizon_s=rules.horizon_s - DECEL_STEP_S,
                                 brake_horizon_s=rules.brake_horizon_s - DECEL_STEP_S,
                                 tolerance_s=rules.time_tolerance_s)
    row.update(figs)
    row["speed"] = speed_command(figs["speed_change_mps"], rules)
    row["emergency"] = emergency_command(figs["peak_decel_mps2"], figs["speed_later_mps"], rules)
    return row


# -- Bench2Drive ---------------------------------------------------------------------------------------
def bench2drive_rows(src, rules: Rules) -> list[dict[str, Any]]:
    """Reference rows of a :class:`~annotate.sources.bench2drive.Bench2DriveSource` (``read_anno=True``)."""
    frames = list(src.frames())
    by_clip: dict[str, dict[int, dict]] = {}
    for f in frames:
        by_clip.setdefault(f.meta["clip"], {})[f.meta["frame_idx"]] = f.meta
    hz = rules.bench2drive_hz
    last_of = {name: max(clip) for name, clip in by_clip.items()}
    rows = []
    for f in frames:
        meta, clip = f.meta, by_clip[f.meta["clip"]]
        idx, last = meta["frame_idx"], last_of[f.meta["clip"]]
        row: dict[str, Any] = {"key": f.key, "dataset": "bench2drive", **{cat: None for cat in schemas.CATEGORIES},
                               **{m: None for m in MEASURED}}
        cmd = meta.get("command_near")
        row["command_near"] = int(cmd) if isinstance(cmd, (int, float)) and not isinstance(cmd, bool) \
            and float(cmd).is_integer() and abs(cmd) < 2**15 else None
        row["direction"], row["lane"] = road_option_commands(cmd)
        row["future_s"] = (last - idx) / hz
        steps = int(round(rules.horizon_s * hz))
        span = range(idx, idx + steps + 1)
        times = [(k - idx) / hz for k in span if k in clip]
        speeds = [_number(clip[k].get("speed")) for k in span if k in clip]
        figs = speed_profile_figures(times, speeds, horizon_s=rules.horizon_s, brake_horizon_s=rules.brake_horizon_s,
                                     tolerance_s=0.5 / hz)  # frames are 1/hz apart: only the frame itself matches
        row.update(figs)
        brake_end = idx + int(round(rules.brake_horizon_s * hz))
        brakes = [_number(clip[k].get("brake")) for k in range(idx, brake_end + 1) if k in clip]
        if brakes and None not in brakes and len(brakes) == brake_end - idx + 1:
            row["brake_peak"] = max(brakes)
        row["speed"] = speed_command(figs["speed_change_mps"], rules)
        row["emergency"] = emergency_command(figs["peak_decel_mps2"], figs["speed_later_mps"], rules)
        rows.append(row)
    return rows


def _number(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def compute_reference(root: str | os.PathLike, source: str, constants: Rules | dict | Iterable[str] | None = None,
                      **source_options: Any) -> pa.Table:
    """The reference of every frame of ``root`` read with ``source`` (``nuscenes`` or ``bench2drive``).

    ``source_options`` are the source's (``version``, ``split`` for nuScenes); ``constants`` a
    :class:`Rules`, a dict or ``"NAME=VALUE"`` strings overriding the defaults. The rules used, the
    source and its options are in the table's schema metadata (:func:`reference_info`); problems
    the source met (a sample without LIDAR_TOP, ...) are listed there too.
    """
    if source not in DATASETS:
        raise ReferenceDataError(f"no reference rules for source {source!r}; choose one of {', '.join(DATASETS)}")
    rules = constants if isinstance(constants, Rules) else Rules.with_overrides(constants)
    if source == "bench2drive":
        source_options = {**source_options, "read_anno": True}
    src = open_source(source, root, **source_options)
    if source == "nuscenes":  # the version read, default or not: grounding reads the boxes of the same tables
        source_options = {**source_options, "version": src.version}
    rows = nuscenes_rows(src, rules) if source == "nuscenes" else bench2drive_rows(src, rules)
    info = {"format": FORMAT, "dataset": source, "root": str(Path(root).resolve()),
            "source_options": {k: v for k, v in source_options.items() if k != "read_anno"},
            "rules": rules.to_dict(), "problems": list(src.problems)}
    return make_table(rows, info)


__all__ = ["bench2drive_rows", "compute_reference", "nuscenes_rows", "quaternion_matrix"]
