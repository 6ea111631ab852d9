"""Typed model configuration, named presets and the Table 6 ablation switches.

``ModelConfig`` holds every architectural choice (what the weights depend on) and a few runtime
options (how the cost volume is computed; they change speed and memory, never the numbers beyond
float rounding). :func:`config_to_dict` / :func:`config_from_dict` serialise it for checkpoints and
result files; unknown keys are rejected with a message naming them.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

# Options that do not change the weights or the maths (only speed / memory). A checkpoint may be
# loaded with different values of these; every other field must match.
RUNTIME_FIELDS = ("cost_volume_path", "cost_volume_memory_mb")

ABLATIONS = {
    # name: (prior_fusion, multiscale_fusion, virtual_plane_loss)  -- the rows of the paper's Table 6
    "base": (False, False, False),
    "F": (True, False, False),
    "FM": (True, True, False),
    "FMV": (True, True, True),
}


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of the MPF network (SimpleRecon backbone + prior fusion + multi-scale fusion)."""

    name: str = "custom"
    # input size (width x height); both must be multiples of 32 (stride-32 encoder features)
    image_width: int = 512
    image_height: int = 384
    num_sources: int = 7
    # depth hypotheses: log-spaced fronto-parallel planes, SimpleRecon's 0.25-5 m by default
    num_depth_planes: int = 64
    min_depth: float = 0.25
    max_depth: float = 5.0
    # encoders
    image_encoder: str = "efficientnet_v2_s"  # resnet18 | mobilenet_v2 | efficientnet_v2_s (model/encoders.py)
    # MobileNetV2 built to take the dequantised TFLite ImageNet weights (BN folded, TF "SAME" padding)
    image_encoder_fold_bn: bool = False
    image_encoder_tf_padding: bool = False
    matching_feat_dim: int = 16
    matching_stem_channels: int = 64
    # matching-encoder trunk: "resnet18" = SimpleRecon's anti-aliased ResNet-18 stem + layer1 (ImageNet
    # weights from a torchvision checkpoint, as SimpleRecon); "mobilenet_v2" = MobileNetV2 blocks up to
    # stride 4 (features.0-3, 24 channels; ImageNet weights from the TFLite file like the image encoder)
    matching_encoder: str = "resnet18"
    # per-pixel matching MLP: input width is derived (26 S + 20, i.e. 202 for 7 sources)
    matching_mlp_hidden: tuple[int, ...] = (128, 128)
    # SimpleRecon CV encoder and U-Net++ decoder widths
    cv_encoder_channels: tuple[int, int, int, int] = (64, 128, 256, 384)
    decoder_channels: tuple[int, int, int, int] = (64, 64, 128, 256)
    # output: "none" = exp of an unbounded log depth (SimpleRecon); "sigmoid" = bounded to the plane range
    depth_output: str = "none"
    # --- ablation switches (paper Table 6) ---
    prior_fusion: bool = True  # F
    multiscale_fusion: bool = True  # M
    virtual_plane_loss: bool = True  # V (used by the loss, recorded here)
    # --- prior fusion details (docs/method.md §2) ---
    fusion_mlp_hidden: tuple[int, ...] = (16, 16, 16)
    confidencer_channels: int = 32
    # the Confidencer also sees a prior-validity channel (1 = the prior has a depth there); without it a
    # missing prior (log-depth 0) looks exactly like a valid 1 m one
    confidencer_validity: bool = True
    # multi-scale fusion volumes as a residual on the fused score volume, F1' = S' + P(refined) with
    # the 1x1 projection P zero-initialised: a +F,M model starts as the +F model it extends (a choice,
    # docs/method.md §3); False = the paper's literal F1' (replaces S' at the CV encoder)
    multiscale_residual: bool = True
    fusion_residual: str = "add"  # "add": s' = s + r ; "confidence": s' = s + c r
    prior_discrepancy: str = "abs"  # "abs": |D - d_k| metres ; "log": |log D - log d_k|
    # a fifth Fusion MLP cue beyond the paper's four: the per-pixel spread (std over the planes) of the
    # matching scores, how decisive the views are there (a flat volume: 0), through a zero-initialised
    # weight, so that weights without it load and predict unchanged (docs/geometric.md, hint run 4)
    fusion_decisiveness: bool = False
    # --- plane-sweep hints (model/hints.py): the training-free sweep's kept matches as a residual cue
    # on the score volume (DoubleTake-style); the batch may omit them ("no hint") ---
    sweep_hints: bool = False
    hint_channels: int = 16
    # --- the prior anchor (model/anchor.py): a frame whose raw matching scores hardly vary over the planes
    # (the views cannot decide) takes the prior's scale (its log offset to the output); needs prior_fusion ---
    prior_anchor: bool = False
    prior_anchor_spread: float = 0.16  # the initial threshold on the scores' spread (views decide above it)
    prior_anchor_sharpness: float = 10.0  # the initial gate slope per unit of log spread
    # --- runtime only ---
    cost_volume_path: str = "auto"  # "lean" (plane by plane), "fast" (all planes at once), "auto"
    cost_volume_memory_mb: float = 768.0  # budget used by "auto" to choose the chunk size

    def __post_init__(self):
        problems = []
        if self.image_width % 32 or self.image_height % 32 or self.image_width <= 0 or self.image_height <= 0:
            problems.append(f"image size {self.image_width}x{self.image_height} must be positive multiples of 32")
        if self.num_sources < 1:
            problems.append("num_sources must be >= 1")
        if self.num_depth_planes < 2:
            problems.append("num_depth_planes must be >= 2")
        if not (0 < self.min_depth < self.max_depth):
            problems.append(f"depth range must satisfy 0 < min_depth < max_depth, got {self.min_depth}, {self.max_depth}")
        if self.depth_output not in ("none", "sigmoid"):
            problems.append(f"depth_output must be 'none' or 'sigmoid', got {self.depth_output!r}")
        if self.fusion_residual not in ("add", "confidence"):
            problems.append(f"fusion_residual must be 'add' or 'confidence', got {self.fusion_residual!r}")
        if self.prior_discrepancy not in ("abs", "log"):
            problems.append(f"prior_discrepancy must be 'abs' or 'log', got {self.prior_discrepancy!r}")
        if self.matching_encoder not in ("resnet18", "mobilenet_v2"):
            problems.append(f"matching_encoder must be 'resnet18' or 'mobilenet_v2', got {self.matching_encoder!r}")
        if self.cost_volume_path not in ("lean", "fast", "auto"):
            problems.append(f"cost_volume_path must be 'lean', 'fast' or 'auto', got {self.cost_volume_path!r}")
        if self.prior_anchor and not self.prior_fusion:
            problems.append("prior_anchor needs prior_fusion (the prior and its Confidencer)")
        if self.prior_anchor_spread <= 0 or self.prior_anchor_sharpness <= 0:
            problems.append("prior_anchor_spread and prior_anchor_sharpness must be > 0")
        if self.hint_channels < 1:
            problems.append(f"hint_channels must be >= 1, got {self.hint_channels}")
        if len(self.cv_encoder_channels) != 4 or len(self.decoder_channels) != 4:
            problems.append("cv_encoder_channels and decoder_channels need 4 entries each")
        if problems:
            raise ValueError("invalid ModelConfig: " + "; ".join(problems))

    @property
    def matching_mlp_in(self) -> int:
        """Width of the per-(pixel, plane) metadata vector: 16(S+1) visual + 10 S + 4 (202 for S = 7, C = 16)."""
        s, c = self.num_sources, self.matching_feat_dim
        # visual c(S+1); mask S; src depths S; plane 1; dot S; ray angle S; rays 3(S+1); pose 3S
        return c * (s + 1) + s + s + 1 + s + s + 3 * (s + 1) + 3 * s

    @property
    def matching_mlp_channels(self) -> tuple[int, ...]:
        return (self.matching_mlp_in, *self.matching_mlp_hidden, 1)

    @property
    def fusion_mlp_channels(self) -> tuple[int, ...]:
        return (4, *self.fusion_mlp_hidden, 1)

    @property
    def ablation(self) -> str:
        """The Table 6 row this config is, or "custom"."""
        key = (self.prior_fusion, self.multiscale_fusion, self.virtual_plane_loss)
        for name, flags in ABLATIONS.items():
            if flags == key:
                return name
        return "custom"


PRESETS: dict[str, ModelConfig] = {
    # The paper / SimpleRecon hero configuration.
    "paper": ModelConfig(name="paper"),
    # Sized for a 2-core CPU (see docs/method.md §10.3 and benchmarks/bench_model.py for the measurements).
    "lite": ModelConfig(
        name="lite",
        image_width=256,
        image_height=192,
        num_depth_planes=32,
        image_encoder="mobilenet_v2",
        # laid out for the ImageNet weights in tf2_mobilenet_v2_1.0_224_ptq.tflite (BN folded, TF padding)
        image_encoder_fold_bn=True,
        image_encoder_tf_padding=True,
        matching_encoder="mobilenet_v2",  # ImageNet blocks up to stride 4 (same TFLite file as the image encoder)
        matching_mlp_hidden=(64, 64),
        cv_encoder_channels=(32, 64, 96, 128),
        decoder_channels=(16, 32, 48, 64),
        confidencer_channels=16,
        cost_volume_path="fast",
    ),
}


def get_config(name: str) -> ModelConfig:
    """A named preset (``paper``, ``lite``)."""
    if name not in PRESETS:
        raise ValueError(f"unknown model config {name!r}; presets: {', '.join(sorted(PRESETS))}")
    return PRESETS[name]


def with_ablation(cfg: ModelConfig, ablation: str) -> ModelConfig:
    """The same config as a Table 6 row: ``base`` (SimpleRecon), ``F``, ``FM`` or ``FMV``.

    Also accepts the paper's spellings ``+F``, ``+F,M``, ``+F,M,V``.
    """
    key = ablation.replace("+", "").replace(",", "").strip().upper()
    key = "base" if key in ("BASE", "") else key
    if key not in ABLATIONS:
        raise ValueError(f"unknown ablation {ablation!r}; choose from {', '.join(ABLATIONS)}")
    f, m, v = ABLATIONS[key]
    return replace(cfg, prior_fusion=f, multiscale_fusion=m, virtual_plane_loss=v)


def config_to_dict(cfg: ModelConfig) -> dict:
    """Plain JSON-able dict (tuples become lists)."""
    out = {}
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else v
    return out


# Values that fields added after the first shipped weights had before they existed: a stored config
# without the key gets this value (so older weights keep loading as the architecture they were trained
# with), not the new default.
LEGACY_DEFAULTS = {
    "matching_encoder": "resnet18",
    "confidencer_validity": False,
    "multiscale_residual": False,
}


def config_from_dict(d: dict, stored: bool = False) -> ModelConfig:
    """Inverse of :func:`config_to_dict` (through :func:`monoprior.config.from_dict`: unknown keys and
    values of the wrong type raise a ConfigError, a ValueError naming the field). Missing keys take
    the dataclass defaults, or with ``stored=True`` (a config a weights file recorded) the
    :data:`LEGACY_DEFAULTS` for fields newer than the file; lists become tuples."""
    from monoprior.config import from_dict

    if not isinstance(d, dict):
        raise ValueError(f"model config must be a mapping, got {type(d).__name__}")
    legacy = {k: v for k, v in LEGACY_DEFAULTS.items() if k not in d} if stored else {}
    return from_dict(ModelConfig, {**legacy, **d}, "model")


def config_differences(a: ModelConfig, b: ModelConfig, ignore=RUNTIME_FIELDS + ("name",)) -> dict:
    """``{field: (a_value, b_value)}`` for fields that differ (runtime-only fields and name ignored)."""
    out = {}
    for f in fields(ModelConfig):
        if f.name in ignore:
            continue
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if va != vb:
            out[f.name] = (va, vb)
    return out


__all__ = [
    "ABLATIONS",
    "LEGACY_DEFAULTS",
    "PRESETS",
    "RUNTIME_FIELDS",
    "ModelConfig",
    "config_differences",
    "config_from_dict",
    "config_to_dict",
    "get_config",
    "with_ablation",
]
