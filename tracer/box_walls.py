"""Closest hits with a room's walls intersected in numpy and only what stands inside it in Embree.

A box of walls W: six axis-aligned planes, each either a wall (an axis-aligned rectangle of the
scene that covers W's whole face there) or open (no geometry beyond it). A ray that starts
inside W leaves it at t_exit = min over the axes of the slab exit distance (Kay and Kajiya,
"Ray tracing complex scenes", SIGGRAPH 1986): through a wall, which it hits there, or through an
open face, beyond which it hits nothing. Its closest hit is thus the nearest hit of the other
triangles up to t_exit (Embree, with t_exit as the ray's length), else that wall or nothing.
What lies beyond a wall (the foot of ``cornell``'s large box, 1 cm under the floor) is never
reached from inside.

Rays start inside W when the camera does: every later vertex is a surface point reached from
inside, lifted by EPS along its normal into the room. A camera beyond an open face only (outside
``cornell``'s open front) sees W from outside, where its rays hit nothing before they enter W:
those that miss W hit nothing. A camera beyond a wall gets the whole scene's query.

Without the walls Embree answers each closest-hit ray sooner, since the walls' large triangles
overlap every ray's path through its BVH.
"""

from __future__ import annotations

import time
from typing import NamedTuple, Optional

import numpy as np

_MARGIN = np.float32(1 + 1e-5)  # Embree's ray length: t_exit, and a rounding error more
_TOL = 1e-6  # of the scene's size: what is within it of a plane is on it
_BIG = np.float32(1e30)
_TAG = np.uint32(7)  # the low mantissa bits of an exit distance that carry its face


class BoxWalls(NamedTuple):
    """lo, hi: (3, 1) float32 corners of W; wall1: (6,) intp, per face f = 2 * axis + side
    (side 1: the face at hi), 1 + the scene triangle reported for a hit on its wall (the
    first of the rectangle's two), 0 for an open face; inner: (k,) the scene triangles left to
    Embree; lookup: (k + 1,) -1 and then inner, so that lookup[k + 1] is the scene triangle of
    Embree's answer k (-1: none); face_base: (3, 1) uint32 2 * axis."""

    lo: np.ndarray
    hi: np.ndarray
    wall1: np.ndarray
    inner: np.ndarray
    lookup: np.ndarray
    face_base: np.ndarray


def _rectangles(tris: np.ndarray, same: np.ndarray, tol: float) -> list:
    """The axis-aligned rectangles that pairs of triangles (T, 3, 3) with equal ``same`` form:
    [(axis, coordinate, lo (3,), hi (3,), (i, j), facing: the sign of its normal along
    axis)]. A pair forms one when both lie on one plane of constant ``axis`` and their six
    vertices are the four corners of the pair's bounding rectangle, which they fill (their
    areas sum to its area)."""
    out = []
    for key in np.unique(same):
        idx = np.flatnonzero(same == key)
        for axis in range(3):
            flat = idx[np.ptp(tris[idx, :, axis], axis=1) <= tol]
            for c in np.unique(np.round(tris[flat, 0, axis] / tol)):
                pair = flat[np.abs(tris[flat, 0, axis] - c * tol) <= tol]
                if len(pair) != 2:
                    continue
                pts = tris[pair].reshape(-1, 3)
                lo, hi = pts.min(axis=0), pts.max(axis=0)
                a, b = [k for k in range(3) if k != axis]
                at_corner = ((np.minimum(np.abs(pts[:, a] - lo[a]), np.abs(pts[:, a] - hi[a])) <= tol)
                             & (np.minimum(np.abs(pts[:, b] - lo[b]), np.abs(pts[:, b] - hi[b])) <= tol))
                e1, e2 = tris[pair, 1] - tris[pair, 0], tris[pair, 2] - tris[pair, 0]
                area = 0.5 * np.abs(e1[:, a] * e2[:, b] - e1[:, b] * e2[:, a]).sum()
                size = (hi[a] - lo[a]) * (hi[b] - lo[b])
                if at_corner.all() and size > 0 and abs(area - size) <= tol * max(hi - lo):
                    facing = np.sign(np.cross(e1[0], e2[0])[axis])  # +1: its normal is +axis
                    out.append((axis, float(lo[axis]), lo, hi, tuple(pair), facing))
    return out


def box_walls(tris: np.ndarray, same: np.ndarray) -> Optional[BoxWalls]:
    """The box of walls of triangles (T, 3, 3), ``same`` (T,): equal for the triangles of one
    object (a wall is two triangles of one object). Per face direction the outermost
    axis-aligned rectangle facing into the box becomes its wall if it covers the box's face
    (the box shrinks to it: the floor of ``cornell``, not the box's foot below); a face without
    one is the scene's bounding box there, beyond which nothing lies. None if no face has a
    wall."""
    t64 = tris.astype(np.float64)
    box_lo, box_hi = t64.reshape(-1, 3).min(axis=0), t64.reshape(-1, 3).max(axis=0)
    tol = _TOL * float(np.max(box_hi - box_lo))
    rects = _rectangles(t64, same, tol)
    chosen = {}  # face -> rectangle
    for f in range(6):
        axis, side = divmod(f, 2)
        mine = [r for r in rects if r[0] == axis and r[5] == (-1 if side else 1)]  # inward
        if mine:
            chosen[f] = (max if side else min)(mine, key=lambda r: r[1])
    while True:  # drop walls that do not cover their face (the box grows where one is dropped)
        lo, hi = box_lo.copy(), box_hi.copy()
        for f, r in chosen.items():
            (hi if f % 2 else lo)[f // 2] = r[1]
        short = [f for f, r in chosen.items()
                 if np.any(np.delete(r[2] - lo, f // 2) > tol)
                 or np.any(np.delete(hi - r[3], f // 2) > tol)]
        if not short:
            break
        for f in short:
            del chosen[f]
    if not chosen:
        return None
    wall1 = np.zeros(6, np.intp)
    taken = np.zeros(len(tris), bool)
    for f, r in chosen.items():
        wall1[f] = r[4][0] + 1
        taken[list(r[4])] = True
    inner = np.flatnonzero(~taken)
    return BoxWalls(lo.astype(np.float32)[:, None], hi.astype(np.float32)[:, None], wall1,
                    inner, np.concatenate([[-1], inner]).astype(np.intp),
                    np.uint32([[0], [2], [4]]))


def camera_side(walls: BoxWalls, origin: np.ndarray) -> str:
    """Where a camera at ``origin`` (3,) is: "inside" W, "open" (beyond open faces only) or
    "wall" (beyond a wall)."""
    o = np.asarray(origin, np.float32)
    beyond = np.stack([o < walls.lo[:, 0], o > walls.hi[:, 0]], axis=1).ravel()  # by face
    if not beyond.any():
        return "inside"
    return "wall" if (beyond & (walls.wall1 > 0)).any() else "open"


def closest_hits(walls: BoxWalls, inner, full, o: np.ndarray, d: np.ndarray,
                 tmax: Optional[np.ndarray], check: bool = True) -> tuple[np.ndarray, float, bool]:
    """(prim, seconds, left): the scene triangle (n,) of the closest hit of rays o + t d,
    0 < t <= tmax, -1 for none, as ``full.run`` (the whole scene's Embree query) returns it;
    the seconds spent in Embree; whether a hit may lie outside W. o (3, n), or (3, 1) for a
    camera's rays; d (3, n) float32; tmax (n,) or None: unbounded; negative: no ray.
    ``inner``: the Embree scene of ``walls.inner``.

    Rays from a camera beyond a wall go to ``full``, and so do, with ``check``, rays from
    points outside W: a path's later vertices, when its camera rays reached what lies beyond
    a wall (``left``), or points lifted out of W by a rounding error. Without ``check`` an
    origin is taken to be in W. Rays from a camera beyond open faces only that miss W cannot
    hit a wall (it is on W) and go to ``inner`` with their whole length."""
    camera = o.shape[1] == 1 and d.shape[1] != 1
    side = camera_side(walls, o[:, 0]) if camera else None
    if side == "wall":
        clock = time.perf_counter()
        prim = full.run(np.broadcast_to(o, d.shape).T, d.T, dists=tmax)
        return prim, time.perf_counter() - clock, True
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.float32(1) / d
        t0 = (walls.lo - o) * inv
        t1 = (walls.hi - o) * inv
    far = np.fmax(t0, t1)  # fmax skips the NaN of a ray that runs in a face's plane
    np.minimum(far, _BIG, out=far)  # finite, so that its low bits can be set
    # each axis' exit distance carries its face 2 * axis + (d > 0) in its 3 lowest bits (a
    # relative change below 1e-6: t_exit is only the ray's length for Embree, with a margin),
    # so that the minimum over the axes brings its face along
    bits = far.view(np.uint32)
    bits &= ~_TAG
    bits |= walls.face_base
    bits |= d > 0
    t_exit = far.min(axis=0)
    face = t_exit.view(np.uint32) & _TAG
    wall = walls.wall1.take(face.astype(np.intp))
    length = t_exit * _MARGIN
    left = False
    if side == "open":
        miss = np.fmax.reduce(np.fmin(t0, t1), axis=0) > t_exit
        wall *= ~miss
        length += miss * (_BIG - length)
    if tmax is not None:
        np.minimum(length, tmax, out=length)
        wall *= t_exit <= tmax
    clock = time.perf_counter()
    k = inner.run(np.broadcast_to(o, d.shape).T, d.T, dists=length)
    seconds = time.perf_counter() - clock
    prim = walls.lookup.take(k + 1, mode="clip")  # k >= -1
    prim += (k < 0) * wall
    if side == "open":
        left = bool(np.any(miss & (k >= 0)))
    elif check and not camera:
        out = np.flatnonzero((np.fmax.reduce(np.fmin(t0, t1), axis=0) > 0) | (t_exit <= 0))
        if len(out):  # origins outside W
            clock = time.perf_counter()
            prim[out] = full.run(o.T[out], d.T[out], dists=None if tmax is None else tmax[out])
            seconds += time.perf_counter() - clock
            left = True
    return prim, seconds, left
