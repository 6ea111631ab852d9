"""The C allocator's tuning (``monoprior.pipeline.workers.tune_allocator``): ``monoprior run``'s seconds
per keyframe and peak memory with glibc as the run tunes it and as the system leaves it.

Usage: ``python benchmarks/bench_allocator.py [--sequence PATH] [--max-frames 60] [--threads 1]
[--repeats 4] [--save [DIR]]``. Default sequence: the built-in synthetic sample (rendered to a
temporary folder, not counted). Each repeat runs ``monoprior run`` (the shipped default weights, no
adaptation, no mesh) in a child process once tuned and once with ``MONOPRIOR_ALLOCATOR=system``,
alternating, so that both see the same load; the table gives the medians over repeats of the
estimator's median seconds per keyframe (``frames.json``), the whole run's wall time and the child's
peak RSS, and the ratios tuned / system.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _save import add_save_option, add_sequence_options, save_benchmark, sequence_or_sample

CHILD = ("import resource, sys; from monoprior.cli.main import main; rc = main(sys.argv[1:]); "
         "print('PEAK_RSS_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr); sys.exit(rc)")


def one_run(seq: str, out: Path, args, system: bool) -> dict:
    import json
    import statistics

    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
    env.pop("MONOPRIOR_ALLOCATOR", None)
    if system:
        env["MONOPRIOR_ALLOCATOR"] = "system"
    cmd = [sys.executable, "-c", CHILD, "run", seq, "--out", str(out), "--no-adapt", "--no-fuse", "--no-progress",
           "--threads", str(args.threads), "--max-frames", str(args.max_frames)]
    t = time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode != 0:
        raise SystemExit(f"bench_allocator: monoprior run failed: {p.stderr.strip().splitlines()[-1:]}")
    peak = next(int(line.split()[1]) for line in p.stderr.splitlines() if line.startswith("PEAK_RSS_KB"))
    ents = json.loads((out / "frames.json").read_text())["frames"]
    return {"model": statistics.median(e["timings"]["model"] for e in ents), "wall": wall, "peak_mib": peak / 1024,
            "keyframes": len(ents)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_sequence_options(ap)
    ap.add_argument("--repeats", type=int, default=4)
    add_save_option(ap, "bench_allocator")
    args = ap.parse_args(argv)
    import statistics

    tmp = tempfile.TemporaryDirectory(prefix="bench-allocator-")
    seq = sequence_or_sample(args.sequence, tmp.name)
    runs = {"tuned": [], "system": []}
    for r in range(args.repeats):
        for name in (("tuned", "system") if r % 2 == 0 else ("system", "tuned")):
            runs[name].append(one_run(seq, Path(tmp.name) / f"r{r}-{name}", args, system=name == "system"))
    med = {n: {k: statistics.median(x[k] for x in v) for k in v[0]} for n, v in runs.items()}
    print(f"| allocator ({med['tuned']['keyframes']:.0f} keyframes, {args.threads} thread(s)) | estimator s/keyframe | "
          "run wall s | peak RSS MiB |")
    print("|---|---|---|---|")
    for n, label in (("system", "glibc as the system leaves it (`MONOPRIOR_ALLOCATOR=system`)"), ("tuned", "tuned (the default)")):
        m = med[n]
        print(f"| {label} | {m['model']:.3f} | {m['wall']:.1f} | {m['peak_mib']:.0f} |")
    ratios = {k: med["tuned"][k] / med["system"][k] for k in ("model", "wall", "peak_mib")}
    print(f"\ntuned / system: estimator {ratios['model']:.2f}x, wall {ratios['wall']:.2f}x, peak RSS {ratios['peak_mib']:.2f}x "
          f"(medians of {args.repeats} alternating repeats)")
    save_benchmark(args, {"rows": med, "ratios": ratios})
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
