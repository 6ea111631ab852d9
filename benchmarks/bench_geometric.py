"""Geometric estimator and the hybrid vs the lite network: seconds per keyframe, timed in one run.

Usage: ``python benchmarks/bench_geometric.py [--threads 2[,1]] [--repeats 9] [--ablation F]
[--prior-weights ../shared/models/fast_depth_224.tflite] [--save [DIR]]``.

Runs ``monoprior benchmark --model geometric --compare --json`` in a child process with the given
threads: the geometric estimator and the lite network (ablation ``F``, the shipped row) are timed
keyframe by keyframe in turn, with the hybrid of both (``run``'s default estimator; interleaved,
online: cached source features), so a changing load on a
shared machine hits both alike, and the script prints a Markdown table with the ratio. Target (issue
12): geometric <= 2x the lite network per keyframe. The load average before and after is printed.
``--threads 2,1`` runs one child per thread count, one after the other. ``--save`` also writes the
tables as the result file ``results/bench_geometric.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from _save import add_save_option, save_benchmark


def run_threads(threads: int, args) -> dict:
    cmd = [sys.executable, "-m", "monoprior", "benchmark", "--config", "lite", "--ablation", args.ablation, "--model", "geometric",
           "--compare", "--json", "--threads", str(threads), "--repeats", str(args.repeats), "--device", args.device]
    if args.prior_weights:
        cmd += ["--prior-weights", args.prior_weights]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    load0 = os.getloadavg()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    load1 = os.getloadavg()
    if out.returncode != 0:
        raise SystemExit(f"benchmark failed:\n{out.stderr}")
    res = json.loads(out.stdout.strip().splitlines()[-1])
    geo, net, ratio = res["geometric"], res["network"], res["ratio_geometric_over_network"]
    print(f"device {res['device']}, {res['threads']} threads, median of {res['repeats']} interleaved keyframes; "
          f"load average {load0[0]:.2f} before, {load1[0]:.2f} after")
    print(f"prior: {net['prior']}\n")
    print("| estimator | model s/keyframe | prior s | total s/keyframe | main sections (s) |")
    print("|---|---|---|---|---|")
    rows = []
    hyb = res.get("hybrid")
    timed = [(f"geometric ({geo['config']})", geo), (f"lite {net['ablation']} network", net)]
    if hyb:
        timed.append((f"hybrid (plane sweep + lite {net['ablation']} network)", hyb))
    if res.get("hybrid_far"):  # --estimator.hybrid.far-weights auto: the hybrid with a far-range network (a second lite network)
        timed.append((f"hybrid + far-range network (--estimator.hybrid.far-weights auto: a second lite {net['ablation']} network, "
                      "planes to 10 m)", res["hybrid_far"]))
    for name, r in timed:
        lat = r["latency_s"]
        secs = ", ".join(f"{k} {v:.3f}" for k, v in r["sections_s"].items() if v > 0.002)
        print(f"| {name} | {lat['model']:.3f} | {lat['prior']:.3f} | {lat['total']:.3f} | {secs} |")
        rows.append({"estimator": name, "model_s": lat["model"], "prior_s": lat["prior"], "total_s": lat["total"],
                     "sections_s": {k: v for k, v in r["sections_s"].items() if v > 0.002}})
    ok = ratio["model"] <= 2.0
    print(f"| **geometric / network** | **{ratio['model']:.2f}** | | **{ratio['total']:.2f}** | target <= 2.00: "
          f"{'met' if ok else 'MISSED'} |")
    hr = res.get("ratio_hybrid_over_network")
    if hr:
        print(f"| **hybrid / network** | **{hr['model']:.2f}** | | **{hr['total']:.2f}** | |")
    hf = res.get("ratio_hybrid_far_over_network")
    if hf:
        print(f"| **hybrid + far / network** | **{hf['model']:.2f}** | | **{hf['total']:.2f}** | |")
    return {"hybrid_model_ratio": hr["model"] if hr else None, "hybrid_total_ratio": hr["total"] if hr else None,
            "hybrid_far_model_ratio": hf["model"] if hf else None, "hybrid_far_total_ratio": hf["total"] if hf else None,
            "threads": res["threads"], "repeats": res["repeats"], "device": res["device"], "prior": net["prior"],
            "load_before": load0[0], "load_after": load1[0], "estimators": rows,
            "model_ratio": ratio["model"], "total_ratio": ratio["total"], "target_model_ratio_max": 2.0, "target_met": ok}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", default="2", help="torch threads, or a comma-separated list run one after the other (2,1)")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--ablation", default="F", help="the network's Table 6 row (default F, the shipped weights' row)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--prior-weights", default=None, help="FastDepth .tflite (default: a stand-in of its cost)")
    add_save_option(ap, "bench_geometric")
    args = ap.parse_args(argv)
    try:
        threads = [int(t) for t in str(args.threads).split(",")]
    except ValueError:
        ap.error(f"--threads takes integers separated by commas, got {args.threads!r}")
    rows = []
    for k, t in enumerate(threads):
        if k:
            print()
        rows.append(run_threads(t, args))
    save_benchmark(args, {"rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
