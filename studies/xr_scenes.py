"""Scene descriptions of the cross-renderer validation set, shared by Mitsuba 3 and Cycles.

Every scene is plain data (``Scene``): triangle meshes in world space (y up, the Mitsuba
convention; ``studies.render_cycles`` turns them to Blender's z up), one material per mesh, an
optional environment map and a pinhole camera. Geometry is built here as numpy triangle soups
(positions, normals, uvs), so both renderers get the very same triangles and neither needs a
transform convention of the other. Textures and environment maps are written by
``write_assets`` as files both renderers load (a PNG read as sRGB, an EXR read as linear).

Materials: ``diffuse`` (rgb or texture, repeated by the mesh's uvs), ``glass`` (smooth dielectric, ior), ``metal``
(conductor: Mitsuba's measured ``preset``, ``rgb`` its colour at normal incidence for Cycles'
metallic Principled BSDF, ``alpha`` the GGX roughness, 0 = smooth) and ``light`` (diffuse area
emitter, ``radiance``). The scenes are written for this set only; none of them is one of the
tracer's built-in scenes or ``mitsuba.cornell_box()``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

__all__ = ["SCENES", "Mesh", "Scene", "asset_paths", "scene", "write_assets"]


@dataclasses.dataclass(frozen=True)
class Mesh:
    """A triangle soup: positions, normals (n, 3), uvs (n, 2), faces (m, 3) and a material."""

    name: str
    positions: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray
    faces: np.ndarray
    material: dict
    smooth: bool = False


@dataclasses.dataclass(frozen=True)
class Scene:
    """One scene: meshes, camera (origin, target, up, vertical fov in degrees), environment
    (None, or (asset name, scale)), and a one-line description."""

    name: str
    description: str
    meshes: tuple
    origin: tuple
    target: tuple
    fov: float
    env: tuple | None = None
    up: tuple = (0.0, 1.0, 0.0)


# -- geometry ---------------------------------------------------------------------------------

def quad(name, corner, u, v, material, uv_scale=1.0) -> Mesh:
    """The parallelogram corner + s u + t v, s, t in [0, 1]; its normal is u x v."""
    c, u, v = (np.asarray(a, np.float64) for a in (corner, u, v))
    p = np.stack([c, c + u, c + u + v, c + v])
    n = np.cross(u, v)
    n = np.tile(n / np.linalg.norm(n), (4, 1))
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float64) * uv_scale
    return Mesh(name, p, n, uv, np.array([[0, 1, 2], [0, 2, 3]]), material)


def merge(name, parts, material) -> Mesh:
    """One mesh of several (their own materials dropped)."""
    offs = np.cumsum([0] + [len(m.positions) for m in parts])[:-1]
    return Mesh(name, np.concatenate([m.positions for m in parts]),
                np.concatenate([m.normals for m in parts]), np.concatenate([m.uvs for m in parts]),
                np.concatenate([m.faces + o for m, o in zip(parts, offs)]), material)


def box(name, lo, hi, material, inward=False) -> Mesh:
    """An axis-aligned box with flat faces, normals outward (or inward for a room)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    d = hi - lo
    ex, ey, ez = np.diag(d)
    faces = [quad("", lo, ey, ex, None), quad("", lo + ez, ex, ey, None),    # -z, +z
             quad("", lo, ez, ey, None), quad("", lo + ex, ey, ez, None),    # -x, +x
             quad("", lo, ex, ez, None), quad("", lo + ey, ez, ex, None)]    # -y, +y
    m = merge(name, faces, material)
    if inward:
        m = dataclasses.replace(m, normals=-m.normals, faces=m.faces[:, ::-1].copy())
    return m


def sphere(name, center, radius, material, rings=24, segments=48) -> Mesh:
    """A UV sphere with smooth normals (outward) and uv = (longitude, latitude) in [0, 1]."""
    th = np.linspace(0, np.pi, rings + 1)
    ph = np.linspace(0, 2 * np.pi, segments + 1)
    t, p = np.meshgrid(th, ph, indexing="ij")
    n = np.stack([np.sin(t) * np.cos(p), np.cos(t), -np.sin(t) * np.sin(p)], -1).reshape(-1, 3)
    uv = np.stack([p / (2 * np.pi), 1 - t / np.pi], -1).reshape(-1, 2)
    i, j = np.meshgrid(np.arange(rings), np.arange(segments), indexing="ij")
    a = (i * (segments + 1) + j).ravel()
    b, c, d = a + segments + 1, a + segments + 2, a + 1
    # the quad (a, b, c, d) between rings i and i + 1 loses one triangle at each pole, where
    # a = d (top) or b = c (bottom) coincide
    tris = np.concatenate([np.stack([a, b, c], 1)[i.ravel() < rings - 1],
                           np.stack([a, c, d], 1)[i.ravel() > 0]])
    return Mesh(name, np.asarray(center) + radius * n, n, uv, tris, material, smooth=True)


def rod(name, a, b, width, material) -> Mesh:
    """A thin square-section beam from a to b (both 3-vectors), ``width`` across, open-ended."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    axis = b - a
    k = np.argmin(np.abs(axis))
    side = np.cross(axis, np.eye(3)[k])
    side *= width / np.linalg.norm(side)
    up = np.cross(side, axis)
    up *= width / np.linalg.norm(up)
    c = a - side / 2 - up / 2
    faces = [quad("", c, axis, side, None), quad("", c + up, side, axis, None),
             quad("", c, up, axis, None), quad("", c + side, axis, up, None)]
    return merge(name, faces, material)


# -- materials --------------------------------------------------------------------------------

def diffuse(rgb=None, texture=None) -> dict:
    return {"type": "diffuse", "rgb": rgb, "texture": texture}


def glass(ior=1.5) -> dict:
    return {"type": "glass", "ior": ior}


def metal(preset, rgb, alpha) -> dict:
    return {"type": "metal", "preset": preset, "rgb": rgb, "alpha": alpha}


def light(radiance) -> dict:
    return {"type": "light", "radiance": radiance}


WHITE, RED, GREEN = diffuse((0.75, 0.75, 0.72)), diffuse((0.7, 0.12, 0.1)), diffuse((0.15, 0.5, 0.2))
GOLD = ("Au", (1.0, 0.78, 0.34))
COPPER = ("Cu", (0.95, 0.64, 0.54))
ALUMINIUM = ("Al", (0.91, 0.92, 0.92))


# -- the scenes -------------------------------------------------------------------------------

def _room() -> Scene:
    """Closed room: coloured walls, ceiling light, a glass sphere, a rough gold block, a
    smooth aluminium sphere and a checker floor."""
    walls = [quad("floor", (-1, 0, -1), (0, 0, 2), (2, 0, 0), diffuse(texture="checker"), 2.0),
             quad("ceiling", (-1, 2, -1), (2, 0, 0), (0, 0, 2), WHITE),
             quad("back", (-1, 0, -1), (2, 0, 0), (0, 2, 0), WHITE),
             quad("front", (-1, 0, 1), (0, 2, 0), (2, 0, 0), WHITE),
             quad("left", (-1, 0, -1), (0, 2, 0), (0, 0, 2), RED),
             quad("right", (1, 0, -1), (0, 0, 2), (0, 2, 0), GREEN)]
    return Scene("room", "closed room: glass sphere, rough gold block, smooth aluminium sphere, "
                 "checker floor, ceiling light",
                 (*walls,
                  quad("lamp", (-0.25, 1.99, -0.25), (0.5, 0, 0), (0, 0, 0.5), light((17, 14, 10))),
                  sphere("glass", (-0.45, 0.35, 0.2), 0.35, glass(1.5)),
                  box("gold", (0.15, 0, -0.6), (0.7, 0.8, -0.1), metal(*GOLD, 0.15)),
                  sphere("chrome", (0.45, 0.25, 0.45), 0.25, metal(*ALUMINIUM, 0.0))),
                 origin=(0, 1.0, 0.97), target=(0, 0.8, -1), fov=62)


def _open() -> Scene:
    """Open scene under an environment map: textured ground, spheres of glass, rough copper,
    smooth gold and a diffuse block."""
    return Scene("open", "open scene under a sky map: checker ground, glass, rough copper and "
                 "smooth gold spheres, diffuse block",
                 (quad("ground", (-6, 0, -6), (0, 0, 12), (12, 0, 0),
                       diffuse(texture="checker"), 6.0),
                  sphere("glass", (-1.1, 0.5, 0.3), 0.5, glass(1.5)),
                  sphere("copper", (0.0, 0.5, -0.4), 0.5, metal(*COPPER, 0.3)),
                  sphere("gold", (1.1, 0.5, 0.3), 0.5, metal(*GOLD, 0.0)),
                  box("block", (-0.3, 0, 0.6), (0.3, 0.4, 1.2), RED)),
                 origin=(0, 1.6, 3.6), target=(0, 0.35, 0), fov=45, env=("sky", 1.0))


def _thin() -> Scene:
    """Thin geometry: a lattice of thin rods and a wire fence before a wall, lit by a small
    area light and a dim constant sky."""
    rods = [rod(f"bar{i}", (-1.2 + 0.12 * i, 0, 0.2), (-1.2 + 0.12 * i, 1.5, 0.2), 0.012, None)
            for i in range(21)]
    rods += [rod(f"rail{i}", (-1.3, 0.2 + 0.3 * i, 0.25), (1.3, 0.2 + 0.3 * i, 0.25), 0.01, None)
             for i in range(5)]
    diag = [rod(f"wire{i}", (-1.0 + 0.25 * i, 0, -0.3), (-0.4 + 0.25 * i, 1.6, -0.5), 0.006,
                None) for i in range(9)]
    return Scene("thin", "thin geometry: rods and wires (1-2 px wide) before a wall and floor, "
                 "rough aluminium rods, area light plus dim sky",
                 (quad("floor", (-4, 0, -4), (0, 0, 8), (8, 0, 0), WHITE),
                  quad("wall", (-4, 0, -1), (8, 0, 0), (0, 4, 0), diffuse((0.6, 0.5, 0.35))),
                  merge("fence", rods, metal(*ALUMINIUM, 0.25)),
                  merge("wires", diag, diffuse((0.1, 0.1, 0.1))),
                  sphere("ball", (0.6, 0.3, -0.2), 0.3, glass(1.5)),
                  quad("lamp", (1.5, 2.5, 0.5), (0, 0, 1.0), (-1.0, 0.3, 0), light((25, 25, 25)))),
                 origin=(0.2, 0.9, 2.6), target=(0, 0.7, 0), fov=40, env=("grey", 0.15))


def _interior() -> Scene:
    """Interior lit through a window by the sky map: most light arrives after a bounce."""
    wall_x = -1.5
    hole = ((-0.5, 0.6), (0.5, 1.6))  # window in z (from, to) and y (from, to) on the x = -1.5 wall
    (z0, z1), (y0, y1) = hole
    window_wall = [quad("", (wall_x, 0, -1.5), (0, y0, 0), (0, 0, 3), None),
                   quad("", (wall_x, y1, -1.5), (0, 2.4 - y1, 0), (0, 0, 3), None),
                   quad("", (wall_x, y0, -1.5), (0, y1 - y0, 0), (0, 0, z0 + 1.5), None),
                   quad("", (wall_x, y0, z1), (0, y1 - y0, 0), (0, 0, 1.5 - z1), None)]
    return Scene("interior", "interior lit by a sky map through one window: wooden-checker floor, "
                 "table with a rough copper vase and a glass ball, mirror on the back wall",
                 (quad("floor", (-1.5, 0, -1.5), (0, 0, 3), (3, 0, 0),
                       diffuse(texture="planks"), 1.5),
                  quad("ceiling", (-1.5, 2.4, -1.5), (3, 0, 0), (0, 0, 3), WHITE),
                  quad("back", (-1.5, 0, -1.5), (3, 0, 0), (0, 2.4, 0), WHITE),
                  quad("right", (1.5, 0, -1.5), (0, 0, 3), (0, 2.4, 0), diffuse((0.55, 0.6, 0.7))),
                  quad("front", (-1.5, 0, 1.5), (0, 2.4, 0), (3, 0, 0), WHITE),
                  merge("window_wall", window_wall, WHITE),
                  box("table", (-0.4, 0, -0.7), (0.6, 0.7, 0.1), diffuse((0.45, 0.3, 0.18))),
                  sphere("vase", (0.3, 0.9, -0.35), 0.2, metal(*COPPER, 0.2)),
                  sphere("ball", (-0.15, 0.85, -0.2), 0.15, glass(1.5)),
                  quad("mirror", (0.4, 0.9, -1.49), (0.9, 0, 0), (0, 0.9, 0),
                       metal(*ALUMINIUM, 0.0))),
                 origin=(0.9, 1.3, 1.4), target=(-0.3, 0.8, -0.5), fov=65, env=("sky", 3.0))


SCENES = {s.name: s for s in (_room(), _open(), _thin(), _interior())}


def scene(name: str) -> Scene:
    """The scene called ``name`` (a scene of the set, or ``proc<N>``: ``studies.xr_procedural``);
    an unknown name is a KeyError listing the known ones."""
    from studies import xr_procedural

    if xr_procedural.is_procedural(name):
        return xr_procedural.random_scene(int(name[len(xr_procedural.PREFIX):]))
    try:
        return SCENES[name]
    except KeyError:
        raise KeyError(f"unknown scene {name!r}; known: {', '.join(SCENES)} and proc<N>") from None


# -- assets (textures and environment maps, written once into the render cache) ---------------

def _checker(n=256, squares=8):
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    on = ((i * squares // n) + (j * squares // n)) % 2 == 0
    img = np.where(on[..., None], [0.8, 0.78, 0.7], [0.15, 0.2, 0.35])
    return img


def _planks(n=256, boards=6):
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    board = i * boards // n
    grain = 0.5 + 0.5 * np.sin(j / n * 40 + board * 7.0 + 3 * np.sin(i / n * 9))
    shade = 0.35 + 0.25 * grain + 0.1 * ((board * 37) % 5) / 5
    img = np.stack([shade, 0.7 * shade, 0.45 * shade], -1)
    img[(i % (n // boards)) < 2] = 0.05  # gaps between boards
    return img


def _sky(w=256, h=128, zenith=(0.35, 0.55, 1.0), ground=(0.25, 0.22, 0.2), sun=(0.6, 1.0),
         sun_radius=0.08, sun_value=300.0):
    """Lat-long sky: a gradient towards ``zenith``, a dim ``ground`` and a sun disc (elevation,
    azimuth in radians; none if ``sun_value`` is 0), linear radiance."""
    v, u = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    elev = (0.5 - v) * np.pi
    sky = np.where(elev[..., None] > 0,
                   np.array(zenith) * (0.4 + 0.6 * np.cos(elev[..., None])), np.array(ground))
    sun_dir = np.array([np.cos(sun[0]) * np.cos(sun[1]), np.sin(sun[0]),
                        np.cos(sun[0]) * np.sin(sun[1])])
    d = np.stack([np.cos(elev) * np.cos(2 * np.pi * u), np.sin(elev),
                  np.cos(elev) * np.sin(2 * np.pi * u)], -1)
    disc = (d @ sun_dir) > np.cos(sun_radius)
    return np.where(disc[..., None] & (sun_value > 0), sun_value, sky)


def _stripes(n=256, stripes=10):
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    on = ((i + j) * stripes // n) % 2 == 0
    return np.where(on[..., None], [0.7, 0.2, 0.15], [0.85, 0.85, 0.8])


TEXTURES = {"checker": _checker, "planks": _planks, "stripes": _stripes}
# "dusk" and "overcast" light the training scenes of ``studies.xr_procedural`` only
ENVIRONMENTS = {"sky": _sky, "grey": lambda: np.full((16, 32, 3), 1.0),
                "dusk": lambda: _sky(zenith=(0.25, 0.3, 0.6), ground=(0.15, 0.12, 0.1),
                                     sun=(0.12, 2.5), sun_radius=0.1, sun_value=120.0) *
                np.array([1.0, 0.8, 0.6]),
                "overcast": lambda: _sky(zenith=(0.8, 0.82, 0.85), ground=(0.3, 0.3, 0.3),
                                         sun_value=0.0)}


def asset_paths(folder) -> dict[str, Path]:
    """Asset name -> its file in ``folder`` (raises if ``write_assets`` has not made them)."""
    folder = Path(folder)
    paths = {n: folder / f"{n}.png" for n in TEXTURES}
    paths.update({n: folder / f"{n}.exr" for n in ENVIRONMENTS})
    missing = [str(p) for p in paths.values() if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"assets missing ({', '.join(missing)}); make them with "
                                f"studies.xr_scenes.write_assets")
    return paths


def write_assets(folder) -> dict[str, Path]:
    """Write the textures (8-bit sRGB PNG) and environment maps (linear EXR) into ``folder``;
    returns asset name -> path. (Run by the driver: the renderers' processes only read them.)"""
    from jaxdenoise.io import write_exr, write_png
    from jaxdenoise.tonemap import to_png8

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name, make in TEXTURES.items():
        write_png(folder / f"{name}.png", to_png8(make().astype(np.float32)))
    for name, make in ENVIRONMENTS.items():
        img = make().astype(np.float32)
        write_exr(folder / f"{name}.exr", {c: img[..., k] for k, c in enumerate("RGB")})
    return asset_paths(folder)
