"""Random scenes for training on other renderers' files, in the format of ``studies.xr_scenes``.

``random_scene(seed)`` builds scene ``proc<seed>``: a closed room (ceiling or wall light, or a
window onto a sky map) or an open scene under a sky map, with two to six objects (spheres,
boxes, bundles of thin rods) of the materials the validation set uses and our tracer lacks
(smooth glass, smooth and rough conductors, textures), random colours, light and camera. The
same seed gives the same scene on every machine. None of these scenes is one of the four of
the validation set (their layouts are drawn, not written), and their skies are the procedural
``dusk`` and ``overcast`` maps, not the validation set's ``sky``.

``lookup(name)`` resolves these names and the validation set's, so the renderers' scripts
render both alike.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from studies import xr_scenes
from studies.xr_scenes import (
    ALUMINIUM,
    COPPER,
    GOLD,
    Scene,
    box,
    diffuse,
    glass,
    light,
    merge,
    metal,
    quad,
    rod,
    sphere,
)

__all__ = ["PREFIX", "assets_dir", "is_procedural", "lookup", "random_scene", "render_parser"]

PREFIX = "proc"
METALS = (GOLD, COPPER, ALUMINIUM)
TEXTURES = ("checker", "planks", "stripes")
SKIES = ("dusk", "overcast")


def is_procedural(name: str) -> bool:
    return name.startswith(PREFIX) and name[len(PREFIX):].isdigit()


def lookup(name: str) -> Scene:
    """Scene ``proc<N>`` (``random_scene(N)``) or the validation set's scene ``name``."""
    if is_procedural(name):
        return random_scene(int(name[len(PREFIX):]))
    return xr_scenes.scene(name)


def _material(rng, allow_special=True) -> dict:
    """A random surface: diffuse (plain or textured) most often, else glass or a metal."""
    u = rng.random()
    if not allow_special or u < 0.55:
        if rng.random() < 0.3:
            return diffuse(texture=TEXTURES[rng.integers(len(TEXTURES))])
        return diffuse(tuple(float(c) for c in rng.uniform(0.05, 0.85, 3)))
    if u < 0.75:
        return glass(float(rng.uniform(1.3, 1.8)))
    preset, rgb = METALS[rng.integers(len(METALS))]
    alpha = 0.0 if rng.random() < 0.35 else float(rng.uniform(0.05, 0.45))
    return metal(preset, rgb, alpha)


def _objects(rng, half, n) -> list:
    """``n`` random objects standing on the floor y = 0 within |x|, |z| < half."""
    out = []
    for i in range(n):
        x, z = rng.uniform(-0.7 * half, 0.7 * half, 2)
        s = float(rng.uniform(0.15, 0.55))
        kind = rng.choice(["sphere", "box", "rods"], p=[0.5, 0.35, 0.15])
        mat = _material(rng)
        if kind == "sphere":
            out.append(sphere(f"obj{i}", (x, s, z), s, mat))
        elif kind == "box":
            hgt = s * rng.uniform(0.6, 2.5)
            out.append(box(f"obj{i}", (x - s, 0, z - s), (x + s, hgt, z + s), mat))
        else:
            bars = [rod("", (x + 0.08 * k, 0, z), (x + 0.08 * k + rng.uniform(-0.2, 0.2),
                                                   rng.uniform(0.8, 1.6), z), 0.012, None)
                    for k in range(int(rng.integers(4, 12)))]
            out.append(merge(f"obj{i}", bars, _material(rng, allow_special=False)
                             if rng.random() < 0.5 else metal(*ALUMINIUM, 0.25)))
    return out


def _room(rng, half, height, window):
    floor_tex = rng.random() < 0.6
    floor = diffuse(texture=TEXTURES[rng.integers(len(TEXTURES))]) if floor_tex else _material(
        rng, False)
    wall = [_material(rng, False) for _ in range(5)]
    h, s = height, 2 * half
    meshes = [quad("floor", (-half, 0, -half), (0, 0, s), (s, 0, 0), floor,
                   float(rng.uniform(1, 4))),
              quad("ceiling", (-half, h, -half), (s, 0, 0), (0, 0, s), wall[0]),
              quad("back", (-half, 0, -half), (s, 0, 0), (0, h, 0), wall[1]),
              quad("front", (-half, 0, half), (0, h, 0), (s, 0, 0), wall[2]),
              quad("right", (half, 0, -half), (0, 0, s), (0, h, 0), wall[3])]
    if window:  # the left wall (x = -half) with one opening the sky shines through
        z0, z1 = sorted(rng.uniform(-0.8 * half, 0.8 * half, 2))
        z1 = max(z1, z0 + 0.3)
        y0, y1 = 0.3 * h, float(rng.uniform(0.6, 0.9)) * h
        parts = [quad("", (-half, 0, -half), (0, y0, 0), (0, 0, s), None),
                 quad("", (-half, y1, -half), (0, h - y1, 0), (0, 0, s), None),
                 quad("", (-half, y0, -half), (0, y1 - y0, 0), (0, 0, z0 + half), None),
                 quad("", (-half, y0, z1), (0, y1 - y0, 0), (0, 0, half - z1), None)]
        meshes.append(merge("left", parts, wall[4]))
    else:
        meshes.append(quad("left", (-half, 0, -half), (0, h, 0), (0, 0, s), wall[4]))
        size = float(rng.uniform(0.2, 0.8))
        power = rng.uniform(4, 30) * np.array([1.0, *rng.uniform(0.7, 1.0, 2)])
        c = rng.uniform(-0.5 * half, 0.5 * half, 2)
        meshes.append(quad("lamp", (c[0] - size / 2, h - 0.01, c[1] - size / 2), (size, 0, 0),
                           (0, 0, size), light(tuple(float(p) for p in power))))
    return meshes


def random_scene(seed: int) -> Scene:
    """Scene ``proc<seed>`` (module note)."""
    rng = np.random.default_rng([1917, int(seed)])
    kind = rng.choice(["room", "window", "open"], p=[0.4, 0.25, 0.35])
    half, height = float(rng.uniform(1.0, 2.0)), float(rng.uniform(2.0, 3.0))
    objects = _objects(rng, half, int(rng.integers(2, 7)))
    env = None
    if kind == "open":
        ground = diffuse(texture=TEXTURES[rng.integers(len(TEXTURES))]) if rng.random() < 0.6 \
            else _material(rng, False)
        meshes = [quad("ground", (-6, 0, -6), (0, 0, 12), (12, 0, 0), ground,
                       float(rng.uniform(3, 8)))] + objects
        if rng.random() < 0.4:
            meshes.append(quad("backdrop", (-6, 0, -half - 0.5), (12, 0, 0), (0, 3, 0),
                               _material(rng, False)))
        env = (SKIES[rng.integers(len(SKIES))], float(rng.uniform(0.5, 3.0)))
    else:
        meshes = _room(rng, half, height, kind == "window") + objects
        if kind == "window":
            env = (SKIES[rng.integers(len(SKIES))], float(rng.uniform(2.0, 6.0)))
    azim = rng.uniform(-0.8, 0.8)
    dist = rng.uniform(0.7, 0.95) * half if kind != "open" else rng.uniform(2.0, 4.0)
    origin = (float(dist * np.sin(azim)), float(rng.uniform(0.4, 0.85) * (height if kind != "open"
                                                                          else 2.5)),
              float(dist * np.cos(azim)))
    target = (float(rng.uniform(-0.3, 0.3) * half), float(rng.uniform(0.2, 0.8)),
              float(rng.uniform(-0.5, 0.1) * half))
    return Scene(f"{PREFIX}{seed}", f"random {kind} number {seed} ({len(objects)} objects)",
                 tuple(meshes), origin=origin, target=target, fov=float(rng.uniform(40, 70)),
                 env=env)


def render_parser(description: str) -> argparse.ArgumentParser:
    """The command line the renderers' scripts share: scene (a name ``lookup`` knows), output
    EXR, --spp, --size, --seed and --assets (``assets_dir`` of the result gives the folder)."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("scene", help=f"{', '.join(xr_scenes.SCENES)}, or proc<N>: a training scene "
                                 "of studies.xr_procedural")
    p.add_argument("out", type=Path)
    p.add_argument("--spp", type=int, default=4)
    p.add_argument("--size", type=int, default=192)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--assets", type=Path, default=None, help="asset folder (default: beside OUT)")
    return p


def assets_dir(args) -> Path:
    """The asset folder of parsed ``render_parser`` arguments."""
    return args.assets or args.out.parent / "assets"
