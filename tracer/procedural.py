"""Random scenes for training learned denoisers: rooms and open scenes, seeded.

``random_scene(seed)`` draws, from ``numpy.random.default_rng(seed)`` only (no global state):
a closed room (floor, ceiling, four walls) or an open scene (a floor and a back wall, misses
elsewhere); 2 to 9 objects among boxes (turned about y), UV spheres and thin objects (pickets
and wires down to 5 mm); diffuse or GGX-glossy materials with random reflectance, some with
a checker texture; 1 to 12 rectangular area lights of random size, colour and power; a camera
at a random position looking at a random point near the objects with a random field of view.
The built-in scenes (``tracer.scenes``) are not drawn from here, so they stay a test set.

Numbers from ``COLORED_ROOMS`` on draw a second family (``colored_room``): an open-fronted
box seen from outside, with two saturated side walls of random hues, neutral floor, ceiling
and back, 1 to 4 boxes or spheres, one small bright light under the ceiling and a narrow field
of view: strong colour bleeding, a directly seen light and misses around the box, which the
first family rarely shows. Lower numbers draw exactly what they drew before.
"""

from __future__ import annotations

import functools

import numpy as np

from .camera import Camera
from .scene import Material, Scene, SceneBuilder, cube, rectangle, rotate, scale, translate
from .scenes import add_box, add_room

__all__ = ["random_scene", "colored_room", "uv_sphere", "COLORED_ROOMS"]

COLORED_ROOMS = 1000  # random_scene(n) for n >= this is colored_room(n)


def uv_sphere(to_world: np.ndarray = np.eye(4), n: int = 12) -> np.ndarray:
    """Triangles (4 n^2 - 4 n... , 3, 3) of a unit UV sphere (n rings, 2n segments)."""
    th = np.linspace(0, np.pi, n + 1)
    ph = np.linspace(0, 2 * np.pi, 2 * n + 1)
    p = np.stack([np.sin(th)[:, None] * np.cos(ph), np.cos(th)[:, None] * np.ones_like(ph),
                  np.sin(th)[:, None] * np.sin(ph)], -1)  # (n+1, 2n+1, 3)
    a, b, c, d = p[:-1, :-1], p[1:, :-1], p[1:, 1:], p[:-1, 1:]
    tris = np.concatenate([np.stack([a, c, b], -2)[1:].reshape(-1, 3, 3),   # skip top pole
                           np.stack([a, d, c], -2)[:-1].reshape(-1, 3, 3)])  # skip bottom pole
    return tris @ to_world[:3, :3].T + to_world[:3, 3]


def _material(rng: np.random.Generator) -> Material:
    """Diffuse (60%) or glossy GGX (alpha 0.03..0.6); a quarter get a checker texture."""
    albedo = tuple(float(v) for v in rng.uniform(0.05, 0.9) * rng.uniform(0.3, 1.0, 3))
    rough = float(np.exp(rng.uniform(np.log(0.03), np.log(0.6)))) if rng.random() < 0.4 else None
    checker = None
    if rng.random() < 0.25:
        second = tuple(float(v) for v in rng.uniform(0.02, 0.9, 3))
        checker = (second, float(np.exp(rng.uniform(np.log(0.05), np.log(0.6)))))
    return Material(albedo, rough, checker)


def _objects(b: SceneBuilder, rng: np.random.Generator, w: float, d: float) -> list:
    """2..9 random objects on the floor y = 0 inside [-w, w] x [-d, d]; returns their centres."""
    centres = []
    for i in range(int(rng.integers(2, 10))):
        x, z = rng.uniform(-0.8 * w, 0.8 * w), rng.uniform(-0.8 * d, 0.8 * d)
        kind = rng.choice(["box", "sphere", "thin"], p=[0.45, 0.3, 0.25])
        m = _material(rng)
        if kind == "box":
            h = rng.uniform(0.1, 0.8, 3)
            y0 = 0.0 if rng.random() < 0.8 else rng.uniform(0.0, 1.0)
            add_box(b, f"box-{i}", (x - h[0], y0, z - h[2]), (x + h[0], y0 + 2 * h[1], z + h[2]), m,
                 turn=float(rng.uniform(0, 90)))
            centres.append((x, y0 + h[1], z))
        elif kind == "sphere":
            r = rng.uniform(0.1, 0.7)
            y = r if rng.random() < 0.7 else r + rng.uniform(0.0, 1.0)
            b.add(f"sphere-{i}", uv_sphere(translate(x, y, z) @ scale(r), n=16), m)
            centres.append((x, y, z))
        else:  # a row of thin pickets or leaning wires
            count, t = int(rng.integers(3, 15)), rng.uniform(0.0025, 0.02)
            height, gap = rng.uniform(0.3, 1.5), rng.uniform(0.03, 0.15)
            lean, turn = rng.uniform(-25, 25), rng.uniform(0, 180)
            for j in range(count):
                off = (j - count / 2) * gap
                b.add(f"thin-{i}-{j}", cube(translate(x, 0, z) @ rotate((0, 1, 0), turn)
                                            @ translate(off, height / 2, 0)
                                            @ rotate((0, 0, 1), lean) @ scale(t, height / 2, t)), m)
            centres.append((x, height / 2, z))
    return centres


def _lights(b: SceneBuilder, rng: np.random.Generator, w: float, h: float, d: float,
            room: bool) -> None:
    """1..12 rectangles facing down at height h (and, in rooms, sometimes a wall panel)."""
    n = int(rng.choice([1, 1, 2, 3, 4, 6, 12]))
    power = np.exp(rng.uniform(np.log(10.0), np.log(100.0)))  # total, spread over the lights
    white = Material((0.8, 0.8, 0.8))
    for i in range(n):
        sx, sz = rng.uniform(0.05, 0.8, 2) * (1.0 if n < 4 else 0.5)
        tint = 1.0 - 0.4 * rng.random(3)
        radiance = tuple(float(v) for v in power * tint / (n * 4 * sx * sz) ** 0.5)
        x, z = rng.uniform(-0.8 * w, 0.8 * w), rng.uniform(-0.8 * d, 0.8 * d)
        y = h - 0.01 if room else h * rng.uniform(0.6, 1.0)
        b.add(f"light-{i}", rectangle(translate(x, y, z) @ rotate((1, 0, 0), 90)
                                      @ scale(sx, sz, 1)), white, emission=radiance)
    if room and rng.random() < 0.3:
        y = rng.uniform(0.8, h - 0.8)
        b.add("wall-light", rectangle(translate(-w + 0.01, y, 0) @ rotate((0, 1, 0), 90)
                                      @ scale(rng.uniform(0.3, 1.5), 0.5, 1)), white,
              emission=tuple(float(v) for v in rng.uniform(1.0, 6.0) * (1 - 0.3 * rng.random(3))))


def _still(frame: int, camera: Camera) -> Camera:
    return camera


def _orbit(frame: int, camera: Camera, yaw: float, dolly: float, rise: float,
           lo=None, hi=None) -> Camera:
    """A camera path: the origin turns about the vertical axis through the target by ``yaw``
    radians per frame, moves towards it by the fraction ``dolly`` of the distance per frame and
    up by ``rise`` per frame, clipped to the box [lo, hi] where given (inside a room)."""
    o, t = np.asarray(camera.origin, float), np.asarray(camera.target, float)
    v = o - t
    c, s = np.cos(yaw * frame), np.sin(yaw * frame)
    v = np.array([c * v[0] + s * v[2], v[1], -s * v[0] + c * v[2]]) * (1.0 - dolly) ** frame
    o = t + v + np.array([0.0, rise * frame, 0.0])
    if lo is not None:
        o = np.clip(o, lo, hi)
    return Camera(tuple(float(x) for x in o), camera.target, fov=camera.fov)


def _path(seed: int, camera: Camera, moving: bool, lo=None, hi=None):
    """The camera path of scene ``seed``: still, or with ``moving`` a small orbit, dolly and
    rise drawn from their own seeded generator (so the scene itself is the still one's)."""
    if not moving:
        return functools.partial(_still, camera=camera)
    rng = np.random.default_rng([20173, int(seed)])
    yaw = float(rng.choice([-1, 1]) * np.radians(rng.uniform(0.4, 1.5)))
    return functools.partial(_orbit, camera=camera, yaw=yaw, dolly=float(rng.uniform(-0.01, 0.015)),
                             rise=float(rng.uniform(-0.01, 0.01)), lo=lo, hi=hi)


def _saturated(rng: np.random.Generator) -> Material:
    """A diffuse wall of a random hue, saturated (one channel high, the others 5-30% of it)."""
    c = rng.uniform(0.05, 0.3, 3)
    c[rng.integers(3)] = 1.0
    if rng.random() < 0.3:  # a secondary hue (yellow, cyan, magenta...)
        c[rng.integers(3)] = rng.uniform(0.5, 1.0)
    return Material(tuple(float(v) for v in rng.uniform(0.3, 0.8) * c))


def colored_room(seed: int, moving: bool = False) -> Scene:
    """Coloured room number ``seed`` (see the module note), drawn from its own seeded RNG;
    ``moving``: the camera path of ``_path`` instead of a still camera."""
    rng = np.random.default_rng([20172, int(seed)])
    w, h, d = rng.uniform(0.8, 1.5), rng.uniform(0.8, 1.5), rng.uniform(0.8, 1.5)
    neutral = Material(tuple(float(v) for v in rng.uniform(0.5, 0.9) * rng.uniform(0.75, 1, 3)))
    walls = [neutral if rng.random() < 0.7 else _material(rng) for _ in range(3)]
    b = SceneBuilder()
    b.add("floor", rectangle(rotate((1, 0, 0), -90) @ scale(w, d, 1)), walls[0])
    b.add("ceiling", rectangle(translate(0, 2 * h, 0) @ rotate((1, 0, 0), 90) @ scale(w, d, 1)),
          walls[1])
    b.add("back-wall", rectangle(translate(0, h, -d) @ scale(w, h, 1)), walls[2])
    b.add("left-wall", rectangle(translate(-w, h, 0) @ rotate((0, 1, 0), 90) @ scale(d, h, 1)),
          _saturated(rng))
    b.add("right-wall", rectangle(translate(w, h, 0) @ rotate((0, 1, 0), -90) @ scale(d, h, 1)),
          _saturated(rng))
    for i in range(int(rng.integers(1, 5))):
        x, z = rng.uniform(-0.6 * w, 0.6 * w), rng.uniform(-0.6 * d, 0.6 * d)
        m = neutral if rng.random() < 0.5 else _material(rng)
        if rng.random() < 0.7:
            e = rng.uniform(0.1, 0.35, 3) * [w, h, d]
            e[1] *= rng.uniform(1.0, 3.0)
            add_box(b, f"box-{i}", (x - e[0], 0.0, z - e[2]), (x + e[0], min(2 * e[1], 1.6 * h),
                                                               z + e[2]), m,
                 turn=float(rng.uniform(-40, 40)))
        else:
            r = rng.uniform(0.1, 0.35) * min(w, d)
            b.add(f"sphere-{i}", uv_sphere(translate(x, r, z) @ scale(r), n=16), m)
    sx, sz = rng.uniform(0.08, 0.3) * w, rng.uniform(0.08, 0.3) * d
    radiance = rng.uniform(0.3, 1.2) * (1.0 - 0.6 * rng.random(3)) * 10 / (sx * sz) ** 0.5
    b.add("light", rectangle(translate(rng.uniform(-0.3, 0.3) * w, 2 * h - 0.01 * h,
                                       rng.uniform(-0.3, 0.3) * d) @ rotate((1, 0, 0), 90)
                             @ scale(sx, sz, 1)), Material((0.8, 0.8, 0.8)),
          emission=tuple(float(v) for v in radiance))
    fov = float(rng.uniform(30, 55))
    dist = (d + 1.1 * max(w, h) / np.tan(np.radians(fov) / 2)) * rng.uniform(0.9, 1.2)
    origin = (float(rng.uniform(-0.4, 0.4) * w), float(h * rng.uniform(0.7, 1.3)), float(dist))
    target = (float(rng.normal(0, 0.1) * w), float(h * rng.uniform(0.8, 1.1)), 0.0)
    cam = Camera(origin, target, fov=fov)
    return b.build(f"procedural-{seed}", _path(seed, cam, moving),
                   f"random coloured room number {seed} ({len(b.objects)} objects)")


def random_scene(seed: int, moving: bool = False) -> Scene:
    """The random scene number ``seed`` (the same scene for the same seed, on every machine).
    ``moving``: a camera path of a small orbit, dolly and rise (``_path``, seeded; frame 0 is
    the still camera) for training temporal denoisers on sequences."""
    if seed >= COLORED_ROOMS:
        return colored_room(seed, moving)
    rng = np.random.default_rng([20171, int(seed)])
    room = rng.random() < 0.6
    w, d, h = rng.uniform(1.5, 4.0), rng.uniform(1.5, 4.0), rng.uniform(2.0, 3.5)
    b = SceneBuilder()
    if room:
        add_room(b, w, h, d, _material(rng), _material(rng))
    else:
        b.add("floor", rectangle(rotate((1, 0, 0), -90) @ scale(3 * w, 3 * d, 1)), _material(rng))
        if rng.random() < 0.7:
            b.add("back-wall", rectangle(translate(0, 2 * h, -d) @ scale(3 * w, 2 * h, 1)),
                  _material(rng))
    centres = np.array(_objects(b, rng, w, d))
    _lights(b, rng, w, h, d, room)
    target = centres[rng.integers(len(centres))] + rng.normal(0, 0.2, 3)
    azim = rng.uniform(-np.pi / 2, np.pi / 2)
    dist = rng.uniform(1.5, 2.5) * max(w, d) * (0.8 if room else 1.0)
    origin = np.array([dist * np.sin(azim), rng.uniform(0.3, 0.8 * h), dist * np.cos(azim)])
    if room:  # keep the camera inside the room
        origin = np.clip(origin, [-0.9 * w, 0.2, -0.9 * d], [0.9 * w, h - 0.2, 0.9 * d])
    cam = Camera(tuple(float(v) for v in origin), tuple(float(v) for v in target),
                 fov=float(rng.uniform(35, 75)))
    kind = "room" if room else "open scene"
    box = ((-0.9 * w, 0.2, -0.9 * d), (0.9 * w, h - 0.2, 0.9 * d)) if room else (None, None)
    return b.build(f"procedural-{seed}", _path(seed, cam, moving, *box),
                   f"random {kind} number {seed} ({len(b.objects)} objects)")
