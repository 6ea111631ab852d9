"""The run's options (:class:`RunConfig`), its result (:class:`RunSummary`) and the construction of
its model, prior and device (one function each, so a new ``--model`` choice is a local change)."""

from __future__ import annotations

import dataclasses
import math
import shutil
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import torch
from tyro import conf
from tyro.conf import arg

from monoprior.config import ConfigError, option_flag
from monoprior.config import validate as validate_tree
from monoprior.io.errors import InputError
from monoprior.io.readers.options import ReaderConfig
from monoprior.model.geometric import GeometricConfig
from monoprior.model.hybrid import HybridConfig

REPORT_FRAMES = 8


class UntrainedWarning(UserWarning):
    """The model has random weights: its depth means nothing."""


VOXEL_M = 0.04  # the TSDF's voxel for a scene at the trained planes' scale (scene scale 1)
FUSION_MAX_DEPTH_M = 3.0  # the depth limit of fusion at scene scale 1


def _positive(key: str, value, unit: str = "") -> None:
    if value is not None and not (value > 0 and math.isfinite(value)):
        raise ConfigError(key, f"must be a positive number{unit}, got {value}")


ESTIMATORS = ("hybrid", "mpf", "geometric")


@dataclass
class EstimatorConfig:
    """What predicts the depth: the hybrid (the plane sweep's matches give the metric scale, the MPF
    network's depth rescaled to them the structure), the MPF network alone, or the training-free plane
    sweep (docs/geometric.md)."""

    model: Annotated[Literal["hybrid", "mpf", "geometric"], arg(aliases=("--model",))] = "hybrid"
    """hybrid (default, the best measured on the validation sets), mpf (the network alone) or geometric (the plane sweep)"""
    weights: Annotated[str | None, arg(aliases=("--weights",))] = None
    """MPF weights: a .safetensors file, a registered name, or 'untrained' (default: the shipped default
    weights for the prior when installed, else an untrained model, with a warning)"""
    preset: str = "lite"
    """the architecture of an untrained network (no weights): a preset of monoprior.model"""
    hybrid: HybridConfig = field(default_factory=HybridConfig)
    """how the hybrid combines the plane sweep and the network (default: the frame combination; far_weights
    auto extends it beyond the network's planes with the registered far-range network for the prior)"""
    geometric: GeometricConfig = field(default_factory=GeometricConfig)
    """the plane sweep's settings (--model geometric)"""
    size: Annotated[str, arg(aliases=("--size",))] = "auto"
    """the estimator's input size: auto (the trained size's pixel count at the frames' own aspect ratio, so
    that a portrait or 16:9 frame is not squashed: 192x256, 288x160), trained (the size it was trained at,
    256x192, whatever the frames' shape), or WxH (multiples of 32; 16 for --model geometric)"""
    flip: Annotated[bool | None, arg(aliases=("--flip",), metavar="{True,False}")] = None
    """test-time flip average: the network also predicts the tuple's mirror image, and each depth is the
    mean of both in log depth (a second pass of the network). Default (None): on where a network runs
    (the default rule's pick on the validation sets, README "Estimators"), off for --model geometric and
    --online; --flip / --no-flip: always / never"""
    # a custom architecture for an untrained network (programmatic use, e.g. tests); None: ``preset``
    network: conf.Suppress[object] = None

    def validate(self) -> None:
        from monoprior.model import PRESETS

        if self.network is None and self.preset not in PRESETS:
            raise ConfigError("preset", f"must be one of {', '.join(PRESETS)}, got {self.preset!r}")
        self.input_size()

    def flipped(self) -> bool:
        """Whether the network predicts with the test-time flip average (:attr:`flip` resolved: None is on
        for a network, off for the plane sweep, which has none)."""
        return self.model != "geometric" if self.flip is None else bool(self.flip)

    def input_size(self) -> str | tuple[int, int]:
        """``size`` parsed: ``"auto"``, ``"trained"`` or ``(W, H)``."""
        s = str(self.size).strip().lower()
        if s in ("auto", "trained"):
            return s
        w, sep, h = s.partition("x")
        if sep and w.isdigit() and h.isdigit() and int(w) > 0 and int(h) > 0 and int(w) % 16 == 0 and int(h) % 16 == 0:
            return int(w), int(h)
        raise ConfigError("size", f"must be auto, trained or WxH in positive multiples of 16 (32 for the network), got {self.size!r}")

    def chosen_size(self, trained_wh: tuple[int, int], frame_wh: tuple[int, int] | None, multiple: int) -> tuple[int, int]:
        """The input size to run at (:meth:`input_size`) for an estimator trained at ``trained_wh`` whose
        sizes are multiples of ``multiple``, on frames of ``frame_wh`` (None: unknown, the trained size)."""
        from monoprior.geometry import aspect_size

        spec = self.input_size()
        if spec == "trained" or (spec == "auto" and frame_wh is None):
            return tuple(int(v) for v in trained_wh)
        if spec == "auto":
            return aspect_size(frame_wh[0], frame_wh[1], int(trained_wh[0]) * int(trained_wh[1]), multiple)
        if spec[0] % multiple or spec[1] % multiple:
            raise InputError(None, f"--size {spec[0]}x{spec[1]}: this estimator's input size must be multiples of {multiple}")
        return spec


@dataclass
class PriorConfig:
    """The monocular prior (docs/priors.md)."""

    name: Annotated[str | None, arg(aliases=("--prior",))] = None
    """fastdepth, metric3d, depth_anything_v2, learned, precomputed, sensor (the capture's own depth maps:
    LiDAR, Kinect), none (default: that of the shipped default weights; fastdepth when only weights are given)"""
    weights: Annotated[str | None, arg(aliases=("--prior-weights",))] = None
    """weights file / folder of the prior, or a registered name"""
    cache: Annotated[str | None, arg(aliases=("--prior-cache",))] = None
    """cache prior outputs in this folder"""
    sensor_holdout: Annotated[float, arg(aliases=("--sensor-holdout",))] = 0.0
    """with --prior sensor: withhold a checkerboard of cells of this side (normalised image units; 0.1 when
    given without a value) from the prior and score only those pixels"""

    def validate(self) -> None:
        from monoprior.priors import canonical_name

        if not (self.sensor_holdout >= 0 and math.isfinite(self.sensor_holdout)):
            raise ConfigError("sensor_holdout", f"must be a cell size >= 0, got {self.sensor_holdout}")
        if self.sensor_holdout and canonical_name(self.name) != "sensor":
            raise ConfigError("sensor_holdout", "withholds the sensor's depth from --prior sensor; it needs --prior sensor")


@dataclass
class FilterConfig:
    """The multi-view depth-consistency filter (docs/filtering.md): also write depth_filtered/ and fuse it.
    A threshold given here replaces that of each estimator's defaults (and turns the filter on)."""

    enabled: Annotated[bool, arg(aliases=("--filter",))] = False
    """filter the depth (with --model geometric: the most accurate meshes measured here)"""
    rel: Annotated[float | None, arg(aliases=("--filter-rel",))] = None
    """relative depth difference for a neighbour to agree (default 0.05; the plane sweep's 0.1)"""
    views: Annotated[int | None, arg(aliases=("--filter-views",))] = None
    """agreeing neighbours needed (default 3; the plane sweep's 2)"""
    window: Annotated[int | None, arg(aliases=("--filter-window",))] = None
    """neighbours before and after (default 3; the plane sweep's 2)"""
    photometric: Annotated[float | None, arg(aliases=("--filter-photometric",))] = None
    """also require the neighbour's image, warped by the depth, to match (windowed ZNCC >= this, e.g. 0.5)"""
    min_texture: Annotated[float | None, arg(aliases=("--filter-min-texture",))] = None
    """with photometric: least grey-level std (0-1) of a patch that can confirm (default 0.02)"""
    min_confidence: Annotated[float | None, arg(aliases=("--filter-min-confidence",))] = None
    """also drop every pixel whose view confidence (OUT/confidence/, 0-1) is below this (needs the view averaging)"""
    fuse_unfiltered: Annotated[bool, arg(aliases=("--fuse-unfiltered",))] = False
    """fuse the unfiltered depth"""

    def overrides(self) -> dict:
        """The ConsistencyConfig fields this section sets."""
        pairs = (("rel_threshold", self.rel), ("min_views", self.views), ("window", self.window),
                 ("photometric_threshold", self.photometric), ("min_texture", self.min_texture),
                 ("confidence_threshold", self.min_confidence))
        return {k: v for k, v in pairs if v is not None}

    def validate(self) -> None:
        if self.rel is not None and not 0 < self.rel < 1:
            raise ConfigError("rel", f"must be in (0, 1), got {self.rel:g}")
        for key in ("views", "window"):
            v = getattr(self, key)
            if v is not None and v < 1:
                raise ConfigError(key, f"must be at least 1, got {v}")
        if self.photometric is not None and not -1 <= self.photometric <= 1:
            raise ConfigError("photometric", f"is a ZNCC threshold in [-1, 1], got {self.photometric:g}")
        if self.min_texture is not None and not 0 <= self.min_texture < 1:
            raise ConfigError("min_texture", f"is a grey-level std in [0, 1), got {self.min_texture:g}")
        if self.min_confidence is not None and not 0 <= self.min_confidence <= 1:
            raise ConfigError("min_confidence", f"is a view confidence in [0, 1], got {self.min_confidence:g}")


@dataclass
class ViewAverageConfig:
    """Multi-view depth averaging (docs/filtering.md): each keyframe's written depth is the mean of its own and
    that of its neighbouring keyframes that agree with it (their surface within --view-rel), its own elsewhere."""

    window: Annotated[int | None, arg(aliases=("--view-window",))] = None
    """keyframes before and after each one averaged into it (default 8; 0: off, each keyframe's own depth, as --online: it waits for later keyframes)"""
    rel: Annotated[float | None, arg(aliases=("--view-rel",))] = None
    """relative depth difference within which a neighbour's depth is averaged in (default 0.3)"""
    space: Annotated[Literal["depth", "log", "inverse"] | None, arg(aliases=("--view-space",))] = None
    """the mean's space: depth (arithmetic), log (geometric) or inverse (harmonic: the mean of inverse depths,
    unbiased under the scale error that pose jitter gives each keyframe; docs/filtering.md); default depth"""

    def validate(self) -> None:
        if self.window is not None and self.window < 0:
            raise ConfigError("window", f"must be 0 (off) or more, got {self.window}")
        if self.rel is not None and not 0 < self.rel <= 1:
            raise ConfigError("rel", f"must be in (0, 1], got {self.rel:g}")


@dataclass
class FusionConfig:
    """The TSDF mesh."""

    fuse: bool = True
    """fuse a mesh (--no-fuse: none)"""
    voxel_size: float | None = None
    """TSDF voxel size in metres (default 0.04, divided by the scene scale of --depth-range)"""
    max_depth: float | None = None
    """TSDF fusion max depth in metres (default 3, divided by the scene scale of --depth-range)"""
    mesh_from: Literal["matches", "sweep", "estimator", "both"] | None = None
    """what the mesh fuses: matches (the hybrid's default: its sweep's kept matches, its network's depth rescaled to them in their holes), sweep (the sweep's depth alone, holes from the prior), both (= --fuse-geometric: the sweep's, the estimator's in its holes), estimator (its own depth; the default of mpf and geometric); all but estimator filter and write depth_geometric/"""

    def validate(self) -> None:
        _positive("voxel_size", self.voxel_size, " of metres")
        _positive("max_depth", self.max_depth, " of metres")


@dataclass
class EvaluationConfig:
    """Metrics against GT (when the sequence has it) and the report."""

    eval_range: Annotated[tuple[float, float] | None, arg(metavar="MIN MAX")] = None
    """GT depths the depth metrics score, metres (default SimpleRecon's 0.5 10, divided by the scene scale)"""
    gt_mesh: str | None = None
    """GT mesh for the mesh metrics (default: fused from GT depth)"""
    cost_volume_metrics: bool = False
    """also score the network's cost volumes against GT (paper Table 7: Rank Percentile, Depth Margin, Quadfit MAE)"""
    report_frames: int = REPORT_FRAMES
    """frames pictured in report.html"""
    mesh_samples: int = 200_000
    """points sampled per mesh for the mesh metrics"""

    def validate(self) -> None:
        if self.eval_range is not None:
            lo, hi = self.eval_range
            if not (0 <= lo < hi and math.isfinite(hi)):
                raise ConfigError("eval_range", f"needs 0 <= MIN < MAX, got {lo:g} {hi:g}")


@dataclass
class AdaptOptions:
    """Test-time adaptation before the final pass (docs/adapt.md; monoprior.training.adapt.AdaptConfig)."""

    enabled: Annotated[bool | None, arg(aliases=("--adapt",), metavar="{True,False}")] = None
    """fine-tune the network on this sequence first (no GT; OUT/adapt/), then run with it. Default (None): when the network is trained, the sequence gives 2+ keyframe tuples (some held out to check it from 6) and its metric poses jitter by at most 2 mm (inspect's pose jitter, times the depth range's scale), the best path on the validation sets (README); True (--adapt): whatever the tuples and poses; False (--no-adapt; --online, the causal single pass): no adaptation, the hybrid then combining as blend unless --hybrid-mode is given"""
    time: Annotated[float, arg(aliases=("--adapt-time",))] = 300.0
    """seconds the whole adaptation may take (300 keyframes on 2 CPU cores)"""
    lr: Annotated[float | None, arg(aliases=("--adapt-lr",))] = None
    """Adam learning rate (default 5e-5)"""
    fp32: Annotated[bool, arg(aliases=("--adapt-fp32",))] = False
    """write the adapted weights in float32 (default float16)"""
    seed: Annotated[int, arg(aliases=("--adapt-seed",))] = 0
    """seed of the adaptation's order of training tuples (and mirrored steps): another seed measures its run-to-run spread (docs/adapt.md)"""
    holdout: Annotated[int | None, arg(aliases=("--adapt-holdout",))] = None
    """keyframe tuples held out to stop early and to gate the adapted weights; default: none below 6 tuples, else N / 8 (2 to 8)"""
    pseudo_far: Annotated[float | None, arg(aliases=("--adapt-pseudo-far",))] = None
    """pseudo-labels only below this fraction of the plane sweep's far plane (e.g. 0.8: 4 m of its 5 m), for a network whose planes reach farther than the sweep's; default: every consistent match"""

    def validate(self) -> None:
        _positive("time", self.time, " of seconds")
        _positive("lr", self.lr)
        if self.holdout is not None and self.holdout < 0:
            raise ConfigError("holdout", f"must be 0 or more tuples, got {self.holdout}")


@dataclass
class PosesConfig:
    """Refinement of the given poses against the images before depth (monoprior.io.pose_refine; the sfm extra)."""

    refine: Annotated[bool, arg(aliases=("--refine-poses",))] = False
    """bundle-adjust the given poses against SIFT tracks of the sequence's own frames, each pose held near its
    given value (OUT/pose_refine/): a tracker's per-frame rotation error misaligns the plane sweep's views
    (README "Pose refinement")"""
    auto: Annotated[bool, arg(aliases=("--refine-poses-auto",))] = True
    """with --smooth-poses auto (the default): refine as --refine-poses does where the given camera centres jitter
    by more than 2 mm per axis (its trigger, inspect's "pose jitter"; times the depth range's scale for a close-up:
    --scaled-jitter-trigger), then smooth what the refined poses
    still jitter; poses below it, --smooth-poses K or 0, --smooth-causal and --online are read without it
    (README "Pose refinement"; needs pycolmap, the sfm extra, else a warning and the poses as given);
    --refine-poses refines whatever the jitter"""
    scaled_trigger: Annotated[bool, arg(aliases=("--scaled-jitter-trigger",))] = True
    """measure the trigger of --refine-poses-auto and --smooth-poses auto as the adaptation's jitter gate measures
    the poses: the jitter times the run's depth-range scale where --depth-range scales a close-up up into the
    planes (a 20 cm scene: about 6), in metres as read elsewhere (README "Pose jitter", scripts/closeup_jitter_check.py);
    --no-scaled-jitter-trigger: in metres as read everywhere"""
    sigma_rot_deg: float = 0.5
    """how far each given rotation is taken to be off (degrees): the prior that holds it"""
    sigma_centre_m: float = 0.005
    """how far each given camera centre is taken to be off (metres, before any depth-range scaling)"""
    adjust_frames: int = 300
    """adjust at most this many frames (evenly spaced); the others get interpolated corrections"""
    refine_focal: Annotated[bool, arg(aliases=("--refine-focal",))] = False
    """with --refine-poses: also estimate the focal lengths in the same bundle adjustment, one factor on fx and fy
    per distinct camera (the principal point kept), for intrinsics that are nominal rather than calibrated
    (README "Focal length error"); the run then uses the refined intrinsics"""
    sigma_focal: float = 0.1
    """with --refine-focal: how far the given focal lengths are taken to be off (a fraction)"""

    def validate(self) -> None:
        _positive("sigma_rot_deg", self.sigma_rot_deg)
        _positive("sigma_centre_m", self.sigma_centre_m)
        _positive("sigma_focal", self.sigma_focal)
        if self.adjust_frames < 3:
            raise ConfigError("adjust_frames", f"must be 3 or more frames, got {self.adjust_frames}")
        if self.refine_focal and not self.refine:
            raise ConfigError("refine_focal", "needs --refine-poses: the focal lengths are estimated in the poses' bundle "
                              "adjustment")

    def options(self, threads: int | None = None):
        from monoprior.io.pose_refine import PoseRefineOptions

        return PoseRefineOptions(max_frames=int(self.adjust_frames), sigma_rot_deg=float(self.sigma_rot_deg),
                                 sigma_centre_m=float(self.sigma_centre_m), threads=int(threads or 1),
                                 refine_focal=bool(self.refine_focal), sigma_focal=float(self.sigma_focal))

    def unfingerprinted(self) -> tuple[str, ...]:
        """The fields no fingerprint holds: the trigger's (resolved by then: ``refine`` says what auto did), and
        the focal ones where not asked, so run folders and records made before they existed still match."""
        return ("auto", "scaled_trigger") + (() if self.refine_focal else ("refine_focal", "sigma_focal"))

    def fingerprint(self) -> dict:
        """The options that decide refined poses (the adaptation's record; the run's is its config tree)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in self.unfingerprinted()}


@dataclass
class RunConfig:
    """Everything ``monoprior run`` is told: one typed tree, read from a file (``--config``, e.g. a
    previous run's ``OUT/run.json``) and the command line (every field by its dotted name)."""

    sequence: conf.Positional[Annotated[str, arg(metavar="SEQUENCE")]]
    """sequence folder, manifest / transforms.json file, video or image folder"""
    out: Annotated[str, arg(metavar="DIR")]
    """output folder"""
    reader: conf.OmitArgPrefixes[ReaderConfig] = field(default_factory=ReaderConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    prior: PriorConfig = field(default_factory=PriorConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    fusion: conf.OmitArgPrefixes[FusionConfig] = field(default_factory=FusionConfig)
    evaluation: conf.OmitArgPrefixes[EvaluationConfig] = field(default_factory=EvaluationConfig)
    adapt: AdaptOptions = field(default_factory=AdaptOptions)
    views: ViewAverageConfig = field(default_factory=ViewAverageConfig)
    poses: PosesConfig = field(default_factory=PosesConfig)
    depth_range: tuple[str, ...] = ("auto",)
    """the depths the estimator's planes cover: auto (from the data; as trained, 25 cm to 5 m, for room-scale
    scenes), fixed (as trained), or MIN MAX in metres"""
    frames: Literal["keyframes", "all"] = "keyframes"
    """predict DVMVS keyframes (the test protocol) or every frame"""
    device: str = "auto"
    """auto, cpu or cuda[:N]"""
    threads: int | None = None
    """torch CPU threads"""
    resume: bool = False
    """skip frames whose outputs are already written"""
    progress: bool = True
    """show a progress bar"""
    serial: bool = False
    """read, and run writing, fusion and metrics, in the main thread around each frame (the reference path:
    the same files; by default reading runs ahead in a thread and the rest follows in another)"""
    seed: int = 0
    """the seed of an untrained network and of the frame sampling"""
    # the figures of the test-time adaptation that made the weights (run --adapt): recorded in run.json,
    # metrics.json and the report; not an option
    adaptation: conf.Suppress[dict | None] = None

    # -- derived -------------------------------------------------------------------------------

    @property
    def model(self) -> str:
        return self.estimator.model

    @property
    def mesh_from(self) -> str:
        """What the mesh fuses (``fusion.mesh_from``; by default the matches stream for the hybrid, else the
        estimator's depth)."""
        if self.fusion.mesh_from is not None:
            return self.fusion.mesh_from
        return "matches" if self.model == "hybrid" and self.fusion.fuse else "estimator"

    @property
    def fuse_geometric(self) -> bool:
        """Also run the plane sweep on each tuple (the hybrid: its own) and fuse a filtered stream of it
        (``depth_geometric/``: the sweep's depth, or with ``matches`` the hybrid's fill combination)."""
        return self.mesh_from in ("matches", "sweep", "both")

    @property
    def geometric_mesh_only(self) -> bool:
        """The mesh fuses the plane sweep's stream alone (``matches`` or ``sweep``), not the estimator's depth."""
        return self.mesh_from in ("matches", "sweep")

    @property
    def aux_output(self) -> str:
        """The hybrid's output that is the ``depth_geometric/`` stream."""
        return "fill_depth_s0_b1hw" if self.mesh_from == "matches" else "sweep_depth_s0_b1hw"

    @property
    def filtering(self) -> bool:
        """Whether depth_filtered/ is written (the filter asked for, a threshold given, or the sweep fused)."""
        return self.filter.enabled or bool(self.filter.overrides()) or self.fuse_geometric

    def validate(self) -> None:
        from .depth_range import parse_depth_range

        try:
            parse_depth_range(" ".join(self.depth_range))
        except ValueError as e:
            raise ConfigError("depth_range", str(e)) from None
        if self.fusion.mesh_from in ("sweep", "both") and self.model == "geometric":
            raise ConfigError("fusion.mesh_from", "sweep / both add the plane sweep beside the estimator; "
                              "--model geometric is the plane sweep: use --filter")
        if self.fusion.mesh_from == "matches" and self.model != "hybrid":
            raise ConfigError("fusion.mesh_from", f"matches is the hybrid's stream (its matches and its network's depth "
                              f"rescaled to them); --model {self.model} has none: use estimator, sweep or both")
        if self.model != "hybrid" and self.estimator.hybrid != HybridConfig():
            raise ConfigError("estimator.hybrid", f"settings of --model hybrid, but --model is {self.model}")
        if self.model == "mpf" and not self.fuse_geometric and self.estimator.geometric != GeometricConfig():
            raise ConfigError("estimator.geometric", "settings of the plane sweep (--model geometric, the hybrid's sweep, "
                              "--mesh-from sweep / both), but this run has none")
        if self.threads is not None and self.threads < 1:
            raise ConfigError("threads", f"must be at least 1, got {self.threads}")
        if self.filter.min_confidence is not None and self.view_average_config() is None:
            raise ConfigError("filter.min_confidence", "the view confidence comes from the view averaging, which this run "
                              "leaves out (--online or --view-window 0)")

    def check(self) -> None:
        """InputError naming the field for options that cannot work (before anything is read or written)."""
        try:
            validate_tree(self)
        except ConfigError as e:
            raise InputError(None, f"{option_flag(RunConfig, e.key)}: {e.problem}" if e.key else e.problem) from None
        if self.filtering:
            main, aux = self.filter_configs()
            streams = [("--filter", main)] + ([("--filter, for the plane sweep's depth", aux)] if self.fuse_geometric else [])
            for label, fc in streams:
                try:
                    fc.validate()
                except (ValueError, TypeError) as e:
                    raise InputError(None, f"{label}: {e}") from None

    def fusion_settings(self, scene_scale: float = 1.0) -> tuple[float, float]:
        """``(voxel size, fusion max depth)`` in metres: the given ones, else the defaults divided by
        the run's scene scale (a close-range capture scaled up by 6 fuses at 6x finer voxels)."""
        v = self.fusion.voxel_size if self.fusion.voxel_size is not None else VOXEL_M / scene_scale
        d = self.fusion.max_depth if self.fusion.max_depth is not None else FUSION_MAX_DEPTH_M / scene_scale
        return float(v), float(d)

    @property
    def fuse_single_view(self) -> bool:
        """Whether the filter and the mesh take each keyframe's own depth rather than its view average
        (the plane sweep: its errors are independent from view to view, which its filter relies on;
        averaged first, its ICL-NUIM kt2 val mesh F@5cm fell from 0.505 to 0.448, docs/filtering.md)."""
        return self.model == "geometric"

    @property
    def own_depth_dir(self) -> str:
        """Where each keyframe's own depth is written (the resume record): depth_single/ when the view
        averaging writes depth/, else depth/."""
        return "depth_single" if self.view_average_config() is not None else "depth"

    def view_average_config(self):
        """The multi-view averaging's :class:`~monoprior.fusion.consistency.ConsistencyConfig`, or None when off."""
        window = 8 if self.views.window is None else int(self.views.window)
        if window == 0:
            return None
        from monoprior.fusion.consistency import view_average_config

        return view_average_config(window, **({"rel_threshold": self.views.rel} if self.views.rel is not None else {}),
                                   **({"space": self.views.space} if self.views.space is not None else {}))

    def filter_configs(self) -> tuple:
        """``(the predicted depth's filter settings, those of the plane sweep beside it)``: each starts
        from its estimator's defaults, which the ``filter`` section's thresholds replace."""
        import dataclasses

        from monoprior.fusion.consistency import ConsistencyConfig, plane_sweep_filter_config

        given = self.filter.overrides()
        # the hybrid's depth: the plane sweep's looser filter (docs/filtering.md), as for its fill and blend modes, which
        # keep the sweep's matches (errors independent from view to view); the frame mode's depth is the network's
        main = plane_sweep_filter_config() if self.model in ("geometric", "hybrid") else ConsistencyConfig()
        return dataclasses.replace(main, **given), dataclasses.replace(plane_sweep_filter_config(), **given)

    @classmethod
    def from_options(cls, sequence: str, out: str, **options) -> "RunConfig":
        """A RunConfig from the command line's option names (``RunConfig.from_options(seq, out,
        weights=W, prior="learned", voxel_size=0.02, stride=2)``) or dotted fields (as a ``**{...}``
        mapping); values are checked as a config file's are. Programmatic runs, scripts and tests."""
        from monoprior.config import apply_overrides

        paths = option_paths(cls)
        pairs = []
        for key, value in options.items():
            path = key if "." in key else paths.get(key)
            if path is None:
                raise ConfigError(key, "not an option of monoprior run (see monoprior run --help)")
            pairs.append((path, value))
        return apply_overrides(cls(sequence=str(sequence), out=str(out)), pairs, parse=False)

    def network_config(self):
        """The architecture of an untrained network: ``estimator.network`` or the preset's."""
        from monoprior.model import get_config

        return self.estimator.network if self.estimator.network is not None else get_config(self.estimator.preset)


def option_paths(cls=None) -> dict[str, str]:
    """``{option name: dotted field}`` for every command-line name of the tree (``prior_weights`` ->
    ``prior.weights``, ``voxel_size`` -> ``fusion.voxel_size``, ``stride`` -> ``reader.stride``): each
    field's aliases and, where unambiguous, its own name (read from the annotations, so the command line
    and :meth:`RunConfig.from_options` cannot drift apart)."""
    import dataclasses
    import typing

    cls = cls or RunConfig
    given: dict[str, list[str]] = {}  # the command line's names (aliases, renames): these win
    names: dict[str, list[str]] = {}  # the fields' own names, where unambiguous

    def walk(c, prefix):
        for f in dataclasses.fields(c):
            tp = typing.get_type_hints(c, include_extras=True)[f.name]
            meta = getattr(tp, "__metadata__", ())
            base = typing.get_args(tp)[0] if meta else tp
            path = f"{prefix}{f.name}"
            if dataclasses.is_dataclass(base):  # a section: its name sets it whole
                names.setdefault(f.name, []).append(path)
                walk(base, path + ".")
                continue
            for m in meta:
                for a in getattr(m, "aliases", None) or ():
                    given.setdefault(a.lstrip("-").replace("-", "_"), []).append(path)
                if getattr(m, "name", None):
                    given.setdefault(m.name.replace("-", "_"), []).append(path)
            names.setdefault(f.name, []).append(path)

    walk(cls, "")
    unique = {k: v[0] for k, v in names.items() if len(set(v)) == 1}
    return {**unique, **{k: v[0] for k, v in given.items() if len(set(v)) == 1}}


# fields of the tree that change how a run goes, not its outputs' bytes (left out of the resume fingerprint)
RUNTIME_FIELDS = ("out", "resume", "progress", "serial", "threads", "device", "prior.cache", "adapt", "adaptation",
                  "evaluation.report_frames")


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


def build_aux_model(mcfg, geometric: GeometricConfig | None = None):
    """The plane sweep of ``--fuse-geometric``: ``geometric`` (the run's ``--estimator.geometric.*``) at the
    network's input size and number of sources."""
    from monoprior.model.geometric import GeometricDepthModel
    from monoprior.model.hybrid import hybrid_geometric_config

    return GeometricDepthModel(hybrid_geometric_config(mcfg, geometric))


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


def build_model(weights: str | None, network=None, device="cpu", seed: int = 0, kind: str = "mpf",
                hybrid: HybridConfig | None = None, geometric: GeometricConfig | None = None, size=None,
                flip: bool = False, prior: str | None = None):
    """``(model, weights_path or None)``. No weights: a seeded random init of ``network`` (a ModelConfig,
    default the lite preset; warned). ``kind="geometric"``: the training-free estimator with ``geometric``'s
    settings; ``kind="hybrid"``: the plane sweep with the network's depth in its holes, combined as
    ``hybrid`` says (:mod:`monoprior.model.hybrid`). ``size``: ``(trained (W, H), multiple) -> (W, H)``,
    the input size to run at (:meth:`EstimatorConfig.chosen_size`); None: the trained size. ``flip``: the
    network's test-time flip average (``MPFModel.flip_average``; the plane sweep has none). ``prior``: the
    run's prior, which ``hybrid.far_weights`` "auto" picks the registered far-range network for."""
    import dataclasses

    from monoprior.evaluation.weights_registry import FAR_AUTO, far_weights_for, resolve_weights
    from monoprior.model import MPFModel, get_config, load_weights

    def sized(trained_wh, multiple):
        return tuple(trained_wh) if size is None else tuple(size(tuple(trained_wh), multiple))

    if kind == "geometric":
        from monoprior.model.geometric import GeometricDepthModel

        if weights is not None:
            raise InputError(None, "--model geometric is training-free: it takes no --weights")
        if flip:
            raise InputError(None, "--flip averages the network's prediction with its mirror image's: --model geometric has no network")
        g = geometric or GeometricConfig()
        w, h = sized((g.image_width, g.image_height), 16)
        return GeometricDepthModel(dataclasses.replace(g, image_width=w, image_height=h)).to(device).eval(), None
    if kind not in ESTIMATORS:
        raise InputError(None, f"--model must be one of {', '.join(ESTIMATORS)}, got {kind!r}")

    def wrap(net):  # at the chosen input size first: the hybrid's plane sweep takes the network's
        net.set_input_size(*sized((net.cfg.image_width, net.cfg.image_height), 32))
        net.flip_average = bool(flip)
        if kind != "hybrid":
            return net
        from monoprior.model.geometric import GeometricDepthModel
        from monoprior.model.hybrid import HybridDepthModel, hybrid_geometric_config

        # the run's --estimator.geometric.* options, at the network's (chosen) size and sources
        far = far_path = None
        auto = hybrid is not None and hybrid.far_weights == FAR_AUTO
        far_spec = None if hybrid is None else far_weights_for(prior) if auto else hybrid.far_weights
        if far_spec is not None:  # the network that extends the output beyond its planes
            far_path = resolve_weights(far_spec)
            far = load_weights(far_path, device=device).eval()
            far.set_input_size(net.cfg.image_width, net.cfg.image_height)
            far.flip_average = bool(flip)
        sweep = GeometricDepthModel(hybrid_geometric_config(net.cfg, geometric))
        try:
            return HybridDepthModel(net, sweep=sweep, config=hybrid, far_network=far, far_weights_path=far_path)
        except ValueError as e:  # a far network that does not fit the network (HybridDepthModel's check)
            if far is None:
                raise
            if not auto:
                raise InputError(far_path, f"--estimator.hybrid.far-weights: {e}") from None
        # auto: the registered far network fits no network of other sources or planes as far
        return HybridDepthModel(net, sweep=sweep, config=hybrid)

    path = resolve_weights(weights)
    if path is not None:
        return wrap(load_weights(path, device=device).eval()).to(device).eval(), path
    cfg = network if network is not None else get_config("lite")
    warnings.warn("no trained MPF weights given (--weights): using a randomly initialised "
                  f"'{cfg.name}' model, so the predicted depth is UNTRAINED and meaningless", UntrainedWarning, stacklevel=2)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = MPFModel(cfg)
    return wrap(model).to(device).eval(), None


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


__all__ = ["ESTIMATORS", "FUSION_MAX_DEPTH_M", "REPORT_FRAMES", "RUNTIME_FIELDS", "VOXEL_M", "AdaptOptions", "PosesConfig",
           "EstimatorConfig", "EvaluationConfig", "FilterConfig", "FusionConfig", "PriorConfig", "ReaderConfig", "RunConfig",
           "RunSummary", "UntrainedWarning", "build_aux_model", "build_model", "build_prior", "check_disk_space", "resolve_device",
           "option_paths"]
