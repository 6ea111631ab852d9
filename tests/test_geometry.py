import math

import numpy as np
import pytest
import torch

from monoprior import geometry as g


def _K(fx=100.0, fy=110.0, cx=31.5, cy=23.5):
    K = torch.eye(4)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = fx, fy, cx, cy
    return K[None]


def test_backproject_project_round_trip():
    torch.manual_seed(0)
    K = _K()
    depth = torch.rand(1, 1, 48, 64) * 4 + 0.5
    pts = g.backproject(depth, g.invert_intrinsics(K))
    pix, z = g.project(pts.reshape(1, 3, -1), K)
    grid = g.pixel_grid(48, 64)
    assert torch.allclose(pix, grid[:2][None], atol=1e-3)
    assert torch.allclose(z.reshape(1, 1, 48, 64), depth, atol=1e-5)


def test_scale_intrinsics_keeps_pixel_centres():
    K = _K(cx=319.5, cy=239.5)
    K2 = g.resize_intrinsics(K, (640, 480), (160, 120))
    # the image centre stays the image centre
    assert math.isclose(K2[0, 0, 2].item(), 79.5) and math.isclose(K2[0, 1, 2].item(), 59.5)
    # a ray through a pixel corner hits the same corner after the resize
    P = torch.tensor([[[0.3], [-0.2], [2.0]]])
    p1, _ = g.project(P, K)
    p2, _ = g.project(P, K2)
    assert torch.allclose((p1 + 0.5) / 4.0 - 0.5, p2, atol=1e-5)


def test_pose_distance_known_motions():
    T = torch.eye(4)[None].repeat(2, 1, 1)
    T[0, :3, 3] = torch.tensor([0.3, 0.4, 0.0])
    a = math.pi / 2
    T[1, :3, :3] = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])
    comb, r, t = g.pose_distance(T)
    assert torch.allclose(t, torch.tensor([0.5, 0.0]), atol=1e-6)
    # tr R = 1 + 2 cos a = 1 -> r = sqrt(2 (1 - 1/3))
    assert torch.allclose(r, torch.tensor([0.0, math.sqrt(4 / 3)]), atol=1e-6)
    assert torch.allclose(comb, torch.sqrt(t**2 + r**2))


def test_sobel_normals_of_analytic_plane_both_forms():
    # plane n.X = d with n facing the camera
    K = _K(fx=80, fy=80, cx=31.5, cy=23.5)
    n = torch.tensor([0.3, -0.4, -1.0])
    n = n / n.norm()
    rays = g.camera_rays(48, 64, g.invert_intrinsics(K), normalise=False)  # z = 1
    depth = (-2.0 / (n.view(1, 3, 1, 1) * rays).sum(1, keepdim=True))  # n.(D r) = -2
    assert (depth > 0).all()
    exact = g.normals_from_depth(depth, K, exact=True)[0, :, 2:-2, 2:-2]
    cos = (exact * n.view(3, 1, 1)).sum(0)
    assert cos.min() > 0.9999
    small = g.normals_from_depth(depth, K, exact=False)[0, :, 22:26, 30:34]
    # near the principal point the small-angle form agrees with the exact normal
    assert ((small * n.view(3, 1, 1)).sum(0)).min() > 0.99


def test_rigidity_error_detects_faults():
    assert g.rigidity_error(np.eye(4)) is None
    bad = np.eye(4)
    bad[0, 0] = -1
    assert "det" in g.rigidity_error(bad)
    bad = np.eye(4) * 2
    bad[3, 3] = 1
    assert "orthonormal" in g.rigidity_error(bad)
    bad = np.eye(4)
    bad[1, 2] = np.nan
    assert "NaN" in g.rigidity_error(bad)


def test_plane_sweep_aligns_true_depth():
    torch.manual_seed(0)
    h, w = 24, 32
    K = _K(fx=30, fy=30, cx=15.5, cy=11.5)
    invK = g.invert_intrinsics(K)
    # source camera translated 0.2 m along x; world = reference camera
    src_T_ref = torch.eye(4)[None]
    src_T_ref[0, 0, 3] = -0.2
    true_depth = 2.0
    # texture on the plane z = 2, seen by the source: render source features by warping
    ref_feat = torch.rand(1, 4, h, w)
    # a source image of a fronto-parallel textured plane is the ref image shifted by fx*b/d pixels
    shift = 30 * 0.2 / true_depth  # 3 px
    src_feat = torch.roll(ref_feat, shifts=-int(shift), dims=-1)
    planes = g.log_depth_planes(1.0, 4.0, 9)[None]
    assert torch.isclose(planes[0, 4], torch.tensor(2.0))
    warped, valid, z = g.plane_sweep_warp(src_feat, planes, invK, K, src_T_ref)
    err = ((warped - ref_feat[:, :, None]) ** 2).sum(1)[..., 4:-4]  # (1, D, h, w-8)
    best = err.mean((-1, -2)).argmin(1)
    assert best.item() == 4


def test_quaternion_convention_scalar_last():
    """(x, y, z, w) quaternions: 90 degrees about z maps x to y; scale-invariant; bad ones raise."""
    s = math.sqrt(0.5)
    Rz = g.quaternion_to_matrix_np(0.0, 0.0, s, s)
    np.testing.assert_allclose(Rz, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(g.quaternion_to_matrix_np(0.0, 0.0, 3 * s, 3 * s), Rz, atol=1e-12)
    np.testing.assert_allclose(g.quaternion_to_matrix_np(0.0, 0.0, 0.0, 1.0), np.eye(3), atol=1e-15)
    T = g.pose_from_tq_np((1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0))  # 180 degrees about x
    np.testing.assert_allclose(T, np.diag([1.0, -1.0, -1.0, 1.0]) + np.pad(np.array([[1.0], [2], [3]]), ((0, 1), (3, 0))), atol=1e-12)
    for bad in ((0.0, 0.0, 0.0, 0.0), (float("nan"), 0.0, 0.0, 1.0)):
        with pytest.raises(ValueError):
            g.quaternion_to_matrix_np(*bad)


def test_sobel_and_unit_vectors():
    """Sobel derivatives of a linear ramp are its slope per pixel (kernels / 8) away from the border;
    unit_vectors gives unit length and keeps zero vectors at zero with a finite gradient."""
    v, u = torch.meshgrid(torch.arange(9.0), torch.arange(11.0), indexing="ij")
    d = (2.0 + 0.3 * u - 0.1 * v)[None, None]
    gu, gv = g.sobel_gradients(d)
    assert torch.allclose(gu[..., 1:-1, 1:-1], torch.full_like(gu[..., 1:-1, 1:-1], 0.3), atol=1e-6)
    assert torch.allclose(gv[..., 1:-1, 1:-1], torch.full_like(gv[..., 1:-1, 1:-1], -0.1), atol=1e-6)
    x = torch.tensor([[3.0, 0.0], [4.0, 0.0], [0.0, 0.0]])[None, :, :, None].requires_grad_(True)  # (1, 3, 2, 1)
    n = g.unit_vectors(x)
    assert torch.allclose(n[0, :, 0, 0], torch.tensor([0.6, 0.8, 0.0]))
    assert torch.equal(n[0, :, 1, 0], torch.zeros(3))
    n.sum().backward()
    assert torch.isfinite(x.grad).all()


def test_intrinsics_pixel_map_follows_the_rays():
    import numpy as np

    from monoprior.geometry import intrinsics_pixel_map, resize_intrinsics

    K = np.array([[100.0, 0.0, 31.5], [0.0, 90.0, 23.5], [0.0, 0.0, 1.0]])
    m = intrinsics_pixel_map(K, K, (48, 64))
    v, u = np.mgrid[0:48, 0:64]
    np.testing.assert_allclose(m[..., 0], u, atol=1e-9)
    np.testing.assert_allclose(m[..., 1], v, atol=1e-9)
    # the same camera at half the size: pixel centres map to 2u + 0.5 (integer pixel centres)
    half = resize_intrinsics(K.copy(), (64, 48), (32, 24))
    m = intrinsics_pixel_map(K, half, (24, 32))
    np.testing.assert_allclose(m[3, 5], [2 * 5 + 0.5, 2 * 3 + 0.5], atol=1e-9)


@pytest.mark.parametrize("wh", [(640, 480), (1280, 720), (480, 640), (1920, 1080), (360, 480), (1296, 968), (720, 1280), (500, 500)])
def test_aspect_size_keeps_the_aspect_at_about_the_pixel_count(wh):
    """The size keeps the frame's shape much better than squashing it to 256x192, within a quarter of
    the pixel count, in multiples; 4:3 is the trained size itself; a portrait frame gets the transposed
    size of its landscape twin."""
    w, h = wh
    W, H = g.aspect_size(w, h, 256 * 192, 32)
    assert W % 32 == 0 and H % 32 == 0
    err = abs(math.log(W / H / (w / h)))
    assert err <= abs(math.log(256 / 192 / (w / h))) and err < 0.1
    assert 0.75 < W * H / (256 * 192) < 1.25
    assert g.aspect_size(h, w, 256 * 192, 32) == (H, W)
    if w * 3 == h * 4:
        assert (W, H) == (256, 192)


def test_aspect_size_known_answers_and_bad_input():
    assert g.aspect_size(1280, 720, 256 * 192, 32) == (288, 160)
    assert g.aspect_size(480, 640, 256 * 192, 32) == (192, 256)
    assert g.aspect_size(640, 480, 128 * 96, 16) == (128, 96)
    with pytest.raises(ValueError):
        g.aspect_size(0, 480, 1000, 32)


def _smooth_motion(n: int) -> np.ndarray:
    """``(n, 4, 4)`` world_T_cam of a camera at constant acceleration turning at constant angular velocity."""
    from monoprior.geometry.poses import so3_exp_np

    t = np.arange(n, dtype=np.float64)
    T = np.tile(np.eye(4), (n, 1, 1))
    w = np.array([0.01, -0.02, 0.005])
    for i in range(n):
        T[i, :3, :3] = so3_exp_np(w * i) @ so3_exp_np(np.array([0.3, 0.1, -0.2]))
        T[i, :3, 3] = [0.01 * t[i] + 0.0005 * t[i] ** 2, -0.02 * t[i], 1.0 + 0.0002 * t[i] ** 2]
    return T


def _jittered(T: np.ndarray, seed: int = 0) -> np.ndarray:
    """``T`` with independent per-pose noise: 5 mm and 0.2 degrees per axis."""
    from monoprior.geometry.poses import so3_exp_np

    rng = np.random.default_rng(seed)
    noisy = T.copy()
    for i in range(len(T)):
        noisy[i, :3, 3] += 0.005 * rng.standard_normal(3)
        noisy[i, :3, :3] = noisy[i, :3, :3] @ so3_exp_np(np.deg2rad(0.2) * rng.standard_normal(3))
    return noisy


def _pose_errors(A: np.ndarray, T: np.ndarray, frames) -> tuple[float, float]:
    """RMS translation (m) and rotation (rad) error of ``A`` against ``T`` over ``frames``."""
    from monoprior.geometry.poses import so3_log_np

    t = np.sqrt(np.mean([np.sum((A[i, :3, 3] - T[i, :3, 3]) ** 2) / 3 for i in frames]))
    r = np.sqrt(np.mean([np.sum(so3_log_np(A[i, :3, :3].T @ T[i, :3, :3]) ** 2) for i in frames]))
    return float(t), float(r)


def test_trajectory_smoothing_keeps_smooth_motion_and_shrinks_jitter():
    """smooth_trajectory_np: a camera at constant acceleration turning at constant angular velocity comes
    back exactly; independent per-pose noise on it shrinks to well under its size; half-window 0 is the
    identity."""
    from monoprior.geometry.poses import smooth_trajectory_np

    n = 40
    T = _smooth_motion(n)
    S = smooth_trajectory_np(T, 3)
    assert np.allclose(S, T, atol=1e-9)
    assert np.allclose(smooth_trajectory_np(T, 0), T)
    noisy = _jittered(T)
    S = smooth_trajectory_np(noisy, 3)
    inner = range(3, n - 3)
    (st, sr), (nt, nr) = _pose_errors(S, T, inner), _pose_errors(noisy, T, inner)
    assert st < 0.7 * nt and sr < 0.7 * nr
    assert np.allclose(np.linalg.det(S[:, :3, :3]), 1.0)


def test_causal_trajectory_smoothing_reads_no_later_pose():
    """smooth_trajectory_np(causal=True): each pose from the 2K+1 poses up to it, so changing every later
    pose changes none before; smooth motion comes back exactly; independent noise shrinks by about the
    quadratic fit's end-point factor (sqrt of its leverage: 0.87 for 7 poses, 0.68 for 15), less than
    the centred fit's 0.58."""
    from monoprior.geometry.poses import smooth_trajectory_np

    n = 300
    T = _smooth_motion(n)
    assert np.allclose(smooth_trajectory_np(T, 3, causal=True), T, atol=1e-9)
    noisy = _jittered(T, seed=1)
    S = smooth_trajectory_np(noisy, 7, causal=True)
    later = noisy.copy()
    later[150:, :3, 3] += 1.0
    assert np.array_equal(smooth_trajectory_np(later, 7, causal=True)[:150], S[:150])
    assert not np.allclose(smooth_trajectory_np(noisy, 7)[:150], S[:150])  # the centred fit reads ahead
    frames = range(14, n)
    for k, factor in ((7, 0.68), (3, 0.87)):
        st, sr = _pose_errors(smooth_trajectory_np(noisy, k, causal=True), T, frames)
        nt, nr = _pose_errors(noisy, T, frames)
        assert factor - 0.1 < st / nt < factor + 0.1 and factor - 0.1 < sr / nr < factor + 0.1, (k, st / nt, sr / nr)


def test_relative_pose_errors_ignore_the_world_frame_and_read_a_known_perturbation():
    """relative_pose_errors_np: a trajectory given in another world frame (any rigid transform) has no
    relative error; one camera turned by 0.3 degrees about its own axis errs by exactly that in the two
    pairs that contain it, another moved by 2 mm by exactly 2 mm in its two pairs, and nowhere else."""
    from monoprior.geometry.poses import relative_pose_errors_np, so3_exp_np

    T = _smooth_motion(12)
    G = np.eye(4)
    G[:3, :3], G[:3, 3] = so3_exp_np(np.array([0.3, -1.1, 0.4])), [2.0, -1.0, 0.5]
    rot, cen = relative_pose_errors_np(G @ T, T)
    assert np.allclose(rot, 0.0, atol=1e-6) and np.allclose(cen, 0.0, atol=1e-9)
    A = T.copy()
    A[5, :3, :3] = T[5, :3, :3] @ so3_exp_np(np.radians(0.3) * np.array([0.0, 0.0, 1.0]))
    A[8, :3, 3] += [0.0, 0.0012, 0.0016]
    rot, cen = relative_pose_errors_np(A, T)
    assert np.allclose(rot[[4, 5]], 0.3, atol=1e-9) and np.allclose(np.delete(rot, [4, 5]), 0.0, atol=1e-6)
    assert np.allclose(cen[[7, 8]], 0.002, atol=1e-12) and np.allclose(np.delete(cen, [5, 7, 8]), 0.0, atol=1e-12)


def test_skew_np_is_the_cross_product_and_antisymmetric():
    from monoprior.geometry.poses import skew_np

    rng = np.random.default_rng(3)
    v, u = rng.standard_normal((4, 5, 3)), rng.standard_normal((4, 5, 3))
    S = skew_np(v)
    assert S.shape == (4, 5, 3, 3)
    assert np.allclose(np.einsum("...ij,...j->...i", S, u), np.cross(v, u))
    assert np.allclose(S, -np.swapaxes(S, -1, -2))
