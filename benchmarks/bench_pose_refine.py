"""Pose refinement (``monoprior run --refine-poses``): seconds per stage, and how far it brings jittered
relative rotations back, on a rendered room.

Usage: ``python benchmarks/bench_pose_refine.py [--frames 40] [--sizes 320x240,640x480] [--noise 0.002,0.2]
[--real tum_val,record3d_door] [--threads 1] [--save [DIR]]``. Renders the built-in sample's room and walk (``monoprior synth``'s generator,
DTD photo textures from ``../shared/data/textures_dtd`` when present) at each size, reads it with seeded
pose noise (``--pose-noise``), and times ``monoprior.io.pose_refine.refine_poses`` with its defaults: frame
decoding, SIFT features, sequential matching, the bundle adjustment (both rounds), and the whole; beside
them the median error of the relative rotation between frames 3 apart before and after (degrees, against
the rendered truth). ``--real`` adds the named validation sequences (``configs/data_split.json``) as
``monoprior run`` reads them, their poses as given (no truth to compare: timings, points and the
median reprojection error). Prints a Markdown table; ``--save`` writes ``results/bench_pose_refine.json``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from _save import add_save_option, save_benchmark

DTD = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "textures_dtd"


def relative_rotation_error_deg(poses, truth, gap: int = 3) -> float:
    """Median error of the relative rotation between frames ``gap`` apart (degrees)."""
    import numpy as np

    from monoprior.geometry.poses import relative_pose_errors_np

    return float(np.median(relative_pose_errors_np(poses, truth, gap)[0]))


def _validation_sequence(name: str):
    """Validation set ``name``'s first sequence, read as ``monoprior run`` reads it."""
    from monoprior.io.datasplit import load_split
    from monoprior.io.readers import read_sequence
    from monoprior.pipeline.config import ReaderConfig
    from monoprior.pipeline.validation import validation_sets

    repo = Path(__file__).resolve().parents[1]
    vs = validation_sets(load_split(repo / "configs" / "data_split.json"), repo, only=[name]).sets[name][0]
    reader = ReaderConfig.from_options(vs.format, vs.reader_options)
    return read_sequence(vs.sequence, format=reader.format, **reader.options())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40,
                    help="the sample walk's length: 40 sees the room; longer walks end at a wall, shorter ones face one")
    ap.add_argument("--sizes", default="320x240,640x480")
    ap.add_argument("--noise", default="0.002,0.2", help="--pose-noise: metres, degrees per axis")
    ap.add_argument("--real", default="", help="validation sets to time as well, e.g. tum_val,record3d_door")
    ap.add_argument("--threads", type=int, default=1)
    add_save_option(ap, "bench_pose_refine")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import dataclasses
    import importlib.util

    if importlib.util.find_spec("pycolmap") is None:
        print("skip: --refine-poses needs pycolmap (pip install 'monoprior-fusion[sfm]')")
        return 0
    import numpy as np

    from monoprior.io.pose_refine import PoseRefineOptions, refine_poses
    from monoprior.io.readers import read_sequence
    from monoprior.synthetic.generate import make_sequence, sample_config, write_sequence

    rows = []

    def timed(label: str, seq, work: Path) -> tuple:
        """Refine ``seq`` with the defaults: ``(refined sequence, its row)``."""
        t0 = time.perf_counter()
        refined, res = refine_poses(seq, work, PoseRefineOptions(threads=args.threads))
        total = time.perf_counter() - t0
        s = res.seconds
        return refined, {"size": label, "frames": len(seq), "decode_s": s.get("frames"), "features_s": s.get("features"),
                         "matching_s": s.get("matching"), "adjustment_s": s.get("adjustment"), "total_s": total,
                         "s_per_frame": total / len(seq), "points": res.points, "observations": res.observations,
                         "reprojection_px": list(res.reprojection_px), "refined": res.refined, "why": res.why}

    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes.split(","):
            w, h = (int(v) for v in size.lower().split("x"))
            base = sample_config()
            scene = dataclasses.replace(base.scene, photo_dir=str(DTD), photo_prob=1.0) if DTD.is_dir() else base.scene
            cfg = dataclasses.replace(base, width=w, height=h, frames=args.frames, scene=scene)
            d = Path(tmp) / size
            write_sequence(make_sequence(0, 0, cfg), d)
            truth = np.stack([r.world_T_cam for r in read_sequence(d).records])
            noisy = read_sequence(d, pose_noise=args.noise)
            refined, row = timed(size, noisy, Path(tmp) / f"work_{size}")
            given = np.stack([r.world_T_cam for r in noisy.records])
            after = np.stack([r.world_T_cam for r in refined.records])
            rows.append({**row, "rot_err_before_deg": relative_rotation_error_deg(given, truth),
                         "rot_err_after_deg": relative_rotation_error_deg(after, truth)})
        for name in [n for n in args.real.split(",") if n]:
            rows.append(timed(name, _validation_sequence(name), Path(tmp) / f"work_{name}")[1])
    load = os.getloadavg()[0]
    print(f"\nPose refinement, pose noise {args.noise} (m, deg per axis), {args.threads} thread(s), load avg {load:.2f}\n")
    print("| size | frames | decode s | features s | matching s | adjustment s | total s | s per frame | points | "
          "relative rotation error deg (before -> after) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        err = (f"poses as given: {r['why']}" if not r["refined"] else
               f"{r['rot_err_before_deg']:.3f} -> {r['rot_err_after_deg']:.3f}" if "rot_err_before_deg" in r
               else "reprojection {:.2f} -> {:.2f} px".format(*r["reprojection_px"]))
        print(f"| {r['size']} | {r['frames']} | {r['decode_s']} | {r['features_s']} | {r['matching_s']} | {r['adjustment_s']} | "
              f"{r['total_s']:.1f} | {r['s_per_frame']:.2f} | {r['points']} | {err} |")
    save_benchmark(args, {"load_after": load, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
