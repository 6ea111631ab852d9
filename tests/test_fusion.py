"""TSDF fusion: accuracy on an analytic box room, the observed-voxel mask, sparse allocation,
agreement with a dense reference update and with Open3D's VoxelBlockGrid."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from monoprior.evaluation import mesh_metrics, sample_mesh
from monoprior.fusion import TSDFFuser, make_fuser, mesh_from_grid
from monoprior.fusion.analytic import BoxRoom, box_room_sequence, intrinsics, look_at
from test_system_deps import need_open3d


@pytest.fixture(scope="module")
def room_frames():
    return box_room_sequence(40, 160, 120)


@pytest.fixture(scope="module")
def torch_mesh_2cm(room_frames):
    _, frames = room_frames
    fuser = TSDFFuser(voxel_size=0.02, trunc_voxels=3, max_depth=3.0)
    for d, K, T in frames:
        fuser.integrate(d, K, T)
    return fuser, fuser.extract_mesh()


def test_fused_gt_depth_matches_exact_geometry(room_frames, torch_mesh_2cm):
    room, frames = room_frames
    fuser, mesh = torch_mesh_2cm
    assert len(mesh.faces) > 1000
    # exact error of the surface itself (TSDF zero crossing of exact depth)
    pts = sample_mesh(mesh, 50_000, seed=0)
    assert np.median(room.distance(pts)) < 0.002
    assert room.distance(pts).mean() < 0.003
    # TransformerFusion protocol against points on the analytic surfaces that the cameras observed
    gt = room.sample_surface(200_000, seed=1)
    seen = room.observed_mask(gt, frames, tol=0.01, max_depth=3.0 - fuser.cfg.trunc)
    assert 0.2 < seen.mean() < 0.9
    m = mesh_metrics(mesh, gt[seen], threshold=0.05, num_samples=100_000)
    assert m["chamfer"] < 0.01, m
    assert m["fscore"] > 0.99, m
    # normals face free space (towards the cameras): floor faces point up
    fc, fn = mesh.triangles_center, mesh.face_normals
    floor = (fc[:, 2] < 0.01) & (room.distance(fc) < 0.01)
    assert floor.sum() > 100 and np.mean(fn[floor, 2] > 0.9) > 0.95


def _slab_frames(axis: int, sign: float, plane: float = 2.0, w: int = 64, h: int = 48):
    """Frames of a camera at the origin looking along +/- axis at the plane x_axis = sign * plane."""
    K = intrinsics(w, h, 60.0)
    frames = []
    for dx in (-0.05, 0.0, 0.05):
        eye = np.zeros(3)
        side = (axis + 1) % 3
        eye[side] = dx
        fwd = np.zeros(3)
        fwd[axis] = sign
        up = np.array([0.0, 0.0, 1.0]) if axis != 2 else np.array([0.0, 1.0, 0.0])
        T = look_at(eye, eye + fwd, up)
        depth = np.full((h, w), plane, np.float32)  # fronto-parallel plane: constant z-depth
        frames.append((depth, K, T))
    return frames


@pytest.mark.parametrize("axis,sign", [(0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0), (2, 1.0), (2, -1.0)])
def test_half_observed_slab_has_no_false_wall(axis, sign):
    """A wall seen from one side only: observed voxels end at -trunc behind the surface, where the
    unobserved space starts. No vertex may sit there; the naive mask (observed voxels passed to
    skimage directly) does put one there whenever the unobserved side has lower indices."""
    vs, plane = 0.04, 2.0
    fuser = TSDFFuser(voxel_size=vs, trunc_voxels=3, max_depth=3.0)
    for d, K, T in _slab_frames(axis, sign, plane):
        fuser.integrate(d, K, T)
    mesh = fuser.extract_mesh()
    assert len(mesh.vertices) > 50
    coord = mesh.vertices[:, axis] * sign
    assert np.abs(coord - plane).max() < 0.25 * vs
    assert not np.any(np.abs(coord - (plane + fuser.cfg.trunc)) < 1.5 * vs)
    tsdf, observed, _, origin = fuser.dense_grid()
    naive = mesh_from_grid(tsdf, observed, origin, vs, mask_mode="naive")
    wall = np.abs(naive.vertices[:, axis] * sign - (plane + fuser.cfg.trunc)) < 1.5 * vs
    if sign < 0:  # unobserved space (beyond the wall) lies at lower indices: naive mask fails
        assert wall.sum() > 20
    # the correct mask keeps every true-surface vertex the naive one finds
    surf = np.abs(naive.vertices[:, axis] * sign - plane) < 0.25 * vs
    assert len(mesh.vertices) >= 0.9 * surf.sum()


@pytest.mark.parametrize("vs,w,h,bs", [(0.025, 96, 72, 8), (0.04, 256, 192, 8), (0.03, 128, 96, 4)])
def test_only_touched_blocks_are_allocated_and_all_band_voxels_covered(vs, w, h, bs):
    room = BoxRoom()
    K = intrinsics(w, h)
    T = room.trajectory(8)[3]
    depth = room.render_depth(K, T, w, h)
    fuser = TSDFFuser(voxel_size=vs, max_depth=3.0, block_size=bs)
    fuser.integrate(depth, K, T)
    bs = fuser.cfg.block_size
    allocated = {tuple(c) for c in fuser.block_coords().tolist()}
    # brute force over the room's voxel grid: voxels in the band of the pixel they project to
    lo = np.floor(np.array(room.room_lo) / vs).astype(int) - 2
    hi = np.ceil(np.array(room.room_hi) / vs).astype(int) + 2
    g = np.stack(np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
    cam_T_world = np.linalg.inv(T)
    pc = (g * vs) @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.round(pc[:, 0] / z * K[0, 0] + K[0, 2])
        v = np.round(pc[:, 1] / z * K[1, 1] + K[1, 2])
    ok = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1) & (z < 3.0)
    idx = np.where(ok)[0]
    sdf = depth[v[idx].astype(int), u[idx].astype(int)] - z[idx]
    band = idx[np.abs(sdf) < fuser.cfg.trunc - 1e-4]
    needed = {tuple(c) for c in np.floor_divide(g[band], bs).tolist()}
    assert len(needed) > 20
    assert needed <= allocated
    # sparse: a fraction of the voxels of the viewing frustum up to max_depth (what a dense grid
    # over the frustum holds); tight: not many more blocks than the band needs
    frustum_m3 = 3.0**3 / 3 * (w / K[0, 0]) * (h / K[1, 1])
    assert len(allocated) * bs**3 < 0.5 * frustum_m3 / vs**3
    assert len(allocated) <= 2.5 * len(needed)


def _dense_reference(frames, vs, trunc, max_depth, min_depth, grid_lo, grid_hi):
    """Straightforward dense SimpleRecon-style update (docs/method.md §6.3) over a voxel box."""
    g = np.stack(np.meshgrid(*[np.arange(a, b) for a, b in zip(grid_lo, grid_hi)], indexing="ij"), -1).reshape(-1, 3)
    tsdf = np.ones(len(g))
    weight = np.zeros(len(g))
    for depth, K, T in frames:
        h, w = depth.shape
        cTw = np.linalg.inv(T)
        pc = (g * vs) @ cTw[:3, :3].T + cTw[:3, 3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(pc[:, 0] / z * K[0, 0] + K[0, 2])
            v = np.round(pc[:, 1] / z * K[1, 1] + K[1, 2])
        inside = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1) & (z < max_depth)
        d = np.zeros(len(g))
        d[inside] = depth[v[inside].astype(int), u[inside].astype(int)]
        sdf = d - z
        conf = np.clip(1 - (d - min_depth) / (max_depth - min_depth), 0, 1) ** 2
        r = np.where(conf < weight, 2.0, 5.0)
        w_new = conf * r / 100
        valid = inside & (d > 0) & (sdf > -trunc) & (w_new > 0)
        t_new = np.clip(sdf / trunc, -1, 1)
        ws = weight + w_new
        tsdf = np.where(valid, (tsdf * weight + t_new * w_new) / np.where(valid, ws, 1), tsdf)
        weight = np.where(valid, np.minimum(ws, 1.0), weight)
    return g, tsdf, weight


def test_sparse_update_equals_dense_reference():
    room = BoxRoom()
    w, h = 48, 36
    K = intrinsics(w, h)
    frames = [(room.render_depth(K, T, w, h), K, T) for T in room.trajectory(12)[:3]]
    vs = 0.08
    fuser = TSDFFuser(voxel_size=vs, trunc_voxels=3, max_depth=3.0, weighting="simplerecon")
    for fr in frames:
        fuser.integrate(*fr)
    tsdf_s, observed_s, _, origin = fuser.dense_grid()
    lo = origin
    hi = origin + np.array(tsdf_s.shape)
    g, tsdf_d, weight_d = _dense_reference(frames, vs, fuser.cfg.trunc, 3.0, 0.5, lo, hi)
    tsdf_d = tsdf_d.reshape(tsdf_s.shape)
    obs_d = weight_d.reshape(tsdf_s.shape) > 0
    # every voxel observed by the dense reference within the band is allocated and agrees
    band = obs_d & (np.abs(tsdf_d) < 1)
    assert band.sum() > 200
    assert observed_s[band].all()
    np.testing.assert_allclose(tsdf_s[band], tsdf_d[band], atol=1e-4)
    both = observed_s & obs_d
    np.testing.assert_allclose(tsdf_s[both], tsdf_d[both], atol=1e-4)


def test_uniform_weights_count_observations():
    d = np.full((24, 32), 1.5, np.float32)
    K = intrinsics(32, 24)
    fuser = TSDFFuser(voxel_size=0.05, weighting="uniform")
    for _ in range(4):
        fuser.integrate(d, K, np.eye(4))
    wts = fuser._weight[: fuser.num_blocks]
    assert float(wts.max()) == 4.0
    assert set(torch.unique(wts).tolist()) <= {0.0, 4.0}


def test_invalid_input_and_empty_mesh():
    fuser = TSDFFuser(voxel_size=0.05)
    K = intrinsics(32, 24)
    fuser.integrate(np.full((24, 32), np.nan, np.float32), K, np.eye(4))
    assert fuser.num_blocks == 0 and len(fuser.extract_mesh().faces) == 0
    with pytest.raises(ValueError):
        fuser.integrate(np.ones((24, 32), np.float32), K, np.full((4, 4), np.nan))
    with pytest.raises(ValueError):
        TSDFFuser(weighting="bogus")
    with pytest.raises(ValueError):
        make_fuser("bogus")


def test_colour_is_fused_onto_vertices():
    room = BoxRoom()
    w, h = 64, 48
    K = intrinsics(w, h)
    fuser = TSDFFuser(voxel_size=0.05, with_color=True)
    col = np.zeros((h, w, 3), np.uint8)
    col[..., 0], col[..., 1], col[..., 2] = 200, 40, 90
    for T in room.trajectory(6):
        fuser.integrate(room.render_depth(K, T, w, h), K, T, col)
    mesh = fuser.extract_mesh()
    vc = mesh.visual.vertex_colors[:, :3].astype(int)
    assert len(vc) > 100
    assert np.median(np.abs(vc - [200, 40, 90]), 0).max() <= 1




def test_open3d_backend_agrees_with_torch(room_frames, monkeypatch):
    need_open3d()
    import monoprior.fusion.open3d_backend as ob

    room, frames = room_frames
    meshes = {}
    for backend in ("torch", "open3d"):
        f = make_fuser(backend, voxel_size=0.04, trunc_voxels=3, max_depth=3.0, weighting="uniform", with_color=True)
        for d, K, T in frames:
            f.integrate(d, K, T, np.full(d.shape + (3,), 128, np.uint8))
        meshes[backend] = f.extract_mesh()
    assert len(meshes["open3d"].faces) > 1000
    m = mesh_metrics(meshes["open3d"], meshes["torch"], threshold=0.02, num_samples=100_000, gt_points="sample")
    assert m["chamfer"] < 0.01, m
    assert m["precision"] > 0.99 and m["recall"] > 0.9, m
    vc = meshes["open3d"].visual.vertex_colors[:, :3].astype(int)
    assert np.abs(np.median(vc, 0) - 128).max() <= 1
    # Open3D samples pixel floor(u): our integer-centre K needs the +0.5 shift; without it the
    # fused surface is measurably off the exact geometry
    err = {}
    for off in (0.5, 0.0):
        monkeypatch.setattr(ob, "OPEN3D_PIXEL_OFFSET", off)
        f = make_fuser("open3d", voxel_size=0.04, max_depth=3.0)
        for d, K, T in frames[::2]:
            f.integrate(d, K, T)
        err[off] = float(np.median(room.distance(f.extract_mesh().vertices)))
    assert err[0.5] < 0.5 * err[0.0], err


def test_chunked_meshing_equals_single_pass():
    room, frames = box_room_sequence(12, 64, 48)
    fuser = TSDFFuser(voxel_size=0.05, with_color=True)
    for d, K, T in frames:
        fuser.integrate(d, K, T, np.full(d.shape + (3,), 77, np.uint8))
    whole = fuser.extract_mesh()
    chunked = fuser.extract_mesh(max_chunk_voxels=20_000)  # forces several x slabs
    assert len(whole.faces) > 500
    assert len(chunked.faces) == len(whole.faces)
    assert len(chunked.vertices) == len(whole.vertices)  # slab-face duplicates merged
    from scipy.spatial import cKDTree

    assert cKDTree(whole.vertices).query(chunked.vertices)[0].max() < 1e-5
    assert (chunked.visual.vertex_colors[:, :3] == 77).all()


def test_reference_mesh_from_gt_depth_against_the_analytic_room():
    """The "GT" mesh fused from GT depth is scored against the box room's exact faces (not against
    another mesh from the same fuser): it lies on them, and 4 % depth noise measurably moves it off."""
    from monoprior.evaluation import reference_mesh_from_depth

    room, frames = box_room_sequence(16, 80, 60)
    kw = dict(voxel_size=0.05, max_depth=3.0)
    trunc = 3 * kw["voxel_size"]  # the fuser's default truncation
    ref = reference_mesh_from_depth(frames, **kw)
    rng = np.random.default_rng(0)
    noisy = [(d * (1 + 0.04 * rng.standard_normal(d.shape)).astype(np.float32), K, T) for d, K, T in frames]
    pred_noisy = reference_mesh_from_depth(noisy, **kw)
    # exact point-to-face distances of points sampled on each mesh (no GT sampling involved)
    d_ref = room.distance(sample_mesh(ref, 30_000, seed=0))
    d_noisy = room.distance(sample_mesh(pred_noisy, 30_000, seed=0))
    assert np.median(d_ref) < 0.003 and (d_ref < 0.01).mean() > 0.9, (np.median(d_ref), (d_ref < 0.01).mean())
    assert np.median(d_noisy) > 3 * np.median(d_ref)
    # the TransformerFusion protocol against dense points on the faces the cameras observed
    gt = room.sample_surface(400_000, seed=1)
    seen = room.observed_mask(gt, frames, tol=0.01, max_depth=kw["max_depth"] - trunc)
    clean = mesh_metrics(ref, gt[seen], num_samples=30_000)
    bad = mesh_metrics(pred_noisy, gt[seen], num_samples=30_000)
    assert clean["chamfer"] < 0.015 and clean["fscore"] > 0.97, clean
    assert bad["chamfer"] > clean["chamfer"] + 0.005 and bad["fscore"] < clean["fscore"] - 0.01, (clean, bad)


def test_icl_nuim_fused_gt_depth_predicts_held_out_views(icl_dir):
    """Real data: fuse ICL-NUIM's exact depth of 30 frames and ray-cast the mesh into 6 held-out
    views; the rendered depth must match their GT depth to millimetres."""
    o3d = need_open3d()
    import warnings

    from monoprior.geometry import OPEN3D_PIXEL_OFFSET
    from monoprior.io.readers import read_sequence

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        seq = read_sequence(icl_dir, stride=10, max_frames=36)
    frames = []
    for i in range(len(seq)):
        f = seq[i]
        K = np.array(f.K_color, dtype=np.float64)
        K[:2] /= 2.0  # every second pixel: pixel i of the subsampled map is pixel 2i
        frames.append((f.depth[::2, ::2], K, f.world_T_cam))
    train = [fr for i, fr in enumerate(frames) if i % 6 != 3]
    held = [fr for i, fr in enumerate(frames) if i % 6 == 3]
    fuser = TSDFFuser(voxel_size=0.04, max_depth=3.0)
    for fr in train:
        fuser.integrate(*fr)
    mesh = fuser.extract_mesh()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    for d, K, T in held:
        h, w = d.shape
        Ko = K.copy()
        Ko[:2, 2] += OPEN3D_PIXEL_OFFSET
        rays = scene.create_rays_pinhole(o3d.core.Tensor(Ko), o3d.core.Tensor(np.linalg.inv(T)), w, h)
        t = scene.cast_rays(rays)["t_hit"].numpy()
        z = t * (rays.numpy()[..., 3:] @ T[:3, 2])
        ok = np.isfinite(z) & np.isfinite(d) & (d > 0.5) & (d < 2.8)
        assert ok.mean() > 0.15
        err = np.abs(z[ok] - d[ok])
        assert np.median(err) < 0.004 and (err < 0.02).mean() > 0.85, (np.median(err), (err < 0.02).mean())
