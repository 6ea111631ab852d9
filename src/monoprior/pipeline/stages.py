"""Construction of a run's stages (the frame source, the sinks and their worker) from its options."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from monoprior.evaluation.protocol import REFERENCE_VOXEL_M, FrameEvaluator, GTReference, make_run_fuser

from .sinks import CostVolumeMetrics, DepthFilterStage, DepthWriter, FrameMetrics, FramesLog, MeshFuser, Sinks, Thumbs, ViewAverageStage
from .source import FrameSource
from .workers import StageClock, Worker

PREFETCH_FRAMES = 4  # frames the source reads ahead
MAX_PENDING_FRAMES = 6  # predicted frames the sinks may lag behind the network


@dataclass
class Stages:
    source: FrameSource
    sinks: Sinks
    worker: Worker
    bar: object  # tqdm
    fuser: object | None
    gt_fuser: object | None
    evaluator: FrameEvaluator | None
    thumbs: Thumbs
    cost_volume_metrics: bool = False  # the estimator keeps the volumes of frames with GT for CostVolumeMetrics

    def close(self) -> None:
        """Let the worker finish what it was given, close the progress bar, save frames.json."""
        try:
            self.worker.close()
        finally:
            self.bar.close()
            if self.sinks.log.entries:
                self.sinks.log.write(False)


def build_stages(cfg, seq, m, est, state, clock: StageClock) -> Stages:
    from tqdm import tqdm

    out = Path(cfg.out)
    mcfg = m.model.cfg
    fuse_hw = (mcfg.image_height // 2, mcfg.image_width // 2)  # the model's s0 output size
    has_gt = seq.has_depth
    with_prior = m.prior.name != "none"
    # the estimator's own selector, run ahead in the source's thread (the estimator gets each decision)
    source = FrameSource(seq, est.selector, est.prepare, want_gt=state.evaluated,
                         resume=state.lookup if cfg.resume else None, prefetch=0 if cfg.serial else PREFETCH_FRAMES)
    holdout = float(getattr(m.prior, "holdout_cell", 0.0) or 0.0)  # the sensor prior's withheld cells: scored alone
    score_mask = None
    if holdout > 0:
        from functools import partial

        from monoprior.priors.sensor import holdout_mask_hw

        score_mask = partial(holdout_mask_hw, cell=holdout)
    evaluator = FrameEvaluator(seq.name, with_prior=with_prior, score_mask=score_mask, gt_range_m=cfg.evaluation.eval_range) if has_gt else None
    fuser = make_run_fuser(cfg.fusion.voxel_size, cfg.fusion.max_depth, est.device) if cfg.fusion.fuse else None
    scale = float(getattr(m.depth_range, "scale", 1.0) or 1.0)  # the GT reference's voxel follows the scene's scale
    gt_fuser = (GTReference(cfg.fusion.max_depth, est.device, voxel_size=REFERENCE_VOXEL_M / scale, load_depth=seq.load_depth)
                if (cfg.fusion.fuse and has_gt and not cfg.evaluation.gt_mesh) else None)  # fused at the end of the run
    thumbs = Thumbs(len(seq), cfg.evaluation.report_frames)
    log = FramesLog(out / "frames.json", {"sequence": str(cfg.sequence), "name": seq.name, "format": seq.format,
                                          "num_frames": len(seq), "untrained": m.untrained, "selection": cfg.frames})
    aux = bool(cfg.fuse_geometric)
    sinks = Sinks(DepthWriter(out, clock, fuse_hw, aux, pred_dir=cfg.own_depth_dir), CostVolumeMetrics(clock),
                  DepthFilterStage(out, clock, cfg.filtering, *cfg.filter_configs(), aux=aux, aux_only=cfg.geometric_mesh_only),
                  MeshFuser(fuser, gt_fuser, clock, fuse_hw, fuse_filtered=cfg.filtering and not cfg.filter.fuse_unfiltered),
                  FrameMetrics(evaluator, thumbs, clock, with_prior), log, ViewAverageStage(out, clock, cfg.view_average_config(), fuse_single=cfg.fuse_single_view))
    worker = Worker(serial=cfg.serial, max_pending=MAX_PENDING_FRAMES, clock=clock)
    bar = tqdm(total=len(seq), desc="monoprior run", unit="frame", disable=not cfg.progress, file=sys.stderr,
               dynamic_ncols=True, leave=False)
    return Stages(source, sinks, worker, bar, fuser, gt_fuser, evaluator, thumbs, cfg.evaluation.cost_volume_metrics)


__all__ = ["MAX_PENDING_FRAMES", "PREFETCH_FRAMES", "Stages", "build_stages"]
