"""MPF network latency and memory per keyframe: a table over configs x Table 6 ablations.

Usage: ``python benchmarks/bench_model.py [--configs lite,paper] [--ablations base,F,FM,FMV]
[--threads 2] [--repeats 5] [--device cpu] [--prior-weights ../shared/models/fast_depth_224.tflite] [--interleaved]
[--save [DIR]]``.
Each cell runs ``monoprior benchmark --json`` in its own process (clean peak-memory figures) and the
script prints a Markdown table with the targets of issue 4: lite FMV <= 0.35 s per keyframe
(prior included), FMV / base latency <= 1.25, paper peak memory <= 3 GB. Timings on a shared
machine are noisy: the load average before and after is printed; take the median of several runs.
``--save`` also writes the table as the result file ``results/bench_model.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from _save import add_save_option, save_benchmark


def run_cell(cfg, ablation, args) -> dict:
    cmd = [sys.executable, "-m", "monoprior", "benchmark", "--config", cfg, "--ablation", ablation, "--json",
           "--threads", str(args.threads), "--repeats", str(args.repeats), "--device", args.device]
    if args.prior_weights:
        cmd += ["--prior-weights", args.prior_weights]
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if out.returncode != 0:
        raise SystemExit(f"benchmark failed for {cfg}/{ablation}:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _rows(rows: list[dict]) -> list[dict]:
    """The table's rows for a result file: seconds per keyframe (medians) and the ratios to the config's base."""
    base = {r["config"]: r for r in rows if r["ablation"] == "base"}
    out = []
    for r in rows:
        lat, b = r["latency_s"], base.get(r["config"])
        row = {"config": r["config"], "ablation": r["ablation"], "prior": r["prior"], "prior_s": lat["prior"],
               "cost_volume_fusion_s": lat["cost_volume_fusion"], "rest_s": lat["rest"], "model_s": lat["model"],
               "total_s": lat["total"], "cpu_s": r["cpu_time_s"],
               "total_over_base_ratio": lat["total"] / b["latency_s"]["total"] if b else None,
               "model_over_base_ratio": lat["model"] / b["latency_s"]["model"] if b else None,
               "cpu_over_base_ratio": r["cpu_time_s"] / b["cpu_time_s"] if b else None}
        if "image_size" in r:
            row.update(image_size=r["image_size"], depth_planes=r["num_depth_planes"], peak_mib=r["peak_memory_mb"])
        out.append(row)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default="lite,paper")
    ap.add_argument("--ablations", default="base,F,FM,FMV")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--prior-weights", default=None)
    ap.add_argument("--json-out", default=None, help="also write all results to this JSON file")
    ap.add_argument("--interleaved", action="store_true",
                    help="time the ablations of each config round-robin in one process (fair ratios on a loaded machine; no memory column)")
    add_save_option(ap, "bench_model")
    args = ap.parse_args(argv)
    if args.interleaved:
        return interleaved(args)
    load0 = os.getloadavg()
    rows = []
    for cfg in args.configs.split(","):
        for ab in args.ablations.split(","):
            rows.append(run_cell(cfg, ab, args))
    load1 = os.getloadavg()
    base = {r["config"]: r["latency_s"] for r in rows if r["ablation"] == "base"}
    print(f"device {args.device}, {args.threads} threads, median of {args.repeats}; load average before {load0[0]:.2f}, after {load1[0]:.2f}")
    print(f"prior: {next((r['prior'] for r in rows if r['ablation'] != 'base'), 'none')}")
    print()
    print("| config | ablation | prior s | cost volume + fusion s | rest s | total s | CPU s | total / base | model / base | peak MB |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        lat = r["latency_s"]
        b = base.get(r["config"])
        ratio = f"{lat['total'] / b['total']:.2f}" if b else "-"
        mratio = f"{lat['model'] / b['model']:.2f}" if b else "-"
        print(f"| {r['config']} {r['image_size'][0]}x{r['image_size'][1]} D{r['num_depth_planes']} | {r['ablation']} | {lat['prior']:.3f} | "
              f"{lat['cost_volume_fusion']:.3f} | {lat['rest']:.3f} | {lat['total']:.3f} | {r['cpu_time_s']:.3f} | {ratio} | {mratio} | {r['peak_memory_mb']:.0f} |")
    print()
    print("targets: lite FMV total <= 0.35 s; FMV / base <= 1.25; paper peak memory <= 3072 MB")
    print("total / base includes the prior (base has none); model / base compares the networks alone. CPU s: process CPU time")
    save_benchmark(args, {"mode": "one process per cell", "load_before": load0[0], "load_after": load1[0],
                          "rows": _rows(rows)})
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump({"load_before": load0, "load_after": load1, "rows": rows}, f, indent=2)
    return 0


def interleaved(args) -> int:
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import torch

    torch.set_num_threads(args.threads)
    from monoprior.model import get_config, with_ablation
    from monoprior.evaluation.benchmark import interleaved_latency

    load0 = os.getloadavg()
    rows = []
    for name in args.configs.split(","):
        cfgs = [with_ablation(get_config(name), ab) for ab in args.ablations.split(",")]
        rows += interleaved_latency(cfgs, args.device, repeats=args.repeats, prior_weights=args.prior_weights)
    load1 = os.getloadavg()
    print(f"interleaved (round-robin in one process): device {args.device}, {args.threads} threads, median of {args.repeats}; "
          f"load average before {load0[0]:.2f}, after {load1[0]:.2f}")
    print(f"prior: {next((r['prior'] for r in rows if r['ablation'] != 'base'), 'none')}")
    print()
    print("| config | ablation | prior s | cost volume + fusion s | rest s | total s | CPU s | total / base | CPU / base |")
    print("|---|---|---|---|---|---|---|---|---|")
    base = {r["config"]: r for r in rows if r["ablation"] == "base"}
    for r in rows:
        lat, b = r["latency_s"], base.get(r["config"])
        ratio = f"{lat['total'] / b['latency_s']['total']:.2f}" if b else "-"
        cratio = f"{r['cpu_time_s'] / b['cpu_time_s']:.2f}" if b else "-"
        print(f"| {r['config']} | {r['ablation']} | {lat['prior']:.3f} | {lat['cost_volume_fusion']:.3f} | {lat['rest']:.3f} | "
              f"{lat['total']:.3f} | {r['cpu_time_s']:.3f} | {ratio} | {cratio} |")
    save_benchmark(args, {"mode": "interleaved", "load_before": load0[0], "load_after": load1[0], "rows": _rows(rows)})
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump({"load_before": load0, "load_after": load1, "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
