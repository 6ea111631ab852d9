"""An analytic box room (axis-aligned room seen from inside, plus solid axis-aligned boxes).

Exact depth by ray casting (slab test), exact surfaces for sampling and point-to-surface
distances, and a camera trajectory. Used by the fusion tests and ``benchmarks/bench_fusion.py`` to
get ground truth without any renderer. World frame: z up; cameras use OpenCV axes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """world_T_cam (4x4) of an OpenCV camera at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, dtype=np.float64)
    f = np.asarray(target, dtype=np.float64) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, np.asarray(up, dtype=np.float64))
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = r, d, f, eye
    return T


def intrinsics(width: int, height: int, hfov_deg: float = 70.0) -> np.ndarray:
    """Pinhole K (3x3) with integer pixel centres (cx = (W - 1) / 2)."""
    fx = 0.5 * width / np.tan(np.deg2rad(hfov_deg) / 2)
    return np.array([[fx, 0, (width - 1) / 2], [0, fx, (height - 1) / 2], [0, 0, 1]], dtype=np.float64)


@dataclass
class BoxRoom:
    room_lo: tuple = (0.0, 0.0, 0.0)
    room_hi: tuple = (3.2, 2.8, 2.4)
    boxes: list = field(
        default_factory=lambda: [
            ((0.3, 0.3, 0.0), (1.0, 0.9, 0.8)),
            ((2.2, 1.7, 0.0), (2.9, 2.5, 1.1)),
            ((1.9, 0.4, 0.9), (2.4, 0.8, 1.3)),  # floating
        ]
    )

    # ---------------------------------------------------------------- ray casting
    def render_depth(self, K_33, world_T_cam_44, width: int, height: int) -> np.ndarray:
        """Exact z-depth (H, W) float32 of every pixel centre; the room encloses every ray."""
        K = np.asarray(K_33, dtype=np.float64)
        T = np.asarray(world_T_cam_44, dtype=np.float64)
        v, u = np.mgrid[0:height, 0:width].astype(np.float64)
        dirs_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
        d = dirs_c @ T[:3, :3].T  # world direction with unit camera-z component: t == z-depth
        o = T[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            lo = (np.asarray(self.room_lo) - o) * inv
            hi = (np.asarray(self.room_hi) - o) * inv
            t = np.min(np.where(np.isnan(hi), np.inf, np.maximum(lo, hi)), 1)
            for b_lo, b_hi in self.boxes:
                l = (np.asarray(b_lo) - o) * inv
                h = (np.asarray(b_hi) - o) * inv
                tn = np.max(np.minimum(l, h), 1)
                tf = np.min(np.maximum(l, h), 1)
                hit = (tn <= tf) & (tn > 1e-6)
                t = np.where(hit & (tn < t), tn, t)
        return t.reshape(height, width).astype(np.float32)

    # ---------------------------------------------------------------- surfaces
    def rectangles(self):
        """Axis-aligned rectangles (axis, value, lo2, hi2) of every surface (box bottoms at z=0
        included; they are never observed)."""
        rects = []
        for lo, hi in [(self.room_lo, self.room_hi)] + list(self.boxes):
            lo, hi = np.asarray(lo, float), np.asarray(hi, float)
            for a in range(3):
                o = [i for i in range(3) if i != a]
                for val in (lo[a], hi[a]):
                    rects.append((a, val, lo[o], hi[o]))
        return rects

    def sample_surface(self, n: int, seed: int = 0) -> np.ndarray:
        """About ``n`` points spread uniformly (by area) over all rectangles."""
        rng = np.random.default_rng(seed)
        rects = self.rectangles()
        areas = np.array([np.prod(hi2 - lo2) for _, _, lo2, hi2 in rects])
        counts = rng.multinomial(n, areas / areas.sum())
        pts = []
        for (a, val, lo2, hi2), c in zip(rects, counts):
            p = np.empty((c, 3))
            o = [i for i in range(3) if i != a]
            p[:, a] = val
            p[:, o] = lo2 + rng.random((c, 2)) * (hi2 - lo2)
            pts.append(p)
        return np.concatenate(pts, 0)

    def distance(self, points_n3: np.ndarray) -> np.ndarray:
        """Exact distance of each point to the nearest surface rectangle."""
        p = np.asarray(points_n3, dtype=np.float64)
        best = np.full(len(p), np.inf)
        for a, val, lo2, hi2 in self.rectangles():
            o = [i for i in range(3) if i != a]
            q = p[:, o]
            ex = np.maximum(np.maximum(lo2 - q, q - hi2), 0.0)
            d2 = (p[:, a] - val) ** 2 + (ex**2).sum(1)
            best = np.minimum(best, d2)
        return np.sqrt(best)

    # ---------------------------------------------------------------- cameras
    def trajectory(self, n: int, radius: float = 0.35, height: float = 1.3, turns: float = 1.0):
        """``n`` world_T_cam poses circling the room centre and looking outwards, slightly down."""
        c = (np.asarray(self.room_lo) + np.asarray(self.room_hi)) / 2
        poses = []
        for i in range(n):
            a = 2 * np.pi * turns * i / n
            eye = np.array([c[0] + radius * np.cos(a), c[1] + radius * np.sin(a), height])
            look = a + 0.6
            target = eye + np.array([np.cos(look), np.sin(look), -0.35 + 0.15 * np.sin(3 * a)])
            poses.append(look_at(eye, target))
        return poses

    def observed_mask(self, points_n3, frames, tol: float = 0.02, max_depth: float | None = None) -> np.ndarray:
        """Points seen (unoccluded, in the image, nearer than ``max_depth``) in any of ``frames``,
        a list of (depth_hw, K_33, world_T_cam_44)."""
        p = np.asarray(points_n3, dtype=np.float64)
        seen = np.zeros(len(p), dtype=bool)
        for depth, K, T in frames:
            h, w = depth.shape
            cam_T_world = np.linalg.inv(T)
            pc = p @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
            z = pc[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = np.round(pc[:, 0] / z * K[0, 0] + K[0, 2])
                v = np.round(pc[:, 1] / z * K[1, 1] + K[1, 2])
            ok = (z > 0.05) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
            if max_depth is not None:
                ok &= z < max_depth
            idx = np.where(ok)[0]
            dz = depth[v[idx].astype(int), u[idx].astype(int)]
            seen[idx[np.abs(dz - z[idx]) < tol]] = True
        return seen


def box_room_sequence(n_frames: int = 40, width: int = 160, height: int = 120, room: BoxRoom | None = None):
    """(room, [(depth_hw float32, K_33, world_T_cam_44), ...]) for a circling camera."""
    room = room or BoxRoom()
    K = intrinsics(width, height)
    frames = [(room.render_depth(K, T, width, height), K, T) for T in room.trajectory(n_frames)]
    return room, frames
