"""Hand-held-like camera paths inside a procedural room.

A path is a smooth position curve (``walk``: a spline through free waypoints; ``orbit``: a circle
around content; ``pan``: standing and slowly drifting) travelled at a person's scanning speed, and a
view direction that dwells on content (furniture, walls) and turns from one target to the next,
sometimes quickly. Small smooth jitter in position and rotation imitates a hand. Poses are
``world_T_cam`` in OpenCV axes (x right, y down, z forward), one per video frame at ``fps``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from monoprior.geometry.poses import so3_exp_np
from .scene import Scene


@dataclass
class TrajectoryConfig:
    fps: float = 30.0
    speed: tuple[float, float] = (0.3, 0.5)  # metres per second along the path
    height: tuple[float, float] = (1.2, 1.7)  # camera height above the floor
    wall_margin: float = 0.45  # minimum distance from walls
    obstacle_margin: float = 0.35  # minimum distance from any surface
    modes: tuple[str, ...] = ("walk", "orbit", "pan")
    mode_probs: tuple[float, ...] = (0.5, 0.3, 0.2)
    dwell: tuple[float, float] = (2.0, 5.0)  # seconds looking at one target
    turn: tuple[float, float] = (1.0, 2.5)  # seconds to turn to the next target
    fast_turn_prob: float = 0.2  # chance that a turn is fast (~0.3 s)
    max_turn_rate_deg: tuple[float, float] = (60.0, 150.0)  # cap of normal and fast turns, degrees per second
    jitter_pos: float = 0.004  # metres (amplitude of hand shake)
    jitter_rot_deg: float = 0.4
    roll_deg: float = 2.0
    pan_rate_deg: tuple[float, float] = (10.0, 25.0)  # yaw speed of a pan, degrees per second


def look_rotation(forward: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """world_R_cam for a camera looking along ``forward`` with world z up (OpenCV camera axes)."""
    f = forward / np.linalg.norm(forward)
    x = np.cross(np.array([0.0, 0.0, -1.0]), f)
    nx = np.linalg.norm(x)
    x = np.array([1.0, 0.0, 0.0]) if nx < 1e-9 else x / nx
    y = np.cross(f, x)
    if roll:
        c, s = np.cos(roll), np.sin(roll)
        x, y = c * x + s * y, -s * x + c * y
    return np.stack([x, y, f], 1)


def _rotvec_to_matrix(w: np.ndarray) -> np.ndarray:
    return so3_exp_np(w)


def _smooth_noise(rng, n: int, fps: float, dims: int, amp: float, freqs=(0.3, 3.0), k: int = 4) -> np.ndarray:
    """Sum of ``k`` random sinusoids per dimension, RMS about ``amp``; (n, dims)."""
    t = np.arange(n) / fps
    out = np.zeros((n, dims))
    for d in range(dims):
        for _ in range(k):
            f = rng.uniform(*freqs)
            out[:, d] += np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return out * amp * np.sqrt(2.0 / k)


def _catmull_rom(points: np.ndarray, samples_per_seg: int = 40) -> np.ndarray:
    p = np.vstack([2 * points[0] - points[1], points, 2 * points[-1] - points[-2]])
    out = []
    s = np.linspace(0, 1, samples_per_seg, endpoint=False)[:, None]
    for i in range(1, len(p) - 2):
        p0, p1, p2, p3 = p[i - 1], p[i], p[i + 1], p[i + 2]
        out.append(0.5 * ((2 * p1) + (-p0 + p2) * s + (2 * p0 - 5 * p1 + 4 * p2 - p3) * s**2 + (-p0 + 3 * p1 - 3 * p2 + p3) * s**3))
    out.append(points[-1:])
    return np.vstack(out)


def _resample_by_arclength(curve: np.ndarray, step: np.ndarray) -> np.ndarray:
    """Points along ``curve`` at cumulative distances ``cumsum(step)`` (clamped at the end)."""
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    want = np.minimum(np.r_[0.0, np.cumsum(step[:-1])], s[-1])
    return np.stack([np.interp(want, s, curve[:, j]) for j in range(curve.shape[1])], 1)


class _Free:
    def __init__(self, scene: Scene, cfg: TrajectoryConfig):
        self.scene, self.cfg = scene, cfg

    def ok(self, pts: np.ndarray) -> np.ndarray:
        pts = np.atleast_2d(pts)
        inside = self.scene.inside_room(pts[:, :2], self.cfg.wall_margin)
        out = inside.copy()
        if inside.any():
            out[inside] = self.scene.distance_to_surfaces(pts[inside]) >= self.cfg.obstacle_margin
        return out

    def sample(self, rng, n_tries: int = 200) -> np.ndarray | None:
        for _ in range(n_tries):
            x0, y0, x1, y1 = self.scene.footprint[int(rng.integers(len(self.scene.footprint)))]
            p = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(*self.cfg.height)])
            if self.ok(p)[0]:
                return p
        return None


def _content_points(scene: Scene, rng, n: int) -> np.ndarray:
    """Points worth looking at: furniture centres (mostly) and points on walls at eye level."""
    solids = [p for p in scene.primitives if p.kind != "rect"]
    walls = scene.walls
    pts = []
    for _ in range(n):
        if solids and rng.uniform() < 0.75:
            c = solids[int(rng.integers(len(solids)))].corners()
            w = rng.dirichlet(np.ones(len(c)))
            pts.append(w @ c)
        else:
            w = walls[int(rng.integers(len(walls)))]
            pts.append(w.centre + w.e1 * rng.uniform(-w.half[0], w.half[0]) * 0.9 + w.e2 * rng.uniform(-w.half[1], w.half[1]) * 0.8)
    return np.array(pts)


def first_hit(scene: Scene, origin: np.ndarray, direction: np.ndarray) -> float:
    """Ray parameter of the first surface hit along ``origin + t direction`` (inf for none)."""
    d = tuple(np.array([[c]], dtype=np.float32) for c in direction)
    return min(float(p.intersect(origin, d)[0, 0]) for p in scene.primitives)


def _positions(scene, rng, cfg, n, free: _Free):
    """(n, 3) positions and the mode used, plus an orbit centre (or None)."""
    fps = cfg.fps
    v = rng.uniform(*cfg.speed)
    # slowly varying speed (people slow down and speed up)
    speed = v * (1.0 + 0.25 * _smooth_noise(rng, n, fps, 1, 1.0, freqs=(0.05, 0.3), k=2)[:, 0])
    step = np.maximum(speed, 0.05) / fps
    modes = list(cfg.modes)
    probs = np.asarray(cfg.mode_probs[: len(modes)], float)
    mode = str(rng.choice(modes, p=probs / probs.sum()))
    if mode == "orbit":
        centres = _content_points(scene, rng, 12)
        for c in centres:
            for r in (rng.uniform(1.0, 2.0), rng.uniform(0.8, 1.3)):
                h = rng.uniform(*cfg.height)
                ang0 = rng.uniform(0, 2 * np.pi)
                direction = rng.choice([-1.0, 1.0])
                ang = ang0 + direction * np.r_[0.0, np.cumsum(step[:-1])] / r
                pos = np.stack([c[0] + r * np.cos(ang), c[1] + r * np.sin(ang), np.full(n, h)], 1)
                pos[:, 2] += 0.05 * np.sin(ang * 0.7)
                if free.ok(pos[:: max(1, n // 200)]).all():
                    return pos, mode, c
        mode = "walk"
    if mode == "pan":
        p = free.sample(rng)
        if p is not None:
            drift = _smooth_noise(rng, n, fps, 3, 1.0, freqs=(0.02, 0.1), k=2) * np.array([0.25, 0.25, 0.05])
            pos = p + drift
            if free.ok(pos[:: max(1, n // 200)]).all():
                return pos, mode, None
        mode = "walk"
    # walk: spline through free waypoints, appended until long enough
    need = float(step.sum()) + 0.5
    for _attempt in range(20):
        start = free.sample(rng)
        if start is None:
            break
        pts = [start]
        length = 0.0
        fails = 0
        while length < need and fails < 60:
            q = free.sample(rng)
            if q is None:
                break
            dist = np.linalg.norm(q - pts[-1])
            if dist < 0.8 or dist > 4.0:
                fails += 1
                continue
            seg = np.linspace(pts[-1], q, 30)
            if not free.ok(seg).all():
                fails += 1
                continue
            pts.append(q)
            length += dist
        if len(pts) < 2:
            continue
        curve = _catmull_rom(np.array(pts)) if len(pts) > 2 else np.linspace(pts[0], pts[1], 100)
        pos = _resample_by_arclength(curve, step)
        if free.ok(pos[:: max(1, n // 200)]).all():
            return pos, "walk", None
    raise RuntimeError("could not find a free camera path in this room")


def make_trajectory(scene: Scene, n_frames: int, rng: np.random.Generator, cfg: TrajectoryConfig | None = None):
    """``(world_T_cam (n, 4, 4) float64, mode)`` for ``n_frames`` video frames in ``scene``."""
    cfg = cfg or TrajectoryConfig()
    n = int(n_frames)
    fps = cfg.fps
    free = _Free(scene, cfg)
    pos, mode, centre = _positions(scene, rng, cfg, n, free)

    # view targets: dwell on one, then turn to the next
    t = np.arange(n) / fps
    forward = np.zeros((n, 3))
    if mode == "pan":
        look = _content_points(scene, rng, 1)[0] - pos[0]
        yaw0 = float(np.arctan2(look[1], look[0]))
        rate = np.deg2rad(rng.uniform(*cfg.pan_rate_deg))
        amp = np.deg2rad(rng.uniform(30, 90))
        period = 4 * amp / rate
        phase = np.clip(t / period, 0, None)
        yaw = yaw0 + amp * (2 / np.pi) * np.arcsin(np.sin(2 * np.pi * phase))  # triangle wave sweep
        pitch = np.deg2rad(rng.uniform(-35, -10)) + np.deg2rad(8) * np.sin(2 * np.pi * t / rng.uniform(5, 10))
        forward = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], 1)
    else:
        targets = _content_points(scene, rng, 64)
        if centre is not None:
            targets = np.vstack([centre[None], targets])
        k = 0
        cur = None
        frame = 0
        while frame < n:
            dwell = int(rng.uniform(*cfg.dwell) * fps)
            fast = rng.uniform() < cfg.fast_turn_prob
            turn = int((rng.uniform(0.25, 0.4) if fast else rng.uniform(*cfg.turn)) * fps)
            span = slice(frame, min(n, frame + dwell + turn))
            # next target: far enough from the camera over the span, not straight up/down
            best = None
            for _ in range(30):
                if centre is not None and rng.uniform() < 0.7:
                    cand = centre + rng.normal(0, 0.15, 3)
                else:
                    cand = targets[int(rng.integers(len(targets)))]
                vec = cand - pos[span]
                dist = np.linalg.norm(vec, axis=1)
                pitch_ok = np.all(vec[:, 2] / dist > -0.8) and np.all(vec[:, 2] / dist < 0.4)
                if dist.min() > 0.9 and pitch_ok:
                    # visible from where the turn starts (not hidden behind something much nearer)
                    vis = first_hit(scene, pos[frame], vec[0] / dist[0]) >= 0.85 * dist[0]
                    if vis or best is None:
                        best = cand
                    if vis:
                        break
            if best is None:
                best = pos[min(n - 1, frame + dwell)] + (pos[min(n - 1, frame + dwell)] - pos[frame] + np.array([1e-3, 0, 0])) * 5
                best[2] = pos[frame, 2] - 0.3
            new_dir = best - pos[span]
            new_dir /= np.linalg.norm(new_dir, axis=1, keepdims=True)
            if cur is None:
                forward[span] = new_dir
            else:
                old_dir = cur - pos[span]
                old_dir /= np.linalg.norm(old_dir, axis=1, keepdims=True)
                angle = np.degrees(np.arccos(np.clip(old_dir[0] @ new_dir[0], -1, 1)))
                # smoothstep peaks at 1.5x its mean rate
                turn = max(turn, int(np.ceil(1.5 * angle / cfg.max_turn_rate_deg[int(fast)] * fps)))
                w = np.clip((np.arange(span.stop - span.start)) / max(turn, 1), 0, 1)
                w = w * w * (3 - 2 * w)  # smoothstep
                mix = old_dir * (1 - w[:, None]) + new_dir * w[:, None]
                bad = np.linalg.norm(mix, axis=1) < 1e-3
                mix[bad] = new_dir[bad]
                forward[span] = mix / np.linalg.norm(mix, axis=1, keepdims=True)
            cur = best
            frame = span.stop
            k += 1
    # hand shake and roll
    roll = _smooth_noise(rng, n, fps, 1, np.deg2rad(cfg.roll_deg), freqs=(0.05, 0.4), k=2)[:, 0]
    jit_r = _smooth_noise(rng, n, fps, 3, np.deg2rad(cfg.jitter_rot_deg), freqs=(0.5, 4.0))
    jit_p = _smooth_noise(rng, n, fps, 3, cfg.jitter_pos, freqs=(0.5, 4.0))
    poses = np.zeros((n, 4, 4))
    for i in range(n):
        Rw = look_rotation(forward[i], roll[i]) @ _rotvec_to_matrix(jit_r[i])
        poses[i, :3, :3] = Rw
        poses[i, :3, 3] = pos[i] + jit_p[i]
        poses[i, 3, 3] = 1.0
    return poses, mode
