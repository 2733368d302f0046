"""Reference commands: what the recorded ego motion says the ego did next, per frame.

A planner trains on the VLM's commands; the dataset records what the car actually did. This module
turns that record into the four tactical commands, so that ``realad eval`` can score an annotation
set without training a planner. The rules, their constants and their units live here and nowhere
else (:class:`Rules`); every constant can be overridden (``realad reference --set-constant
NAME=VALUE``) and the values used are recorded with the output.

Rules
-----
direction, nuScenes
    VAD's navigation command, exactly (``gt_ego_fut_cmd`` in hustvl/VAD
    ``tools/data_converter/vad_nuscenes_converter.py``): the LIDAR_TOP sensor's global position
    (ego pose x calibrated sensor of each sample's LIDAR_TOP key frame) at the sample and the next
    ``direction_samples`` (6: 3 s at 2 Hz) samples, the last position repeated when the scene ends
    early, expressed in the current LIDAR_TOP frame (minus ego translation, inverse ego rotation,
    minus sensor translation, inverse sensor rotation). The final x (LIDAR_TOP is yawed -90 deg on
    the car, so x points to the right) >= ``turn_offset_m`` (2 m) -> RIGHT_TURN, <= -2 m -> LEFT_TURN,
    else CONTINUE_STRAIGHT. As in VAD, a scene end gives a command too (the repeated positions pull
    it toward straight): it is the command VAD trains on. ``future_s`` says how much future a frame
    had; raise ``direction_min_future_samples`` to make short futures null instead.
direction and lane, Bench2Drive
    Bench2DriveZoo's command, ``command_near``, a CARLA RoadOption: 1 LEFT -> LEFT_TURN, 2 RIGHT ->
    RIGHT_TURN, 3 STRAIGHT / 4 LANEFOLLOW / 5 / 6 -> CONTINUE_STRAIGHT; 5 CHANGELANELEFT ->
    CHANGE_LANE_LEFT, 6 CHANGELANERIGHT -> CHANGE_LANE_RIGHT, 1-4 -> KEEP_LANE. -1 (VOID), a missing
    or any other value -> null for both.
lane, nuScenes
    null: the tables cannot tell a lane change without the map.
speed, both datasets
    The ego's speed now and ``horizon_s`` (3 s, VAD's planning horizon) later; the change
    ``speed_change_mps`` >= ``speed_change_threshold_mps`` (1.0 m/s) -> ACCELERATE, <= -1.0 m/s ->
    DECELERATE, else MAINTAIN_SPEED. 1 m/s over 3 s (0.33 m/s^2 on average) is above what cruising
    drifts by and below any deliberate speed change. nuScenes speeds are the mean over the
    first and the last 0.5 s step of the horizon (distance between the ego poses of consecutive
    LIDAR_TOP key frames over their time difference); Bench2Drive's are its recorded ``speed`` at
    the frame and ``horizon_s`` later (10 Hz).
emergency, both datasets
    EMERGENCY_BRAKE if the peak deceleration within ``brake_horizon_s`` (1.5 s: "apply brakes
    immediately") reaches ``hard_brake_mps2`` (4.0 m/s^2, about 0.4 g: comfortable braking stays
    below 3 m/s^2, naturalistic-driving studies flag hard braking from 0.3-0.4 g); decelerations are
    speed drops over 0.5 s steps. Else PARK if the speed at the end of ``horizon_s`` is at most
    ``stop_speed_mps`` (0.2 m/s): the ego stands still, or comes to a complete stop, which is what
    the paper's prompt means by PARK ("bring the vehicle to a complete stop"). Else NO_ACTION.
missing values and scene ends
    A category whose rule needs a value the data lacks (a Bench2Drive ``speed`` that is None, a
    frame ``horizon_s`` later that was not recorded, a sample without a LIDAR_TOP key frame or ego
    pose) is null, never a guess; so is every measured quantity that could not be measured.

Output (one row per frame, the keys ``realad frames`` gives): :data:`SCHEMA`. The rules are stored
as JSON under the Parquet schema metadata key ``realad.reference`` and, in JSON lines, as a first
header line ``{"realad_reference": {...}}`` before the frame objects; :func:`load_reference`
reads both back into the same table.
"""
from __future__ import annotations

import bisect
import dataclasses
import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

import schemas
from annotate.sources import open_source
from annotate.sources.base import json_objects
from annotate.sources.nuscenes import CHANNEL
from schemas.errors import RealadError
from store.outputs import write_output

FORMAT = "realad-reference/1"
METADATA_KEY = b"realad.reference"
HEADER_KEY = "realad_reference"
#: The datasets whose recorded motion gives a reference (``realad reference --source``, ``--reference-root``)
#: and whose frames a reference table describes (its ``dataset`` column): the one list of them.
DATASETS = ("nuscenes", "bench2drive")
#: CARLA RoadOption values as Bench2DriveZoo reads ``command_near`` (its command2hot subtracts 1).
ROAD_OPTIONS = {1: "LEFT", 2: "RIGHT", 3: "STRAIGHT", 4: "LANEFOLLOW", 5: "CHANGELANELEFT", 6: "CHANGELANERIGHT"}
_DIRECTION_OF_ROAD_OPTION = {1: "LEFT_TURN", 2: "RIGHT_TURN", 3: "CONTINUE_STRAIGHT", 4: "CONTINUE_STRAIGHT",
                             5: "CONTINUE_STRAIGHT", 6: "CONTINUE_STRAIGHT"}
_LANE_OF_ROAD_OPTION = {1: "KEEP_LANE", 2: "KEEP_LANE", 3: "KEEP_LANE", 4: "KEEP_LANE",
                        5: "CHANGE_LANE_LEFT", 6: "CHANGE_LANE_RIGHT"}
#: Decelerations are speed drops over steps of this length (nuScenes key frames are 0.5 s apart).
DECEL_STEP_S = 0.5


class ReferenceDataError(RealadError, ValueError):
    """The reference cannot be computed or read as asked; the message says what and where."""


@dataclass(frozen=True)
class Rules:
    """The constants of the reference rules (module docstring). Units are in the names.

    Attributes:
        direction_samples: nuScenes samples ahead whose position decides the direction (VAD: 6).
        turn_offset_m: lateral offset (LIDAR_TOP x, right positive) at which a turn is called (VAD: 2).
        direction_min_future_samples: frames with fewer recorded future samples get a null direction
            (0 = VAD: scene ends repeat the last position).
        horizon_s: how far ahead the speed change and a stop are measured.
        speed_change_threshold_mps: speed change over ``horizon_s`` that counts as (de)accelerating.
        brake_horizon_s: how far ahead a hard brake counts as an emergency.
        hard_brake_mps2: deceleration from which braking is an emergency.
        stop_speed_mps: speed at or below which the ego stands still.
        bench2drive_hz: Bench2Drive's frame rate (frames ``horizon_s * hz`` apart are compared).
        time_tolerance_s: how far a nuScenes sample may be from the ideal time of a horizon end
            (key frames are 0.5 s apart, give or take 0.05 s; Bench2Drive matches frames exactly).
    """

    direction_samples: int = 6
    turn_offset_m: float = 2.0
    direction_min_future_samples: int = 0
    horizon_s: float = 3.0
    speed_change_threshold_mps: float = 1.0
    brake_horizon_s: float = 1.5
    hard_brake_mps2: float = 4.0
    stop_speed_mps: float = 0.2
    bench2drive_hz: float = 10.0
    time_tolerance_s: float = 0.2

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise ReferenceDataError(f"constant {f.name} must be a finite number, got {value!r}")
        positive = ("direction_samples", "turn_offset_m", "horizon_s", "speed_change_threshold_mps",
                    "brake_horizon_s", "hard_brake_mps2", "bench2drive_hz")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ReferenceDataError(f"constant {name} must be > 0, got {getattr(self, name)}")
        for name in ("direction_min_future_samples", "stop_speed_mps", "time_tolerance_s"):
            if getattr(self, name) < 0:
                raise ReferenceDataError(f"constant {name} must be >= 0, got {getattr(self, name)}")
        if self.brake_horizon_s < DECEL_STEP_S or self.horizon_s < DECEL_STEP_S:
            raise ReferenceDataError(f"horizon_s and brake_horizon_s must be at least one {DECEL_STEP_S} s step")

    @classmethod
    def with_overrides(cls, overrides: dict[str, Any] | Iterable[str] | None) -> Rules:
        """Defaults with ``overrides`` applied: a dict, or ``"NAME=VALUE"`` strings (the CLI's form)."""
        if not overrides:
            return cls()
        pairs: dict[str, Any] = {}
        if isinstance(overrides, dict):
            pairs = dict(overrides)
        else:
            for item in overrides:
                name, sep, value = str(item).partition("=")
                if not sep or not name.strip():
                    raise ReferenceDataError(f"--set-constant {item!r}: expected NAME=VALUE")
                pairs[name.strip()] = value.strip()
        fields = {f.name: f for f in dataclasses.fields(cls)}
        values: dict[str, Any] = {}
        for name, value in pairs.items():
            if name not in fields:
                raise ReferenceDataError(f"unknown constant {name!r}; constants: {', '.join(fields)}")
            kind = int if fields[name].type in ("int", int) else float
            try:
                values[name] = kind(value) if not isinstance(value, kind) or isinstance(value, bool) else value
            except (TypeError, ValueError):
                raise ReferenceDataError(f"constant {name}: {value!r} is not a{'n int' if kind is int else ' number'}") from None
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


#: The reference table, one row per frame. Category columns hold canonical option names or null.
SCHEMA = pa.schema([
    pa.field("key", pa.string(), nullable=False),
    pa.field("dataset", pa.string(), nullable=False),
    *(pa.field(cat, pa.string()) for cat in schemas.CATEGORIES),
    pa.field("lateral_offset_3s_m", pa.float64()),   # nuScenes: LIDAR_TOP x (right +) after direction_samples
    pa.field("forward_offset_3s_m", pa.float64()),   # nuScenes: LIDAR_TOP y (forward +) after direction_samples
    pa.field("future_s", pa.float64()),              # recorded future after the frame (scene / clip end)
    pa.field("speed_now_mps", pa.float64()),
    pa.field("speed_later_mps", pa.float64()),       # horizon_s later
    pa.field("speed_change_mps", pa.float64()),
    pa.field("peak_decel_mps2", pa.float64()),       # within brake_horizon_s, over 0.5 s steps
    pa.field("brake_peak", pa.float64()),            # Bench2Drive: largest recorded brake (0..1) within brake_horizon_s
    pa.field("command_near", pa.int16()),            # Bench2Drive: the RoadOption read
])
MEASURED = tuple(f.name for f in SCHEMA if f.name not in ("key", "dataset", *schemas.CATEGORIES))


# -- the rules on measured quantities (shared by both datasets) -------------------------------------
def speed_command(change_mps: float | None, rules: Rules) -> str | None:
    """ACCELERATE / DECELERATE / MAINTAIN_SPEED from the speed change over the horizon (None: null)."""
    if change_mps is None:
        return None
    if change_mps >= rules.speed_change_threshold_mps:
        return "ACCELERATE"
    if change_mps <= -rules.speed_change_threshold_mps:
        return "DECELERATE"
    return "MAINTAIN_SPEED"


def emergency_command(peak_decel_mps2: float | None, speed_later_mps: float | None, rules: Rules) -> str | None:
    """EMERGENCY_BRAKE / PARK / NO_ACTION; null when a value the decision needs is missing.

    A hard brake is decided by the deceleration alone; without it (None) nothing can be said, since
    a missing hard brake cannot be ruled out. A stop needs the later speed.
    """
    if peak_decel_mps2 is None:
        return None
    if peak_decel_mps2 >= rules.hard_brake_mps2:
        return "EMERGENCY_BRAKE"
    if speed_later_mps is None:
        return None
    if speed_later_mps <= rules.stop_speed_mps:
        return "PARK"
    return "NO_ACTION"


def direction_from_offset(lateral_m: float | None, rules: Rules) -> str | None:
    """VAD's rule on the final lateral offset (LIDAR_TOP x, right positive)."""
    if lateral_m is None:
        return None
    if lateral_m >= rules.turn_offset_m:
        return "RIGHT_TURN"
    if lateral_m <= -rules.turn_offset_m:
        return "LEFT_TURN"
    return "CONTINUE_STRAIGHT"


def road_option_commands(command_near: Any) -> tuple[str | None, str | None]:
    """(direction, lane) of a Bench2Drive ``command_near`` (null for VOID, missing or unknown values)."""
    if isinstance(command_near, bool) or not isinstance(command_near, (int, float)):
        return None, None
    if isinstance(command_near, float) and not command_near.is_integer():
        return None, None
    option = int(command_near)
    return _DIRECTION_OF_ROAD_OPTION.get(option), _LANE_OF_ROAD_OPTION.get(option)


def speed_profile_figures(times_s: Sequence[float], speeds: Sequence[float | None], *, horizon_s: float,
                          brake_horizon_s: float, tolerance_s: float) -> dict[str, Any]:
    """Speed now/later, change and peak deceleration from a speed series starting at the frame.

    ``times_s[i]`` (sorted) is the time of ``speeds[i]`` after the frame (``times_s[0]`` is 0); the
    later speed is the one at ``horizon_s``, decelerations are speed drops over
    :data:`DECEL_STEP_S` steps within ``brake_horizon_s``, and a time matches when it is within
    ``tolerance_s``. Values the series cannot give (it ends before a horizon, a None speed where one
    is needed) are None.
    """
    tol = tolerance_s
    out: dict[str, Any] = {"speed_now_mps": None, "speed_later_mps": None, "speed_change_mps": None,
                           "peak_decel_mps2": None}
    if not times_s:
        return out
    out["speed_now_mps"] = speeds[0]
    later = _at(times_s, horizon_s, tol)
    if later is not None:
        out["speed_later_mps"] = speeds[later]
        if speeds[0] is not None and speeds[later] is not None:
            out["speed_change_mps"] = speeds[later] - speeds[0]
    # decelerations over DECEL_STEP_S steps, the last step ending at brake_horizon_s
    end = _at(times_s, brake_horizon_s, tol)
    if end is not None:
        decels = []
        for i in range(end + 1):
            j = _at(times_s, times_s[i] + DECEL_STEP_S, tol)
            if j is None or j > end or j == i:
                continue
            if speeds[i] is None or speeds[j] is None:
                return out  # a gap inside the window: a hard brake cannot be ruled out
            decels.append((speeds[i] - speeds[j]) / (times_s[j] - times_s[i]))
        if decels:
            out["peak_decel_mps2"] = max(decels)
    return out


def _at(times_s: Sequence[float], t: float, tol: float) -> int | None:
    """Index of the time closest to ``t`` within ``tol`` in the sorted ``times_s`` (None: not recorded)."""
    i = bisect.bisect_left(times_s, t)
    near = [j for j in (i - 1, i) if 0 <= j < len(times_s) and abs(times_s[j] - t) <= tol + 1e-9]
    return min(near, key=lambda j: abs(times_s[j] - t)) if near else None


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
    poses = {p["token"]: p for p in src.load_table("ego_pose", _keep_tokens(needed_poses))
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


def _keep_tokens(tokens: set[str]):
    def hook(record: dict):
        tok = record.get("token")
        return record if tok in tokens or "token" not in record else None
    return hook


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


# -- the table ------------------------------------------------------------------------------------------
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
    rows = nuscenes_rows(src, rules) if source == "nuscenes" else bench2drive_rows(src, rules)
    info = {"format": FORMAT, "dataset": source, "root": str(Path(root).resolve()),
            "source_options": {k: v for k, v in source_options.items() if k != "read_anno"},
            "rules": rules.to_dict(), "problems": list(src.problems)}
    return _table(rows, info)


def _table(rows: list[dict[str, Any]], info: dict[str, Any]) -> pa.Table:
    table = pa.Table.from_pylist(rows, schema=SCHEMA) if rows else SCHEMA.empty_table()
    return table.replace_schema_metadata({METADATA_KEY: json.dumps(info).encode()})


def reference_info(table: pa.Table) -> dict[str, Any]:
    """What a reference table records about itself (format, dataset, rules, source options, problems)."""
    meta = table.schema.metadata or {}
    if METADATA_KEY not in meta:
        return {}
    return json.loads(meta[METADATA_KEY])


def jsonl_lines(table: pa.Table) -> Iterable[str]:
    """The JSON-lines form: a header line with :func:`reference_info`, then one object per frame."""
    yield json.dumps({HEADER_KEY: reference_info(table)})
    for row in table.to_pylist():
        yield json.dumps(row)


def write_reference(table: pa.Table, path: str | os.PathLike) -> Path:
    """Write ``table`` to ``path`` (``.parquet`` or ``.jsonl``) by :func:`store.outputs.write_output`:
    atomically onto a regular or new file, through a FIFO or device, never inside a store."""
    import pyarrow.parquet as pq

    path = Path(path)
    kind = file_kind(path)

    def fill(fh) -> None:
        if kind == "parquet":
            pq.write_table(table, fh)
        else:
            for line in jsonl_lines(table):
                fh.write((line + "\n").encode("utf-8"))

    write_output(path, fill, "--out")
    return path


def load_reference(path: str | os.PathLike) -> pa.Table:
    """A reference written by :func:`write_reference` / ``realad reference --out`` (or its stdout saved).

    Returns the table in :data:`SCHEMA` with its metadata; :class:`ReferenceDataError` names the file and
    line (or column) when it is not a reference.
    """
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_file():
        raise ReferenceDataError(f"{path}: no such reference file")
    kind = file_kind(path)
    if kind == "parquet":
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowException) as exc:
            raise ReferenceDataError(f"{path}: not a readable Parquet file ({exc})") from None
        missing = [n for n in ("key", "dataset", *schemas.CATEGORIES) if n not in table.column_names]
        if missing:
            raise ReferenceDataError(f"{path}: not a reference (no column {', '.join(missing)})")
        info = reference_info(table)
        table = table.select([n for n in SCHEMA.names if n in table.column_names])
        try:
            table = table.cast(pa.schema([SCHEMA.field(n) for n in table.column_names]))
        except (pa.ArrowException, ValueError) as exc:
            raise ReferenceDataError(f"{path}: columns of unexpected types ({exc})") from None
    else:
        info, rows = {}, []

        with open(path, encoding="utf-8") as f:
            for n, obj in json_objects(f, path, ReferenceDataError):
                if HEADER_KEY in obj and "key" not in obj:
                    info = obj[HEADER_KEY] if isinstance(obj[HEADER_KEY], dict) else {}
                    continue
                if not isinstance(obj.get("key"), str) or not isinstance(obj.get("dataset"), str):
                    raise ReferenceDataError(f"{path}: line {n}: a frame needs string 'key' and 'dataset' fields")
                rows.append({name: obj.get(name) for name in SCHEMA.names})
        try:
            table = pa.Table.from_pylist(rows, schema=SCHEMA) if rows else SCHEMA.empty_table()
        except (pa.ArrowException, TypeError, ValueError) as exc:
            raise ReferenceDataError(f"{path}: values of unexpected types ({exc})") from None
    for cat in schemas.CATEGORIES:
        if cat not in table.column_names:
            continue
        bad = set(v for v in table.column(cat).to_pylist() if v is not None) - set(schemas.OPTIONS[cat])
        if bad:
            raise ReferenceDataError(f"{path}: column {cat} holds non-canonical option(s) {', '.join(sorted(bad))}")
    return table.replace_schema_metadata({METADATA_KEY: json.dumps(info).encode()})


def file_kind(path: Path) -> str:
    """``parquet`` or ``jsonl``, by the name of a reference file; ReferenceDataError for any other name."""
    name = path.name.lower()
    if name.endswith(".parquet"):
        return "parquet"
    if name.endswith(".jsonl") or name.endswith(".json"):
        return "jsonl"
    raise ReferenceDataError(f"{path}: a reference file must end in .parquet or .jsonl")


def summary_counts(table: pa.Table) -> dict[str, dict[str, int]]:
    """Per category, frames per option (``null`` for frames the data cannot decide)."""
    out = {}
    for cat in schemas.CATEGORIES:
        values = table.column(cat).to_pylist()
        out[cat] = {opt: values.count(opt) for opt in schemas.OPTIONS[cat]} | {"null": values.count(None)}
    return out
