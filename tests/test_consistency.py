"""Multi-view consistency filtering (monoprior.fusion.consistency): exact synthetic depth is kept,
injected outliers are removed, the streaming filter equals the batch one with a bounded lag, and real
ICL-NUIM GT depth (its poses read through our convention) passes the check."""

from __future__ import annotations

import numpy as np
import pytest

from monoprior.fusion.consistency import (VIEW_CONFIDENCE_SIGMA, ConsistencyConfig, ConsistencyFilter, filter_depth_sequence,
                                         filter_depth_sequence_with_confidence, view_average_config)


@pytest.fixture(scope="module")
def synth_frames():
    """12 frames of the built-in synthetic sample (exact float32 depth, 160x120)."""
    from monoprior.synthetic import sample_sequence

    seq = sample_sequence()
    frames = []
    for k in range(0, 24, 2):
        r = seq.render(k)
        frames.append((f"f{k:02d}", r.depth.astype(np.float32), seq.K.copy(), seq.poses[k].copy()))
    return frames


def _valid(d):
    return np.isfinite(d) & (d > 0)


def test_exact_depth_is_kept_unchanged(synth_frames):
    out = filter_depth_sequence(synth_frames, ConsistencyConfig())
    assert [fid for fid, _ in out] == [f[0] for f in synth_frames]
    kept = []
    for (fid, d, _, _), (_, f) in zip(synth_frames, out):
        k = _valid(f)
        assert not (k & ~_valid(d)).any()  # nothing invented
        np.testing.assert_array_equal(f[k], d[k])  # kept depth untouched (average=False)
        kept.append(k.sum() / _valid(d).sum())
    # pixels that leave every neighbour's view can go; the bulk of a consistent scene stays
    assert min(kept) > 0.85 and np.mean(kept) > 0.93, kept


def _rot(axis, deg):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float)).as_matrix()


@pytest.mark.parametrize("shift", [None, (1, 0), (0, -1)])
def test_single_point_lands_on_the_analytic_pixel(shift):
    """One ref pixel, two rotated and translated neighbours whose only depth sits at the pixel the point
    projects to (computed here independently): kept; moved one pixel (or 10 % off) in one view: removed."""
    h, w = 48, 64
    K = np.array([[100.0, 0, 31.5], [0, 110.0, 23.5], [0, 0, 1]])
    T_ref = np.eye(4)
    T_ref[:3, :3] = _rot([0, 1, 0], 10)
    T_ref[:3, 3] = [0.3, -0.1, 0.2]
    u, v, d = 40, 20, 2.0
    P_w = T_ref[:3, :3] @ (d * np.linalg.inv(K) @ [u, v, 1.0]) + T_ref[:3, 3]
    ref = np.full((h, w), np.nan, np.float32)
    ref[v, u] = d
    frames = [("ref", ref, K, T_ref)]
    for k, (axis, deg, t) in enumerate((([0, 1, 0], 5, [0.5, 0.0, 0.3]), ([1, 0.2, 0], 4, [0.2, 0.15, -0.1]))):
        T = np.eye(4)
        T[:3, :3] = _rot(axis, deg)
        T[:3, 3] = t
        p = T[:3, :3].T @ (P_w - T[:3, 3])
        uu, vv = K[0, 0] * p[0] / p[2] + K[0, 2], K[1, 1] * p[1] / p[2] + K[1, 2]
        assert min(abs(uu % 1 - 0.5), abs(vv % 1 - 0.5)) > 0.05  # not on a pixel border
        iu, iv = int(round(uu)), int(round(vv))
        dn = np.zeros((h, w), np.float32)
        if k == 1 and shift is not None:
            iu, iv = iu + shift[0], iv + shift[1]
        assert 0 <= iu < w and 0 <= iv < h
        dn[iv, iu] = p[2]
        frames.append((f"n{k}", dn, K, T))
    cfg = ConsistencyConfig(rel_threshold=0.01, min_views=2, window=2)
    (_, out), = [x for x in filter_depth_sequence(frames, cfg) if x[0] == "ref"]
    assert _valid(out).sum() == (1 if shift is None else 0)
    if shift is None:
        frames[2][1][frames[2][1] > 0] *= 1.1
        (_, out), = [x for x in filter_depth_sequence(frames, cfg) if x[0] == "ref"]
        assert not _valid(out).any()


def test_injected_outliers_are_removed(synth_frames):
    rng = np.random.default_rng(0)
    noisy, masks = [], []
    for fid, d, K, T in synth_frames:
        m = _valid(d) & (rng.random(d.shape) < 0.05)
        d2 = d.copy()
        d2[m] *= rng.choice([0.75, 1.3], size=int(m.sum())).astype(np.float32)
        noisy.append((fid, d2, K, T))
        masks.append(m)
    out = filter_depth_sequence(noisy, ConsistencyConfig(rel_threshold=0.05, min_views=2, window=3))
    removed = np.concatenate([~_valid(f)[m] for (_, f), m in zip(out, masks)])
    clean_kept = np.concatenate([_valid(f)[_valid(d) & ~m] for (_, f), (_, d, _, _), m in zip(out, synth_frames, masks)])
    assert removed.mean() > 0.97, removed.mean()
    assert clean_kept.mean() > 0.9, clean_kept.mean()


def test_averaging_keeps_exact_depth_and_reduces_noise(synth_frames):
    exact = filter_depth_sequence(synth_frames, ConsistencyConfig(average=True))
    for (_, d, _, _), (_, f) in zip(synth_frames, exact):
        k = _valid(f)
        assert np.median(np.abs(f[k] / d[k] - 1)) < 2e-3
    rng = np.random.default_rng(2)
    noisy = [(fid, (d * (1 + 0.01 * rng.standard_normal(d.shape))).astype(np.float32), K, T) for fid, d, K, T in synth_frames]
    avg = filter_depth_sequence(noisy, ConsistencyConfig(average=True, rel_threshold=0.05))
    err_in = np.concatenate([np.abs(n[1] / d - 1)[_valid(d)] for n, (_, d, _, _) in zip(noisy, synth_frames)])
    err_out = np.concatenate([np.abs(f / d - 1)[_valid(f)] for (_, f), (_, d, _, _) in zip(avg, synth_frames)])
    assert np.median(err_out) < 0.7 * np.median(err_in)  # averaging ~7 views of independent 1 % noise


def test_view_averaging_is_dense_and_averages_only_agreeing_views(synth_frames):
    """The run's averaging (view_average_config): every valid pixel keeps a depth; a frame 10 % off is
    averaged with its exact neighbours (pulled towards them), one 50 % off is left as it is, and
    independent noise in every frame shrinks."""
    cfg = view_average_config(window=8)
    assert cfg.dense and cfg.average and cfg.min_views == 1 and cfg.rel_threshold == 0.3
    for factor, pulled in ((1.1, True), (1.5, False)):
        frames = [(fid, d * (factor if i == 5 else 1.0), K, T) for i, (fid, d, K, T) in enumerate(synth_frames)]
        out = dict(filter_depth_sequence(frames, cfg))
        d_in, d_out = frames[5][1], out[frames[5][0]]
        assert np.array_equal(_valid(d_out), _valid(d_in))  # dense: nothing removed, nothing invented
        r = np.median(d_out[_valid(d_in)] / synth_frames[5][1][_valid(d_in)])
        if pulled:  # mean of its own 1.1 and up to 8 exact views
            assert 1.0 < r < 1.04, r
        else:  # no neighbour within 30 %: its own depth
            assert r == pytest.approx(1.5, abs=1e-5)
    rng = np.random.default_rng(3)
    noisy = [(fid, (d * (1 + 0.05 * rng.standard_normal(d.shape))).astype(np.float32), K, T) for fid, d, K, T in synth_frames]
    avg = filter_depth_sequence(noisy, cfg)
    err_in = np.concatenate([np.abs(n[1] / d - 1)[_valid(d)] for n, (_, d, _, _) in zip(noisy, synth_frames)])
    err_out = np.concatenate([np.abs(f / d - 1)[_valid(d)] for (_, f), (_, d, _, _) in zip(avg, synth_frames)])
    assert np.isfinite(err_out).all() and np.median(err_out) < 0.6 * np.median(err_in)


def test_inverse_averaging_is_unbiased_under_a_per_frame_scale_error_symmetric_in_inverse_depth(synth_frames):
    """Pose jitter against a short baseline gives each keyframe a scale error that is symmetric in inverse
    depth (its disparity is off by a zero-mean amount): frames at depth / (1 +- 0.1) alternately. The
    arithmetic mean of their views puts the scene about 1 % too far, the geometric half that, the
    harmonic (``space="inverse"``) none; exact depth stays exact in every space."""
    shift = {}
    for space in ("depth", "log", "inverse"):
        frames = [(fid, d / (1 + (0.1 if i % 2 else -0.1)), K, T) for i, (fid, d, K, T) in enumerate(synth_frames)]
        out = filter_depth_sequence(frames, view_average_config(window=8, space=space))
        ratios = [np.median(f[_valid(f) & _valid(d)] / d[_valid(f) & _valid(d)]) for (_, f), (_, d, _, _) in zip(out, synth_frames)]
        shift[space] = float(np.mean(np.log(ratios)))
        exact = filter_depth_sequence(synth_frames, view_average_config(window=8, space=space))
        for (_, d, _, _), (_, f) in zip(synth_frames, exact):
            assert np.median(np.abs(f[_valid(f)] / d[_valid(f)] - 1)) < 2e-3
    assert shift["depth"] > 0.008 and 0.004 < shift["log"] < 0.007 and abs(shift["inverse"]) < 0.002, shift
    with pytest.raises(ValueError, match="average_space"):
        ConsistencyConfig(average=True, average_space="median").validate()


def _confidences(frames, cfg):
    """Each frame's view confidence, from the streaming filter; the batch form gives the same maps."""
    filt = ConsistencyFilter(cfg)
    for f in frames:
        filt.push(*f)
    filt.flush()
    batch = {fid: c for fid, _, c in filter_depth_sequence_with_confidence(frames, cfg) if c is not None}
    assert batch.keys() == filt.confidence.keys() and all(np.array_equal(batch[k], filt.confidence[k]) for k in batch)
    return filt.confidence


def test_view_confidence_counts_the_agreeing_views_and_falls_with_their_spread(synth_frames):
    """The view confidence (1 + n) / (1 + 2 window) / (1 + s / sigma): on exact frames every view that sees
    a pixel agrees with no spread, so it is (1 + n) / 17 with n at most the frame's neighbours; a patch made
    50 % too far in one frame agrees with none of them (1 / 17 there, exactly); a pixel without depth gets
    0; independent 5 % noise in every frame spreads the views and lowers it, the more the smaller sigma;
    a frame with no neighbour gets 1 / 17."""
    cfg = view_average_config(window=8)
    assert cfg.confidence_sigma == VIEW_CONFIDENCE_SIGMA
    frames = [list(f) for f in synth_frames]
    d5 = frames[5][1].copy()
    d5[10:30, 10:40] *= 1.5
    d5[60:70, 60:70] = 0.0
    frames[5][1] = d5
    conf = _confidences([tuple(f) for f in frames], cfg)
    c5, n5 = conf[frames[5][0]], 5 + 6  # frame 5 of 12: 5 neighbours before it, 6 after
    assert c5.shape == d5.shape and c5.dtype == np.float32
    assert np.all(c5[60:70, 60:70] == 0) and np.all(c5[d5 > 0] > 0)
    assert np.allclose(c5[10:30, 10:40], 1 / 17, atol=1e-6)
    rest = np.ones(d5.shape, bool)
    rest[10:30, 10:40] = rest[60:70, 60:70] = False
    assert c5.max() <= (1 + n5) / 17 + 1e-6 and np.median(c5[rest]) > 0.8 * (1 + n5) / 17
    exact = _confidences(synth_frames, cfg)
    rng = np.random.default_rng(4)
    noisy = [(fid, (d * (1 + 0.05 * rng.standard_normal(d.shape))).astype(np.float32), K, T) for fid, d, K, T in synth_frames]
    med = {s: np.median(_confidences(noisy, view_average_config(window=8, confidence_sigma=s))[frames[5][0]]) for s in (0.01, 0.05)}
    assert med[0.01] < med[0.05] < np.median(exact[frames[5][0]])
    alone = _confidences(synth_frames[:1], cfg)[synth_frames[0][0]]
    assert np.allclose(alone[_valid(synth_frames[0][1])], 1 / 17)
    assert not _confidences(synth_frames, ConsistencyConfig(average=True))  # not asked for: none kept
    with pytest.raises(ValueError, match="confidence_sigma"):
        ConsistencyConfig(average=True, confidence_sigma=0.0).validate()


@pytest.mark.parametrize("window", [1, 2, 4])
def test_streaming_equals_batch_with_bounded_lag(synth_frames, window):
    cfg = ConsistencyConfig(window=window, min_views=min(2, 2 * window))
    rng = np.random.default_rng(3)
    frames = [(fid, np.where(rng.random(d.shape) < 0.03, np.nan, d * np.float32(1.02) ** rng.integers(-3, 4)).astype(np.float32), K, T)
              for fid, d, K, T in synth_frames]
    filt = ConsistencyFilter(cfg)
    streamed = []
    for i, fr in enumerate(frames):
        got = filt.push(*fr)
        # exactly one frame leaves per push once the window is full: frame i - window
        assert [fid for fid, _ in got] == ([frames[i - window][0]] if i >= window else [])
        assert filt.held <= 2 * window + 1 and filt.pending == min(i + 1, window)
        streamed += got
    rest = filt.flush()
    assert [fid for fid, _ in rest] == [f[0] for f in frames[-window:]]
    streamed += rest
    batch = filter_depth_sequence(frames, cfg)
    assert [a[0] for a in streamed] == [b[0] for b in batch]
    for (_, a), (_, b) in zip(streamed, batch):
        np.testing.assert_array_equal(a, b)  # NaN where removed in both
    assert filt.held == 0 and filt.flush() == []


def test_confidence_threshold_and_edge_cases(synth_frames):
    fid, d, K, T = synth_frames[0]
    conf = np.zeros_like(d)
    conf[:, : d.shape[1] // 2] = 1.0
    f = ConsistencyFilter(ConsistencyConfig(confidence_threshold=0.5))
    f.push(fid, d, K, T, confidence_hw=conf)
    (out_id, out), = f.flush()  # a lone frame: nothing to check against, passed through ...
    assert out_id == fid
    assert _valid(out[:, : d.shape[1] // 2]).all() and not _valid(out[:, d.shape[1] // 2:]).any()  # ... but confidence applies
    zero = [(a, np.zeros_like(b), c, e) for a, b, c, e in synth_frames[:3]]
    assert all(not _valid(x).any() for _, x in filter_depth_sequence(zero))
    for bad in (dict(min_views=0), dict(window=0), dict(rel_threshold=0.0), dict(min_views=5, window=2)):
        with pytest.raises(ValueError):
            ConsistencyFilter(ConsistencyConfig(**bad))
    with pytest.raises(ValueError):
        ConsistencyFilter().push("x", d[None], K, T)


@pytest.mark.realdata
def test_icl_nuim_gt_depth_is_consistent(icl_dir):
    """Real GT depth of ICL-NUIM kt2 frames 10 apart (poses through the reader's left-handed fix) is kept;
    the same maps scaled by 1.15 in every other frame are not."""
    from monoprior.evaluation.protocol import scale_K
    from monoprior.geometry import resize_nearest
    from monoprior.io.readers import read_sequence

    seq = read_sequence(icl_dir, start=100, stride=10, max_frames=7)
    frames = []
    for rec in seq.records:
        gt = seq.load_depth(rec)
        frames.append((rec.frame_id, resize_nearest(gt, (120, 160)), scale_K(rec.K_color, (640, 480), (160, 120)), rec.world_T_cam))
    for cfg, least in ((ConsistencyConfig(min_views=2), 0.9), (ConsistencyConfig(), 0.8)):  # default k = 3 needs more overlap
        out = filter_depth_sequence(frames, cfg)
        kept = [_valid(f).sum() / _valid(fr[1]).sum() for fr, (_, f) in zip(frames, out)]
        assert np.mean(kept) > least, (cfg, kept)
    bad = [(a, b * (np.float32(1.15) if i % 2 else np.float32(1.0)), c, e) for i, (a, b, c, e) in enumerate(frames)]
    out = filter_depth_sequence(bad, ConsistencyConfig(min_views=3))
    kept_bad = [_valid(f).sum() / _valid(fr[1]).sum() for fr, (_, f) in zip(bad, out)]
    assert np.mean(kept_bad[1:-1]) < 0.3, kept_bad


def _plane_depth(K, world_T_cam, shape, n_w, d_w):
    """Depth (z) of the world plane n . X = d seen from world_T_cam (NaN where behind or parallel)."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(h * w)])  # z = 1 in the camera
    R, t = world_T_cam[:3, :3], world_T_cam[:3, 3]
    denom = np.asarray(n_w) @ (R @ rays)
    z = (d_w - np.asarray(n_w) @ t) / np.where(np.abs(denom) > 1e-9, denom, np.nan)
    return np.where(z > 0, z, np.nan).reshape(h, w).astype(np.float32)


def _plane_views(n=9, depth=2.0, wrong=1.5, hw=(96, 128)):
    """Cameras sliding sideways (8 cm apart) in front of a textured wall z = depth (world = first
    camera); per view: true depth, the depth of a wrong plane z = wrong (consistent in every view:
    1.3 px of parallax error per step) and the image (the wall's texture, an analytic sum of
    sinusoids 5-13 cm long, 2.6-6.3 px)."""
    h, w = hw
    K = np.array([[100.0, 0, (w - 1) / 2], [0, 100.0, (h - 1) / 2], [0, 0, 1]])
    rng = np.random.default_rng(3)
    freq = rng.uniform(50, 120, size=(8, 1)) * np.stack([np.cos(a := rng.uniform(0, np.pi, 8)), np.sin(a)], 1)
    phase = rng.uniform(0, 2 * np.pi, 8)
    views = []
    for i in range(n):
        T = np.eye(4)
        T[:3, 3] = [0.08 * i, 0.02 * (i % 3), 0.0]
        d_true = _plane_depth(K, T, hw, [0, 0, 1], depth)
        d_wrong = _plane_depth(K, T, hw, [0, 0, 1], wrong)
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        X = T[0, 3] + (u - K[0, 2]) / K[0, 0] * d_true
        Y = T[1, 3] + (v - K[1, 2]) / K[1, 1] * d_true
        tex = 0.5 + 0.05 * np.sin(X[..., None] * freq[:, 0] + Y[..., None] * freq[:, 1] + phase).sum(-1)
        img = np.clip(tex * 255, 0, 255).astype(np.uint8)
        views.append((f"v{i}", d_true, d_wrong, K, T, img))
    return views


def test_photometric_check_drops_consistent_depth_that_no_texture_confirms():
    """A wrong surface that every view agrees on (a plane 25 % in front of the textured wall) passes
    the depth test; warped through it the images disagree, so the photometric check drops it, while
    the true depth stays; a blank image confirms nothing."""
    views = _plane_views()
    true = [(f, dt, K, T, None, im) for f, dt, dw, K, T, im in views]
    wrong = [(f, dw, K, T, None, im) for f, dt, dw, K, T, im in views]
    blank = [(f, dt, K, T, None, np.full_like(im, 128)) for f, dt, dw, K, T, im in views]
    geo = ConsistencyConfig(rel_threshold=0.05, min_views=2, window=3)
    photo = ConsistencyConfig(rel_threshold=0.05, min_views=2, window=3, photometric_threshold=0.5, min_texture=0.02)

    def kept(frames, cfg):
        out = filter_depth_sequence(frames, cfg)
        return sum(_valid(f).sum() for _, f in out) / sum(_valid(fr[1]).sum() for fr in frames)

    assert kept(wrong, geo) > 0.8 and kept(true, geo) > 0.8  # the depth test alone cannot tell
    assert kept(true, photo) > 0.8 * kept(true, geo)
    assert kept(wrong, photo) < 0.1
    assert kept(blank, photo) == 0.0
    with pytest.raises(ValueError, match="photometric_window"):
        ConsistencyConfig(photometric_threshold=0.5, photometric_window=4).validate()
