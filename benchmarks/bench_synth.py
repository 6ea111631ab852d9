"""Benchmark of the synthetic generator: frames per second, rendering alone and rendering + writing.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_synth.py [--frames 150] [--scenes 3] [--size 256x192]

Prints a table. Target: >= 20 frames/s written at 256x192 on one core of the 2-core dev machine.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--scenes", type=int, default=3)
    ap.add_argument("--size", default="256x192")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))

    from monoprior.synthetic import SynthConfig, make_sequence, write_sequence

    cfg = SynthConfig(width=w, height=h, frames=a.frames)
    rows = []
    for i in range(a.scenes):
        t0 = time.perf_counter()
        seq = make_sequence(a.seed, i, cfg)
        t_setup = time.perf_counter() - t0
        t0 = time.perf_counter()
        for k in range(len(seq)):
            seq.render(k)
        t_render = time.perf_counter() - t0
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            write_sequence(seq, d)
            t_write = time.perf_counter() - t0
        rows.append((seq.name, len(seq.scene.primitives), seq.mode, t_setup, len(seq) / t_render, len(seq) / (t_write + t_setup)))
    print(f"synthetic generator, {w}x{h}, {a.frames} frames per scene, 1 thread (load avg {os.getloadavg()[0]:.2f})")
    print(f"{'scene':<12}{'prims':>6}{'mode':>7}{'setup s':>9}{'render fps':>12}{'written fps':>13}")
    for r in rows:
        print(f"{r[0]:<12}{r[1]:>6}{r[2]:>7}{r[3]:>9.2f}{r[4]:>12.1f}{r[5]:>13.1f}")
    n = len(rows)
    tot_render = sum(a.frames / r[4] for r in rows)
    tot_written = sum(a.frames / r[5] for r in rows)
    print(f"{'all':<12}{'':>6}{'':>7}{'':>9}{n * a.frames / tot_render:>12.1f}{n * a.frames / tot_written:>13.1f}")


if __name__ == "__main__":
    main()
