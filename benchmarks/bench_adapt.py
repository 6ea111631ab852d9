"""Where the test-time adaptation's time goes (``monoprior run``'s default, ``monoprior adapt``): the
preparation (keyframe tuples, the plane sweep's pseudo-labels, the frozen encoders' features) and
one training step, split into the network's forward pass, the self-supervised losses, the backward
pass and the optimiser, on one sequence with the shipped default weights.

Usage: ``python benchmarks/bench_adapt.py [--sequence PATH] [--max-frames 60] [--steps 20] [--threads 1]
[--save [DIR]]``. Default sequence: the built-in synthetic sample (rendered to a temporary folder, not
counted). The steps are the adaptation's own (``monoprior.training.adapt.adaptation_step``: tuples in a seeded
order, every other one mirrored as with run's default flip average, the losses and the pull towards the
initial weights, gradient clipping, Adam); the table gives each
part's median seconds per step after two warm-up steps, and the preparation's seconds per tuple. The
budget of ``--adapt-time`` is spent on these: more steps per second is more adaptation within it.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from _save import add_save_option, add_sequence_options, save_benchmark, sequence_or_sample


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_sequence_options(ap)
    ap.add_argument("--steps", type=int, default=20)
    add_save_option(ap, "bench_adapt")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import statistics
    import warnings

    import torch

    torch.set_num_threads(args.threads)
    from monoprior.pipeline import RunConfig
    from monoprior.pipeline.adapt_data import gather_tuples, prepare_tuples, pseudo_label_filter_config
    from monoprior.pipeline.job import load_models, open_sequence
    from monoprior.pipeline.workers import tune_allocator
    from monoprior.training.adapt import AdaptConfig, FeatureCache, adaptation_step, trained_parameters

    tune_allocator()  # as run_job and run_adaptation do (prepare_process)
    tmp = tempfile.TemporaryDirectory(prefix="bench-adapt-")
    seq_path = sequence_or_sample(args.sequence, tmp.name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cfg = RunConfig.from_options(seq_path, str(Path(tmp.name) / "out"), model="mpf", max_frames=args.max_frames,
                                     threads=args.threads, progress=False)
        seq, _ = open_sequence(cfg)
        m = load_models(cfg, "cpu", seq)
    model, mcfg = m.model, m.model.cfg
    model.flip_average = False
    acfg = AdaptConfig()
    t = time.perf_counter()
    data = gather_tuples(seq, mcfg.image_width, mcfg.image_height, mcfg.num_sources)
    gather_s = time.perf_counter() - t
    if not data.tuples:
        raise SystemExit(f"bench_adapt: {seq_path} gives no keyframe tuple")
    t = time.perf_counter()
    from monoprior.model.geometric import GeometricConfig
    from monoprior.model.hybrid import hybrid_geometric_config

    prepare_tuples(data, m.prior, "cpu", geometric_cfg=hybrid_geometric_config(mcfg, GeometricConfig()),
                   filter_cfg=pseudo_label_filter_config())
    prepare_s = time.perf_counter() - t
    model.eval()
    params = trained_parameters(model)
    t = time.perf_counter()
    cache = FeatureCache(model, data, "cpu")
    features_s = time.perf_counter() - t
    init_params = [(n, p.detach().clone()) for n, p in params]
    opt = torch.optim.Adam([p for _, p in params], lr=acfg.lr)
    gen = torch.Generator().manual_seed(0)
    parts = {"forward": [], "losses": [], "backward": [], "optimiser": []}
    warmup = 2  # a plain and a mirrored step
    for k in range(args.steps + warmup):
        tup = data.tuples[int(torch.randint(len(data.tuples), (), generator=gen))]
        mirrored = k % 2 == 1  # run's default (the flip average) adapts half its steps on mirror images
        seconds: dict = {}
        adaptation_step(model, data, cache, tup, params, init_params, opt, acfg, mirrored, seconds=seconds)
        if k >= warmup:  # (a tuple's first mirrored step also computes its mirrored features, once)
            for name in parts:
                parts[name].append(seconds[name])
    med = {name: statistics.median(v) for name, v in parts.items()}
    step = sum(med.values())
    n = len(data.tuples)
    print(f"| adaptation, {n} keyframe tuples, {args.threads} thread(s) | seconds | share of a step |")
    print("|---|---|---|")
    print(f"| preparation: tuples, per tuple | {gather_s / n:.3f} | |")
    print(f"| preparation: pseudo-labels (plane sweep, consistency filter), per tuple | {prepare_s / n:.3f} | |")
    print(f"| preparation: frozen encoders' features, per tuple | {features_s / n:.3f} | |")
    for name, v in med.items():
        print(f"| step: {name} | {v:.3f} | {100 * v / step:.0f} % |")
    print(f"| one step | {step:.3f} | 100 % |")
    print(f"\nmedian of {args.steps} steps after {warmup} warm-up steps; {step and 1 / step:.2f} steps per second")
    save_benchmark(args, {"tuples": n, "per_tuple": {"gather": gather_s / n, "pseudo_labels": prepare_s / n, "features": features_s / n},
                          "step": {**med, "total": step}})
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
