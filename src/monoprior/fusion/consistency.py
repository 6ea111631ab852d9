"""Multi-view geometric consistency filtering of predicted depth maps before TSDF fusion.

The check MVS fusion pipelines use (Gipuma, MVSNet, COLMAP's fusion): every pixel of a depth map is
lifted to 3-D, moved into each neighbouring frame's camera and projected; it *agrees* with that
neighbour when the neighbour's own depth at the projected pixel (nearest pixel) is within a relative
threshold of the point's depth in that camera::

    |z_in_neighbour - depth_neighbour(u', v')| <= rel_threshold * depth_neighbour(u', v')

A pixel is kept when it agrees with at least ``min_views`` neighbours (fewer when a frame has fewer
neighbours, see below) and, optionally, when its confidence is at least ``confidence_threshold``.
Projections outside the neighbour's image, behind its camera or onto a pixel without depth count as
"no agreement" (the point cannot be confirmed there). With ``average=True`` a kept pixel's depth is
replaced by the mean of its own depth and the agreeing neighbours' depths brought back into its
camera along its ray (depth fusion as in Gipuma), which averages out per-frame noise. With
``dense=True`` a pixel that too few views confirm keeps its own depth instead of being removed: with
``average`` a dense map, averaged where the views agree (:func:`view_average_config`, the run's
averaging of each keyframe's depth over its neighbours).

Neighbours of a frame are the ``window`` frames pushed before it and the ``window`` frames pushed
after it (in the order given: keyframes of an online run). :class:`ConsistencyFilter` is the
streaming form: ``push`` returns the frames whose window is complete, so each frame leaves after
exactly ``window`` further pushes (bounded lag) and at most ``2 * window + 1`` frames are held
(bounded memory); ``flush`` returns the rest at the end. :func:`filter_depth_sequence` is the batch
form over a whole list and gives the same maps.

With ``confidence_sigma`` (and ``average``) each kept pixel also gets a *view confidence* in [0, 1]::

    c = (1 + n) / (1 + 2 * window) / (1 + s / confidence_sigma)

``n`` the agreeing neighbours, ``s`` the standard deviation of log depth over the pixel's own estimate
and theirs (the spread of the views that were averaged): 1 where every neighbour agrees exactly, lower
the fewer views confirm the surface and the more they scatter; 0 where the map has no depth
(:attr:`ConsistencyFilter.confidence`; the run writes it as ``OUT/confidence/``, docs/filtering.md).

Frames near the ends have fewer neighbours; a frame needs ``min(min_views, number of neighbours)``
agreeing views, and a frame with no neighbour at all (a one-frame sequence) is passed through
unchanged, since there is nothing to check it against.

Depth: metres, float, 0 or NaN = no depth. Outputs are float32 (H, W) numpy maps with NaN where a
pixel has no depth or was removed (the ``io`` convention); the fuser treats NaN as "no depth".
All maths is batched in torch over the neighbours and reuses :mod:`monoprior.geometry`'s
backprojection, transforms, projection and integer-centre sampling.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from monoprior.geometry import (K_33_to_44, backproject, invert_intrinsics, invert_pose, project, sample_at_pixels, transform_points,
                                window_zncc)


AVERAGE_SPACES = ("depth", "log", "inverse")
DEFAULT_VIEW_SPACE = "depth"  # the run's view averaging (view_average_config): chosen on the validation sets
# the spread scale of the run's view confidence (view_average_config; scripts/confidence_check.py)
VIEW_CONFIDENCE_SIGMA = 0.02


def _to_space(d: torch.Tensor, space: str) -> torch.Tensor:
    return d if space == "depth" else (torch.log(d.clamp(min=1e-6)) if space == "log" else 1.0 / d.clamp(min=1e-6))


def _from_space(v: torch.Tensor, space: str) -> torch.Tensor:
    return v if space == "depth" else (torch.exp(v) if space == "log" else 1.0 / v.clamp(min=1e-12))


@dataclass
class ConsistencyConfig:
    """Options of the multi-view consistency filter (module docstring).

    Defaults were chosen on the first 75 % of ICL-NUIM kt2 and on synthetic rooms (docs/filtering.md).
    """

    rel_threshold: float = 0.05  # |z - d_neighbour| / d_neighbour for one view to agree
    min_views: int = 3  # agreeing neighbours needed to keep a pixel (k): half of the 2 * window
    window: int = 3  # neighbours before and after each frame (in push order)
    confidence_threshold: float | None = None  # keep only pixels with confidence >= this (when given)
    # photometric check (when given and the frames come with images): a neighbour agrees only where,
    # besides the depth test, its image warped into this frame by this frame's depth matches this
    # frame's image: ZNCC over photometric_window^2 pixels >= photometric_threshold, both patches
    # with a grey-level std >= min_texture (0-1 scale). Depth that several views agree on but that
    # no texture confirms (a monocular guess on a blank wall) is dropped.
    photometric_threshold: float | None = None
    photometric_window: int = 5
    min_texture: float = 0.02
    average: bool = False  # replace kept depth by the mean over the agreeing views
    # the mean's space: "depth" arithmetic, "log" geometric, "inverse" harmonic (the mean of inverse depths,
    # where a frame's scale error from pose jitter against its baseline is symmetric: docs/filtering.md)
    average_space: str = "depth"
    dense: bool = False  # a pixel that too few views confirm keeps its own depth instead of NaN (with average: a dense averaged map)
    # with average: also each pixel's view confidence (module docstring), its spread term's scale (None: not computed)
    confidence_sigma: float | None = None
    device: str = "cpu"

    def validate(self) -> None:
        if not (self.rel_threshold > 0 and np.isfinite(self.rel_threshold)):
            raise ValueError(f"rel_threshold must be a positive number, got {self.rel_threshold}")
        if int(self.min_views) != self.min_views or self.min_views < 1:
            raise ValueError(f"min_views must be a whole number >= 1, got {self.min_views}")
        if int(self.window) != self.window or self.window < 1:
            raise ValueError(f"window must be a whole number >= 1, got {self.window}")
        if self.min_views > 2 * self.window:
            raise ValueError(f"min_views ({self.min_views}) cannot exceed the 2 * window = {2 * self.window} neighbours")
        if self.confidence_threshold is not None and not np.isfinite(self.confidence_threshold):
            raise ValueError(f"confidence_threshold must be finite or None, got {self.confidence_threshold}")
        if self.photometric_threshold is not None and not -1.0 <= self.photometric_threshold <= 1.0:
            raise ValueError(f"photometric_threshold is a ZNCC in [-1, 1] or None, got {self.photometric_threshold}")
        if int(self.photometric_window) != self.photometric_window or self.photometric_window < 3 or self.photometric_window % 2 == 0:
            raise ValueError(f"photometric_window must be an odd whole number >= 3, got {self.photometric_window}")
        if self.average_space not in AVERAGE_SPACES:
            raise ValueError(f"average_space must be one of {', '.join(AVERAGE_SPACES)}, got {self.average_space!r}")
        if self.confidence_sigma is not None and not (self.confidence_sigma > 0 and np.isfinite(self.confidence_sigma)):
            raise ValueError(f"confidence_sigma must be a positive number or None, got {self.confidence_sigma}")
        if not (self.min_texture >= 0 and np.isfinite(self.min_texture)):
            raise ValueError(f"min_texture must be a non-negative number, got {self.min_texture}")


def plane_sweep_filter_config() -> ConsistencyConfig:
    """The defaults for the training-free plane sweep's depth (``--model geometric``, ``--fuse-geometric``).

    Chosen as the best mean mesh F-score of a 54-setting sweep on the training parts of ICL-NUIM kt2
    (first 75 %) and TUM fr1_xyz (first 70 %), which the plane sweep, having no training, has never
    seen (docs/filtering.md). Its errors are independent from view to view (a wrong match in one
    frame is rarely repeated by the next), so two neighbours within 10 % are strong evidence; the
    network's errors are shared by neighbouring views and need the stricter :class:`ConsistencyConfig`
    defaults."""
    return ConsistencyConfig(rel_threshold=0.1, min_views=2, window=2)


def view_average_config(window: int = 8, rel_threshold: float = 0.3, space: str = DEFAULT_VIEW_SPACE,
                        confidence_sigma: float | None = VIEW_CONFIDENCE_SIGMA) -> ConsistencyConfig:
    """The run's multi-view depth averaging (``monoprior run``'s default, ``--view-window``; docs/filtering.md):
    each keyframe's depth becomes the mean of its own and that of every one of the ``window`` keyframes
    before and after it whose surface projects within ``rel_threshold`` of it, and stays its own where none
    does (nothing is removed). Chosen on the validation sets (TUM fr1_xyz and ICL-NUIM kt2 validation
    parts, the procedural rooms) among windows of 2-16 and thresholds of 0.05-1: a network's error in one
    keyframe is partly its own, so its neighbours' views of the same surface average it out; the loose
    threshold keeps the other side of an occlusion edge out while admitting a network's 10-20 %
    errors. It also gives each pixel's view confidence (``confidence_sigma``, module docstring)."""
    return ConsistencyConfig(rel_threshold=rel_threshold, min_views=1, window=window, average=True, dense=True,
                             average_space=space, confidence_sigma=confidence_sigma)


@dataclass
class _View:
    frame_id: object
    depth_hw: torch.Tensor  # float32, 0 = no depth
    K_44: torch.Tensor  # float64
    world_T_cam_44: torch.Tensor  # float64
    confidence_hw: torch.Tensor | None
    gray_hw: torch.Tensor | None = None  # float32 in [0, 1], for the photometric check


def _gray(image, shape, device) -> torch.Tensor:
    a = torch.as_tensor(np.asarray(image)).to(device)
    a = a.to(torch.float32) / 255.0 if a.dtype == torch.uint8 else a.to(torch.float32)
    if a.dim() == 3:  # (H, W, 3) RGB
        from kornia.color import rgb_to_grayscale  # lazily, as model.geometric (CLI start-up time)

        a = rgb_to_grayscale(a.permute(2, 0, 1))[0]
    if tuple(a.shape) != tuple(shape):
        raise ValueError(f"image shape {tuple(a.shape)} differs from depth shape {tuple(shape)}")
    return a


def _view(frame_id, depth_hw, K_33, world_T_cam, confidence_hw, device, image=None) -> _View:
    d = torch.as_tensor(np.asarray(depth_hw, dtype=np.float32) if not isinstance(depth_hw, torch.Tensor) else depth_hw)
    d = d.detach().to(device=device, dtype=torch.float32)
    if d.dim() != 2:
        raise ValueError(f"depth must be (H, W), got shape {tuple(d.shape)}")
    d = torch.where(torch.isfinite(d) & (d > 0), d, torch.zeros_like(d))
    K = torch.as_tensor(np.asarray(K_33, dtype=np.float64)).to(device)
    if K.shape == (3, 3):
        K = K_33_to_44(K)
    T = torch.as_tensor(np.asarray(world_T_cam, dtype=np.float64)).to(device)
    if K.shape != (4, 4) or T.shape != (4, 4):
        raise ValueError(f"K must be 3x3 (or 4x4) and world_T_cam 4x4, got {tuple(K.shape)} and {tuple(T.shape)}")
    c = None
    if confidence_hw is not None:
        c = torch.as_tensor(np.asarray(confidence_hw, dtype=np.float32)).to(device)
        if c.shape != d.shape:
            raise ValueError(f"confidence shape {tuple(c.shape)} differs from depth shape {tuple(d.shape)}")
    return _View(frame_id, d, K, T, c, None if image is None else _gray(image, d.shape, device))


def _sample_neighbours(maps: list[torch.Tensor], pix_n2m: torch.Tensor, hw: tuple[int, int], mode: str):
    """Each neighbour's (H', W') map read at its projected pixels of the frame (integer centres):
    ``(values (N, H*W), inside (N, H*W))``; one batched call when every map has the frame's size."""
    h, w = hw
    n = len(maps)
    if all(tuple(m.shape) == (h, w) for m in maps):
        vals, inside = sample_at_pixels(torch.stack(maps)[:, None], pix_n2m.reshape(n, 2, h, w), mode=mode)
    else:
        outs = [sample_at_pixels(m[None, None], pix_n2m[i:i + 1].reshape(1, 2, h, w), mode=mode) for i, m in enumerate(maps)]
        vals, inside = torch.cat([o[0] for o in outs]), torch.cat([o[1] for o in outs])
    return vals.reshape(n, h * w), inside.reshape(n, h * w)


def _photometric_agreement(ref: _View, neighbours: list[_View], pix_n2m: torch.Tensor, cfg: ConsistencyConfig) -> torch.Tensor:
    """(N, H*W) bool: each neighbour's image, warped into ref by ref's depth (bilinear at the
    projected pixels), matches ref's image by windowed ZNCC (ConsistencyConfig, photometric_*)."""
    h, w = ref.depth_hw.shape
    n = len(neighbours)
    warped, _ = _sample_neighbours([v.gray_hw for v in neighbours], pix_n2m, (h, w), "bilinear")
    # centred grey (ZNCC and variances do not change): the running box sums' float32 cancellation
    # stays far below the texture floor; eps 1e-12 keeps a blank window's ZNCC near 0
    zncc, var_r, var_w = window_zncc(ref.gray_hw[None, None] - 0.5, warped.reshape(n, 1, h, w) - 0.5,
                                     int(cfg.photometric_window), 1e-12)
    t2 = float(cfg.min_texture) ** 2
    ok = (var_r >= t2) & (var_w >= t2) & (zncc >= float(cfg.photometric_threshold))
    return ok.reshape(n, h * w)


def _view_confidence(d_ref_m: torch.Tensor, z_ref_nm: torch.Tensor, agree_nm: torch.Tensor, window: int,
                     sigma: float) -> torch.Tensor:
    """The view confidence of the module docstring per pixel (0 where ``d_ref_m`` has no depth)."""
    n = agree_nm.sum(0).to(torch.float32)
    own = torch.log(d_ref_m.clamp(min=1e-6))
    lz = torch.log(z_ref_nm.clamp(min=1e-6))
    mean = (own + torch.where(agree_nm, lz, 0.0).sum(0)) / (1.0 + n)
    var = ((own - mean) ** 2 + torch.where(agree_nm, (lz - mean) ** 2, 0.0).sum(0)) / (1.0 + n)
    c = (1.0 + n) / (1.0 + 2.0 * window) / (1.0 + var.clamp(min=0.0).sqrt() / sigma)
    return torch.where(d_ref_m > 0, c, 0.0)


def _filter_one(ref: _View, neighbours: list[_View], cfg: ConsistencyConfig) -> tuple[np.ndarray, np.ndarray | None]:
    """``(filtered depth, view confidence)`` of ``ref`` (NaN = no depth) checked against ``neighbours``
    (module docstring); the confidence is None unless ``cfg`` asks for it."""
    d_ref = ref.depth_hw
    h, w = d_ref.shape
    valid = d_ref > 0
    if cfg.confidence_threshold is not None and ref.confidence_hw is not None:
        valid &= ref.confidence_hw >= cfg.confidence_threshold
    if neighbours and valid.any():
        n = len(neighbours)
        # points of ref in every neighbour's camera: nb_T_ref = cam_T_world(nb) @ world_T_cam(ref) (float64 poses)
        nb_T_world = invert_pose(torch.stack([v.world_T_cam_44 for v in neighbours]))
        nb_T_ref = (nb_T_world @ ref.world_T_cam_44).to(torch.float32)  # (N, 4, 4)
        pts_13n = backproject(d_ref[None, None], invert_intrinsics(ref.K_44[None]).to(torch.float32)).reshape(1, 3, -1)
        pts_n3m = transform_points(nb_T_ref, pts_13n.expand(n, 3, -1))
        K_nb = torch.stack([v.K_44 for v in neighbours]).to(torch.float32)
        pix_n2m, z_n1m = project(pts_n3m, K_nb)
        # neighbour depth at the nearest pixel (integer centres); sizes may differ between frames
        d_nb, inside = _sample_neighbours([v.depth_hw for v in neighbours], pix_n2m, (h, w), "nearest")
        z = z_n1m.reshape(n, h * w)
        ok = inside & (z > 0) & (d_nb > 0)
        agree = ok & ((z - d_nb).abs() <= cfg.rel_threshold * d_nb)
        if cfg.photometric_threshold is not None and ref.gray_hw is not None and all(v.gray_hw is not None for v in neighbours):
            agree &= _photometric_agreement(ref, neighbours, pix_n2m, cfg)
        need = min(int(cfg.min_views), n)
        keep = valid.reshape(-1) & (agree.sum(0) >= need)
        shown = valid.reshape(-1) if cfg.dense else keep  # dense: every valid pixel keeps a depth
        out = torch.where(shown, d_ref.reshape(-1), torch.full_like(d_ref.reshape(-1), float("nan")))
        if cfg.average:
            # each agreeing neighbour's surface point (its depth at the projected pixel, along its own ray),
            # brought back into the ref camera; its z there is that view's estimate of the ref depth
            surf_n3m = pts_n3m * (d_nb / z.clamp(min=1e-6))[:, None]
            z_ref = transform_points(invert_pose(nb_T_ref), surf_n3m)[:, 2]
            sp = cfg.average_space
            est = torch.where(agree, _to_space(z_ref, sp), torch.zeros_like(z_ref))
            mean = (_to_space(d_ref.reshape(-1), sp) + est.sum(0)) / (1.0 + agree.sum(0).to(est.dtype))
            out = torch.where(keep, _from_space(mean, sp), out)
            if cfg.confidence_sigma is not None:
                conf = _view_confidence(torch.where(shown, d_ref.reshape(-1), 0.0), z_ref, agree, int(cfg.window),
                                        float(cfg.confidence_sigma))
                return _np(out.reshape(h, w)), _np(conf.reshape(h, w))
        return _np(out.reshape(h, w)), None
    # nothing valid to check, or no neighbour at all (nothing to check against: passed through; the
    # confidence test still applies; the view confidence is that of a pixel no neighbour confirms)
    out = torch.where(valid, d_ref, torch.full_like(d_ref, float("nan")))
    if cfg.average and cfg.confidence_sigma is not None:
        return _np(out), _np(torch.where(valid, 1.0 / (1.0 + 2.0 * int(cfg.window)), 0.0))
    return _np(out), None


def _np(t: torch.Tensor) -> np.ndarray:
    return t.cpu().numpy().astype(np.float32)


class ConsistencyFilter:
    """Streaming multi-view consistency filter (module docstring).

    ``push(frame_id, depth_hw, K_33, world_T_cam, confidence_hw=None, image=None)`` returns a list of
    ``(frame_id, filtered_depth_hw)`` for the frames whose neighbour window became complete (in push
    order; each frame ``window`` pushes after its own); ``flush()`` returns the remaining frames. With
    ``confidence_sigma`` each emitted frame's view confidence waits in :attr:`confidence`
    (``frame_id -> float32 (H, W)``) until the caller pops it.
    """

    def __init__(self, cfg: ConsistencyConfig | None = None):
        self.cfg = cfg or ConsistencyConfig()
        self.cfg.validate()
        self.device = torch.device(self.cfg.device)
        self._buf: list[_View] = []
        self._next = 0  # index in _buf of the next frame to emit
        self.confidence: dict = {}  # frame_id -> view confidence of an emitted frame (with confidence_sigma)

    @property
    def pending(self) -> int:
        """Frames pushed but not yet emitted."""
        return len(self._buf) - self._next

    @property
    def held(self) -> int:
        """Frames held in memory (at most ``2 * window + 1``)."""
        return len(self._buf)

    def _emit(self, i: int) -> tuple[object, np.ndarray]:
        w = int(self.cfg.window)
        nbs = self._buf[max(0, i - w):i] + self._buf[i + 1:i + 1 + w]
        v = self._buf[i]
        depth, conf = _filter_one(v, nbs, self.cfg)
        if conf is not None:
            self.confidence[v.frame_id] = conf
        return v.frame_id, depth

    def _drop_old(self) -> None:
        extra = self._next - int(self.cfg.window)
        if extra > 0:
            del self._buf[:extra]
            self._next -= extra

    def push(self, frame_id, depth_hw, K_33, world_T_cam, confidence_hw=None, image=None) -> list[tuple[object, np.ndarray]]:
        """``image``: the frame's colour (uint8 RGB or grey, or float in [0, 1]) at the depth's size,
        for the photometric check."""
        self._buf.append(_view(frame_id, depth_hw, K_33, world_T_cam, confidence_hw, self.device, image))
        out = []
        w = int(self.cfg.window)
        while self._next + w < len(self._buf):
            out.append(self._emit(self._next))
            self._next += 1
            self._drop_old()
        return out

    def flush(self) -> list[tuple[object, np.ndarray]]:
        out = [self._emit(i) for i in range(self._next, len(self._buf))]
        self._buf.clear()
        self._next = 0
        return out


def filter_depth_sequence_with_confidence(frames, cfg: ConsistencyConfig | None = None) -> list[tuple]:
    """Batch form with the view confidence: ``frames`` is a list of ``(frame_id, depth_hw, K_33,
    world_T_cam[, confidence_hw[, image]])``; returns ``(frame_id, filtered_depth_hw, view confidence or
    None)`` for each, in order (the same maps as the streaming filter and its :attr:`ConsistencyFilter.confidence`)."""
    cfg = cfg or ConsistencyConfig()
    cfg.validate()
    device = torch.device(cfg.device)
    views = [_view(f[0], f[1], f[2], f[3], f[4] if len(f) > 4 else None, device, f[5] if len(f) > 5 else None)
             for f in frames]
    w = int(cfg.window)
    return [(v.frame_id, *_filter_one(v, views[max(0, i - w):i] + views[i + 1:i + 1 + w], cfg)) for i, v in enumerate(views)]


def filter_depth_sequence(frames, cfg: ConsistencyConfig | None = None) -> list[tuple[object, np.ndarray]]:
    """Batch form: ``(frame_id, filtered_depth_hw)`` for each of ``frames``
    (:func:`filter_depth_sequence_with_confidence` without the confidence)."""
    return [(fid, d) for fid, d, _ in filter_depth_sequence_with_confidence(frames, cfg)]


__all__ = ["AVERAGE_SPACES", "VIEW_CONFIDENCE_SIGMA", "ConsistencyConfig", "ConsistencyFilter", "filter_depth_sequence", "filter_depth_sequence_with_confidence", "plane_sweep_filter_config", "view_average_config"]
