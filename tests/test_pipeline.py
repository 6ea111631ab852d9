"""The pipeline layer (monoprior.pipeline): the threaded run writes the serial path's bytes, errors in
a background stage reach the caller, the source selects as the estimator does, the --filter seam
works with a filter that emits late, and the timing record adds up."""

from __future__ import annotations

import ast
import html
import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from monoprior.pipeline import OnlineConfig, OnlineSelector
from test_run import N_FRAMES, TINY, _run

PKG = Path(__file__).resolve().parents[1] / "src" / "monoprior"
TIMING_KEYS = ("timings", "summary")


@pytest.fixture(scope="module")
def threaded_and_serial(sample_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("pipe")
    return _run(sample_dir, root / "threaded"), _run(sample_dir, root / "serial", serial=True), root


def _files(out: Path) -> dict:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.suffix in (".png", ".ply")}


def _no_timing(obj):
    if isinstance(obj, dict):
        return {k: _no_timing(v) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, list):
        return [_no_timing(v) for v in obj]
    return obj


def test_threaded_run_writes_the_serial_paths_bytes(threaded_and_serial):
    a, b, root = threaded_and_serial
    fa, fb = _files(root / "threaded"), _files(root / "serial")
    assert len([k for k in fa if k.startswith("depth/")]) == N_FRAMES - 1 and "mesh.ply" in fa
    assert sorted(fa) == sorted(fb)
    assert [k for k in fa if fa[k] != fb[k]] == []
    ma, mb = (json.loads((root / d / "metrics.json").read_text()) for d in ("threaded", "serial"))
    assert ma == mb
    ja, jb = (json.loads((root / d / "frames.json").read_text()) for d in ("threaded", "serial"))
    assert _no_timing(ja) == _no_timing(jb)
    assert a.frames_predicted == b.frames_predicted == N_FRAMES - 1


def test_timing_record_adds_up(threaded_and_serial):
    a, _, root = threaded_and_serial
    doc = json.loads((root / "threaded" / "frames.json").read_text())
    s = doc["summary"]
    crit, work = s["critical_path_s"], s["work_s"]
    # the critical path per computed frame sums to (a little less than) the wall time per frame: model
    # loading and the report are outside it
    assert 0.5 * s["seconds_per_computed_frame"] < sum(crit.values()) <= s["seconds_per_computed_frame"]
    assert {"load", "prior", "model"} <= set(crit) and {"write", "fusion", "metrics"} <= set(work)
    assert not {"write", "fusion", "metrics"} & set(crit)  # off the critical path in the threaded run
    assert a.timings == pytest.approx(crit)
    for e in doc["frames"]:
        assert {"load", "prior", "model", "write", "fusion", "metrics"} <= set(e["timings"])
    html = (root / "threaded" / "report.html").read_text()
    assert "critical path" in html and "work wall, any thread" in html and "work CPU" in html
    assert set(s["cpu_s"]) >= {"load", "write", "fusion", "metrics"} and s["frame_interval_median_s"] > 0


def test_background_error_reaches_the_caller(sample_dir, tmp_path, monkeypatch):
    from monoprior.pipeline import sinks

    def broken(self, r):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(sinks.DepthWriter, "put", broken)
    with pytest.raises(RuntimeError, match="disk on fire"):
        _run(sample_dir, tmp_path / "out", max_frames=6)


def test_source_selects_as_the_estimator_does(icl_dir):
    """The frame source's selector (run ahead, in the reader thread) makes the estimator's decisions."""
    from monoprior.io.readers import read_sequence
    from monoprior.pipeline.source import FrameSource
    from monoprior.pipeline.online import OnlineDepthEstimator
    from monoprior.model import MPFModel

    seq = read_sequence(icl_dir, max_frames=240)
    est = OnlineDepthEstimator(MPFModel(TINY), prior=None, config=OnlineConfig(frames="keyframes"))
    expected = [est.select(i, r.world_T_cam) for i, r in enumerate(seq.records)]
    src = FrameSource(seq, OnlineSelector(OnlineConfig(frames="keyframes"), TINY.num_sources), lambda im, K: None, prefetch=3)
    got = [(f.selection.sources, f.selection.is_keyframe) for f in src]
    assert got == expected and sum(s is not None for s, _ in got) > 10


def test_source_decodes_only_the_frames_a_tuple_uses(icl_dir):
    """Lazy decoding: a keyframe run decodes the predicted frames, the buffer's keyframes and the
    pads, not the whole video, and every frame of every tuple reaches the consumer with the pixels
    an eager reader gives."""
    from monoprior.io.readers import read_sequence
    from monoprior.pipeline.source import FrameSource

    seq = read_sequence(icl_dir, max_frames=120)
    prep = lambda im, K: int(im.astype(np.int64).sum())  # noqa: E731 - a checksum of the decoded pixels
    src = FrameSource(seq, OnlineSelector(OnlineConfig(frames="keyframes"), TINY.num_sources), prep, prefetch=2)
    held, n_pred = {}, 0
    for f in src:
        held.update(f.late)
        if f.prepared is not None:
            held[f.index] = f.prepared
        if f.predicted:
            n_pred += 1
            for j in [f.index, *f.selection.sources]:
                assert held[j] == prep(seq.load_color(seq.records[j]), None), j
    assert n_pred >= 5 and src.decoded < len(seq) / 2, (n_pred, src.decoded)


def test_source_takes_back_a_bad_keyframe_and_replaces_a_bad_pad(icl_dir):
    """A frame that fails to decode after a good header: as a keyframe it is skipped and selection
    goes on as without it; as a late pad it is reported once and replaced by repeats."""
    from monoprior.io.errors import InputError
    from monoprior.io.readers import read_sequence
    from monoprior.pipeline.source import FrameSource

    seq = read_sequence(icl_dir, max_frames=120)

    def frames(bad: set, drop: set = frozenset()):
        s = seq.subset([i for i in range(len(seq)) if i not in drop])
        ids = {seq.records[i].frame_id for i in bad}
        load = s.load_color

        def failing(rec):
            if rec.frame_id in ids:
                raise InputError(rec.color_path, "damaged pixels")
            return load(rec)

        s.load_color = failing
        src = FrameSource(s, OnlineSelector(OnlineConfig(frames="keyframes"), TINY.num_sources), lambda im, K: None, prefetch=0)
        return [(f.record.frame_id, f.skip_reason, f.source_errors,
                 [s.records[j].frame_id for j in f.selection.sources] if f.predicted else None) for f in src]

    ref = frames(set())
    kf = [i for i, r in enumerate(ref) if r[3] is not None][2]
    got = frames({kf})
    assert got[kf][1] == f"{seq.records[kf].color_path}: damaged pixels"
    assert [r for i, r in enumerate(got) if i != kf] == frames(set(), drop={kf})
    preds = {r[0] for r in ref if r[3] is not None} | {ref[0][0]}
    pads = [fid for r in ref if r[3] for fid in r[3] if fid not in preds]
    assert pads, "no padded tuple in this part"
    pad = next(i for i, r in enumerate(ref) if r[0] == pads[0])
    got = frames({pad})
    errs = [e for r in got for e in r[2]]
    assert errs == [(pads[0], f"{seq.records[pad].color_path}: damaged pixels")]
    assert all(pads[0] not in (r[3] or []) and (r[3] is None or len(r[3]) == TINY.num_sources) for r in got)
    assert [(r[0], r[1]) for r in got] == [(r[0], r[1]) for r in ref]


def test_keyframe_run_is_the_same_with_eager_decoding(icl_dir, tmp_path, monkeypatch):
    """The lazy source changes only what is decoded: the outputs equal those of decoding every frame."""
    import monoprior.io.readers as readers

    a = _run(icl_dir, tmp_path / "lazy", frames="keyframes", max_frames=60, fuse=False)
    real = readers.read_sequence

    def eager(*args, **kw):
        s = real(*args, **kw)
        s.probe_color = None
        return s

    monkeypatch.setattr(readers, "read_sequence", eager)
    b = _run(icl_dir, tmp_path / "eager", frames="keyframes", max_frames=60, fuse=False)
    assert a.frames_predicted == b.frames_predicted >= 3
    assert _files(tmp_path / "lazy") == _files(tmp_path / "eager")
    m = json.loads((tmp_path / "lazy" / "metrics.json").read_text())
    assert "cost_volume" not in m  # opt-in (--cost-volume-metrics)


def test_keyframe_run_resumes_to_the_same_bytes_with_late_pads(icl_dir, tmp_path):
    """Keyframes with padded tuples: a resumed frame skips its late pads, so the next computed frame
    decodes them; the resumed run writes the uninterrupted run's bytes."""
    import shutil

    ref = tmp_path / "ref"
    _run(icl_dir, ref, frames="keyframes", max_frames=60, fuse=False)
    ids = [e["frame_id"] for e in json.loads((ref / "frames.json").read_text())["frames"]]
    assert len(ids) >= 3
    res = tmp_path / "res"
    shutil.copytree(ref, res)
    for fid in ids[1:]:  # only the first predicted frame survives the "kill"
        for sub in ("depth", "prior"):
            (res / sub / f"{fid}.png").unlink()
    s = _run(icl_dir, res, frames="keyframes", max_frames=60, fuse=False, resume=True)
    assert s.frames_resumed == 1
    assert _files(ref) == _files(res)


def test_filter_min_confidence_drops_every_pixel_below_the_view_confidence(sample_dir, tmp_path):
    """--filter-min-confidence C (0.15: the sample gives few keyframes, hence few views to agree):
    depth_filtered/ (what is fused) keeps no pixel whose view confidence is below C,
    keeps fewer than without it, and a run that does not average over views is refused in one line naming
    the option."""
    from monoprior.io.errors import InputError
    from monoprior.io.images import read_confidence_png, read_mm_png

    off = {"estimator.hybrid.far_weights": None}
    a, b = tmp_path / "plain", tmp_path / "gated"
    kw = dict(model="hybrid", frames="keyframes", max_frames=40, weights=None, network=None, filter=True, **off)
    _run(sample_dir, a, **kw)
    _run(sample_dir, b, filter_min_confidence=0.15, **kw)
    ids = [e["frame_id"] for e in json.loads((b / "frames.json").read_text())["frames"]]
    kept = {"plain": 0, "gated": 0}
    low = 0
    for i in ids:
        conf = read_confidence_png(b / "confidence" / f"{i}.png")
        filt = read_mm_png(b / "depth_filtered" / f"{i}.png")
        # both maps are the fusion grid's cells upsampled alike: compared pixel by pixel (up to the PNG's 8 bits)
        assert conf.shape == filt.shape and not ((filt > 0) & (conf < 0.15 - 0.5 / 255)).any()
        low += int((conf < 0.15).sum())
        kept["gated"] += int((filt > 0).sum())
        kept["plain"] += int((read_mm_png(a / "depth_filtered" / f"{i}.png") > 0).sum())
    assert low > 0 and 0 < kept["gated"] < kept["plain"]
    with pytest.raises(InputError, match="filter.min-confidence"):
        _run(sample_dir, tmp_path / "c", filter_min_confidence=0.3, view_window=0, **kw)


def test_fuse_geometric_writes_both_and_fuses_the_plane_sweep_first(sample_dir, tmp_path):
    """--fuse-geometric: the plane sweep's depth is written beside the network's, the filtered map
    takes each pixel from one of the two as written (the plane sweep where its filter keeps it), the
    serial path and a resumed run write the same bytes."""
    import shutil

    from PIL import Image

    from monoprior.io.errors import InputError

    a = _run(sample_dir, tmp_path / "a", mesh_from="both")
    b = _run(sample_dir, tmp_path / "b", mesh_from="both", serial=True)
    assert a.frames_predicted == b.frames_predicted >= 5 and _files(tmp_path / "a") == _files(tmp_path / "b")
    out = tmp_path / "a"
    ids = [e["frame_id"] for e in json.loads((out / "frames.json").read_text())["frames"]]
    from_aux = 0
    for fid in ids:
        net, geo, filt = (np.asarray(Image.open(out / d / f"{fid}.png")) for d in ("depth", "depth_geometric", "depth_filtered"))
        assert net.shape == geo.shape == filt.shape
        assert ((filt == 0) | (filt == geo) | (filt == net)).all()
        from_aux += int(((filt == geo) & (filt != net) & (filt > 0)).sum())
    assert from_aux > 0
    fp = json.loads((out / "run.json").read_text())["fingerprint"]
    assert fp["mesh_from"] == "both"
    assert (fp["filter_config"]["window"], fp["geometric_filter_config"]["window"]) == (3, 2)  # each estimator's defaults
    res = tmp_path / "res"
    shutil.copytree(out, res)
    for fid in ids[len(ids) // 2:]:
        (res / "depth_single" / f"{fid}.png").unlink()  # each frame's own map: the resume record
    (res / "depth_geometric" / f"{ids[1]}.png").unlink()  # a lost plane-sweep map is recomputed too
    s = _run(sample_dir, res, mesh_from="both", resume=True)
    assert s.frames_resumed == len(ids) // 2 - 1 and _files(res) == _files(out)
    with pytest.raises(InputError, match="--model geometric"):
        _run(sample_dir, tmp_path / "c", mesh_from="both", model="geometric", weights=None, network=None)


def test_hybrid_fuse_geometric_fuses_its_own_plane_sweep_as_model_geometric_predicts_it(sample_dir, tmp_path):
    """The hybrid's --fuse-geometric stream is its own plane sweep, holes filled from the prior: the
    same depth maps as a --model geometric run with the same prior (the sweep is not run twice)."""
    from PIL import Image

    from monoprior.model.geometric import GeometricConfig

    from monoprior.evaluation.weights_registry import resolve_prior_weights

    prior = dict(prior="learned", prior_weights=str(resolve_prior_weights("learned-prior-lite")), fuse=False)
    h = tmp_path / "h"
    _run(sample_dir, h, mesh_from="both", model="hybrid", **prior)
    g = tmp_path / "g"
    _run(sample_dir, g, model="geometric", weights=None, **prior,
         geometric=GeometricConfig(image_width=TINY.image_width, image_height=TINY.image_height, num_sources=TINY.num_sources))
    ids = [e["frame_id"] for e in json.loads((h / "frames.json").read_text())["frames"]]
    assert ids == [e["frame_id"] for e in json.loads((g / "frames.json").read_text())["frames"]] and len(ids) >= 3
    for fid in ids:
        a, b = (np.asarray(Image.open(d / f"{fid}.png")).astype(np.int32) for d in (h / "depth_geometric", g / "depth_single"))
        assert np.abs(a - b).max() <= 1 and (a > 0).mean() > 0.5  # 1 mm: float rounding between the two graphs
    fp = json.loads((h / "run.json").read_text())["fingerprint"]
    assert fp["mesh_from"] == "both" and fp["model"] == "hybrid" and fp["mesh_from"] != "sweep"
    # --mesh-from sweep: the fused (filtered) map is the sweep's filtered depth alone, 0 in its holes
    o = tmp_path / "o"
    _run(sample_dir, o, mesh_from="sweep", model="hybrid", **prior)
    assert json.loads((o / "run.json").read_text())["fingerprint"]["mesh_from"] == "sweep"
    kept = holes = 0
    for fid in ids:
        geo, filt, both, net = (np.asarray(Image.open(d / f"{fid}.png")) for d in
                                (o / "depth_geometric", o / "depth_filtered", h / "depth_filtered", o / "depth"))
        assert ((filt == 0) | (filt == geo)).all()
        assert (filt[filt > 0] == both[filt > 0]).all()  # where the sweep's filter keeps it, as --mesh-from both
        kept += int((filt > 0).sum())
        holes += int(((filt == 0) & (both > 0)).sum())  # there --mesh-from both takes the estimator's depth
    assert kept > 0 and holes > 0


def test_hybrid_default_mesh_fuses_its_matches_and_rescaled_network(sample_dir, tmp_path):
    """The hybrid's default mesh stream (--mesh-from matches) is its "fill" combination whatever its
    depth mode: the kept matches, the network's depth locally rescaled to them in the holes, exactly
    the depth and filtered depth of a ``--hybrid-mode fill --filter`` run; the run's own depth stays its
    mode's (frame). Other estimators have no such stream: a one-line error."""
    from PIL import Image

    from monoprior.io.errors import InputError

    h, f = tmp_path / "h", tmp_path / "f"
    _run(sample_dir, h, model="hybrid")  # the defaults: frame mode, mesh from its matches
    _run(sample_dir, f, model="hybrid", filter=True, mesh_from="estimator", view_window=0, **{"estimator.hybrid.mode": "fill"})
    fp = json.loads((h / "run.json").read_text())["fingerprint"]
    assert fp["mesh_from"] == "matches" and fp["hybrid_config"]["mode"] == "frame"
    ids = [e["frame_id"] for e in json.loads((h / "frames.json").read_text())["frames"]]
    assert ids == [e["frame_id"] for e in json.loads((f / "frames.json").read_text())["frames"]] and len(ids) >= 5
    differ = 0
    for fid in ids:
        stream, filt, own = (np.asarray(Image.open(h / d / f"{fid}.png")) for d in ("depth_geometric", "depth_filtered", "depth"))
        fill, fill_filt = (np.asarray(Image.open(f / d / f"{fid}.png")) for d in ("depth", "depth_filtered"))
        assert np.array_equal(stream, fill) and np.array_equal(filt, fill_filt)
        assert ((filt == 0) | (filt == stream)).all()
        differ += int((own != stream).sum())
    assert differ > 0  # the written depth is the frame mode's, not the mesh stream
    assert (h / "mesh.ply").is_file()
    with pytest.raises(InputError, match="--mesh-from: matches is the hybrid's stream"):
        _run(sample_dir, tmp_path / "m", mesh_from="matches")


def test_written_depth_is_each_keyframes_own_averaged_with_its_agreeing_neighbours(sample_dir, tmp_path):
    """By default depth/ is the view-averaged map (monoprior.fusion.consistency.view_average_config over
    the estimator's own maps, kept in depth_single/, at the model's output grid) and every later stage
    (metrics, filter, mesh) sees it; --view-window 0 writes each keyframe's own map to depth/ alone."""
    from monoprior.evaluation.protocol import evaluate_outputs, scale_K
    from monoprior.fusion.consistency import filter_depth_sequence, filter_depth_sequence_with_confidence, view_average_config
    from monoprior.geometry import resize_nearest
    from monoprior.io.images import depth_to_uint16_mm, read_confidence_png, read_mm_png
    from monoprior.io.readers import read_sequence

    a, o = tmp_path / "avg", tmp_path / "own"
    off = {"estimator.hybrid.far_weights": None}  # run's default (the far-range network is an option)
    _run(sample_dir, a, model="hybrid", frames="keyframes", max_frames=40, fuse=False, weights=None, network=None, **off)
    _run(sample_dir, o, model="hybrid", frames="keyframes", max_frames=40, fuse=False, weights=None, network=None, view_window=0, **off)
    assert not (o / "depth_single").exists()
    fp = json.loads((a / "run.json").read_text())["fingerprint"]
    assert fp["view_average_config"]["window"] == 8 and fp["view_average_config"]["dense"]
    ids = [e["frame_id"] for e in json.loads((a / "frames.json").read_text())["frames"]]
    assert len(ids) >= 4
    seq = {r.frame_id: r for r in read_sequence(str(sample_dir)).records}
    single = [read_mm_png(a / "depth_single" / f"{i}.png") for i in ids]
    for i, m in zip(ids, single):
        assert np.array_equal(m, read_mm_png(o / "depth" / f"{i}.png"))  # the estimator's own map, as --view-window 0 writes it
    H, W = single[0].shape
    hw = (96, 128)  # the shipped lite network's s0 grid (half its 256x192 input)
    frames = [(i, resize_nearest(m, hw).astype(np.float32) / 1000.0, scale_K(seq[i].K_color, (W, H), (hw[1], hw[0])),
               seq[i].world_T_cam) for i, m in zip(ids, single)]
    changed = 0
    for (i, d, c), m in zip(filter_depth_sequence_with_confidence(frames, view_average_config()), single):
        expect = resize_nearest(depth_to_uint16_mm(np.nan_to_num(d, nan=0.0)), (H, W))
        got = read_mm_png(a / "depth" / f"{i}.png")
        assert np.array_equal(got, expect)
        assert np.array_equal(got > 0, m > 0)  # dense: the same pixels have depth
        changed += int((got != m).sum())
        # confidence/: the view confidence on the written depth's grid, 8 bits, 0 exactly where there is no depth
        conf = read_confidence_png(a / "confidence" / f"{i}.png")
        assert conf.shape == got.shape and np.array_equal(conf > 0, got > 0)
        assert np.abs(conf - resize_nearest(c, (H, W))).max() <= 0.5 / 255 + 1e-6
    assert changed > 0 and not (o / "confidence").exists()  # --view-window 0: no views, no view confidence
    m_run = json.loads((a / "metrics.json").read_text())["depth"]["prediction"]["abs_rel"]
    assert evaluate_outputs(str(sample_dir), str(a))["depth"]["prediction"]["abs_rel"] == pytest.approx(m_run, abs=1e-9)
    m_own = json.loads((o / "metrics.json").read_text())["depth"]["prediction"]["abs_rel"]
    assert m_run < m_own  # the trained network's depth on the sample: averaging lowers its error
    assert "each keyframe's depth averaged with those of the 8 keyframes" in html.unescape((a / "report.html").read_text())
    assert "view averaging</" in (o / "report.html").read_text() and "off (--view-window 0" in html.unescape((o / "report.html").read_text())
    # --view-space inverse: the harmonic mean of the same agreeing views (its own fingerprint: no resume across spaces)
    h = tmp_path / "harmonic"
    _run(sample_dir, h, model="hybrid", frames="keyframes", max_frames=40, fuse=False, weights=None, network=None, view_space="inverse",
         **off)
    assert json.loads((h / "run.json").read_text())["fingerprint"]["view_average_config"]["average_space"] == "inverse"
    assert fp["view_average_config"]["average_space"] == "depth"
    for (i, d), m in zip(filter_depth_sequence(frames, view_average_config(space="inverse")), single):
        assert np.array_equal(read_mm_png(h / "depth" / f"{i}.png"), resize_nearest(depth_to_uint16_mm(np.nan_to_num(d, nan=0.0)), (H, W)))
        assert np.array_equal(read_mm_png(h / "depth_single" / f"{i}.png"), m)
    assert sum(int((read_mm_png(h / "depth" / f"{i}.png") != read_mm_png(a / "depth" / f"{i}.png")).sum()) for i in ids) > 0
    assert "a harmonic mean" in html.unescape((h / "report.html").read_text())
    # the plane sweep's filter and mesh keep each keyframe's own map (its errors are independent between views)
    g = tmp_path / "geo"
    _run(sample_dir, g, model="geometric", frames="keyframes", max_frames=40, weights=None, network=None, filter=True)
    averaged = 0
    for i in [e["frame_id"] for e in json.loads((g / "frames.json").read_text())["frames"]]:
        own, avg, filt = (read_mm_png(g / d / f"{i}.png") for d in ("depth_single", "depth", "depth_filtered"))
        assert ((filt == 0) | (filt == own)).all() and (filt > 0).any()
        averaged += int((avg != own).sum())
    assert averaged > 0


class _LateFilter:
    """Stands in for monoprior.fusion.consistency.ConsistencyFilter: emits each frame two frames late,
    keeping the left half of its depth (a confidence mask)."""

    def __init__(self, cfg=None):
        self.pending = []

    def push(self, frame_id, depth_hw, K_33, world_T_cam, image=None):
        assert depth_hw.ndim == 2 and K_33.shape == (3, 3) and world_T_cam.shape == (4, 4)
        d = np.array(depth_hw, np.float32)
        d[:, d.shape[1] // 2:] = np.nan
        self.pending.append((frame_id, d))
        return [self.pending.pop(0)] if len(self.pending) > 2 else []

    def flush(self):
        out, self.pending = self.pending, []
        return out


def test_each_estimator_starts_from_its_own_filter_defaults_and_options_amend_both():
    from monoprior.config import ConfigError
    from monoprior.fusion.consistency import ConsistencyConfig, plane_sweep_filter_config
    from monoprior.io.errors import InputError
    from monoprior.pipeline import RunConfig

    net, geo = ConsistencyConfig(), plane_sweep_filter_config()
    assert (net.rel_threshold, net.min_views, net.window) == (0.05, 3, 3)
    assert (geo.rel_threshold, geo.min_views, geo.window) == (0.1, 2, 2)
    def cfg(**kw):
        return RunConfig.from_options("s", "o", **kw)

    assert cfg(model="mpf", filter=True).filter_configs() == (net, geo)
    assert cfg(filter=True, model="geometric").filter_configs()[0] == geo
    assert cfg(filter=True).filter_configs() == (geo, geo)  # the hybrid's depth is the sweep's where it matched
    main, aux = cfg(model="mpf", mesh_from="both", filter_rel=0.07).filter_configs()
    assert (main.rel_threshold, main.window, aux.rel_threshold, aux.window) == (0.07, 3, 0.07, 2)
    assert cfg(filter_rel=0.07).filtering and not cfg(mesh_from="estimator").filtering  # a threshold turns it on
    cfg(model="mpf", filter=True, filter_views=5).check()  # the network's window 3: 6 neighbours
    with pytest.raises(InputError, match="plane sweep's depth: min_views"):  # its window 2: 4 neighbours
        cfg(model="mpf", mesh_from="both", filter_views=5).check()
    with pytest.raises(InputError, match=r"^--filter\.rel: must be in \(0, 1\), got 2$"):
        cfg(filter_rel=2.0).check()
    with pytest.raises(ConfigError, match="filter_bogus: not an option"):
        cfg(filter_bogus=1)


class _LagFilter:
    """Stands in for ConsistencyFilter: releases each frame ``config.window`` pushes late, keeping
    the pixels ``config.confidence_threshold`` names ("left" or "top" half)."""

    def __init__(self, config):
        self.lag, self.half, self.pending = config.window, config.confidence_threshold, []

    def push(self, frame_id, depth_hw, K_33, world_T_cam, image=None):
        d = np.array(depth_hw, np.float32)
        if self.half == "left":
            d[:, d.shape[1] // 2:] = np.nan
        else:
            d[d.shape[0] // 2:] = np.nan
        self.pending.append((frame_id, d))
        return [self.pending.pop(0)] if len(self.pending) > self.lag else []

    def flush(self):
        out, self.pending = self.pending, []
        return out


def test_filter_stage_pairs_two_filters_of_different_lags(tmp_path, monkeypatch):
    """--fuse-geometric's two filters may release a frame at different pushes (their windows differ):
    each frame leaves once, in push order, after both verdicts, with the plane sweep's kept depth
    and the network's in its holes."""
    import monoprior.fusion.consistency as cons
    from monoprior.io.images import read_mm_png
    from monoprior.pipeline.sinks import DepthFilterStage
    from monoprior.pipeline.workers import StageClock

    monkeypatch.setattr(cons, "ConsistencyFilter", _LagFilter)
    for main_lag, aux_lag in ((3, 1), (1, 3)):
        out = tmp_path / f"{main_lag}{aux_lag}"
        out.mkdir()
        stage = DepthFilterStage(out, StageClock(), True, types.SimpleNamespace(window=main_lag, confidence_threshold="left",
                                                                                photometric_threshold=None),
                                 types.SimpleNamespace(window=aux_lag, confidence_threshold="top", photometric_threshold=None), aux=True)
        left, emitted = [], []
        for i in range(6):
            net = np.full((4, 6), 1000 + i, np.uint16)
            frame = types.SimpleNamespace(record=types.SimpleNamespace(frame_id=f"f{i}", world_T_cam=np.eye(4)), image=np.zeros((4, 6, 3)))
            r = types.SimpleNamespace(frame=frame, timings={}, pred_mm=net, aux_mm=net + 500, fuse_K_33=np.eye(3),
                                      fuse_depth_m=net / 1000.0, aux_fuse_m=(net + 500) / 1000.0, filtered_mm=None, mesh_mm=None,
                                      confidence=None)
            emitted += [x.frame.record.frame_id for x in stage.put(r)]
            left.append(len(stage._pending))
        emitted += [x.frame.record.frame_id for x in stage.flush()]
        assert emitted == [f"f{i}" for i in range(6)]
        assert left[-1] == max(main_lag, aux_lag)  # held until the slower filter releases it
        f = read_mm_png(out / "depth_filtered" / "f2.png")
        assert (f[:2] == 1502).all() and (f[2:, :3] == 1002).all() and (f[2:, 3:] == 0).all()


def test_filter_seam_writes_fuses_and_scores_late_frames(sample_dir, tmp_path, monkeypatch, threaded_and_serial):
    _, _, root = threaded_and_serial
    mod = types.ModuleType("monoprior.fusion.consistency")
    from monoprior.fusion.consistency import ConsistencyConfig, ConsistencyFilter, view_average_config

    # the stand-in replaces the filter; the view averaging before it (a dense config) stays the real one
    mod.ConsistencyFilter = lambda cfg=None: ConsistencyFilter(cfg) if cfg is not None and cfg.dense else _LateFilter(cfg)
    mod.view_average_config = view_average_config
    mod.ConsistencyConfig = ConsistencyConfig  # the run's fingerprint records the filter's settings
    mod.plane_sweep_filter_config = lambda: ConsistencyConfig(window=2)
    monkeypatch.setitem(sys.modules, "monoprior.fusion.consistency", mod)
    out = tmp_path / "filtered"
    _run(sample_dir, out, filter=True)
    ref = root / "threaded"
    ids = sorted(p.name for p in (ref / "depth").glob("*.png"))
    assert sorted(p.name for p in (out / "depth_filtered").glob("*.png")) == ids
    for name in ids:  # the unfiltered depth is always written, unchanged
        assert (out / "depth" / name).read_bytes() == (ref / "depth" / name).read_bytes()
    f = np.asarray(__import__("PIL.Image", fromlist=["Image"]).open(out / "depth_filtered" / ids[0]))
    assert (f[:, f.shape[1] // 2 + 2:] == 0).all() and (f[:, : f.shape[1] // 2 - 2] > 0).all()
    assert (out / "mesh.ply").read_bytes() != (ref / "mesh.ply").read_bytes()  # the filtered depth was fused
    m = json.loads((out / "metrics.json").read_text())
    masked = m["depth_masked"]["prediction_filtered"]
    assert 40 < masked["coverage"] < 60 and m["depth"]["prediction"]["coverage"] > 99
    assert m["depth"] == json.loads((ref / "metrics.json").read_text())["depth"]  # published rows unaffected
    out2 = tmp_path / "unfiltered_mesh"
    _run(sample_dir, out2, filter=True, fuse_unfiltered=True)
    assert (out2 / "mesh.ply").read_bytes() == (ref / "mesh.ply").read_bytes()


def test_the_real_filter_keeps_a_subset_of_each_depth_map(sample_dir, tmp_path):
    """run --filter with monoprior.fusion.consistency: every predicted frame gets a filtered map whose
    pixels are either removed (0) or the unfiltered depth, unchanged; some pixels survive."""
    from PIL import Image

    out = tmp_path / "real_filter"
    _run(sample_dir, out, filter=True)
    ids = sorted(p.name for p in (out / "depth").glob("*.png"))
    assert ids and sorted(p.name for p in (out / "depth_filtered").glob("*.png")) == ids
    kept = 0
    for name in ids:
        raw = np.asarray(Image.open(out / "depth" / name))
        fil = np.asarray(Image.open(out / "depth_filtered" / name))
        assert ((fil == 0) | (fil == raw)).all()
        kept += int((fil > 0).sum())
    assert kept > 0


def _functions(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node.name, node.end_lineno - node.lineno + 1


def test_run_job_is_a_short_composition():
    sizes = dict(_functions(PKG / "pipeline" / "job.py"))
    assert sizes["run_job"] < 60, sizes["run_job"]
    long = [(p.name, n, k) for p in sorted((PKG / "pipeline").glob("*.py")) for n, k in _functions(p) if k > 80]
    assert not long, long


def test_the_run_reports_the_poses_jitter_and_warns_above_what_smooth_motion_leaves(sample_dir, tmp_path, capsys):
    """The report gives monoprior inspect's "pose jitter" of the poses as read; 5 mm of seeded jitter
    (--pose-noise) is above the 2 mm hint and warns (report and stderr) with the two answers; the exact
    sample's smooth motion, and a run that already smooths or picks the view space, do not warn; 1 mm warns
    only at a close-up's depth-range scale (as the scaled trigger counts it), not with --no-scaled-jitter-trigger."""
    from monoprior.io.readers import read_sequence
    from monoprior.pipeline.config import RunConfig
    from monoprior.pipeline.finish import pose_jitter_line

    cfg = RunConfig.from_options(str(sample_dir), str(tmp_path / "x"))
    exact = read_sequence(str(sample_dir))
    line, warn = pose_jitter_line(cfg, exact)
    assert "mm per axis" in line and warn is None
    jittered = read_sequence(str(sample_dir), pose_noise="0.005,0")
    line, warn = pose_jitter_line(cfg, jittered)
    assert float(line.split(" mm")[0]) > 2.0 and "Smooth them with --smooth-poses 3 (what the default run does" in warn and "--view-space inverse" in warn
    for opts in ({"smooth_poses": 3}, {"view_space": "depth"}):
        assert pose_jitter_line(RunConfig.from_options(str(sample_dir), str(tmp_path / "x"), **opts), jittered)[1] is None
    near = read_sequence(str(sample_dir), pose_noise="0.001,0")  # 1 mm: quiet in metres, above the hint at a close-up's scale
    assert pose_jitter_line(cfg, near)[1] is None and pose_jitter_line(cfg, near, 0.5)[1] is None
    assert "at the depth-range scale 6" in pose_jitter_line(cfg, near, 6.0)[1]
    assert pose_jitter_line(RunConfig.from_options(str(sample_dir), str(tmp_path / "x"), scaled_jitter_trigger=False), near, 6.0)[1] is None
    o = tmp_path / "jit"  # read as they are (--smooth-poses 0; by default the run smooths them: the next test)
    _run(sample_dir, o, pose_noise="0.005,0", smooth_poses=0, fuse=False)
    page = html.unescape((o / "report.html").read_text())
    assert "pose jitter" in page and "Smooth them with --smooth-poses 3" in page
    assert "monoprior run: warning: The poses jitter" in capsys.readouterr().err


def test_smooth_poses_auto_smooths_jitter_above_the_hint_and_keeps_other_poses(sample_dir, tmp_path, capsys):
    """--smooth-poses auto (the run's default): poses whose centres jitter above inspect's 2 mm hint
    (5 mm of seeded jitter) are read exactly as --smooth-poses 3 reads them, and the options, the report
    and the run's note say so; the exact sample, the same jitter with --smooth-poses 0 and poses of
    arbitrary scale (whose millimetres mean nothing) are read as they are."""
    import dataclasses

    from monoprior.io.readers import read_sequence
    from monoprior.pipeline.config import RunConfig
    from monoprior.pipeline.job import auto_smooth, open_sequence

    def poses(**kw):  # the smoothing alone (the refinement auto runs first: tests/test_pose_refine.py)
        seq, opts = open_sequence(RunConfig.from_options(str(sample_dir), str(tmp_path / "x"), refine_poses_auto=False, **kw))
        return seq.poses(), opts

    auto, opts = poses(pose_noise="0.005,0")
    assert opts["smooth_poses"] == 3
    np.testing.assert_array_equal(auto, read_sequence(str(sample_dir), pose_noise="0.005,0", smooth_poses=3).poses())
    as_read, opts = poses(pose_noise="0.005,0", smooth_poses=0)
    assert opts["smooth_poses"] == 0
    np.testing.assert_array_equal(as_read, read_sequence(str(sample_dir), pose_noise="0.005,0").poses())
    assert np.abs(auto[:, :3, 3] - as_read[:, :3, 3]).max() > 1e-3  # the smoothing moved the centres
    # --smooth-causal: the same jitter fitted over the frames up to each pose, given K or by auto
    from monoprior.geometry.poses import smooth_trajectory_np

    causal, opts = poses(pose_noise="0.005,0", smooth_poses=3, smooth_causal=True)
    np.testing.assert_allclose(causal, smooth_trajectory_np(as_read, 3, causal=True), atol=1e-12)
    assert np.abs(causal[:, :3, 3] - auto[:, :3, 3]).max() > 1e-4 and opts["smooth_causal"] is True
    np.testing.assert_array_equal(poses(pose_noise="0.005,0", smooth_causal=True)[0], causal)
    exact, opts = poses()
    assert "smooth_poses" not in opts
    np.testing.assert_array_equal(exact, read_sequence(str(sample_dir)).poses())
    unknown = dataclasses.replace(read_sequence(str(sample_dir), pose_noise="0.005,0"), scale_known=False)
    assert auto_smooth(unknown, {})[1] == {}

    o = tmp_path / "auto"
    summary = _run(sample_dir, o, pose_noise="0.005,0", refine_poses_auto=False, fuse=False)
    assert "--smooth-poses auto" in summary.note and "jitter by" in summary.note
    page = html.unescape((o / "report.html").read_text())
    assert "after --smooth-poses 3" in page and "Smooth them with" not in page
    assert "warning: The poses jitter" not in capsys.readouterr().err
    run_json = json.loads((o / "run.json").read_text())
    assert run_json["config"]["reader"]["smooth_poses"] is None  # --config OUT/run.json repeats the automatic choice
    assert run_json["fingerprint"]["reader_options"]["smooth_poses"] == 3


def test_the_scaled_jitter_trigger_compares_a_close_ups_jitter_at_its_depth_range_scale(sample_dir, tmp_path):
    """--scaled-jitter-trigger (the default): the trigger of --smooth-poses auto (and --refine-poses-auto) compares the
    jitter times the run's depth-range scale where --depth-range scales a close-up up, as the adaptation's
    gate does: the sample read at an eighth of its size with 1 mm of jitter (about 0.8 mm as measured:
    quiet in metres) is smoothed, and its note gives the scaled figure; the same jitter at room scale,
    --no-scaled-jitter-trigger and --depth-range fixed leave it as read. The scale never lowers the trigger (a far scene
    keeps 2 mm as read)."""
    from monoprior.io.inspect import auto_smoothing
    from monoprior.io.readers import read_sequence
    from monoprior.pipeline.config import RunConfig
    from monoprior.pipeline.job import open_sequence, trigger_scale

    small = {"reader.scale": 0.125, "pose_noise": "0.001,0"}

    def cfg(**kw):
        return RunConfig.from_options(str(sample_dir), str(tmp_path / "x"), refine_poses_auto=False, **kw)

    seq = read_sequence(str(sample_dir), scale=0.125, pose_noise="0.001,0")
    j = auto_smoothing(seq)[1]
    assert 0.0005 < j < 0.002 and auto_smoothing(seq) == (0, j)  # quiet as read
    s = trigger_scale(cfg(**small), seq)
    assert 4.0 < s < 16.0  # the sample's 2-4 m at an eighth: the planes' auto scale of a close-up
    assert trigger_scale(cfg(scaled_jitter_trigger=False, **small), seq) == 1.0
    assert trigger_scale(cfg(depth_range=("fixed",), **small), seq) == 1.0
    assert auto_smoothing(seq, s) == (3, j) and auto_smoothing(seq, 0.1) == (0, j)
    far = read_sequence(str(sample_dir), pose_noise="0.003,0")
    assert auto_smoothing(far, 0.25)[0] == 3  # a scale below 1 keeps the trigger in metres

    smoothed, opts = open_sequence(cfg(**small))
    assert opts["smooth_poses"] == 3 and "at the depth-range scale" in smoothed.notes[-1]
    np.testing.assert_array_equal(smoothed.poses(), read_sequence(str(sample_dir), scale=0.125, pose_noise="0.001,0",
                                                                  smooth_poses=3).poses())
    for kw in ({"scaled_jitter_trigger": False, **small}, {"pose_noise": "0.001,0"}):  # the option off; room scale
        as_read, opts = open_sequence(cfg(**kw))
        assert "smooth_poses" not in opts


def test_the_default_adaptation_skips_poses_read_as_they_are_that_jitter_above_the_hint(sample_dir, tmp_path, monkeypatch):
    """By default (no --adapt) a run whose metric poses jitter above inspect's 2 mm hint goes on without
    adaptation and says why (the sweep's pseudo-labels carry the pose error: docs/adapt.md); the exact
    sample, the same jitter smoothed (--smooth-poses 3, or auto: the default) and an explicit --adapt get past the check. The
    jitter counts at the run's depth-range scale (the buffer picks its baselines in the network's units)."""
    import dataclasses

    import monoprior.pipeline.adapt_data as adapt_data
    from monoprior.cli.cmd_run import adapt_or_skip
    from monoprior.pipeline.config import RunConfig

    out = adapt_or_skip(RunConfig.from_options(str(sample_dir), str(tmp_path / "o"), pose_noise="0.005,0", smooth_poses=0))
    assert out.adapt.enabled is False and not out.adaptation["ran"]
    assert "the poses jitter by" in out.adaptation["why"] and "--smooth-poses 3" in out.adaptation["why"]

    class Reached(Exception):
        pass

    def reached(*a, **k):
        raise Reached

    # a close-up scaled into the planes feels its jitter scaled: 1 mm at the scale of a 5-60 cm range is above the
    # hint (read as they are; by default the scaled trigger smooths them first: the loop below)
    near = adapt_or_skip(RunConfig.from_options(str(sample_dir), str(tmp_path / "o"), pose_noise="0.001,0",
                                                depth_range=("0.05", "0.6"), smooth_poses=0))
    assert not near.adaptation["ran"] and "at the run's depth-range scale" in near.adaptation["why"]

    monkeypatch.setattr(adapt_data, "gather_tuples", reached)  # past the jitter check: the adaptation gathers its tuples
    jittered = RunConfig.from_options(str(sample_dir), str(tmp_path / "o"), pose_noise="0.005,0", smooth_poses=0)
    for cfg in (RunConfig.from_options(str(sample_dir), str(tmp_path / "o")),
                RunConfig.from_options(str(sample_dir), str(tmp_path / "o"), pose_noise="0.001,0"),
                RunConfig.from_options(str(sample_dir), str(tmp_path / "o"), pose_noise="0.005,0", smooth_poses=3),
                RunConfig.from_options(str(sample_dir), str(tmp_path / "o"), pose_noise="0.005,0", refine_poses_auto=False),  # auto: smoothed
                RunConfig.from_options(str(sample_dir), str(tmp_path / "o"), pose_noise="0.001,0", depth_range=("0.05", "0.6"),
                                       refine_poses_auto=False),  # the close-up: smoothed by the scaled trigger
                dataclasses.replace(jittered, adapt=dataclasses.replace(jittered.adapt, enabled=True))):
        with pytest.raises(Reached):
            adapt_or_skip(cfg)


_FREED_MB = """
import os, sys
from monoprior.pipeline.workers import tune_allocator
tuned = tune_allocator()
def rss_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
block = bytearray(os.urandom(1)) * (20 << 20)  # 20 MB through malloc, every page touched
before = rss_mb()
del block
print(tuned, before - rss_mb())
"""


def _glibc() -> bool:
    import os

    try:
        return os.confstr("CS_GNU_LIBC_VERSION").startswith("glibc")
    except (AttributeError, ValueError, OSError):
        return False


@pytest.mark.skipif(not _glibc(), reason="the allocator tuning is glibc's")
@pytest.mark.parametrize("system", [False, True])
def test_the_tuned_allocator_keeps_a_freed_block_for_the_next_frame_and_the_system_one_returns_it(system):
    import os
    import subprocess

    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "MONOPRIOR_ALLOCATOR"}
    if system:
        env["MONOPRIOR_ALLOCATOR"] = "system"
    out = subprocess.run([sys.executable, "-c", _FREED_MB], env=env, capture_output=True, text=True, timeout=120, check=True)
    tuned, returned_mb = out.stdout.split()
    assert tuned == str(not system)
    if system:  # glibc maps a block this large on its own and unmaps it when freed
        assert float(returned_mb) > 15
    else:
        assert float(returned_mb) < 2
