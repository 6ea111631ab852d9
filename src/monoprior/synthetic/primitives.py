"""Analytic primitives for ray casting: rectangles, oriented boxes, vertical cylinders, spheres.

Each primitive intersects a bundle of rays that share one origin ``o`` (3,) with directions
``d = (dx, dy, dz)`` (three float32 arrays of one shape, world frame) and returns the ray parameter ``t`` (..., ) of the nearest hit beyond ``T_MIN``
(``inf`` for a miss). Directions need not be unit length: the renderer uses ``R K^-1 [u, v, 1]``,
so ``t`` *is* the camera-frame depth. ``surface(p)`` gives the outward (geometric) normal and
texture coordinates in metres at hit points; ``triangles()`` a watertight-enough mesh for export.

All maths is numpy, vectorised over rays; formulas use the numerically stable root of each
quadratic so that float32 depth stays well under a millimetre from the exact surface.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

T_MIN = 1e-4  # metres: hits closer than this are ignored


def _as(v) -> np.ndarray:
    return np.asarray(v, dtype=np.float64)


def _dot(a, d):
    """``a . d`` for a constant 3-vector and ray components ``d = (dx, dy, dz)``, skipping zero terms
    (walls, floors and yawed boxes have axis-aligned frames, so this halves the work)."""
    out = None
    for c, comp in zip(a, d):
        if c == 0:
            continue
        term = comp if c == 1 else (-comp if c == -1 else np.float32(c) * comp)
        out = term if out is None else out + term
    return np.zeros_like(d[0]) if out is None else out


@dataclass
class Primitive:
    material: int = 0
    uv_offset: tuple[float, float] = (0.0, 0.0)

    kind = "primitive"

    def corners(self) -> np.ndarray:  # (8, 3) world points whose convex hull contains the primitive
        raise NotImplementedError

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def surface(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def triangles(self) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def contains(self, p: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether points (N, 3) are inside the solid grown by ``margin`` (False for flat shapes)."""
        return np.zeros(len(p), dtype=bool)

    def signed_distance(self, p: np.ndarray) -> np.ndarray:
        """Exact distance of points (N, 3) to the surface (unsigned for flat shapes)."""
        raise NotImplementedError


@dataclass
class Rect(Primitive):
    """A planar rectangle ``centre + x e1 + y e2``, ``|x| <= half[0]``, ``|y| <= half[1]``; two-sided.

    Its normal is ``e1 x e2`` (rooms build walls with normals pointing into the room).
    """

    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    e1: np.ndarray = field(default_factory=lambda: np.array([1.0, 0, 0]))
    e2: np.ndarray = field(default_factory=lambda: np.array([0, 1.0, 0]))
    half: tuple[float, float] = (0.5, 0.5)

    kind = "rect"

    def __post_init__(self):
        self.centre, self.e1, self.e2 = _as(self.centre), _as(self.e1), _as(self.e2)
        self.normal = np.cross(self.e1, self.e2)
        self._M = np.stack([self.normal, self.e1, self.e2], 1).astype(np.float32)  # columns

    def corners(self):
        a, b = self.half
        s = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)
        return self.centre + (s[:, :1] * a) * self.e1 + (s[:, 1:] * b) * self.e2

    def intersect(self, o, d):
        n, e1, e2 = self._M[:, 0], self._M[:, 1], self._M[:, 2]
        qn = _dot(n, d)
        oc = _as(o) - self.centre
        on, o1, o2 = float(oc @ self.normal), float(oc @ self.e1), float(oc @ self.e2)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.float32(-on) / qn
        x = np.float32(o1) + t * _dot(e1, d)
        y = np.float32(o2) + t * _dot(e2, d)
        hit = (t > T_MIN) & (np.abs(x) <= self.half[0]) & (np.abs(y) <= self.half[1])
        return np.where(hit, t, np.float32(np.inf))

    def surface(self, p):
        rel = p - self.centre
        uv = np.stack([rel @ self.e1 + self.half[0], rel @ self.e2 + self.half[1]], -1)
        return np.broadcast_to(self.normal, p.shape).copy(), uv

    def triangles(self):
        return self.corners(), np.array([[0, 1, 2], [0, 2, 3]])

    def signed_distance(self, p):
        rel = _as(p) - self.centre
        x = np.abs(rel @ self.e1) - self.half[0]
        y = np.abs(rel @ self.e2) - self.half[1]
        z = rel @ self.normal
        return np.sqrt(np.maximum(x, 0) ** 2 + np.maximum(y, 0) ** 2 + z**2)


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Box(Primitive):
    """An oriented box: ``centre + R @ x`` with ``|x_i| <= half[i]``; R's columns are the box axes."""

    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    half: np.ndarray = field(default_factory=lambda: np.full(3, 0.5))
    R: np.ndarray = field(default_factory=lambda: np.eye(3))

    kind = "box"

    def __post_init__(self):
        self.centre, self.half, self.R = _as(self.centre), _as(self.half), _as(self.R)
        self._R32 = self.R.astype(np.float32)

    def corners(self):
        s = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
        return self.centre + (s * self.half) @ self.R.T

    def intersect(self, o, d):
        R = self._R32
        ol = ((_as(o) - self.centre) @ self.R).astype(np.float32)
        h = self.half.astype(np.float32)
        tmin = tmax = None
        with np.errstate(divide="ignore", invalid="ignore"):
            for i in range(3):
                inv = np.float32(1.0) / _dot(R[:, i], d)
                t1 = (-h[i] - ol[i]) * inv
                t2 = (h[i] - ol[i]) * inv
                lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
                tmin = lo if tmin is None else np.maximum(tmin, lo)
                tmax = hi if tmax is None else np.minimum(tmax, hi)
        hit = (tmax >= tmin) & (tmin > T_MIN)
        return np.where(hit, tmin, np.float32(np.inf))

    def surface(self, p):
        pl = (p - self.centre) @ self.R
        r = np.abs(pl) / self.half
        ax = np.argmax(r, -1)
        sign = np.sign(np.take_along_axis(pl, ax[..., None], -1))
        n = self.R.T[ax] * sign
        shifted = pl + self.half
        # texture coordinates: the two coordinates other than the face axis
        a1 = np.where(ax == 0, 1, 0)
        a2 = np.where(ax == 2, 1, 2)
        uv = np.stack([np.take_along_axis(shifted, a1[..., None], -1)[..., 0],
                       np.take_along_axis(shifted, a2[..., None], -1)[..., 0]], -1)
        return n, uv

    def triangles(self):
        v = self.corners()  # index = 4i + 2j + k with i,j,k in {0,1} for (-,+)
        f = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],  # x-, x+
             [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],  # y-, y+
             [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]  # z-, z+
        return v, np.array(f)

    def contains(self, p, margin=0.0):
        pl = (_as(p) - self.centre) @ self.R
        return np.all(np.abs(pl) <= self.half + margin, -1)

    def signed_distance(self, p):
        pl = (_as(p) - self.centre) @ self.R
        q = np.abs(pl) - self.half
        outside = np.linalg.norm(np.maximum(q, 0), axis=-1)
        inside = np.minimum(q.max(-1), 0)
        return np.abs(outside + inside)


@dataclass
class Cylinder(Primitive):
    """A solid cylinder with a vertical (world z) axis through ``(cx, cy)``, from ``z0`` to ``z1``."""

    cx: float = 0.0
    cy: float = 0.0
    z0: float = 0.0
    z1: float = 1.0
    radius: float = 0.2
    segments: int = 48  # for the exported mesh only

    kind = "cylinder"

    def corners(self):
        r = self.radius
        return np.array([[self.cx + i * r, self.cy + j * r, z] for i in (-1, 1) for j in (-1, 1) for z in (self.z0, self.z1)])

    def intersect(self, o, d):
        o = _as(o)
        ox, oy, oz = o[0] - self.cx, o[1] - self.cy, o[2]
        dx, dy, dz = (np.asarray(c, dtype=np.float64) for c in d)  # float64: grazing rays lose digits
        a = dx * dx + dy * dy
        hb = ox * dx + oy * dy  # half b
        c = ox * ox + oy * oy - self.radius**2
        disc = hb * hb - a * c
        inf = np.inf
        with np.errstate(divide="ignore", invalid="ignore"):
            sq = np.sqrt(np.maximum(disc, 0))
            # near root (-hb - sq) / a, written stably: c / (-hb + sq) when hb < 0
            t_side = np.where(hb < 0, c / (-hb + sq), (-hb - sq) / a)
            z = oz + t_side * dz
            side_ok = (disc >= 0) & (a > 0) & (t_side > T_MIN) & (z >= self.z0) & (z <= self.z1)
            t = np.where(side_ok, t_side, inf)
            for zc in (self.z0, self.z1):
                tc = (zc - oz) / dz
                xc = ox + tc * dx
                yc = oy + tc * dy
                ok = (tc > T_MIN) & (xc * xc + yc * yc <= self.radius**2)
                t = np.where(ok & (tc < t), tc, t)
        return t.astype(np.float32)

    def surface(self, p):
        x, y, z = p[..., 0] - self.cx, p[..., 1] - self.cy, p[..., 2]
        rr = np.sqrt(x * x + y * y)
        dz = np.minimum(np.abs(z - self.z0), np.abs(z - self.z1))
        dside = np.abs(rr - self.radius)
        cap = dz < dside
        capn = np.where(np.abs(z - self.z1) < np.abs(z - self.z0), 1.0, -1.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            n = np.stack([np.where(cap, 0.0, x / rr), np.where(cap, 0.0, y / rr), np.where(cap, capn, 0.0)], -1)
        ang = np.arctan2(y, x)
        uv = np.where(cap[..., None], np.stack([x, y], -1), np.stack([(ang + np.pi) * self.radius, z - self.z0], -1))
        return n, uv

    def triangles(self):
        k = self.segments
        a = np.arange(k) * 2 * np.pi / k
        ring = np.stack([self.cx + self.radius * np.cos(a), self.cy + self.radius * np.sin(a)], 1)
        bot = np.c_[ring, np.full(k, self.z0)]
        top = np.c_[ring, np.full(k, self.z1)]
        v = np.vstack([bot, top, [[self.cx, self.cy, self.z0], [self.cx, self.cy, self.z1]]])
        i = np.arange(k)
        j = (i + 1) % k
        side = np.vstack([np.c_[i, j, k + j], np.c_[i, k + j, k + i]])
        caps = np.vstack([np.c_[np.full(k, 2 * k), j, i], np.c_[np.full(k, 2 * k + 1), k + i, k + j]])
        return v, np.vstack([side, caps])

    def contains(self, p, margin=0.0):
        p = _as(p)
        r = np.hypot(p[:, 0] - self.cx, p[:, 1] - self.cy)
        return (r <= self.radius + margin) & (p[:, 2] >= self.z0 - margin) & (p[:, 2] <= self.z1 + margin)

    def signed_distance(self, p):
        p = _as(p)
        dr = np.hypot(p[..., 0] - self.cx, p[..., 1] - self.cy) - self.radius
        dz = np.maximum(self.z0 - p[..., 2], p[..., 2] - self.z1)
        outside = np.hypot(np.maximum(dr, 0), np.maximum(dz, 0))
        return np.abs(outside + np.minimum(np.maximum(dr, dz), 0))


@dataclass
class Sphere(Primitive):
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radius: float = 0.2
    subdivisions: int = 3  # for the exported mesh only

    kind = "sphere"

    def __post_init__(self):
        self.centre = _as(self.centre)

    def corners(self):
        s = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
        return self.centre + s * self.radius

    def intersect(self, o, d):
        oc = _as(o) - self.centre
        dx, dy, dz = (np.asarray(c, dtype=np.float64) for c in d)  # float64: grazing rays lose digits
        a = dx * dx + dy * dy + dz * dz
        hb = oc[0] * dx + oc[1] * dy + oc[2] * dz
        c = float(oc @ oc - self.radius**2)
        disc = hb * hb - a * c
        with np.errstate(divide="ignore", invalid="ignore"):
            sq = np.sqrt(np.maximum(disc, 0))
            t = np.where(hb < 0, c / (-hb + sq), (-hb - sq) / a)
        hit = (disc >= 0) & (t > T_MIN)
        return np.where(hit, t, np.inf).astype(np.float32)

    def surface(self, p):
        rel = p - self.centre
        n = rel / np.linalg.norm(rel, axis=-1, keepdims=True)
        uv = np.stack([(np.arctan2(n[..., 1], n[..., 0]) + np.pi) * self.radius,
                       (np.arcsin(np.clip(n[..., 2], -1, 1)) + np.pi / 2) * self.radius], -1)
        return n, uv

    def triangles(self):
        import trimesh

        m = trimesh.creation.icosphere(subdivisions=self.subdivisions, radius=self.radius)
        return np.asarray(m.vertices) + self.centre, np.asarray(m.faces)

    def contains(self, p, margin=0.0):
        return np.linalg.norm(_as(p) - self.centre, axis=-1) <= self.radius + margin

    def signed_distance(self, p):
        return np.abs(np.linalg.norm(_as(p) - self.centre, axis=-1) - self.radius)
