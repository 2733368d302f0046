"""The ego motion a demo scene's commands imply, so the generated nuScenes layout tells the truth.

``realad demo`` writes each generated scene (:mod:`annotate.demo.scenes`) as a nuScenes scene of
its key frame and :data:`FUTURE_SAMPLES` lead-out samples (3 s at 2 Hz, LIDAR_TOP only), with ego
poses that follow :func:`ego_motion` of the scene's commands. ``realad reference`` on that layout
then reads back the scene's direction, speed and emergency from the motion alone (tested in
``tests/annotate/test_reference.py``), as it reads a real drive.

The motion of one scene, from its start pose (x forward, y left, metres, seconds):

- speed: ACCELERATE 6 m/s + 1 m/s^2; DECELERATE 10 m/s - 1 m/s^2; MAINTAIN_SPEED 8 m/s;
- emergency: EMERGENCY_BRAKE 12 m/s braking at 6 m/s^2 to a stop (2 s); PARK with DECELERATE (a red
  light) 5 m/s braking at 2 m/s^2 to a stop (2.5 s); PARK otherwise stands still;
- direction: a path of constant curvature whose lateral offset after the 3 s of travel is
  :data:`TURN_LATERAL_M` to the left or right (the heading turns at most 90 deg), straight otherwise;
- lane: a lane change drifts :data:`LANE_CHANGE_DRIFT_M` toward the new lane within the 3 s, the
  first part of a manoeuvre that takes 5-6 s, and below VAD's 2 m turn threshold (nuScenes cannot
  tell a lane change from a turn; its lane reference is null).

A PARK scene that is not decelerating stands still, so its turn (if any) cannot show; the demo's
rules (:func:`annotate.demo.scenes.decide`) give PARK only with DECELERATE.
"""
from __future__ import annotations

import math
from collections.abc import Callable

#: Samples of recorded future after each demo frame (VAD's 6 x 0.5 s).
FUTURE_SAMPLES = 6
HORIZON_S = 3.0
TURN_LATERAL_M = 4.0
LANE_CHANGE_DRIFT_M = 1.2
#: (initial speed m/s, acceleration m/s^2) per speed command, and for the two stopping emergencies.
SPEED_PROFILES = {"ACCELERATE": (6.0, 1.0), "DECELERATE": (10.0, -1.0), "MAINTAIN_SPEED": (8.0, 0.0)}
EMERGENCY_BRAKE_PROFILE = (12.0, -6.0)
STOP_PROFILE = (5.0, -2.0)

Motion = Callable[[float], "tuple[float, float, float]"]


def speed_profile(commands: dict[str, str]) -> tuple[float, float]:
    """(initial speed, acceleration) of a scene's commands."""
    if commands["emergency"] == "EMERGENCY_BRAKE":
        return EMERGENCY_BRAKE_PROFILE
    if commands["emergency"] == "PARK":
        return STOP_PROFILE if commands["speed"] == "DECELERATE" else (0.0, 0.0)
    return SPEED_PROFILES[commands["speed"]]


def distance(v0: float, accel: float, t: float) -> float:
    """Metres travelled after ``t`` seconds, braking ending at a standstill."""
    if accel < 0:
        t = min(t, v0 / -accel)
    return v0 * t + 0.5 * accel * t * t


def _curvature_for(lateral_m: float, arc_m: float) -> float:
    """Curvature (1/m) whose arc of ``arc_m`` ends ``lateral_m`` to the side (capped at a 90 deg turn)."""
    if arc_m <= 0:
        return 0.0
    lo, hi = 1e-9, (math.pi / 2) / arc_m
    if (1 - math.cos(hi * arc_m)) / hi <= lateral_m:
        return hi
    for _ in range(60):
        mid = (lo + hi) / 2
        if (1 - math.cos(mid * arc_m)) / mid < lateral_m:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


def ego_motion(commands: dict[str, str]) -> Motion:
    """Seconds since the scene's first sample -> (x, y, yaw) relative to its start pose."""
    v0, accel = speed_profile(commands)
    arc = distance(v0, accel, HORIZON_S)
    sign = {"LEFT_TURN": 1.0, "RIGHT_TURN": -1.0}.get(commands["direction"], 0.0)
    kappa = sign * _curvature_for(TURN_LATERAL_M, arc)
    drift = {"CHANGE_LANE_LEFT": 1.0, "CHANGE_LANE_RIGHT": -1.0}.get(commands["lane"], 0.0) * LANE_CHANGE_DRIFT_M

    def pose(t: float) -> tuple[float, float, float]:
        s = distance(v0, accel, max(0.0, t))
        if kappa:
            return math.sin(kappa * s) / kappa, (1 - math.cos(kappa * s)) / kappa, kappa * s
        if drift and arc > 0:  # a smooth sideways drift along a straight road
            u = min(s / arc, 1.0)
            return s, drift * (1 - math.cos(math.pi * u)) / 2, math.atan(drift * math.pi * math.sin(math.pi * u) / (2 * arc))
        return s, 0.0, 0.0

    return pose
