"""The main job behind ``monoprior run`` (and ``monoprior demo``): online depth, TSDF mesh, report.

:func:`run_job` composes the stages (docs/interfaces.md, "pipeline"):

* :class:`~.source.FrameSource` reads the sequence in a prefetch thread, selects keyframes and
  their sources (:class:`~.online.OnlineSelector`) and reads GT depth and resumable outputs;
* :class:`~.online.OnlineDepthEstimator` runs the prior and the network in the main thread
  (``--threads`` torch threads): the only stage on the critical path by design;
* :class:`~.sinks.Sinks` (PNG writer, cost-volume metrics, optional depth filter, TSDF fuser,
  depth metrics and thumbnails, the ``frames.json`` record) run in frame order in one background
  thread (:class:`~.workers.Worker`), or inline with ``serial=True``: the files are identical;
* :mod:`.finish` extracts the mesh and writes ``metrics.json`` and ``report.html``.

Outputs under ``out``: ``depth/<frame_id>.png`` and ``prior/<frame_id>.png`` (uint16 mm at the
colour resolution, 0 = no value; ``depth/`` averaged over neighbouring keyframes by default, each
keyframe's own estimate in ``depth_single/``), ``depth_filtered/`` with ``--filter``, ``frames.json`` (each
predicted frame's id, sources and per-stage seconds, and for the hybrid where its metric scale came
from; rewritten atomically every few frames),
``mesh.ply``, ``metrics.json`` when the sequence has GT depth, ``report.html`` and ``run.json``
(the options, checked on ``--resume``).

Determinism and resume: every downstream quantity is computed from the millimetres as written, an
untrained model is built from a fixed seed, and the sinks use one torch thread in both modes, so
``resume=True`` (frames whose PNGs exist are re-read, not recomputed) gives the files of an
uninterrupted run. Memory stays flat: the estimator keeps only frames that can still be sources,
the source and the worker hold a few frames each.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from monoprior.config import to_dict
from monoprior.evaluation.protocol import scaled_gt_range
from monoprior.io.errors import FrameSkippedWarning, InputError

from .config import (RUNTIME_FIELDS, RunConfig, RunSummary, UntrainedWarning, build_aux_model, build_model, build_prior, check_disk_space,
                     resolve_device)
from .finish import finish_run
from .online import OnlineConfig, OnlineDepthEstimator
from .resume import ResumeState
from .sinks import FrameResult
from .stages import build_stages
from .workers import StageClock, prepare_process

MIN_BASELINE_M = 0.01  # below this camera travel to every source, a prediction has no multi-view signal


@dataclass
class Models:
    model: object
    prior: object
    weights_spec: str | None
    weights_path: Path | None
    prior_cache: object = None
    note: str | None = None
    kind: str = "mpf"  # RunConfig.model
    depth_range: object = None  # pipeline.depth_range.DepthRange, chosen by run_job
    sfm: object = None  # pipeline.sfm.SfMRun when the poses came from SfM
    pose_refine: dict | None = None  # what --refine-poses did (OUT/pose_refine/refined.json's result)
    pose_refine_why: str | None = None  # why --refine-poses-auto refined (None: asked for, or not refined)

    @property
    def geometric(self) -> bool:
        return self.kind == "geometric"

    @property
    def untrained(self) -> bool:
        return self.weights_path is None and not self.geometric


@dataclass
class Counts:
    read: int = 0
    resumed: int = 0
    nonfinite: int = 0
    small_baseline: int = 0
    gt_unreadable: int = 0
    skipped: list = field(default_factory=list)
    scene_scale: float = 1.0  # the run's depth range (MIN_BASELINE_M holds in the scaled scene, as the buffer's threshold)


def open_sequence(cfg: RunConfig):
    """The sequence and the reader options used (InputError when it cannot be run)."""
    from monoprior.io.readers import read_sequence

    opts = cfg.reader.options()
    if cfg.reader.max_frames is not None:
        opts["max_frames"] = int(cfg.reader.max_frames)
    seq = read_sequence(cfg.sequence, format=cfg.reader.format, **opts)
    if len(seq) == 0:
        raise InputError(cfg.sequence, "the sequence has no readable frames")
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise InputError(out, "--out exists and is not a folder")
    scale = trigger_scale(cfg, seq)  # 1 unless --scaled-jitter-trigger finds a close-up
    why = auto_refinement(cfg, seq, scale)
    if cfg.poses.refine or why:  # before the smoothing: auto then measures the jitter the refined poses still have
        seq = refine_given_poses(cfg, seq)
        seq = dataclasses.replace(seq, notes=[*seq.notes, why]) if why else seq
    if cfg.reader.smooth_poses is None:  # --smooth-poses auto: smooth per-frame tracking jitter, keep other poses
        seq, opts = auto_smooth(seq, opts, scale)
    w0, h0 = seq.records[0].color_size or (640, 480)
    check_disk_space(out, len(seq), w0, h0, cfg.frames)
    return seq, opts


def trigger_scale(cfg: RunConfig, seq) -> float:
    """What the jitter trigger (:func:`auto_refinement`, :func:`auto_smooth`) multiplies the poses' jitter
    by: with ``--scaled-jitter-trigger``, the run's depth-range scale where it scales a close-up up (above 1),
    as the adaptation's jitter gate measures it (``cmd_adapt.run_adaptation``); else 1. The scale is
    :func:`run_depth_range`'s choice for the shipped networks' planes (0.25-5 m) and input size, from the wide
    plane sweep of the poses as read (the scene's depth: the poses' geometry); 1 where that finds no match."""
    from monoprior.io.inspect import centre_jitter_m

    if not cfg.poses.scaled_trigger or cfg.reader.smooth_poses is not None or not seq.scale_known or centre_jitter_m(seq) is None:
        return 1.0  # no trigger reads it: the poses are read by --smooth-poses K or 0 (--online), and never auto-refined
    from monoprior.model.config import get_config

    from .depth_range import choose_depth_range, sweep_depths

    mc = get_config("lite")  # the shipped networks' planes and trained size
    w, h = cfg.estimator.chosen_size((mc.image_width, mc.image_height), frame_size(seq), 32)

    def median():
        d = sweep_depths(seq, w, h)
        return None if d is None else float(np.median(d))

    return max(1.0, float(choose_depth_range(" ".join(cfg.depth_range), (mc.min_depth, mc.max_depth), median).scale))


def refine_given_poses(cfg: RunConfig, seq):
    """The sequence with its poses refined against its images (``--refine-poses``,
    :mod:`monoprior.io.pose_refine`; ``OUT/pose_refine/``, reused by a rerun), or as given where there is
    too little to match (the sequence's note says which)."""
    import sys

    from monoprior.io.pose_refine import refine_poses

    log = (lambda s: print(f"monoprior run: {s}", file=sys.stderr)) if cfg.progress else None
    refined, _ = refine_poses(seq, Path(cfg.out) / "pose_refine", cfg.poses.options(cfg.threads), log=log)
    return refined


AUTO_REFINE_NOTE = "poses matched against the images by --refine-poses-auto"  # marks the note that says why auto refined them (the record's line says whether they moved)


def auto_refinement(cfg: RunConfig, seq, scale: float = 1.0) -> str | None:
    """Why ``--refine-poses-auto`` (the default) refines ``seq``'s poses (a note: their metric camera centres
    jitter by more than 2 mm per axis, times ``scale``: the trigger of ``--smooth-poses auto``), or None where it does
    not: not asked, ``--refine-poses`` given, poses read otherwise than by ``--smooth-poses auto`` (a
    ``--smooth-poses K`` or 0, as ``--online`` reads them, or ``--smooth-causal``: a causal pass has no later
    frames to match), poses below the trigger, or no pycolmap (then a warning). ``scale``: what the jitter is
    compared at (:func:`trigger_scale`)."""
    if cfg.poses.refine or not cfg.poses.auto or cfg.reader.smooth_poses is not None or cfg.reader.smooth_causal:
        return None
    import importlib.util

    from monoprior.io.inspect import JITTER_HINT_M, auto_smoothing, jitter_words

    k, j = auto_smoothing(seq, scale)
    if not k:
        return None
    if importlib.util.find_spec("pycolmap") is None:
        warnings.warn(f"{cfg.sequence}: --refine-poses-auto: the poses jitter by {jitter_words(j, scale)}, but refining "
                      "them needs pycolmap (pip install 'monoprior-fusion[sfm]'); the poses are read as given", stacklevel=2)
        return None
    return (f"{AUTO_REFINE_NOTE} (their centres jitter by {jitter_words(j, scale)}, above the "
            f"{1000 * JITTER_HINT_M:g} mm smooth motion leaves; --no-refine-poses-auto reads them as given)")


def resolve_auto_refinement(cfg: RunConfig, seq, m: Models | None = None) -> RunConfig:
    """The run's config once ``--refine-poses-auto`` has refined the poses (:func:`auto_refinement`): the run
    that asks for ``--refine-poses`` from here on (its record, fingerprints and report as with the option),
    with the reason in ``m``'s note when given; otherwise ``cfg`` as it is."""
    why = next((n for n in reversed(seq.notes) if n.startswith(AUTO_REFINE_NOTE)), None)
    if cfg.poses.refine or why is None:
        return cfg
    if m is not None:
        m.note = "; ".join(x for x in (m.note, why) if x)
        m.pose_refine_why = why
    return dataclasses.replace(cfg, poses=dataclasses.replace(cfg.poses, refine=True))


def refinement_record(cfg: RunConfig, m: Models) -> dict:
    """``{"pose_refine": what --refine-poses did}`` (``OUT/pose_refine/refined.json``'s result) for run.json,
    also kept as ``m.pose_refine`` (the report's "pose refinement" line) with its line added to the run's
    note; ``{}`` without it."""
    import json

    if not cfg.poses.refine:
        return {}
    from monoprior.io.pose_refine import RECORD

    f = Path(cfg.out) / "pose_refine" / RECORD
    try:
        result = json.loads(f.read_text())["result"]
    except (OSError, ValueError, KeyError):
        return {}
    m.note = "; ".join(x for x in (m.note, result.get("line")) if x)
    if m.pose_refine_why:  # refined by --refine-poses-auto: the record says why
        result = {**result, "why": m.pose_refine_why}
    m.pose_refine = result
    return {"pose_refine": result}


AUTO_SMOOTH_NOTE = "--smooth-poses auto"  # marks the sequence's note that says why auto smoothed its poses


def auto_smooth(seq, opts: dict, scale: float = 1.0):
    """``(sequence, reader options)`` after ``--smooth-poses auto`` (:func:`monoprior.io.inspect.auto_smoothing`):
    poses whose centres jitter by more than 2 mm per axis are read as ``--smooth-poses 3`` reads them (with
    ``--smooth-causal``, its trailing fit; the options say so, as the fingerprints of the run and of its
    adaptation record), others as they are. The jitter is measured on the whole sequence, compared at
    ``scale`` (:func:`trigger_scale`)."""
    from monoprior.io.inspect import JITTER_HINT_M, auto_smoothing, jitter_words
    from monoprior.io.sequence import smooth_poses, smoothing_window

    k, j = auto_smoothing(seq, scale)
    if not k:
        return seq, opts
    causal = bool(opts.get("smooth_causal"))
    note = (f"poses smoothed over {smoothing_window(k, causal)} ({AUTO_SMOOTH_NOTE}: their centres jitter by {jitter_words(j, scale)}"
            f", above the {1000 * JITTER_HINT_M:g} mm smooth motion leaves; --smooth-poses 0 keeps them)")
    return dataclasses.replace(smooth_poses(seq, k, causal=causal), notes=[*seq.notes, note]), {**opts, "smooth_poses": k}


def resolve_auto_smoothing(cfg: RunConfig, seq, opts: dict, m: Models) -> RunConfig:
    """The run's config once ``--smooth-poses auto`` has smoothed the poses (:func:`auto_smooth`): the run
    that asks for it from here on (the report's jitter line says so), with the reason in the run's note;
    otherwise ``cfg`` as it is."""
    if cfg.reader.smooth_poses is not None or not opts.get("smooth_poses"):
        return cfg
    why = next((n for n in reversed(seq.notes) if AUTO_SMOOTH_NOTE in n), None)
    m.note = "; ".join(x for x in (m.note, why) if x)
    return dataclasses.replace(cfg, reader=dataclasses.replace(cfg.reader, smooth_poses=int(opts["smooth_poses"])))


def open_input(cfg: RunConfig):
    """``(sequence, reader options, SfMRun or None)``: a posed sequence as :func:`open_sequence`
    reads it, or a video / image folder without poses through SfM (:mod:`.sfm`)."""
    from monoprior.io.sfm import is_unposed_input

    if cfg.reader.format is None and is_unposed_input(cfg.sequence):
        import sys

        from .sfm import open_unposed

        if cfg.reader.crop is not None:
            raise InputError(cfg.sequence, "--crop needs posed frames: a video or an image folder without poses is "
                             "read whole by SfM (crop the images first)")
        out = Path(cfg.out)
        if out.exists() and not out.is_dir():
            raise InputError(out, "--out exists and is not a folder")
        log = (lambda s: print(f"monoprior run: {s}", file=sys.stderr)) if cfg.progress else None
        seq, sfm = open_unposed(cfg, log=log)
        if cfg.poses.refine:
            print("monoprior run: --refine-poses: the SfM poses are bundle-adjusted already; left as they are", file=sys.stderr)
        return seq, cfg.reader.options(), sfm
    seq, opts = open_sequence(cfg)
    return seq, opts, None


def frame_size(seq) -> tuple[int, int] | None:
    """``(width, height)`` of the sequence's first frame whose size can be known (its record's, its file's
    header, else the decoded image); None when no frame can be read."""
    from monoprior.io.images import image_size

    for r in seq.records[:8]:
        if r.color_size:
            return tuple(int(v) for v in r.color_size)
        try:
            return image_size(r.color_path)
        except Exception:  # noqa: BLE001 -- not an image file (a video frame): decode it
            pass
    for i in range(min(len(seq), 8)):
        try:
            h, w = seq[i].image.shape[:2]
            return int(w), int(h)
        except InputError:
            continue
    return None


def load_models(cfg: RunConfig, device, seq=None) -> Models:
    from monoprior.evaluation.weights_registry import default_prior_weights, resolve_prior_weights, resolve_run_defaults

    if cfg.model == "geometric":  # no MPF weights to default to; the prior only when asked for (with its own weights)
        spec, prior_name, note = cfg.estimator.weights, cfg.prior.name, None
        prior_weights = resolve_prior_weights(cfg.prior.weights) or default_prior_weights(cfg.prior.name)
    else:
        spec, prior_name, prior_weights, note = resolve_run_defaults(cfg.estimator.weights, cfg.prior.name, cfg.prior.weights)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UntrainedWarning)
        frame_wh = frame_size(seq) if seq is not None else None
        sizes = []  # (trained, chosen)

        def size(trained, multiple):
            sizes.append((tuple(trained), cfg.estimator.chosen_size(trained, frame_wh, multiple)))
            return sizes[-1][1]

        model, path = build_model(spec, cfg.network_config(), device, cfg.seed, kind=cfg.model,
                                  hybrid=cfg.estimator.hybrid, geometric=cfg.estimator.geometric, size=size,
                                  flip=cfg.estimator.flipped(), prior=prior_name)
    for w in caught:
        warnings.warn(str(w.message), w.category, stacklevel=3)
    far = getattr(model, "far_weights_path", None)
    if far is not None:  # the hybrid's far-range network (--estimator.hybrid.far-weights)
        share = f"{100 * cfg.estimator.hybrid.far_fraction:g} %"
        note = "; ".join(x for x in (note, f"the far-range network {Path(far).stem!r} extends the depth beyond {share} of the planes") if x)
    cache = None
    if cfg.prior.cache:
        from monoprior.priors import PriorCache

        cache = PriorCache(cfg.prior.cache)
    prior = build_prior(prior_name, prior_weights, device, seq=seq, sensor_holdout=cfg.prior.sensor_holdout)
    if sizes and sizes[-1][0] != sizes[-1][1]:
        (tw, th), (w, h) = sizes[-1]
        why = (f"the {frame_wh[0]}x{frame_wh[1]} frames' shape at the trained {tw}x{th}'s pixel count, --size auto"
               if cfg.estimator.input_size() == "auto" else "--size")
        note = "; ".join(x for x in (note, f"input size {w}x{h} ({why})") if x)
    return Models(model, prior, spec, path, cache, note, cfg.model)


def fingerprint(cfg: RunConfig, seq, opts: dict, m: Models) -> dict:
    """What decides the outputs' bytes (``--resume`` refuses any change): the run's resolved config
    tree without its runtime-only fields (:data:`~.config.RUNTIME_FIELDS`), and what the options
    resolved to (the sequence's path, layout and frames, the weights' hash, the model's and the
    prior's settings, the scene and SfM scales)."""
    from monoprior.config import flatten, to_dict
    from monoprior.evaluation.weights_registry import file_sha256
    from monoprior.io.atomic import finite_json
    from monoprior.model import config_to_dict

    tree = {k: v for k, v in flatten(to_dict(cfg)).items()
            if not any(k == f or k.startswith(f + ".") for f in RUNTIME_FIELDS)}
    tree.pop("sequence", None)
    for k in cfg.poses.unfingerprinted():  # the trigger's, resolved (poses.refine, reader.smooth_poses), and unasked focal options
        tree.pop(f"poses.{k}", None)
    resolved = {"sequence": str(Path(cfg.sequence).resolve()), "format": seq.format, "frames_available": len(seq),
                "reader_options": finite_json(opts),
                "weights": (f"{m.weights_path}#{file_sha256(m.weights_path)[:16]}" if m.weights_path
                            else "none (geometric)" if m.geometric else f"untrained-seed{cfg.seed}"),
                "model": cfg.model, "model_config": config_to_dict(m.model.cfg), "prior": m.prior.cache_key,
                "prior_cache": bool(cfg.prior.cache), "mesh_from": cfg.mesh_from}
    far = getattr(m.model, "far_weights_path", None)
    if far is not None:  # the far-range network "auto" resolved to (absent without one: fingerprints as before)
        resolved["far_weights"] = f"{far}#{file_sha256(far)[:16]}"
    if m.depth_range is not None and m.depth_range.scale != 1.0:
        resolved["scene_scale"] = m.depth_range.scale
    if m.sfm is not None and m.sfm.scale is not None:
        resolved["sfm_scale"] = m.sfm.scale
    if cfg.filtering:
        from dataclasses import asdict

        main, aux = ({k: v for k, v in asdict(c).items() if k != "device"} for c in cfg.filter_configs())
        resolved["filter_config"] = main
        if cfg.fuse_geometric:
            resolved["geometric_filter_config"] = aux
    if (va := cfg.view_average_config()) is not None:
        from dataclasses import asdict

        resolved["view_average_config"] = {k: v for k, v in asdict(va).items() if k != "device"}
    if cfg.model == "hybrid":
        resolved.update(sweep_config=config_to_dict(m.model.sweep.cfg), hybrid_config=config_to_dict(m.model.hybrid_cfg))
    return finite_json({"config": tree, **resolved})


def predict_frames(st, est: OnlineDepthEstimator, seq, counts: Counts, clock: StageClock) -> None:
    """The main loop: frames from the source, the network on the critical path, results to the sinks."""
    source = iter(st.source)
    clock.mark()
    while True:
        with clock.critical_path("load"):
            f = next(source, None)
        if f is None:
            return
        st.bar.update(1)
        rec = f.record
        for fid, reason in [*f.source_errors, *([(rec.frame_id, f.skip_reason)] if f.skipped else [])]:
            counts.skipped.append({"frame_id": fid, "reason": reason})
            warnings.warn(f"skipping frame {fid}: {reason}", FrameSkippedWarning, stacklevel=3)
        if f.skipped:
            continue
        counts.read += 1 - len(f.source_errors)  # an earlier frame that failed late was counted as read
        for j, prepared in f.late.items():
            est.add_pixels(j, prepared)
        if f.gt_error is not None:
            counts.gt_unreadable += 1
            warnings.warn(f"frame {rec.frame_id}: GT depth unreadable, not evaluated ({f.gt_error})", FrameSkippedWarning, stacklevel=3)
        t = time.perf_counter()
        pred = est.feed(f.index, rec.frame_id, f.image, rec.K_color, rec.world_T_cam, compute=f.resumed is None,
                        keep_volumes=st.cost_volume_metrics and f.gt is not None, selection=f.selection, prepared=f.prepared)
        _clock_network(clock, time.perf_counter() - t, pred)
        clock.add_work("load", f.load_s, f.load_cpu_s)
        if not f.predicted:
            continue
        r = _result(f, pred, seq, counts)
        st.worker.submit(st.sinks.consume, r)
        if pred is not None:
            clock.mark()
        st.bar.set_postfix(predicted=len(st.sinks.log.entries), refresh=False)


def _clock_network(clock: StageClock, wall: float, pred) -> None:
    """The estimator's stages, all on the critical path (the main thread); the rest of ``feed``
    (adding the frame, selection bookkeeping, eviction) counts as ``prepare``."""
    stages = {k: v for k, v in (pred.timings if pred is not None else {}).items() if not k.startswith("model.")}
    for k, v in (pred.timings if pred is not None else {}).items():
        clock.add_work(k, v)
    for k, v in stages.items():
        clock.add_critical(k, v)
    rest = max(0.0, wall - sum(stages.values()))
    clock.add_critical("prepare", rest)
    clock.add_work("prepare", rest)


def _result(f, pred, seq, counts: Counts) -> FrameResult:
    srcs = f.selection.sources
    baseline = max(float(np.linalg.norm(f.record.world_T_cam[:3, 3] - seq.records[j].world_T_cam[:3, 3])) for j in srcs)
    counts.small_baseline += baseline * counts.scene_scale < MIN_BASELINE_M
    entry = {"frame_id": f.record.frame_id, "index": f.index, "keyframe": bool(f.selection.is_keyframe),
             "sources": [seq.records[j].frame_id for j in srcs], "max_baseline_m": baseline}
    if f.resumed is not None:
        counts.resumed += 1
        pred_mm, prior_mm, old, aux_mm = f.resumed
        entry.update(timings=old.get("timings"), **{k: old[k] for k in ("cost_volume", "scale") if k in old}, resumed=True)
        return FrameResult(f, entry, None, pred_mm, prior_mm, aux_mm=aux_mm)
    counts.nonfinite += pred.nonfinite
    entry["timings"] = {"load": f.load_s, **{k: v for k, v in pred.timings.items()}}
    if pred.scale is not None:  # the hybrid: where this frame's metric scale came from
        entry["scale"] = pred.scale
    return FrameResult(f, entry, pred)


def _warn_counts(counts: Counts, n_predicted: int) -> None:
    if not n_predicted:
        warnings.warn("no frame was predicted (too few frames with valid poses, or no camera motion)", stacklevel=3)
    if counts.small_baseline:
        warnings.warn(f"{counts.small_baseline} predicted frame(s) had less than {100 * MIN_BASELINE_M / counts.scene_scale:.2g} cm of camera "
                      "motion to all their sources (pure rotation or a still camera): multi-view matching has nothing to "
                      "work with there, so their depth rests on the monocular cues alone", stacklevel=3)
    if counts.nonfinite:
        warnings.warn(f"{counts.nonfinite} predicted pixels were not finite and were written as 0 (no depth)", stacklevel=3)


def run_depth_range(cfg: RunConfig, seq, m: Models, device):
    """The run's :class:`~.depth_range.DepthRange` (``cfg.depth_range``; ``auto`` reads the prior on
    three frames)."""
    from .depth_range import FAR_QUANTILE, choose_depth_range, prior_median_depth, sweep_depths
    from .online import prepare_frame

    mc = m.model.cfg
    planes = (float(getattr(mc, "min_depth", 0.25)), float(getattr(mc, "max_depth", 5.0)))

    def prepare(img, K):
        return prepare_frame(img, K, mc.image_width, mc.image_height, device)

    def median():
        if m.prior.name != "sensor":
            d = sweep_depths(seq, mc.image_width, mc.image_height, device)
            if d is not None:
                return float(np.median(d)), "the plane sweep's", float(np.percentile(d, FAR_QUANTILE))
        return prior_median_depth(seq, m.prior, prepare), "the sensor's" if m.prior.name == "sensor" else "the prior's"

    chosen = choose_depth_range(" ".join(cfg.depth_range), planes, median)
    far_net = getattr(m.model, "far_network", None)
    if far_net is not None:  # the hybrid's far-range network reaches past the planes (in the scene's real metres)
        chosen = dataclasses.replace(chosen, extended_m=far_net.cfg.max_depth / chosen.scale)
    return chosen


def run_job(cfg: RunConfig) -> RunSummary:
    """Run the main job (module docstring). Bad input raises InputError; bad frames are skipped."""
    t_start = time.perf_counter()
    cfg.check()
    given = {**to_dict(cfg), "sequence": str(Path(cfg.sequence).resolve())}  # run.json's "config": --config repeats the run
    prepare_process(cfg.threads)
    device = resolve_device(cfg.device)
    seq, opts, sfm = open_input(cfg)
    m = load_models(cfg, device, seq)
    cfg = resolve_auto_smoothing(resolve_auto_refinement(cfg, seq, m), seq, opts, m)
    if sfm is not None:
        from .sfm import set_metric_scale

        seq = set_metric_scale(seq, sfm, m, device)
    m.depth_range = run_depth_range(cfg, seq, m, device)
    if m.depth_range.scale != 1.0 or m.depth_range.far_cut:  # a scaled scene, or one whose far end the planes cut
        m.note = "; ".join(x for x in (m.note, "depth range: " + m.depth_range.line()) if x)
    voxel, max_depth = cfg.fusion_settings(m.depth_range.scale)
    eval_range = cfg.evaluation.eval_range
    if eval_range is None:  # SimpleRecon's 0.5-10 m, scaled with the scene
        eval_range = scaled_gt_range(m.depth_range.scale)
    # concrete from here on
    cfg = dataclasses.replace(cfg, fusion=dataclasses.replace(cfg.fusion, voxel_size=voxel, max_depth=max_depth),
                              evaluation=dataclasses.replace(cfg.evaluation, eval_range=eval_range))
    out = Path(cfg.out)
    evaluated = (lambda rec: rec.depth_path is not None) if seq.has_depth else (lambda rec: False)
    state = ResumeState(out, fingerprint(cfg, seq, opts, m), cfg.resume, evaluated, cfg.evaluation.cost_volume_metrics,
                        aux=cfg.fuse_geometric, pred_dir=cfg.own_depth_dir)
    extra = {"config": given, "depth_range": m.depth_range.as_dict(), "voxel_size": cfg.fusion.voxel_size, "fusion_max_depth": cfg.fusion.max_depth,
             **refinement_record(cfg, m)}
    if m.sfm is not None:
        extra["sfm"] = m.sfm.as_dict()
    if cfg.adaptation:
        extra["adaptation"] = cfg.adaptation
    state.prepare(m.untrained, extra=extra)
    est = OnlineDepthEstimator(m.model, m.prior, OnlineConfig(frames=cfg.frames, seed=cfg.seed, scene_scale=m.depth_range.scale),
                               device=device,
                               prior_cache=m.prior_cache, sequence_name=str(Path(cfg.sequence).resolve()),
                               aux_model=build_aux_model(m.model.cfg, cfg.estimator.geometric) if cfg.fuse_geometric and cfg.model == "mpf" else None,
                               aux_output=cfg.aux_output if cfg.fuse_geometric and cfg.model == "hybrid" else None)
    clock = StageClock()
    counts = Counts(scene_scale=m.depth_range.scale)
    st = build_stages(cfg, seq, m, est, state, clock)
    st.sinks.log.skipped = counts.skipped
    try:
        predict_frames(st, est, seq, counts, clock)
        st.worker.submit(st.sinks.close)
        st.worker.drain()
    finally:
        st.close()
    _warn_counts(counts, len(st.sinks.log.entries))
    summary = finish_run(cfg, seq, m, st, counts, clock, device, t_start)
    if m.sfm is not None and len(m.sfm.result.models) > 1:  # the SfM's other models, each its own run
        from .sfm import run_other_models

        others = run_other_models(cfg, m.sfm, m.prior, m.model.cfg, device, run_job)
        summary.note = "; ".join(x for x in (summary.note, f"{len(others)} more SfM model(s) run in {out / 'models'}") if x)
    return summary


__all__ = ["MIN_BASELINE_M", "run_job"]
