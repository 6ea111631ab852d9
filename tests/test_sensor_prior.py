"""``--prior sensor`` (monoprior.priors.sensor): the capture's own depth as the network's prior,
resampled through the two cameras, and the checkerboard held out from it that an honest score uses."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_run import _run

from monoprior.io.errors import InputError
from monoprior.priors import get_prior
from monoprior.priors.sensor import SensorPrior, holdout_mask_hw, resample_depth


def _K(f, cx, cy):
    return np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])


def test_resample_through_the_cameras():
    d = np.arange(12, dtype=np.float32).reshape(3, 4) + 1
    np.testing.assert_array_equal(resample_depth(d, _K(2, 1.5, 1), _K(2, 1.5, 1), (3, 4)), d)  # same camera
    # the same camera at twice the size: each depth pixel covers 2x2 output pixels
    up = resample_depth(d, _K(2, 1.5, 1.0), _K(4, 3.5, 2.5), (6, 8))
    assert up[0, 0] == d[0, 0] and up[5, 7] == d[2, 3] and up[2, 2] == d[1, 1]
    d[1, 1] = np.nan
    out = resample_depth(d, _K(2, 1.5, 1), _K(2, 2.5, 1), (3, 4))  # shifted: the left column falls outside
    assert out[1, 2] == 0 and (out[:, 0] == 0).all()


def test_holdout_is_half_and_the_same_directions_at_any_resolution():
    K = _K(500, 319.5, 239.5)
    m = holdout_mask_hw(K, (480, 640), 0.1)
    assert 0.4 < m.mean() < 0.6
    small = holdout_mask_hw(_K(125, 79.5, 59.5), (120, 160), 0.1)  # the same camera at a quarter of the size
    # a small pixel's centre lies between large pixels 4i+1 and 4i+2: where those agree, so does it
    a, b = m[1::4, 1::4], m[2::4, 2::4]
    sure = a == b
    assert sure.mean() > 0.9 and (small[sure] == a[sure]).mean() > 0.999  # (a centre exactly on a cell edge may round either way)


def test_sensor_prior_maps_and_holdout():
    K44 = torch.eye(4)[None].clone()
    K44[0, :3, :3] = torch.as_tensor(_K(50, 31.5, 23.5))
    depth = np.full((48, 64), 2.0, np.float32)
    prior = SensorPrior({"a": (depth, _K(50, 31.5, 23.5))}.get)
    out = prior.predict(torch.zeros(1, 3, 48, 64), K44, frame_ids=["a"])
    assert torch.allclose(out.depth_b1hw, torch.tensor(2.0))
    n = out.normals_b3hw[0, :, 24, 32]
    assert n[2] < -0.99  # a fronto-parallel wall faces the camera
    assert not prior.predict(torch.zeros(1, 3, 48, 64), K44, frame_ids=["missing"]).depth_b1hw.any()
    held = SensorPrior({"a": (depth, _K(50, 31.5, 23.5))}.get, holdout_cell=0.2)
    d = held.predict(torch.zeros(1, 3, 48, 64), K44, frame_ids=["a"]).depth_b1hw[0, 0].numpy()
    mask = holdout_mask_hw(_K(50, 31.5, 23.5), (48, 64), 0.2)
    assert (d[mask] == 0).all() and (d[~mask] == 2.0).all()
    assert held.cache_key != prior.cache_key
    with pytest.raises(ValueError, match="frame_ids"):
        prior.predict(torch.zeros(1, 3, 48, 64), K44)
    with pytest.raises(ValueError, match="built by the run"):
        get_prior("sensor")


def test_run_with_the_sensor_prior_scores_only_the_withheld_pixels(sample_dir, tmp_path):
    full, held = tmp_path / "full", tmp_path / "held"
    _run(sample_dir, full, prior="sensor", max_frames=8)
    _run(sample_dir, held, prior="sensor", sensor_holdout=0.1, max_frames=8)
    mf, mh = (json.loads((p / "metrics.json").read_text()) for p in (full, held))
    # given every pixel, the prior row is the GT itself; withheld, it is the nearest given value
    assert mf["depth"]["prior"]["abs_rel"] < 1e-2 < mh["depth"]["prior"]["abs_rel"]
    assert "not an accuracy" in (full / "report.html").read_text()
    assert "withheld" in (held / "report.html").read_text()
    # the written prior has no depth on the withheld cells
    from monoprior.io.images import read_mm_png

    fid = json.loads((held / "frames.json").read_text())["frames"][0]["frame_id"]
    p = read_mm_png(held / "prior" / f"{fid}.png")
    assert 0.3 < (p == 0).mean() < 0.7


def test_sensor_prior_needs_depth_and_holdout_needs_the_sensor(tmp_path, sample_dir):
    import shutil

    no_depth = tmp_path / "seq"
    shutil.copytree(sample_dir, no_depth)
    shutil.rmtree(no_depth / "depth")
    with pytest.raises(InputError, match="has none"):
        _run(no_depth, tmp_path / "o", prior="sensor", max_frames=4)
    with pytest.raises(InputError, match="needs --prior sensor"):
        _run(sample_dir, tmp_path / "o2", sensor_holdout=0.1, max_frames=4)
