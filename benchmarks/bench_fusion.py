"""Fusion throughput: frames per second of TSDF integration on an analytic box room.

Usage: ``python benchmarks/bench_fusion.py [--frames 60] [--width 256 --height 192] [--threads 1]
[--backends torch,open3d] [--voxels 0.04,0.02] [--save [DIR]]``. Prints a Markdown table: integration fps
(excluding the first, warm-up frame; fastest of ``--repeats`` runs) by wall clock and by process CPU time (steadier when other
processes share the cores; with 1 thread the two agree on an idle machine), mesh extraction time, blocks allocated and mesh size.
Depth is the exact ray-cast depth of monoprior.fusion.analytic.BoxRoom (256x192, 3 m max depth).
``--save`` also writes the table as the result file ``results/bench_fusion.json``.
"""

from __future__ import annotations

import argparse
import os
import time

from _save import add_save_option, save_benchmark


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--backends", default="torch,open3d")
    ap.add_argument("--voxels", default="0.04,0.02")
    ap.add_argument("--block-sizes", default="8", help="torch backend block sizes, e.g. 4,8")
    ap.add_argument("--color", action="store_true", help="also fuse colour")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=3, help="report the fastest of N runs")
    add_save_option(ap, "bench_fusion")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    import skimage.measure  # noqa: F401  (import once, outside the timed mesh extraction)

    from monoprior.fusion import make_fuser
    from monoprior.fusion.analytic import box_room_sequence

    room, frames = box_room_sequence(args.frames, args.width, args.height)
    color = np.full((args.height, args.width, 3), 128, np.uint8) if args.color else None
    rows = []
    for backend in args.backends.split(","):
        configs = [(float(v), int(b)) for v in args.voxels.split(",") for b in args.block_sizes.split(",")]
        if backend != "torch":
            configs = [(v, 8) for v in dict.fromkeys(v for v, _ in configs)]
        for vs, bsz in configs:
            kw = dict(voxel_size=vs, max_depth=3.0, with_color=args.color)
            if backend == "torch":
                kw["device"] = args.device
                kw["block_size"] = bsz
            else:
                kw["weighting"] = "uniform"
            best = None
            try:
                for _ in range(max(1, args.repeats)):  # fastest of N fresh runs (noisy shared CPU)
                    fuser = make_fuser(backend, **kw)
                    d0, K0, T0 = frames[0]
                    fuser.integrate(d0, K0, T0, color)  # warm-up
                    t0 = time.perf_counter()
                    c0 = time.process_time()
                    for d, K, T in frames[1:]:
                        fuser.integrate(d, K, T, color)
                    if args.device != "cpu" and torch.cuda.is_available():
                        torch.cuda.synchronize()
                    run = (time.perf_counter() - t0, time.process_time() - c0)
                    best = run if best is None or run[0] < best[0] else best
            except ImportError as e:
                print(f"skip {backend}: {e}")
                continue
            dt, dc = best
            t1 = time.perf_counter()
            mesh = fuser.extract_mesh()
            t_mesh = time.perf_counter() - t1
            n = len(frames) - 1
            blocks = getattr(fuser, "num_blocks", float("nan"))
            acc = float(room.distance(mesh.vertices).mean()) * 100 if len(mesh.vertices) else float("nan")
            rows.append((f"{backend} ({bsz}^3 blocks)" if backend == "torch" else backend, vs, n / dt, n / dc, 1000 * dt / n, t_mesh, blocks, len(mesh.vertices), acc))
    load = os.getloadavg()[0]
    print(f"\nTSDF fusion, {args.width}x{args.height} depth, {len(frames)} frames, {args.threads} thread(s), "
          f"colour={'on' if args.color else 'off'}, load avg {load:.2f}\n")
    print("| backend | voxel (cm) | fps (wall) | fps (CPU time) | ms/frame (wall) | mesh (s) | blocks | vertices | vertex err (cm) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for b, vs, fps, fpsc, ms, tm, nb, nv, acc in rows:
        print(f"| {b} | {vs * 100:.0f} | {fps:.1f} | {fpsc:.1f} | {ms:.1f} | {tm:.2f} | {nb} | {nv} | {acc:.2f} |")
    save_benchmark(args, {"frames": len(frames), "frames_timed": len(frames) - 1, "load_after": load, "rows": [
        {"backend": b, "voxel_cm": vs * 100, "fps": fps, "fps_cpu_time": fpsc, "ms_per_frame": ms, "mesh_s": tm,
         "blocks": nb, "vertices": nv, "vertex_err_cm": acc} for b, vs, fps, fpsc, ms, tm, nb, nv, acc in rows]})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
