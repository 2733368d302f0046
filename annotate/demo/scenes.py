"""Synthetic front-camera driving scenes with the commands a careful driver would choose.

:func:`generate_scene` draws, deterministically from a seed, a road seen from the ego car's front
camera (perspective, 2-3 lanes, the ego lane at the centre of the image) in one of three layouts:

- ``straight``: optionally a lead vehicle (near / far), a construction site blocking the ego lane
  (cones, a striped barrier and a chevron board pointing to the free lane), or a zebra crossing
  with a pedestrian (in the ego lane, or at the kerb about to cross);
- ``curve``: the road bends left or right (with a yellow curve-warning sign), optionally a lead
  vehicle;
- ``intersection``: a cross street, a stop line, a painted lane arrow plus a blue route sign
  (left / straight / right), optionally a traffic light over the ego lane (red / green) and a
  pedestrian on the zebra in the ego lane.

Other-lane vehicles, roadside trees, clouds, colour jitter and pixel noise are distractors. Every
label's cue is drawn large enough to survive the demo model's small input (224x112 pixels).

Decision rules: :mod:`annotate.demo.rules` (one place, :func:`~annotate.demo.rules.decide`); drawing:
:mod:`annotate.demo.drawing`.

Each scene also carries a strategy paragraph that starts with the paper's template sentence and
names what matters, phrased in a few seeded ways.
"""
from __future__ import annotations

import random
from dataclasses import dataclass, field

from PIL import Image

import schemas
from annotate.demo.drawing import DEFAULT_SIZE, FOCAL_PER_WIDTH, DrawnObject, render
from annotate.demo.rules import LAYOUTS, command_probs, decide, free_side, sample_attributes

#: The paper's template opening of a strategy answer (Strategy Prompt, appendix).
STRATEGY_PREFIX = "When driving in the current scenario, the driving decision-making thinking process is: "

#: Seed ranges, disjoint: the demo model trains on TRAIN_SEED_BASE + i, benchmarks and tests
#: measure it on HELDOUT_SEED_BASE + i, and ``realad demo`` shows DEMO_SEED_BASE + i.
TRAIN_SEED_BASE = 0
HELDOUT_SEED_BASE = 10_000_000
DEMO_SEED_BASE = 20_000_000


@dataclass
class Scene:
    """One generated frame: the image, the reference commands, the reference strategy, and how it was drawn."""

    seed: int
    image: Image.Image
    commands: dict[str, str]
    strategy: str
    attributes: dict = field(default_factory=dict)
    #: what the image shows that nuScenes annotates (:class:`annotate.demo.drawing.DrawnObject`)
    objects: list[DrawnObject] = field(default_factory=list)

    @property
    def command_text(self) -> str:
        """The reference answer to the one-hot command prompt (canonical four lines)."""
        return schemas.format_command(self.commands)


# --------------------------------------------------------------------------- strategy text

_LANES_WORD = {2: "two", 3: "three"}
_POS_WORD = {(2, 0): "left", (2, 1): "right", (3, 0): "left", (3, 1): "middle", (3, 2): "right"}

#: Phrasings of each clause a strategy may hold ({pos}, {lanes}, {side} are filled from the scene).
PHRASES: dict[str, tuple[str, ...]] = {
    "curve": (
        "the ego vehicle is in the {pos} lane of a {lanes} that curves to the {side} ahead",
        "the {lanes} bends to the {side} and the ego vehicle drives in the {pos} lane",
    ),
    "intersection": (
        "the ego vehicle is in the {pos} lane of a {lanes} approaching an intersection",
        "an intersection is ahead and the ego vehicle drives in the {pos} lane of a {lanes}",
    ),
    "straight": (
        "the ego vehicle is in the {pos} lane of a straight {lanes}",
        "the ego vehicle drives in the {pos} lane of a straight {lanes}",
    ),
    "ped_in_path": (
        "a pedestrian is crossing right in front of the ego vehicle, so brake immediately to avoid a collision and yield",
        "a pedestrian is on the crosswalk in the ego lane, so apply the emergency brake at once and let the pedestrian pass",
    ),
    "ped_kerb": (
        "a pedestrian waits at the kerb of the crosswalk, so slow down and be ready to yield",
        "a pedestrian is about to step onto the crosswalk, so decelerate and give way",
    ),
    "red": (
        "the traffic light is red, so decelerate and come to a complete stop behind the stop line",
        "the signal ahead shows red, so slow down and stop at the white stop line until it turns green",
    ),
    "green": (
        "the traffic light is green, so proceed through the intersection at a steady speed",
        "the signal shows green, so keep a steady speed while watching the cross traffic",
    ),
    "obstacle": (
        "construction cones and a barrier block the ego lane, so slow down and change to the {side} lane after checking it is free",
        "a construction zone closes the current lane and the arrow board points {side}, so decelerate and move to the {side} lane",
    ),
    "route_turn": (
        "the lane arrow and the route sign indicate a {side} turn, so slow down and turn {side} while yielding to crossing traffic",
        "the route goes {side} at this intersection, so decelerate and make the {side} turn carefully",
    ),
    "route_straight": (
        "the lane arrow points straight, so continue straight through the intersection",
        "the route continues straight ahead across the intersection",
    ),
    "curve_speed": (
        "reduce speed before the curve and steer {side} to follow the lane",
        "slow down for the {side} bend and stay centred in the lane",
    ),
    "lead_near": (
        "a vehicle is close ahead in the same lane, so decelerate to keep a safe following distance",
        "the lead vehicle is near, so slow down and keep a safe gap",
    ),
    "lead_far": (
        "a vehicle is far ahead in the same lane, so maintain the current speed and keep the gap",
        "the lead vehicle is at a comfortable distance, so keep a steady speed",
    ),
    "clear": (
        "the road ahead is clear, so keep the lane and accelerate smoothly to the speed limit",
        "no traffic participants are in the way, so keep the lane and speed up gently",
    ),
}


def _clauses(attrs: dict, commands: dict[str, str]) -> list[tuple[str, str | None]]:
    """Which clauses (key, side) the strategy of this scene holds, in reading order."""
    out: list[tuple[str, str | None]] = [(attrs["layout"], attrs["curve"])]
    if attrs["pedestrian"]:
        out.append(("ped_" + attrs["pedestrian"], None))
    if attrs["light"]:
        out.append((attrs["light"], None))
    if attrs["obstacle"]:
        out.append(("obstacle", free_side(attrs)))
    if attrs["route"] in ("left", "right"):
        out.append(("route_turn", attrs["route"]))
    elif attrs["route"] == "straight":
        out.append(("route_straight", None))
    if attrs["curve"]:
        out.append(("curve_speed", attrs["curve"]))
    if attrs["lead"]:
        out.append(("lead_" + attrs["lead"], None))
    if commands["speed"] == "ACCELERATE":
        out.append(("clear", None))
    return out


def strategy_text(attrs: dict, commands: dict[str, str], rng: random.Random) -> str:
    """The reference strategy paragraph: the template sentence, the layout, what matters, the decision."""
    n, e = attrs["n_lanes"], attrs["ego_lane"]
    fill = {"pos": _POS_WORD[(n, e)], "lanes": f"{_LANES_WORD[n]}-lane road"}
    parts = [rng.choice(PHRASES[key]).format(side=side, **fill) for key, side in _clauses(attrs, commands)]
    return STRATEGY_PREFIX + "; ".join(parts) + "."


def generate_scene(seed: int, size: tuple[int, int] = DEFAULT_SIZE) -> Scene:
    """The scene of this seed: same seed, same image, commands and strategy (any machine)."""
    rng = random.Random(seed)
    attrs = sample_attributes(rng)
    commands = decide(attrs)
    strategy = strategy_text(attrs, commands, random.Random(f"strategy-{seed}"))
    drawn: list[DrawnObject] = []
    image = render(attrs, random.Random(f"render-{seed}"), size=size, noise_seed=seed, drawn=drawn)
    return Scene(seed=seed, image=image, commands=commands, strategy=strategy, attributes=attrs, objects=drawn)


__all__ = ["DEFAULT_SIZE", "DEMO_SEED_BASE", "FOCAL_PER_WIDTH", "DrawnObject", "HELDOUT_SEED_BASE", "LAYOUTS", "STRATEGY_PREFIX", "TRAIN_SEED_BASE", "Scene",
           "command_probs", "decide", "free_side", "generate_scene", "render", "sample_attributes", "strategy_text"]
