"""``make bench``: every benchmark of benchmarks/ once, in its short setting, one after another.

Usage: ``python benchmarks/run_all.py [--only model,fusion,...] [--threads 2] [--prior-weights PATH]``.
Each script runs in its own process and prints its own table; this script prints a heading before
each, and at the end which ones failed (exit status 1 if any did). Timings on a shared machine are
noisy: compare ratios measured in one run, not absolute figures across runs or machines.
The long settings (more frames, both model presets, memory against sequence length) are in each
script's own ``--help``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEFAULT_PRIOR = HERE.parent.parent / "shared" / "models" / "fast_depth_224.tflite"
ICL = HERE.parent.parent / "shared" / "data" / "icl_nuim" / "living_room_traj2"


def _open3d_importable() -> bool:
    from monoprior.io.optional import MissingDependency, import_open3d

    try:
        import_open3d()
    except MissingDependency as e:
        print(f"(open3d fusion backend left out: {e})")
        return False
    return True


def suites(args) -> dict[str, list[str]]:
    prior = ["--prior-weights", str(args.prior_weights)] if args.prior_weights else []
    t = ["--threads", str(args.threads)]
    return {
        "model": ["bench_model.py", "--configs", "lite", "--ablations", "base,FMV", "--repeats", "3", *t, *prior],
        "run": ["bench_run.py", "--lengths", "40", *t, *(["--prior", "fastdepth", *prior] if prior else [])],
        "pipeline": ["bench_pipeline.py", "--sequence", str(ICL), "--max-frames", "60", "--repeats", "3", *t, *prior],
        "fusion": ["bench_fusion.py", "--frames", "30", "--voxels", "0.04", "--repeats", "1",
                   "--backends", "torch,open3d" if _open3d_importable() else "torch"],
        "synth": ["bench_synth.py", "--frames", "30", "--scenes", "1"],
        "train": ["bench_train.py", "--steps", "4", "--threads", "1"],
        "pose_refine": ["bench_pose_refine.py", "--frames", "40", "--sizes", "320x240"],
        "adapt": ["bench_adapt.py", "--steps", "5"],
        "allocator": ["bench_allocator.py", "--repeats", "2"],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=None, help="comma-separated subset of: model, run, pipeline, fusion, synth, train, pose_refine, adapt, allocator")
    ap.add_argument("--threads", type=int, default=2, help="torch threads of the timed model/run benchmarks")
    ap.add_argument("--prior-weights", type=Path, default=DEFAULT_PRIOR if DEFAULT_PRIOR.is_file() else None,
                    help="FastDepth .tflite (default ../shared/models/fast_depth_224.tflite when present)")
    args = ap.parse_args(argv)
    table = suites(args)
    names = args.only.split(",") if args.only else list(table)
    unknown = [n for n in names if n not in table]
    if unknown:
        ap.error(f"unknown benchmark(s) {', '.join(unknown)}; choose from {', '.join(table)}")
    if "pipeline" in names and (not args.prior_weights or not ICL.is_dir()):
        names.remove("pipeline")  # needs the real sequence and FastDepth
        print("(pipeline benchmark left out: it needs ../shared/data/icl_nuim and --prior-weights)")
    failed = []
    for name in names:
        cmd = [sys.executable, str(HERE / table[name][0]), *table[name][1:]]
        print(f"\n## {name}: {' '.join(cmd[1:])}\n", flush=True)
        t = time.perf_counter()
        rc = subprocess.call(cmd, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        print(f"\n({name}: exit {rc}, {time.perf_counter() - t:.0f} s)", flush=True)
        if rc != 0:
            failed.append(name)
    if failed:
        print(f"\nfailed: {', '.join(failed)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
