"""Consistency filter throughput: milliseconds per frame of ConsistencyFilter.push on an analytic box room.

Usage: ``python benchmarks/bench_consistency.py [--frames 40] [--sizes 128x96,256x192] [--windows 2,3,4]
[--average-windows 8] [--threads 1]``. Prints a Markdown table: wall-clock and process-CPU milliseconds per pushed frame
(fastest of ``--repeats`` passes over the sequence; CPU time is steadier when other processes share the
cores) and the share of pixels kept. Depth is the exact ray-cast depth of
monoprior.fusion.analytic.BoxRoom, so nearly every pixel is kept. The "average" rows are the run's
view averaging (``view_average_config``: dense, mean over the agreeing views; ``--view-window``).
"""

from __future__ import annotations

import argparse
import os
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--sizes", default="128x96,256x192")
    ap.add_argument("--windows", default="2,3,4")
    ap.add_argument("--average-windows", default="8", help="windows of the run's view averaging ('' for none)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    from monoprior.fusion import ConsistencyConfig, ConsistencyFilter, view_average_config
    from monoprior.fusion.analytic import box_room_sequence

    print("| size | mode | window | min views | ms/frame (wall) | ms/frame (CPU) | kept |")
    print("|---|---|---|---|---|---|---|")
    for size in args.sizes.split(","):
        w, h = (int(v) for v in size.split("x"))
        _, frames = box_room_sequence(args.frames, w, h)
        cfgs = [("filter", ConsistencyConfig(window=int(v), min_views=min(3, 2 * int(v)))) for v in args.windows.split(",")]
        cfgs += [("average", view_average_config(int(v))) for v in args.average_windows.split(",") if v]
        for mode, cfg in cfgs:
            best_wall = best_cpu = float("inf")
            kept = 0.0
            for _ in range(args.repeats):
                filt = ConsistencyFilter(cfg)
                out = []
                t, c = time.perf_counter(), time.process_time()
                for k, (d, K, T) in enumerate(frames):
                    out += filt.push(k, d, K, T)
                out += filt.flush()
                best_wall = min(best_wall, (time.perf_counter() - t) / len(frames))
                best_cpu = min(best_cpu, (time.process_time() - c) / len(frames))
                kept = float(np.mean([np.isfinite(f).sum() / np.isfinite(np.where(d > 0, d, np.nan)).sum()
                                      for (_, f), (d, _, _) in zip(out, frames)]))
            print(f"| {w}x{h} | {mode} | {cfg.window} | {cfg.min_views} | {1000 * best_wall:.2f} | {1000 * best_cpu:.2f} | {100 * kept:.1f} % |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
