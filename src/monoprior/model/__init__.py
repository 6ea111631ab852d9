"""monoprior.model: the MPF network (SimpleRecon backbone + prior fusion + multi-scale fusion volumes).

``MPFModel(cfg)``, ``ModelConfig`` with presets (``get_config("paper" | "lite")``), the Table 6
switches (``with_ablation(cfg, "base" | "F" | "FM" | "FMV")``), and safetensors weights with the
config in metadata (``save_weights`` / ``load_weights``). Image encoders: :mod:`.encoders`.
"""

from .config import (
    ABLATIONS,
    PRESETS,
    ModelConfig,
    config_differences,
    config_from_dict,
    config_to_dict,
    get_config,
    with_ablation,
)
from .mpf import MPFModel
from .weights import load_state_into, load_weights, read_config, save_weights

__all__ = [
    "ABLATIONS",
    "PRESETS",
    "MPFModel",
    "ModelConfig",
    "config_differences",
    "config_from_dict",
    "config_to_dict",
    "get_config",
    "load_state_into",
    "load_weights",
    "read_config",
    "save_weights",
    "with_ablation",
]
