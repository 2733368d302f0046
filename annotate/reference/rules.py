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

Output (one row per frame, the keys ``realad frames`` gives): :data:`SCHEMA`. The per-dataset
extraction is :mod:`annotate.reference.datasets`, the files (Parquet, JSON lines, the rules in
their metadata) :mod:`annotate.reference.fileformat`.
"""
from __future__ import annotations

import bisect
import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import pyarrow as pa

import schemas
from schemas.errors import RealadError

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
