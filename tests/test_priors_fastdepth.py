"""FastDepth: the torch port (weights read from the .tflite) against the TFLite runtime, on real frames."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from monoprior.geometry import K_33_to_44, camera_rays, invert_intrinsics
from monoprior.io.errors import InputError
from monoprior.io.images import read_color, read_depth
from monoprior.priors import get_prior

ICL_K = [[481.20, 0.0, 319.5], [0.0, 480.0, 239.5], [0.0, 0.0, 1.0]]
STEP = 0.0717  # metres per output step (checked exactly below)


def _img(path) -> torch.Tensor:
    return torch.from_numpy(read_color(path).copy()).permute(2, 0, 1)[None].float() / 255.0


def _K(K33) -> torch.Tensor:
    return K_33_to_44(torch.tensor(K33, dtype=torch.float32))[None]


@pytest.fixture(scope="module")
def priors(fastdepth_path):
    pytest.importorskip("ai_edge_litert")
    return get_prior("fastdepth", fastdepth_path), get_prior("fastdepth-tflite", fastdepth_path)


@pytest.fixture(scope="module")
def frames(shared_data):
    icl = shared_data / "icl_nuim" / "living_room_traj2" / "rgb"
    paths = [icl / "0.jpg", icl / "440.jpg", icl / "860.jpg",
             shared_data / "3dmatch" / "seq-01" / "frame-000116.color.png",
             shared_data / "scannet_sample" / "scans_test" / "scene0707_00" / "color" / "1.jpg"]
    return {p.parent.parent.name + "/" + p.name: _img(p) for p in paths if p.is_file()}


def _claimed_frames(shared_data):
    """The 62 real frames docs/priors.md and the README name: every 20th ICL-NUIM kt2 frame (45),
    the 5 3DMatch, 3 ScanNet, 5 Redwood and 4 Replica frames of ../shared/data."""
    icl = shared_data / "icl_nuim" / "living_room_traj2" / "rgb"
    paths = [icl / f"{i}.jpg" for i in range(0, 881, 20)]
    paths += sorted((shared_data / "3dmatch" / "seq-01").glob("*.color.png"))
    paths += sorted((shared_data / "scannet_sample" / "scans_test" / "scene0707_00" / "color").glob("*.jpg"))
    paths += sorted((shared_data / "redwood_rgbd" / "color").glob("*.jpg"))
    paths += sorted((shared_data / "replica" / "office0" / "results").glob("frame*.jpg"))
    return [p for p in paths if p.is_file()]


@pytest.mark.slow
def test_torch_port_is_bit_identical_to_tflite_runtime(priors, shared_data):
    """The claim of docs/priors.md and the README, checked as stated: on all 62 frames the torch
    port's uint8 output equals the TFLite runtime's (XNNPACK) exactly, 0 steps anywhere."""
    torch_prior, ref = priors
    assert torch_prior.out_scale == pytest.approx(ref.out_scale) and ref.out_scale == pytest.approx(STEP, abs=1e-4)
    paths = _claimed_frames(shared_data)
    if len(paths) != 62:
        pytest.skip(f"only {len(paths)} of the 62 frames of the claim are in ../shared/data")
    differing = {}
    for p in paths:
        img = _img(p)
        q_torch, q_ref = torch_prior.raw_output(img), ref.raw_output(img)
        assert q_torch.shape == q_ref.shape == (1, 1, 224, 224)
        assert q_ref.std() > 1.0  # a real depth map, not a constant
        n = int((q_torch != q_ref).sum())
        if n:
            differing[f"{p.parent.name}/{p.name}"] = (n, float((q_torch - q_ref).abs().max()))
    assert not differing, f"pixels differing (count, max steps) per frame: {differing}"


def test_batched_equals_single(priors, frames):
    torch_prior, _ = priors
    icl = [v for k, v in frames.items() if k.startswith("living_room_traj2")]
    batch = torch.cat(icl, 0)
    q_batch = torch_prior.raw_output(batch)
    for i, img in enumerate(icl):
        assert torch.equal(q_batch[i:i + 1], torch_prior.raw_output(img))


def test_prior_output_contract(priors, frames):
    torch_prior, ref = priors
    img = frames["living_room_traj2/440.jpg"]
    K = _K(ICL_K)
    out = torch_prior.predict(img, K)
    out_ref = ref.predict(img, K)
    assert out.depth_b1hw.shape == (1, 1, 480, 640) and out.normals_b3hw.shape == (1, 3, 480, 640)
    assert out.confidence_b2hw.shape == (1, 2, 480, 640) and not out.confidence_b2hw.any()
    valid = out.depth_b1hw > 0
    assert valid.float().mean() > 0.99
    assert 0.5 < float(out.depth_b1hw[valid].median()) < 6.0
    assert float((out.depth_b1hw - out_ref.depth_b1hw).abs().max()) <= STEP + 1e-5
    n = out.normals_b3hw
    norm = n.norm(dim=1, keepdim=True)
    assert torch.allclose(norm[valid], torch.ones_like(norm[valid]), atol=1e-4)
    rays = camera_rays(480, 640, invert_intrinsics(K))
    facing = ((n * rays).sum(1, keepdim=True) <= 1e-6)[valid]
    assert facing.float().mean() > 0.99


def test_metric_scale_on_icl(priors, icl_dir):
    """FastDepth is metric: AbsRel on ICL-NUIM frames (GT png / 5000, 0.5-10 m) is well below 0.5."""
    torch_prior, _ = priors
    K = _K(ICL_K)
    rels, ratios = [], []
    for f in (100, 300, 500, 700):
        img = _img(icl_dir / "rgb" / f"{f}.jpg")
        gt = torch.from_numpy(read_depth(icl_dir / "depth" / f"{f}.png", 5000.0))[None, None]
        d = torch_prior.predict(img, K).depth_b1hw
        m = torch.isfinite(gt) & (gt > 0.5) & (gt < 10) & (d > 0)
        rels.append(float(((d - gt).abs() / gt)[m].mean()))
        ratios.append(float((gt[m] / d[m]).median()))
    assert np.mean(rels) < 0.45, rels
    assert 0.5 < np.median(ratios) < 1.5, ratios


def test_float_graph_close_to_int8(fastdepth_path, frames):
    """The dequantised weights alone (plain float graph, no rounding) give nearly the same depth."""
    q = get_prior("fastdepth", fastdepth_path)
    f = get_prior("fastdepth", fastdepth_path, quantized=False)
    img = frames["living_room_traj2/0.jpg"]
    d = (q.raw_output(img) - f.raw_output(img)).abs()
    assert float(d.mean()) < 1.5 and float(d.flatten().quantile(0.99)) < 6


def test_bad_weights(tmp_path):
    with pytest.raises(InputError):
        get_prior("fastdepth", tmp_path / "nope.tflite")
    with pytest.raises(InputError):
        get_prior("fastdepth", None)
    bad = tmp_path / "bad.tflite"
    bad.write_bytes(b"\0" * 64)
    with pytest.raises(InputError):
        get_prior("fastdepth", bad)


def test_unsupported_graph_is_refused(mobilenet_tflite_path):
    """The int8 executor refuses graphs with operators it does not implement (MobileNetV2's MEAN...)."""
    from monoprior.io.tflite import read_tflite
    from monoprior.priors.tflite_graph import TFLiteQuantizedGraph

    with pytest.raises(InputError, match="not supported"):
        TFLiteQuantizedGraph(read_tflite(mobilenet_tflite_path))
