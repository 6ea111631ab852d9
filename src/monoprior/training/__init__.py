"""monoprior.training: data pipeline and training of the MPF network (``monoprior train``).

* :mod:`.config`: typed :class:`TrainConfig` (model, loss, data, optim, trainer sections), JSON/YAML
  files (safe loaders), dotted command-line overrides, resume checks.
* :mod:`.data`: DeepVideoMVS training tuples from any mix of readers and synthetic sequences, the
  :class:`TupleDataset` producing the batch dict of docs/interfaces.md, the prior cache, the
  resumable :class:`StepBatchSampler`.
* :mod:`.augment`: SimpleRecon's augmentation (per-frame colour jitter, mirror flip of the tuple).
* :mod:`.module` (imports Lightning): the LightningModule (AdamW + step schedule, NaN guards,
  gradient clipping, validation metrics, exact-resume state).
* :mod:`.run` (imports Lightning lazily): :func:`fit`, the back end of ``monoprior train``.

Lightning costs seconds to import, so this package imports neither it nor the model at import time.
"""

from .augment import AugmentConfig, augment_sample, color_jitter, flip_sample
from .config import (
    DataConfig,
    OptimConfig,
    TrainConfig,
    TrainerConfig,
    apply_overrides,
    config_differences,
    load_config_file,
    save_config,
    train_config_from_dict,
    train_config_to_dict,
)
from .data import PriorStore, StepBatchSampler, TrainTuple, TupleDataset, build_tuples, split_tuples


def fit(*args, **kwargs):
    """:func:`monoprior.training.run.fit` (imported on first use: it loads Lightning)."""
    from .run import fit as _fit

    return _fit(*args, **kwargs)


__all__ = [
    "AugmentConfig",
    "DataConfig",
    "OptimConfig",
    "PriorStore",
    "StepBatchSampler",
    "TrainConfig",
    "TrainTuple",
    "TrainerConfig",
    "TupleDataset",
    "apply_overrides",
    "augment_sample",
    "build_tuples",
    "color_jitter",
    "config_differences",
    "fit",
    "flip_sample",
    "load_config_file",
    "save_config",
    "split_tuples",
    "train_config_from_dict",
    "train_config_to_dict",
]
