"""The synthetic scene generator: deterministic, every option reachable, answers valid, cues drawn."""
import random

import numpy as np
import pytest

import schemas
from annotate import parse
from annotate.demo import scenes

N_ATTR = 3000  # attribute draws are cheap (no pixels)


def _attrs(seed: int) -> dict:
    return scenes.sample_attributes(random.Random(seed))


def test_same_seed_same_scene_other_seed_other_image():
    a, b = scenes.generate_scene(7, size=(480, 270)), scenes.generate_scene(7, size=(480, 270))
    assert a.commands == b.commands and a.strategy == b.strategy and a.attributes == b.attributes
    assert np.array_equal(np.asarray(a.image), np.asarray(b.image))
    c = scenes.generate_scene(8, size=(480, 270))
    assert not np.array_equal(np.asarray(a.image), np.asarray(c.image))


def test_default_size_is_the_front_camera():
    s = scenes.generate_scene(1)
    assert s.image.size == scenes.DEFAULT_SIZE == (1600, 900)
    assert s.image.mode == "RGB"


def test_every_option_of_every_category_occurs():
    seen = {cat: set() for cat in schemas.CATEGORIES}
    for seed in range(N_ATTR):
        cmd = scenes.decide(_attrs(seed))
        for cat in schemas.CATEGORIES:
            seen[cat].add(cmd[cat])
    assert seen == {cat: set(opts) for cat, opts in schemas.OPTIONS.items()}


def test_commands_are_valid_and_parse_back():
    for seed in range(N_ATTR):
        a = _attrs(seed)
        cmd = scenes.decide(a)
        assert set(cmd) == set(schemas.CATEGORIES)
        for cat in schemas.CATEGORIES:
            assert cmd[cat] in schemas.OPTIONS[cat]
        r = parse.parse_command(schemas.format_command(cmd))
        assert r.ok and r.choices == cmd


def test_strategies_follow_the_paper_template_and_parse():
    for seed in range(300):
        a = _attrs(seed)
        text = scenes.strategy_text(a, scenes.decide(a), random.Random(seed))
        assert text.startswith(scenes.STRATEGY_PREFIX)
        assert text.startswith("When driving in the current scenario, the driving decision-making thinking process is: ")
        r = parse.parse_strategy(text)
        assert r.ok, (seed, r.error)


@pytest.mark.parametrize(
    "change, expect",
    [
        (dict(pedestrian="in_path"), dict(emergency="EMERGENCY_BRAKE", speed="DECELERATE")),
        (dict(pedestrian="kerb"), dict(emergency="NO_ACTION", speed="DECELERATE")),
        (dict(obstacle=True, ego_lane=0), dict(lane="CHANGE_LANE_RIGHT", speed="DECELERATE")),
        (dict(obstacle=True, ego_lane=1), dict(lane="CHANGE_LANE_LEFT", speed="DECELERATE")),
        (dict(lead="near"), dict(speed="DECELERATE", lane="KEEP_LANE")),
        (dict(lead="far"), dict(speed="MAINTAIN_SPEED")),
        ({}, dict(speed="ACCELERATE", direction="CONTINUE_STRAIGHT", emergency="NO_ACTION")),
        (dict(layout="curve", curve="left"), dict(direction="LEFT_TURN", speed="DECELERATE")),
        (dict(layout="intersection", route="right", light="green"), dict(direction="RIGHT_TURN")),
        (dict(layout="intersection", route="straight", light="green"), dict(speed="MAINTAIN_SPEED")),
        (dict(layout="intersection", route="straight", light="red"), dict(emergency="PARK", speed="DECELERATE")),
        (dict(layout="intersection", route="left", light="red", pedestrian="in_path"), dict(emergency="EMERGENCY_BRAKE")),
    ],
)
def test_decision_rules(change, expect):
    base = {"layout": "straight", "n_lanes": 2, "ego_lane": 0, "curve": None, "lead": None, "obstacle": False,
            "pedestrian": None, "light": None, "route": None, "other_vehicles": 0}
    cmd = scenes.decide({**base, **change})
    for cat, opt in expect.items():
        assert cmd[cat] == opt, (change, cmd)


def _find(pred, limit: int = 2000) -> int:
    return next(s for s in range(limit) if pred(_attrs(s)))


def _pixels(seed: int, **overrides) -> np.ndarray:
    """Render seed's scene with attributes overridden, at a small size (the cue must still show)."""
    a = {**_attrs(seed), **overrides}
    img = scenes.render(a, random.Random(f"render-{seed}"), size=(224, 126), noise_seed=seed)
    return np.asarray(img).astype(int)


def _count(px: np.ndarray, lo, hi) -> int:
    m = np.ones(px.shape[:2], bool)
    for c in range(3):
        m &= (px[..., c] >= lo[c]) & (px[..., c] <= hi[c])
    return int(m.sum())


def test_cues_are_visible_at_model_input_size():
    """The label cues leave pixels in the small image: red lamp, cones, pedestrian, the lead car."""
    red = _find(lambda a: a["light"] == "red")
    lit_red = _count(_pixels(red), (200, 0, 0), (255, 80, 80))
    unlit = _count(_pixels(red, light="green"), (200, 0, 0), (255, 80, 80))
    assert lit_red > unlit + 4

    obst = _find(lambda a: a["obstacle"])
    orange = ((200, 60, 0), (255, 160, 60))
    assert _count(_pixels(obst), *orange) > _count(_pixels(obst, obstacle=False), *orange) + 20

    ped = _find(lambda a: a["pedestrian"] == "in_path")
    with_ped, without = _pixels(ped), _pixels(ped, pedestrian=None)
    assert np.abs(with_ped - without).sum(axis=2).astype(bool).sum() > 50

    for lead in ("near", "far"):
        s = _find(lambda a: a["layout"] == "straight" and a["lead"] == lead and not a["other_vehicles"])
        diff = np.abs(_pixels(s) - _pixels(s, lead=None)).sum(axis=2) > 30
        assert diff.sum() > (10 if lead == "far" else 200), lead
    near = _find(lambda a: a["layout"] == "straight" and a["lead"] == "near" and not a["other_vehicles"])
    d_near = (np.abs(_pixels(near) - _pixels(near, lead=None)).sum(axis=2) > 30).sum()
    d_far = (np.abs(_pixels(near, lead="far") - _pixels(near, lead=None)).sum(axis=2) > 30).sum()
    assert d_near > 2 * d_far  # near and far look different, not just present


def test_curve_direction_shows_in_the_road():
    s = _find(lambda a: a["layout"] == "curve")
    left, right = _pixels(s, curve="left"), _pixels(s, curve="right")
    assert np.abs(left - right).sum() > 0
    # the road (grey) upper half leans toward the curve side
    def grey_centre(px):
        band = px[int(px.shape[0] * 0.45) : int(px.shape[0] * 0.55)]
        g = (np.abs(band[..., 0] - band[..., 1]) < 12) & (np.abs(band[..., 1] - band[..., 2]) < 14) & (band[..., 0] > 60) & (band[..., 0] < 140)
        return np.nonzero(g)[1].mean()
    assert grey_centre(left) < grey_centre(right)


def test_command_probs_put_the_mass_on_the_command():
    cmd = scenes.decide(_attrs(3))
    probs = scenes.command_probs(cmd)
    for cat in schemas.CATEGORIES:
        assert set(probs[cat]) == set(schemas.PROB_OPTIONS[cat])
        assert abs(sum(probs[cat].values()) - 1.0) < 1e-9
        assert max(probs[cat], key=probs[cat].get) == cmd[cat]
    assert schemas.probs_to_choices(probs) == cmd
