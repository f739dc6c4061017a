"""Scene description: triangles with per-triangle material, emission and object id, plus the
Embree acceleration structure.

Shapes follow Mitsuba 3's canonical primitives so that scenes can be written with Mitsuba's
transforms: ``rectangle`` is [-1, 1]^2 in the z = 0 plane facing +z, ``cube`` is [-1, 1]^3 with
outward faces.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import numpy as np

from .camera import Camera
from .lights import Lights, build_lights


@dataclasses.dataclass(frozen=True)
class Material:
    """albedo: RGB diffuse reflectance (or F0 of the glossy model); roughness: GGX alpha, None
    for diffuse; checker: (second RGB albedo, square size in scene units) for a checkerboard
    in the world xz plane, or None."""

    albedo: tuple[float, float, float]
    roughness: Optional[float] = None
    checker: Optional[tuple[tuple[float, float, float], float]] = None


# ---- transforms (4x4, column vectors, as Mitsuba's ScalarTransform4f) -------------------------

def translate(x, y, z) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def scale(x, y=None, z=None) -> np.ndarray:
    return np.diag([x, x if y is None else y, x if z is None else z, 1.0])


def rotate(axis, degrees) -> np.ndarray:
    """Rotation about ``axis`` by ``degrees`` (right-handed, Rodrigues' formula)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    t = np.radians(degrees)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    m = np.eye(4)
    m[:3, :3] = np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k
    return m


def _apply(m: np.ndarray, tris: np.ndarray) -> np.ndarray:
    return tris @ m[:3, :3].T + m[:3, 3]


_QUAD = np.array([[[-1, -1, 0], [1, -1, 0], [1, 1, 0]], [[-1, -1, 0], [1, 1, 0], [-1, 1, 0]]], float)


def rectangle(to_world: np.ndarray = np.eye(4)) -> np.ndarray:
    """Two triangles (2, 3, 3) of Mitsuba's rectangle under ``to_world``."""
    return _apply(to_world, _QUAD)


_CUBE_FACES = np.array([  # quads (a, b, c, d), counter-clockwise seen from outside
    [[1, -1, -1], [1, 1, -1], [1, 1, 1], [1, -1, 1]],
    [[-1, -1, -1], [-1, -1, 1], [-1, 1, 1], [-1, 1, -1]],
    [[-1, 1, -1], [-1, 1, 1], [1, 1, 1], [1, 1, -1]],
    [[-1, -1, -1], [1, -1, -1], [1, -1, 1], [-1, -1, 1]],
    [[-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]],
    [[-1, -1, -1], [-1, 1, -1], [1, 1, -1], [1, -1, -1]]], float)


def cube(to_world: np.ndarray = np.eye(4)) -> np.ndarray:
    """Twelve triangles (12, 3, 3) of Mitsuba's cube under ``to_world``, faces outward."""
    q = _CUBE_FACES
    tris = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    return _apply(to_world, tris)


class SceneBuilder:
    """Collects objects; ``build`` freezes them into a Scene."""

    def __init__(self):
        self.objects: list[tuple[str, np.ndarray, Material, np.ndarray]] = []

    def add(self, name: str, tris: np.ndarray, material: Material,
            emission=(0.0, 0.0, 0.0)) -> int:
        """Add an object (triangles (k, 3, 3)); returns its object id (1-based, 0 = miss)."""
        self.objects.append((name, np.asarray(tris, float), material, np.asarray(emission, float)))
        return len(self.objects)

    def build(self, name: str, camera_path: Callable[[int], Camera], description: str) -> "Scene":
        tris = np.concatenate([o[1] for o in self.objects])
        per_tri = lambda f: np.concatenate([np.repeat(np.asarray(f(o))[None], len(o[1]), 0)  # noqa: E731
                                            for o in self.objects])
        oid = per_tri(lambda o: self.objects.index(o) + 1).astype(np.uint32)
        cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        area = 0.5 * np.linalg.norm(cross, axis=1)
        normals = cross / np.maximum(2 * area, 1e-30)[:, None]
        mats = [o[2] for o in self.objects]
        albedo = per_tri(lambda o: o[2].albedo)
        emission = per_tri(lambda o: o[3])
        lights = build_lights(tris, normals, area, emission)
        glossy = per_tri(lambda o: o[2].roughness is not None).astype(bool)
        alpha = per_tri(lambda o: o[2].roughness or 1.0)
        plane = np.einsum("ij,ij->i", normals, tris[:, 0])  # n . x of the triangle's plane
        table = np.concatenate([normals.T, albedo.T, alpha[None], glossy[None],
                                lights.pdf_area[None], plane[None]]).astype(np.float32)
        return Scene(
            name=name, description=description, camera_path=camera_path,
            tris=tris.astype(np.float32), normals=normals.astype(np.float32),
            object_id=oid, object_names=tuple(o[0] for o in self.objects),
            albedo=albedo.astype(np.float32),
            alpha=alpha.astype(np.float32), glossy=glossy,
            checker=per_tri(lambda o: o[2].checker is not None).astype(bool),
            albedo2=per_tri(lambda o: o[2].checker[0] if o[2].checker else o[2].albedo).astype(np.float32),
            checker_size=per_tri(lambda o: o[2].checker[1] if o[2].checker else 1.0).astype(np.float32),
            emission=emission.astype(np.float32),
            lights=lights, table=np.ascontiguousarray(table),
            has_glossy=any(m.roughness is not None for m in mats),
            has_texture=any(m.checker is not None for m in mats))


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """Per-triangle arrays (T = triangle count) and the lights; ``embree()`` is built lazily."""

    name: str
    description: str
    camera_path: Callable[[int], Camera]
    tris: np.ndarray          # (T, 3, 3) float32
    normals: np.ndarray       # (T, 3) unit geometric (= shading) normals
    object_id: np.ndarray     # (T,) uint32, 1-based
    object_names: tuple
    albedo: np.ndarray        # (T, 3)
    alpha: np.ndarray         # (T,) GGX alpha (1 for diffuse: the roughness AOV)
    glossy: np.ndarray        # (T,) bool
    checker: np.ndarray       # (T,) bool
    albedo2: np.ndarray       # (T, 3) second checker colour
    checker_size: np.ndarray  # (T,)
    emission: np.ndarray      # (T, 3) radiance of the front side
    lights: Lights
    table: np.ndarray         # (10, T): normal xyz, albedo rgb, alpha, glossy, light pdf_area,
    #                           plane offset n . v0
    has_glossy: bool
    has_texture: bool

    def camera(self, frame: int = 0, jitter: bool = False) -> Camera:
        """The camera of frame ``frame`` of the path; ``jitter``: with that frame's sub-pixel
        jitter (``camera.halton_jitter``) for temporal anti-aliasing."""
        cam = self.camera_path(frame)
        return cam.jittered(frame) if jitter else cam

    def second_color(self, tri: np.ndarray, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Indices into tri (n,) of hits at world (x, z) that get the checker's second colour."""
        if not self.has_texture:
            return np.zeros(0, np.int64)
        t = np.flatnonzero(self.checker[tri])
        s = self.checker_size[tri[t]]
        odd = (np.floor(x[t] / s) + np.floor(z[t] / s)) % 2 == 1
        return t[odd]

    def apply_texture(self, albedo: np.ndarray, tri: np.ndarray, p: np.ndarray) -> None:
        """Put the checker's second colour into ``albedo`` (3, n) in place, p (3, n) hits."""
        i = self.second_color(tri, p[0], p[2])
        if len(i):
            second = self.albedo2.take(tri[i], axis=0)
            for c in range(3):
                albedo[c, i] = second[:, c]

    def albedo_at(self, tri: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Albedo (n, 3) at hit points p (n, 3) on triangles tri (n,), checker applied."""
        alb = self.albedo[tri]
        i = self.second_color(tri, p[:, 0], p[:, 2])
        alb[i] = self.albedo2[tri[i]]
        return alb

    def embree(self):
        """The committed Embree scene (built once; safe to query from several threads)."""
        return self._cached_embree("_embree", self.tris)

    def occluders(self):
        """The Embree scene of shadow-ray queries: every triangle but those of the scene's
        enclosure (``enclosure``), which no shadow ray can cross. Without enclosure triangles
        it is ``embree()`` itself."""
        emb = self.__dict__.get("_occluders")
        if emb is None:
            inner = ~enclosure(self.tris, self.normals)
            emb = (self.embree() if inner.all()
                   else self._cached_embree("_unenclosed", self.tris[inner]))
            object.__setattr__(self, "_occluders", emb)
        return emb

    def walls(self):
        """(BoxWalls, the Embree scene of the other triangles) if the scene is a room (a box of
        walls with at most one open face, ``box_walls``), else None: in an open scene most
        rays leave through open faces, where the walls save Embree nothing."""
        if "_walls" not in self.__dict__:
            from .box_walls import box_walls

            walls = box_walls(self.tris, self.object_id)
            if walls is not None and np.count_nonzero(walls.wall1) >= 5:
                walls = (walls, self._cached_embree("_inner", self.tris[walls.inner]))
            else:
                walls = None
            object.__setattr__(self, "_walls", walls)
        return self._walls

    def _cached_embree(self, name: str, tris: np.ndarray):
        """The committed Embree scene of ``tris`` (k, 3, 3), built once, kept as ``name``."""
        emb = self.__dict__.get(name)
        if emb is None:
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh

            emb = rtcore_scene.EmbreeScene(robust=False)  # robust=True is slower
            if len(tris):
                TriangleMesh(emb, np.ascontiguousarray(tris))
            z = np.zeros((1, 3), np.float32)
            emb.run(z, z + np.float32([0, 0, 1]))  # commits the BVH before threads share it
            object.__setattr__(self, name, emb)
        return emb


def enclosure(tris: np.ndarray, normals: np.ndarray, rel_tol: float = 1e-6) -> np.ndarray:
    """(T,) bool: the triangles (T, 3, 3) whose plane (unit normals (T, 3)) has every vertex of
    the scene in its closed front half-space, up to ``rel_tol`` of the scene's extent: the walls
    of a room, the floor of an open scene. The segment between two points of that half-space
    stays in it (a half-space is convex), so it can meet such a triangle only by grazing its
    plane: a shadow ray from a surface point to a point on an emitter is never blocked by one.
    (The integrator lifts a shadow ray's origin by EPS along the surface normal, which can put
    it just behind such a plane, on a face flush with it, such as a picket's bottom face on the
    floor: there the whole scene reports the floor as the occluder within EPS of the origin,
    and this rule does not; a path reaches such a face only from behind the floor.)"""
    v = tris.reshape(-1, 3).astype(np.float64)
    tol = rel_tol * max(float(np.abs(v).max()), 1e-30)
    height = (v @ normals.astype(np.float64).T) - np.einsum("ij,ij->i", normals, tris[:, 0])
    return height.min(axis=0) >= -tol
