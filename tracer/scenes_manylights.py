"""A many-light scene: a gallery lit by 1,040 small emissive triangles of varied power.

A ceiling grid of 20 x 13 small lamps (520 triangles) whose radiance spans two decades
(log-uniform) in warm and cool whites, and a "neon" band of 260 coloured strip lights on the
back wall (520 triangles) following two sine waves, over a room with boxes and pillars that
cast many overlapping soft shadows; one box is glossy (GGX). Plain next-event estimation
drowns here: most light samples land on lamps that contribute little to a given point.

``manylights`` keeps the camera still for every frame (temporal reuse accumulates);
``manylights-pan`` pans and dollies the camera (temporal reuse must reproject).
The layout is fixed by a seeded generator, so the scene is the same on every machine.
"""

from __future__ import annotations

import functools

import numpy as np

from .camera import Camera
from .scene import Material, Scene, SceneBuilder, cube, rectangle, rotate, scale, translate

_WALL = Material((0.72, 0.70, 0.66))
_FLOOR = Material((0.45, 0.42, 0.38))
_BOX = Material((0.60, 0.55, 0.50))
_GLOSSY = Material((0.75, 0.72, 0.70), roughness=0.18)
_LAMP = Material((0.0, 0.0, 0.0))
_ORIGIN, _TARGET = (0.0, 1.25, 4.6), (0.0, 0.95, 0.0)


def _still(frame: int) -> Camera:
    return Camera(_ORIGIN, _TARGET, fov=55.0)


def _pan(frame: int, period: int = 60) -> Camera:
    """Sideways pan of +-0.6 and a slow dolly; frame 0 is the still camera."""
    t = 2 * np.pi * frame / period
    o = (_ORIGIN[0] + 0.6 * np.sin(t), _ORIGIN[1], _ORIGIN[2] - 0.3 * (1 - np.cos(t)))
    return Camera(o, _TARGET, fov=55.0)


def _build(name: str, path, description: str) -> Scene:
    rng = np.random.default_rng(20200707)
    b = SceneBuilder()
    # room [-2.5, 2.5] x [0, 2.6] x [-2.2, 5]: floor, ceiling, back and side walls
    b.add("floor", rectangle(translate(0, 0, 1.4) @ rotate((1, 0, 0), -90) @ scale(2.5, 3.6, 1)),
          _FLOOR)
    b.add("ceiling", rectangle(translate(0, 2.6, 1.4) @ rotate((1, 0, 0), 90)
                               @ scale(2.5, 3.6, 1)), _WALL)
    b.add("back", rectangle(translate(0, 1.3, -2.2) @ scale(2.5, 1.3, 1)), _WALL)
    b.add("left", rectangle(translate(-2.5, 1.3, 1.4) @ rotate((0, 1, 0), 90)
                            @ scale(3.6, 1.3, 1)), _WALL)
    b.add("right", rectangle(translate(2.5, 1.3, 1.4) @ rotate((0, 1, 0), -90)
                             @ scale(3.6, 1.3, 1)), _WALL)
    b.add("box-a", cube(translate(-1.1, 0.45, -0.6) @ rotate((0, 1, 0), 25) @ scale(0.45)), _BOX)
    b.add("box-glossy", cube(translate(0.9, 0.35, 0.2) @ rotate((0, 1, 0), -15)
                             @ scale(0.5, 0.35, 0.35)), _GLOSSY)
    b.add("shelf", cube(translate(0.2, 1.1, -1.6) @ scale(1.3, 0.04, 0.35)), _BOX)
    for i, x in enumerate((-1.9, 1.9)):
        b.add(f"pillar-{i}", cube(translate(x, 1.3, -0.9) @ scale(0.12, 1.3, 0.12)), _BOX)
    # ceiling lamps: 20 x 13 grid, facing down, radiance log-uniform over [0.5, 50]
    warm, cool = np.array([1.0, 0.78, 0.55]), np.array([0.62, 0.78, 1.0])
    for j, z in enumerate(np.linspace(-1.9, 3.0, 13)):
        for i, x in enumerate(np.linspace(-2.2, 2.2, 20)):
            size = rng.uniform(0.025, 0.06)
            le = np.exp(rng.uniform(np.log(0.5), np.log(50.0)))
            col = warm if rng.random() < 0.6 else cool
            b.add(f"lamp-{j:02d}-{i:02d}",
                  rectangle(translate(x, 2.59, z) @ rotate((1, 0, 0), 90) @ scale(size)),
                  _LAMP, emission=tuple(le * col))
    # neon band: 260 short strips on two sine waves across the back wall, facing +z
    palette = np.array([[1.0, 0.1, 0.4], [0.1, 0.9, 1.0], [1.0, 0.6, 0.05], [0.4, 1.0, 0.2]])
    for i, s in enumerate(np.linspace(-2.3, 2.3, 130)):
        for k in range(2):
            yy = 1.75 + 0.28 * np.sin(2.2 * s + k * np.pi) - 0.25 * k
            le = np.exp(rng.uniform(np.log(1.5), np.log(15.0)))
            b.add(f"neon-{k}-{i:03d}",
                  rectangle(translate(s, yy, -2.19) @ rotate((0, 0, 1), 30 * np.cos(2.2 * s))
                            @ scale(0.016, 0.006, 1)),
                  _LAMP, emission=tuple(le * palette[(i // 13 + k) % 4]))
    return b.build(name, path, description)


@functools.lru_cache(maxsize=None)
def manylights() -> Scene:
    return _build("manylights", _still,
                  "gallery lit by 1,040 small emissive triangles of varied power (still camera)")


@functools.lru_cache(maxsize=None)
def manylights_pan() -> Scene:
    return _build("manylights-pan", _pan,
                  "the many-light gallery with a panning, dollying camera (for temporal reuse)")
