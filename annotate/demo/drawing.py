"""Drawing the demo's scenes: a road seen from the ego car's front camera in perspective, with the
cues the decision rules of :mod:`annotate.demo.scenes` read (lead vehicles, construction sites,
pedestrians, signs, lane arrows, traffic lights) and the distractors (other-lane vehicles, trees,
clouds, colour jitter, pixel noise), every cue large enough to survive the demo model's small
input (224x112 pixels)."""
from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw

from annotate.demo.rules import free_side

#: The size of a rendered frame (nuScenes' CAM_FRONT).
DEFAULT_SIZE = (1600, 900)
#: Focal length of the renderer's camera, in image widths (``_Camera.fx``): the demo's nuScenes
#: calibration says the same, so the boxes it writes project where the objects were drawn.
FOCAL_PER_WIDTH = 0.5


@dataclass(frozen=True)
class DrawnObject:
    """An object :func:`render` drew that nuScenes annotates (its category names), where the camera
    saw it: ``right_m`` to the right of and ``ahead_m`` in front of the camera (the renderer's
    pinhole, curve bend included), ``size`` (width, length, height) in metres, and ``visibility``,
    the nuScenes level (1: 0-40 %, 2: 40-60 %, 3: 60-80 %, 4: 80-100 %) of the share of its drawn box
    inside the image (occlusion by nearer objects is not modelled). Trees, signs and traffic lights
    are drawn too; nuScenes has no category for them."""

    category: str
    right_m: float
    ahead_m: float
    size: tuple[float, float, float]
    visibility: int


class _Camera:
    """A pinhole-like projection of road coordinates (x lateral metres, z depth metres) to pixels.

    Sizes of upright objects scale with ``scale(z)`` pixels per metre. The road centre line
    bends by ``bend * z**2`` metres (a curve), which shifts everything at depth ``z``.
    """

    def __init__(self, width: int, height: int, bend: float) -> None:
        self.w, self.h = width, height
        self.horizon = 0.42 * height
        self.z0 = 5.0  # depth at the bottom image row
        self.k = (height - self.horizon) * self.z0
        self.fx = FOCAL_PER_WIDTH * width
        self.bend = bend

    def y(self, z: float) -> float:
        return self.horizon + self.k / z

    def x(self, x: float, z: float) -> float:
        return self.w / 2 + self.fx * (x + self.bend * z * z) / z

    def pt(self, x: float, z: float) -> tuple[float, float]:
        return (self.x(x, z), self.y(z))

    def scale(self, z: float) -> float:
        return self.fx / z


def _quad(cam: _Camera, x0: float, x1: float, z0: float, z1: float) -> list[tuple[float, float]]:
    """Polygon of a flat road-plane patch between lateral x0..x1 and depths z0..z1."""
    return [cam.pt(x0, z0), cam.pt(x1, z0), cam.pt(x1, z1), cam.pt(x0, z1)]


def _strip(draw: ImageDraw.ImageDraw, cam: _Camera, x0: float, x1: float, z0: float, z1: float, fill, steps: int = 12) -> None:
    """A road-plane patch drawn as several quads so it follows the curve."""
    zs = np.geomspace(z0, z1, steps + 1)
    for a, b in zip(zs[:-1], zs[1:]):
        draw.polygon(_quad(cam, x0, x1, float(a), float(b)), fill=fill)


def _jitter(rng: random.Random, rgb: tuple[int, int, int], amount: int) -> tuple[int, int, int]:
    return tuple(max(0, min(255, c + rng.randint(-amount, amount))) for c in rgb)  # type: ignore[return-value]


def _draw_car(draw: ImageDraw.ImageDraw, cx: float, base_y: float, s: float, colour) -> None:
    """Rear view of a car, ``s`` pixels per metre, bottom centre at (cx, base_y)."""
    w, h = 1.9 * s, 1.45 * s
    x0, y0 = cx - w / 2, base_y - h
    draw.rectangle([x0 + 0.1 * s, base_y - 0.3 * s, x0 + 0.5 * s, base_y], fill=(20, 20, 20))
    draw.rectangle([cx + w / 2 - 0.5 * s, base_y - 0.3 * s, cx + w / 2 - 0.1 * s, base_y], fill=(20, 20, 20))
    draw.rectangle([x0, y0 + 0.45 * h, x0 + w, base_y - 0.2 * s], fill=colour)
    draw.polygon([(x0 + 0.2 * s, y0 + 0.45 * h), (x0 + w - 0.2 * s, y0 + 0.45 * h), (x0 + w - 0.4 * s, y0), (x0 + 0.4 * s, y0)], fill=colour)
    draw.polygon([(x0 + 0.35 * s, y0 + 0.42 * h), (x0 + w - 0.35 * s, y0 + 0.42 * h), (x0 + w - 0.5 * s, y0 + 0.08 * h), (x0 + 0.5 * s, y0 + 0.08 * h)], fill=(40, 50, 60))
    ly = y0 + 0.55 * h
    draw.rectangle([x0 + 0.05 * s, ly, x0 + 0.45 * s, ly + 0.22 * s], fill=(230, 20, 20))
    draw.rectangle([x0 + w - 0.45 * s, ly, x0 + w - 0.05 * s, ly + 0.22 * s], fill=(230, 20, 20))


def _draw_pedestrian(draw: ImageDraw.ImageDraw, cx: float, base_y: float, s: float, shirt, trousers) -> None:
    """A standing pedestrian (exaggerated 2 m tall), ``s`` pixels per metre, feet at (cx, base_y)."""
    leg_h, body_h, head_r = 0.9 * s, 0.8 * s, 0.2 * s
    draw.rectangle([cx - 0.28 * s, base_y - leg_h, cx - 0.04 * s, base_y], fill=trousers)
    draw.rectangle([cx + 0.04 * s, base_y - leg_h, cx + 0.28 * s, base_y], fill=trousers)
    draw.rectangle([cx - 0.36 * s, base_y - leg_h - body_h, cx + 0.36 * s, base_y - leg_h], fill=shirt)
    draw.rectangle([cx - 0.5 * s, base_y - leg_h - body_h, cx - 0.36 * s, base_y - leg_h - 0.2 * s], fill=shirt)
    draw.rectangle([cx + 0.36 * s, base_y - leg_h - body_h, cx + 0.5 * s, base_y - leg_h - 0.2 * s], fill=shirt)
    hy = base_y - leg_h - body_h - head_r
    draw.ellipse([cx - head_r, hy - head_r, cx + head_r, hy + head_r], fill=(225, 180, 140))


def _draw_cone(draw: ImageDraw.ImageDraw, cx: float, base_y: float, s: float) -> None:
    h, w = 1.0 * s, 0.6 * s
    draw.polygon([(cx - w / 2, base_y), (cx + w / 2, base_y), (cx, base_y - h)], fill=(255, 110, 0))
    draw.rectangle([cx - w * 0.3, base_y - 0.5 * h, cx + w * 0.3, base_y - 0.38 * h], fill=(255, 255, 255))
    draw.rectangle([cx - w * 0.6, base_y - 0.08 * s, cx + w * 0.6, base_y], fill=(255, 110, 0))


def _draw_arrow_board(draw: ImageDraw.ImageDraw, cx: float, base_y: float, s: float, side: str) -> None:
    """Striped construction barrier with a yellow chevron board pointing to ``side``."""
    bw, bh = 3.0 * s, 0.9 * s
    x0, y0 = cx - bw / 2, base_y - bh
    draw.rectangle([x0, y0, x0 + bw, base_y - 0.3 * s], fill=(255, 255, 255))
    n = 6
    for i in range(n):
        if i % 2 == 0:
            draw.rectangle([x0 + i * bw / n, y0, x0 + (i + 1) * bw / n, base_y - 0.3 * s], fill=(240, 40, 20))
    draw.rectangle([x0 + 0.1 * s, base_y - 0.3 * s, x0 + 0.25 * s, base_y], fill=(60, 60, 60))
    draw.rectangle([x0 + bw - 0.25 * s, base_y - 0.3 * s, x0 + bw - 0.1 * s, base_y], fill=(60, 60, 60))
    # chevron board above the barrier
    cw, ch = 2.2 * s, 1.1 * s
    cy0 = y0 - ch
    draw.rectangle([cx - cw / 2, cy0, cx + cw / 2, y0], fill=(20, 20, 20))
    d = -1 if side == "left" else 1
    for k in (-0.55, 0.0, 0.55):
        tipx = cx + (k + 0.3 * d) * s
        backx = cx + (k - 0.3 * d) * s
        draw.polygon(
            [(backx, cy0 + 0.1 * ch), (tipx, cy0 + 0.5 * ch), (backx, cy0 + 0.9 * ch), (backx + 0.2 * d * s, cy0 + 0.5 * ch)],
            fill=(255, 215, 0),
        )


def _draw_sign_arrow(draw: ImageDraw.ImageDraw, cx: float, cy: float, r: float, kind: str, fg) -> None:
    """An arrow glyph (left / right / straight) centred at (cx, cy) of half-size r."""
    t = 0.22 * r
    if kind == "straight":
        draw.rectangle([cx - t, cy - 0.3 * r, cx + t, cy + 0.85 * r], fill=fg)
        draw.polygon([(cx - 0.6 * r, cy - 0.25 * r), (cx + 0.6 * r, cy - 0.25 * r), (cx, cy - 0.9 * r)], fill=fg)
        return
    d = 1 if kind == "left" else -1
    draw.rectangle([cx + 0.15 * r * d - t, cy - 0.1 * r, cx + 0.15 * r * d + t, cy + 0.85 * r], fill=fg)
    xa, xb = sorted((cx + 0.15 * r * d + t * d, cx - 0.35 * r * d))
    draw.rectangle([xa, cy - 0.1 * r - 2 * t, xb, cy - 0.1 * r], fill=fg)
    tip = cx - 0.9 * r * d
    back = cx - 0.35 * r * d
    draw.polygon([(back, cy - 0.1 * r - t - 0.5 * r), (back, cy - 0.1 * r - t + 0.5 * r), (tip, cy - 0.1 * r - t)], fill=fg)


def _draw_lane_arrow(draw: ImageDraw.ImageDraw, cam: _Camera, z: float, kind: str) -> None:
    """A painted lane arrow in the ego lane at depth z (drawn in the road plane, bold)."""
    white = (245, 245, 245)
    _strip(draw, cam, -0.3, 0.3, z, z + 3.5, white, steps=3)
    if kind == "straight":
        zt = z + 3.5
        draw.polygon([cam.pt(-0.9, zt), cam.pt(0.9, zt), cam.pt(0.0, zt + 2.5)], fill=white)
        return
    d = -1 if kind == "left" else 1
    zb = z + 3.0
    xa, xb = sorted((0.0, 1.2 * d))
    draw.polygon(_quad(cam, xa, xb, zb, zb + 1.2), fill=white)
    tipx = 2.4 * d
    draw.polygon([cam.pt(1.2 * d, zb - 0.9), cam.pt(1.2 * d, zb + 2.1), cam.pt(tipx, zb + 0.6)], fill=white)


def render(attrs: dict, rng: random.Random, size: tuple[int, int] = DEFAULT_SIZE, noise_seed: int = 0,
           drawn: list[DrawnObject] | None = None) -> Image.Image:
    """Draw the scene described by ``attrs`` (see :func:`sample_attributes`); ``drawn`` (a list)
    receives the :class:`DrawnObject` s nuScenes would annotate, in drawing order (no random draw
    depends on it: the image is the same either way)."""
    width, height = size
    bend = {"left": -1.0, "right": 1.0, None: 0.0}[attrs["curve"]] * rng.uniform(0.009, 0.013)
    cam = _Camera(width, height, bend)

    def note(category: str, x: float, z: float, w_m: float, l_m: float, h_m: float, px_w: float, px_h: float) -> None:
        """Record an object drawn with bottom centre at road (x, z) and a box of px_w x px_h pixels."""
        if drawn is None:
            return
        cx, by = cam.x(x, z), cam.y(z)
        box = (cx - px_w / 2, by - px_h, cx + px_w / 2, by)
        inside = max(0.0, min(box[2], width) - max(box[0], 0)) * max(0.0, min(box[3], height) - max(box[1], 0))
        share = inside / max(px_w * px_h, 1e-9)
        level = 1 if share < 0.4 else 2 if share < 0.6 else 3 if share < 0.8 else 4
        drawn.append(DrawnObject(category, x + bend * z * z, z, (w_m, l_m, h_m), level))
    img = Image.new("RGB", size)
    draw = ImageDraw.Draw(img)
    hz = cam.horizon
    sky_top, sky_bot = _jitter(rng, (70, 130, 205), 20), _jitter(rng, (170, 205, 235), 15)
    for i in range(0, int(hz) + 1, 4):
        t = i / max(hz, 1)
        c = tuple(int(a + (b - a) * t) for a, b in zip(sky_top, sky_bot))
        draw.rectangle([0, i, width, i + 4], fill=c)
    for _ in range(rng.randint(0, 3)):
        cx, cy, r = rng.uniform(0, width), rng.uniform(0.05, 0.3) * height, rng.uniform(0.03, 0.07) * width
        draw.ellipse([cx - r, cy - r / 3, cx + r, cy + r / 3], fill=_jitter(rng, (240, 240, 245), 8))
    draw.rectangle([0, hz, width, height], fill=_jitter(rng, (80, 140, 60), 18))
    # far tree line on the horizon
    tree = _jitter(rng, (40, 90, 40), 12)
    x = 0.0
    while x < width:
        r = rng.uniform(0.01, 0.025) * width
        draw.ellipse([x - r, hz - r, x + r, hz + r * 0.4], fill=tree)
        x += r * 1.3

    n, e = attrs["n_lanes"], attrs["ego_lane"]
    lane_w = 3.6
    left_edge, right_edge = (-e - 0.5) * lane_w, (n - e - 0.5) * lane_w
    road = _jitter(rng, (95, 95, 100), 12)
    z_far = 120.0
    inter = attrs["layout"] == "intersection"
    z_i = rng.uniform(13.0, 17.0) if inter else None  # near edge of the cross street
    cross_w = 11.0
    _strip(draw, cam, left_edge - 0.6, right_edge + 0.6, cam.z0 * 0.9, z_far, road, steps=40)
    if inter:
        y_near, y_far = cam.y(z_i), cam.y(z_i + cross_w)
        draw.rectangle([0, y_far, width, y_near], fill=road)
    # lane markings
    white = (235, 235, 235)
    for i in range(n + 1):
        xb = left_edge + i * lane_w
        solid = i in (0, n)
        z = cam.z0 * 0.9
        while z < z_far:
            seg = (z, z_far) if solid else (z, z + 3.0)
            za, zb = seg
            if inter:
                if za < z_i - 0.6 < zb:
                    zb = z_i - 0.6
                elif z_i - 0.6 <= za < z_i + cross_w:
                    za = z_i + cross_w
                    zb = max(zb, za + 3.0) if not solid else z_far
            if zb > za:
                _strip(draw, cam, xb - 0.1, xb + 0.1, za, min(zb, z_far), white, steps=24 if solid else 2)
            if solid:
                break
            z += 9.0
        if solid and inter:
            _strip(draw, cam, xb - 0.1, xb + 0.1, z_i + cross_w, z_far, white, steps=8)
    if inter:
        _strip(draw, cam, left_edge, right_edge, z_i - 1.3, z_i - 0.6, white, steps=1)  # stop line
        _draw_lane_arrow(draw, cam, rng.uniform(6.0, 7.0), attrs["route"])

    # other-lane vehicles (distractors), drawn far to near
    objects: list[tuple[float, Callable[[ImageDraw.ImageDraw], None]]] = []
    car_colours = [(200, 200, 205), (30, 60, 160), (160, 30, 30), (40, 40, 45), (230, 230, 230), (90, 110, 60)]
    other_lanes = [i for i in range(n) if i != e]
    for _ in range(attrs["other_vehicles"]):
        lane = rng.choice(other_lanes)
        z = rng.uniform(9.0, 40.0) if not inter else rng.uniform(8.0, z_i - 2.0)
        xc = left_edge + (lane + 0.5) * lane_w + rng.uniform(-0.3, 0.3)
        col = rng.choice(car_colours)
        objects.append((z, lambda d, xc=xc, z=z, col=col: _draw_car(d, cam.x(xc, z), cam.y(z), cam.scale(z), col)))
        note("vehicle.car", xc, z, 1.9, 4.6, 1.45, 1.9 * cam.scale(z), 1.45 * cam.scale(z))
    if attrs["lead"]:
        z = rng.uniform(6.5, 9.5) if attrs["lead"] == "near" else rng.uniform(18.0, 26.0)
        col = rng.choice(car_colours)
        xc = rng.uniform(-0.25, 0.25)
        objects.append((z, lambda d, xc=xc, z=z, col=col: _draw_car(d, cam.x(xc, z), cam.y(z), cam.scale(z), col)))
        note("vehicle.car", xc, z, 1.9, 4.6, 1.45, 1.9 * cam.scale(z), 1.45 * cam.scale(z))
    if attrs["obstacle"]:
        zc = rng.uniform(11.0, 16.0)
        side = free_side(attrs)
        for k in range(5):
            xc = -1.5 + k * 0.75
            zz = zc - 0.6 + 0.3 * k * (1 if side == "left" else -1) + 1.2
            objects.append((zz, lambda d, xc=xc, zz=zz: _draw_cone(d, cam.x(xc, zz), cam.y(zz), cam.scale(zz) * 1.2)))
            note("movable_object.trafficcone", xc, zz, 0.72, 0.72, 1.2, 0.72 * cam.scale(zz) * 1.2, 1.2 * cam.scale(zz))
        zb = zc + 2.5
        objects.append((zb, lambda d, zb=zb, side=side: _draw_arrow_board(d, cam.x(0.0, zb), cam.y(zb), cam.scale(zb) * 1.3, side)))
        note("movable_object.barrier", 0.0, zb, 3.9, 0.3, 2.6, 3.9 * cam.scale(zb), 2.6 * cam.scale(zb))
    if attrs["pedestrian"]:
        z_c = (z_i - 4.0) if inter else rng.uniform(10.0, 14.0)
        zebra_len = 3.0
        for k in range(-8, 9):
            xs = k * 1.0
            if left_edge <= xs - 0.25 and xs + 0.25 <= right_edge:
                _strip(draw, cam, xs - 0.25, xs + 0.25, z_c, z_c + zebra_len, white, steps=2)
        if attrs["pedestrian"] == "in_path":
            px = rng.uniform(-0.8, 0.8)
        else:  # at the kerb, just off the road on a side with no traffic of ours in between
            px = right_edge + 0.7 if rng.random() < 0.5 else left_edge - 0.7
        pz = z_c + zebra_len / 2
        shirt = rng.choice([(230, 30, 160), (250, 220, 0), (0, 200, 230), (255, 90, 0)])
        trousers = rng.choice([(30, 30, 80), (40, 40, 40), (90, 60, 30)])
        objects.append((pz, lambda d, px=px, pz=pz, shirt=shirt, trousers=trousers: _draw_pedestrian(d, cam.x(px, pz), cam.y(pz), cam.scale(pz) * 1.15, shirt, trousers)))
        note("human.pedestrian.adult", px, pz, 1.15, 0.6, 2.4, 1.15 * cam.scale(pz), 2.1 * 1.15 * cam.scale(pz))
    # roadside items: trees, curve warning sign, route sign, traffic light
    for _ in range(rng.randint(2, 5)):
        zt = rng.uniform(12.0, 60.0)
        side = rng.choice((-1, 1))
        xt = (left_edge - rng.uniform(3.0, 8.0)) if side < 0 else (right_edge + rng.uniform(3.0, 8.0))
        col = _jitter(rng, (35, 100, 40), 15)
        def _tree(d, xt=xt, zt=zt, col=col):
            s = cam.scale(zt)
            bx, by = cam.x(xt, zt), cam.y(zt)
            d.rectangle([bx - 0.2 * s, by - 2.5 * s, bx + 0.2 * s, by], fill=(90, 60, 30))
            d.ellipse([bx - 1.5 * s, by - 5.5 * s, bx + 1.5 * s, by - 2.0 * s], fill=col)
        objects.append((zt, _tree))
    if attrs["curve"]:
        zs = rng.uniform(12.0, 16.0)
        xs = right_edge + 1.2 if attrs["curve"] == "left" else left_edge - 1.2
        kind = attrs["curve"]
        def _curve_sign(d, xs=xs, zs=zs, kind=kind):
            s = cam.scale(zs) * 1.5
            bx, by = cam.x(xs, zs), cam.y(zs)
            d.rectangle([bx - 0.08 * s, by - 2.4 * s, bx + 0.08 * s, by], fill=(120, 120, 120))
            cy, r = by - 2.4 * s, 0.75 * s
            d.polygon([(bx, cy - r), (bx + r, cy), (bx, cy + r), (bx - r, cy)], fill=(250, 200, 0))
            _draw_sign_arrow(d, bx, cy, 0.6 * r, kind, (10, 10, 10))
        objects.append((zs, _curve_sign))
    if inter:
        route = attrs["route"]
        zr = z_i - 2.0
        xr = right_edge + 1.3
        def _route_sign(d, xr=xr, zr=zr, route=route):
            s = cam.scale(zr) * 1.5
            bx, by = cam.x(xr, zr), cam.y(zr)
            d.rectangle([bx - 0.08 * s, by - 2.2 * s, bx + 0.08 * s, by], fill=(120, 120, 120))
            r = 0.6 * s
            cy = by - 2.2 * s - r
            d.ellipse([bx - r, cy - r, bx + r, cy + r], fill=(20, 70, 200))
            _draw_sign_arrow(d, bx, cy, 0.8 * r, route, (250, 250, 250))
        objects.append((zr, _route_sign))
        if attrs["light"]:
            light = attrs["light"]
            zl = z_i + 1.0
            def _light(d, zl=zl, light=light):
                s = cam.scale(zl) * 1.6
                pole_x = cam.x(right_edge + 0.8, zl)
                by = cam.y(zl)
                top = by - 4.2 * s
                d.rectangle([pole_x - 0.1 * s, top, pole_x + 0.1 * s, by], fill=(80, 80, 80))
                hx = cam.x(0.0, zl)
                d.rectangle([hx, top - 0.08 * s, pole_x, top + 0.08 * s], fill=(80, 80, 80))
                hw, hh = 0.45 * s, 1.3 * s
                d.rectangle([hx - hw, top, hx + hw, top + hh], fill=(25, 25, 25))
                lr = 0.3 * s
                red_on, green_on = (light == "red"), (light == "green")
                cy_r, cy_g = top + 0.33 * hh, top + 0.72 * hh
                if red_on:
                    d.ellipse([hx - 1.6 * lr, cy_r - 1.6 * lr, hx + 1.6 * lr, cy_r + 1.6 * lr], fill=(140, 40, 40))
                if green_on:
                    d.ellipse([hx - 1.6 * lr, cy_g - 1.6 * lr, hx + 1.6 * lr, cy_g + 1.6 * lr], fill=(40, 130, 70))
                d.rectangle([hx - hw, top, hx + hw, top + hh], outline=(25, 25, 25), width=max(1, int(0.05 * s)))
                d.ellipse([hx - lr, cy_r - lr, hx + lr, cy_r + lr], fill=(255, 30, 30) if red_on else (60, 20, 20))
                d.ellipse([hx - lr, cy_g - lr, hx + lr, cy_g + lr], fill=(30, 255, 100) if green_on else (20, 50, 30))
            objects.append((zl, _light))
    for _, fn in sorted(objects, key=lambda o: -o[0]):
        fn(draw)

    arr = np.asarray(img, dtype=np.float32)
    nrng = np.random.default_rng(noise_seed)
    arr *= nrng.uniform(0.85, 1.1)  # exposure
    arr += nrng.uniform(-8, 8, size=3)  # white balance tint
    block = max(1, width // 200)  # noise grain relative to the image, so renders at any size look alike
    small = nrng.normal(0.0, 5.0, size=(height // block + 1, width // block + 1, 3)).astype(np.float32)
    arr += np.repeat(np.repeat(small, block, axis=0), block, axis=1)[:height, :width]
    return Image.fromarray(np.clip(arr, 0, 255).astype(np.uint8), "RGB")


__all__ = ["DEFAULT_SIZE", "render"]
