"""Online (causal) depth estimation, as a robot or headset sees a posed video: frames arrive one at a
time, the DeepVideoMVS keyframe buffer decides which frames to predict and which earlier frames are
their sources, and only the newest frame's matching features are computed (each frame's features
are cached while it can still be a source).

Selection is exactly :func:`monoprior.io.frame_selection.select_online_tuples` (same buffer, same
padding of short tuples with earlier frames from the last ``pad_window`` frames, same seeded random
generator), but computed incrementally. ``frames="all"`` predicts every frame that has an earlier
valid frame, with the buffer keyframes ranked by the DVMVS penalty relative to that frame.

Memory is bounded: only the frames that can still be sources (the buffer's keyframes and the last
``pad_window`` valid frames) are kept, as model-resolution tensors plus their features.

Usage::

    est = OnlineDepthEstimator(model, prior, device="cpu")
    for i, frame in enumerate(frames):
        pred = est.feed(i, frame.frame_id, frame.image, frame.K_color, frame.world_T_cam)
        if pred is not None:
            ...  # pred.depth_hw (metres, 0 = none) at pred.K_33's resolution
"""

from __future__ import annotations

import math
import time
from collections import deque
import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from monoprior.geometry import K_33_to_44, pose_distance_np, resize_intrinsics
from monoprior.io.frame_selection import (
    FIRST_FRAME,
    NEW_KEYFRAME,
    NOT_KEYFRAME,
    TRACKING_LOST,
    KeyframeBuffer,
    KeyframeBufferConfig,
    pad_sources,
)


@dataclass
class OnlineConfig:
    """Frame selection of the online estimator (DeepVideoMVS defaults)."""

    frames: str = "keyframes"  # "keyframes" (DVMVS protocol) or "all" (a prediction for every frame)
    buffer: KeyframeBufferConfig = field(default_factory=KeyframeBufferConfig)  # the DVMVS buffer's settings
    pad: bool = True
    pad_window: int = 30
    seed: int = 0
    # the scene in the estimator's units: camera translations and prior depth times this factor before
    # frame selection and the model, predicted depth divided by it (so the model's depth planes and the
    # buffer's metric thresholds cover [min_depth, max_depth] / scene_scale of the real scene;
    # pipeline.depth_range chooses it). 1: the scene as it is
    scene_scale: float = 1.0

    def __post_init__(self):
        if self.frames not in ("keyframes", "all"):
            raise ValueError(f"frames must be 'keyframes' or 'all', got {self.frames!r}")
        if not (self.scene_scale > 0 and np.isfinite(self.scene_scale)):
            raise ValueError(f"scene_scale must be a positive number, got {self.scene_scale}")


@dataclass
class _Slot:
    frame_id: str
    world_T_cam: np.ndarray  # (4, 4) float64
    image_b3hw: torch.Tensor | None  # (1, 3, H, W) in [0, 1] at the model input size, on device; None: not decoded yet
    K_b44: torch.Tensor | None  # (1, 4, 4) at the model input size
    feats_bchw: torch.Tensor | None = None
    mirror_feats_bchw: torch.Tensor | None = None  # those of the mirrored image (a network with --flip)


@dataclass
class Prediction:
    """One predicted frame. Depths are float32 numpy, metres, 0 where there is no value (never NaN)."""

    index: int
    frame_id: str
    source_indices: list[int]
    source_ids: list[str]
    is_keyframe: bool
    depth_hw: np.ndarray  # at the model's s0 output resolution
    K_33: np.ndarray  # intrinsics of depth_hw
    prior_depth_hw: np.ndarray  # at the model input resolution
    prior_K_33: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage
    nonfinite: int = 0  # predicted pixels that were not finite (written as 0)
    # with keep_volumes: cost_volume_bdhw / fused_cost_volume_bdhw / depth_planes_bdhw (CPU, 1/4 input res)
    volumes: dict | None = None
    aux_depth_hw: np.ndarray | None = None  # the aux model's depth on depth_hw's grid (0 = none)
    # where the frame's metric scale came from (the hybrid: factor on the network's depth, the kept matches
    # it was measured on, "sweep" or the fallback's "fallback"); None for a model that does not rescale
    scale: dict | None = None


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def prepare_frame(image_hw3: np.ndarray, K_33: np.ndarray, width: int, height: int,
                  device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """Colour image (uint8 HxWx3) and its K -> ``image_b3hw`` in [0, 1] at ``width x height`` and its ``K_b44``."""
    h, w = image_hw3.shape[:2]
    W, H = int(width), int(height)
    img = torch.from_numpy(np.array(image_hw3, dtype=np.uint8, copy=True)).to(device).permute(2, 0, 1)[None].float() / 255.0
    if (w, h) != (W, H):
        img = F.interpolate(img, size=(H, W), mode="bilinear", align_corners=False, antialias=(w > W or h > H))
        img = img.clamp(0.0, 1.0)
    K = K_33_to_44(torch.as_tensor(np.asarray(K_33, dtype=np.float64)))
    K = resize_intrinsics(K, (w, h), (W, H)).to(torch.float32)[None].to(device)
    return img, K


@dataclass(frozen=True)
class Selection:
    """The selector's decision for one frame: its sources (earlier frame indices) when it is to be
    predicted, whether it became a buffer keyframe, and the frames that can still be sources after
    it (the estimator keeps exactly these, plus this frame)."""

    sources: list[int] | None
    is_keyframe: bool
    keep: frozenset
    buffered: bool = False  # it entered the keyframe buffer (a keyframe, or the first frame of a track)


def tuple_batch(images_b3hw: list, Ks_b44: list, world_T_cams: list, device) -> dict:
    """The image and pose keys of a tuple's batch (docs/interfaces.md), the first frame the keyframe:
    ``image_b3hw`` / ``K_b44`` (1, ...) tensors per frame, camera-to-world poses (4x4, float64).
    Poses are re-centred on the keyframe's camera centre in float64 before the float32 cast: the
    models only use relative poses, and this keeps them exact kilometres from the origin."""
    origin = np.asarray(world_T_cams[0], dtype=np.float64)[:3, 3].copy()

    def centred(T44):
        T44 = np.array(T44, dtype=np.float64, copy=True)
        T44[:3, 3] -= origin
        return T44

    src_T = torch.as_tensor(np.stack([centred(T) for T in world_T_cams[1:]]), dtype=torch.float32, device=device)[None]
    T = torch.as_tensor(centred(world_T_cams[0]), dtype=torch.float32, device=device)[None]
    return {
        "image_b3hw": images_b3hw[0],
        "src_images_bs3hw": torch.cat(list(images_b3hw[1:]))[None],
        "K_b44": Ks_b44[0],
        "src_K_bs44": torch.cat(list(Ks_b44[1:]))[None],
        "world_T_cam_b44": T,
        "cam_T_world_b44": torch.linalg.inv(T),
        "src_world_T_cam_bs44": src_T,
        "src_cam_T_world_bs44": torch.linalg.inv(src_T),
    }


def scaled_pose(world_T_cam: np.ndarray, scale: float) -> np.ndarray:
    """The camera-to-world pose of a scene scaled by ``scale`` about the world origin (float64)."""
    T = np.array(world_T_cam, dtype=np.float64, copy=True)
    if scale != 1.0:
        T[:3, 3] *= scale
    return T


class OnlineSelector:
    """Causal frame selection (module docstring): the DVMVS keyframe buffer, padding of short tuples
    and, for ``frames="all"``, ranked buffer sources. Poses only: no pixels, no model."""

    def __init__(self, config: OnlineConfig | None = None, num_sources: int = 7):
        self.cfg = c = config or OnlineConfig()
        self.num_sources = int(num_sources)
        self.buffer = KeyframeBuffer(**dataclasses.asdict(c.buffer))
        self._rng = np.random.default_rng(c.seed)
        self._recent_valid: deque = deque()

    def _pad(self, i: int, srcs: list[int]) -> list[int]:
        if not self.cfg.pad:
            return srcs
        return pad_sources(srcs, i, self._recent_valid, self.num_sources, self.cfg.pad_window, self._rng)

    def _ranked_buffer_sources(self, i: int, world_T_cam: np.ndarray) -> list[int]:
        scored = []
        for age, (T, idx) in enumerate(reversed(list(self.buffer.buffer))):
            if idx == i:
                continue
            _, r, t = pose_distance_np(world_T_cam, T)
            scored.append((self.buffer.penalty(t, r), age, idx))
        scored.sort(key=lambda s: (s[0], s[1]))
        return [s[2] for s in scored[: self.num_sources]]

    def select(self, index: int, world_T_cam: np.ndarray) -> Selection:
        """Offer frame ``index``'s pose to the buffer (frames must come in index order)."""
        T = scaled_pose(world_T_cam, self.cfg.scene_scale)
        code = self.buffer.try_new_keyframe(T, index)
        if code == TRACKING_LOST:
            self._recent_valid.clear()
        srcs = None
        if code == NEW_KEYFRAME:
            srcs = self._pad(index, self.buffer.get_sources(self.num_sources))
        elif code == NOT_KEYFRAME and self.cfg.frames == "all":
            srcs = self._pad(index, self._ranked_buffer_sources(index, T))
        if code in (FIRST_FRAME, NEW_KEYFRAME, NOT_KEYFRAME):
            self._recent_valid.append(index)
            while self._recent_valid and self._recent_valid[0] < index - self.cfg.pad_window:
                self._recent_valid.popleft()
        keep = frozenset({idx for _, idx in self.buffer.buffer} | set(self._recent_valid) | {index})
        return Selection(srcs or None, code == NEW_KEYFRAME, keep, buffered=code in (FIRST_FRAME, NEW_KEYFRAME))

    def snapshot(self) -> tuple:
        """The selector's state, for :meth:`restore` (to take back a frame offered by mistake)."""
        return self.buffer.state(), self._rng.bit_generator.state, list(self._recent_valid)

    def restore(self, state: tuple) -> None:
        buf, rng, recent = state
        self.buffer.set_state(buf)
        self._rng.bit_generator.state = rng
        self._recent_valid = deque(recent)


# model outputs that are depths (divided by the scene scale on the way out)
# the model outputs in metres (the hybrid's streams included: ``fill_depth_s0`` is the default mesh's) and in log metres
DEPTH_OUTPUT_PREFIXES = ("depth_pred_s", "network_depth_s", "sweep_depth_s", "fill_depth_s", "matched_depth")
LOG_DEPTH_OUTPUT_PREFIXES = ("log_depth_pred_s",)


class OnlineDepthEstimator:
    """Causal keyframe selection + MPF inference with per-frame feature caching (module docstring)."""

    def __init__(self, model, prior, config: OnlineConfig | None = None, device: str | torch.device = "cpu",
                 prior_cache=None, sequence_name: str = "sequence", keep_volumes: bool = False, aux_model=None,
                 aux_output: str | None = None):
        """``aux_model``: a second estimator with the same interface (the plane sweep of
        ``--fuse-geometric``), run on the same tuple and prior from its own matching features;
        its depth comes as ``Prediction.aux_depth_hw`` (it must share the model's s0 grid).
        ``aux_output``: instead, the model's own output of that name is the aux depth (the hybrid's
        ``sweep_depth_s0_b1hw``: its plane sweep, not run twice)."""
        if aux_model is not None and aux_output is not None:
            raise ValueError("give aux_model or aux_output, not both")
        self.aux_output = aux_output
        self.cfg = config or OnlineConfig()
        self.keep_volumes = keep_volumes
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.aux_model = aux_model.to(self.device).eval() if aux_model is not None else None
        self.mcfg = model.cfg
        # a network with the test-time flip average also gets each frame's mirrored matching features, cached
        self.flips = bool(getattr(model, "flip_average", False))
        self.prior = prior
        self.prior_cache = prior_cache
        self.sequence_name = sequence_name
        self.num_sources = int(self.mcfg.num_sources)
        self.selector = OnlineSelector(self.cfg, self.num_sources)
        self._slots: dict[int, _Slot] = {}
        self.features_computed = 0
        self.last_selection: tuple[list[int] | None, bool] = (None, False)  # of the last fed frame

    @property
    def buffer(self) -> KeyframeBuffer:
        return self.selector.buffer

    def select(self, index: int, world_T_cam: np.ndarray) -> tuple[list[int] | None, bool]:
        """Offer frame ``index``'s pose to the buffer: ``(sources or None, is_keyframe)``. Sources
        (frame indices, all earlier) are returned when this frame is to be predicted."""
        sel = self.selector.select(index, world_T_cam)
        return sel.sources, sel.is_keyframe

    def _evict(self, keep: frozenset) -> None:
        for k in [k for k in self._slots if k not in keep]:
            del self._slots[k]

    @property
    def num_cached_frames(self) -> int:
        return len(self._slots)

    # ------------------------------------------------------------------ tensors
    def prepare(self, image_hw3: np.ndarray, K_33: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Colour image (uint8 HxWx3) and its K -> model-size ``image_b3hw`` in [0, 1] and ``K_b44``."""
        return prepare_frame(image_hw3, K_33, self.mcfg.image_width, self.mcfg.image_height, self.device)

    def _features(self, i: int) -> torch.Tensor:
        s = self._slots[i]
        if s.feats_bchw is None:
            s.feats_bchw = self.model.compute_matching_features(s.image_b3hw)
            self.features_computed += 1
        return s.feats_bchw

    def _mirror_features(self, i: int) -> torch.Tensor:
        """The matching features of frame ``i``'s mirror image (the flip average's mirrored pass)."""
        s = self._slots[i]
        if s.mirror_feats_bchw is None:
            s.mirror_feats_bchw = self.model.compute_matching_features(torch.flip(s.image_b3hw, dims=(-1,)))
        return s.mirror_feats_bchw

    # ------------------------------------------------------------------ main entry
    def add_frame(self, index: int, frame_id: str, image_hw3: np.ndarray | None, K_33: np.ndarray, world_T_cam: np.ndarray,
                  prepared: tuple[torch.Tensor, torch.Tensor] | None = None) -> None:
        """Add a frame; with neither ``image_hw3`` nor ``prepared`` only its pose (a frame that will
        probably never be a source): :meth:`add_pixels` gives its pixels if it becomes one."""
        if prepared is None and image_hw3 is not None:
            prepared = self.prepare(image_hw3, K_33)
        img, K = prepared if prepared is not None else (None, None)
        self._slots[index] = _Slot(frame_id, scaled_pose(world_T_cam, self.cfg.scene_scale), img, K)

    def add_pixels(self, index: int, prepared: tuple[torch.Tensor, torch.Tensor]) -> None:
        """The model-size tensors (:meth:`prepare`) of a frame added with its pose only."""
        s = self._slots[index]
        s.image_b3hw, s.K_b44 = prepared

    @torch.no_grad()
    def feed(self, index: int, frame_id: str, image_hw3: np.ndarray, K_33: np.ndarray, world_T_cam: np.ndarray,
             compute: bool = True, keep_volumes: bool | None = None, selection: Selection | None = None,
             prepared: tuple[torch.Tensor, torch.Tensor] | None = None) -> Prediction | None:
        """Add a frame; returns its :class:`Prediction` when it is selected for prediction.

        ``compute=False`` (resuming: this frame's outputs exist already): the frame still enters the
        buffer and can serve as a source, but nothing is computed and None is returned.
        ``selection``: this frame's :class:`Selection` when an :class:`OnlineSelector` fed with the
        same frames made it elsewhere (the run's frame source selects ahead, in its reader thread);
        by default this estimator's own selector decides. ``prepared``: :meth:`prepare`'s output for
        this frame, when it was computed ahead (same values).
        :attr:`last_selection` is ``(sources or None, is_keyframe)`` of the frame just fed.
        """
        t0 = time.perf_counter()
        self.add_frame(index, frame_id, image_hw3, K_33, world_T_cam, prepared)
        sel = self.selector.select(index, world_T_cam) if selection is None else selection
        self.last_selection = (sel.sources, sel.is_keyframe)
        pred = None
        if sel.sources is not None and compute:
            kv = self.keep_volumes if keep_volumes is None else keep_volumes
            pred = self._predict(index, sel.sources, sel.is_keyframe, prepare_s=time.perf_counter() - t0, keep_volumes=kv)
        self._evict(sel.keep)
        return pred

    def _aux_depth(self, batch: dict, shape: tuple, timings: dict) -> np.ndarray:
        """The aux model's depth (0 = none) on the same tuple, from its own matching features."""
        t = time.perf_counter()
        own = {k: v for k, v in batch.items() if k not in ("matching_feats_bchw", "src_matching_feats_bschw")}
        a = self._valid_aux(self.aux_model(own)["depth_pred_s0_b1hw"][0, 0].float() / float(self.cfg.scene_scale), shape)
        _sync(self.device)
        timings["aux_model"] = time.perf_counter() - t
        return a

    @staticmethod
    def _valid_aux(a: torch.Tensor, shape: tuple) -> np.ndarray:
        if tuple(a.shape) != shape:
            raise ValueError(f"the aux depth is {tuple(a.shape)}, the model's {shape}")
        return torch.where(torch.isfinite(a) & (a > 0), a, torch.zeros_like(a)).cpu().numpy().astype(np.float32)

    def _unscaled(self, out: dict) -> dict:
        """The model's depth outputs back in the real scene's metres (:attr:`OnlineConfig.scene_scale`)."""
        scale = float(self.cfg.scene_scale)
        if scale == 1.0:
            return out
        log_scale = math.log(scale)

        def back(k, v):
            if k.startswith(DEPTH_OUTPUT_PREFIXES) or k == "depth_planes_bdhw":
                return v / scale
            return v - log_scale if k.startswith(LOG_DEPTH_OUTPUT_PREFIXES) else v

        return {k: back(k, v) for k, v in out.items()}

    def _tuple_batch(self, slot, srcs: list[int], ref_f, src_f, prior_batch: dict) -> dict:
        """The model's batch of one tuple (docs/interfaces.md keys), with the cached matching features."""
        frames = [slot] + [self._slots[j] for j in srcs]
        return {**tuple_batch([f.image_b3hw for f in frames], [f.K_b44 for f in frames], [f.world_T_cam for f in frames],
                              self.device),
                "matching_feats_bchw": ref_f, "src_matching_feats_bschw": src_f, **prior_batch}

    def _predict(self, i: int, srcs: list[int], is_kf: bool, prepare_s: float = 0.0, keep_volumes: bool = False) -> Prediction:
        dev = self.device
        slot = self._slots[i]
        missing = [j for j in [i, *srcs] if self._slots[j].image_b3hw is None]
        if missing:
            raise RuntimeError(f"frames {missing} were added without pixels but are needed for frame {i} (add_pixels)")
        timings: dict[str, float] = {"prepare": prepare_s}

        _sync(dev)
        t = time.perf_counter()
        ref_f = self._features(i)
        src_f = torch.stack([self._features(j)[0] for j in srcs])[None]
        mirror = {}
        if self.flips:
            mirror = {"mirror_matching_feats_bchw": self._mirror_features(i),
                      "mirror_src_matching_feats_bschw": torch.stack([self._mirror_features(j)[0] for j in srcs])[None]}
        _sync(dev)
        timings["matching_features"] = time.perf_counter() - t

        t = time.perf_counter()
        if self.prior_cache is not None:
            pout = self.prior_cache.get_or_compute(self.prior, slot.image_b3hw, slot.K_b44, self.sequence_name, [slot.frame_id])
        else:
            pout = self.prior.predict(slot.image_b3hw, slot.K_b44, frame_ids=[slot.frame_id])
        pout = pout.to(dev, torch.float32)
        _sync(dev)
        timings["prior"] = time.perf_counter() - t
        scale = float(self.cfg.scene_scale)
        prior_batch = pout.as_batch()
        if scale != 1.0:  # the prior in the scaled scene's units (what the model sees); written unscaled
            prior_batch["prior_depth_b1hw"] = prior_batch["prior_depth_b1hw"] * scale

        batch = {**self._tuple_batch(slot, srcs, ref_f, src_f, prior_batch), **mirror}
        t = time.perf_counter()
        model_t: dict[str, float] = {}
        out = self._unscaled(self.model(batch, timings=model_t))
        depth = out["depth_pred_s0_b1hw"][0, 0].float()
        _sync(dev)
        timings["model"] = time.perf_counter() - t
        for k, v in model_t.items():
            if k != "matching_features":
                timings[f"model.{k}"] = v

        aux = self._aux_depth(batch, tuple(depth.shape), timings) if self.aux_model is not None else None
        if self.aux_output is not None:
            aux = self._valid_aux(out[self.aux_output][0, 0].float(), tuple(depth.shape))
        ok = torch.isfinite(depth) & (depth > 0)
        nonfinite = int((~torch.isfinite(depth)).sum())  # 0 is a model's "no depth here", not an error
        depth = torch.where(ok, depth, torch.zeros_like(depth))
        ph, pw = depth.shape
        K_pred = resize_intrinsics(slot.K_b44[0].double().cpu(), (self.mcfg.image_width, self.mcfg.image_height), (pw, ph))
        prior_d = pout.depth_b1hw[0, 0].float()
        prior_d = torch.where(torch.isfinite(prior_d) & (prior_d > 0), prior_d, torch.zeros_like(prior_d))
        return Prediction(
            index=i, frame_id=slot.frame_id, source_indices=list(srcs),
            source_ids=[self._slots[j].frame_id for j in srcs], is_keyframe=is_kf,
            depth_hw=depth.cpu().numpy().astype(np.float32), K_33=K_pred[:3, :3].numpy(),
            prior_depth_hw=prior_d.cpu().numpy().astype(np.float32),
            prior_K_33=slot.K_b44[0, :3, :3].double().cpu().numpy(), timings=timings, nonfinite=nonfinite,
            volumes={k: out[k].detach().float().cpu() for k in ("cost_volume_bdhw", "fused_cost_volume_bdhw", "depth_planes_bdhw")}
            if keep_volumes else None,
            aux_depth_hw=aux, scale=_frame_scale(out),
        )


def _frame_scale(out: dict) -> dict | None:
    """The hybrid's per-frame metric scale (``prior_scale_b``, ``scale_pixels_b``, ``scale_from_sweep_b``;
    with a far-range network the share of pixels it extended and its alignment) as a ``frames.json``
    record, or None for a model without them."""
    if "scale_pixels_b" not in out:
        return None
    rec = {"factor": float(out["prior_scale_b"][0]), "pixels": int(out["scale_pixels_b"][0]),
           "from": "sweep" if bool(out["scale_from_sweep_b"][0]) else "fallback"}
    if "scale_spread_b" in out:  # how far the sweep's sources disagree (log units; a pose-consistency check)
        spread = float(out["scale_spread_b"][0])
        rec["source_spread"] = round(spread, 4) if math.isfinite(spread) else None
    if "sweep_weight_b" in out:  # how far the sweep's scale was trusted (HybridConfig.network_scale_sigma)
        rec["sweep_weight"] = round(float(out["sweep_weight_b"][0]), 4)
    if "far_extended_b" in out:  # the share of pixels the far-range network extended, and its alignment
        rec["far_extended"] = round(float(out["far_extended_b"][0]), 4)
        rec["far_scale"] = round(float(out["far_scale_b"][0]), 4)
    return rec


__all__ = ["OnlineConfig", "OnlineDepthEstimator", "OnlineSelector", "Prediction", "Selection", "prepare_frame", "scaled_pose", "tuple_batch"]
