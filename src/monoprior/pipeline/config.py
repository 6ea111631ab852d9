"""The run's options (:class:`RunConfig`), its result (:class:`RunSummary`) and the construction of
its model, prior and device (one function each, so a new ``--model`` choice is a local change)."""

from __future__ import annotations

import json
import math
import shutil
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import torch

from monoprior.io.errors import InputError

REPORT_FRAMES = 8


class UntrainedWarning(UserWarning):
    """The model has random weights: its depth means nothing."""


VOXEL_M = 0.04  # the TSDF's voxel for a scene at the trained planes' scale (scene scale 1)
FUSION_MAX_DEPTH_M = 3.0  # the depth limit of fusion at scene scale 1


@dataclass
class RunConfig:
    sequence: str
    out: str
    format: str | None = None
    reader_options: dict = field(default_factory=dict)
    weights: str | None = None  # .safetensors path or registered name; None: the shipped default for the
    # prior if installed (weights_registry.resolve_run_defaults), else untrained; "untrained": random init
    model_config: object = "lite"  # preset name or ModelConfig, used when there are no weights
    model: str = "mpf"  # "mpf" (the network), "geometric" (training-free plane sweep, model.geometric;
    # takes no weights, a GeometricConfig as model_config, and no prior unless one is given) or "hybrid"
    # (model.hybrid: the plane sweep's matches, the network's depth rescaled to them in its holes)
    prior: str | None = None  # None: "fastdepth" when prior_weights is given, else "none"
    prior_weights: str | None = None
    prior_cache: str | None = None  # folder for a PriorCache (optional)
    # prior "sensor" (the sequence's own depth maps as the prior): withhold a checkerboard of cells of
    # this side (normalised image units) from it and score only those pixels (0: give it everything)
    sensor_holdout: float = 0.0
    device: str = "auto"
    threads: int | None = None
    frames: str = "keyframes"  # or "all"
    fuse: bool = True
    resume: bool = False
    max_frames: int | None = None
    voxel_size: float | None = None  # metres; None: VOXEL_M divided by the run's scene scale (depth_range)
    fusion_max_depth: float | None = None  # metres; None: FUSION_MAX_DEPTH_M divided by the scene scale
    # the real depths the estimator's planes cover (pipeline.depth_range): "auto" (from the prior's depth;
    # as trained for room-scale scenes), "fixed" (as trained), or (min, max) metres
    depth_range: object = "auto"
    # the GT depths the depth metrics score, (min, max) metres; None: SimpleRecon's 0.5-10 m
    eval_range: tuple | None = None
    gt_mesh: str | None = None
    report_frames: int = REPORT_FRAMES
    mesh_samples: int = 200_000
    progress: bool = True
    seed: int = 0
    serial: bool = False  # run every stage in the main thread, one after another (same files)
    filter: bool = False  # depth-consistency filter: also write depth_filtered/ (fusion.consistency)
    fuse_unfiltered: bool = False  # with filter: fuse the unfiltered depth (default: the filtered)
    # with filter: a monoprior.fusion.ConsistencyConfig for every filtered depth stream, or a dict of its
    # fields replacing those of each estimator's defaults (what the --filter-* options give), or None:
    # the defaults, ConsistencyConfig() for the network, plane_sweep_filter_config() for the plane sweep
    filter_config: object = None
    fuse_geometric: bool = False  # also run the plane sweep (model.geometric) on each tuple (the hybrid: take
    # its own) and fuse its filtered depth, the model's filtered depth filling its holes (implies filter;
    # writes depth_geometric/)
    geometric_mesh_only: bool = False  # with fuse_geometric: fuse the plane sweep's filtered depth alone (the
    # estimator's depth maps are written, but no estimator depth fills the sweep's holes in the mesh)
    cost_volume_metrics: bool = False  # Table 7 metrics of the network's volumes against GT (frames.json,
    # metrics.json, the report); a research measurement that costs about as much as the depth metrics
    adaptation: dict | None = None  # the figures of the test-time adaptation that made `weights` (run --adapt):
    # recorded in run.json, metrics.json and the report

    def __post_init__(self):
        if self.geometric_mesh_only:
            self.fuse_geometric = True
        if self.fuse_geometric:
            self.filter = True

    def check(self) -> None:
        """InputError for options that cannot work (before anything is read or written)."""
        if self.frames not in ("keyframes", "all"):
            raise InputError(None, f"--frames must be 'keyframes' or 'all', got {self.frames!r}")
        if self.voxel_size is not None and (self.voxel_size <= 0 or not math.isfinite(self.voxel_size)):
            raise InputError(None, f"--voxel-size must be a positive number of metres, got {self.voxel_size}")
        if self.fusion_max_depth is not None and (self.fusion_max_depth <= 0 or not math.isfinite(self.fusion_max_depth)):
            raise InputError(None, f"--max-depth must be a positive number of metres, got {self.fusion_max_depth}")
        from .depth_range import parse_depth_range

        try:
            parse_depth_range(self.depth_range)
        except ValueError as e:
            raise InputError(None, f"--depth-range: {e}") from None
        if self.eval_range is not None:
            try:
                lo, hi = (float(x) for x in self.eval_range)
            except (TypeError, ValueError):
                raise InputError(None, f"--eval-range must be MIN MAX in metres, got {self.eval_range!r}") from None
            if not (0 <= lo < hi and math.isfinite(hi)):
                raise InputError(None, f"--eval-range needs 0 <= MIN < MAX, got {lo:g} {hi:g}")
        if self.max_frames is not None and self.max_frames < 1:
            raise InputError(None, f"--max-frames must be >= 1, got {self.max_frames}")
        from monoprior.priors import canonical_name

        if not (self.sensor_holdout >= 0 and math.isfinite(self.sensor_holdout)):
            raise InputError(None, f"--sensor-holdout must be a cell size >= 0, got {self.sensor_holdout}")
        if self.sensor_holdout and canonical_name(self.prior) != "sensor":
            raise InputError(None, "--sensor-holdout withholds the sensor's depth from --prior sensor; it needs --prior sensor")
        if self.fuse_geometric and self.model == "geometric":
            raise InputError(None, "--mesh-from sweep / both (--fuse-geometric) add the plane sweep beside the estimator; "
                             "--model geometric is the plane sweep: use --filter")
        if self.filter_config is not None:
            try:
                main, aux = self.filter_configs()
            except TypeError as e:  # a field ConsistencyConfig does not have
                raise InputError(None, f"filter options: {e}") from None
            streams = [("filter options", main)]
            if self.fuse_geometric:
                streams.append(("filter options, for the plane sweep's depth", aux))
            for label, fc in streams:
                try:
                    fc.validate()
                except (ValueError, TypeError) as e:
                    raise InputError(None, f"{label}: {e}") from None

    def fusion_settings(self, scene_scale: float = 1.0) -> tuple[float, float]:
        """``(voxel size, fusion max depth)`` in metres: the given ones, else the defaults divided by
        the run's scene scale (a close-range capture scaled up by 6 fuses at 6x finer voxels)."""
        v = self.voxel_size if self.voxel_size is not None else VOXEL_M / scene_scale
        d = self.fusion_max_depth if self.fusion_max_depth is not None else FUSION_MAX_DEPTH_M / scene_scale
        return float(v), float(d)

    def filter_configs(self) -> tuple:
        """``(the predicted depth's filter settings, those of the plane sweep beside it)``: with
        ``--fuse-geometric`` the second filters the plane sweep's depth; each starts from its
        estimator's defaults, which ``filter_config`` replaces (a ConsistencyConfig) or amends (a dict)."""
        import dataclasses

        from monoprior.fusion.consistency import ConsistencyConfig, plane_sweep_filter_config

        def settle(default):
            fc = self.filter_config
            if fc is None:
                return default
            if isinstance(fc, dict):
                return dataclasses.replace(default, **fc)
            return fc

        # the hybrid's depth is the plane sweep's where it matched, whose errors are independent from view
        # to view: the sweep's looser filter (docs/filtering.md)
        main = plane_sweep_filter_config() if self.model in ("geometric", "hybrid") else ConsistencyConfig()
        return settle(main), settle(plane_sweep_filter_config())


@dataclass
class RunSummary:
    out: Path
    frames_read: int
    frames_predicted: int
    frames_resumed: int
    frames_skipped: int
    seconds: float
    timings: dict  # stage -> seconds per predicted frame on the critical path (the main loop's wall time)
    metrics: dict | None
    untrained: bool
    mesh_vertices: int | None
    note: str | None = None  # e.g. which shipped default weights were chosen

    def line(self) -> str:
        fps = self.frames_read / max(self.seconds, 1e-9)
        per = self.seconds / max(self.frames_predicted - self.frames_resumed, 1)
        s = (f"{self.frames_read} frames read, {self.frames_predicted} predicted"
             f"{f' ({self.frames_resumed} resumed)' if self.frames_resumed else ''}"
             f"{f', {self.frames_skipped} skipped' if self.frames_skipped else ''} in {self.seconds:.1f} s "
             f"({fps:.2f} frames/s, {per:.3f} s per predicted frame end to end)")
        if self.metrics and self.metrics.get("depth"):
            d = self.metrics["depth"]
            p, q = d.get("prediction", {}).get("abs_rel"), d.get("prior", {}).get("abs_rel")
            if p is not None:
                s += f"; AbsRel {p:.3f}" + (f" (prior {q:.3f})" if q is not None else "")
        if self.mesh_vertices is not None:
            s += f"; mesh {self.mesh_vertices} vertices"
        if self.untrained:
            s += "; UNTRAINED weights"
        return s + f" -> {self.out}"


def build_aux_model(mcfg):
    """The plane sweep of ``--fuse-geometric``, at the network's input size and number of sources."""
    from monoprior.model.geometric import GeometricConfig, GeometricDepthModel

    return GeometricDepthModel(GeometricConfig(image_width=mcfg.image_width, image_height=mcfg.image_height,
                                               num_sources=mcfg.num_sources))


def resolve_device(device: str | None) -> torch.device:
    d = (device or "auto").lower()
    if d == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if d.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(None, f"--device {device}: no CUDA device is available (use --device cpu)")
    try:
        return torch.device(d)
    except RuntimeError:
        raise InputError(None, f"--device must be auto, cpu or cuda[:N], got {device!r}") from None


def build_model(weights: str | None, model_config="lite", device="cpu", seed: int = 0, kind: str = "mpf"):
    """``(model, weights_path or None)``. No weights: a seeded random init of the preset (warned).
    ``kind="geometric"``: the training-free estimator (``model_config`` a GeometricConfig, else its defaults);
    ``kind="hybrid"``: the plane sweep with the network's depth in its holes (:mod:`monoprior.model.hybrid`)."""
    from monoprior.evaluation.weights_registry import resolve_weights
    from monoprior.model import MPFModel, ModelConfig, get_config, load_weights

    if kind == "geometric":
        from monoprior.model.geometric import GeometricConfig, GeometricDepthModel, geometric_config_from_dict

        if weights is not None:
            raise InputError(None, "--model geometric is training-free: it takes no --weights")
        gcfg = model_config if isinstance(model_config, GeometricConfig) else GeometricConfig()
        if isinstance(model_config, (str, Path)) and str(model_config).lower().endswith(".json"):  # --config FILE.json
            try:
                gcfg = geometric_config_from_dict(json.loads(Path(model_config).read_text()))
            except (OSError, ValueError) as e:
                raise InputError(model_config, f"bad geometric config ({e})") from None
        return GeometricDepthModel(gcfg).to(device).eval(), None
    if kind not in ("mpf", "hybrid"):
        raise InputError(None, f"--model must be 'mpf', 'hybrid' or 'geometric', got {kind!r}")
    hcfg = None
    if kind == "hybrid":
        from monoprior.model.hybrid import HybridConfig, HybridDepthModel

        if isinstance(model_config, HybridConfig):  # the combination's settings; the network's are its weights'
            hcfg, model_config = model_config, "lite"
    path = resolve_weights(weights)
    if path is not None:
        net = load_weights(path, device=device).eval()
        if kind == "hybrid":
            return HybridDepthModel(net, config=hcfg).to(device).eval(), path
        return net, path
    cfg = model_config if isinstance(model_config, ModelConfig) else get_config(str(model_config))
    warnings.warn("no trained MPF weights given (--weights): using a randomly initialised "
                  f"'{cfg.name}' model, so the predicted depth is UNTRAINED and meaningless", UntrainedWarning, stacklevel=2)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = MPFModel(cfg)
    if kind == "hybrid":
        model = HybridDepthModel(model, config=hcfg)
    return model.to(device).eval(), None


def build_prior(name: str | None, weights: str | None, device, seq=None, sensor_holdout: float = 0.0):
    """The run's prior; ``"sensor"`` reads ``seq``'s own depth maps (InputError when it has none)."""
    from monoprior.priors import canonical_name, get_prior

    if name is None:
        name = "fastdepth" if weights else "none"
    name = canonical_name(name)
    if name == "sensor":
        from monoprior.priors.sensor import sequence_depth_lookup

        if seq is None or not seq.has_depth:
            raise InputError(getattr(seq, "root", None), "--prior sensor uses the capture's own depth maps, but this "
                             "sequence has none (use a prior model: --prior learned or fastdepth)")
        return get_prior(name, device=device, depth_of=sequence_depth_lookup(seq), holdout_cell=sensor_holdout,
                         source=str(seq.root))
    return get_prior(name, weights=weights, device=device)


def check_disk_space(out: Path, frames: int, width: int, height: int, mode: str) -> None:
    """InputError when the disk under ``out`` obviously cannot hold the run's outputs."""
    probe = out
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    try:
        free = shutil.disk_usage(probe).free
    except OSError:
        return
    predicted = frames if mode == "all" else max(1, frames // 3)
    # two uint16 PNGs per predicted frame (nearest-upsampled depth compresses to ~2-10 % of raw on
    # ICL-NUIM; 15 % allows for noisy priors), plus the mesh and the report
    need = int(predicted * 2 * width * height * 2 * 0.15 + 64 * 2**20)
    if free < need:
        raise InputError(out, f"only {free / 2**20:.0f} MiB free on this disk; this run needs about {need / 2**20:.0f} MiB")


__all__ = ["FUSION_MAX_DEPTH_M", "VOXEL_M", "REPORT_FRAMES", "RunConfig", "RunSummary", "UntrainedWarning", "build_model", "build_prior",
           "build_aux_model", "check_disk_space", "resolve_device"]
