#!/usr/bin/env python
"""Peak memory of ``monoprior run`` against sequence length: is it flat?

Usage::

    python benchmarks/bench_run_memory.py [--lengths 100,1000] [--frames keyframes|all] [--no-fuse]
                                          [--config lite] [--weights W] [--sequence PATH] [--size 256x192]
                                          [--threads 1] [--keep DIR] [--save [DIR]]

Renders one synthetic sequence (``monoprior synth``, seed 0, ``--size``) long enough for the longest
run (not timed), then runs ``monoprior run --max-frames L`` for each length in a fresh process. For
each run it reports the kernel's peak RSS of that process (``wait4`` rusage) and the RSS sampled
every 0.2 s at 25 / 50 / 75 / 100 % of the run's wall time, so growth over the sequence is visible,
plus frames read and predicted and wall time. Untrained weights unless ``--weights``: memory does
not depend on weight values. Prints a Markdown table; ``--save`` also writes it as the result file
``results/bench_run_memory.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

from _save import add_save_option, save_benchmark


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "monoprior", *map(str, args)]


def run_one(seq: Path, out: Path, length: int, args) -> dict:
    cmd = _cli("run", seq, "--out", out, "--max-frames", length, "--frames", args.frames, "--device", "cpu",
               "--threads", args.threads, "--no-progress", "--config", args.config, "--no-flip")  # one network pass
    if args.no_fuse:
        cmd.append("--no-fuse")
    if args.weights:
        cmd += ["--weights", args.weights]
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
    log_out, log_err = out.parent / f"{out.name}.stdout", out.parent / f"{out.name}.stderr"
    t0 = time.monotonic()
    with open(log_out, "wb") as fo, open(log_err, "wb") as fe:
        proc = subprocess.Popen(cmd, stdout=fo, stderr=fe, env=env)
    ps = psutil.Process(proc.pid)
    samples: list[tuple[float, int]] = []
    while True:  # reap with wait4 ourselves: its rusage is this child's own peak RSS
        pid, status, rusage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        try:
            samples.append((time.monotonic() - t0, ps.memory_info().rss))
        except psutil.Error:
            pass
        time.sleep(0.2)
    wall = time.monotonic() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    stdout = log_out.read_bytes()
    if proc.returncode != 0:
        raise SystemExit(f"run failed ({proc.returncode}): {log_err.read_text()[-2000:]}")
    peak_kb = rusage.ru_maxrss  # kilobytes on Linux
    frames = json.loads((out / "frames.json").read_text()) if (out / "frames.json").is_file() else {}

    def at(frac: float) -> float:
        if not samples:
            return float("nan")
        t = frac * samples[-1][0]
        return max(r for s, r in samples if s <= t + 1e-9) / 2**20

    line = stdout.decode().strip().splitlines()[-1] if stdout.strip() else ""
    m = re.search(r"(\d+) frames read, (\d+) predicted", line)
    read, predicted = (int(m.group(1)), int(m.group(2))) if m else (length, len(frames.get("frames", [])))
    return {"length": length, "read": read, "predicted": predicted, "wall_s": wall,
            "peak_mib": peak_kb / 1024, "rss25": at(0.25), "rss50": at(0.5), "rss75": at(0.75), "rss100": at(1.0),
            "line": line}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--lengths", default="100,1000")
    ap.add_argument("--frames", choices=("keyframes", "all"), default="keyframes")
    ap.add_argument("--no-fuse", action="store_true")
    ap.add_argument("--config", default="lite")
    ap.add_argument("--weights", default=None)
    ap.add_argument("--sequence", default=None, help="use this sequence instead of rendering one")
    ap.add_argument("--size", default="256x192")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--keep", default=None, help="keep the rendered sequence and outputs here")
    add_save_option(ap, "bench_run_memory")
    args = ap.parse_args(argv)
    lengths = [int(v) for v in args.lengths.split(",")]
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-run-mem-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        if args.sequence:
            seq = Path(args.sequence)
        else:
            seq = work / "synth" / "scene_0000"
            if not (seq / "synth.json").is_file():
                t = time.monotonic()
                subprocess.run(_cli("synth", "--out", work / "synth", "--frames", max(lengths), "--size", args.size,
                                    "--quiet", "--no-normals", "--no-mesh", "--threads", args.threads), check=True)
                print(f"rendered {max(lengths)} frames in {time.monotonic() - t:.0f} s (not counted)", file=sys.stderr)
        rows = []
        for n in lengths:
            out = work / f"out_{n}"
            shutil.rmtree(out, ignore_errors=True)
            rows.append(run_one(seq, out, n, args))
            print(f"{n}: {rows[-1]['line']}", file=sys.stderr)
        load = os.getloadavg()
        print(f"\n`monoprior run` peak memory ({args.frames}, config {args.config}, {'no fusion' if args.no_fuse else 'with fusion'}, "
              f"{args.size}, {args.threads} thread(s); load average {load[0]:.1f} on {os.cpu_count()} CPUs)\n")
        print("| frames read | predicted | wall s | peak RSS MiB | peak so far at 25% of the run | 50% | 75% | 100% (sampled) |")
        print("|---:|---:|---:|---:|---:|---:|---:|---:|")
        for r in rows:
            print(f"| {r['read']} | {r['predicted']} | {r['wall_s']:.0f} | {r['peak_mib']:.0f} | {r['rss25']:.0f} | "
                  f"{r['rss50']:.0f} | {r['rss75']:.0f} | {r['rss100']:.0f} |")
        if len(rows) > 1:
            a, b = rows[0], rows[-1]
            print(f"\npeak RSS ratio {b['length']} / {a['length']} frames: {b['peak_mib'] / a['peak_mib']:.2f}")
        save_benchmark(args, {
            "load_after": load[0],
            "rows": [{"max_frames": r["length"], "frames_read": r["read"], "frames_predicted": r["predicted"],
                      "wall_s": r["wall_s"], "peak_rss_mib": r["peak_mib"], "rss_mib_at_25pct": r["rss25"],
                      "rss_mib_at_50pct": r["rss50"], "rss_mib_at_75pct": r["rss75"], "rss_mib_at_100pct": r["rss100"],
                      "run_line": r["line"]} for r in rows],
            "peak_rss_ratio_longest_over_shortest": rows[-1]["peak_mib"] / rows[0]["peak_mib"] if len(rows) > 1 else None,
        })
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
