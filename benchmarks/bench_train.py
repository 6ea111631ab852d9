"""Training throughput (tuples per second) of a model config on this machine.

Usage: ``python benchmarks/bench_train.py [--config lite] [--ablation FMV] [--batch-size 2]
[--steps 12] [--threads 1] [--device cpu] [--workers 0] [--json] [--save [DIR]]``.

Measures three things on synthetic tuples (monoprior.synthetic, rendered in memory at the config's
input size, learned prior cached before timing, so the frozen prior is not part of the figure):

* ``data``: tuples/s of the Dataset alone (read, resize, GT resampling, jitter + flip);
* ``step``: tuples/s of a bare training step (forward, all losses, backward, AdamW) on ready batches;
* ``fit``:  tuples/s of ``monoprior.training.fit`` through Lightning (data loading, logging, NaN
  guards, clipping, checkpointing off), timed from the 3rd to the last step.

Timings on a shared machine are noisy: the load average is printed with the table. ``--save`` also
writes the figures as the result file ``results/bench_train.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

from _save import add_save_option, save_benchmark


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="lite")
    ap.add_argument("--ablation", default="FMV")
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    add_save_option(ap, "bench_train")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))

    import lightning as L
    import torch

    torch.set_num_threads(args.threads)
    from monoprior.losses import compute_losses
    from monoprior.synthetic import SynthConfig, make_sequence, to_posed_sequence
    from monoprior.training.config import apply_overrides, train_config_from_dict
    from monoprior.training.run import build_datasets, fit

    tmp = tempfile.mkdtemp(prefix="bench_train_")
    cfg = train_config_from_dict({"model": {"preset": args.config, "ablation": args.ablation}})
    w, h = cfg.model.image_width, cfg.model.image_height
    prior = "learned" if cfg.model.prior_fusion else "none"
    cfg = apply_overrides(cfg, [
        ("data.batch_size", str(args.batch_size)), ("data.num_workers", str(args.workers)), ("data.prior", prior),
        ("data.prior_cache", f"{tmp}/prior"), ("data.val_fraction", "0"), ("optim.max_steps", str(args.steps)),
        ("trainer.out_dir", f"{tmp}/run"), ("trainer.checkpoint_every_steps", "0"), ("trainer.progress_bar", "false"),
        ("trainer.threads", str(args.threads)), ("trainer.accelerator", "gpu" if args.device.startswith("cuda") else "cpu"),
        ("trainer.log_every_steps", "1000"),
    ])
    t0 = time.perf_counter()
    seq = to_posed_sequence(make_sequence(0, 0, SynthConfig(width=w, height=h, frames=80)))
    t_render = time.perf_counter() - t0
    train, _ = build_datasets(cfg, [seq], [])
    train.fill_prior_cache()

    # data
    n_data = 2 * args.batch_size * 3
    t0 = time.perf_counter()
    samples = [train[(i % len(train), i)] for i in range(n_data)]
    data_tps = n_data / (time.perf_counter() - t0)

    # bare step
    from monoprior.model import MPFModel

    dev = torch.device(args.device)
    L.seed_everything(0, verbose=False)
    model = MPFModel(cfg.model).to(dev).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-4)
    batches = [torch.utils.data.default_collate(samples[i:i + args.batch_size]) for i in range(0, n_data, args.batch_size)]
    times = []
    for k in range(max(4, args.steps // 2)):
        b = {kk: (v.to(dev) if torch.is_tensor(v) else v) for kk, v in batches[k % len(batches)].items()}
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        loss = compute_losses(model(b), b, cfg.loss)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    step_s = statistics.median(times[2:])
    step_tps = args.batch_size / step_s

    # fit through Lightning
    stamps = []

    class Stamp(L.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            stamps.append(time.perf_counter())

    fit(cfg, sequences=[seq], val_sequences=[], quiet=True, extra_callbacks=[Stamp()])
    fit_tps = (len(stamps) - 3) * args.batch_size / (stamps[-1] - stamps[2]) if len(stamps) > 3 else float("nan")

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    res = {
        "config": args.config, "ablation": args.ablation, "input": f"{w}x{h}", "batch_size": args.batch_size,
        "threads": args.threads, "device": args.device, "workers": args.workers,
        "data_tuples_per_s": round(data_tps, 3), "step_tuples_per_s": round(step_tps, 3),
        "step_s": round(step_s, 3), "fit_tuples_per_s": round(fit_tps, 3), "load_avg_1min": round(load, 2),
        "render_s": round(t_render, 2), "torch": torch.__version__,
    }
    if args.json:
        print(json.dumps(res))
        save_benchmark(args, res)
        return 0
    print(f"training throughput: {args.config} / {args.ablation}, input {w}x{h}, batch {args.batch_size}, "
          f"{args.threads} thread(s), {args.device}, {args.workers} workers (load avg {load:.2f})")
    print("| stage | tuples/s | notes |")
    print("|---|---|---|")
    print(f"| data (Dataset only) | {data_tps:.2f} | read, resize, GT resample, jitter + flip |")
    print(f"| training step | {step_tps:.2f} | {step_s:.2f} s per step: forward + losses + backward + AdamW |")
    print(f"| fit (Lightning) | {fit_tps:.2f} | end to end, steps 3..{args.steps} |")
    save_benchmark(args, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
