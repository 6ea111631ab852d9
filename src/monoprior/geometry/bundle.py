"""Bundle adjustment of given camera poses against feature tracks, each pose held near its given value.

A tracker's or a reconstruction's poses carry per-frame error (a few tenths of a degree, a few
millimetres) that the plane sweep reads as misaligned views. With feature tracks across the frames
(pixels of one scene point in several images) the relative poses can be made to agree with the
images: :func:`triangulate_tracks_np` places each track's point from the given poses, and
:func:`bundle_adjust_np` moves poses and points to minimise the robust reprojection error plus a
prior that holds every pose near its given value:

    sum_obs rho(|pi(K_c, R_c^T (X_p - C_c)) - uv|^2)  +  1/2 sum_c |w_c / sigma_rot|^2 + |dC_c / sigma_centre|^2

with ``R_c = R0_c exp(w_c)`` (a correction in the camera's own axes), ``C_c = C0_c + dC_c`` (the
camera centre, world units), ``rho(s) = f^2 (sqrt(1 + s / f^2) - 1)`` the soft-L1 loss of one
observation's squared pixel error at ``f = loss_px`` (quadratic below ``f``, linear above). The prior fixes the
gauge (the world frame and its metric scale stay the given poses'), and a frame without
observations keeps its given pose. Optionally the focal lengths too: each group of cameras that shares
its intrinsics gets one factor ``exp(a_g)`` on ``fx``, ``fy`` (and the skew; the principal point
kept), with the prior ``1/2 |a_g / sigma_focal|^2``: poses that are right and metric tell a focal
length from the pixels' motion under the known rotations and baselines. OpenCV camera axes, pixel centres at integers
(:mod:`monoprior.geometry.camera`). Pure numpy / scipy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.sparse import bsr_matrix, csr_matrix
from scipy.spatial.transform import Rotation

from .poses import skew_np, so3_exp_np, so3_log_np


def _in_cameras(world_T_cam_n44, obs_cam, X_m3, obs_pt):
    """``(R_o33, Xc_o3)``: each observation's camera rotation and its point in that camera, ``R^T (X - C)``."""
    R = world_T_cam_n44[obs_cam, :3, :3]
    return R, np.einsum("oji,oj->oi", R, X_m3[obs_pt] - world_T_cam_n44[obs_cam, :3, 3])


def _pixels(Kc_o33, Xc_o3):
    """``(uv_o2, x_o, y_o, 1/z_o)``: the pinhole projection (skew included), ``z`` kept off zero."""
    z = Xc_o3[:, 2]
    iz = 1.0 / np.where(np.abs(z) < 1e-12, 1e-12, z)
    x, y = Xc_o3[:, 0] * iz, Xc_o3[:, 1] * iz
    return np.stack([Kc_o33[:, 0, 0] * x + Kc_o33[:, 0, 1] * y + Kc_o33[:, 0, 2], Kc_o33[:, 1, 1] * y + Kc_o33[:, 1, 2]], 1), x, y, iz


def project_np(world_T_cam_n44: np.ndarray, K_n33: np.ndarray, obs_cam: np.ndarray, X_m3: np.ndarray,
               obs_pt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(uv_o2, z_o)``: the pixel and camera depth of point ``obs_pt[o]`` in camera ``obs_cam[o]``."""
    _, Xc = _in_cameras(world_T_cam_n44, obs_cam, X_m3, obs_pt)
    return _pixels(K_n33[obs_cam], Xc)[0], Xc[:, 2]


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


def scaled_focal_np(K_n33: np.ndarray, factor_n: np.ndarray) -> np.ndarray:
    """``K`` with ``fx``, ``fy`` and the skew times ``factor`` (per camera), the principal point kept."""
    K = np.array(K_n33, float)
    f = np.asarray(factor_n, float)
    K[:, 0, :2] *= f[:, None]
    K[:, 1, 1] *= f
    return K


def projection_jacobians_np(world_T_cam_n44, K_n33, obs_cam, X_m3, obs_pt):
    """``(uv_o2, z_o, J_cam_o26, J_pt_o23)``: each observation's pixel, depth, and the pixel's derivatives
    by its camera's local correction ``(w, dC)`` (``R <- R exp(w)``, ``C <- C + dC``) and by its point."""
    R, Xc = _in_cameras(world_T_cam_n44, obs_cam, X_m3, obs_pt)
    Kc = K_n33[obs_cam]
    uv, x, y, iz = _pixels(Kc, Xc)
    fx, s, fy = Kc[:, 0, 0], Kc[:, 0, 1], Kc[:, 1, 1]
    zero = np.zeros_like(iz)
    d_uv_Xc = np.stack([np.stack([fx * iz, s * iz, -(fx * x + s * y) * iz], 1),
                        np.stack([zero, fy * iz, -fy * y * iz], 1)], 1)  # (o, 2, 3)
    J_pt = d_uv_Xc @ np.swapaxes(R, 1, 2)
    # R exp(w): Xc <- exp(-w) Xc = Xc + Xc x w, so dXc/dw = [Xc]x
    J_cam = np.concatenate([d_uv_Xc @ skew_np(Xc), -J_pt], 2)
    return uv, Xc[:, 2], J_cam, J_pt


def focal_jacobian_np(uv_o2, K_n33, obs_cam):
    """``J_o2``: each observation's pixel by ``a`` in its camera's ``fx, fy, skew <- exp(a) (fx, fy, skew)``
    at ``a = 0`` (the pixel's offset from the principal point)."""
    return uv_o2 - K_n33[obs_cam][:, :2, 2]


@dataclass(frozen=True)
class BundleResult:
    world_T_cam_n44: np.ndarray  # the adjusted poses
    X_m3: np.ndarray  # the adjusted points
    reproj_before_px: float  # median reprojection error, given poses and triangulated points
    reproj_after_px: float  # median after the adjustment
    rotation_deg_n: np.ndarray  # each camera's correction, degrees
    centre_shift_n: np.ndarray  # each camera's centre shift, world units
    iterations: int  # Levenberg-Marquardt steps tried (accepted or not)
    converged: bool  # the cost's relative decrease fell below ftol (not the iteration cap)
    focal_factor_g: np.ndarray = field(default_factory=lambda: np.ones(0))  # each focal group's factor (none: K fixed)
    focal_std_g: np.ndarray = field(default_factory=lambda: np.ones(0))  # its standard deviation (the data's noise taken as loss_px)


def _robust_cost(r_o2, loss_px):
    s = np.sum(r_o2 * r_o2, 1) / loss_px**2
    return loss_px**2 * np.sum(np.sqrt(1.0 + s) - 1.0), 1.0 / np.sqrt(1.0 + s)  # soft-L1 and its weight


class _Normal:
    """The robust Gauss-Newton system of one linearisation, by blocks: ``U`` (camera 6x6, the prior's
    diagonal included), ``V`` (point 3x3), ``W`` (one camera-point 6x3 block per observation), the
    gradients ``gc`` / ``gp``; with ``focal`` (:class:`_Focal`) also the focal factors' rows.
    :meth:`step` solves it damped, the points eliminated."""

    def __init__(self, layout: "_Layout", Jc, Jp, r, wgt, prior_grad, prior_h, focal: "_Focal | None" = None):
        Jcw, Jpw = Jc * wgt[:, None, None], Jp * wgt[:, None, None]
        self.lay = layout
        self.U = layout.by_cam(np.swapaxes(Jcw, 1, 2) @ Jc) + prior_h[None, :, None] * np.eye(6)[None]
        self.V = layout.by_pt(np.swapaxes(Jpw, 1, 2) @ Jp)
        self.W = np.swapaxes(Jcw, 1, 2) @ Jp
        self.Wt = layout.point_major(np.swapaxes(self.W, 1, 2))
        self.gc = layout.by_cam(np.einsum("oki,ok->oi", Jcw, r)) + prior_grad
        self.gp = layout.by_pt(np.einsum("oki,ok->oi", Jpw, r))
        self.focal = focal
        if focal is not None:  # one unknown per focal group: its Gauss-Newton rows against the cameras and points
            G, grp = focal.n_groups, focal.group_o
            Jfw = focal.J_o2 * wgt[:, None]
            self.Uff = np.bincount(grp, np.sum(Jfw * focal.J_o2, 1), G) + focal.prior_h
            self.Ucf = layout.by_cam(np.einsum("oki,ok->oi", Jcw, focal.J_o2))  # (n, 6): column of the camera's group
            self.Wf = np.zeros((G, layout.n_pt, 3))
            np.add.at(self.Wf, (grp, layout.obs_pt), np.einsum("ok,okj->oj", Jfw, Jp))
            self.gf = np.bincount(grp, np.sum(Jfw * r, 1), G) + focal.prior_grad

    def reduced(self, lam: float):
        """``(S, rhs, Vinv, Vg)``: the damped system of the cameras' (and focal factors') unknowns once the
        points are eliminated, its right-hand side, the points' inverse blocks and ``V^-1 gp``."""
        lay, W = self.lay, self.W
        n = len(self.U)
        Ud = self.U + lam * np.diagonal(self.U, axis1=1, axis2=2)[:, :, None] * np.eye(6)
        Vd = self.V + (lam * np.diagonal(self.V, axis1=1, axis2=2) + 1e-12)[:, :, None] * np.eye(3)
        Vinv = np.linalg.inv(Vd)
        # reduced camera system S = U - W V^-1 W^T: scipy's block-sparse product sums each point's pairs
        WV = W @ Vinv[lay.obs_pt]
        S = -(lay.camera_major(WV) @ self.Wt).toarray().reshape(n, 6, n, 6)
        S[np.arange(n), :, np.arange(n), :] += Ud
        Vg = np.einsum("pij,pj->pi", Vinv, self.gp)
        rhs = lay.by_cam(np.einsum("oij,oj->oi", W, Vg[lay.obs_pt])) - self.gc
        S, rhs = S.reshape(6 * n, 6 * n), rhs.ravel()
        f = self.focal
        if f is not None:  # the focal unknowns appended after the cameras', eliminated of the points alike
            G = f.n_groups
            Scf = np.zeros((n, 6, G))
            Scf[np.arange(n), :, f.group_c] = self.Ucf
            Scf -= lay.by_cam(np.einsum("oij,goj->oig", WV, self.Wf[:, lay.obs_pt]))
            WfV = np.einsum("gpi,pij->gpj", self.Wf, Vinv)
            Sff = np.diag(self.Uff * (1.0 + lam)) - np.einsum("gpj,hpj->gh", WfV, self.Wf)
            S = np.block([[S, Scf.reshape(6 * n, G)], [Scf.reshape(6 * n, G).T, Sff]])
            rhs = np.r_[rhs, np.einsum("gpi,pi->g", self.Wf, Vg) - self.gf]
        return S, rhs, Vinv, Vg

    def step(self, lam: float):
        """``(camera steps n x 6, point steps p x 3, focal steps g or None)`` with Marquardt damping ``lam``,
        or None where the reduced system is not positive definite."""
        lay, W, f = self.lay, self.W, self.focal
        n = len(self.U)
        S, rhs, Vinv, Vg = self.reduced(lam)
        try:
            x = cho_solve(cho_factor(S), rhs)
        except np.linalg.LinAlgError:
            return None
        step_c, step_f = x[:6 * n].reshape(n, 6), (x[6 * n:] if f is not None else None)
        wtd = lay.by_pt(np.einsum("oji,oj->oi", W, step_c[lay.obs_cam]))
        if f is not None:
            wtd += np.einsum("gpi,g->pi", self.Wf, step_f)
        return step_c, -Vg - np.einsum("pij,pj->pi", Vinv, wtd), step_f

    def focal_variance(self) -> np.ndarray:
        """Each focal unknown's variance (``a``, per squared pixel of the data's noise): the diagonal of the
        undamped system's inverse, the poses and points marginalised; NaN where it is singular."""
        G = self.focal.n_groups
        try:  # a point seen from one ray has no depth: the least damping keeps its block invertible (it tells no focal length)
            S = self.reduced(1e-9)[0]
            cols = cho_solve(cho_factor(S), np.eye(len(S))[:, -G:])
        except np.linalg.LinAlgError:
            return np.full(G, np.nan)
        return np.diagonal(cols[-G:])


@dataclass(frozen=True)
class _Focal:
    """The focal factors' part of one linearisation: each observation's group and pixel Jacobian, each
    camera's group, and the prior's gradient and curvature per group."""

    group_c: np.ndarray  # (n,) each camera's focal group
    group_o: np.ndarray  # (o,) each observation's
    J_o2: np.ndarray  # d pixel / d a
    prior_grad: np.ndarray  # (g,)
    prior_h: float
    n_groups: int


class _Layout:
    """Where each observation's blocks go: sums by camera and by point, and the block-sparse
    camera-point matrices (camera-major 6x3 blocks, point-major 3x6)."""

    def __init__(self, obs_cam, obs_pt, n_cam: int, n_pt: int):
        self.obs_cam, self.obs_pt, self.n_cam, self.n_pt = obs_cam, obs_pt, n_cam, n_pt
        o = np.arange(len(obs_cam))
        self._sum_cam = csr_matrix((np.ones(len(o)), (obs_cam, o)), shape=(n_cam, len(o)))
        self._sum_pt = csr_matrix((np.ones(len(o)), (obs_pt, o)), shape=(n_pt, len(o)))
        self._cam_order, self._pt_order = np.lexsort((obs_pt, obs_cam)), np.lexsort((obs_cam, obs_pt))
        self._cam_ptr = np.r_[0, np.cumsum(np.bincount(obs_cam, minlength=n_cam))]
        self._pt_ptr = np.r_[0, np.cumsum(np.bincount(obs_pt, minlength=n_pt))]

    def by_cam(self, v):
        return (self._sum_cam @ v.reshape(len(v), -1)).reshape((self.n_cam, *v.shape[1:]))

    def by_pt(self, v):
        return (self._sum_pt @ v.reshape(len(v), -1)).reshape((self.n_pt, *v.shape[1:]))

    def camera_major(self, blocks_o63):
        k = self._cam_order
        return bsr_matrix((blocks_o63[k], self.obs_pt[k], self._cam_ptr), shape=(6 * self.n_cam, 3 * self.n_pt))

    def point_major(self, blocks_o36):
        k = self._pt_order
        return bsr_matrix((blocks_o36[k], self.obs_cam[k], self._pt_ptr), shape=(3 * self.n_pt, 6 * self.n_cam))


def bundle_adjust_np(world_T_cam_n44: np.ndarray, K_n33: np.ndarray, obs_cam: np.ndarray, obs_pt: np.ndarray,
                     obs_uv: np.ndarray, X_m3: np.ndarray, sigma_rot_rad: float, sigma_centre: float,
                     loss_px: float = 1.0, max_iterations: int = 50, ftol: float = 1e-6,
                     focal_group_n: np.ndarray | None = None, sigma_focal: float = 0.1) -> BundleResult:
    """Poses and points that minimise the module docstring's cost (every camera's K fixed, unless
    ``focal_group_n`` is given).

    ``sigma_rot_rad`` and ``sigma_centre`` (world units) are how far the given poses are taken to be
    off; a camera that no observation sees stays where it is. ``focal_group_n`` (one integer per
    camera, 0..G-1): the cameras of a group share one focal factor ``exp(a_g)``, ``sigma_focal`` how
    far (in ``a``, about a fraction) the given focal lengths are taken to be off; the result's
    ``focal_factor_g`` gives them. Levenberg-Marquardt on the robust
    (iteratively reweighted) Gauss-Newton system with analytic Jacobians, the points eliminated by
    their Schur complement so that each step solves a dense ``6 n_cam (+ G)`` system by Cholesky (scipy's
    ``least_squares`` has no such solver; its iterative one took over 90 % of the time here). The
    rotation prior is linearised with an identity Jacobian (its corrections are small); every step
    is accepted on the exact cost."""
    T0 = np.asarray(world_T_cam_n44, float)
    n_cam, n_pt = len(T0), len(X_m3)
    obs_cam, obs_pt = np.asarray(obs_cam, int), np.asarray(obs_pt, int)
    obs_uv = np.asarray(obs_uv, float)
    R0, C0 = T0[:, :3, :3], T0[:, :3, 3]
    layout = _Layout(obs_cam, obs_pt, n_cam, n_pt)
    prior_h = np.r_[np.full(3, 1.0 / sigma_rot_rad**2), np.full(3, 1.0 / sigma_centre**2)]
    group = None if focal_group_n is None else np.asarray(focal_group_n, int)
    n_groups = 0 if group is None else int(group.max()) + 1
    if group is not None and (group.shape != (n_cam,) or group.min() < 0 or not sigma_focal > 0):
        raise ValueError(f"focal_group_n needs one group 0..G-1 per camera and sigma_focal > 0, got shape {group.shape}")

    def posed(R, C):
        T = T0.copy()
        T[:, :3, :3], T[:, :3, 3] = R, C
        return T

    def intrinsics(a):
        return K_n33 if group is None else scaled_focal_np(K_n33, np.exp(a)[group])

    def corrections(R, C):
        return Rotation.from_matrix(np.swapaxes(R0, 1, 2) @ R).as_rotvec(), C - C0

    def cost(R, C, X, a):
        uv, _ = project_np(posed(R, C), intrinsics(a), obs_cam, X, obs_pt)
        w, dc = corrections(R, C)
        data, _ = _robust_cost(uv - obs_uv, loss_px)
        return data + 0.5 * (np.sum(w**2) / sigma_rot_rad**2 + np.sum(dc**2) / sigma_centre**2
                             + np.sum(a**2) / sigma_focal**2), uv

    def median_px(uv):
        return float(np.median(np.linalg.norm(uv - obs_uv, axis=1))) if len(obs_uv) else 0.0

    R, C, X, a = R0.copy(), C0.copy(), np.asarray(X_m3, float).copy(), np.zeros(n_groups)
    f, uv = cost(R, C, X, a)
    before = median_px(uv)
    lam, it, converged = 1e-3, 0, len(obs_uv) == 0
    def linearised(R, C, X, a) -> _Normal:
        K = intrinsics(a)
        uv, _, Jc, Jp = projection_jacobians_np(posed(R, C), K, obs_cam, X, obs_pt)
        wr, dc = corrections(R, C)
        _, wgt = _robust_cost(uv - obs_uv, loss_px)
        focal = None if group is None else _Focal(group, group[obs_cam], focal_jacobian_np(uv, K, obs_cam),
                                                   a / sigma_focal**2, 1.0 / sigma_focal**2, n_groups)
        return _Normal(layout, Jc, Jp, uv - obs_uv, wgt, np.c_[wr / sigma_rot_rad**2, dc / sigma_centre**2], prior_h, focal)

    while it < max_iterations and not converged:
        normal = linearised(R, C, X, a)
        while it < max_iterations:
            it += 1
            step = normal.step(lam)
            if step is None:
                lam *= 10.0
                continue
            R1 = R @ Rotation.from_rotvec(step[0][:, :3]).as_matrix()
            C1, X1 = C + step[0][:, 3:], X + step[1]
            a1 = a if step[2] is None else a + step[2]
            f1, uv1 = cost(R1, C1, X1, a1)
            if np.isfinite(f1) and f1 < f:
                converged = (f - f1) <= ftol * f
                R, C, X, a, f, uv = R1, C1, X1, a1, f1, uv1
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 4.0
            if lam > 1e8:  # no step lowers the cost: at a minimum
                converged = True
                break
    w, dc = corrections(R, C)
    std = np.ones(0)
    if group is not None:  # the factors' spread at the solution, the poses and points marginalised
        std = np.exp(a) * np.sqrt(np.clip(linearised(R, C, X, a).focal_variance(), 0.0, None))
    return BundleResult(posed(R, C), X, before, median_px(uv), np.degrees(np.linalg.norm(w, axis=1)),
                        np.linalg.norm(dc, axis=1), it, bool(converged), np.exp(a), std)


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


__all__ = ["BundleResult", "bundle_adjust_np", "focal_jacobian_np", "interpolate_corrections_np", "project_np", "scaled_focal_np",
           "triangulate_tracks_np"]
