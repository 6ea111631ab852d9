"""Multi-view tuples synthesised from single RGB-D frames (monoprior.synthetic.from_rgbd): the views
of a tuple reproject onto each other, no triangle spans a depth edge, unseen pixels have no depth and
no garbage colour, and the written tuple reads back through the crawler and TupleDataset unchanged."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from monoprior.synthetic import sample_sequence
from monoprior.synthetic.from_rgbd import (
    SingleViewConfig,
    depth_grid_mesh,
    fill_unseen,
    make_single_view_tuple,
    tuple_rng,
    write_tuples_from_frames,
)
from monoprior.synthetic.render import camera_ray_grid
from test_system_deps import need_open3d

RENDERERS = ["open3d", "splat"]


@pytest.fixture(scope="module")
def rgbd_frame():
    """A frame with exact depth (a procedural room, 160x120): image, depth, K."""
    seq = sample_sequence()
    r = seq.render(5)
    return r.image, r.depth, seq.K


def reprojection_agreement(depth_a, T_a, depth_b, T_b, K):
    """Depth of view A warped into view B against B's depth where both are valid: (relative
    differences, share of A's points that B sees *through*, i.e. B's depth is farther).

    B's depth is read at the warped point by bilinear interpolation of *inverse* depth over the four
    neighbouring pixels (exact on planes, where inverse depth is affine in the pixel coordinates)
    where those four agree within 2 %, else at the nearest pixel."""
    H, W = depth_a.shape
    ok = np.isfinite(depth_a)
    p = camera_ray_grid(K, W, H)[ok] * depth_a[ok][:, None]
    b_T_a = np.linalg.inv(T_b) @ T_a
    q = p @ b_T_a[:3, :3].T + b_T_a[:3, 3]
    z = q[:, 2]
    uf = K[0, 0] * q[:, 0] / z + K[0, 2]
    vf = K[1, 1] * q[:, 1] / z + K[1, 2]
    u, v = np.rint(uf).astype(int), np.rint(vf).astype(int)
    inside = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    zb = np.full(len(z), np.nan)
    zb[inside] = depth_b[v[inside], u[inside]]
    u0, v0 = np.floor(uf).astype(int), np.floor(vf).astype(int)
    in4 = (z > 0) & (u0 >= 0) & (u0 < W - 1) & (v0 >= 0) & (v0 < H - 1)
    inv = 1.0 / depth_b.astype(np.float64)  # NaN stays NaN
    i = np.where(in4)[0]
    c = np.stack([inv[v0[i], u0[i]], inv[v0[i], u0[i] + 1], inv[v0[i] + 1, u0[i]], inv[v0[i] + 1, u0[i] + 1]], 1)
    smooth = np.isfinite(c).all(1)
    smooth[smooth] = (c[smooth].max(1) - c[smooth].min(1)) < 0.02 * c[smooth].min(1)
    fx, fy = (uf[i] - u0[i]), (vf[i] - v0[i])
    bil = (c[:, 0] * (1 - fx) + c[:, 1] * fx) * (1 - fy) + (c[:, 2] * (1 - fx) + c[:, 3] * fx) * fy
    zb[i[smooth]] = 1.0 / bil[smooth]
    both = np.isfinite(zb)
    rel = (zb[both] - z[both]) / z[both]
    return rel, float(np.mean(rel > 0.03))


@pytest.mark.parametrize("renderer", RENDERERS)
def test_views_reproject_onto_each_other(rgbd_frame, renderer):
    if renderer == "open3d":
        need_open3d()  # skips naming the Debian package and its install command
    image, depth, K = rgbd_frame
    for variant in range(3):
        t = make_single_view_tuple(image, depth, K, tuple_rng(0, "room", variant), SingleViewConfig(renderer=renderer))
        assert t is not None and t.images.shape == (8, 120, 160, 3)
        for a in range(8):
            for b in range(8):
                if a == b:
                    continue
                rel, see_through = reprojection_agreement(t.depths[a], t.src_T_cams[a], t.depths[b], t.src_T_cams[b], t.K)
                assert len(rel) > 0.5 * np.isfinite(t.depths[a]).sum()
                # B sees A's point, or something nearer (an occlusion): never farther than the mesh allows
                assert see_through < 0.01, (renderer, variant, a, b, see_through)
                agree = np.mean(np.abs(rel) < 0.01)
                assert agree > 0.9, (renderer, variant, a, b, agree)
                assert np.median(np.abs(rel)) < (1e-5 if renderer == "open3d" else 5e-3)  # exact ray casting, or splats


def test_path_is_hand_held_and_keyframe_may_be_the_source_view(rgbd_frame):
    image, depth, K = rgbd_frame
    originals = 0
    for variant in range(10):
        t = make_single_view_tuple(image, depth, K, tuple_rng(1, "room", variant))
        c = t.src_T_cams[:, :3, 3]
        extent = np.linalg.norm(c.max(0) - c.min(0))
        assert 0.005 < extent < 0.3
        steps = np.linalg.norm(np.diff(c, axis=0), axis=1)
        assert steps.max() < 0.08  # a smooth path, no jumps
        for T in t.src_T_cams:  # small rotations (fixation of a scene metres away + drift + shake)
            angle = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1)))
            assert angle < 12
        if t.original is not None:
            originals += 1
            assert t.original == t.keyframe
            np.testing.assert_array_equal(t.src_T_cams[t.keyframe], np.eye(4))
            np.testing.assert_array_equal(t.images[t.keyframe], image)
            kd = t.depths[t.keyframe]
            np.testing.assert_array_equal(kd[np.isfinite(kd)], depth[np.isfinite(kd)])
    assert 0 < originals < 10  # both kinds of keyframe occur
    a = make_single_view_tuple(image, depth, K, tuple_rng(1, "room", 4))
    b = make_single_view_tuple(image, depth, K, tuple_rng(1, "room", 4))
    np.testing.assert_array_equal(a.images, b.images)  # seeded
    np.testing.assert_array_equal(a.src_T_cams, b.src_T_cams)


def test_mesh_drops_triangles_across_depth_edges():
    H, W = 20, 30
    depth = np.full((H, W), 1.0, dtype=np.float32)
    depth[:, 15:] = 2.0  # a step between columns 14 and 15
    depth[0, 0] = np.nan
    K = np.array([[30.0, 0, 14.5], [0, 30.0, 9.5], [0, 0, 1]])
    verts, faces, vid, used = depth_grid_mesh(depth, K, 0.05)
    # every quad away from the step and the hole gives 2 triangles; the hole's quad keeps 1, the step's none
    assert len(faces) == 2 * (H - 1) * (W - 1) - 2 * (H - 1) - 1
    z = verts[faces, 2]
    assert np.all(z.max(1) == z.min(1))  # no triangle joins the two planes
    assert not used[0, 0] and used[1:, :].all()
    # vertices are the back-projected pixel centres (integer centres)
    np.testing.assert_allclose(verts[vid[3, 20]], [(20 - 14.5) / 30 * 2, (3 - 9.5) / 30 * 2, 2.0])


def test_unseen_pixels_have_no_depth_and_a_filled_image(rgbd_frame):
    image, depth, K = rgbd_frame
    flat = np.full_like(image, 0)
    flat[...] = (90, 140, 200)
    t = make_single_view_tuple(flat, depth, K, tuple_rng(2, "room", 0), SingleViewConfig(keyframe_original_prob=0.0))
    for d, im in zip(t.depths, t.images):
        unseen = ~np.isfinite(d)
        assert unseen.any()  # a new view always misses something at the borders or behind objects
        np.testing.assert_allclose(im.reshape(-1, 3), np.tile([90, 140, 200], (im.shape[0] * im.shape[1], 1)), atol=1)
    seen = np.zeros((10, 10), bool)
    seen[:, :5] = True
    img = np.zeros((10, 10, 3), np.uint8)
    img[:, :5] = 77
    assert (fill_unseen(img, seen)[:, 5:] == 77).all()


def test_written_tuples_read_back_through_crawler_and_dataset(tmp_path, rgbd_frame):
    from monoprior.io.readers import read_sequence
    from monoprior.training.data import TrainTuple, TupleDataset, build_tuples, crawl_sequence

    image, depth, K = rgbd_frame
    frames = [("room_5", image, depth, K, np.eye(4), {"frame_id": "5"})]
    recs, counts = write_tuples_from_frames(frames, tmp_path, seed=3, variants=2)
    assert counts == {"frames": 1, "tuples": 2, "skipped": []}
    seqs = [read_sequence(tmp_path / r.scan_id, format="dvmvs") for r in recs]
    tuples = build_tuples(seqs, num_sources=7)
    assert len(tuples) == 2  # the crawler gives each folder's recorded tuple
    for t, r, seq in zip(tuples, recs, seqs):
        assert seq.records[t.kf].frame_id == r.kf_id and len(t.srcs) == 7
    ds = TupleDataset(seqs, tuples, 160, 120)
    s = ds[0]
    kf, _ = crawl_sequence(seqs[0], 7)[0]
    written = seqs[0][kf].depth
    np.testing.assert_array_equal(np.isnan(s["depth_b1hw"][0].numpy()), np.isnan(written))
    assert s["src_images_bs3hw"].shape == (7, 3, 120, 160)
    # resume: a second run keeps the written tuples (same records, nothing re-rendered)
    recs2, _ = write_tuples_from_frames(frames, tmp_path, seed=99, variants=2)
    assert recs2 == recs
    assert isinstance(tuples[0], TrainTuple)


def test_real_frame_tuple_is_consistent(shared_data):
    """A real Kinect frame (3DMatch) at 256x192: the views agree with each other."""
    from monoprior.io.readers import read_sequence
    from monoprior.training.data import rgbd_frames_at_size

    src = shared_data / "3dmatch"
    if not src.is_dir():
        pytest.skip(f"real data not available: {src}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        seq = read_sequence(src)
    name, image, depth, K, T, _ = next(rgbd_frames_at_size(seq, [0], 256, 192))
    t = make_single_view_tuple(image, depth, K, tuple_rng(0, name, 0), SingleViewConfig(renderer="splat"))
    assert t is not None
    k = t.keyframe
    for b in t.sources():
        rel, see_through = reprojection_agreement(t.depths[k], t.src_T_cams[k], t.depths[b], t.src_T_cams[b], t.K)
        assert see_through < 0.02 and np.mean(np.abs(rel) < 0.01) > 0.85
