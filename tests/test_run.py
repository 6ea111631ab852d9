"""`monoprior run`: the online estimator, the run job's outputs, resume, bad input."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest
import torch
from PIL import Image

from monoprior.cli.main import main
from monoprior.pipeline.online import OnlineConfig, OnlineDepthEstimator
from monoprior.pipeline import RunConfig, UntrainedWarning, run_job
from monoprior.io.errors import FrameSkippedWarning, InputError
from monoprior.io.frame_selection import select_online_tuples
from monoprior.model import MPFModel, ModelConfig

TINY = ModelConfig(name="tiny", image_width=128, image_height=96, num_sources=3, num_depth_planes=16,
                   image_encoder="mobilenet_v2", matching_feat_dim=8, matching_stem_channels=16, matching_mlp_hidden=(16,),
                   cv_encoder_channels=(16, 16, 32, 32), decoder_channels=(8, 16, 16, 32), confidencer_channels=8,
                   cost_volume_path="fast")
N_FRAMES = 14


def _run(seq, out, **kw):
    """run_job with the command line's option names (RunConfig.from_options), a tiny untrained network."""
    kw.setdefault("model", "mpf")  # the network alone (the command line's default is the hybrid)
    kw.setdefault("network", TINY)
    kw.setdefault("weights", "untrained")  # never the shipped defaults, so the tests do not depend on them
    kw.setdefault("frames", "all")
    kw.setdefault("max_frames", N_FRAMES)
    kw.setdefault("mesh_samples", 5000)
    kw.setdefault("progress", False)
    if isinstance(kw.get("depth_range"), str):
        kw["depth_range"] = tuple(kw["depth_range"].split())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UntrainedWarning)
        return run_job(RunConfig.from_options(str(seq), str(out), **kw))


@pytest.fixture(scope="module")
def run_out(sample_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    summary = _run(sample_dir, out, cost_volume_metrics=True)
    return out, summary


def _png(path):
    with Image.open(path) as im:
        return np.asarray(im).copy(), im.mode


# ------------------------------------------------------------------------------ online selection
def _selection(poses, frames="keyframes"):
    torch.manual_seed(0)
    est = OnlineDepthEstimator(MPFModel(TINY), prior=None, config=OnlineConfig(frames=frames))
    out = []
    for i, T in enumerate(poses):
        srcs, _ = est.select(i, T)
        if srcs is not None:
            out.append((i, srcs))
    return out


def test_online_selection_equals_dvmvs_tuples(icl_dir):
    from monoprior.io.readers import read_sequence

    poses = read_sequence(icl_dir).poses()
    online = _selection(poses)
    assert online == select_online_tuples(poses, num_sources=TINY.num_sources)
    assert len(online) > 20
    assert all(all(s < kf for s in srcs) and len(srcs) == TINY.num_sources for kf, srcs in online)


def test_online_all_frames_is_causal_and_keeps_memory_bounded(icl_dir):
    from monoprior.io.readers import read_sequence

    seq = read_sequence(icl_dir)
    torch.manual_seed(0)
    est = OnlineDepthEstimator(MPFModel(TINY), prior=None, config=OnlineConfig(frames="all"))
    img = np.zeros((12, 16, 3), np.uint8)
    peak = 0
    predicted = 0
    for i, rec in enumerate(seq.records):
        est.feed(i, rec.frame_id, img, rec.K_color, rec.world_T_cam, compute=False)
        srcs, _ = est.last_selection
        if srcs is not None:
            predicted += 1
            assert all(s < i for s in srcs)
        peak = max(peak, est.num_cached_frames)
    assert predicted == len(seq) - 1  # every frame but the very first
    # flat memory: only the 30 buffer keyframes and the 30-frame padding window are ever kept
    assert peak <= est.cfg.buffer.buffer_size + est.cfg.pad_window + 1
    assert est.features_computed == 0


def test_nonfinite_prediction_is_written_as_zero(sample_dir, monkeypatch):
    from monoprior.io.readers import read_sequence
    from monoprior.priors import get_prior

    seq = read_sequence(sample_dir)
    torch.manual_seed(0)
    model = MPFModel(TINY)
    real_forward = model.forward

    def nan_forward(batch, timings=None):
        out = real_forward(batch, timings)
        d = out["depth_pred_s0_b1hw"].clone()
        d[..., :5, :] = float("nan")
        d[..., 5:8, :] = float("inf")
        out["depth_pred_s0_b1hw"] = d
        return out

    monkeypatch.setattr(model, "forward", nan_forward)
    est = OnlineDepthEstimator(model, get_prior("none"), OnlineConfig(frames="all"))
    preds = [est.feed(i, f.frame_id, f.image, f.K_color, f.world_T_cam) for i, f in enumerate(seq.iter_frames(range(3)))]
    p = preds[-1]
    assert p is not None and np.isfinite(p.depth_hw).all()
    assert (p.depth_hw[:8] == 0).all() and (p.depth_hw[8:] > 0).all()
    assert p.nonfinite == 8 * p.depth_hw.shape[1]


def test_far_from_origin_gives_the_same_depth(sample_dir):
    from monoprior.io.readers import read_sequence
    from monoprior.priors import get_prior

    seq = read_sequence(sample_dir)
    frames = list(seq.iter_frames(range(4)))
    shift = np.array([4000.0, -2500.0, 1500.0])  # kilometres from the origin
    depths = []
    for s in (np.zeros(3), shift):
        torch.manual_seed(0)
        est = OnlineDepthEstimator(MPFModel(TINY), get_prior("none"), OnlineConfig(frames="all"))
        for i, f in enumerate(frames):
            T = f.world_T_cam.copy()
            T[:3, 3] += s
            p = est.feed(i, f.frame_id, f.image, f.K_color, T)
        depths.append(p.depth_hw)
    np.testing.assert_allclose(depths[1], depths[0], rtol=1e-5)


# ------------------------------------------------------------------------------ run job outputs
def test_run_writes_every_output(run_out, sample_dir):
    out, summary = run_out
    ids = sorted(p.stem for p in (sample_dir / "images").glob("*.png"))[:N_FRAMES]
    frames = json.loads((out / "frames.json").read_text())
    assert frames["complete"] and frames["untrained"]
    pred_ids = [e["frame_id"] for e in frames["frames"]]
    assert pred_ids == ids[1:]  # --frames all: every frame but the first, ids = colour file stems
    pos = {f: k for k, f in enumerate(ids)}
    for e in frames["frames"]:
        assert len(e["sources"]) == TINY.num_sources and all(pos[s] < pos[e["frame_id"]] for s in e["sources"])
        assert {"load", "matching_features", "prior", "model", "write", "fusion"} <= set(e["timings"])
    for fid in pred_ids:
        for sub in ("depth", "prior"):
            a, mode = _png(out / sub / f"{fid}.png")
            assert a.dtype == np.uint16 and a.shape == (120, 160), (sub, a.dtype, a.shape)  # colour resolution
    d, _ = _png(out / "depth" / f"{pred_ids[-1]}.png")
    assert (d > 0).all() and d.max() < 65535
    assert not (out / "depth" / f"{ids[0]}.png").exists()
    assert not list(out.rglob(".tmp-*"))
    import trimesh

    mesh = trimesh.load(out / "mesh.ply", force="mesh")
    assert len(mesh.vertices) > 100 and summary.mesh_vertices == len(mesh.vertices)
    metrics = json.loads((out / "metrics.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert metrics["num_frames"] == len(pred_ids) and metrics["untrained"]
    assert set(metrics["depth"]["prediction"]) >= {"abs_diff", "abs_rel", "sq_rel", "rmse", "log_rmse", "delta_125"}
    assert "prior" not in metrics["depth"]  # the "none" prior is not evaluated
    assert 0 < metrics["mesh"]["prediction"]["chamfer"] <= 1.0
    cv = metrics["cost_volume"]
    assert cv["num_frames"] == len(pred_ids) and set(cv["before"]) == set(cv["after"]) == {"32x24", "16x12", "8x6"}
    assert all(0.0 <= cv[s][r]["rank_percentile"] <= 1.0 for s in ("before", "after") for r in cv[s])
    assert all("cost_volume" in e for e in frames["frames"])
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 1 + 3 * 4 and "UNTRAINED" in html.upper()
    assert 'id="mesh3d"' in html or "mesh3d-missing" in html  # the interactive view (or why it is absent)


def test_metrics_are_those_of_the_written_pngs(run_out, sample_dir):
    from monoprior.evaluation.depth import depth_metrics
    from monoprior.io.readers import read_sequence

    out, _ = run_out
    seq = read_sequence(sample_dir)
    per = json.loads((out / "metrics.json").read_text())["per_frame"]["prediction"]
    e = per[3]
    f = seq[seq.index_of(e["frame_id"])]
    d, _ = _png(out / "depth" / f"{e['frame_id']}.png")
    m = depth_metrics(d.astype(np.float64) / 1000.0, f.depth)
    assert m["abs_rel"] == pytest.approx(e["abs_rel"], rel=1e-6)
    assert m["abs_diff"] == pytest.approx(e["abs_diff"], rel=1e-6)


def test_resume_gives_identical_files(run_out, sample_dir, tmp_path):
    out, _ = run_out
    res = tmp_path / "resumed"
    shutil.copytree(out, res)
    ids = [e["frame_id"] for e in json.loads((out / "frames.json").read_text())["frames"]]
    for fid in ids[len(ids) // 2:]:  # as if killed halfway (and the prior of one more frame lost)
        for d in ("depth_single", "depth", "prior"):  # depth_single/: each frame's own map, the resume record
            (res / d / f"{fid}.png").unlink(missing_ok=d == "depth")
    (res / "prior" / f"{ids[2]}.png").unlink()
    (res / "depth_single" / f"{ids[1]}.png").write_bytes(b"\x89PNG truncated")  # a corrupt leftover is redone
    for name in ("mesh.ply", "metrics.json", "report.html"):
        (res / name).unlink()
    (res / "depth" / f".tmp-{ids[-1]}-x1y2.png").write_bytes(b"half")  # a killed atomic write
    fdoc = json.loads((res / "frames.json").read_text())
    del fdoc["frames"][3]["cost_volume"]  # written PNGs, but frames.json was not saved after them
    (res / "frames.json").write_text(json.dumps(fdoc))
    s = _run(sample_dir, res, resume=True, cost_volume_metrics=True)
    assert not list(res.rglob(".tmp-*"))
    assert s.frames_resumed == len(ids) // 2 - 3
    for fid in ids:
        for sub in ("depth_single", "depth", "prior"):
            assert (res / sub / f"{fid}.png").read_bytes() == (out / sub / f"{fid}.png").read_bytes(), (sub, fid)
    assert (res / "mesh.ply").read_bytes() == (out / "mesh.ply").read_bytes()
    a, b = (json.loads((d / "metrics.json").read_text()) for d in (out, res))
    assert a["depth"] == b["depth"] and a["mesh"] == b["mesh"] and a["cost_volume"] == b["cost_volume"]
    fa, fb = (json.loads((d / "frames.json").read_text())["frames"] for d in (out, res))
    assert [(e["frame_id"], e["sources"]) for e in fa] == [(e["frame_id"], e["sources"]) for e in fb]


def test_resume_refuses_other_options(run_out, sample_dir, tmp_path):
    out, _ = run_out
    res = tmp_path / "other"
    shutil.copytree(out, res)
    with pytest.raises(InputError, match="voxel_size"):
        _run(sample_dir, res, resume=True, voxel_size=0.02)


def test_trained_weights_file_is_used_without_warning(sample_dir, tmp_path):
    from monoprior.pipeline import build_model
    from monoprior.model import save_weights

    torch.manual_seed(1)
    path = tmp_path / "w.safetensors"
    save_weights(MPFModel(TINY), path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UntrainedWarning)
        model, p = build_model(str(path))
    assert p == path and model.cfg == TINY
    with warnings.catch_warnings():
        warnings.simplefilter("error", UntrainedWarning)
        s = _run(sample_dir, tmp_path / "out", weights=str(path), max_frames=3, fuse=False)
    assert not s.untrained and s.frames_predicted == 2
    assert "UNTRAINED" not in (tmp_path / "out" / "report.html").read_text()
    assert json.loads((tmp_path / "out" / "run.json").read_text())["fingerprint"]["weights"].startswith(str(path) + "#")
    bad = tmp_path / "w.pt"
    torch.save({"a": torch.zeros(1)}, bad)
    with pytest.raises(InputError, match="safetensors"):
        build_model(str(bad))
    with pytest.raises(InputError, match="registered"):
        build_model("no-such-weights")


def test_registry_names_resolve_inside_the_weights_folder(tmp_path):
    from monoprior.evaluation.weights_registry import resolve_weights

    (tmp_path / "a.safetensors").write_bytes(b"x")
    reg = tmp_path / "registry.json"
    reg.write_text(json.dumps({"a": {"file": "a.safetensors"}}))
    assert resolve_weights("a", reg) == (tmp_path / "a.safetensors").resolve()
    reg.write_text(json.dumps({"evil": {"file": "../../etc/passwd"}}))
    with pytest.raises(InputError, match="outside"):
        resolve_weights("evil", reg)
    assert resolve_weights(None, reg) is None


def test_run_defaults_pick_the_shipped_weights_for_the_prior(tmp_path):
    from monoprior.evaluation.weights_registry import resolve_run_defaults

    reg = tmp_path / "registry.json"
    for f in ("mpf-l.safetensors", "mpf-f.safetensors", "lp.safetensors"):
        (tmp_path / f).write_bytes(b"x")
    reg.write_text(json.dumps({
        "mpf-l": {"file": "mpf-l.safetensors", "kind": "mpf", "default_for_prior": "learned", "prior_weights": "lp"},
        "mpf-f": {"file": "mpf-f.safetensors", "kind": "mpf", "default_for_prior": "fastdepth"},
        "lp": {"file": "lp.safetensors", "kind": "prior"}}))
    w, p, pw, note = resolve_run_defaults(None, None, None, reg)
    assert (w, p, pw) == ("mpf-l", "learned", str((tmp_path / "lp.safetensors").resolve())) and "mpf-l" in note
    w, p, pw, _ = resolve_run_defaults(None, None, "/x/fast_depth_224.tflite", reg)
    assert (w, p, pw) == ("mpf-f", "fastdepth", "/x/fast_depth_224.tflite")
    assert resolve_run_defaults(None, "fastdepth", None, reg)[0] is None  # FastDepth's .tflite is not shipped
    assert resolve_run_defaults(None, "none", None, reg)[0] is None
    assert resolve_run_defaults("untrained", None, "lp", reg) == (None, None, str((tmp_path / "lp.safetensors").resolve()), None)
    assert resolve_run_defaults(None, None, None, tmp_path / "absent.json") == (None, None, None, None)


# ------------------------------------------------------------------------------ CLI and bad input
def test_cli_run_no_fuse(sample_dir, tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(["run", str(sample_dir), "--out", str(out), "--no-fuse", "--max-frames", "14", "--threads", "1", "--no-progress",
               "--weights", "untrained"])
    assert rc == 0
    cap = capsys.readouterr()
    assert "monoprior run:" in cap.out and "UNTRAINED" in cap.out
    assert not (out / "mesh.ply").exists()
    assert (out / "report.html").is_file() and (out / "frames.json").is_file() and (out / "metrics.json").is_file()
    frames = json.loads((out / "frames.json").read_text())["frames"]
    assert frames and all((out / "depth" / f"{e['frame_id']}.png").is_file() for e in frames)


def test_cli_filter_options_reach_the_filter_and_bad_ones_fail_in_one_line(sample_dir, tmp_path, capsys):
    out = tmp_path / "f"
    args = ["run", str(sample_dir), "--out", str(out), "--max-frames", "8", "--threads", "1", "--no-progress",
            "--weights", "untrained", "--frames", "all", "--no-fuse", "--model", "mpf"]  # the network's filter defaults
    assert main([*args, "--filter-views", "2", "--filter-photometric", "0.5"]) == 0  # implies --filter
    fc = json.loads((out / "run.json").read_text())["fingerprint"]["filter_config"]
    assert fc["min_views"] == 2 and fc["photometric_threshold"] == 0.5 and fc["rel_threshold"] == 0.05
    filtered = sorted(p.name for p in (out / "depth_filtered").glob("*.png"))
    assert filtered == sorted(p.name for p in (out / "depth").glob("*.png")) and len(filtered) == 7
    capsys.readouterr()
    assert main([*args, "--filter-views", "9"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "min_views (9)" in err and len(err.splitlines()) == 1


def test_cli_missing_folder_is_one_line_exit_2(tmp_path, capsys):
    rc = main(["run", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("error:") and "not found" in err and len(err.splitlines()) == 1


def test_corrupt_frame_is_skipped_and_counted(sample_dir, tmp_path):
    seq = tmp_path / "seq"
    shutil.copytree(sample_dir, seq)
    ids = sorted(p.stem for p in (seq / "images").glob("*.png"))
    bad = ids[5]
    data = (seq / "images" / f"{bad}.png").read_bytes()
    (seq / "images" / f"{bad}.png").write_bytes(data[: len(data) // 3])  # truncated PNG
    with pytest.warns(FrameSkippedWarning, match=bad):
        s = _run(seq, tmp_path / "out", max_frames=8, fuse=False)
    frames = json.loads((tmp_path / "out" / "frames.json").read_text())
    assert frames["skipped"][0]["frame_id"] == bad and s.frames_skipped == 1
    got = [e["frame_id"] for e in frames["frames"]]
    assert bad not in got and got == [f for f in ids[1:8] if f != bad]
    assert all(bad not in e["sources"] for e in frames["frames"])


def test_insufficient_disk_space_fails_clearly(sample_dir, tmp_path, monkeypatch):
    import shutil as sh

    monkeypatch.setattr(sh, "disk_usage", lambda p: sh._ntuple_diskusage(10**9, 10**9 - 1000, 1000))
    with pytest.raises(InputError, match="MiB free"):
        _run(sample_dir, tmp_path / "out")
    assert not (tmp_path / "out" / "depth").exists()


def test_run_on_icl_writes_colour_resolution_and_prior_is_metric(icl_dir, fastdepth_path, tmp_path):
    out = tmp_path / "icl"
    s = _run(icl_dir, out, frames="keyframes", max_frames=50, prior="fastdepth", prior_weights=str(fastdepth_path))
    assert s.frames_predicted >= 1
    frames = json.loads((out / "frames.json").read_text())["frames"]
    d, _ = _png(out / "depth" / f"{frames[0]['frame_id']}.png")
    assert d.shape == (480, 640) and d.dtype == np.uint16
    m = json.loads((out / "metrics.json").read_text())
    assert m["depth"]["prior"]["abs_rel"] < 0.35  # FastDepth is roughly metric on ICL-NUIM
    assert (out / "mesh.ply").is_file() and (out / "report.html").is_file()


def test_frame_ids_drop_the_color_suffix_on_7scenes_layout(shared_data, tmp_path):
    seq = shared_data / "3dmatch" / "seq-01"
    if not seq.is_dir():
        pytest.skip("3dmatch sample not available")
    out = tmp_path / "3dm"
    s = _run(seq, out, fuse=False, max_frames=3)
    names = sorted(p.name for p in (out / "depth").glob("*.png"))
    assert s.frames_predicted == len(names) >= 1
    assert all(n.startswith("frame-") and n.endswith(".png") and ".color" not in n for n in names)
    assert sorted(p.name for p in (out / "prior").glob("*.png")) == names
    with Image.open(out / "depth" / names[0]) as im:
        assert im.size == Image.open(next(seq.glob("*.color.png"))).size


def test_still_camera_warns_and_writes_finite_depth(sample_dir, tmp_path):
    seq = tmp_path / "still"
    shutil.copytree(sample_dir, seq)
    lines = (seq / "poses.txt").read_text().splitlines()
    (seq / "poses.txt").write_text("\n".join([lines[0]] * len(lines)) + "\n")  # zero baseline everywhere
    with pytest.warns(UserWarning, match="camera motion"):
        s = _run(seq, tmp_path / "out", max_frames=3, fuse=False)
    assert s.frames_predicted == 2
    entries = json.loads((tmp_path / "out" / "frames.json").read_text())["frames"]
    assert all(e["max_baseline_m"] == 0.0 for e in entries)
    d, _ = _png(tmp_path / "out" / "depth" / f"{entries[-1]['frame_id']}.png")
    assert (d > 0).all()


def test_a_prior_that_ships_its_weights_is_never_random_by_default(sample_dir, tmp_path):
    """``--model geometric --prior learned`` (and the network's defaults) load the shipped learned prior,
    not a randomly initialised one."""
    from monoprior.pipeline.job import load_models

    m = load_models(RunConfig.from_options(str(sample_dir), str(tmp_path / "o"), model="geometric", prior="learned"), "cpu")
    assert m.prior.name == "learned" and "random" not in m.prior.cache_key
    m = load_models(RunConfig.from_options(str(sample_dir), str(tmp_path / "o"), model="mpf", prior="learned"), "cpu")
    assert "random" not in m.prior.cache_key


def test_size_auto_runs_a_portrait_crop_unsquashed(sample_dir, tmp_path):
    """--size auto (the default) runs a portrait frame at the trained pixel count in its own shape (the
    tiny 128x96 network at 96x128, the hybrid's plane sweep with it); --size trained squashes it to
    128x96; both are scored against the whole GT through its own camera; a bad size is one line."""
    from monoprior.io.errors import InputError

    runs = {}
    for size in ("auto", "trained"):
        out = tmp_path / size
        summary = _run(sample_dir, out, model="hybrid", crop="35,0,90,120", size=size, max_frames=8)
        assert ("input size 96x128 (the 90x120 frames' shape" in (summary.note or "")) == (size == "auto")
        fp = json.loads((out / "run.json").read_text())["fingerprint"]
        runs[size] = fp
        m = json.loads((out / "metrics.json").read_text())
        assert m["num_frames"] >= 3 and np.isfinite(m["depth"]["prediction"]["abs_rel"])
        with Image.open(next(iter(sorted((out / "depth").glob("*.png"))))) as im:
            assert im.size == (90, 120)  # written at the cropped frame's size
    mc, sc = runs["auto"]["model_config"], runs["auto"]["sweep_config"]
    assert (mc["image_width"], mc["image_height"]) == (96, 128) == (sc["image_width"], sc["image_height"])
    mc = runs["trained"]["model_config"]
    assert (mc["image_width"], mc["image_height"]) == (128, 96)
    with pytest.raises(InputError, match="size: must be auto, trained or WxH"):
        _run(sample_dir, tmp_path / "bad", size="100x7")
    with pytest.raises(InputError, match="multiples of 32"):
        _run(sample_dir, tmp_path / "bad2", size="144x96")


def test_crop_of_frames_without_poses_is_one_line(tmp_path):
    """SfM reads a video or photo folder whole, so --crop there is refused before anything runs."""
    from monoprior.io.errors import InputError

    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(3):
        Image.fromarray(np.full((48, 64, 3), 40 * i, np.uint8)).save(photos / f"{i}.png")
    with pytest.raises(InputError, match="--crop needs posed frames"):
        _run(photos, tmp_path / "out", crop="0,0,32,32")
    assert not (tmp_path / "out").exists()


def test_flip_runs_the_mirrored_tuple_too(sample_dir, tmp_path):
    """The network's flip average is run's default (flip None: on for a network): it changes the depth (the
    mean with its mirror image's) and records the mirrored pass's time per keyframe; --no-flip (False) runs
    one pass; --flip (True) is refused by --model geometric, which has no network, whose default runs."""
    from monoprior.io.errors import InputError

    a, b = tmp_path / "a", tmp_path / "b"
    _run(sample_dir, a, max_frames=6, flip=False)
    _run(sample_dir, b, max_frames=6)
    ents = json.loads((b / "frames.json").read_text())["frames"]
    assert all(e["timings"]["model.flip"] > 0 for e in ents)
    assert not any("model.flip" in e["timings"] for e in json.loads((a / "frames.json").read_text())["frames"])
    assert json.loads((b / "run.json").read_text())["config"]["estimator"]["flip"] is None
    assert "(the test-time flip average" in (b / "report.html").read_text() and "no flip average" in (a / "report.html").read_text()
    differ = [fid for fid in (e["frame_id"] for e in ents)
              if not np.array_equal(_png(a / "depth" / f"{fid}.png")[0], _png(b / "depth" / f"{fid}.png")[0])]
    assert len(differ) == len(ents) >= 3
    with pytest.raises(InputError, match="--flip averages the network"):
        _run(sample_dir, tmp_path / "g", model="geometric", weights=None, flip=True)


def test_evaluating_a_cropped_run_needs_its_crop(sample_dir, tmp_path):
    """monoprior evaluate of a --crop run scores the same figures as the run given the same crop, and
    says in one line why it cannot without it (the maps would be misaligned)."""
    from monoprior.evaluation.protocol import evaluate_outputs
    from monoprior.io.errors import InputError

    out = tmp_path / "c"
    _run(sample_dir, out, crop="20,10,120,100", max_frames=6, fuse=False)
    m = json.loads((out / "metrics.json").read_text())
    again = evaluate_outputs(str(sample_dir), str(out), reader_options={"crop": "20,10,120,100", "max_frames": 6})
    assert again["depth"]["prediction"]["abs_rel"] == pytest.approx(m["depth"]["prediction"]["abs_rel"], rel=1e-6)
    with pytest.raises(InputError, match=r"the run cropped the frames with --crop 20,10,120,100"):
        evaluate_outputs(str(sample_dir), str(out), reader_options={"max_frames": 6})
    (out / "run.json").unlink()  # without the run's record, the shape still tells
    with pytest.raises(InputError, match=r"is 120x100 but the sequence's colour frames are 160x120"):
        evaluate_outputs(str(sample_dir), str(out), reader_options={"max_frames": 6})
