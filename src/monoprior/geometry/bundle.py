"""Bundle adjustment of given camera poses against feature tracks, each pose held near its given value.

A tracker's or a reconstruction's poses carry per-frame error (a few tenths of a degree, a few
millimetres) that the plane sweep reads as misaligned views. With feature tracks across the frames
(pixels of one scene point in several images) the relative poses can be made to agree with the
images: :func:`triangulate_tracks_np` places each track's point from the given poses, and
:func:`bundle_adjust_np` moves poses and points to minimise the robust reprojection error plus a
prior that holds every pose near its given value:

    sum_obs rho(|pi(K_c, R_c^T (X_p - C_c)) - uv|^2)  +  sum_c |w_c / sigma_rot|^2 + |dC_c / sigma_centre|^2

with ``R_c = R0_c exp(w_c)`` (a correction in the camera's own axes), ``C_c = C0_c + dC_c`` (the
camera centre, world units), ``rho`` scipy's ``soft_l1`` at ``loss_px`` pixels. The prior fixes the
gauge (the world frame and its metric scale stay the given poses'), and a frame without
observations keeps its given pose. OpenCV camera axes, pixel centres at integers
(:mod:`monoprior.geometry.camera`). Pure numpy / scipy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix
from scipy.spatial.transform import Rotation

from .poses import so3_exp_np, so3_log_np


def project_np(world_T_cam_n44: np.ndarray, K_n33: np.ndarray, obs_cam: np.ndarray, X_m3: np.ndarray,
               obs_pt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(uv_o2, z_o)``: the pixel and camera depth of point ``obs_pt[o]`` in camera ``obs_cam[o]``."""
    R = world_T_cam_n44[obs_cam, :3, :3]
    C = world_T_cam_n44[obs_cam, :3, 3]
    Xc = np.einsum("oji,oj->oi", R, X_m3[obs_pt] - C)  # R^T (X - C)
    z = Xc[:, 2]
    Kc = K_n33[obs_cam]
    zs = np.where(np.abs(z) < 1e-12, 1e-12, z)
    u = Kc[:, 0, 0] * Xc[:, 0] / zs + Kc[:, 0, 1] * Xc[:, 1] / zs + Kc[:, 0, 2]
    v = Kc[:, 1, 1] * Xc[:, 1] / zs + Kc[:, 1, 2]
    return np.stack([u, v], 1), z


def triangulate_tracks_np(world_T_cam_n44: np.ndarray, K_n33: np.ndarray, obs_cam: np.ndarray, obs_track: np.ndarray,
                          obs_uv: np.ndarray, n_tracks: int, max_reproj_px: float = 4.0, min_depth: float = 1e-6,
                          min_angle_deg: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Each track's point by linear triangulation (DLT over normalised rays) from the given poses.

    ``obs_*`` are per observation: the camera index, the track index (0..n_tracks-1), the pixel.
    Returns ``(X_t3, ok_t)``: ``ok`` where the point lies in front of every camera that sees it, its
    median reprojection error is at most ``max_reproj_px`` and its rays span ``min_angle_deg`` or more
    (a point seen along one ray has no depth). Tracks need two or more observations."""
    obs_cam, obs_track = np.asarray(obs_cam, int), np.asarray(obs_track, int)
    cam_T_world = np.linalg.inv(world_T_cam_n44)
    Kinv = np.linalg.inv(K_n33)
    x = np.einsum("oij,oj->oi", Kinv[obs_cam], np.c_[obs_uv, np.ones(len(obs_uv))])  # normalised rays
    M = cam_T_world[obs_cam, :3, :]  # (o, 3, 4)
    rows = np.concatenate([x[:, 0:1] * M[:, 2] - M[:, 0], x[:, 1:2] * M[:, 2] - M[:, 1]], 0)  # (2o, 4)
    owner = np.concatenate([obs_track, obs_track])
    # A^T A per track (4x4), summed over its rows: the smallest eigenvector is the DLT solution
    AtA = np.zeros((n_tracks, 4, 4))
    rows = rows / np.linalg.norm(rows, axis=1, keepdims=True).clip(1e-12)
    np.add.at(AtA, owner, rows[:, :, None] * rows[:, None, :])
    _, vecs = np.linalg.eigh(AtA)
    Xh = vecs[:, :, 0]
    w = Xh[:, 3]
    ok = np.abs(w) > 1e-12
    X = np.where(ok[:, None], Xh[:, :3] / np.where(ok, w, 1.0)[:, None], 0.0)
    counts = np.bincount(obs_track, minlength=n_tracks)
    ok &= counts >= 2
    uv, z = project_np(world_T_cam_n44, K_n33, obs_cam, X, obs_track)
    err = np.linalg.norm(uv - obs_uv, axis=1)
    front = np.ones(n_tracks, bool)
    np.logical_and.at(front, obs_track, z > min_depth)
    ok &= front
    med = np.full(n_tracks, np.inf)
    order = np.lexsort((err, obs_track))
    starts = np.searchsorted(obs_track[order], np.arange(n_tracks))
    has = counts > 0
    med[has] = err[order][starts[has] + (counts[has] - 1) // 2]
    ok &= med <= max_reproj_px
    # the widest angle between a track's rays and its mean ray
    C = world_T_cam_n44[obs_cam, :3, 3]
    ray = X[obs_track] - C
    ray /= np.linalg.norm(ray, axis=1, keepdims=True).clip(1e-12)
    mean = np.zeros((n_tracks, 3))
    np.add.at(mean, obs_track, ray)
    mean /= np.linalg.norm(mean, axis=1, keepdims=True).clip(1e-12)
    cos = np.clip(np.sum(ray * mean[obs_track], 1), -1.0, 1.0)
    widest = np.zeros(n_tracks)
    np.maximum.at(widest, obs_track, np.degrees(np.arccos(cos)))
    ok &= 2.0 * widest >= min_angle_deg
    return X, ok


@dataclass(frozen=True)
class BundleResult:
    world_T_cam_n44: np.ndarray  # the adjusted poses
    X_m3: np.ndarray  # the adjusted points
    reproj_before_px: float  # median reprojection error, given poses and triangulated points
    reproj_after_px: float  # median after the adjustment
    rotation_deg_n: np.ndarray  # each camera's correction, degrees
    centre_shift_n: np.ndarray  # each camera's centre shift, world units
    nfev: int
    converged: bool


def bundle_adjust_np(world_T_cam_n44: np.ndarray, K_n33: np.ndarray, obs_cam: np.ndarray, obs_pt: np.ndarray,
                     obs_uv: np.ndarray, X_m3: np.ndarray, sigma_rot_rad: float, sigma_centre: float,
                     loss_px: float = 1.0, max_nfev: int = 25, ftol: float = 1e-4) -> BundleResult:
    """Poses and points that minimise the module docstring's cost (every camera's K fixed).

    ``sigma_rot_rad`` and ``sigma_centre`` (world units) are how far the given poses are taken to be
    off; a camera that no observation sees stays where it is."""
    T0 = np.asarray(world_T_cam_n44, float)
    n_cam, n_pt, n_obs = len(T0), len(X_m3), len(obs_uv)
    obs_cam, obs_pt = np.asarray(obs_cam, int), np.asarray(obs_pt, int)
    R0, C0 = T0[:, :3, :3], T0[:, :3, 3]

    def poses(x):
        T = T0.copy()
        T[:, :3, :3] = R0 @ Rotation.from_rotvec(x[:3 * n_cam].reshape(n_cam, 3)).as_matrix()
        T[:, :3, 3] = C0 + x[3 * n_cam:6 * n_cam].reshape(n_cam, 3)
        return T

    def residuals(x):
        uv, _ = project_np(poses(x), K_n33, obs_cam, x[6 * n_cam:].reshape(n_pt, 3), obs_pt)
        return np.concatenate([(uv - obs_uv).ravel(), x[:3 * n_cam] / sigma_rot_rad, x[3 * n_cam:6 * n_cam] / sigma_centre])

    # sparsity: an observation's two rows depend on its camera's 6 and its point's 3 parameters
    o = np.arange(n_obs)
    r = np.repeat(np.stack([2 * o, 2 * o + 1], 1), 9, axis=1).ravel()
    cols = np.concatenate([obs_cam[:, None] * 3 + np.arange(3), 3 * n_cam + obs_cam[:, None] * 3 + np.arange(3),
                           6 * n_cam + obs_pt[:, None] * 3 + np.arange(3)], 1)
    c = np.tile(cols, (1, 2)).ravel()
    prior_rows = 2 * n_obs + np.arange(6 * n_cam)
    sparsity = coo_matrix((np.ones(len(r) + 6 * n_cam), (np.r_[r, prior_rows], np.r_[c, np.arange(6 * n_cam)])),
                          shape=(2 * n_obs + 6 * n_cam, 6 * n_cam + 3 * n_pt)).tocsr()
    sparsity.data[:] = 1
    x0 = np.concatenate([np.zeros(6 * n_cam), np.asarray(X_m3, float).ravel()])
    before = float(np.median(np.linalg.norm(residuals(x0)[:2 * n_obs].reshape(-1, 2), axis=1))) if n_obs else 0.0
    # scale each parameter by its prior (rotations in sigma_rot, centres in sigma_centre) so the trust region is even
    scale = np.concatenate([np.full(3 * n_cam, sigma_rot_rad), np.full(3 * n_cam, sigma_centre),
                            np.full(3 * n_pt, max(sigma_centre, 1e-9))])
    res = least_squares(residuals, x0, jac_sparsity=sparsity, loss="soft_l1", f_scale=float(loss_px), x_scale=scale,
                        method="trf", tr_solver="lsmr", max_nfev=int(max_nfev), ftol=float(ftol))
    T = poses(res.x)
    w = res.x[:3 * n_cam].reshape(n_cam, 3)
    after = float(np.median(np.linalg.norm(res.fun[:2 * n_obs].reshape(-1, 2), axis=1))) if n_obs else 0.0
    return BundleResult(T, res.x[6 * n_cam:].reshape(n_pt, 3), before, after, np.degrees(np.linalg.norm(w, axis=1)),
                        np.linalg.norm(res.x[3 * n_cam:6 * n_cam].reshape(n_cam, 3), axis=1), int(res.nfev), bool(res.status > 0))


def interpolate_corrections_np(world_T_cam_given_n44: np.ndarray, adjusted: dict[int, np.ndarray]) -> np.ndarray:
    """Every pose of a sequence after adjusting some of them: ``adjusted`` maps a frame's index to its
    adjusted pose; a frame between two adjusted ones gets their corrections (rotation in the camera's
    own axes, centre shift) interpolated linearly by index, one before the first or after the last the
    nearest one's, so a thinned adjustment leaves no step in the trajectory."""
    T = np.array(world_T_cam_given_n44, float)
    if not adjusted:
        return T
    idx = np.array(sorted(adjusted))
    w = np.array([so3_log_np(T[i, :3, :3].T @ adjusted[i][:3, :3]) for i in idx])
    dc = np.array([adjusted[i][:3, 3] - T[i, :3, 3] for i in idx])
    out = T.copy()
    for j in range(len(T)):
        wj = np.array([np.interp(j, idx, w[:, k]) for k in range(3)])
        out[j, :3, :3] = T[j, :3, :3] @ so3_exp_np(wj)
        out[j, :3, 3] = T[j, :3, 3] + np.array([np.interp(j, idx, dc[:, k]) for k in range(3)])
    for i in idx:
        out[i] = adjusted[i]
    return out


__all__ = ["BundleResult", "bundle_adjust_np", "interpolate_corrections_np", "project_np", "triangulate_tracks_np"]
