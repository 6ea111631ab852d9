"""Typed training configuration (:class:`TrainConfig`) and a small dataclass-driven config system.

* Files: JSON or YAML (``yaml.safe_load`` only). Unknown keys are errors naming the key path.
* Command-line overrides: every field is reachable by its dotted path, ``--model.num_depth_planes 32
  --optim.lr 2e-4 --data.sequences '[a, b]'``; the value is parsed for the field's declared type.
* The ``model`` section starts from a named preset (``model.preset``, default ``lite``) and a Table 6
  row (``model.ablation``, default ``FMV``); every other ``model.*`` key then overrides a field of
  :class:`monoprior.model.config.ModelConfig`. Saved configs hold the fully resolved model section.
* :func:`config_differences` lists the fields in which two configs differ (used on ``--resume``).
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from monoprior import config as tree
from monoprior.config import ConfigError, flatten, to_dict
from monoprior.io.errors import InputError

from .augment import AmbiguousTupleConfig, CameraRealismConfig, HintFailureConfig, PriorFailureConfig, SceneScaleConfig

# ---------------------------------------------------------------------------------------------
# Sections owned by training
# ---------------------------------------------------------------------------------------------


@dataclass
class DataConfig:
    """Where the training tuples come from and how they are loaded and augmented."""

    # posed sequences in any layout read_sequence auto-detects (folders), used for training
    sequences: list[str] = field(default_factory=list)
    # sequences used only for validation (when empty, ``val_fraction`` of the training tuples is held out)
    val_sequences: list[str] = field(default_factory=list)
    val_fraction: float = 0.1
    # reader format forced for every sequence (None = auto-detect)
    format: str | None = None
    # tuple files in SimpleRecon's format (<scan> <kf> <src>...) to use instead of crawling;
    # <scan> is matched against the sequence names
    train_tuples_file: str | None = None
    val_tuples_file: str | None = None
    # synthetic sequences generated with monoprior.synthetic into ``synthetic_dir`` (0 = none)
    synthetic_scenes: int = 0
    synthetic_frames: int = 120
    synthetic_seed: int = 0
    synthetic_size: tuple[int, int] = (256, 192)
    synthetic_dir: str = "data/synthetic_train"
    # the DeepVideoMVS training-tuple crawler (docs/method.md §5.4); num_sources comes from the model
    crawl_step: int = 3
    max_node_uses: int = 2
    # GT validity (SimpleRecon: 1e-3 < d < 10 m); invalid becomes NaN
    gt_min_depth: float = 1e-3
    gt_max_depth: float = 10.0
    # loading
    batch_size: int = 2
    val_batch_size: int = 2
    num_workers: int = 0
    # augmentation (training only): SimpleRecon ColorJitter(0.2, 0.2, 0.2, 0.2) per frame, flip p=0.5
    augment: bool = True
    flip_prob: float = 0.5
    jitter_brightness: float = 0.2
    jitter_contrast: float = 0.2
    jitter_saturation: float = 0.2
    jitter_hue: float = 0.2
    # camera realism per frame (exposure, white balance, motion blur, vignetting, noise, JPEG) and
    # prior failures on a share of the tuples (training/augment.py); probabilities 0 turn them off
    camera_realism: CameraRealismConfig = field(default_factory=CameraRealismConfig)
    prior_failures: PriorFailureConfig = field(default_factory=PriorFailureConfig)
    # tuples whose views cannot decide depth (sources = the keyframe, scene scaled with the prior)
    ambiguous_tuples: AmbiguousTupleConfig = field(default_factory=AmbiguousTupleConfig)
    # tuples whose whole scene is scaled (poses, GT and prior together): metric scale not from appearance
    scene_scale: SceneScaleConfig = field(default_factory=SceneScaleConfig)
    # a model with sweep hints (model.sweep_hints): the plane sweep runs on every training and
    # validation tuple, and in training its hints fail as this says
    hint_failures: HintFailureConfig = field(default_factory=HintFailureConfig)
    # frozen monocular prior (monoprior.priors.get_prior name); "none" for no prior maps
    prior: str = "none"
    prior_weights: str | None = None
    prior_device: str = "cpu"
    # extra keyword options of monoprior.priors.get_prior (e.g. {repo: /path/to/Metric3D} for metric3d)
    prior_options: dict = field(default_factory=dict)
    # disk cache of prior outputs (None = <out_dir>/prior_cache)
    prior_cache: str | None = None


@dataclass
class OptimConfig:
    """AdamW with SimpleRecon's step schedule (x0.1 at 70k, x0.01 at 80k of 110k steps)."""

    lr: float = 1e-4
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    # total optimiser steps; the decay milestones scale with it
    max_steps: int = 110_000
    # milestones as fractions of max_steps (SimpleRecon: 70k/110k and 80k/110k)
    milestones: tuple[float, ...] = (70 / 110, 80 / 110)
    gamma: float = 0.1
    # gradient clipping by global norm (0 = off)
    grad_clip_norm: float = 1.0
    # learning-rate factor of the prior-fusion modules (Fusion MLP, Confidencer, fusion volumes), which
    # start as the identity and barely leave it at the backbone's rate
    fusion_lr_mult: float = 1.0
    # learning-rate factor of the hint encoder (model.sweep_hints), new tensors in a trained model
    hint_lr_mult: float = 1.0
    # train only the parameters whose names start with one of these prefixes (e.g. "prior_anchor."),
    # the rest of the network frozen (no gradients, its normalisation layers in eval mode); empty: all
    train_only: tuple[str, ...] = ()


@dataclass
class TrainerConfig:
    """How the run is executed (Lightning Trainer options and run bookkeeping)."""

    out_dir: str = "runs/train"
    seed: int = 0
    accelerator: str = "auto"  # "cpu", "gpu", "auto"
    devices: int | str = 1  # int, or "auto"
    num_nodes: int = 1
    strategy: str = "auto"  # "auto", "ddp", "ddp_find_unused_parameters_true", ...
    # "auto": 16-bit mixed on a GPU, 32 on the CPU; or any Lightning precision string
    precision: str = "auto"
    threads: int = 1  # torch CPU threads of the main process (workers always use 1)
    val_every_steps: int = 1000
    val_batches: int = 100
    checkpoint_every_steps: int = 1000
    log_every_steps: int = 50
    tensorboard: bool = False
    progress_bar: bool = True
    # wall-clock budget in seconds (0 = none); the run checkpoints and stops cleanly when it is spent
    max_time_s: float = 0.0
    # stop cleanly (checkpoint) once this many steps are done in total (0 = run to optim.max_steps);
    # for staged runs: the schedule still follows optim.max_steps
    stop_at_step: int = 0
    deterministic: bool = False  # torch.use_deterministic_algorithms (slower on GPU)
    # MPF weights (safetensors) to start a new run from: tensors whose name and shape match are
    # loaded, the others keep their seeded initialisation (e.g. base weights into a +F model, whose
    # zero-initialised Fusion MLP then starts as the base model). Ignored on --resume (the
    # checkpoint holds the weights). "" = train from the seeded initialisation.
    init_weights: str = ""
    # ImageNet weights of the encoders for a run from the seeded initialisation (ignored with
    # init_weights or on --resume, whose weights already hold them): the image encoder's file (the
    # MobileNetV2 .tflite for the lite preset, a torchvision-format state dict otherwise; the
    # MobileNetV2 matching trunk starts from the same .tflite) and, for the ResNet-18 matching trunk
    # (paper preset), a torchvision resnet18 state dict. "" = from scratch.
    encoder_weights: str = ""
    matching_encoder_weights: str = ""


@dataclass
class TrainConfig:
    """Everything a training run depends on. Saved in every checkpoint and beside it."""

    model: Any = None  # monoprior.model.config.ModelConfig (resolved from preset + ablation + fields)
    loss: Any = None  # monoprior.losses.LossConfig
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)

    def __post_init__(self):
        if self.model is None:
            self.model = default_model_config()
        if self.loss is None:
            self.loss = default_loss_config()


# Fields that may differ between a checkpoint and the resumed run without changing the maths of
# the run: they are applied with a printed note. Everything else is an error on --resume unless the
# user asks for the override explicitly (and it is then printed too).
RESUME_SAFE_FIELDS = {
    "trainer.out_dir",
    "trainer.max_time_s",
    "trainer.stop_at_step",
    "trainer.threads",
    "trainer.progress_bar",
    "trainer.tensorboard",
    "trainer.log_every_steps",
    "trainer.accelerator",
    "trainer.deterministic",
    "trainer.init_weights",  # only read when a run starts; a resumed run takes its weights from the checkpoint
    "trainer.encoder_weights",
    "trainer.matching_encoder_weights",
    "data.num_workers",
    "data.prior_cache",
    "data.prior_device",
    "data.synthetic_dir",
    "model.cost_volume_path",
    "model.cost_volume_memory_mb",
}


# ---------------------------------------------------------------------------------------------
# Model and loss sections (other packages' dataclasses)
# ---------------------------------------------------------------------------------------------

MODEL_PSEUDO_KEYS = ("preset", "ablation")


def _model_module():
    from monoprior.model import config as mc

    return mc


def default_model_config(preset: str = "lite", ablation: str = "FMV"):
    mc = _model_module()
    return mc.with_ablation(mc.get_config(preset), ablation)


def _loss_config_cls():
    from monoprior.losses import LossConfig

    return LossConfig


def default_loss_config():
    return _loss_config_cls()()


def model_from_dict(d: dict | None, base=None, where: str = "model"):
    """ModelConfig from a mapping that may contain ``preset`` and ``ablation`` pseudo-keys."""
    mc = _model_module()
    d = dict(d or {})
    preset = d.pop("preset", None)
    ablation = d.pop("ablation", None)
    if preset is not None:
        try:
            cfg = mc.get_config(str(preset))
        except ValueError as e:
            raise InputError(None, f"{where}.preset: {e}") from None
    else:
        cfg = base if base is not None else default_model_config()
    if d:
        merged = mc.config_to_dict(cfg)
        merged.update(d)
        try:
            cfg = mc.config_from_dict(merged)
        except (ValueError, TypeError) as e:
            raise InputError(None, f"{where}: {e}") from None
    if ablation is not None:
        try:
            cfg = mc.with_ablation(cfg, str(ablation))
        except ValueError as e:
            raise InputError(None, f"{where}.ablation: {e}") from None
    return cfg


# ---------------------------------------------------------------------------------------------
# The generic tree mechanics (monoprior.config), with their errors as the CLI's InputError
# ---------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _input_errors():
    """ConfigError (a field's name and problem) -> InputError, which the CLI prints as one line."""
    try:
        yield
    except ConfigError as e:
        raise InputError(None, str(e)) from None


def from_dict(cls, d: dict, where: str = ""):
    """Dataclass ``cls`` from a mapping (:func:`monoprior.config.from_dict`), InputError on a bad key or value."""
    with _input_errors():
        return tree.from_dict(cls, d, where)


def train_config_from_dict(d: dict | None) -> TrainConfig:
    """TrainConfig from a (partial) mapping, e.g. a config file's contents."""
    d = dict(d or {})
    unknown = sorted(set(d) - {f.name for f in fields(TrainConfig)})
    if unknown:
        raise InputError(None, f"unknown config section(s) {', '.join(unknown)}; known: model, loss, data, optim, trainer")
    model = model_from_dict(d.pop("model", None))
    loss_d = d.pop("loss", None)
    loss = from_dict(_loss_config_cls(), loss_d or {}, "loss")
    rest = {k: from_dict(tree.hints(TrainConfig)[k], v or {}, k) for k, v in d.items()}
    return TrainConfig(model=model, loss=_sync_loss(loss, model, loss_d), **rest)


def _sync_loss(loss, model, given: dict | None):
    """The virtual-plane term is the model config's ablation switch V: the loss follows it."""
    if hasattr(loss, "virtual_plane") and hasattr(model, "virtual_plane_loss"):
        if given and "virtual_plane" in given and bool(given["virtual_plane"]) != bool(model.virtual_plane_loss):
            raise InputError(None, f"loss.virtual_plane={given['virtual_plane']} contradicts the model's ablation "
                             f"{model.ablation!r} (virtual_plane_loss={model.virtual_plane_loss}); set it with model.ablation")
        if loss.virtual_plane != model.virtual_plane_loss:
            loss = dataclasses.replace(loss, virtual_plane=bool(model.virtual_plane_loss))
    return loss


def train_config_to_dict(cfg: TrainConfig) -> dict:
    return to_dict(cfg)


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------


def load_config_file(path: str | Path) -> dict:
    """Read a JSON or YAML config (YAML with ``safe_load`` only) into a mapping."""
    try:
        return tree.load_file(path)
    except ConfigError as e:
        raise InputError(path, e.problem) from None


def save_config(cfg: TrainConfig, path: str | Path) -> None:
    """Write the resolved config (JSON if the name ends .json, else YAML), atomically."""
    from monoprior.io.atomic import write_text_atomic

    path = Path(path)
    write_text_atomic(path, tree.dumps(cfg, "json" if path.suffix.lower() == ".json" else "yaml"))


# ---------------------------------------------------------------------------------------------
# Dotted-path overrides
# ---------------------------------------------------------------------------------------------


def field_type(cfg: TrainConfig, dotted: str):
    """Declared type of a dotted key (``optim.lr``), or raise InputError for unknown keys."""
    parts = dotted.split(".")
    if len(parts) == 2 and parts[0] == "model" and parts[1] in MODEL_PSEUDO_KEYS:
        return str
    with _input_errors():
        return tree.field_type(cfg, dotted)


def apply_overrides(cfg: TrainConfig, overrides: list[tuple[str, Any]], parse: bool = True) -> TrainConfig:
    """A new config with ``(dotted_key, value)`` pairs applied in order (values parsed from strings
    when ``parse``). ``model.preset`` and ``model.ablation`` are applied before other model keys (the
    model section is a preset plus a Table 6 row plus fields); the rest through
    :func:`monoprior.config.apply_overrides`."""
    model_updates: dict = {}
    rest: list[tuple[str, Any]] = []
    order = sorted(overrides, key=lambda kv: 0 if kv[0] == "model.preset" else (1 if kv[0] == "model.ablation" else 2))
    for key, value in order:
        tp = field_type(cfg, key)
        if parse and isinstance(value, str):
            value = tree.parse_value(value, tp)
        parts = key.split(".")
        if parts[0] == "model":
            if len(parts) != 2:
                raise InputError(None, f"unknown config key {key!r}")
            model_updates[parts[1]] = value
        else:
            rest.append((key, value))
    model = cfg.model
    if model_updates:
        preset = model_updates.pop("preset", None)
        ablation = model_updates.pop("ablation", None)
        if preset is not None:
            # a new preset replaces the whole model section (then the other model keys apply)
            model = model_from_dict({"preset": preset})
        if model_updates:
            model = model_from_dict(model_updates, base=model)
        if ablation is not None:
            model = model_from_dict({"ablation": ablation}, base=model)
    with _input_errors():
        out = tree.apply_overrides(dataclasses.replace(cfg, model=model), rest, parse=False)
    loss_given = {k.split(".", 1)[1]: v for k, v in rest if k.startswith("loss.")}
    return dataclasses.replace(out, loss=_sync_loss(out.loss, model, loss_given))


def config_differences(a: TrainConfig, b: TrainConfig) -> dict[str, tuple[Any, Any]]:
    """``{dotted_key: (a_value, b_value)}`` for every leaf that differs (model name ignored)."""
    return tree.differences(a, b, ignore=("model.name",))


def all_keys(cfg: TrainConfig) -> list[str]:
    """Every overridable dotted key (for ``--help``)."""
    return sorted(flatten(train_config_to_dict(cfg))) + [f"model.{k}" for k in MODEL_PSEUDO_KEYS]
