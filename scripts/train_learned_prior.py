#!/usr/bin/env python
"""Train the project's own monocular prior (``learned``: depth, confidence, normals, kappa) on the
training frames of configs/data_split.json, so the default model needs nothing outside the repository.

    python scripts/train_learned_prior.py [--steps 600] [--batch-size 4] [--max-time SECONDS]

Every frame of every training sequence (``data/train_sequences.txt``) with GT depth is a sample
(256x192, the lite model's input size); augmentation: SimpleRecon's colour jitter and a horizontal
flip (intrinsics flipped with it). Loss: :func:`monoprior.priors.learned.learned_prior_loss` (Laplace
NLL on log depth, von Mises-Fisher NLL on normals from the GT depth). AdamW with a step decay at 70 %
and 80 % of the steps. Resumable: ``OUT/state.pt`` (weights, optimiser, step) is written every
``--save-every`` steps and at the end; the run resumes from it. At the end (also when ``--max-time``
is spent, marked ``stopped_early``) ``OUT/learned_prior.safetensors`` (:meth:`LearnedPrior.save`) and ``OUT/summary.json`` (validation
AbsRel on the held-out sequences) are written.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

from monoprior.training import datasplit as ds  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SPLIT = REPO / ds.SPLIT_FILE


class FrameDataset:
    """(image_3hw, depth_1hw NaN-invalid, K_44) of every frame with depth in ``folders``."""

    def __init__(self, folders, width: int, height: int):
        import warnings

        from monoprior.io.readers import read_sequence

        self.width, self.height = width, height
        self.items = []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.seqs = [read_sequence(f, format="dvmvs") for f in folders]
        for si, s in enumerate(self.seqs):
            self.items += [(si, i) for i, r in enumerate(s.records) if r.depth_path is not None]

    def __len__(self):
        return len(self.items)

    def get(self, k: int):
        from monoprior.training.data import resample_depth

        si, i = self.items[k]
        fr, image, K = ds.frame_tensors(self.seqs[si], i, self.width, self.height)
        depth = resample_depth(fr.depth, fr.depth_K, K[:3, :3].numpy(), self.width, self.height)
        return image, depth, K.float()


def augment(image, depth, K, gen, width: int):
    import torch

    from monoprior.geometry import flip_intrinsics_horizontal
    from monoprior.training.augment import AugmentConfig, color_jitter

    image = color_jitter(image, AugmentConfig(), gen)
    if float(torch.rand((), generator=gen)) < 0.5:
        image, depth = image.flip(-1), depth.flip(-1)
        K = flip_intrinsics_horizontal(K, width)
    return image, depth, K


def batch_at(ds_, step: int, batch_size: int, seed: int, train: bool, width: int):
    """Batch ``step`` of the sample stream (a pure function of seed and step: exact resume)."""
    import torch

    n = len(ds_)
    ims, des, Ks = [], [], []
    for j in range(batch_size):
        q = step * batch_size + j
        p, i = divmod(q, n)
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed * 7919 + p))
        im, de, K = ds_.get(int(perm[i]))
        if train:
            im, de, K = augment(im, de, K, torch.Generator().manual_seed(seed * 1_000_003 + q), width)
        ims.append(im)
        des.append(de)
        Ks.append(K)
    return torch.stack(ims), torch.stack(des), torch.stack(Ks)


@__import__("torch").no_grad()
def validate(net, folders, width: int, height: int, every: int = 4) -> dict:
    """Frame-average depth metrics (SimpleRecon protocol at 256x192) on every ``every``-th frame."""
    from monoprior.evaluation.depth import DepthMetricsAccumulator

    net.eval()
    out = {}
    for f in folders:
        d = FrameDataset([f], width, height)
        acc = DepthMetricsAccumulator()
        for k in range(0, len(d), every):
            image, depth, K = d.get(k)
            pred = net(image[None], K[None])["depth_b1hw"][0, 0]
            acc.add_frame(pred, depth[0], f.name)
        out[f.name] = acc.frame_average()
    net.train()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-time", type=float, default=0.0, help="wall-clock budget (s) of this session; 0 = none")
    ap.add_argument("--save-every", type=int, default=50)
    ap.add_argument("--out", default=str(REPO / "runs" / "learned_prior"))
    ap.add_argument("--split", default=str(SPLIT))
    ap.add_argument("--data", default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-val", action="store_true")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import torch

    from monoprior.io.atomic import atomic_path, write_json_atomic
    from monoprior.priors.learned import LearnedDepthNormalNet, learned_prior_loss, save_learned_weights

    torch.set_num_threads(args.threads)
    split = ds.load_split(args.split)
    root = split.data_root(REPO, args.data)
    width, height = (int(v) for v in split.image_size)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    train = FrameDataset(split.train_folders(root), width, height)
    if not len(train):
        raise SystemExit(f"no training frames under {root}: run scripts/build_training_data.py first")

    torch.manual_seed(args.seed)
    net = LearnedDepthNormalNet()
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    milestones = [int(0.7 * args.steps), int(0.8 * args.steps)]
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones, 0.1)
    step, seconds = 0, 0.0
    state_path = out / "state.pt"
    if state_path.is_file():
        st = torch.load(state_path, map_location="cpu", weights_only=True)
        if st["steps"] != args.steps or st["batch_size"] != args.batch_size or st["seed"] != args.seed:
            raise SystemExit(f"{state_path} was written with other options (steps/batch/seed); use another --out")
        net.load_state_dict(st["net"])
        opt.load_state_dict(st["opt"])
        sched.load_state_dict(st["sched"])
        step, seconds = int(st["step"]), float(st["seconds"])
        print(f"resuming at step {step}", file=sys.stderr)

    def save_state():
        with atomic_path(state_path) as tmp:
            torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(), "step": step,
                        "seconds": seconds, "steps": args.steps, "batch_size": args.batch_size, "seed": args.seed}, tmp)

    net.train()
    t0 = time.monotonic()
    t_last = t0
    log = open(out / "log.csv", "a")
    nonfinite = 0
    while step < args.steps:
        image, depth, K = batch_at(train, step, args.batch_size, args.seed, True, width)
        o = net(image, K)
        losses = learned_prior_loss(o, depth, K)
        loss = losses["loss"]
        opt.zero_grad(set_to_none=True)
        if torch.isfinite(loss):
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
        else:
            nonfinite += 1
        sched.step()
        step += 1
        now = time.monotonic()
        seconds += now - t_last
        t_last = now
        log.write(f"{step},{float(loss):.5f},{float(losses['absrel']):.5f},{seconds:.1f}\n")
        if step % 10 == 0:
            log.flush()
            print(f"step {step}/{args.steps} loss {float(loss):.4f} absrel {float(losses['absrel']):.4f} "
                  f"({seconds / step:.2f} s/step)", file=sys.stderr)
        if step % args.save_every == 0:
            save_state()
        if args.max_time and now - t0 >= args.max_time and step < args.steps:
            print(f"time budget spent at step {step}: state and weights saved, run again to continue", file=sys.stderr)
            break
    log.close()
    save_state()
    weights = out / "learned_prior.safetensors"
    save_learned_weights(net, weights)
    summary = {"steps": step, "max_steps": args.steps, "stopped_early": step < args.steps, "batch_size": args.batch_size, "lr": args.lr, "seed": args.seed, "seconds": round(seconds, 1),
               "train_frames": len(train), "nonfinite_steps": nonfinite, "parameters": net.num_parameters,
               "weights": str(weights)}
    if not args.no_val:
        summary["val"] = validate(net, split.val_folders(root), width, height)
    write_json_atomic(out / "summary.json", summary)
    print(json.dumps(summary, indent=1, default=lambda v: None if isinstance(v, float) and not math.isfinite(v) else v))
    return 0


if __name__ == "__main__":
    sys.exit(main())
