"""Self-supervised test-time adaptation of MPF weights to one posed sequence (docs/adapt.md).

Input: a model (MPF weights) and a sequence's keyframe tuples with their prior maps and
pseudo-labels (:class:`monoprior.pipeline.adapt_data.AdaptData`, passed in by the caller: this
layer does not import the pipeline). No GT depth is read.

* **Frozen parts, cached once**: the image encoder's features of every keyframe and the matching
  encoder's features of every frame (:class:`FeatureCache`); the prior's maps come cached with the
  tuples. Only the cost volume's matching MLP, the prior fusion, the multi-scale fusion volumes, the
  cost-volume encoder and the depth decoder train (:data:`TRAINED_MODULES`). The model stays in eval
  mode (the frozen encoders' batch norms keep their statistics; batch 1).
* **Losses** (:func:`adaptation_losses`, monoprior/losses/selfsup.py): at every output scale,
  upsampled to the s0 grid, Monodepth2's photometric reprojection loss with the known poses
  (SSIM + L1, minimum over sources, auto-masking), the log-depth L1 to the pseudo-labels (only
  where the consistency filter kept the plane sweep's depth; NaN elsewhere, never used), an
  edge-aware smoothness at each scale's own size, and an L2 pull of the trained weights towards the
  initial ones (``pull_weight * sum (w - w0)^2``).
* **Budget and early stopping**: the whole adaptation (the caller's tuple gathering included, from
  ``started``) stops before ``time_s``; a few evenly spaced keyframes are held out of the steps and
  their pseudo-label error, measured every ``eval_every`` steps, picks the weights written and stops
  the run after ``patience`` evaluations without improvement. The initial weights take part in the
  choice, so adaptation never writes weights worse on the held-out labels than it started with.
* **Outputs** (atomic writes, io/atomic.py): ``OUT/adapted.safetensors`` (model.weights format,
  float16 or float32) and ``OUT/adapted.card.json`` (base weights, steps, seconds, losses before and
  after on a fixed probe set of training tuples, held-out pseudo-label error before and after, the
  weights' sha256, ``"complete": true``). While it runs, ``OUT/adapt_state.pt`` (the trained weights,
  the best ones, the optimiser, the step, the seconds used, the random state) is rewritten every
  ``checkpoint_every_s`` seconds; a killed adaptation is continued from it with ``resume=True``
  (when its fingerprint matches; else it restarts cleanly). A new adaptation without ``resume``
  removes the old card first, so a card on disk always describes the weights beside it.
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from monoprior.geometry import relative_pose, resize_intrinsics
from monoprior.io.atomic import atomic_path, finite_json, write_json_atomic
from monoprior.io.errors import InputError
from monoprior.losses.selfsup import edge_aware_smoothness, identity_error, pseudo_label_loss, reprojection_loss

TRAINED_MODULES = ("cost_volume", "prior_fusion", "multiscale_fusion", "cv_encoder", "depth_decoder")
FROZEN_MODULES = ("encoder", "matching_encoder")
WEIGHTS_FILE = "adapted.safetensors"
CARD_FILE = "adapted.card.json"
STATE_FILE = "adapt_state.pt"
STATE_VERSION = 1
# 300 keyframes on 2 CPU cores within five minutes (docs/adapt.md)
DEFAULT_TIME_S = 300.0


HOLDOUT_MIN_TUPLES = 6  # fewer keyframe tuples: none held out, so no early stopping checks the adaptation
# run's default adapts from this many keyframe tuples; below HOLDOUT_MIN_TUPLES on every tuple, for max_epochs
# passes, unchecked: on short clips of the validation sequences that was better than not adapting
# (scripts/short_clips.py, docs/adapt.md "Short clips")
RUN_MIN_TUPLES = 2


@dataclass
class AdaptConfig:
    """Options of :func:`adapt_model` (module docstring)."""

    time_s: float = DEFAULT_TIME_S  # the whole adaptation's wall-clock budget, gathering included
    max_epochs: float = 20.0  # at most this many passes over the training tuples (short sequences stop early)
    lr: float = 5e-5  # Adam
    photometric_weight: float = 1.0
    pseudo_weight: float = 1.0
    smoothness_weight: float = 1e-3
    pull_weight: float = 1e-3  # times the sum over trained weights of (w - w0)^2
    automask: bool = True
    scales: int = 4  # output scales s0..s{scales-1} in the losses
    holdout: int | None = None  # held-out keyframes; None: round(N / 8) clamped to 2..8 (none below 6 tuples)
    eval_every: int = 20  # steps between held-out evaluations
    patience: int = 4  # held-out evaluations without improvement before stopping
    min_improvement: float = 1e-4  # of the held-out log-depth L1 to count as better
    # the relative drop of the held-out pseudo-label error the chosen weights must give over the initial ones,
    # or the initial weights are written: two held-out keyframes are a small sample, and a network that
    # already agrees with the plane sweep gains little and may lose elsewhere (docs/adapt.md)
    min_gain: float = 0.25
    probe_tuples: int = 8  # training tuples whose losses are reported before and after
    prepare_share: float = 0.35  # share of the budget the pseudo-labels may take (the caller's stride)
    checkpoint_every_s: float = 30.0
    grad_clip: float = 1.0
    dtype: str = "float16"  # of the written weights: float16 or float32
    seed: int = 0
    # share of the steps on the tuple's mirror image (monoprior.model.flip): a run with the flip average (the default) predicts both
    # orientations, so its adaptation fits both (0.5); 0 fits the tuples as given
    mirror_share: float = 0.0
    # pseudo-labels only below this fraction of the plane sweep's far plane (None: every consistent match): a
    # surface beyond the sweep's planes can only match on an end plane, so such labels would pull a network
    # whose planes reach farther back to the sweep's far end (docs/geometric.md, "Planes to 10 m")
    pseudo_far_fraction: float | None = None

    def validate(self) -> None:
        if not (self.time_s > 0 and math.isfinite(self.time_s)):
            raise InputError(None, f"--adapt-time must be a positive number of seconds, got {self.time_s}")
        if self.dtype not in ("float16", "float32"):
            raise InputError(None, f"adapted weights dtype must be float16 or float32, got {self.dtype!r}")
        if not 0 <= self.min_gain < 1:
            raise InputError(None, f"adaptation option min_gain must be in [0, 1), got {self.min_gain}")
        if not 1 <= int(self.scales) <= 4:
            raise InputError(None, f"scales must be 1-4, got {self.scales}")
        for k in ("lr", "max_epochs", "eval_every", "patience", "prepare_share"):
            if not getattr(self, k) > 0:
                raise InputError(None, f"adaptation option {k} must be positive, got {getattr(self, k)}")
        if self.pseudo_far_fraction is not None and not 0 < self.pseudo_far_fraction <= 1:
            raise InputError(None, f"--adapt-pseudo-far must be in (0, 1], got {self.pseudo_far_fraction}")
        if not 0 <= self.mirror_share <= 1:
            raise InputError(None, f"adaptation option mirror_share must be in [0, 1], got {self.mirror_share}")
        for k in ("photometric_weight", "pseudo_weight", "smoothness_weight", "pull_weight"):
            if not getattr(self, k) >= 0:
                raise InputError(None, f"adaptation option {k} must be >= 0, got {getattr(self, k)}")

    def fingerprint(self) -> dict:
        """The options a resumed adaptation must share (the budget may change)."""
        out = {k: v for k, v in asdict(self).items() if k not in ("time_s", "checkpoint_every_s")}
        if out.get("pseudo_far_fraction") is None:  # unset: the fingerprint of adaptations made before it existed
            out.pop("pseudo_far_fraction", None)
        return out


# ------------------------------------------------------------------------------------------ features
class FeatureCache:
    """The frozen encoders' outputs (float16, CPU): matching features per frame, image-encoder
    features per keyframe; :meth:`batch` adds them to a tuple's batch as the model's optional keys."""

    def __init__(self, model, data, device):
        self.device = torch.device(device)
        self.model = model
        self.matching: dict[int, torch.Tensor] = {}
        self.image: dict[int, list[torch.Tensor]] = {}
        self.mirror_matching: dict[int, torch.Tensor] = {}  # of the mirrored images, when a step needs them
        self.mirror_image: dict[int, list[torch.Tensor]] = {}
        with torch.no_grad():
            for t in data.tuples:
                for j in (t.index, *t.sources):
                    if j not in self.matching:
                        f = model.compute_matching_features(data.image(j).to(self.device))
                        self.matching[j] = f.to("cpu", torch.float16)
                if t.index not in self.image:
                    enc = model.compute_image_features(data.image(t.index).to(self.device))
                    self.image[t.index] = [e.to("cpu", torch.float16) for e in enc]

    def batch(self, data, t, mirrored: bool = False) -> dict:
        """The tuple's batch with its cached features; ``mirrored``: its mirror image
        (:func:`monoprior.model.flip.flip_batch`) with the mirrored images' features, computed once."""
        d = self.device
        b = data.batch(t, d)
        b["matching_feats_bchw"] = self.matching[t.index].float().to(d)
        b["src_matching_feats_bschw"] = torch.cat([self.matching[j] for j in t.sources]).float()[None].to(d)
        b["image_feats"] = [e.float().to(d) for e in self.image[t.index]]
        if not mirrored:
            return b
        from monoprior.model.flip import flip_batch

        with torch.no_grad():
            for j in (t.index, *t.sources):
                if j not in self.mirror_matching:
                    img = torch.flip(data.image(j).to(d), dims=(-1,))
                    self.mirror_matching[j] = self.model.compute_matching_features(img).to("cpu", torch.float16)
            if t.index not in self.mirror_image:
                img = torch.flip(data.image(t.index).to(d), dims=(-1,))
                self.mirror_image[t.index] = [e.to("cpu", torch.float16) for e in self.model.compute_image_features(img)]
        b["mirror_matching_feats_bchw"] = self.mirror_matching[t.index].float().to(d)
        b["mirror_src_matching_feats_bschw"] = torch.cat([self.mirror_matching[j] for j in t.sources]).float()[None].to(d)
        b["mirror_image_feats"] = [e.float().to(d) for e in self.mirror_image[t.index]]
        return flip_batch(b)


# ------------------------------------------------------------------------------------------ losses
def _s0(batch: dict, hw: tuple[int, int]) -> dict:
    """Keyframe and source images, intrinsics and source-from-keyframe poses at the s0 grid."""
    h, w = hw
    H, W = batch["image_b3hw"].shape[-2:]
    b, s = batch["src_images_bs3hw"].shape[:2]
    img = F.interpolate(batch["image_b3hw"], size=(h, w), mode="area")
    src = F.interpolate(batch["src_images_bs3hw"].flatten(0, 1), size=(h, w), mode="area").unflatten(0, (b, s))
    return {"image": img, "src": src, "K": resize_intrinsics(batch["K_b44"], (W, H), (w, h)),
            "src_K": resize_intrinsics(batch["src_K_bs44"], (W, H), (w, h)),
            "src_T_ref": relative_pose(batch["src_cam_T_world_bs44"], batch["world_T_cam_b44"][:, None])}


def adaptation_losses(outputs: dict, batch: dict, label_b1hw: torch.Tensor | None, cfg: AdaptConfig) -> dict:
    """The self-supervised losses of one tuple (module docstring), without the weight pull:
    ``{"loss", "photometric", "pseudo", "smoothness", "labelled"}``. ``label_b1hw``: pseudo-label
    depth on the s0 grid, NaN = no label (only finite labels are used)."""
    hw = tuple(outputs["log_depth_pred_s0_b1hw"].shape[-2:])
    g = _s0(batch, hw)
    photo, pseudo, smooth = [], [], []
    labelled = 0
    ident = identity_error(g["image"], g["src"]) if cfg.photometric_weight > 0 and cfg.automask else None  # once for every scale
    for i in range(int(cfg.scales)):
        ld = outputs[f"log_depth_pred_s{i}_b1hw"].float()
        ld0 = ld if tuple(ld.shape[-2:]) == hw else F.interpolate(ld, size=hw, mode="bilinear", align_corners=False)
        if cfg.photometric_weight > 0:
            p, _ = reprojection_loss(torch.exp(ld0), g["image"], g["src"], g["K"], g["src_K"], g["src_T_ref"], cfg.automask,
                                     identity_b1hw=ident)
            photo.append(p)
        if cfg.pseudo_weight > 0 and label_b1hw is not None:
            q, n = pseudo_label_loss(ld0, label_b1hw.float().to(ld0.device))
            pseudo.append(q)
            labelled = max(labelled, n)
        if cfg.smoothness_weight > 0:
            img_i = F.interpolate(batch["image_b3hw"], size=ld.shape[-2:], mode="area")
            smooth.append(edge_aware_smoothness(torch.exp(ld), img_i) / 2**i)
    zero = outputs["log_depth_pred_s0_b1hw"].sum() * 0.0
    photo_l = torch.stack(photo).mean() if photo else zero
    pseudo_l = torch.stack(pseudo).mean() if pseudo else zero
    smooth_l = torch.stack(smooth).sum() if smooth else zero
    loss = cfg.photometric_weight * photo_l + cfg.pseudo_weight * pseudo_l + cfg.smoothness_weight * smooth_l
    return {"loss": loss, "photometric": photo_l, "pseudo": pseudo_l, "smoothness": smooth_l, "labelled": labelled}


def adaptation_step(model, data, cache: FeatureCache, t, params, init_params, opt, cfg: AdaptConfig, mirrored: bool = False,
                    seconds: dict | None = None) -> torch.Tensor:
    """One training step on tuple ``t`` (its mirror image with ``mirrored``): the losses and the pull
    towards ``init_params``, backward, gradient clipping and the optimiser (a non-finite loss or
    gradient skips the update). Returns the total loss; ``seconds`` (a dict) gets each part's time
    added under ``forward``, ``losses``, ``backward``, ``optimiser`` (``benchmarks/bench_adapt.py``)."""
    t0 = time.perf_counter()
    b = cache.batch(data, t, mirrored=mirrored)
    outs = model(b)
    t1 = time.perf_counter()
    label = t.pseudo_depth_b1hw
    if mirrored and label is not None:
        label = torch.flip(label, dims=(-1,))
    ls = adaptation_losses(outs, b, label, cfg)
    pull = sum(((p - p0) ** 2).sum() for (_, p), (_, p0) in zip(params, init_params))
    total = ls["loss"] + cfg.pull_weight * pull
    t2 = time.perf_counter()
    opt.zero_grad(set_to_none=True)
    t3 = t2
    if torch.isfinite(total):
        total.backward()
        t3 = time.perf_counter()
        norm = torch.nn.utils.clip_grad_norm_([p for _, p in params], cfg.grad_clip)
        if torch.isfinite(norm):
            opt.step()
    if seconds is not None:
        for name, dt in zip(("forward", "losses", "backward", "optimiser"), (t1 - t0, t2 - t1, t3 - t2, time.perf_counter() - t3)):
            seconds[name] = seconds.get(name, 0.0) + dt
    return total


def trained_parameters(model) -> list[tuple[str, torch.nn.Parameter]]:
    """The parameters adaptation trains (of :data:`TRAINED_MODULES`); the others get requires_grad False."""
    for name in FROZEN_MODULES:
        for p in getattr(model, name).parameters():
            p.requires_grad_(False)
    out = []
    for name in TRAINED_MODULES:
        mod = getattr(model, name, None)
        if mod is None:
            continue
        for pn, p in mod.named_parameters():
            p.requires_grad_(True)
            out.append((f"{name}.{pn}", p))
    return out


def split_tuples(n: int, holdout: int | None = None) -> tuple[list[int], list[int]]:
    """``(training positions, held-out positions)`` of ``n`` tuples; held-out evenly spaced, never the ends."""
    k = (0 if n < HOLDOUT_MIN_TUPLES else min(8, max(2, round(n / 8)))) if holdout is None else int(holdout)
    k = max(0, min(k, n - 1))
    held = sorted({int(round(x)) for x in np.linspace(0, n - 1, k + 2)[1:-1]}) if k else []
    return [i for i in range(n) if i not in set(held)], held


@torch.no_grad()
def evaluate(model, data, cache: FeatureCache, positions: list[int], cfg: AdaptConfig) -> dict:
    """Mean losses over the tuples at ``positions`` (eval, no gradients) and the pooled pseudo-label
    error: ``pseudo_l1`` = mean |log pred - log label| at s0 over all their labelled pixels."""
    sums = {"loss": 0.0, "photometric": 0.0, "pseudo": 0.0, "smoothness": 0.0}
    err, count = 0.0, 0
    for pos in positions:
        t = data.tuples[pos]
        b = cache.batch(data, t)
        out = model(b)
        lab = t.pseudo_depth_b1hw
        ls = adaptation_losses(out, b, lab, cfg)
        for k in sums:
            sums[k] += float(ls[k])
        if lab is not None:
            q, n = pseudo_label_loss(out["log_depth_pred_s0_b1hw"].float(), lab.float().to(cache.device))
            err += float(q) * n
            count += n
    m = max(len(positions), 1)
    res = {k: v / m for k, v in sums.items()}
    res["pseudo_l1"] = err / count if count else None
    res["labelled_pixels"] = count
    return res


# ------------------------------------------------------------------------------------------ state
def _state_dict_of(params) -> dict:
    return {n: p.detach().clone() for n, p in params}


def _load_into(params, sd: dict) -> None:
    with torch.no_grad():
        for n, p in params:
            p.copy_(sd[n])


def _write_state(out: Path, state: dict) -> None:
    with atomic_path(out / STATE_FILE) as tmp:
        torch.save(state, tmp)


def read_state(out: Path) -> dict | None:
    """The checkpoint of an unfinished adaptation under ``out``, or None (absent or unreadable)."""
    p = Path(out) / STATE_FILE
    if not p.is_file():
        return None
    try:
        st = torch.load(p, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - a damaged file is as good as none
        return None
    return st if isinstance(st, dict) and st.get("version") == STATE_VERSION else None


def read_card(out: Path) -> dict | None:
    """The card of a complete adaptation under ``out`` (None when absent, unreadable or incomplete)."""
    p = Path(out) / CARD_FILE
    try:
        card = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return card if isinstance(card, dict) and card.get("complete") else None


def clean_outputs(out: Path) -> None:
    """Remove a previous adaptation's card, weights, checkpoint and leftovers of killed writes
    (the card first: a card on disk always describes the weights beside it)."""
    out = Path(out)
    (out / CARD_FILE).unlink(missing_ok=True)
    (out / WEIGHTS_FILE).unlink(missing_ok=True)
    (out / STATE_FILE).unlink(missing_ok=True)
    remove_leftovers(out)


def remove_leftovers(out: Path) -> None:
    if Path(out).is_dir():
        for p in Path(out).glob(".tmp-*"):
            p.unlink(missing_ok=True)


def _save_weights(model, out: Path, dtype: str, meta: dict) -> None:
    from monoprior.model import save_weights

    m = copy.deepcopy(model).cpu()
    if dtype == "float16":
        m = m.half()
    save_weights(m, out / WEIGHTS_FILE, extra_metadata=meta)


def _rounded(d: dict | None) -> dict | None:
    if d is None:
        return None
    return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in d.items()}


# ------------------------------------------------------------------------------------------ main
@dataclass
class AdaptResult:
    card: dict
    weights_path: Path
    resumed_from_step: int | None


def comparable_fingerprint(fp: dict | str | None) -> dict | None:
    """An adaptation's fingerprint (a dict, or its JSON as a checkpoint stores it) as two are compared: the
    base weights by their content alone (``PATH#SHA`` -> ``#SHA``), so the same file at another path (another
    checkout or install) is the same adaptation; stored fingerprints keep their form."""
    if isinstance(fp, str):
        try:
            fp = json.loads(fp)
        except ValueError:
            return None
    if not isinstance(fp, dict):
        return None
    w = fp.get("weights")
    return {**fp, "weights": "#" + w.rpartition("#")[2]} if isinstance(w, str) and "#" in w else dict(fp)


def adapt_model(model, data, cfg: AdaptConfig, out, fingerprint: dict, base: dict, started: float | None = None,
                resume: bool = False, device="cpu", progress: bool = False, step_hook=None) -> AdaptResult:
    """Adapt ``model`` (in place) to ``data`` and write OUT's weights and card (module docstring).

    ``fingerprint``: what the result depends on besides ``cfg`` (sequence, reader options, base
    weights, prior, tuples); a checkpoint with another fingerprint is discarded. ``base``: what the
    card records about the starting weights (e.g. ``{"weights": ..., "sha256": ...}``). ``started``:
    ``time.perf_counter()`` when the caller started (the budget counts from there). ``step_hook(step)``:
    called after every step (tests use it to simulate a kill)."""
    from tqdm import tqdm

    cfg.validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    remove_leftovers(out)
    started = time.perf_counter() if started is None else started
    device = torch.device(device)
    model = model.to(device).eval()
    if not data.tuples:
        raise InputError(None, "no keyframe tuple to adapt on")
    fp = {"adapt_config": cfg.fingerprint(), **finite_json(fingerprint), "tuples": [t.frame_id for t in data.tuples],
          "stride": int(data.stride)}

    state = read_state(out) if resume else None
    if state is not None and comparable_fingerprint(state.get("fingerprint")) != comparable_fingerprint(json.dumps(fp)):
        state = None  # another sequence, other weights or options: restart cleanly
    if state is None:
        clean_outputs(out)

    params = trained_parameters(model)
    init = _state_dict_of(params)
    cache = FeatureCache(model, data, device)
    train_pos, held_pos = split_tuples(len(data.tuples), cfg.holdout)
    probe = [train_pos[int(round(x))] for x in np.linspace(0, len(train_pos) - 1, min(cfg.probe_tuples, len(train_pos)))]
    probe = sorted(set(probe))
    opt = torch.optim.Adam([p for _, p in params], lr=cfg.lr)
    gen = torch.Generator().manual_seed(int(cfg.seed))

    te = time.perf_counter()
    if state is not None:  # a resumed run times one forward (its "before" figures come from the state)
        evaluate(model, data, cache, probe[:1], cfg)
    if state is None:
        before = evaluate(model, data, cache, probe, cfg)
        held_before = evaluate(model, data, cache, held_pos, cfg)["pseudo_l1"] if held_pos else None
        step, used_s, history = 0, 0.0, []
        best_err, best_step, best = held_before, 0, _state_dict_of(params)
        bad, order, epoch_pos, resumed_from = 0, [], 0, None
        stop_reason = None
    else:
        _load_into(params, state["weights"])
        init = state["init"]
        opt.load_state_dict(state["optimizer"])
        gen.set_state(state["generator"])
        before, held_before = json.loads(state["before"]), state["held_before"]
        step, history = int(state["step"]), json.loads(state["history"])
        best_err, best_step, best = state["best_err"], int(state["best_step"]), state["best"]
        bad, order, epoch_pos = int(state["bad"]), list(state["order"]), int(state["epoch_pos"])
        resumed_from, stop_reason = step, None
    used_before = float(state["used_s"]) if state is not None else 0.0  # seconds of the killed runs
    # one forward (with the losses) measured on the evaluations above: a step costs about 3 of them
    fwd_s = (time.perf_counter() - te) / max(1 if state is not None else len(probe) + len(held_pos), 1)
    init_params = [(n, init[n].to(device)) for n, _ in params]
    max_steps = int(math.ceil(cfg.max_epochs * max(len(train_pos), 1)))
    deadline = started + cfg.time_s - used_before
    step_s = 3.0 * fwd_s  # running estimate of one step
    eval_s = fwd_s * len(held_pos)  # of one held-out evaluation
    last_ckpt = time.perf_counter()

    def elapsed() -> float:
        return used_before + time.perf_counter() - started

    def save_state() -> None:
        _write_state(out, {"version": STATE_VERSION, "fingerprint": json.dumps(fp, sort_keys=True), "stride": int(data.stride),
                           "step": step,
                           "weights": _state_dict_of(params), "init": init, "best": best, "best_err": best_err,
                           "best_step": best_step, "bad": bad, "order": list(order), "epoch_pos": epoch_pos,
                           "optimizer": opt.state_dict(), "generator": gen.get_state(), "used_s": elapsed(),
                           "before": json.dumps(finite_json(before)), "held_before": held_before,
                           "history": json.dumps(finite_json(history))})

    bar = tqdm(total=max_steps, initial=step, desc="adapt", unit="step", disable=not progress, leave=False)
    try:
        while True:
            if not train_pos:
                stop_reason = "no training tuple"
                break
            if step >= max_steps:
                stop_reason = "max_epochs"
                break
            # the end needs a held-out and a probe evaluation and the writes: keep that in reserve
            reserve = fwd_s * len(probe) + eval_s + 2.0
            if time.perf_counter() + step_s + reserve > deadline:
                stop_reason = "time budget"
                break
            if epoch_pos >= len(order):
                order = [train_pos[i] for i in torch.randperm(len(train_pos), generator=gen).tolist()]
                epoch_pos = 0
            t = data.tuples[order[epoch_pos]]
            epoch_pos += 1
            t0 = time.perf_counter()
            mirrored = cfg.mirror_share > 0 and torch.rand((), generator=gen).item() < cfg.mirror_share
            total = adaptation_step(model, data, cache, t, params, init_params, opt, cfg, mirrored)
            step += 1
            dt = time.perf_counter() - t0
            step_s = dt if step == 1 else 0.9 * step_s + 0.1 * dt
            bar.update(1)
            bar.set_postfix(loss=f"{float(total.detach()):.4f}", held=f"{best_err:.4f}" if best_err is not None else "-", refresh=False)
            if held_pos and step % int(cfg.eval_every) == 0:
                te = time.perf_counter()
                err = evaluate(model, data, cache, held_pos, cfg)["pseudo_l1"]
                eval_s = time.perf_counter() - te
                history.append({"step": step, "held_out_pseudo_l1": err, "seconds": round(elapsed(), 2)})
                if err is not None and (best_err is None or err < best_err - cfg.min_improvement):
                    best_err, best_step, best, bad = err, step, _state_dict_of(params), 0
                else:
                    bad += 1
                if bad >= int(cfg.patience):
                    stop_reason = "early stopping (held-out pseudo-labels)"
                    break
            if time.perf_counter() - last_ckpt >= cfg.checkpoint_every_s:
                save_state()
                last_ckpt = time.perf_counter()
            if step_hook is not None:
                step_hook(step)
    finally:
        bar.close()

    if held_pos:
        if step % int(cfg.eval_every) != 0 and stop_reason != "early stopping (held-out pseudo-labels)":
            err = evaluate(model, data, cache, held_pos, cfg)["pseudo_l1"]
            history.append({"step": step, "held_out_pseudo_l1": err, "seconds": round(elapsed(), 2)})
            if err is not None and (best_err is None or err < best_err - cfg.min_improvement):
                best_err, best_step, best = err, step, _state_dict_of(params)
        if best_step and held_before and best_err is not None and best_err > (1.0 - cfg.min_gain) * held_before:
            stop_reason = (stop_reason or "stopped") + (f"; initial weights kept: held-out gain {100 * (1 - best_err / held_before):.0f} % "
                            f"< {100 * cfg.min_gain:.0f} %")
            best_err, best_step, best = held_before, 0, init
        _load_into(params, best)
    else:
        best_step = step  # nothing held out: the last weights
    after = evaluate(model, data, cache, probe, cfg)
    for p in model.parameters():
        p.requires_grad_(True)
    seconds = elapsed()
    card = {
        "format": "monoprior-adaptation-1", "complete": True,
        "base": base, "weights_file": WEIGHTS_FILE, "dtype": cfg.dtype,
        "steps": step, "chosen_step": best_step, "stop_reason": stop_reason, "seconds": round(seconds, 2),
        "budget_s": cfg.time_s, "seconds_preparing": round(float(getattr(data, "prepare_s", 0.0)), 2),
        "seconds_per_step": round(step_s, 4) if step_s else None,
        "resumed_from_step": resumed_from,
        "keyframes": int(getattr(data, "keyframes_total", len(data.tuples))), "tuples": len(data.tuples),
        "stride": int(data.stride), "training_tuples": len(train_pos), "held_out_tuples": len(held_pos),
        "held_out_frames": [data.tuples[p].frame_id for p in held_pos],
        "pseudo_labels": data.label_stats() if hasattr(data, "label_stats") else None,
        "losses_before": _rounded(before), "losses_after": _rounded(after), "probe_tuples": len(probe),
        "held_out_pseudo_l1_before": held_before, "held_out_pseudo_l1_after": best_err if held_pos else None,
        "history": history, "config": asdict(cfg), "fingerprint": fp,
    }
    meta = {"adapted_from": json.dumps(finite_json(base)), "adaptation_steps": str(step)}
    _save_weights(model, out, cfg.dtype, meta)
    from monoprior.evaluation.weights_registry import file_sha256

    card["sha256"] = file_sha256(out / WEIGHTS_FILE)
    write_json_atomic(out / CARD_FILE, finite_json(card))
    (out / STATE_FILE).unlink(missing_ok=True)
    return AdaptResult(card, out / WEIGHTS_FILE, resumed_from)


__all__ = ["AdaptConfig", "AdaptResult", "CARD_FILE", "DEFAULT_TIME_S", "FeatureCache", "STATE_FILE", "TRAINED_MODULES",
           "WEIGHTS_FILE", "adapt_model", "adaptation_losses", "adaptation_step", "clean_outputs", "evaluate", "read_card", "read_state",
           "split_tuples", "trained_parameters"]
