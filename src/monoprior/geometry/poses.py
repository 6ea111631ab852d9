"""Rigid poses: ``world_T_cam`` (camera-to-world) and ``cam_T_world`` (world-to-camera), 4x4."""

from __future__ import annotations

import math

import numpy as np
import torch


def invert_pose(T_b44: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse of rigid transforms (..., 4, 4)."""
    R = T_b44[..., :3, :3]
    t = T_b44[..., :3, 3:4]
    out = torch.zeros_like(T_b44)
    Rt = R.transpose(-1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3:4] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def relative_pose(src_cam_T_world_b44: torch.Tensor, ref_world_T_cam_b44: torch.Tensor) -> torch.Tensor:
    """``src_T_ref``: maps points in the reference camera frame into the source camera frame."""
    return src_cam_T_world_b44 @ ref_world_T_cam_b44


def pose_distance(src_T_ref_b44: torch.Tensor):
    """DeepVideoMVS pose distance of a relative pose.

    Returns ``(combined, r_measure, t_measure)`` each of shape (...,):
    ``t_measure = ||t||``, ``r_measure = sqrt(2 (1 - min(3, tr R) / 3))``,
    ``combined = sqrt(t_measure^2 + r_measure^2)``.
    """
    R = src_T_ref_b44[..., :3, :3]
    t = src_T_ref_b44[..., :3, 3]
    trace = R.diagonal(dim1=-2, dim2=-1).sum(-1)
    r_measure = torch.sqrt((2.0 * (1.0 - torch.clamp(trace, max=3.0) / 3.0)).clamp(min=0.0))
    t_measure = torch.sqrt((t * t).sum(-1))
    combined = torch.sqrt(t_measure**2 + r_measure**2)
    return combined, r_measure, t_measure


def pose_distance_np(T_a_44: np.ndarray, T_b_44: np.ndarray) -> tuple[float, float, float]:
    """DeepVideoMVS pose distance between two camera-to-world poses (numpy, float64)."""
    rel = np.linalg.inv(T_b_44) @ T_a_44
    trace = float(np.trace(rel[:3, :3]))
    r = math.sqrt(max(0.0, 2.0 * (1.0 - min(3.0, trace) / 3.0)))
    t = float(np.linalg.norm(rel[:3, 3]))
    return math.sqrt(r * r + t * t), r, t


def rigidity_error(T_44: np.ndarray, tol: float = 1e-3) -> str | None:
    """Why a 4x4 matrix is not a rigid transform, or None when it is.

    Checks finiteness, the bottom row, orthonormality of the rotation (``||R^T R - I||_max < tol``)
    and ``det R > 0``.
    """
    T = np.asarray(T_44, dtype=np.float64)
    if T.shape != (4, 4):
        return f"pose has shape {T.shape}, expected 4x4"
    if not np.all(np.isfinite(T)):
        return "pose contains inf or NaN"
    if np.abs(T[3] - np.array([0, 0, 0, 1.0])).max() > tol:
        return f"pose bottom row is {T[3].tolist()}, expected [0, 0, 0, 1]"
    R = T[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    det = np.linalg.det(R)
    if det <= 0:
        return f"pose rotation has det {det:.4g} <= 0 (a reflection or degenerate matrix)"
    if err > tol:
        return f"pose rotation is not orthonormal (max |R^T R - I| = {err:.3g})"
    return None


def quaternion_to_matrix_np(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """Rotation matrix of a (x, y, z, w) quaternion (scipy's ``Rotation.from_quat``, scalar last),
    normalised first; ValueError for a zero or non-finite one."""
    from scipy.spatial.transform import Rotation  # lazy: scipy.spatial costs about 1 s to import

    q = np.array([qx, qy, qz, qw], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError("quaternion has zero or non-finite norm")
    return Rotation.from_quat(q / n).as_matrix()


def pose_from_tq_np(t_xyz, q_xyzw) -> np.ndarray:
    """4x4 pose from a translation and an (x, y, z, w) quaternion."""
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix_np(*q_xyzw)
    T[:3, 3] = np.asarray(t_xyz, dtype=np.float64)
    return T


# OpenGL / nerfstudio camera axes (x right, y up, z backward) <-> OpenCV (x right, y down, z forward).
GL_TO_CV_44 = np.diag([1.0, -1.0, -1.0, 1.0])


def opengl_to_opencv_pose_np(world_T_cam_gl: np.ndarray) -> np.ndarray:
    """Convert a camera-to-world pose with OpenGL camera axes to OpenCV camera axes."""
    return np.asarray(world_T_cam_gl, dtype=np.float64) @ GL_TO_CV_44


def flip_pose_horizontal(world_T_cam_b44: torch.Tensor) -> torch.Tensor:
    """Pose of the mirrored camera for a horizontally flipped image.

    Flipping the image (u -> W - 1 - u, with cx -> W - 1 - cx) is the same as negating the camera's x
    axis: ``world_T_cam' = F world_T_cam F`` with ``F = diag(-1, 1, 1, 1)`` applied to both the camera
    frame and the world frame, which keeps every relative pose rigid (det +1).
    """
    F = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=world_T_cam_b44.dtype, device=world_T_cam_b44.device))
    return F @ world_T_cam_b44 @ F


def umeyama_sim3_np(src_n3: np.ndarray, dst_n3: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity ``(s, R, t)`` minimising ``sum |dst - (s R src + t)|^2`` (Umeyama 1991), for
    ``N >= 3`` point pairs not all on a line; ``R`` a proper rotation."""
    src = np.asarray(src_n3, dtype=np.float64)
    dst = np.asarray(dst_n3, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 3:
        raise ValueError(f"need two (N >= 3, 3) arrays of the same shape, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    var_s = (xs ** 2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var_s)
    t = mu_d - s * R @ mu_s
    return s, R, t


def absolute_trajectory_error_np(est_positions_n3: np.ndarray, gt_positions_n3: np.ndarray) -> dict:
    """ATE after a similarity alignment of the estimated camera centres to the true ones (TUM's
    protocol): RMSE, median and max in the true units, and the alignment's scale."""
    s, R, t = umeyama_sim3_np(est_positions_n3, gt_positions_n3)
    aligned = s * (np.asarray(est_positions_n3, dtype=np.float64) @ R.T) + t
    err = np.linalg.norm(aligned - np.asarray(gt_positions_n3, dtype=np.float64), axis=1)
    return {"rmse": float(np.sqrt((err ** 2).mean())), "median": float(np.median(err)), "max": float(err.max()),
            "scale": s, "frames": int(len(err))}


def skew_np(v_k3: np.ndarray) -> np.ndarray:
    """The cross-product matrices ``[v]x`` (``[v]x u = v x u``) of the last axis' 3-vectors: (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v_k3, dtype=np.float64)
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1), np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def so3_exp_np(w_3: np.ndarray) -> np.ndarray:
    """Rotation matrix of the axis-angle vector ``w_3`` (radians; Rodrigues)."""
    w = np.asarray(w_3, dtype=np.float64)
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    Kx = skew_np(k)
    return np.eye(3) + np.sin(th) * Kx + (1.0 - np.cos(th)) * Kx @ Kx


def so3_log_np(R_33: np.ndarray) -> np.ndarray:
    """Axis-angle vector (radians) of a rotation matrix, for angles below pi."""
    R = np.asarray(R_33, dtype=np.float64)
    th = float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return 0.5 * v if th < 1e-9 else th / (2.0 * np.sin(th)) * v


def relative_pose_errors_np(world_T_cam_n44: np.ndarray, truth_n44: np.ndarray, gap: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """How far the motion between poses ``gap`` apart is from the truth's: ``(rotation_deg_k, centre_k)``
    for each pair ``(k, k + gap)``, the angle of ``(R_k^T R_k+gap)_true^T (R_k^T R_k+gap)`` and the distance
    between the two relative centres ``R_k^T (C_k+gap - C_k)`` (the poses' units). Independent of the world
    frame each trajectory is given in (the relative pose error of trajectory evaluation)."""
    A, T = np.asarray(world_T_cam_n44, np.float64), np.asarray(truth_n44, np.float64)
    rot, cen = [], []
    for k in range(len(A) - gap):
        rt, ra = T[k, :3, :3].T @ T[k + gap, :3, :3], A[k, :3, :3].T @ A[k + gap, :3, :3]
        rot.append(np.degrees(np.linalg.norm(so3_log_np(rt.T @ ra))))
        ct = T[k, :3, :3].T @ (T[k + gap, :3, 3] - T[k, :3, 3])
        ca = A[k, :3, :3].T @ (A[k + gap, :3, 3] - A[k, :3, 3])
        cen.append(np.linalg.norm(ct - ca))
    return np.array(rot), np.array(cen)


def smooth_trajectory_np(world_T_cams_n44: np.ndarray, half_window: int, causal: bool = False) -> np.ndarray:
    """Each pose replaced by a local quadratic fit over the ``2 * half_window + 1`` poses around it
    (Savitzky-Golay, value at the centre), or with ``causal`` over the ``2 * half_window + 1`` poses up to
    it (value at the last: no later pose is read, as a live tracker's output): camera centres
    component-wise, rotations in the tangent space of the pose's own (``log(R_i^T R_j)``). Motion of
    constant acceleration (and rotation at constant angular velocity) is kept exactly; independent
    per-pose noise shrinks (less at the end of a window than at its centre). Poses are taken as equally
    spaced in time; ends use the poses they have (fewer than 4: unchanged)."""
    T = np.asarray(world_T_cams_n44, dtype=np.float64)
    out = T.copy()
    k = int(half_window)
    if k <= 0:
        return out
    for i in range(len(T)):
        lo, hi = (max(0, i - 2 * k), i + 1) if causal else (max(0, i - k), min(len(T), i + k + 1))
        if hi - lo < 4:
            continue
        x = np.arange(lo, hi, dtype=np.float64) - i
        A = np.stack([np.ones_like(x), x, x * x], 1)
        fit = np.linalg.lstsq(A, np.concatenate([T[lo:hi, :3, 3], np.stack([so3_log_np(T[i, :3, :3].T @ T[j, :3, :3])
                                                                            for j in range(lo, hi)])], 1), rcond=None)[0][0]
        out[i, :3, 3] = fit[:3]
        out[i, :3, :3] = T[i, :3, :3] @ so3_exp_np(fit[3:])
    return out
