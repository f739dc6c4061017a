"""The built-in procedural scenes (no downloads) and their camera paths.

``cornell`` reproduces Mitsuba 3's ``mitsuba.cornell_box()`` (same transforms, reflectances,
light radiance, camera and field of view; only its Gaussian film filter is replaced by the box
filter), so that both renderers converge to the same image. Frame 0 of every camera path is the
scene's still camera.
"""

from __future__ import annotations

import functools

import numpy as np

from .camera import Camera
from .scene import Material, Scene, SceneBuilder, cube, rectangle, rotate, scale, translate
from .scenes_manylights import manylights, manylights_pan

WHITE = Material((0.885809, 0.698859, 0.666422))
GREEN = Material((0.105421, 0.37798, 0.076425))
RED = Material((0.570068, 0.0430135, 0.0443706))
CORNELL_LIGHT = (18.387, 13.9873, 6.75357)


def _sway(frame: int, origin, target, amplitude: float, period: int = 48,
          fov: float = 39.3077) -> Camera:
    """A camera path: the origin swings sideways by ``amplitude`` with the given period."""
    dx = amplitude * np.sin(2 * np.pi * frame / period)
    return Camera((origin[0] + dx, origin[1], origin[2]), target, fov=fov)


def cornell() -> Scene:
    b = SceneBuilder()
    b.add("floor", rectangle(translate(0, -1, 0) @ rotate((1, 0, 0), -90)), WHITE)
    b.add("ceiling", rectangle(translate(0, 1, 0) @ rotate((1, 0, 0), 90)), WHITE)
    b.add("back", rectangle(translate(0, 0, -1)), WHITE)
    b.add("green-wall", rectangle(translate(1, 0, 0) @ rotate((0, 1, 0), -90)), GREEN)
    b.add("red-wall", rectangle(translate(-1, 0, 0) @ rotate((0, 1, 0), 90)), RED)
    b.add("small-box", cube(translate(0.335, -0.7, 0.38) @ rotate((0, 1, 0), -17) @ scale(0.3)),
          WHITE)
    b.add("large-box", cube(translate(-0.33, -0.4, -0.28) @ rotate((0, 1, 0), 18.25)
                            @ scale(0.3, 0.61, 0.3)), WHITE)
    b.add("light", rectangle(translate(0, 0.99, 0.01) @ rotate((1, 0, 0), 90)
                             @ scale(0.23, 0.19, 0.19)), WHITE, emission=CORNELL_LIGHT)
    path = functools.partial(_sway, origin=(0.0, 0.0, 3.9), target=(0.0, 0.0, 0.0), amplitude=0.3)
    return b.build("cornell", path, "Mitsuba 3's Cornell box (diffuse, one area light)")


def add_box(b: SceneBuilder, name: str, lo, hi, material: Material, turn: float = 0.0) -> None:
    """An axis-aligned box from corner lo to corner hi, turned by ``turn`` degrees about y."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c, h = (lo + hi) / 2, (hi - lo) / 2
    b.add(name, cube(translate(*c) @ rotate((0, 1, 0), turn) @ scale(*h)), material)


def add_room(b: SceneBuilder, w: float, h: float, d: float, wall: Material,
             floor: Material) -> None:
    """Floor, ceiling and four walls facing into [-w, w] x [0, h] x [-d, d]."""
    b.add("floor", rectangle(translate(0, 0, 0) @ rotate((1, 0, 0), -90) @ scale(w, d, 1)), floor)
    b.add("ceiling", rectangle(translate(0, h, 0) @ rotate((1, 0, 0), 90) @ scale(w, d, 1)), wall)
    b.add("back-wall", rectangle(translate(0, h / 2, -d) @ scale(w, h / 2, 1)), wall)
    b.add("front-wall", rectangle(translate(0, h / 2, d) @ rotate((0, 1, 0), 180)
                                  @ scale(w, h / 2, 1)), wall)
    b.add("left-wall", rectangle(translate(-w, h / 2, 0) @ rotate((0, 1, 0), 90)
                                 @ scale(d, h / 2, 1)), wall)
    b.add("right-wall", rectangle(translate(w, h / 2, 0) @ rotate((0, 1, 0), -90)
                                  @ scale(d, h / 2, 1)), wall)


def whiteroom() -> Scene:
    white = Material((0.8, 0.8, 0.8))
    b = SceneBuilder()
    add_room(b, 3.0, 2.8, 4.0, white, Material((0.7, 0.68, 0.65)))
    table = Material((0.75, 0.75, 0.75), roughness=0.2)   # glossy GGX top
    add_box(b, "table-top", (-1.2, 0.72, -1.6), (0.6, 0.78, -0.6), table, turn=10)
    for i, (x, z) in enumerate([(-1.1, -1.5), (0.5, -1.5), (-1.1, -0.7), (0.5, -0.7)]):
        add_box(b, f"table-leg-{i}", (x - 0.03, 0.0, z - 0.03), (x + 0.03, 0.72, z + 0.03), white,
             turn=10)
    add_box(b, "cabinet", (1.6, 0.0, -3.9), (2.9, 1.6, -3.3), Material((0.85, 0.85, 0.85),
                                                                   roughness=0.35))
    add_box(b, "sofa-seat", (-2.9, 0.0, 0.2), (-1.9, 0.45, 2.4), white)
    add_box(b, "sofa-back", (-2.95, 0.0, 0.2), (-2.7, 0.95, 2.4), white)
    add_box(b, "shelf", (1.8, 0.0, 1.0), (2.9, 2.0, 1.4), white, turn=-5)
    # 8 x 8 small down-lights under the ceiling and one large panel (a window) on the left wall
    for i in range(8):
        for j in range(8):
            x, z = -2.45 + 0.7 * i, -3.3 + 0.85 * j
            b.add(f"spot-{i}-{j}", rectangle(translate(x, 2.79, z) @ rotate((1, 0, 0), 90)
                                            @ scale(0.06, 0.06, 1)), white,
                  emission=(14.0, 13.3, 12.0))
    b.add("window", rectangle(translate(-2.99, 1.5, -2.0) @ rotate((0, 1, 0), 90)
                              @ scale(1.0, 0.7, 1)), white, emission=(3.0, 3.3, 3.8))
    path = functools.partial(_sway, origin=(1.9, 1.6, 3.7), target=(-0.9, 0.7, -1.0),
                             amplitude=0.5, period=64, fov=65.0)
    return b.build("whiteroom", path, "white room with furniture, 64 small ceiling lights and "
                   "a window light; glossy (GGX) table and cabinet")


def thin() -> Scene:
    b = SceneBuilder()
    checker = Material((0.8, 0.8, 0.8), checker=((0.1, 0.1, 0.1), 0.25))
    b.add("floor", rectangle(rotate((1, 0, 0), -90) @ scale(4.0, 4.0, 1)), checker)
    b.add("back-wall", rectangle(translate(0, 1.5, -2.0) @ scale(4.0, 1.5, 1)),
          Material((0.6, 0.65, 0.75)))
    bar = Material((0.7, 0.3, 0.1))
    for i in range(25):  # fence pickets 1.5 cm wide
        x = -1.5 + 0.125 * i
        add_box(b, f"picket-{i}", (x - 0.0075, 0.0, -0.6), (x + 0.0075, 1.0, -0.585), bar)
    for y in (0.25, 0.8):  # rails
        add_box(b, f"rail-{y}", (-1.6, y - 0.01, -0.63), (1.6, y + 0.01, -0.61), bar)
    for i in range(12):  # thin wires leaning towards the camera
        x = -1.2 + 0.22 * i
        b.add(f"wire-{i}", cube(translate(x, 0.6, 0.4) @ rotate((0, 0, 1), 8 * (i - 6))
                                @ scale(0.004, 0.6, 0.004)), Material((0.9, 0.9, 0.9)))
    b.add("light", rectangle(translate(0.5, 3.0, 1.0) @ rotate((1, 0, 0), 90)
                             @ scale(1.2, 0.8, 1)), Material((0.8, 0.8, 0.8)),
          emission=(9.0, 8.5, 8.0))
    path = functools.partial(_sway, origin=(0.0, 0.8, 2.0), target=(0.0, 0.5, -0.6),
                             amplitude=0.4, period=32)
    return b.build("thin", path, "thin geometry (a fence of 1.5 cm pickets, wires) over a "
                   "checker-textured floor")


def bounce() -> Scene:
    """A room lit only from two up-facing panels on top of tall cabinets, hidden from the
    camera (which stays below them): the ceiling is lit directly, everything else the camera
    sees is lit by one or two bounces."""
    wall, floor = Material((0.75, 0.74, 0.72)), Material((0.6, 0.55, 0.5))
    b = SceneBuilder()
    add_room(b, 2.5, 2.6, 3.0, wall, floor)
    for i, x in enumerate((-1.9, 1.9)):
        add_box(b, f"cabinet-{i}", (x - 0.5, 0.0, -2.95), (x + 0.5, 2.0, -2.35), wall)
        b.add(f"panel-{i}", rectangle(translate(x, 2.002, -2.65) @ rotate((1, 0, 0), -90)
                                      @ scale(0.45, 0.27, 1)), wall, emission=(9.0, 8.4, 7.4))
    add_box(b, "sofa", (-2.4, 0.0, -0.4), (-1.5, 0.5, 1.6), Material((0.55, 0.35, 0.3)))
    add_box(b, "table", (-0.5, 0.0, -1.2), (0.7, 0.75, -0.4), Material((0.7, 0.7, 0.7)), turn=15)
    add_box(b, "column", (1.2, 0.0, 0.2), (1.6, 2.6, 0.6), wall)
    path = functools.partial(_sway, origin=(0.3, 1.4, 2.8), target=(-0.2, 1.0, -1.5),
                             amplitude=0.4, period=64, fov=60.0)
    return b.build("bounce", path, "a room lit only by two up-facing panels hidden on top of "
                   "cabinets: light reaches the camera through one or two bounces")


_SCENES = {"cornell": cornell, "whiteroom": whiteroom, "thin": thin,
           "manylights": manylights, "manylights-pan": manylights_pan, "bounce": bounce}


def scene_names() -> dict[str, str]:
    """name -> one-line description of every built-in scene."""
    return {name: get_scene(name).description for name in _SCENES}


@functools.lru_cache(maxsize=None)
def get_scene(name: str) -> Scene:
    """The built-in scene ``name`` (built once per process); unknown names list the known ones."""
    if name not in _SCENES:
        raise ValueError(f"unknown scene {name!r}; known scenes: {', '.join(_SCENES)}")
    return _SCENES[name]()
