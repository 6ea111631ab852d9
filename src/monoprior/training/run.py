"""Run a training job: data, Lightning Trainer, checkpoints, time budget, exports.

:func:`fit` is the back end of ``monoprior train``. Output folder (``trainer.out_dir``)::

    config.yaml              the resolved TrainConfig of the run (written before training starts)
    checkpoints/last.ckpt    every ``checkpoint_every_steps``, at the end and when --max-time is spent
    checkpoints/best.safetensors   weights with the lowest val/loss (+ best.config.yaml)
    checkpoints/config.yaml  the config beside the checkpoints
    weights.safetensors      model weights (monoprior.model.save_weights), with config.yaml beside
    logs/                    CSV metrics (and TensorBoard events with trainer.tensorboard)
    tuples_train.txt / tuples_val.txt   the tuples used (SimpleRecon format)

Exact resume: the data stream is a pure function of (seed, step) (:class:`StepBatchSampler`), the
checkpoint holds the optimiser, scheduler, AMP scaler, RNG state and the sampler position, so a run
stopped and resumed produces the same weights as an uninterrupted one (tests/test_training.py).
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from monoprior.io.errors import InputError

from .augment import AugmentConfig
from .config import TrainConfig, save_config
from .data import (
    PriorStore,
    StepBatchSampler,
    TupleDataset,
    build_tuples,
    epochs_equivalent,
    split_tuples,
    worker_init_fn,
)


@dataclass
class FitResult:
    out_dir: Path
    global_step: int
    batches_seen: int
    stopped_early: bool  # the time budget ran out before the last step
    nonfinite_steps: int
    last_checkpoint: Path | None
    weights: Path | None
    train_tuples: int
    val_tuples: int
    seconds: float
    rank: int = 0  # global rank of this process (DDP runs return one result per process)


# --------------------------------------------------------------------------------------------- data


def expand_sequence_paths(entries) -> list[Path]:
    """Sequence folders from config entries: a folder, a glob pattern, or a ``.txt`` list file (one
    folder per line, ``#`` comments; relative lines are relative to the list file)."""
    import glob

    out: list[Path] = []
    for e in entries:
        e = str(e)
        if any(c in e for c in "*?["):
            hits = sorted(glob.glob(e))
            if not hits:
                raise InputError(e, "glob pattern matches no sequence")
            out.extend(Path(h) for h in hits)
        elif e.endswith(".txt") and Path(e).is_file():
            base = Path(e).parent
            for line in Path(e).read_text(encoding="utf-8").splitlines():
                line = line.split("#", 1)[0].strip()
                if line:
                    p = Path(line)
                    out.append(p if p.is_absolute() else base / p)
        else:
            out.append(Path(e))
    return out


def load_sequences(paths, fmt: str | None = None) -> list:
    from monoprior.io.readers import read_sequence

    return [read_sequence(p, format=fmt) for p in expand_sequence_paths(paths)]


def synthetic_sequences(cfg: TrainConfig) -> list:
    """Generate (once) ``data.synthetic_scenes`` sequences into ``data.synthetic_dir`` and read them."""
    d = cfg.data
    if d.synthetic_scenes <= 0:
        return []
    from monoprior.io.readers import read_sequence
    from monoprior.synthetic import SynthConfig, make_sequence, write_sequence

    scfg = SynthConfig(width=int(d.synthetic_size[0]), height=int(d.synthetic_size[1]), frames=int(d.synthetic_frames))
    root = Path(d.synthetic_dir)
    out = []
    for i in range(d.synthetic_scenes):
        seq = make_sequence(d.synthetic_seed, i, scfg)
        folder = root / f"seed{d.synthetic_seed}_{scfg.width}x{scfg.height}_{scfg.frames}" / seq.name
        if not (folder / "synth.json").is_file():
            write_sequence(seq, folder)
        out.append(read_sequence(folder, format="dvmvs"))
    return out


def build_datasets(cfg: TrainConfig, sequences=None, val_sequences=None, out_dir: Path | None = None):
    """(train_dataset, val_dataset or None). ``sequences`` (PosedSequence objects) replace
    ``data.sequences`` + synthetic ones when given (tests, notebooks)."""
    d, m = cfg.data, cfg.model
    if sequences is None:
        sequences = load_sequences(d.sequences, d.format) + synthetic_sequences(cfg)
    if val_sequences is None:
        val_sequences = load_sequences(d.val_sequences, d.format)
    sequences, val_sequences = list(sequences), list(val_sequences)
    from monoprior.io.datasplit import refuse_test_folders  # the test sets are never trained on nor selected with

    refuse_test_folders([s.root for s in sequences], "trained on")
    refuse_test_folders([s.root for s in val_sequences], "used to select or stop training (validation data)")
    if not sequences:
        raise InputError(None, "no training data: set data.sequences and/or data.synthetic_scenes")
    names = [s.name for s in sequences + val_sequences]
    if len(set(names)) != len(names):
        # tuple files and the prior cache key frames by sequence name: make names unique
        seen: dict[str, int] = {}
        for s in sequences + val_sequences:
            k = seen.get(s.name, 0)
            seen[s.name] = k + 1
            if k:
                s.name = f"{s.name}_{k}"
    tuples = build_tuples(sequences, m.num_sources, d.crawl_step, d.max_node_uses, d.train_tuples_file)
    if val_sequences:
        val_tuples = build_tuples(val_sequences, m.num_sources, d.crawl_step, d.max_node_uses, d.val_tuples_file)
        train_tuples, val_seqs = tuples, val_sequences
    else:
        train_tuples, val_tuples = split_tuples(tuples, d.val_fraction, cfg.trainer.seed)
        val_seqs = sequences
    if not train_tuples:
        raise InputError(None, f"the tuple crawler found no {m.num_sources + 1}-frame training tuples in "
                         f"{len(sequences)} sequence(s): the camera moves too little, or the sequences are too short")
    store = None
    if d.prior and d.prior != "none":
        root = Path(d.prior_cache) if d.prior_cache else (out_dir or Path(cfg.trainer.out_dir)) / "prior_cache"
        store = PriorStore(d.prior, root, m.image_width, m.image_height, d.prior_weights, d.prior_device, d.prior_options)
    elif m.prior_fusion:
        raise InputError(None, f"model ablation {m.ablation!r} fuses a monocular prior but data.prior is 'none'; "
                         "set data.prior (e.g. fastdepth with data.prior_weights) or use --model.ablation base")
    aug = None
    if d.augment:
        aug = AugmentConfig(d.flip_prob, d.jitter_brightness, d.jitter_contrast, d.jitter_saturation, d.jitter_hue,
                            camera=d.camera_realism, prior_failure=d.prior_failures, ambiguous=d.ambiguous_tuples,
                            scene_scale=d.scene_scale)
    kw = dict(width=m.image_width, height=m.image_height, prior_store=store, gt_min_depth=d.gt_min_depth,
              gt_max_depth=d.gt_max_depth, seed=cfg.trainer.seed)
    train = TupleDataset(sequences, train_tuples, augment=aug, **kw)
    val = TupleDataset(val_seqs, val_tuples, augment=None, **kw) if val_tuples else None
    return train, val


def write_tuples(ds: TupleDataset, path: Path) -> None:
    from monoprior.io.frame_selection import TupleRecord, write_tuple_file

    recs = []
    for t in ds.tuples:
        seq = ds.sequences[t.seq]
        recs.append(TupleRecord(seq.name, seq.records[t.kf].frame_id, tuple(seq.records[s].frame_id for s in t.srcs)))
    write_tuple_file(path, recs)


# --------------------------------------------------------------------------------------------- lightning pieces


def _make_datamodule_hooks(module, cfg: TrainConfig, train_ds, val_ds):
    """Attach train/val dataloader builders to the module (they need the restored sampler position)."""
    d = cfg.data

    def loader_kwargs(nw):
        kw = dict(num_workers=nw, collate_fn=torch.utils.data.default_collate, worker_init_fn=worker_init_fn)
        if nw > 0:
            kw["persistent_workers"] = False
            kw["prefetch_factor"] = 2
        return kw

    def train_dataloader():
        trainer = module.trainer
        sampler = StepBatchSampler(len(train_ds), d.batch_size, cfg.optim.max_steps, seed=cfg.trainer.seed,
                                   rank=trainer.global_rank, world_size=trainer.world_size,
                                   start_batch=module.batches_seen)
        return _FullLengthLoader(torch.utils.data.DataLoader(train_ds, batch_sampler=sampler, **loader_kwargs(d.num_workers)),
                                 cfg.optim.max_steps)

    def val_dataloader():
        if val_ds is None:
            return []
        trainer = module.trainer
        idx = list(range(len(val_ds)))[trainer.global_rank::trainer.world_size]
        sub = torch.utils.data.Subset(val_ds, idx)
        return torch.utils.data.DataLoader(sub, batch_size=d.val_batch_size, shuffle=False, **loader_kwargs(d.num_workers))

    module.train_dataloader = train_dataloader
    module.val_dataloader = val_dataloader


class _FullLengthLoader:
    """A DataLoader whose ``len`` is the whole run's batch count even when resumed part-way
    (Lightning's epoch loop compares its restored batch counter with ``len``)."""

    def __init__(self, loader, total: int):
        self.loader, self.total = loader, int(total)
        self.dataset = loader.dataset
        self.batch_sampler = loader.batch_sampler

    def __len__(self):
        return self.total

    def __iter__(self):
        return iter(self.loader)


def _callbacks(cfg: TrainConfig, out_dir: Path, budget_s: float, t_start: float):
    import lightning as L

    class RunCallback(L.Callback):
        """Checkpoints (last / best), the wall-clock budget, the config beside the checkpoints and the
        safetensors export at the end."""

        def __init__(self):
            self.t0 = None
            self.stopped_early = False
            self.last_ckpt: Path | None = None
            self.ckpt_dir = out_dir / "checkpoints"

        def _save(self, trainer, name: str) -> Path:
            path = self.ckpt_dir / name
            tmp = self.ckpt_dir / f".tmp-{name}"
            trainer.save_checkpoint(str(tmp), weights_only=False)  # full state: optimiser, loops, callbacks
            if trainer.is_global_zero:
                os.replace(tmp, path)
                save_config(cfg, self.ckpt_dir / "config.yaml")
            trainer.strategy.barrier("monoprior_ckpt")
            return path

        def on_train_start(self, trainer, pl_module):
            self.t0 = t_start  # the budget counts the whole invocation (data set-up included)
            if trainer.is_global_zero:
                self.ckpt_dir.mkdir(parents=True, exist_ok=True)

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            step = pl_module.batches_seen
            out_of_time = budget_s > 0 and (time.monotonic() - self.t0) >= budget_s
            out_of_time = trainer.strategy.reduce_boolean_decision(out_of_time, all=False)
            stop_at = cfg.trainer.stop_at_step
            staged = stop_at > 0 and step >= stop_at
            every = cfg.trainer.checkpoint_every_steps
            last_step = step >= cfg.optim.max_steps
            if (out_of_time or staged) and not last_step:
                self.last_ckpt = self._save(trainer, "last.ckpt")
                self.stopped_early = True
                trainer.should_stop = True
                if trainer.is_global_zero and out_of_time:
                    print(f"\ntime budget of {budget_s:.0f} s spent at step {step}: saved {self.last_ckpt}; "
                          f"continue with --resume {self.last_ckpt}", file=sys.stderr)
            elif last_step or (every > 0 and step % every == 0):
                self.last_ckpt = self._save(trainer, "last.ckpt")

        def on_validation_end(self, trainer, pl_module):
            if trainer.sanity_checking:
                return
            v = trainer.callback_metrics.get("val/loss")
            if v is not None and math.isfinite(float(v)) and float(v) < pl_module.best_val_loss:
                pl_module.best_val_loss = float(v)
                if trainer.is_global_zero:  # the best model's weights (selection, not resumption)
                    _export_weights(pl_module, self.ckpt_dir / "best.safetensors", cfg,
                                    {"val_loss": float(v), "batches_seen": int(pl_module.batches_seen)})
                trainer.strategy.barrier("monoprior_best")

    return RunCallback()


def _export_weights(module, path: Path, cfg: TrainConfig, meta: dict) -> None:
    """Model weights as safetensors (monoprior.model.save_weights, config in the metadata) with the
    training config beside them (``<name>.config.yaml``)."""
    model = module.model
    if hasattr(model, "cfg"):
        from monoprior.model import save_weights

        save_weights(model, path, extra_metadata=meta)
    else:  # a stand-in model without a ModelConfig
        from safetensors.torch import save_file

        from monoprior.io.atomic import atomic_path

        with atomic_path(path) as tmp:
            save_file({k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}, str(tmp))
    save_config(cfg, path.with_suffix(".config.yaml"))


def _world_size(cfg: TrainConfig) -> int:
    d = cfg.trainer.devices
    return (d if isinstance(d, int) and d > 0 else 1) * max(1, cfg.trainer.num_nodes)


def resolve_precision(cfg: TrainConfig, accelerator: str) -> str:
    p = cfg.trainer.precision
    if p != "auto":
        return p
    return "16-mixed" if accelerator in ("gpu", "cuda") else "32-true"


def resolve_accelerator(cfg: TrainConfig) -> str:
    a = cfg.trainer.accelerator
    if a == "auto":
        return "gpu" if torch.cuda.is_available() else "cpu"
    return a


# --------------------------------------------------------------------------------------------- fit


def fit(cfg: TrainConfig, resume: str | Path | None = None, sequences=None, val_sequences=None, model=None,
        loss_fn=None, quiet: bool = False, extra_callbacks=None) -> FitResult:
    """Train ``cfg`` (optionally resuming from a Lightning checkpoint written by a previous run).

    ``sequences`` / ``val_sequences``: PosedSequence objects used instead of ``data.*`` (tests,
    notebooks); ``model`` / ``loss_fn``: replace MPFModel(cfg.model) / compute_losses;
    ``extra_callbacks``: more Lightning callbacks (e.g. timing in benchmarks/bench_train.py)."""
    import lightning as L

    from .module import MPFTrainingModule

    t_start = time.monotonic()
    out_dir = Path(cfg.trainer.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if cfg.trainer.threads:
        torch.set_num_threads(int(cfg.trainer.threads))
    L.seed_everything(cfg.trainer.seed, workers=True, verbose=False)
    if cfg.trainer.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)

    train_ds, val_ds = _prepare_data(cfg, sequences, val_sequences, out_dir, quiet)

    # the model must be built after seeding so the initial weights are a function of the seed
    L.seed_everything(cfg.trainer.seed, workers=True, verbose=False)
    if model is None and resume is None and not cfg.trainer.init_weights:
        model = build_initial_model(cfg, quiet=quiet)
    module = MPFTrainingModule(cfg, model=model, loss_fn=loss_fn)
    if cfg.trainer.init_weights and resume is None:
        init_from_weights(module.model, cfg.trainer.init_weights, quiet=quiet)
    _make_datamodule_hooks(module, cfg, train_ds, val_ds)

    cb = _callbacks(cfg, out_dir, float(cfg.trainer.max_time_s or 0.0), t_start)
    trainer = _trainer(cfg, out_dir, val_ds is not None, [cb, *(extra_callbacks or [])], quiet)
    if resume is not None and not Path(resume).is_file():
        raise InputError(resume, "checkpoint not found")
    # weights_only: a checkpoint is data, never code (a user-given file must not run pickled objects)
    trainer.fit(module, ckpt_path=str(resume) if resume else None, weights_only=True)

    weights = None
    if trainer.is_global_zero:
        weights = out_dir / "weights.safetensors"
        _export_weights(module, weights, cfg, {"global_step": int(trainer.global_step),
                                               "batches_seen": int(module.batches_seen)})
    return FitResult(
        out_dir=out_dir,
        global_step=int(trainer.global_step),
        batches_seen=int(module.batches_seen),
        stopped_early=cb.stopped_early,
        nonfinite_steps=module.nonfinite_loss_steps + module.nonfinite_grad_steps,
        last_checkpoint=cb.last_ckpt,
        weights=weights,
        train_tuples=len(train_ds),
        val_tuples=0 if val_ds is None else len(val_ds),
        seconds=time.monotonic() - t_start,
        rank=int(trainer.global_rank),
    )


def _prepare_data(cfg: TrainConfig, sequences, val_sequences, out_dir: Path, quiet: bool):
    """The datasets, their prior cache filled, and the run folder's config.yaml and tuple lists."""
    train_ds, val_ds = build_datasets(cfg, sequences, val_sequences, out_dir)
    n_prior = train_ds.fill_prior_cache(progress=not quiet)
    if val_ds is not None:
        n_prior += val_ds.fill_prior_cache(progress=False)
    save_config(cfg, out_dir / "config.yaml")
    write_tuples(train_ds, out_dir / "tuples_train.txt")
    if val_ds is not None:
        write_tuples(val_ds, out_dir / "tuples_val.txt")
    if not quiet:
        print(f"training tuples: {len(train_ds)}, validation tuples: {0 if val_ds is None else len(val_ds)}, "
              f"prior frames computed: {n_prior}, steps: {cfg.optim.max_steps} x batch {cfg.data.batch_size} per device "
              f"(about {epochs_equivalent(cfg.optim.max_steps, cfg.data.batch_size, _world_size(cfg), len(train_ds)):.1f} "
              f"epochs)", file=sys.stderr)
    return train_ds, val_ds


def _trainer(cfg: TrainConfig, out_dir: Path, validate: bool, callbacks: list, quiet: bool):
    """The Lightning Trainer of a run: one pass over the step-sized sampler, CSV (and TensorBoard) logs,
    validation every ``trainer.val_every_steps``, checkpoints written by the run's own callback."""
    import lightning as L
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    accelerator = resolve_accelerator(cfg)
    loggers = [CSVLogger(str(out_dir), name="logs", version="")]
    if cfg.trainer.tensorboard:
        loggers.append(TensorBoardLogger(str(out_dir), name="tensorboard", version=""))
    if cfg.trainer.progress_bar and not quiet:
        from lightning.pytorch.callbacks import TQDMProgressBar

        callbacks = [*callbacks, TQDMProgressBar(refresh_rate=1)]
    val_every = max(1, min(cfg.trainer.val_every_steps, cfg.optim.max_steps))
    return L.Trainer(
        accelerator=accelerator,
        devices=cfg.trainer.devices,
        num_nodes=cfg.trainer.num_nodes,
        strategy=cfg.trainer.strategy,
        precision=resolve_precision(cfg, accelerator),
        max_epochs=1,
        max_steps=-1,
        val_check_interval=val_every if validate else None,
        limit_val_batches=cfg.trainer.val_batches if validate else 0,
        num_sanity_val_steps=0,
        logger=loggers,
        log_every_n_steps=max(1, cfg.trainer.log_every_steps),
        callbacks=callbacks,
        enable_progress_bar=bool(cfg.trainer.progress_bar and not quiet),
        enable_checkpointing=False,
        enable_model_summary=not quiet,
        use_distributed_sampler=False,
        default_root_dir=str(out_dir),
        benchmark=accelerator != "cpu",
    )


def build_initial_model(cfg: TrainConfig, quiet: bool = False):
    """The model of a run that starts from its seeded initialisation, its encoders from
    ``trainer.encoder_weights`` / ``trainer.matching_encoder_weights`` when given (ImageNet)."""
    from monoprior.model import MPFModel

    img = cfg.trainer.encoder_weights or None
    match = cfg.trainer.matching_encoder_weights or None
    model = MPFModel(cfg.model, image_encoder_weights=img, matching_encoder_weights=match)
    if not quiet and (img or match):
        print(f"encoders initialised from {img or '-'} (image) / {match or img or '-'} (matching)", file=sys.stderr)
    return model


def init_from_weights(model: torch.nn.Module, path: str | Path, quiet: bool = False) -> dict:
    """Start ``model`` from an MPF weights file of a possibly different ablation row (e.g. base
    weights into a +F model): the file's tensors are loaded by name, the model's other tensors keep
    their seeded initialisation. Returns the counts of loaded / kept / unused tensors. InputError if
    the file is not MPF weights, a shared tensor has another shape, or nothing fits."""
    from monoprior.model import load_state_into

    try:
        missing, unexpected = load_state_into(model, path, strict=False)
    except RuntimeError as e:  # a tensor of another shape: another architecture
        raise InputError(path, f"weights do not fit the model being trained: {str(e).splitlines()[-1].strip()}") from None
    total = len(model.state_dict())
    counts = {"loaded": total - len(missing), "kept": len(missing), "unused": len(unexpected)}
    if counts["loaded"] == 0:
        raise InputError(path, "no tensor of this weights file fits the model being trained")
    if not quiet:
        print(f"initialised from {path}: {counts['loaded']} tensors loaded, {counts['kept']} kept at their "
              f"initialisation, {counts['unused']} in the file unused", file=sys.stderr)
    return counts


def checkpoint_config(path: str | Path) -> dict:
    """The TrainConfig mapping stored in a checkpoint (InputError when it has none)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "checkpoint not found")
    try:
        ck = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:
        raise InputError(p, f"cannot read checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ck, dict) or "monoprior_config" not in ck:
        raise InputError(p, "not a monoprior training checkpoint (no monoprior_config)")
    return ck["monoprior_config"]


__all__ = ["FitResult", "build_datasets", "checkpoint_config", "expand_sequence_paths", "fit", "write_tuples"]
