"""The sequence's tuples for test-time adaptation (``monoprior adapt``, ``run --adapt``; docs/adapt.md).

Two steps, both without GT:

1. :func:`gather_tuples`: the keyframe tuples exactly as ``monoprior run`` selects them (the same
   :class:`~.source.FrameSource` and :class:`~.online.OnlineSelector`, keyframes, the run's seed and
   its depth range's scene scale), and the model-size pixels of every frame a tuple uses (decoded
   once; about 1.2 frames per keyframe). Corrupt frames are skipped as the run skips them. With a
   scene scale (``run --depth-range``, :mod:`.depth_range`) the tuples are in the model's units, as
   the run's: camera translations and prior depth times the scale, so the pseudo-labels are too.
2. :func:`prepare_tuples`: for the tuples chosen (every ``stride``-th; the first one's cost sets
   the stride when a time budget is given), the monocular prior's maps and the **pseudo-labels**:
   the training-free plane sweep (:class:`monoprior.model.geometric.GeometricDepthModel`) on the
   tuple, its kept matches only (no prior-filled holes), run through the multi-view consistency
   filter (:class:`monoprior.fusion.consistency.ConsistencyFilter`) over the chosen keyframes in
   order. A tuple stores only the filter's output, NaN wherever the filter rejected a pixel or the
   plane sweep had no match; the raw plane-sweep depth is dropped as soon as it has been pushed.

:class:`AdaptData` hands tuples to :mod:`monoprior.training.adapt` as model batches
(docs/interfaces.md keys, poses re-centred on the keyframe as the online estimator does). Cached
tensors are float16 on the CPU (about 1.5 MB per tuple at the lite size) and float32 on use.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from monoprior.fusion.consistency import ConsistencyConfig, ConsistencyFilter
from monoprior.geometry import resize_intrinsics
from monoprior.io.errors import FrameSkippedWarning, InputError

from .online import OnlineConfig, OnlineSelector, prepare_frame, scaled_pose
from .source import FrameSource


def pseudo_label_filter_config() -> ConsistencyConfig:
    """The consistency filter of the pseudo-labels: the plane sweep's window (2 keyframes each side,
    2 agreeing views) with the network's stricter 5 % agreement (labels need precision, not cover)."""
    return ConsistencyConfig(rel_threshold=0.05, min_views=2, window=2)


@dataclass
class AdaptTuple:
    """One keyframe tuple: frame indices into :attr:`AdaptData.frames`, and once prepared its prior
    maps (``PriorOutput.as_batch()`` keys, float16) and pseudo-label depth at the model's s0 grid
    (float16 metres, NaN = no label)."""

    index: int
    frame_id: str
    sources: list[int]
    prior: dict | None = None
    pseudo_depth_b1hw: torch.Tensor | None = None


@dataclass
class AdaptData:
    """A sequence's adaptation tuples (module docstring). ``frames[index] = (image_b3hw float16 in
    [0, 1], K_b44 float32, world_T_cam (4, 4) float64)`` at the model input size; poses (and the
    prepared prior depth) in the model's units, the real scene's times ``scene_scale``."""

    width: int
    height: int
    num_sources: int
    frames: dict = field(default_factory=dict)
    tuples: list[AdaptTuple] = field(default_factory=list)
    keyframes_total: int = 0  # tuples selected in the sequence (before the stride)
    stride: int = 1
    frames_skipped: int = 0
    prepare_s: float = 0.0
    scene_scale: float = 1.0

    @property
    def s0_hw(self) -> tuple[int, int]:
        return self.height // 2, self.width // 2

    def image(self, i: int) -> torch.Tensor:
        return self.frames[i][0].float()

    def batch(self, t: AdaptTuple, device="cpu") -> dict:
        """The model batch of tuple ``t`` (float32 on ``device``; prior keys when prepared)."""
        img, K, T = self.frames[t.index]
        origin = T[:3, 3].copy()

        def centred(T44):
            T44 = np.array(T44, dtype=np.float64, copy=True)
            T44[:3, 3] -= origin
            return T44

        srcT = torch.as_tensor(np.stack([centred(self.frames[j][2]) for j in t.sources]), dtype=torch.float32)[None].to(device)
        refT = torch.as_tensor(centred(T), dtype=torch.float32)[None].to(device)
        b = {"image_b3hw": img.float().to(device),
             "src_images_bs3hw": torch.cat([self.frames[j][0] for j in t.sources]).float()[None].to(device),
             "K_b44": K.to(device), "src_K_bs44": torch.cat([self.frames[j][1] for j in t.sources])[None].to(device),
             "world_T_cam_b44": refT, "cam_T_world_b44": torch.linalg.inv(refT),
             "src_world_T_cam_bs44": srcT, "src_cam_T_world_bs44": torch.linalg.inv(srcT)}
        if t.prior is not None:
            b.update({k: v.float().to(device) for k, v in t.prior.items()})
        return b

    def pseudo_K_33(self, t: AdaptTuple) -> np.ndarray:
        """Intrinsics of the pseudo-label grid (the model's s0 output)."""
        h, w = self.s0_hw
        return resize_intrinsics(self.frames[t.index][1][0].double(), (self.width, self.height), (w, h))[:3, :3].numpy()

    def label_stats(self) -> dict:
        """Share of s0 pixels with a pseudo-label over the prepared tuples."""
        maps = [t.pseudo_depth_b1hw for t in self.tuples if t.pseudo_depth_b1hw is not None]
        if not maps:
            return {"tuples": 0, "labelled_share": 0.0}
        lab = float(np.mean([float(torch.isfinite(m.float()).float().mean()) for m in maps]))
        return {"tuples": len(maps), "labelled_share": lab}


def gather_tuples(seq, width: int, height: int, num_sources: int, seed: int = 0, progress: bool = False,
                  scene_scale: float = 1.0) -> AdaptData:
    """Step 1 of the module docstring: keyframe tuples as ``monoprior run`` selects them, and their frames
    (``scene_scale``: the run's, :class:`~.online.OnlineConfig.scene_scale`)."""
    from tqdm import tqdm

    scale = float(scene_scale)
    data = AdaptData(int(width), int(height), int(num_sources), scene_scale=scale)
    selector = OnlineSelector(OnlineConfig(frames="keyframes", seed=seed, scene_scale=scale), num_sources)

    def prepare(image, K):
        img, Kb = prepare_frame(image, K, width, height, "cpu")
        return img.to(torch.float16), Kb

    source = FrameSource(seq, selector, prepare, prefetch=0)
    used: set[int] = set()
    bar = tqdm(total=len(seq), desc="adapt: tuples", unit="frame", disable=not progress, leave=False)
    try:
        for f in source:
            bar.update(1)
            if f.skipped:
                data.frames_skipped += 1
                warnings.warn(f"skipping frame {f.record.frame_id}: {f.skip_reason}", FrameSkippedWarning, stacklevel=2)
                continue
            rec = f.record
            if f.prepared is not None:
                data.frames[f.index] = (*f.prepared, scaled_pose(rec.world_T_cam, scale))
            for j, prepared in f.late.items():
                data.frames[j] = (*prepared, scaled_pose(seq.records[j].world_T_cam, scale))
            if f.predicted:
                srcs = list(f.selection.sources)
                data.tuples.append(AdaptTuple(f.index, rec.frame_id, srcs))
                used.update([f.index, *srcs])
            # frames that can no longer be a source and are in no tuple are dropped (bounded memory)
            keep = set(f.selection.keep) if f.selection is not None else set()
            for k in [k for k in data.frames if k not in used and k not in keep]:
                del data.frames[k]
    finally:
        bar.close()
    for k in [k for k in data.frames if k not in used]:
        del data.frames[k]
    data.keyframes_total = len(data.tuples)
    return data


def _pseudo_raw(geo_model, batch: dict, far_m: float | None = None) -> torch.Tensor:
    """The plane sweep's kept matches (metres, 0 where it kept none; with ``far_m`` also where they lie
    at or beyond it), s0 grid, (h, w) float32."""
    own = {k: v for k, v in batch.items() if not k.startswith("prior_")}  # matches only: no prior-filled holes
    out = geo_model(own)
    keep = out["match_mask_b1hw"][0, 0] > 0.5
    d = out["matched_depth_b1hw"][0, 0].float()
    if far_m is not None:
        keep = keep & (d < far_m)
    return torch.where(keep & torch.isfinite(d) & (d > 0), d, torch.zeros_like(d))


@torch.no_grad()
def prepare_tuples(data: AdaptData, prior, device="cpu", geometric_cfg=None, filter_cfg: ConsistencyConfig | None = None,
                   budget_s: float | None = None, max_tuples: int | None = None, stride: int | None = None,
                   progress: bool = False, far_fraction: float | None = None) -> AdaptData:
    """Step 2 of the module docstring, in place. ``budget_s``: seconds this step may take; the
    first tuple's cost sets the stride over the tuples so that the rest fits (1 when it does).
    ``max_tuples``: at most this many tuples, evenly spaced. ``stride``: this stride, whatever the
    budget (a resumed adaptation keeps its own). The tuples not chosen are dropped.``far_fraction``: pseudo-labels only below that fraction of the sweep's far plane
    (``AdaptConfig.pseudo_far_fraction``)."""
    from tqdm import tqdm

    from monoprior.model.geometric import GeometricConfig, GeometricDepthModel

    if not data.tuples:
        raise InputError(None, "the sequence gives no keyframe tuple to adapt on (too few frames with valid poses, or no camera motion)")
    t0 = time.perf_counter()
    device = torch.device(device)
    gcfg = geometric_cfg or GeometricConfig(image_width=data.width, image_height=data.height, num_sources=data.num_sources)
    geo = GeometricDepthModel(gcfg).to(device).eval()
    far_m = None if far_fraction is None else float(far_fraction) * gcfg.max_depth  # labels only inside the planes' far end
    filt = ConsistencyFilter(filter_cfg or pseudo_label_filter_config())
    n = len(data.tuples)
    forced = stride is not None
    stride = int(stride) if forced else 1 if max_tuples is None else max(1, math.ceil(n / max(int(max_tuples), 1)))
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    raws: dict[int, torch.Tensor] = {}

    def one(pos: int) -> None:
        t = data.tuples[pos]
        img, K, _ = data.frames[t.index]
        pout = prior.predict(img.float().to(device), K.to(device), frame_ids=[t.frame_id]).to(device, torch.float32)
        prior_batch = pout.as_batch()
        if data.scene_scale != 1.0:  # the prior in the model's units, as the run gives it
            prior_batch["prior_depth_b1hw"] = prior_batch["prior_depth_b1hw"] * data.scene_scale
        t.prior = {k: v.detach().to("cpu", torch.float16) for k, v in prior_batch.items()}
        raws[pos] = _pseudo_raw(geo, data.batch(t, device), far_m).cpu()

    bar = tqdm(total=n, desc="adapt: pseudo-labels", unit="keyframe", disable=not progress, leave=False)
    try:
        one(0)
        bar.update(1)
        if budget_s is not None and n > 1 and not forced:
            per = time.perf_counter() - t0
            stride = max(stride, math.ceil(n * per / max(budget_s, 1e-6)))
        chosen = list(range(0, n, stride))
        bar.total = len(chosen)
        by_pos = {}
        for pos in chosen:
            if pos not in raws:
                one(pos)
                bar.update(1)
            t = data.tuples[pos]
            for key, filtered in filt.push(pos, raws.pop(pos).numpy(), data.pseudo_K_33(t), data.frames[t.index][2]):
                by_pos[key] = filtered
        for key, filtered in filt.flush():
            by_pos[key] = filtered
    finally:
        bar.close()
    h, w = data.s0_hw
    for pos, filtered in by_pos.items():
        lab = torch.from_numpy(np.asarray(filtered, dtype=np.float32)).reshape(1, 1, h, w)
        data.tuples[pos].pseudo_depth_b1hw = lab.to(torch.float16)
    data.tuples = [data.tuples[p] for p in chosen]
    data.stride = stride
    used = {i for t in data.tuples for i in (t.index, *t.sources)}
    for k in [k for k in data.frames if k not in used]:
        del data.frames[k]
    data.prepare_s = time.perf_counter() - t0
    return data


__all__ = ["AdaptData", "AdaptTuple", "gather_tuples", "prepare_tuples", "pseudo_label_filter_config"]
