"""The demo scenes' content and the commands a careful driver would choose for it.

Decision rules (one place, :func:`decide`), in the vocabulary of :data:`schemas.OPTIONS`:

- direction: a curve, or the route arrow at an intersection, gives LEFT_TURN / RIGHT_TURN;
  otherwise CONTINUE_STRAIGHT.
- lane: a construction site in the ego lane gives a lane change toward the free lane the chevron
  board points to: left when a lane exists on the left (overtaking on the left, right-hand
  traffic), else right. Otherwise KEEP_LANE.
- emergency: a pedestrian in the ego lane gives EMERGENCY_BRAKE. A red light gives PARK: the
  one-hot vocabulary has no STOP, and PARK ("bring the vehicle to a complete stop") is its only
  option for the full stop a red light demands; EMERGENCY_BRAKE stays reserved for collision
  hazards. Otherwise NO_ACTION.
- speed: DECELERATE for a pedestrian (in the lane or at the kerb), a red light, a construction
  site, a near lead vehicle, or a turn / curve; MAINTAIN_SPEED for a far lead vehicle, a green
  light, or an unsignalised intersection crossed straight; ACCELERATE on a clear road.
"""
from __future__ import annotations

import random

import schemas

LAYOUTS = ("straight", "curve", "intersection")


def sample_attributes(rng: random.Random) -> dict:
    """Draw the semantic content of a scene (what is on the road), before any pixel is drawn."""
    layout = rng.choices(LAYOUTS, weights=(0.45, 0.22, 0.33))[0]
    n_lanes = rng.choice((2, 3))
    attrs = {
        "layout": layout,
        "n_lanes": n_lanes,
        "ego_lane": rng.randrange(n_lanes),  # 0 = leftmost
        "curve": None,  # "left" | "right"
        "lead": None,  # "near" | "far"
        "obstacle": False,
        "pedestrian": None,  # "in_path" | "kerb"
        "light": None,  # "red" | "green"
        "route": None,  # "left" | "straight" | "right" (intersection only)
        "other_vehicles": 0,
    }
    if layout == "straight":
        event = rng.choices(
            ("clear", "lead_near", "lead_far", "obstacle", "ped_in_path", "ped_kerb"),
            weights=(0.24, 0.16, 0.18, 0.24, 0.1, 0.08),
        )[0]
        if event.startswith("lead_"):
            attrs["lead"] = event[5:]
        elif event == "obstacle":
            attrs["obstacle"] = True
        elif event == "ped_in_path":
            attrs["pedestrian"] = "in_path"
        elif event == "ped_kerb":
            attrs["pedestrian"] = "kerb"
    elif layout == "curve":
        attrs["curve"] = rng.choice(("left", "right"))
        attrs["lead"] = rng.choices((None, "near", "far"), weights=(0.5, 0.25, 0.25))[0]
    else:
        attrs["route"] = rng.choices(("left", "straight", "right"), weights=(0.36, 0.28, 0.36))[0]
        attrs["light"] = rng.choices((None, "red", "green"), weights=(0.3, 0.4, 0.3))[0]
        if rng.random() < 0.22:
            attrs["pedestrian"] = "in_path"
    if n_lanes > 1:
        attrs["other_vehicles"] = rng.choices((0, 1, 2), weights=(0.5, 0.35, 0.15))[0]
    return attrs


def free_side(attrs: dict) -> str:
    """The lane-change side for a blocked ego lane: left when a left lane exists, else right."""
    return "left" if attrs["ego_lane"] > 0 else "right"


def decide(attrs: dict) -> dict[str, str]:
    """The commands a careful driver chooses for these scene attributes (rules in the module doc)."""
    turn = attrs["curve"] or (attrs["route"] if attrs["route"] in ("left", "right") else None)
    direction = {"left": "LEFT_TURN", "right": "RIGHT_TURN", None: "CONTINUE_STRAIGHT"}[turn]
    lane = "KEEP_LANE"
    if attrs["obstacle"]:
        lane = "CHANGE_LANE_LEFT" if free_side(attrs) == "left" else "CHANGE_LANE_RIGHT"
    if attrs["pedestrian"] == "in_path":
        emergency = "EMERGENCY_BRAKE"
    elif attrs["light"] == "red":
        emergency = "PARK"
    else:
        emergency = "NO_ACTION"
    if (
        attrs["pedestrian"]
        or attrs["light"] == "red"
        or attrs["obstacle"]
        or attrs["lead"] == "near"
        or turn is not None
    ):
        speed = "DECELERATE"
    elif attrs["lead"] == "far" or attrs["layout"] == "intersection":
        speed = "MAINTAIN_SPEED"
    else:
        speed = "ACCELERATE"
    return {"direction": direction, "lane": lane, "speed": speed, "emergency": emergency}


def command_probs(commands: dict[str, str], confidence: float = 0.9) -> dict[str, dict[str, float]]:
    """A probability answer for the probability prompt: ``confidence`` on each chosen option.

    The rest is spread evenly over the category's other options (speed includes STOP), rounded to
    two decimals so every category sums to exactly 1.
    """
    out: dict[str, dict[str, float]] = {}
    for cat in schemas.CATEGORIES:
        opts = schemas.PROB_OPTIONS[cat]
        rest = round((1.0 - confidence) / (len(opts) - 1), 2)
        vals = {o: rest for o in opts}
        vals[commands[cat]] = round(1.0 - rest * (len(opts) - 1), 2)
        out[cat] = vals
    return out


__all__ = ["LAYOUTS", "command_probs", "decide", "free_side", "sample_attributes"]
