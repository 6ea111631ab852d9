"""The LightningModule: MPFModel + compute_losses, AdamW with SimpleRecon's step schedule, NaN guards,
gradient clipping, validation depth metrics, and checkpoint state for exact resume.

Imports Lightning (seconds): import this module lazily (``monoprior.training.run`` does).

Optimisation uses Lightning's manual mode so a non-finite step is skipped without touching the
weights or the optimiser state:
* a non-finite loss (agreed across DDP ranks) skips backward and the step and is counted
  (``nonfinite_loss_steps``);
* non-finite gradients (after AMP unscaling) drop every gradient before AdamW runs, which then
  leaves the weights and its moments untouched; counted in ``nonfinite_grad_steps`` (with fp16 AMP
  the GradScaler skips those steps too, and lowers its scale).
Both counters are logged and saved in checkpoints. Losses run in fp32 outside autocast; the model
keeps its own fp32 islands (poses, relative transforms).
"""

from __future__ import annotations

import math

import lightning as L
import torch

from .config import TrainConfig, train_config_to_dict
from .metrics import DEPTH_METRIC_KEYS, batch_depth_metrics


FUSION_MODULES = ("prior_fusion.", "multiscale_fusion.")  # MPFModel's prior-fusion modules
HINT_MODULES = ("hint_encoder.",)  # MPFModel's plane-sweep hint encoder


def fusion_param_groups(model, lr: float, fusion_lr_mult: float = 1.0, hint_lr_mult: float = 1.0) -> list[dict]:
    """AdamW parameter groups: the prior-fusion modules (:data:`FUSION_MODULES`) at ``lr *
    fusion_lr_mult``, the hint encoder (:data:`HINT_MODULES`) at ``lr * hint_lr_mult``, everything
    else at ``lr``; groups with the factor 1 merge into the first, empty groups are left out."""
    params = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    groups = {1.0: []}
    for n, p in params:
        mult = fusion_lr_mult if n.startswith(FUSION_MODULES) else hint_lr_mult if n.startswith(HINT_MODULES) else 1.0
        groups.setdefault(float(mult), []).append(p)
    return [{"params": ps, "lr": lr * m} for m, ps in groups.items() if ps or m == 1.0]


class StepDecay:
    """LR factor: 1 until ``milestones[0] * max_steps``, then ``gamma`` per milestone passed
    (SimpleRecon: x0.1 at 70k and x0.01 at 80k of 110k steps). A picklable callable, so LambdaLR
    saves and restores it."""

    def __init__(self, max_steps: int, milestones, gamma: float = 0.1):
        self.steps = [int(round(m * max_steps)) for m in milestones]
        self.gamma = float(gamma)

    def __call__(self, step: int) -> float:
        return self.gamma ** sum(step >= s for s in self.steps)


def _float32(outputs: dict) -> dict:
    return {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in outputs.items()}


class MPFTrainingModule(L.LightningModule):
    def __init__(self, cfg: TrainConfig, model: torch.nn.Module | None = None, loss_fn=None):
        super().__init__()
        self.cfg = cfg
        if model is None:
            from monoprior.model import MPFModel

            model = MPFModel(cfg.model)
        self.model = model
        self._train_only = tuple(cfg.optim.train_only)
        if self._train_only:
            names = [n for n, p in model.named_parameters() if p.requires_grad]
            if not any(n.startswith(self._train_only) for n in names):
                raise ValueError(f"optim.train_only {list(self._train_only)} names no parameter of the model")
            for n, p in model.named_parameters():
                p.requires_grad_(n.startswith(self._train_only))
            self.train(self.training)  # the frozen modules' eval mode from the start (Lightning keeps the modes it finds)
        if loss_fn is None:
            from monoprior.losses import compute_losses

            loss_fn = compute_losses
        self.loss_fn = loss_fn
        self.automatic_optimization = False
        self.nonfinite_loss_steps = 0
        self.nonfinite_grad_steps = 0
        self.batches_seen = 0  # training batches consumed: the data sampler's position
        self.best_val_loss = math.inf
        self._rng_to_restore = None
        self.last_grad_norm = float("nan")

    # ---------------------------------------------------------------- optimisation
    def configure_optimizers(self):
        o = self.cfg.optim
        groups = fusion_param_groups(self.model, o.lr, o.fusion_lr_mult, o.hint_lr_mult)
        opt = torch.optim.AdamW(groups, lr=o.lr, betas=tuple(o.betas), eps=o.eps, weight_decay=o.weight_decay)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, StepDecay(o.max_steps, o.milestones, o.gamma))
        return [opt], [{"scheduler": sched, "interval": "step"}]

    def forward(self, batch):
        return self.model(batch)

    def add_sweep_hints(self, batch: dict) -> dict:
        """A model with ``sweep_hints`` trains on the plane sweep's matches of each tuple (computed
        here, without gradients, after the data's augmentation, so they follow its flips and colour
        changes), failed in training as ``data.hint_failures`` says, from a generator seeded by the
        run's seed and the batch count (a resumed run sees the same hints)."""
        mcfg = getattr(self.model, "cfg", None)
        if not getattr(mcfg, "sweep_hints", False) or "hint_depth_b1hw" in batch:
            return batch
        from monoprior.model.geometric import GeometricDepthModel
        from monoprior.model.hints import sweep_hints
        from monoprior.model.hybrid import hybrid_geometric_config

        if getattr(self, "_sweep", None) is None:
            self._sweep = [GeometricDepthModel(hybrid_geometric_config(mcfg)).to(self.device)]  # a list: not a submodule
        own = {k: v for k, v in batch.items() if not k.startswith("prior_")}
        with torch.no_grad(), torch.autocast(device_type=self.device.type, enabled=False):
            hints = sweep_hints(self._sweep[0](own))
        if self.training:
            from .augment import hint_failure

            gen = torch.Generator().manual_seed(int(self.cfg.trainer.seed) * 1_000_003 + int(self.batches_seen))
            d, c = hints["hint_depth_b1hw"].cpu(), hints["hint_confidence_b1hw"].cpu()
            out = [hint_failure(d[i], c[i], self.cfg.data.hint_failures, gen, (mcfg.min_depth, mcfg.max_depth)) for i in range(d.shape[0])]
            hints = {"hint_depth_b1hw": torch.stack([o[0] for o in out]).to(self.device),
                     "hint_confidence_b1hw": torch.stack([o[1] for o in out]).to(self.device)}
        return {**batch, **hints}

    def _losses(self, batch):
        batch = self.add_sweep_hints(batch)
        outputs = self.model(batch)
        with torch.autocast(device_type=self.device.type, enabled=False):
            losses = self.loss_fn(_float32(outputs), batch, self.cfg.loss)
        return outputs, losses

    def train(self, mode: bool = True):
        """With ``optim.train_only``, training mode reaches only the modules with a trainable parameter of
        their own: the frozen network stays in eval mode (its batch-norm statistics and dropout as they
        were). Set once at construction; Lightning keeps each module's mode through validation, and a
        later ``train()`` keeps it too."""
        super().train(mode)
        if mode and getattr(self, "_train_only", ()):
            for m in self.model.modules():
                m.train(any(p.requires_grad for p in m.parameters(recurse=False)))
        return self

    def training_step(self, batch, batch_idx):
        self.batches_seen += 1
        opt = self.optimizers()
        sched = self.lr_schedulers()
        _, losses = self._losses(batch)
        loss = losses["loss"]
        finite = self.trainer.strategy.reduce_boolean_decision(bool(torch.isfinite(loss.detach()).item()), all=True)
        bs = batch["image_b3hw"].shape[0]
        if not finite:
            self.nonfinite_loss_steps += 1
            opt.zero_grad(set_to_none=True)
            self.log("train/nonfinite_loss_steps", float(self.nonfinite_loss_steps), batch_size=bs)
            return None
        opt.zero_grad(set_to_none=True)
        self.manual_backward(loss)
        opt.step()
        sched.step()
        log = {f"train/{k}": v.detach() for k, v in losses.items() if torch.is_tensor(v) and v.numel() == 1}
        self.log_dict(log, batch_size=bs)
        self.log("loss", loss.detach(), prog_bar=True, logger=False, batch_size=bs)
        self.log("train/lr", opt.param_groups[0]["lr"], batch_size=bs)
        self.log("train/grad_norm", self.last_grad_norm, batch_size=bs)
        self.log("train/nonfinite_steps", float(self.nonfinite_loss_steps + self.nonfinite_grad_steps), batch_size=bs)
        return loss.detach()

    def on_before_optimizer_step(self, optimizer):
        params = [p for p in self.model.parameters() if p.grad is not None]
        if not params:
            return
        clip = self.cfg.optim.grad_clip_norm
        if clip and clip > 0:
            norm = torch.nn.utils.clip_grad_norm_(params, clip)
        else:
            norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(p.grad.detach().float()) for p in params]))
        self.last_grad_norm = float(norm)
        if not math.isfinite(self.last_grad_norm):
            self.nonfinite_grad_steps += 1
            for p in self.model.parameters():
                p.grad = None  # AdamW skips parameters without gradients: weights and moments unchanged

    # ---------------------------------------------------------------- validation
    # Validation must not change the training run's random stream (the virtual-plane loss samples
    # triplets from the global RNG): its RNG state is saved, validation runs from a fixed seed (so
    # its metrics are comparable between runs), and the training state is restored afterwards.
    def on_validation_epoch_start(self):
        self._train_rng = (torch.get_rng_state(), torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None)
        torch.manual_seed(self.cfg.trainer.seed + 12345)

    def on_validation_epoch_end(self):
        rng = getattr(self, "_train_rng", None)
        if rng is not None:
            torch.set_rng_state(rng[0])
            if rng[1] is not None:
                torch.cuda.set_rng_state_all(rng[1])
            self._train_rng = None

    def validation_step(self, batch, batch_idx):
        outputs, losses = self._losses(batch)
        bs = batch["image_b3hw"].shape[0]
        self.log("val/loss", losses["loss"].detach().float(), batch_size=bs, sync_dist=True, prog_bar=True)
        for k, v in losses.items():
            if k != "loss" and torch.is_tensor(v) and v.numel() == 1:
                self.log(f"val/{k}", v.detach().float(), batch_size=bs, sync_dist=True)
        # the protocol's metrics over the frames with valid GT: weighted by that count (0 for a batch
        # without any, so every rank logs the same keys), the frames without valid GT summed
        m = batch_depth_metrics(outputs["depth_pred_s0_b1hw"].detach().float(), batch["depth_b1hw"])
        for k in DEPTH_METRIC_KEYS:
            self.log(f"val/{k}", float(m.metrics.get(k, 0.0)), batch_size=m.num_frames, sync_dist=True)
        self.log("val/frames_without_gt", float(m.num_skipped), reduce_fx="sum", sync_dist=True)

    # ---------------------------------------------------------------- state for exact resume
    def on_save_checkpoint(self, checkpoint):
        checkpoint["monoprior_config"] = train_config_to_dict(self.cfg)
        checkpoint["monoprior_state"] = {
            "batches_seen": self.batches_seen,
            "nonfinite_loss_steps": self.nonfinite_loss_steps,
            "nonfinite_grad_steps": self.nonfinite_grad_steps,
            "best_val_loss": self.best_val_loss,
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        }

    def on_load_checkpoint(self, checkpoint):
        st = checkpoint.get("monoprior_state", {})
        self.batches_seen = int(st.get("batches_seen", 0))
        self.nonfinite_loss_steps = int(st.get("nonfinite_loss_steps", 0))
        self.nonfinite_grad_steps = int(st.get("nonfinite_grad_steps", 0))
        self.best_val_loss = float(st.get("best_val_loss", math.inf))
        self._rng_to_restore = (st.get("torch_rng"), st.get("cuda_rng"))

    def on_train_start(self):
        if self._rng_to_restore is not None:
            cpu, cuda = self._rng_to_restore
            if cpu is not None:
                torch.set_rng_state(cpu)
            if cuda is not None and torch.cuda.is_available():
                torch.cuda.set_rng_state_all(cuda)
            self._rng_to_restore = None
