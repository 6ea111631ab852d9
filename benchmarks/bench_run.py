"""End-to-end ``monoprior run`` throughput and peak memory on synthetic sequences (or any sequence).

Usage::

    python benchmarks/bench_run.py [--lengths 40,100] [--frames keyframes|all] [--threads 1]
                                   [--config lite] [--prior none] [--prior-weights PATH]
                                   [--sequence PATH] [--max-frames N] [--no-fuse] [--keep DIR]

Each configuration runs in a fresh subprocess (so peak RSS is that run's alone). Synthetic sequences
(256x192, a walk in a furnished room, seed 0) are rendered to a temporary folder first; that time is
not counted. Prints a Markdown table: frames read and predicted, wall time, frames/s (all frames fed)
and seconds per predicted frame, the per-stage seconds per predicted frame on the critical path (main-loop wall time), and peak RSS.
The weights are untrained (random init): speed and memory do not depend on the weights' values.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STAGES = ("load", "prepare", "matching_features", "prior", "model", "sinks (waiting)", "finish")  # critical path


def _child(args) -> int:
    import resource
    import warnings

    import torch

    torch.set_num_threads(args.threads)
    from monoprior.pipeline import RunConfig, run_job

    warnings.simplefilter("ignore")
    t = time.perf_counter()
    s = run_job(RunConfig.from_options(args.sequence, args.out, model="mpf", preset=args.config, prior=args.prior,
                                       prior_weights=args.prior_weights, frames=args.frames, fuse=not args.no_fuse,
                                       max_frames=args.max_frames, progress=False, device=args.device,
                                       flip=False))  # one network pass (bench_flip.py times the flip average)
    wall = time.perf_counter() - t
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB -> MiB on Linux
    print(json.dumps({"read": s.frames_read, "predicted": s.frames_predicted, "wall": wall, "timings": s.timings,
                      "rss_mib": rss}))
    return 0


def _synthetic(n: int, root: Path) -> Path:
    from monoprior.synthetic import SynthConfig, make_sequence, write_sequence

    out = root / f"synth_{n}"
    if (out / "poses.txt").is_file() and len(list((out / "images").glob("*.png"))) == n:
        return out  # rendered by an earlier --keep run
    cfg = SynthConfig(width=256, height=192, frames=n, write_normals=False, write_mesh=False)
    return write_sequence(make_sequence(0, 0, cfg), out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lengths", default="40,100", help="synthetic sequence lengths (comma-separated)")
    ap.add_argument("--sequence", default=None, help="benchmark this sequence instead of synthetic ones")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--frames", default="keyframes", choices=("keyframes", "all"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--config", default="lite")
    ap.add_argument("--prior", default=None)
    ap.add_argument("--prior-weights", default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--no-fuse", action="store_true")
    ap.add_argument("--keep", default=None, help="keep sequences and outputs under this folder")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return _child(args)

    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    tmp = tempfile.TemporaryDirectory() if args.keep is None else None
    root = Path(args.keep or tmp.name)
    root.mkdir(parents=True, exist_ok=True)
    jobs = []
    if args.sequence:
        jobs.append((Path(args.sequence).name, args.sequence))
    else:
        for n in (int(v) for v in args.lengths.split(",")):
            t = time.perf_counter()
            jobs.append((f"synthetic {n}", str(_synthetic(n, root))))
            print(f"rendered synthetic {n} frames in {time.perf_counter() - t:.1f} s", file=sys.stderr)
    rows = []
    for name, path in jobs:
        out = root / f"out_{len(rows)}"
        cmd = [sys.executable, __file__, "--child", "--sequence", path, "--out", str(out), "--frames", args.frames,
               "--threads", str(args.threads), "--config", args.config, "--device", args.device]
        for flag, v in (("--prior", args.prior), ("--prior-weights", args.prior_weights), ("--max-frames", args.max_frames)):
            if v is not None:
                cmd += [flag, str(v)]
        if args.no_fuse:
            cmd.append("--no-fuse")
        r = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": str(args.threads)})
        if r.returncode != 0:
            print(r.stderr[-3000:], file=sys.stderr)
            return r.returncode
        res = json.loads(r.stdout.strip().splitlines()[-1])
        rows.append((name, res))
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    print(f"\n`monoprior run` throughput ({args.config}, {args.frames}, {args.threads} thread(s), device {args.device}, "
          f"prior {args.prior or 'none'}, fuse {not args.no_fuse}; 1-min load average {load:.1f})\n")
    head = ["sequence", "frames", "predicted", "wall s", "frames/s", "s/predicted"] + list(STAGES) + ["peak RSS MiB"]
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join(["---"] * len(head)) + "|")
    for name, r in rows:
        t = r["timings"]
        per_pred = sum(t.values())
        cells = [name, str(r["read"]), str(r["predicted"]), f"{r['wall']:.1f}", f"{r['read'] / max(r['wall'], 1e-9):.2f}",
                 f"{per_pred:.3f}"] + [f"{t.get(k, 0.0):.3f}" for k in STAGES] + [f"{r['rss_mib']:.0f}"]
        print("| " + " | ".join(cells) + " |")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
