"""The published-protocol depth rows (issue 13.1): every valid GT pixel is scored, a hole costs the
nearest predicted value instead of being dropped, the prediction and the prior are scored on the same
pixels, coverage has its own column, masked depth has its own rows."""

from __future__ import annotations

import numpy as np
import pytest

from monoprior.evaluation.protocol import EMPTY_FILL_M, FrameEvaluator, fill_holes_nearest
from monoprior.evaluation.tables import PUBLISHED_DEPTH, results_markdown


def _gt():
    gt = np.full((40, 60), 2.0, np.float32)
    gt[:, 30:] = 4.0
    gt[:4] = 0.3  # below the protocol's 0.5 m: not valid GT, scored by no row
    return gt


def test_a_hole_is_scored_with_the_nearest_value_not_dropped():
    gt = _gt()
    pred = np.zeros((40, 60), np.uint16)
    pred[:, :30] = 2000  # exact on the left half; a hole over the whole right half
    ev = FrameEvaluator("s", with_prior=True)
    ev.add("f", pred, gt, prior_mm=np.full((40, 60), 3000, np.uint16))
    r = ev.results()
    p, q = r["depth"]["prediction"], r["depth"]["prior"]
    # the old protocol dropped the hole and reported a perfect 0.0 on the left half alone
    assert p["abs_rel"] == pytest.approx(0.25)  # right half filled with 2 m against 4 m: 0.5, over half the pixels
    assert p["delta_125"] == pytest.approx(50.0)
    assert p["coverage"] == pytest.approx(50.0) and q["coverage"] == pytest.approx(100.0)
    assert q["abs_rel"] == pytest.approx((0.5 + 0.25) / 2)  # the prior on the same (all valid GT) pixels
    assert r["prediction_coverage"] == pytest.approx(0.5)


def test_both_rows_are_scored_on_the_same_pixels():
    """Holes in different places change each map's coverage, never the pixel set it is scored on:
    a map whose holes sit where its nearest neighbour is right scores as if it had no hole."""
    gt = _gt()
    full = np.where(gt > 3, 4000, 2000).astype(np.uint16)
    a, b = full.copy(), full.copy()
    a[10:20, 5:15] = 0
    b[25:35, 40:55] = 0
    ev = FrameEvaluator("s")
    ev.add("f", a, gt, prior_mm=b)
    r = ev.results()
    assert r["depth"]["prediction"]["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert r["depth"]["prior"]["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert r["depth"]["prediction"]["coverage"] < 100 and r["depth"]["prior"]["coverage"] < 100


def test_an_empty_map_is_a_constant_guess():
    gt = _gt()
    ev = FrameEvaluator("s", with_prior=False)
    ev.add("f", np.zeros((40, 60), np.uint16), gt)
    p = ev.results()["depth"]["prediction"]
    valid = gt[gt > 0.5]
    assert p["abs_rel"] == pytest.approx(float(np.mean(np.abs(EMPTY_FILL_M - valid) / valid)))
    assert p["coverage"] == 0.0


def test_masked_depth_has_its_own_rows_on_its_own_pixels():
    gt = _gt()
    pred = np.where(gt > 3, 4000, 2000).astype(np.uint16)
    masked = pred.copy()
    masked[:, 30:] = 0
    masked[:, :30] = 2200  # 10 % too far where it kept a value
    ev = FrameEvaluator("s", with_prior=False)
    ev.add("f", pred, gt, masked={"prediction_filtered": masked})
    r = ev.results()
    assert set(r["depth"]) == {"prediction"} and set(r["depth_masked"]) == {"prediction_filtered"}
    m = r["depth_masked"]["prediction_filtered"]
    assert m["abs_rel"] == pytest.approx(0.1, rel=1e-5) and m["coverage"] == pytest.approx(50.0)
    md = results_markdown({"dataset": "scannet", "depth": r["depth"], "depth_masked": r["depth_masked"],
                           "protocol": r["protocol"]})
    assert "Coverage" in md and "Masked depth" in md
    published = [line for line in md.splitlines() if line.startswith(f"| {PUBLISHED_DEPTH['scannet'][0]['method']} ")]
    assert published and published[0].rstrip(" |").endswith("–")  # published rows do not report coverage


def test_fill_holes_nearest():
    a = np.array([[0, 5, 0, 0, 9]], np.uint16)
    assert fill_holes_nearest(a).tolist() == [[5, 5, 5, 9, 9]]
    assert fill_holes_nearest(np.zeros((2, 2), np.uint16)).tolist() == [[1000, 1000], [1000, 1000]]


# --- GT depth in its own camera (ScanNet's K_depth): the prediction is sampled through the intrinsics

def _write_scannet_like(root, n: int = 3):
    """A ScanNet SensReader export of the tests' box room: colour 160x120 with K_color, depth 80x60
    from the same optical centre with its own K_depth (a wider field of view, shifted centre)."""
    from test_readers_helpers import depth_u16, render_color, render_depth, save_png, trajectory

    Kc = np.array([[128.0, 0.0, 79.5], [0.0, 124.0, 59.5], [0.0, 0.0, 1.0]])
    Kd = np.array([[60.0, 0.0, 42.0], [0.0, 58.0, 27.0], [0.0, 0.0, 1.0]])
    (root / "intrinsic").mkdir(parents=True)
    for name, K in (("color", Kc), ("depth", Kd)):
        K44 = np.eye(4)
        K44[:3, :3] = K
        np.savetxt(root / "intrinsic" / f"intrinsic_{name}.txt", K44)
    poses = trajectory(n)
    for i, T in enumerate(poses):
        save_png(root / "color" / f"{i}.png", render_color(T, Kc, 160, 120))
        save_png(root / "depth" / f"{i}.png", depth_u16(render_depth(T, Kd, 80, 60), 1000.0))
        (root / "pose").mkdir(exist_ok=True)
        np.savetxt(root / "pose" / f"{i}.txt", T)
    return Kc, Kd, poses


def test_gt_in_another_camera_is_sampled_through_the_intrinsics(tmp_path):
    """The true depth of the colour camera, written as the prediction, scores ~0 against GT taken by
    a depth camera with other intrinsics; the old nearest resize onto the GT's grid does not."""
    import warnings

    from test_readers_helpers import depth_u16, render_depth

    from monoprior.evaluation.protocol import evaluate_outputs, frame_cameras
    from monoprior.io.images import write_mm_png
    from monoprior.io.readers import read_sequence

    scan = tmp_path / "scene0000_00"
    Kc, Kd, poses = _write_scannet_like(scan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        seq = read_sequence(scan, format="scannet")
    assert seq.records[0].K_depth is not None
    pred_dir = tmp_path / "pred"
    preds = {}
    for rec, T in zip(seq.records, poses):
        preds[rec.frame_id] = depth_u16(render_depth(T, Kc, 160, 120), 1000.0)
        write_mm_png(pred_dir / "depth" / f"{rec.frame_id}.png", preds[rec.frame_id])
    res = evaluate_outputs(str(scan), str(pred_dir), format="scannet")
    assert res["num_frames"] == len(poses)
    assert res["depth"]["prediction"]["abs_rel"] < 0.005
    assert res["depth"]["prediction"]["delta_125"] > 99.5
    # the depth camera sees a little beyond the colour image on one side: not scored, counted
    assert res["gt_pixels_outside_prediction"] > 0
    old, new = FrameEvaluator("s", with_prior=False), FrameEvaluator("s", with_prior=False)
    for rec in seq.records:
        gt = seq.load_depth(rec)
        old.add(rec.frame_id, preds[rec.frame_id], gt)  # the nearest resize the evaluator did before
        pK, gK = frame_cameras(rec, preds[rec.frame_id].shape, gt.shape)
        new.add(rec.frame_id, preds[rec.frame_id], gt, pred_K_33=pK, gt_K_33=gK)
    assert old.results()["depth"]["prediction"]["abs_rel"] > 0.03  # 0.055 here, against 0.002
    assert new.results()["depth"]["prediction"]["abs_rel"] == pytest.approx(res["depth"]["prediction"]["abs_rel"])


def test_one_camera_at_two_sizes_is_the_nearest_resize():
    """Intrinsics that only rescale (K_depth None, or the colour K at the GT's size) give exactly the
    figures of the plain nearest resize, and nothing is outside."""
    from monoprior.evaluation.protocol import scale_K

    gt = _gt()
    rng = np.random.default_rng(0)
    pred = rng.integers(500, 6000, size=(120, 90)).astype(np.uint16)
    pred[5:20, 10:30] = 0
    prior = rng.integers(500, 6000, size=(120, 90)).astype(np.uint16)
    Kp = np.array([[100.0, 0.0, 44.5], [0.0, 100.0, 59.5], [0.0, 0.0, 1.0]])
    a, b = FrameEvaluator("s"), FrameEvaluator("s")
    a.add("f", pred, gt, prior)
    b.add("f", pred, gt, prior, pred_K_33=Kp, gt_K_33=scale_K(Kp, (90, 120), (60, 40)))
    ra, rb = a.results(), b.results()
    assert ra["depth"] == rb["depth"] and rb["gt_pixels_outside_prediction"] == 0
