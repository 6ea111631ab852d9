"""The published mesh protocol (DoubleTake / TransformerFusion): points sampled on both meshes, the
reference fused from full-resolution GT depth with the depth camera's own intrinsics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from monoprior.evaluation.mesh import mesh_metrics, sampled_mesh_metrics
from monoprior.evaluation.protocol import (MESH_PROTOCOL, MESH_PROTOCOL_GT_MESH, REFERENCE_VOXEL_M, GTReference,
                                           evaluate_outputs, gt_as_prediction, gt_depth_K, mesh_result)
from monoprior.geometry import resize_intrinsics
from monoprior.io.sequence import FrameRecord


def _grid_plane(spacing: float, offset: float = 0.0, size: float = 2.0, z: float = 2.0):
    """The plane z = ``z`` over [0, size]^2 as a triangle grid ``spacing`` apart (vertices shifted by ``offset``)."""
    import trimesh

    n = int(round(size / spacing)) + 1
    g = np.arange(n) * spacing + offset
    xx, yy = np.meshgrid(g, g, indexing="ij")
    v = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)], 1)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel(), i[:-1, 1:].ravel()
    return trimesh.Trimesh(v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]), process=False)


def test_perfect_surface_scores_zero_with_sampled_points_but_not_with_vertices():
    """A perfect prediction of a plane against a reference whose vertices are a 4 cm voxel apart (a
    TSDF mesh's): vertices as GT points put a right surface ~0.38 x spacing from them (measured
    1.53 cm); points sampled on the reference put it ~0 (their own spacing: measured 1.6 mm)."""
    ref = _grid_plane(0.04)
    pred = _grid_plane(0.05, offset=0.013)  # the same surface, triangulated elsewhere (cropped to the same square)
    pred.update_faces(pred.vertices[pred.faces][..., :2].max(axis=(1, 2)) <= 2.0)
    old = mesh_metrics(pred, ref, num_samples=50_000)  # TransformerFusion's vertices rule
    new = sampled_mesh_metrics(pred, ref, num_samples=50_000)
    assert old["acc"] > 0.012 and old["comp"] > 0.0  # the vertex-spacing bias
    assert new["acc"] < 0.003 and new["comp"] < 0.007 and new["fscore"] > 0.999  # comp: 50k points, 1.3 per cm2
    assert new["reference_sampling"]["points"] == round(4.0 * 100_000)
    # at a 1 cm threshold the bias decides the score: measured precision 0.19 (vertices) vs 1.0 (sampled)
    assert mesh_metrics(pred, ref, threshold=0.01, num_samples=20_000)["precision"] < 0.3
    assert sampled_mesh_metrics(pred, ref, threshold=0.01, num_samples=20_000)["precision"] > 0.999
    # and a real error still shows: the same plane 3 cm off
    off = _grid_plane(0.05, offset=0.013, z=2.03)
    off.update_faces(off.vertices[off.faces][..., :2].max(axis=(1, 2)) <= 2.0)
    assert abs(sampled_mesh_metrics(off, ref, num_samples=50_000)["acc"] - 0.03) < 0.002


def test_accuracy_over_visible_points_and_every_point_beside():
    ref = _grid_plane(0.04)
    far = _grid_plane(0.04, z=2.5)  # half the prediction 0.5 m off, and invisible
    import trimesh

    pred = trimesh.util.concatenate([ref, far])
    vis = lambda p: p[:, 2] < 2.25  # noqa: E731
    m = sampled_mesh_metrics(pred, ref, vis, num_samples=40_000)
    assert m["acc"] < 0.003 and m["precision"] == 1.0 and 0.45 < m["num_visible_pred_points"] / m["num_pred_points"] < 0.55
    assert 0.2 < m["all_points"]["acc"] < 0.3 and 0.45 < m["all_points"]["precision"] < 0.55
    assert m["comp"] == m["all_points"]["comp"] < 0.01  # 20k predicted points on the reference
    nothing = sampled_mesh_metrics(pred, ref, lambda p: np.zeros(len(p), bool), num_samples=5000)
    assert nothing["acc"] == 1.0 and nothing["precision"] == 0.0 and nothing["fscore"] == 0.0
    assert nothing["num_visible_pred_points"] == 0 and nothing["recall"] > 0.98


def test_gt_mesh_keeps_transformerfusion_vertices_rule(tmp_path):
    ref = _grid_plane(0.04)
    ref.export(str(tmp_path / "gt.ply"))
    m = mesh_result(_grid_plane(0.05, offset=0.013), str(tmp_path / "gt.ply"), None, 20_000)
    assert m["protocol"] == MESH_PROTOCOL_GT_MESH and m["num_gt_points"] == len(ref.vertices)
    assert "all_points" not in m and m["acc"] > 0.012


def _tilted_plane_depth(K_33, wh, z0=2.0, slope=0.5):
    """Depth (H, W) of the plane z = z0 + slope * x seen from the origin with intrinsics ``K_33``."""
    w, h = wh
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    a = (u - K_33[0, 2]) / K_33[0, 0]
    return (z0 / (1.0 - slope * a)).astype(np.float32)


def test_reference_uses_the_depth_cameras_intrinsics():
    """Two cameras: colour 640x480 (f 520), depth 320x240 with its own K_depth (f 200, another
    centre). The reference built from K_depth lies on the plane; the same depth read with the colour
    camera's K (what a reference that ignored K_depth would use) lies centimetres off it."""
    K_c = np.array([[520.0, 0, 330.0], [0, 520.0, 250.0], [0, 0, 1]])
    K_d = np.array([[200.0, 0, 150.0], [0, 200.0, 125.0], [0, 0, 1]])
    d = _tilted_plane_depth(K_d, (320, 240))
    two = FrameRecord("0", Path("none.jpg"), np.eye(4), K_c, color_size=(640, 480), K_depth=K_d, depth_size=(320, 240))
    one = FrameRecord("0", Path("none.jpg"), np.eye(4), K_c, color_size=(640, 480))
    assert np.array_equal(gt_depth_K(two, d.shape), K_d)
    assert np.allclose(gt_depth_K(one, d.shape), resize_intrinsics(K_c, (640, 480), (320, 240)))  # pixel centres
    # K_depth given for another size than the map's: scaled to the map
    assert np.allclose(gt_depth_K(two, (480, 640)), resize_intrinsics(K_d, (320, 240), (640, 480)))

    def off_plane(rec):
        ref = GTReference(3.0, "cpu")
        ref.integrate(rec, d)
        v = np.asarray(ref.extract_mesh().vertices)
        return np.abs(v[:, 2] - 2.0 - 0.5 * v[:, 0]) / np.sqrt(1.25)

    right, wrong = off_plane(two), off_plane(one)
    assert len(right) > 1000 and np.median(right) < 0.003
    assert np.median(wrong) > 0.03


def test_gt_as_prediction_on_real_tum_frames_scores_near_perfect(shared_data, tmp_path):
    """TUM fr1_xyz validation frames: GT depth given as the prediction, fused as a run fuses (4 cm
    voxels, 128x96 maps), scores F > 0.98 and accuracy < 1 cm against the reference."""
    seq_dir = shared_data / "tum" / "rgbd_dataset_freiburg1_xyz"
    if not seq_dir.is_dir():
        pytest.skip(f"real data not available: {seq_dir}")
    from monoprior.io.readers import read_sequence

    opts = {"start": 279, "max_frames": 40}
    seq = read_sequence(seq_dir, **opts)
    ids = [r.frame_id for r in seq.records[::8]]  # 5 frames 0.5 s apart
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"fingerprint": {
        "sequence": str(seq_dir), "format": "tum", "reader_options": opts, "voxel_size": 0.04, "fusion_max_depth": 3.0,
        "model_config": {"image_width": 256, "image_height": 192}}}))
    (run / "frames.json").write_text(json.dumps({"frames": [{"frame_id": i} for i in ids]}))
    pred = gt_as_prediction(run, tmp_path / "gt_pred")
    assert sorted(p.stem for p in (pred / "depth").glob("*.png")) == sorted(ids)
    res = evaluate_outputs(str(seq_dir), str(pred), reader_options=opts, mesh_samples=50_000)
    assert res["depth"]["prediction"]["abs_diff"] < 1e-3
    m = res["mesh"]["prediction"]
    assert m["protocol"] == MESH_PROTOCOL and m["reference"]["voxel_size"] == REFERENCE_VOXEL_M
    assert m["reference"]["frames"] == len(ids)
    assert m["fscore"] > 0.98 and m["acc"] < 0.01 and m["comp"] < 0.015


# the figures of a 3 %-too-far prediction (4 cm TSDF of the GT at half size, depth x 1.03) against the
# reference of every second frame of the built-in sample, 20k predicted points, as they were when the
# reference kept every full-resolution map and fused it during the run
SAMPLE_REFERENCE_FIGURES = {"acc": 0.04795997974962793, "comp": 0.052663225505249614, "precision": 0.7128425685137028,
                            "recall": 0.5707125960359497, "fscore": 0.6339084506494572, "num_gt_points": 484454,
                            "num_visible_pred_points": 19996, "all_acc": 0.047961584136237176, "all_precision": 0.7128,
                            "area_m2": 4.844542007004996}


@pytest.mark.parametrize("queued", [False, True])
def test_reference_figures_do_not_depend_on_how_the_reference_keeps_its_frames(sample_dir, queued):
    """Frames fused at once (maps kept for the visibility) or queued and re-read (``load_depth``:
    what a run does) give the same mesh figures, and those recorded above."""
    from monoprior.evaluation.protocol import make_run_fuser, scale_K
    from monoprior.geometry import resize_nearest
    from monoprior.io.readers import read_sequence

    seq = read_sequence(sample_dir)
    ref = GTReference(3.0, "cpu", load_depth=seq.load_depth if queued else None)
    pred = make_run_fuser(0.04, 3.0, "cpu", with_color=False)
    for r in seq.records[::2]:
        gt = seq.load_depth(r)
        ref.add(r) if queued else ref.integrate(r, gt)
        h, w = gt.shape[0] // 2, gt.shape[1] // 2
        small = resize_nearest(np.nan_to_num(gt, nan=0.0), (h, w)) * np.float32(1.03)
        pred.integrate(small, scale_K(gt_depth_K(r, gt.shape), (gt.shape[1], gt.shape[0]), (w, h)), r.world_T_cam)
    assert ref.frames_integrated == len(seq.records[::2]) and len(ref.visibility) == ref.frames_integrated
    if queued:  # nothing fused, no map kept, until the mesh is asked for
        assert ref.fuser.frames_integrated == 0 and all(callable(v) for v in ref.visibility.views)
    m = mesh_result(pred.extract_mesh(), None, ref, 20_000)
    got = {**{k: m[k] for k in ("acc", "comp", "precision", "recall", "fscore", "num_gt_points", "num_visible_pred_points")},
           "all_acc": m["all_points"]["acc"], "all_precision": m["all_points"]["precision"],
           "area_m2": m["reference"]["sampled_area_m2"]}
    assert got == pytest.approx(SAMPLE_REFERENCE_FIGURES, rel=1e-9, abs=1e-12)
    assert m["reference"]["frames"] == len(seq.records[::2])


def test_sample_mesh_places_trimesh_s_points_a_chunk_at_a_time():
    import trimesh

    from monoprior.evaluation.mesh import sample_mesh

    m = trimesh.creation.icosphere(3)
    for n, chunk in ((1000, 7), (5000, 1000), (3000, 10_000)):
        assert np.array_equal(sample_mesh(m, n, 1, chunk=chunk), trimesh.sample.sample_surface(m, n, seed=1)[0])


def test_nearest_distances_are_the_exact_ones_up_to_the_near_bound():
    """Whatever the tree's build and the search order: scipy's default tree's distances up to
    NEAR_EXACT_M, and beyond it never less than the exact distance."""
    from scipy.spatial import cKDTree

    from monoprior.evaluation.mesh import NEAR_EXACT_M, nearest_distances

    rng = np.random.default_rng(0)
    p = rng.random((20_000, 3)) * [3.0, 3.0, 0.05]
    q = rng.random((30_000, 3)) * [3.2, 3.2, 0.4]
    d = nearest_distances(p, q, max_dist=1.0)
    exact = cKDTree(p).query(q)[0]
    near = exact <= NEAR_EXACT_M
    assert near.sum() > 1000 and (~near).sum() > 1000
    assert np.array_equal(d[near], exact[near]) and (d[~near] >= exact[~near] - 1e-12).all()
    assert nearest_distances(p, np.zeros((0, 3))).shape == (0,)
