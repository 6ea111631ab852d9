"""Benchmark of the synthetic generator: frames per second, rendering alone and rendering + writing.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_synth.py [--frames 150] [--scenes 4] [--size 256x192] [--save [DIR]]

Prints a table with frames/s by wall clock and by this process's CPU time (the CPU-time figure is
what an idle core would give; on a shared, oversubscribed machine the wall figure is lower).
Target: >= 20 frames/s written at 256x192 on one core of the 2-core dev machine. ``--save`` also
writes the table as the result file ``results/bench_synth.json``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from _save import add_save_option, save_benchmark

os.environ.setdefault("OMP_NUM_THREADS", "1")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--size", default="256x192")
    ap.add_argument("--seed", type=int, default=0)
    add_save_option(ap, "bench_synth")
    a = ap.parse_args(argv)
    w, h = (int(v) for v in a.size.split("x"))

    from monoprior.synthetic import SynthConfig, make_sequence, write_sequence

    cfg = SynthConfig(width=w, height=h, frames=a.frames)
    rows = []
    load0 = os.getloadavg()[0]
    for i in range(a.scenes):
        w0, c0 = time.perf_counter(), time.process_time()
        seq = make_sequence(a.seed, i, cfg)
        setup = (time.perf_counter() - w0, time.process_time() - c0)
        w0, c0 = time.perf_counter(), time.process_time()
        for k in range(len(seq)):
            seq.render(k)
        render = (time.perf_counter() - w0, time.process_time() - c0)
        with tempfile.TemporaryDirectory() as d:
            seq = make_sequence(a.seed, i, cfg)  # fresh caches: the written run includes set-up
            w0, c0 = time.perf_counter(), time.process_time()
            write_sequence(seq, d)
            written = (time.perf_counter() - w0 + setup[0], time.process_time() - c0 + setup[1])
        rows.append((seq.name, len(seq.scene.primitives), seq.mode, setup, render, written))
    load1 = os.getloadavg()[0]
    n = a.frames
    print(f"synthetic generator, {w}x{h}, {n} frames per scene, 1 thread; load average {load0:.2f} -> {load1:.2f} "
          f"on {os.cpu_count()} cores")
    print(f"{'scene':<12}{'prims':>6}{'mode':>7}{'setup s':>9}{'render fps':>12}{'(cpu)':>8}{'written fps':>13}{'(cpu)':>8}")
    for name, prims, mode, s, r, wr in rows:
        print(f"{name:<12}{prims:>6}{mode:>7}{s[0]:>9.2f}{n / r[0]:>12.1f}{n / r[1]:>8.1f}{n / wr[0]:>13.1f}{n / wr[1]:>8.1f}")
    tot = len(rows) * n
    sr = [sum(r[4][j] for r in rows) for j in (0, 1)]
    sw = [sum(r[5][j] for r in rows) for j in (0, 1)]
    print(f"{'all':<12}{'':>6}{'':>7}{'':>9}{tot / sr[0]:>12.1f}{tot / sr[1]:>8.1f}{tot / sw[0]:>13.1f}{tot / sw[1]:>8.1f}")
    save_benchmark(a, {
        "threads": 1, "load_before": load0, "load_after": load1,
        "rows": [{"scene": name, "primitives": prims, "mode": mode, "setup_s": s[0], "render_fps": n / r[0],
                  "render_fps_cpu_time": n / r[1], "written_fps": n / wr[0], "written_fps_cpu_time": n / wr[1]}
                 for name, prims, mode, s, r, wr in rows],
        "all": {"frames": tot, "render_fps": tot / sr[0], "render_fps_cpu_time": tot / sr[1], "written_fps": tot / sw[0],
                "written_fps_cpu_time": tot / sw[1]}})


if __name__ == "__main__":
    main()
