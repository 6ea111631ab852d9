"""Benchmark of the single-image multi-view tuples (monoprior.synthetic.from_rgbd): seconds per
8-view tuple with each renderer (Open3D RaycastingScene, numpy splats), and per stage.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_from_rgbd.py [--frames 4] [--size 256x192]

Source frames: the first frames of ../shared/data/3dmatch and redwood_rgbd (real Kinect), else the
built-in synthetic sample. Prints wall and this process's CPU time (on a shared machine the CPU
figure is what an idle core would give); both renderers run on the same frames in one process.
"""

from __future__ import annotations

import argparse
import os
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def frames(n: int, w: int, h: int):
    from monoprior.io.readers import read_sequence
    from monoprior.training.data import rgbd_frames_at_size

    out = []
    for name in ("3dmatch", "redwood_rgbd"):
        if (DATA / name).is_dir():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                seq = read_sequence(DATA / name)
            out += list(rgbd_frames_at_size(seq, range(len(seq)), w, h))
    if not out:
        from monoprior.synthetic import sample_sequence

        seq = sample_sequence()
        for k in range(0, 40, 10):
            r = seq.render(k)
            out.append((f"sample_{k}", r.image, r.depth, seq.K, seq.poses[k], {}))
    return out[:n]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--size", default="256x192")
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    import tempfile

    import numpy as np

    from monoprior.synthetic.from_rgbd import (SingleViewConfig, depth_grid_mesh, make_renderer, make_single_view_tuple,
                                               open3d_available, tuple_rng, write_single_view_tuple)

    src = frames(a.frames, w, h)
    renderers = (["open3d"] if open3d_available() else []) + ["splat"]
    load0 = os.getloadavg()[0]
    rows = []
    for r in renderers:
        cfg = SingleViewConfig(renderer=r)
        if r == "open3d":  # import outside the timing
            make_renderer(np.zeros((3, 3)), np.array([[0, 1, 2]]), np.zeros((3, 3)), cfg)
        t_mesh = t_setup = t_view = t_tuple = t_write = 0.0
        c_tuple = 0.0
        views = 0
        with tempfile.TemporaryDirectory() as d:
            for i, (name, img, depth, K, T, _) in enumerate(src):
                w0 = time.perf_counter()
                verts, faces, vid, used = depth_grid_mesh(depth, K, cfg.max_depth_jump)
                t_mesh += time.perf_counter() - w0
                w0 = time.perf_counter()
                ren = make_renderer(verts, faces, img[vid >= 0], cfg)
                t_setup += time.perf_counter() - w0
                w0 = time.perf_counter()
                ren.render(K, np.eye(4), w, h)
                t_view += time.perf_counter() - w0
                views += 1
                w0, c0 = time.perf_counter(), time.process_time()
                t = make_single_view_tuple(img, depth, K, tuple_rng(0, name, 0), cfg)
                t_tuple += time.perf_counter() - w0
                c_tuple += time.process_time() - c0
                w0 = time.perf_counter()
                write_single_view_tuple(t, Path(d) / f"{name}_{r}", T)
                t_write += time.perf_counter() - w0
        n = len(src)
        rows.append((r, 1000 * t_mesh / n, 1000 * t_setup / n, 1000 * t_view / views, t_tuple / n, c_tuple / n, t_write / n))
    load1 = os.getloadavg()[0]
    print(f"single-image tuples, {w}x{h}, 8 views, {len(src)} source frames, 1 thread; load average "
          f"{load0:.2f} -> {load1:.2f} on {os.cpu_count()} cores")
    print(f"{'renderer':<9}{'mesh ms':>9}{'setup ms':>10}{'view ms':>9}{'tuple s':>9}{'(cpu)':>8}{'write s':>9}")
    for r, m, s, v, t, c, wr in rows:
        print(f"{r:<9}{m:>9.1f}{s:>10.1f}{v:>9.1f}{t:>9.2f}{c:>8.2f}{wr:>9.2f}")


if __name__ == "__main__":
    main()
