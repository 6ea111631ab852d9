"""``monoprior run`` end to end against the network + prior alone (issue 15.3): is the run as fast as its model?

Usage::

    python benchmarks/bench_pipeline.py --sequence ../shared/data/icl_nuim/living_room_traj2 \\
        --sequence ../shared/data/tum/rgbd_dataset_freiburg1_xyz --weights mpf-lite-fastdepth \\
        --prior-weights ../shared/models/fast_depth_224.tflite --threads 2 [--max-frames N] [--compare serial] \\
        [--save [DIR]]

For each sequence, back to back in fresh processes: ``monoprior benchmark --weights W`` (the same
architecture and prior, synthetic inputs, median per keyframe), then the run, then the benchmark
again. Prints, per sequence, the run's median seconds per predicted frame in its main loop (the
interval between frames leaving it: reading the frames in between, the network and any wait for
the background sinks), the benchmark's network + prior (mean of the two brackets), their ratio
(target <= 1.3); the run's whole wall time over the frames it predicted (start-up, mesh and report
included) and its ratio; the run's own network + prior seconds (the
critical-path prior + matching features + model of the same run: a ratio immune to load changes
between processes) and the per-stage table: critical path (main-loop wall time per frame; sums to
the loop's wall time), work wall (time spent in that stage in any thread) and work CPU (that
thread's CPU seconds: what a background stage costs the cores the network shares).
``--compare serial`` also runs the serial reference path (every stage in the main thread) and
checks that it writes the same bytes. On a shared machine the absolute numbers
move with the load (printed); compare the ratios. ``--save`` also writes the figures as the result
file ``results/bench_pipeline.json``.
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _save import add_save_option, save_benchmark


def _child(args) -> int:
    import warnings

    import torch

    torch.set_num_threads(args.threads)
    from monoprior.pipeline import RunConfig, run_job

    warnings.simplefilter("ignore")
    t = time.perf_counter()
    s = run_job(RunConfig.from_options(args.sequence[0], args.out, model="mpf", weights=args.weights, prior=args.prior,
                                       prior_weights=args.prior_weights, max_frames=args.max_frames, progress=False,
                                       threads=args.threads, serial=args.child_mode == "serial",
                                       flip=False))  # one network pass: what `monoprior benchmark` times
    wall = time.perf_counter() - t
    summ = json.loads((Path(args.out) / "frames.json").read_text())["summary"]
    print(json.dumps({"read": s.frames_read, "predicted": s.frames_predicted, "wall": wall, "critical": summ["critical_path_s"],
                      "work": summ["work_s"], "cpu": summ.get("cpu_s", {}), "median": summ.get("frame_interval_median_s"),
                      "startup": summ.get("startup_s"), "serial": summ.get("serial"), "abs_rel": ((s.metrics or {}).get("depth", {}).get("prediction") or {}).get("abs_rel")}))
    return 0


def _benchmark(args) -> dict:
    cmd = [sys.executable, "-m", "monoprior", "benchmark", "--json", "--threads", str(args.threads), "--repeats",
           str(args.repeats), "--weights", args.weights]
    if args.prior_weights:
        cmd += ["--prior-weights", args.prior_weights]
    r = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


def _run(args, seq: str, out: Path, mode: str) -> dict:
    cmd = [sys.executable, __file__, "--child", "--sequence", seq, "--out", str(out), "--threads", str(args.threads),
           "--weights", args.weights]
    for flag, v in (("--prior", args.prior), ("--prior-weights", args.prior_weights), ("--max-frames", args.max_frames)):
        if v is not None:
            cmd += [flag, str(v)]
    cmd += ["--child-mode", mode]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(r.stderr[-3000:])
    return json.loads(r.stdout.strip().splitlines()[-1])


def _same_files(a: Path, b: Path) -> bool:
    names = [p.relative_to(a) for p in sorted(a.rglob("*")) if p.is_file() and p.suffix in (".png", ".ply")]
    return bool(names) and all(filecmp.cmp(a / n, b / n, shallow=False) for n in names)


def _table(r: dict) -> str:
    stages = list(r["critical"]) + [k for k in r["work"] if k not in r["critical"]]
    cpu = r.get("cpu", {})
    lines = ["| stage | critical path s/frame | work wall s/frame | work CPU s/frame |", "|---|---|---|---|"]
    lines += [f"| {k} | {r['critical'].get(k, 0.0):.3f} | {r['work'].get(k, 0.0):.3f} | "
              f"{f'{cpu[k]:.3f}' if k in cpu else ''} |" for k in stages]
    lines.append(f"| total | {sum(r['critical'].values()):.3f} | | {sum(cpu.values()):.3f} (background) |")
    return "\n".join(lines)


def _stages(r: dict) -> list[dict]:
    cpu = r.get("cpu", {})
    stages = list(r["critical"]) + [k for k in r["work"] if k not in r["critical"]]
    return [{"stage": k, "critical_path_s_per_frame": r["critical"].get(k, 0.0), "work_wall_s_per_frame": r["work"].get(k, 0.0),
             "work_cpu_s_per_frame": cpu.get(k)} for k in stages]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", action="append", required=True)
    ap.add_argument("--weights", default="mpf-lite-fastdepth")
    ap.add_argument("--prior", default=None)
    ap.add_argument("--prior-weights", default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=7, help="benchmark repeats (median)")
    ap.add_argument("--compare", default="", help="also run these stage modes (comma-separated; serial: every stage in "
                    "the main thread) and check that they write the same bytes")
    ap.add_argument("--keep", default=None, help="keep the outputs under this folder")
    add_save_option(ap, "bench_pipeline")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--child-mode", default="threaded", choices=("threaded", "serial"), help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if any(m not in ("serial",) for m in args.compare.split(",") if m):
        ap.error(f"--compare takes 'serial', got {args.compare!r}")
    if args.child:
        return _child(args)
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    tmp = tempfile.TemporaryDirectory() if args.keep is None else None
    root = Path(args.keep or tmp.name)
    rows = []
    for k, seq in enumerate(args.sequence):
        load0 = os.getloadavg()[0]
        b0 = _benchmark(args)
        r = _run(args, seq, root / f"run_{k}", "threaded")
        b1 = _benchmark(args)
        bench = (b0["latency_s"]["total"] + b1["latency_s"]["total"]) / 2
        per = r["wall"] / max(r["predicted"], 1)
        own = sum(r["critical"].get(s, 0.0) for s in ("prior", "matching_features", "model"))
        print(f"\n## {seq} ({r['read']} frames read, {r['predicted']} predicted; {args.weights}, {args.threads} threads, "
              f"stages {'serial' if r['serial'] else 'in background threads'}; "
              f"load average {load0:.1f} -> {os.getloadavg()[0]:.1f})\n")
        med = r["median"]
        print(f"run, median seconds per predicted frame in its main loop: {med:.3f}; benchmark network + prior: "
              f"{b0['latency_s']['total']:.3f} / {b1['latency_s']['total']:.3f} s (before / after) -> ratio {med / bench:.2f} "
              f"(target <= 1.3)")
        print(f"run end to end, whole wall time (start-up {r['startup']:.1f} s, mesh and report included) over the frames "
              f"predicted: {per:.3f} s -> ratio {per / bench:.2f}")
        print(f"the run's own network + prior (critical path): {own:.3f} s -> end to end / own {per / max(own, 1e-9):.2f}; "
              f"AbsRel {r['abs_rel']}")
        print()
        print(_table(r))
        row = {"sequence": seq, "frames_read": r["read"], "frames_predicted": r["predicted"], "serial": r["serial"],
               "load_before": load0, "load_after": os.getloadavg()[0],
               "run_median_s_per_frame": med, "benchmark_before_s": b0["latency_s"]["total"],
               "benchmark_after_s": b1["latency_s"]["total"], "benchmark_mean_s": bench, "median_ratio": med / bench,
               "target_median_ratio_max": 1.3, "startup_s": r["startup"], "run_wall_s": r["wall"],
               "whole_wall_s_per_frame": per, "whole_wall_ratio": per / bench, "own_network_prior_s": own,
               "whole_over_own_ratio": per / max(own, 1e-9), "abs_rel": r["abs_rel"], "stages": _stages(r), "compare": []}
        rows.append(row)
        for mode in [m for m in args.compare.split(",") if m]:
            s = _run(args, seq, root / f"{mode}_{k}", mode)
            same = _same_files(root / f"run_{k}", root / f"{mode}_{k}")
            print(f"\n{mode}: median {s['median']:.3f} s per predicted frame in the loop ({s['median'] / r['median']:.2f} x "
                  f"threaded), whole run {s['wall'] / max(s['predicted'], 1):.3f} s ({s['wall'] / max(r['wall'], 1e-9):.2f} x); "
                  f"files identical: {same}")
            print()
            print(_table(s))
            row["compare"].append({"mode": mode, "run_median_s_per_frame": s["median"],
                                   "median_over_threaded_ratio": s["median"] / r["median"],
                                   "whole_wall_s_per_frame": s["wall"] / max(s["predicted"], 1),
                                   "wall_over_threaded_ratio": s["wall"] / max(r["wall"], 1e-9), "files_identical": same,
                                   "stages": _stages(s)})
    save_benchmark(args, {"rows": rows}, drop=("child", "child_mode", "out"))
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
