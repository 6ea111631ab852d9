"""Per-keyframe latency and peak memory of the MPF network (used by ``monoprior benchmark`` and
benchmarks/bench_model.py).

Online setting: the source frames' matching features are cached (an online pipeline computes them
once per frame), so each keyframe runs the matching encoder on the new frame only, the cost volume,
the fusion modules, the image encoder, the CV encoder and the decoder, plus the monocular prior for
the new frame (not for ``base``, which is SimpleRecon and uses no prior).
"""

from __future__ import annotations

import dataclasses

import statistics
import threading
import time
from dataclasses import dataclass

import torch
from torch import nn

from monoprior.geometry import invert_pose

from monoprior.model.config import ModelConfig, config_to_dict
from monoprior.model.geometric import GeometricConfig, GeometricDepthModel
from monoprior.model.hybrid import HybridConfig, HybridDepthModel
from monoprior.model.mpf import MPFModel

COST_VOLUME_SECTIONS = ("matching_features", "cost_volume", "prior_fusion", "multiscale_fusion")
REST_SECTIONS = ("image_encoder", "cv_encoder_decoder")
GEOMETRIC_SECTIONS = ("aggregation", "refinement", "fill")  # the geometric estimator's, besides the first two
HYBRID_SECTIONS = ("plane_sweep", "far_network", "combine")  # the hybrid's own (with its far-range network)


@dataclass(frozen=True)
class HybridTimed:
    """What to time for ``run --model hybrid``: the network of ``network`` and the plane sweep at its
    size, combined by ``hybrid``. The size attributes are the network's."""

    network: ModelConfig
    hybrid: HybridConfig = HybridConfig()
    far: bool = False
    """also a far-range network (the network's architecture, planes to twice its far plane) that extends the
    hybrid's depth (``--estimator.hybrid.far-weights auto``)"""

    @property
    def name(self) -> str:
        return "hybrid+far" if self.far else "hybrid"

    @property
    def ablation(self) -> str:
        return self.network.ablation

    def __getattr__(self, key):  # image_width, image_height, num_sources, prior_fusion, ...
        if key.startswith("__"):
            raise AttributeError(key)
        return getattr(self.network, key)


def build_benchmark_model(cfg) -> nn.Module:
    """The network for a ModelConfig, the training-free estimator for a GeometricConfig, both
    combined for a :class:`HybridTimed`."""
    if isinstance(cfg, HybridTimed):
        far = MPFModel(dataclasses.replace(cfg.network, max_depth=2 * cfg.network.max_depth)) if cfg.far else None
        return HybridDepthModel(MPFModel(cfg.network), config=cfg.hybrid, far_network=far)
    return GeometricDepthModel(cfg) if isinstance(cfg, GeometricConfig) else MPFModel(cfg)


def uses_prior(cfg) -> bool:
    """Whether a keyframe runs the prior: the network with prior fusion; the geometric estimator
    (its holes are filled from the prior); the hybrid (its fallback scale)."""
    return isinstance(cfg, (GeometricConfig, HybridTimed)) or cfg.prior_fusion


def synthetic_batch(cfg: ModelConfig, device="cpu", b: int = 1, seed: int = 0) -> dict:
    """A plausible keyframe tuple (random images, sources 5-30 cm apart, prior maps) at the config size."""
    g = torch.Generator().manual_seed(seed)
    H, W, S = cfg.image_height, cfg.image_width, cfg.num_sources
    K = torch.tensor([[0.9 * W, 0, W / 2 - 0.5, 0], [0, 0.9 * W, H / 2 - 0.5, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]).expand(b, 4, 4).clone()
    wTc = torch.eye(4).expand(b, 4, 4).clone()
    src = torch.eye(4).repeat(b, S, 1, 1)
    src[:, :, 0, 3] = -torch.linspace(0.05, 0.3, S)
    src[:, :, 2, 3] = torch.linspace(0.0, 0.1, S)
    batch = dict(
        image_b3hw=torch.rand(b, 3, H, W, generator=g),
        src_images_bs3hw=torch.rand(b, S, 3, H, W, generator=g),
        K_b44=K,
        src_K_bs44=K[:, None].expand(b, S, 4, 4).clone(),
        world_T_cam_b44=wTc,
        cam_T_world_b44=invert_pose(wTc),
        src_world_T_cam_bs44=src,
        src_cam_T_world_bs44=invert_pose(src),
        prior_depth_b1hw=torch.rand(b, 1, H, W, generator=g) * 3 + 0.5,
        prior_normals_b3hw=torch.nn.functional.normalize(torch.randn(b, 3, H, W, generator=g), dim=1),
        prior_confidence_b2hw=torch.rand(b, 2, H, W, generator=g),
    )
    return {k: v.to(device) for k, v in batch.items()}


class PriorStandIn(nn.Module):
    """Stand-in of FastDepth's cost when its weights are not given: a MobileNetV2 encoder at 224x224
    plus five depthwise-separable upsampling stages (FastDepth is MobileNet + NNConv5, ~0.7 GMAC)."""

    def __init__(self):
        super().__init__()
        from monoprior.model.encoders import build_encoder

        self.encoder = build_encoder("mobilenet_v2")
        chans = [320, 96, 32, 24, 16, 8]
        layers = []
        for a, b in zip(chans[:-1], chans[1:]):
            layers += [nn.Conv2d(a, a, 5, padding=2, groups=a), nn.Conv2d(a, b, 1), nn.ReLU(inplace=True), nn.Upsample(scale_factor=2)]
        layers += [nn.Conv2d(8, 1, 1)]
        self.decoder = nn.Sequential(*layers)

    def predict(self, image_b3hw, K_b44=None):
        x = torch.nn.functional.interpolate(image_b3hw, size=(224, 224), mode="bilinear", align_corners=False)
        d = self.decoder(self.encoder(x)[-1])
        return torch.nn.functional.interpolate(d, size=image_b3hw.shape[-2:], mode="bilinear", align_corners=False)


def make_prior(prior_weights: str | None, device, prior: str | None = None):
    """(predict callable, description) of the prior a run would use: ``prior`` "learned" is the
    project's own prior (its shipped weights unless ``prior_weights``), the real cost; otherwise
    FastDepth through monoprior.priors when its weights are given, else the stand-in of its cost
    (measured here: 51 ms against FastDepth's 57 ms of CPU time per frame, one thread)."""
    from monoprior.priors import canonical_name, get_prior

    name = canonical_name(prior) if prior else "fastdepth"
    if name == "learned":
        from .weights_registry import resolve_prior_weights

        w = resolve_prior_weights(prior_weights or "learned-prior-lite")
        return get_prior("learned", weights=w, device=device).predict, f"learned ({w})"
    if name != "fastdepth" or prior_weights:
        return get_prior(name, weights=prior_weights, device=device).predict, f"{name} (monoprior.priors)"
    standin = PriorStandIn().to(device).eval()
    return standin.predict, "stand-in of FastDepth's cost (MobileNetV2 @224 + NNConv-like decoder; no --prior-weights given)"


class _PeakRSS:
    """Samples the process RSS in a thread (CPU peak memory)."""

    def __init__(self, interval=0.002):
        import psutil

        self.proc = psutil.Process()
        self.interval = interval
        self.peak = self.proc.memory_info().rss
        self._stop = threading.Event()

    def __enter__(self):
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self.proc.memory_info().rss)
            time.sleep(self.interval)

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, self.proc.memory_info().rss)


class _KeyframeRunner:
    """One model, one synthetic keyframe, optional prior; ``one()`` times a keyframe."""

    def __init__(self, cfg: ModelConfig | GeometricConfig, device, prior_weights=None, online=True, prior: str | None = None):
        self.device = device = torch.device(device)
        torch.manual_seed(0)
        self.model = build_benchmark_model(cfg).to(device).eval()
        self.batch = batch = synthetic_batch(cfg, device)
        self.prior_fn, self.prior_desc = (
            make_prior(prior_weights, device, prior) if uses_prior(cfg) else (None, "none (base = SimpleRecon uses no prior)")
        )
        if online:
            with torch.no_grad():
                feats = self.model.compute_matching_features(batch["src_images_bs3hw"].flatten(0, 1))
            batch["src_matching_feats_bschw"] = feats.unflatten(0, (1, cfg.num_sources))
            if not isinstance(cfg, HybridTimed):  # the hybrid's sweep reads the source images (its own features)
                del batch["src_images_bs3hw"]

    def _sync(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @torch.no_grad()
    def one(self) -> dict:
        t = {}
        self._sync()
        c0 = time.process_time()
        t0 = time.perf_counter()
        if self.prior_fn is not None:
            self.prior_fn(self.batch["image_b3hw"], self.batch["K_b44"])
        self._sync()
        t1 = time.perf_counter()
        self.model(self.batch, timings=t)
        self._sync()
        t2 = time.perf_counter()
        t["prior"] = t1 - t0
        t["model"] = t2 - t1
        t["total"] = t2 - t0
        t["cpu"] = time.process_time() - c0
        return t


def interleaved_latency(cfgs: list[ModelConfig], device="cpu", repeats: int = 9, warmup: int = 1, prior_weights=None,
                        prior: str | None = None) -> list[dict]:
    """Median latency of several configs measured round-robin in one process (keyframe by keyframe),
    so that a changing machine load hits all of them alike: the fair way to compare ablations on a
    shared machine. No memory figures (use :func:`benchmark_model`)."""
    runners = [_KeyframeRunner(c, device, prior_weights, prior=prior) for c in cfgs]
    for _ in range(warmup):
        for r in runners:
            r.one()
    runs = [[] for _ in runners]
    for _ in range(repeats):
        for i, r in enumerate(runners):
            runs[i].append(r.one())
    out = []
    for c, r, rs in zip(cfgs, runners, runs):
        out.append({"config": c.name, "ablation": c.ablation, "prior": r.prior_desc, **_summarise(rs)})
    return out


def _summarise(runs: list[dict]) -> dict:
    def med(key):
        return statistics.median(r.get(key, 0.0) for r in runs)

    cvf = [sum(r.get(k, 0.0) for k in COST_VOLUME_SECTIONS) for r in runs]
    rest = [r["model"] - sum(r.get(k, 0.0) for k in COST_VOLUME_SECTIONS) for r in runs]
    return {
        "latency_s": {
            "prior": med("prior"),
            "cost_volume_fusion": statistics.median(cvf),
            "rest": statistics.median(rest),
            "model": med("model"),
            "total": med("total"),
        },
        "sections_s": {k: med(k) for k in COST_VOLUME_SECTIONS + REST_SECTIONS + GEOMETRIC_SECTIONS + HYBRID_SECTIONS
                       if k not in GEOMETRIC_SECTIONS + HYBRID_SECTIONS or any(k in r for r in runs)},
        "cpu_time_s": med("cpu"),
    }


def benchmark_model(cfg: ModelConfig, device="cpu", repeats: int = 5, warmup: int = 1, prior_weights: str | None = None,
                    online: bool = True, prior: str | None = None) -> dict:
    """Median per-keyframe latency (s) by section, and peak memory (MB), batch 1, after warm-up."""
    device = torch.device(device)
    rss0 = None
    if device.type == "cpu":
        import psutil

        rss0 = psutil.Process().memory_info().rss
    else:
        torch.cuda.reset_peak_memory_stats(device)
        mem0 = torch.cuda.memory_allocated(device)
    runner = _KeyframeRunner(cfg, device, prior_weights, online, prior)
    prior_desc, model, one = runner.prior_desc, runner.model, runner.one

    runs = []
    for _ in range(warmup):
        one()
    if device.type == "cpu":
        with _PeakRSS() as peak:
            for _ in range(repeats):
                runs.append(one())
        peak_mb = max(0.0, (peak.peak - rss0) / 2**20)  # the allocator may have returned memory since rss0
    else:
        for _ in range(repeats):
            runs.append(one())
        peak_mb = (torch.cuda.max_memory_allocated(device) - mem0) / 2**20
    return {
        "config": cfg.name,
        "ablation": cfg.ablation,
        "device": str(device),
        "threads": torch.get_num_threads(),
        "image_size": [cfg.image_width, cfg.image_height],
        "num_depth_planes": cfg.num_depth_planes,
        "num_sources": cfg.num_sources,
        "image_encoder": getattr(cfg, "image_encoder", "none"),
        "repeats": repeats,
        "online_cached_source_features": online,
        "prior": prior_desc,
        # latency_s, sections_s, cpu_time_s (process CPU seconds per keyframe, all threads; with one
        # thread close to the idle wall time even on a loaded machine)
        **_summarise(runs),
        "peak_memory_mb": peak_mb,
        "peak_memory_kind": "RSS increase over the process before building the model (weights + activations)"
        if device.type == "cpu"
        else "torch.cuda.max_memory_allocated increase",
        "num_parameters": sum(p.numel() for p in model.parameters()),
        "model_config": config_to_dict(cfg),
    }
