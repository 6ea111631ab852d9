"""The sinks of the run: everything done with a predicted frame after the network.

Each sink has one contract, ``put(result)`` for each predicted frame in frame order (and
``close()`` once at the end); :class:`Sinks` chains them for the background worker:

1. :class:`DepthWriter`: the prediction and the prior as uint16 mm PNGs at the colour resolution
   (nearest upsampling, 0 = no value). Every later stage uses the millimetres exactly as written,
   so a resumed frame (re-read from its PNGs) gives the same downstream numbers.
   With view averaging (the default; ``--view-window 0`` / ``--online`` turn it off) the estimator's
   own map goes to ``depth_single/`` (the resume record) and ``depth/`` is written by the next stage.
2. :class:`CostVolumeMetrics`: the Table 7 metrics of the network's volumes against GT.
3. :class:`ViewAverageStage`: each keyframe's depth averaged with its neighbours' where they agree
   (:func:`monoprior.fusion.consistency.view_average_config`); it releases a frame once the ``window``
   keyframes after it have come, writes ``depth/`` (and each pixel's view confidence, ``confidence/``) and
   hands it on: every stage after it sees the averaged map.
4. :class:`DepthFilterStage` (``--filter``): the depth-consistency filter; it may emit a frame later
   (once its neighbour window is complete), so the stages after it receive frames when it lets them go.
5. :class:`MeshFuser`: TSDF fusion of the predicted (or filtered) depth; the frames whose GT depth
   makes the reference mesh are queued (the reference is fused from them at the end of the run).
6. :class:`FrameMetrics`: depth metrics (:class:`~monoprior.evaluation.protocol.FrameEvaluator`)
   and the report's thumbnails.
7. :class:`FramesLog`: ``frames.json``, rewritten atomically every few frames (the resume record).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from monoprior.evaluation.protocol import FrameEvaluator, frame_cameras, scale_K
from monoprior.geometry import resize_nearest
from monoprior.io.atomic import finite_json, write_json_atomic
from monoprior.io.images import depth_to_uint16_mm, mm_to_m, write_confidence_png, write_mm_png

from .source import SourceFrame
from .workers import StageClock

CONFIDENCE_DIR = "confidence"  # the view averaging's per-pixel view confidence (uint8 PNG, 255 = 1)

FRAMES_JSON_EVERY = 10  # rewrite frames.json every this many predicted frames


@dataclass
class FrameResult:
    """One predicted frame on its way through the sinks."""

    frame: SourceFrame
    entry: dict  # its frames.json entry; stages add their seconds to entry["timings"]
    pred: object | None = None  # online.Prediction; None for a resumed frame
    pred_mm: np.ndarray | None = None  # as written (colour resolution)
    prior_mm: np.ndarray | None = None
    filtered_mm: np.ndarray | None = None  # --filter output, as written
    mesh_mm: np.ndarray | None = None  # what the filter keeps from when not pred_mm (the sweep's own map beside its average)
    fuse_depth_m: np.ndarray | None = None  # the written prediction at the fusion resolution (metres, 0 = none)
    fuse_K_33: np.ndarray | None = None
    aux_mm: np.ndarray | None = None  # --fuse-geometric: the plane sweep's depth as written (depth_geometric/)
    aux_fuse_m: np.ndarray | None = None  # and at the fusion resolution
    fuse_rgb: np.ndarray | None = None  # the colour at the fusion resolution (fusion_colour)
    confidence: np.ndarray | None = None  # the view confidence (float32 in [0, 1]) at the fusion resolution; confidence/ upsampled

    def fusion_colour(self) -> np.ndarray:
        """The colour image at the fusion resolution, made once for the filter and the fuser."""
        if self.fuse_rgb is None:
            self.fuse_rgb = resize_area_rgb(self.frame.image, self.fuse_depth_m.shape)
        return self.fuse_rgb

    @property
    def timings(self) -> dict | None:
        return self.entry.get("timings") if not self.entry.get("resumed") else None


def resize_area_rgb(img_hw3: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    if tuple(img_hw3.shape[:2]) == tuple(hw):
        return img_hw3
    t = torch.from_numpy(np.array(img_hw3, dtype=np.uint8, copy=True)).permute(2, 0, 1)[None].float()
    mode = "area" if (hw[0] <= img_hw3.shape[0] and hw[1] <= img_hw3.shape[1]) else "bilinear"
    out = F.interpolate(t, size=tuple(hw), mode=mode, **({} if mode == "area" else {"align_corners": False}))
    return out[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()


def mm_at(mm_hw: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Written millimetres, nearest-resized to ``hw``, as float32 metres (0 = none): what the filter
    and the fuser see."""
    return resize_nearest(mm_hw, hw).astype(np.float32) / np.float32(1000.0)


class DepthWriter:
    """Writes the estimator's map to ``pred_dir`` (``depth``, or ``depth_single`` when a later stage
    writes ``depth/``), the prior to ``prior/`` and the plane sweep's stream to ``depth_geometric/``."""

    def __init__(self, out: Path, clock: StageClock, fuse_hw: tuple[int, int], aux: bool = False, pred_dir: str = "depth"):
        self.out, self.clock, self.fuse_hw, self.pred_dir = out, clock, fuse_hw, pred_dir
        (out / pred_dir).mkdir(exist_ok=True)
        if aux:
            (out / "depth_geometric").mkdir(exist_ok=True)

    def put(self, r: FrameResult) -> None:
        f = r.frame
        H, W = f.image.shape[:2]
        if r.pred is not None:
            with self.clock.working("write", r.timings):
                # millimetres first, then nearest upsampling: the same values, 25x fewer conversions
                r.pred_mm = resize_nearest(depth_to_uint16_mm(r.pred.depth_hw), (H, W))
                r.prior_mm = resize_nearest(depth_to_uint16_mm(r.pred.prior_depth_hw), (H, W))
                write_mm_png(self.out / self.pred_dir / f"{f.record.frame_id}.png", r.pred_mm)
                write_mm_png(self.out / "prior" / f"{f.record.frame_id}.png", r.prior_mm)
                if r.pred.aux_depth_hw is not None:
                    r.aux_mm = resize_nearest(depth_to_uint16_mm(r.pred.aux_depth_hw), (H, W))
                    write_mm_png(self.out / "depth_geometric" / f"{f.record.frame_id}.png", r.aux_mm)
        # what fusion (and the filter) see: the written millimetres at the model's output resolution
        r.fuse_K_33 = scale_K(f.record.K_color, (W, H), (self.fuse_hw[1], self.fuse_hw[0]))
        r.fuse_depth_m = mm_at(r.pred_mm, self.fuse_hw)
        if r.aux_mm is not None:
            r.aux_fuse_m = mm_at(r.aux_mm, self.fuse_hw)


class CostVolumeMetrics:
    def __init__(self, clock: StageClock):
        self.clock = clock

    def put(self, r: FrameResult) -> None:
        from monoprior.evaluation.cost_volume import multiscale_cost_volume_metrics

        if r.pred is None or r.pred.volumes is None or r.frame.gt is None:
            return
        with self.clock.working("metrics", r.timings):
            cv = multiscale_cost_volume_metrics(r.pred.volumes, torch.from_numpy(np.array(r.frame.gt)))
            r.entry["cost_volume"] = finite_json(cv)
        r.pred.volumes = None  # release the volumes


class ViewAverageStage:
    """Multi-view depth averaging (``config``: a dense averaging :class:`~monoprior.fusion.consistency.ConsistencyConfig`;
    None: every frame passes straight through, its map already in ``depth/``). Works on the written
    millimetres at the fusion resolution, as the filter does, so a resumed run (re-read from
    ``depth_single/``) writes the same ``depth/``. The stages after it see the averaged map, but with
    ``fuse_single`` (the plane sweep) the filter and the mesh keep the frame's own one."""

    def __init__(self, out: Path, clock: StageClock, config=None, fuse_single: bool = False):
        from monoprior.fusion.consistency import ConsistencyFilter

        self.out, self.clock, self.fuse_single = out, clock, fuse_single
        self.filter = ConsistencyFilter(config) if config is not None else None
        self._pending: dict[str, FrameResult] = {}
        if config is not None and config.confidence_sigma is not None:
            (out / CONFIDENCE_DIR).mkdir(exist_ok=True)

    def put(self, r: FrameResult) -> list[FrameResult]:
        if self.filter is None:
            return [r]
        fid = r.frame.record.frame_id
        self._pending[fid] = r
        with self.clock.working("view_average", r.timings):
            ready = self.filter.push(fid, r.fuse_depth_m, r.fuse_K_33, r.frame.record.world_T_cam)
        return self._emit(ready)

    def flush(self) -> list[FrameResult]:
        return self._emit(self.filter.flush()) if self.filter is not None else []

    def _emit(self, ready) -> list[FrameResult]:
        done = []
        for fid, depth_hw in ready:
            r = self._pending.pop(fid)
            H, W = r.frame.image.shape[:2]
            with self.clock.working("view_average", r.timings):
                d = np.nan_to_num(np.asarray(depth_hw, np.float32), nan=0.0)
                single = r.pred_mm
                r.pred_mm = resize_nearest(depth_to_uint16_mm(d), (H, W))
                write_mm_png(self.out / "depth" / f"{fid}.png", r.pred_mm)
                r.confidence = self.filter.confidence.pop(fid, None)  # on the fusion grid, as the filter sees it
                if r.confidence is not None:  # written on the written depth's grid
                    write_confidence_png(self.out / CONFIDENCE_DIR / f"{fid}.png", resize_nearest(r.confidence, (H, W)))
                if self.fuse_single:  # the filter and the mesh keep the frame's own map
                    r.mesh_mm = single
                else:
                    r.fuse_depth_m = mm_at(r.pred_mm, d.shape)
            done.append(r)
        return done


class DepthFilterStage:
    """``--filter``: ``monoprior.fusion.consistency.ConsistencyFilter`` (push a frame, get the frames
    whose neighbour window is complete); writes ``depth_filtered/<frame_id>.png``. Without a filter
    every frame passes straight through. With ``aux`` (``--fuse-geometric``) the plane sweep's depth
    goes through a second filter (``aux_config``: the plane sweep's own settings) and the written map
    is the plane sweep's filtered depth, the network's filtered depth in its holes; a frame leaves
    when both filters have released it (their windows may differ), in the order frames came. With
    ``aux_only`` the written map is the plane sweep's filtered depth alone (0 in its holes) and the
    estimator's own depth is not filtered."""

    def __init__(self, out: Path, clock: StageClock, enabled: bool, config=None, aux_config=None, aux: bool = False,
                 aux_only: bool = False):
        if aux_only and not aux:
            raise ValueError("aux_only needs aux (the plane sweep's stream)")
        self.out, self.clock, self.filter, self.aux_filter = out, clock, None, None
        self.aux_only = aux_only
        self._pending: dict[str, FrameResult] = {}  # in push order
        self._done: dict[str, object] = {}  # frame_id -> the main filter's verdict
        self._aux_done: dict[str, object] = {}  # frame_id -> the plane sweep filter's verdict
        if enabled:
            from monoprior.fusion.consistency import ConsistencyConfig, ConsistencyFilter, plane_sweep_filter_config

            config = config if config is not None else ConsistencyConfig()
            aux_config = aux_config if aux_config is not None else plane_sweep_filter_config()
            self.filter = ConsistencyFilter(config)
            self.aux_filter = ConsistencyFilter(aux_config) if aux else None
            # the photometric check needs the frames' colour
            self.photometric = any(c.photometric_threshold is not None for c in ((config, aux_config) if aux else (config,)))
            # --filter-min-confidence: the filters also get the view confidence
            self.gated = any(c.confidence_threshold is not None for c in ((config, aux_config) if aux else (config,)))
            (out / "depth_filtered").mkdir(exist_ok=True)

    def put(self, r: FrameResult) -> list[FrameResult]:
        if self.filter is None:
            return [r]
        fid = r.frame.record.frame_id
        self._pending[fid] = r
        with self.clock.working("filter", r.timings):
            image = r.fusion_colour() if self.photometric else None
            T = r.frame.record.world_T_cam
            # the view confidence on the fusion grid, for a filter with a confidence threshold (--filter.min-confidence)
            gate = {"confidence_hw": r.confidence} if self.gated and r.confidence is not None else {}
            if self.aux_only:  # no verdict needed on the estimator's depth
                self._done[fid] = None
            else:
                self._done.update(self.filter.push(fid, r.fuse_depth_m, r.fuse_K_33, T, image=image, **gate))
            if self.aux_filter is not None:
                self._aux_done.update(self.aux_filter.push(fid, r.aux_fuse_m, r.fuse_K_33, T, image=image, **gate))
        return self._emit()

    def _emit(self) -> list[FrameResult]:
        done = []
        while self._pending:
            fid = next(iter(self._pending))
            if fid not in self._done or (self.aux_filter is not None and fid not in self._aux_done):
                break
            r = self._pending.pop(fid)
            depth_hw, aux_hw = self._done.pop(fid), self._aux_done.pop(fid, None)
            H, W = r.frame.image.shape[:2]
            with self.clock.working("filter", r.timings):
                # the filter decides at the fusion resolution; the written map keeps the written
                # depth's own values where its (nearest-upsampled) verdict keeps them, 0 elsewhere
                base = r.mesh_mm if r.mesh_mm is not None else r.pred_mm
                r.filtered_mm = (np.zeros_like(base) if self.aux_only else
                                 np.where(self._kept(depth_hw, (H, W)), base, np.uint16(0)).astype(np.uint16))
                if aux_hw is not None:  # the plane sweep first, the network in its holes
                    r.filtered_mm = np.where(self._kept(aux_hw, (H, W)), r.aux_mm, r.filtered_mm).astype(np.uint16)
                write_mm_png(self.out / "depth_filtered" / f"{fid}.png", r.filtered_mm)
            done.append(r)
        return done

    @staticmethod
    def _kept(depth_hw, hw) -> np.ndarray:
        d = np.asarray(depth_hw, np.float32)
        return resize_nearest((np.isfinite(d) & (d > 0)).astype(np.uint8), hw) > 0

    def flush(self) -> list[FrameResult]:
        if self.filter is None:
            return []
        if not self.aux_only:
            self._done.update(self.filter.flush())
        if self.aux_filter is not None:
            self._aux_done.update(self.aux_filter.flush())
        return self._emit()


class MeshFuser:
    """TSDF fusion of the prediction (``filtered`` with --filter unless told otherwise) and of GT depth
    (``gt_fuser``: an ``evaluation.protocol.GTReference``, at the GT's full resolution; it queues each
    frame with readable GT and fuses them when the run asks for the reference mesh)."""

    def __init__(self, fuser, gt_fuser, clock: StageClock, fuse_hw: tuple[int, int], fuse_filtered: bool):
        self.fuser, self.gt_fuser, self.clock, self.fuse_hw = fuser, gt_fuser, clock, fuse_hw
        self.fuse_filtered = fuse_filtered

    def put(self, r: FrameResult) -> None:
        if self.fuser is None:
            return
        f = r.frame
        with self.clock.working("fusion", r.timings):
            d = r.fuse_depth_m
            if self.fuse_filtered and r.filtered_mm is not None:
                d = mm_at(r.filtered_mm, self.fuse_hw)
            self.fuser.integrate(d, r.fuse_K_33, f.record.world_T_cam, r.fusion_colour())
            if self.gt_fuser is not None and f.gt is not None:
                self.gt_fuser.add(f.record)  # queued: integrated at the end of the run


class Thumbs:
    """Keeps at most ``n`` report frames, spread evenly over the sequence (deterministically)."""

    def __init__(self, num_frames: int, n: int, width: int = 256):
        n = max(0, min(n, num_frames))
        self.targets = sorted({round(k * (num_frames - 1) / max(n - 1, 1)) for k in range(n)}) if n else []
        self.width = width
        self.frames = []
        self._next = 0

    def wants(self, index: int) -> bool:
        return self._next < len(self.targets) and index >= self.targets[self._next]

    def add(self, index, frame_id, color, pred_mm, prior_mm, gt_m, confidence=None):
        from monoprior.evaluation.report import ReportFrame

        while self._next < len(self.targets) and self.targets[self._next] <= index:
            self._next += 1
        h, w = color.shape[:2]
        tw = min(self.width, w)
        th = max(1, round(h * tw / w))
        gt = None if gt_m is None else resize_nearest(np.asarray(gt_m, np.float32), (th, tw))
        self.frames.append(ReportFrame(frame_id, resize_area_rgb(color, (th, tw)),
                                       pred=mm_to_m(resize_nearest(pred_mm, (th, tw))),
                                       prior=None if prior_mm is None else mm_to_m(resize_nearest(prior_mm, (th, tw))),
                                       gt=gt, confidence=None if confidence is None else resize_nearest(confidence, (th, tw))))


class FrameMetrics:
    """Depth metrics of the written maps (published protocol; the filtered map as a masked row) and thumbnails."""

    def __init__(self, evaluator: FrameEvaluator | None, thumbs: Thumbs, clock: StageClock, with_prior: bool):
        self.evaluator, self.thumbs, self.clock, self.with_prior = evaluator, thumbs, clock, with_prior

    def put(self, r: FrameResult) -> None:
        f = r.frame
        prior_mm = r.prior_mm if self.with_prior else None
        if self.evaluator is not None and f.gt is not None:
            with self.clock.working("metrics", r.timings):
                masked = {"prediction_filtered": r.filtered_mm} if r.filtered_mm is not None else None
                pred_K, gt_K = frame_cameras(f.record, r.pred_mm.shape, f.gt.shape)
                if gt_K is None and self.evaluator.score_mask is not None:  # the mask needs the GT's camera
                    from monoprior.io.sensors import depth_intrinsics

                    gt_K = depth_intrinsics(f.record, f.gt.shape)
                self.evaluator.add(f.record.frame_id, r.pred_mm, f.gt, prior_mm, masked=masked, pred_K_33=pred_K, gt_K_33=gt_K)
        if self.thumbs.wants(f.index):
            with self.clock.working("thumbnails", r.timings):
                self.thumbs.add(f.index, f.record.frame_id, f.image, r.pred_mm, prior_mm, f.gt, r.confidence)


@dataclass
class FramesLog:
    """The ``frames.json`` record: predicted frames (with sources and timings) and skipped ones."""

    path: Path
    header: dict  # sequence, name, format, num_frames, untrained, selection
    entries: list = field(default_factory=list)
    skipped: list = field(default_factory=list)

    def doc(self, complete: bool) -> dict:
        return finite_json({**self.header, "complete": complete, "frames": self.entries, "skipped": self.skipped})

    def put(self, r: FrameResult) -> None:
        self.entries.append(r.entry)
        if len(self.entries) % FRAMES_JSON_EVERY == 0:
            self.write(False)

    def write(self, complete: bool, summary: dict | None = None) -> None:
        doc = self.doc(complete)
        if summary is not None:
            doc["summary"] = finite_json(summary)
        write_json_atomic(self.path, doc)


class Sinks:
    """The chain above for one predicted frame (``consume``; run by the background worker)."""

    def __init__(self, writer: DepthWriter, cost_volume: CostVolumeMetrics, depth_filter: DepthFilterStage,
                 fuser: MeshFuser, metrics: FrameMetrics, log: FramesLog, view_average: ViewAverageStage):
        self.writer, self.cost_volume, self.depth_filter = writer, cost_volume, depth_filter
        self.fuser, self.metrics, self.log, self.view_average = fuser, metrics, log, view_average

    def consume(self, r: FrameResult) -> None:
        self.writer.put(r)
        self.cost_volume.put(r)
        for averaged in self.view_average.put(r):
            self._filtered(self.depth_filter.put(averaged))
        self.log.put(r)

    def _filtered(self, ready: list[FrameResult]) -> None:
        for r in ready:
            self.fuser.put(r)
            self.metrics.put(r)

    def close(self) -> None:
        for averaged in self.view_average.flush():
            self._filtered(self.depth_filter.put(averaged))
        self._filtered(self.depth_filter.flush())


__all__ = ["CostVolumeMetrics", "DepthFilterStage", "DepthWriter", "FRAMES_JSON_EVERY", "FrameMetrics", "FrameResult",
           "FramesLog", "MeshFuser", "mm_at", "Sinks", "Thumbs", "ViewAverageStage", "resize_area_rgb"]
