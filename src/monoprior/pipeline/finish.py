"""The end of a run: the mesh, ``metrics.json``, the timing summary, ``report.html``."""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

from monoprior.evaluation.protocol import cost_volume_summary, guess_dataset, mesh_result
from monoprior.io.atomic import atomic_path, finite_json, write_json_atomic

from .config import RunSummary
from .workers import StageClock

# the critical-path stages in the order a frame meets them
CRITICAL_ORDER = ("load", "prepare", "matching_features", "prior", "model", "sinks (waiting)", "finish")


def _export_mesh(mesh, path: Path) -> None:
    with atomic_path(path) as tmp:
        mesh.export(str(tmp), file_type="ply")


def mesh_and_metrics(cfg, seq, st, counts, untrained: bool, model: str = "mpf", depth_range=None, sfm=None):
    """``(mesh as written or None, mesh metrics or None, metrics dict or None)``; writes mesh.ply and metrics.json."""
    import trimesh

    out = Path(cfg.out)
    mesh = mesh_res = None
    if st.fuser is not None:
        _export_mesh(st.fuser.extract_mesh(), out / "mesh.ply")
        # metrics and the render use the mesh as written (so `monoprior evaluate` gives the same numbers)
        mesh = trimesh.load(str(out / "mesh.ply"), force="mesh", process=False)
        mesh_res = mesh_result(mesh, cfg.evaluation.gt_mesh, st.gt_fuser, cfg.evaluation.mesh_samples)
    if st.evaluator is None and mesh_res is None:
        return mesh, None, None
    metrics = st.evaluator.results() if st.evaluator is not None else {"depth": {}}
    metrics.update({"sequence": str(cfg.sequence), "dataset": guess_dataset(seq), "format": seq.format,
                    "untrained": untrained, "model": model, "gt_unreadable_frames": counts.gt_unreadable})
    if cfg.adaptation:
        metrics["adaptation"] = cfg.adaptation
    if depth_range is not None:
        metrics["depth_range"] = depth_range.as_dict()
    if sfm is not None:
        metrics["sfm"] = sfm.as_dict()
    if mesh_res is not None:
        metrics["mesh"] = {"prediction": mesh_res}
    cvs = cost_volume_summary(st.sinks.log.entries)
    if cvs is not None:
        metrics["cost_volume"] = cvs
    write_json_atomic(out / "metrics.json", finite_json(metrics))
    return mesh, mesh_res, metrics


def timing_tables(clock: StageClock, n_computed: int) -> tuple[dict, dict, dict, dict]:
    """Per computed frame: critical-path seconds by stage (they sum to the loop's wall time), work
    wall seconds by stage (in any thread), the network's sections, and the CPU seconds of the stages
    that record them."""
    n = max(n_computed, 1)
    crit = {k: clock.critical[k] / n for k in CRITICAL_ORDER if k in clock.critical}
    crit.update({k: v / n for k, v in clock.critical.items() if k not in crit})
    work = {k: v / n for k, v in clock.work.items() if not k.startswith("model.")}
    sections = {k[6:]: v / n for k, v in clock.work.items() if k.startswith("model.")}
    cpu = {k: v / n for k, v in clock.cpu.items()}
    return crit, work, sections, cpu


def interval_stats(clock: StageClock, t_start: float) -> dict:
    """The main loop's seconds per computed frame (median and mean of the intervals between frames
    leaving it) and the start-up before it."""
    iv = clock.frame_intervals()
    return {"frame_interval_median_s": statistics.median(iv) if iv else None,
            "frame_interval_mean_s": statistics.fmean(iv) if iv else None,
            "startup_s": (clock.marks[0] - t_start) if clock.marks else None}


def estimator_line(m) -> str:
    """Which estimator ran (``--model``), in words."""
    if m.kind == "geometric":
        return "geometric: the training-free plane sweep (--model geometric)"
    flip = ("; the network's depth is the mean of its predictions for the tuple and its mirror image (the test-time flip "
            "average, run's default; --no-flip: one pass)" if getattr(m.model, "flip_average", False) else
            "; one pass of the network (no flip average)")
    if m.kind == "hybrid":
        return (f"hybrid ({m.model.hybrid_cfg.mode}): the plane sweep's matches give the metric scale, the network's depth "
                "the structure where nothing matched (--model hybrid, run's default: the best of the estimators measured on "
                "the validation sets, README)" + flip)
    return "mpf: the MPF network alone (--model mpf)" + flip


def mesh_line(cfg) -> str:
    """What the mesh fuses (``--mesh-from``), in words."""
    if not cfg.fusion.fuse:
        return "none (--no-fuse)"
    if cfg.mesh_from == "matches":
        return ("the plane sweep's kept matches and the network's depth rescaled locally to them in their holes, "
                "filtered (--mesh-from matches; the hybrid's default, chosen on the validation meshes, README)")
    if cfg.geometric_mesh_only:
        return "the plane sweep's filtered depth alone (--mesh-from sweep)"
    if cfg.fuse_geometric:
        return "the plane sweep's filtered depth, the estimator's filtered depth in its holes (--mesh-from both)"
    if cfg.filtering and not cfg.filter.fuse_unfiltered:
        return "the estimator's filtered depth (--filter)"
    return "the estimator's depth"


def scale_summary(entries: list[dict]) -> dict | None:
    """Where the predicted frames' metric scale came from (their ``frames.json`` ``scale``: the hybrid),
    or None for a model that does not rescale."""
    import numpy as np

    sc = [e["scale"] for e in entries if isinstance(e.get("scale"), dict)]
    if not sc:
        return None
    sweep = np.array([s["factor"] for s in sc if s.get("from") == "sweep"], dtype=float)
    out = {"frames": len(sc), "from_sweep": int(len(sweep)), "fallback": len(sc) - int(len(sweep))}
    if len(sweep):
        out.update(median_factor=float(np.median(sweep)), min_factor=float(sweep.min()), max_factor=float(sweep.max()))
    w = np.array([s["sweep_weight"] for s in sc if s.get("from") == "sweep" and s.get("sweep_weight") is not None], dtype=float)
    if len(w):  # HybridConfig.network_scale_sigma: how far the sweep's scale was trusted against the network's
        out.update(median_sweep_weight=float(np.median(w)), frames_leaning_on_network=int((w < 0.5).sum()))
    far = np.array([s["far_extended"] for s in sc if s.get("far_extended") is not None], dtype=float)
    if len(far):  # HybridConfig.far_weights: the share of pixels the far-range network extended
        out.update(far_extended_mean=float(far.mean()), far_frames=int((far > 0).sum()))
    return out


def far_line(summary: dict | None, weights: str | None, fraction: float = 0.8) -> str | None:
    """The report's line for the far-range network's part of :func:`scale_summary` (None without one);
    ``fraction``: the hybrid's ``far_fraction``."""
    if not summary or summary.get("far_extended_mean") is None:
        return None
    name = f" {Path(weights).stem!r}" if weights else ""
    return (f"the far-range network{name} gave the depth of {100 * summary['far_extended_mean']:.1f} % of the pixels (mean over "
            f"the predicted frames; {summary['far_frames']} of {summary['frames']} frames had any), where either network put "
            f"them beyond {100 * fraction:g} % of the network's planes (--estimator.hybrid.far-weights)")


def scale_line(summary: dict | None, fallback: str = "prior") -> str | None:
    """The report's line for :func:`scale_summary`."""
    if not summary:
        return None
    line = f"from the plane sweep's kept matches on {summary['from_sweep']} of {summary['frames']} predicted frames"
    if summary["from_sweep"]:
        line += (f" (the network's depth times {summary['median_factor']:.3f}, median; "
                 f"{summary['min_factor']:.3f}-{summary['max_factor']:.3f})")
    if summary.get("median_sweep_weight") is not None:
        line += (f"; weighed against the network's own scale by the sources' agreement: the sweep's weight "
                 f"{summary['median_sweep_weight']:.2f} (median), under 0.5 on {summary['frames_leaning_on_network']} frames")
    if summary["fallback"]:
        line += (f"; {summary['fallback']} with too few matches took the "
                 + ("monocular prior's scale" if fallback == "prior" else "network's own scale"))
    return line


def sensor_prior_line(prior, has_gt: bool) -> str:
    """What ``--prior sensor`` gave the network and what the scores mean, in words."""
    cell = float(getattr(prior, "holdout_cell", 0.0) or 0.0)
    s = "the capture's own depth maps (sensor)"
    if cell > 0:
        return (s + f", a checkerboard of cells ({cell:g} in normalised image units) withheld from it; the depth "
                "metrics score the withheld pixels only, where the network had no sensor depth (the prior row: the "
                "nearest given sensor value)")
    if has_gt:
        return (s + "; the same maps are the ground truth, so the depth metrics score the network on what it was "
                "given (not an accuracy: use --sensor-holdout)")
    return s


_MEAN_WORDS = {"depth": "", "log": ", a geometric mean", "inverse": ", a harmonic mean (of inverse depths)"}  # --view-space


def pose_jitter_line(cfg, seq, scale: float = 1.0) -> tuple[str, str | None] | None:
    """``(the report's line, a warning or None)`` on the poses' jitter as read (``monoprior inspect``'s
    "pose jitter": the camera centres' residual against the quadratic fit of ``--smooth-poses 3``);
    the warning above :data:`monoprior.io.inspect.JITTER_HINT_M` with metric poses (times the run's
    depth-range ``scale`` where it is above 1 and ``--scaled-jitter-trigger`` counts it so, as the trigger
    does), where neither ``--smooth-poses`` nor ``--view-space`` answers it. None below 8 poses."""
    from monoprior.io.inspect import JITTER_HINT_M, centre_jitter_m, jitter_fires, jitter_words

    j = centre_jitter_m(seq)
    if j is None:
        return None
    if not seq.scale_known:
        return f"{j:.4g} units per axis (poses of arbitrary scale)", None
    line = (f"{1000 * j:.2f} mm per axis (the camera centres' RMS residual of a quadratic fit over 7 frames"
            + (f", after --smooth-poses {cfg.reader.smooth_poses}" if cfg.reader.smooth_poses else "") + ")")
    scale = scale if cfg.poses.scaled_trigger else 1.0
    if not jitter_fires(j, scale) or cfg.reader.smooth_poses or cfg.views.space is not None:
        return line, None
    return line, (f"The poses jitter by {jitter_words(j, scale)}, above the {1000 * JITTER_HINT_M:g} mm that smooth "
                  "hand-held motion leaves: per-frame tracking noise biases the plane sweep's scale, and the default's, "
                  "on short baselines. Smooth them with --smooth-poses 3 (what the default run does above this; --online and "
                  "--smooth-poses 0 read them as given) or try --view-space inverse (README \"Pose error\").")


def held_out_phrase(card: dict) -> str:
    """What an adaptation's card (or run.json's ``adaptation``) says of its held-out check, in words."""
    if not card.get("held_out_tuples"):
        return "none held out (too few tuples): no early stopping, no check of the adapted weights"

    def f(v):
        return "n/a" if v is None else f"{v:.4f}"

    return f"held-out pseudo-label log-L1 {f(card.get('held_out_pseudo_l1_before'))} -> {f(card.get('held_out_pseudo_l1_after'))}"


def _info(cfg, seq, m, summary: RunSummary, device, metrics, scale: dict | None = None, jitter: str | None = None) -> dict:
    mcfg = m.model.cfg
    info = {"sequence": str(cfg.sequence), "format": seq.format, "frames read": summary.frames_read,
            "frames predicted": summary.frames_predicted, "selection": cfg.frames, "skipped frames": summary.frames_skipped,
            "weights": "UNTRAINED (random init, seed %d): depth is meaningless" % cfg.seed if m.untrained
            else "none: training-free geometric estimator (plane-sweep ZNCC)" if m.geometric
            else (f"{m.weights_spec} ({m.weights_path})" if str(m.weights_spec) != str(m.weights_path) else str(m.weights_path)),
            "estimator": estimator_line(m), "mesh": mesh_line(cfg),
            "model": f"{mcfg.name} ({mcfg.image_width}x{mcfg.image_height}, {mcfg.ablation})", "prior": m.prior.cache_key,
            "device": str(device), "threads": f"{cfg.threads or 'default'} torch threads; sinks "
                                                f"{'in the main thread (serial)' if cfg.serial else 'in one background thread'}",
            "run time": f"{summary.seconds:.1f} s ({summary.frames_read / max(summary.seconds, 1e-9):.2f} frames/s)"}
    if m.prior.name == "sensor":
        info["prior"] = sensor_prior_line(m.prior, seq.has_depth)
    if m.sfm is not None:
        info["poses"] = m.sfm.line()
    if jitter is not None:
        info["pose jitter"] = jitter
    if m.depth_range is not None:
        info["depth range"] = m.depth_range.line() + f"; TSDF voxel {100 * cfg.fusion.voxel_size:.3g} cm up to {cfg.fusion.max_depth:.3g} m"
    if cfg.evaluation.eval_range is not None:
        info["depth metrics"] = (f"GT between {cfg.evaluation.eval_range[0]:.3g} and {cfg.evaluation.eval_range[1]:.3g} m, not SimpleRecon's 0.5-10 m "
                                 "(given with --eval-range, or SimpleRecon's scaled with the scene's depth range)")
    va = cfg.view_average_config()
    info["view averaging"] = (f"each keyframe's depth averaged with those of the {va.window} keyframes before and after it that agree "
                              f"within {100 * va.rel_threshold:.0f} %{_MEAN_WORDS[va.average_space]} (OUT/depth_single/: each keyframe's own)"
                              if va is not None
                              else "off (--view-window 0, --online): each keyframe's own depth")
    if scale:  # the hybrid's
        info["metric scale"] = scale_line(scale, m.model.hybrid_cfg.fallback_scale)
        far = far_line(scale, getattr(m.model, "far_weights_path", None), m.model.hybrid_cfg.far_fraction)
        if far:
            info["far range"] = far
    if m.pose_refine is not None:
        why = m.pose_refine.get("why")
        info["pose refinement"] = f"{m.pose_refine.get('line')} (OUT/pose_refine/refined.json)" + (f"; {why}" if why else "")
    a = cfg.adaptation
    if a and a.get("ran") is False:
        info["test-time adaptation"] = f"none: {a.get('why')}"
    elif a:
        info["test-time adaptation"] = (f"{a.get('steps')} steps in {a.get('seconds', 0):.0f} s on {a.get('tuples')} tuples "
                                        f"({a.get('stop_reason')}); {held_out_phrase(a)}; "
                                        f"from {(a.get('base') or {}).get('weights')}")
    if metrics and metrics.get("prediction_coverage") is not None:
        cov = f"prediction {100 * metrics['prediction_coverage']:.1f}%"
        if metrics.get("prior_coverage") is not None:
            cov += f", prior {100 * metrics['prior_coverage']:.1f}%"
        info["valid-GT pixels with a value"] = cov
    return info


def write_run_report(cfg, seq, m, st, summary: RunSummary, device, mesh, mesh_res, metrics, work, sections, cpu=None,
                     scale: dict | None = None) -> None:
    from monoprior.evaluation.report import MeshView, Report, render_mesh_view, write_report

    jitter_line, jitter_warning = pose_jitter_line(cfg, seq, m.depth_range.scale if m.depth_range is not None else 1.0) or (None, None)
    if jitter_warning:
        print(f"monoprior run: warning: {jitter_warning}", file=sys.stderr)
    rows = dict((metrics or {}).get("depth") or {})
    rows.update({f"{k} (masked: own pixels only)": v for k, v in ((metrics or {}).get("depth_masked") or {}).items()})
    report = Report(title=f"monoprior run: {seq.name}", frames=st.thumbs.frames, metrics=rows, timings=summary.timings,
                    work_timings=work, cpu_timings=cpu or {}, sub_timings=sections, info=_info(cfg, seq, m, summary, device, metrics, scale, jitter_line),
                    warnings=(["The MPF weights are untrained (random initialisation): the predicted depth is "
                               "meaningless. Pass --weights."] if m.untrained else [])
                    + ([jitter_warning] if jitter_warning else []),
                    mesh_metrics=mesh_res, cost_volume=(metrics or {}).get("cost_volume"),
                    mesh_image=render_mesh_view(mesh) if mesh is not None else None,
                    mesh_view=MeshView.from_trimesh(mesh, [r.world_T_cam for r in seq.records]) if mesh is not None else None)
    write_report(Path(cfg.out) / "report.html", report)


def finish_run(cfg, seq, m, st, counts, clock: StageClock, device, t_start: float) -> RunSummary:
    t = time.perf_counter()
    mesh, mesh_res, metrics = mesh_and_metrics(cfg, seq, st, counts, m.untrained, m.kind, m.depth_range, m.sfm)
    entries = st.sinks.log.entries
    scale = scale_summary(entries)  # where the hybrid's frames got their metric scale (frames.json, the report)
    n_computed = len(entries) - counts.resumed
    clock.add_critical("finish", time.perf_counter() - t)  # the report below is left out of the table
    crit, work, sections, cpu = timing_tables(clock, n_computed)
    elapsed = time.perf_counter() - t_start
    summary = RunSummary(Path(cfg.out), counts.read, len(entries), counts.resumed, len(counts.skipped) + len(seq.skipped),
                         elapsed, crit, metrics, m.untrained, None if mesh is None else int(len(mesh.vertices)), m.note)
    st.sinks.log.write(True, {"seconds": elapsed, "frames_per_second": summary.frames_read / max(elapsed, 1e-9),
                              "seconds_per_computed_frame": elapsed / max(n_computed, 1), "critical_path_s": crit,
                              "work_s": work, "cpu_s": cpu, "model_sections_s": sections, **interval_stats(clock, t_start),
                              "resumed": counts.resumed, "serial": bool(cfg.serial),
                              **({"scale": scale} if scale else {})})
    write_run_report(cfg, seq, m, st, summary, device, mesh, mesh_res, metrics, work, sections, cpu, scale)
    return summary


__all__ = ["CRITICAL_ORDER", "finish_run", "interval_stats", "mesh_and_metrics", "scale_line", "scale_summary", "timing_tables"]
