"""SfM poses against the truth on TUM fr1_xyz (issue "Your own capture", item 4): ``monoprior run`` on
the sequence's images alone (``rgb/``, the first N frames), against the same run with the
motion-capture poses.

    python scripts/sfm_tum.py                 # 100 frames, results/sfm_tum.json
    python scripts/sfm_tum.py --frames 60 --out runs/sfm_tum

Prints: the ATE of the SfM camera centres after a similarity alignment (TUM's protocol), the error
of the metric scale taken from the prior (the alignment's scale: 1 when the scale is right), the
depth AbsRel of both runs against the Kinect depth (each run's own keyframes), and the seconds of
each stage. Both runs use ``run``'s defaults (the hybrid estimator, the learned prior).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
TUM = REPO.parent / "shared" / "data" / "tum" / "rgbd_dataset_freiburg1_xyz"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--out", default=str(REPO / "runs" / "sfm_tum"))
    ap.add_argument("--results", default=str(REPO / "results" / "sfm_tum.json"))
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)

    import torch

    from monoprior.evaluation.protocol import evaluate_outputs
    from monoprior.geometry import absolute_trajectory_error_np
    from monoprior.io.readers import read_sequence
    from monoprior.pipeline.config import RunConfig
    from monoprior.pipeline.job import run_job

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    runs = {}
    for name, seq in (("sfm", TUM / "rgb"), ("true_poses", TUM)):
        t = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            run_job(RunConfig.from_options(str(seq), str(out / name), max_frames=args.frames, threads=args.threads,
                                           progress=False, model="hybrid", mesh_from="both", flip=False))  # one network pass, as recorded
        runs[name] = time.perf_counter() - t
    run = json.loads((out / "sfm" / "run.json").read_text())
    sfm = run["sfm"]
    gt = read_sequence(TUM, max_frames=args.frames)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est = read_sequence(out / "sfm" / "sfm", format="colmap", scale=sfm["metric_scale"], images=str(out / "sfm" / "sfm" / "images"))
    gt_pos = {r.frame_id: r.world_T_cam[:3, 3] for r in gt.records}
    ids = [r.frame_id for r in est.records if r.frame_id in gt_pos]
    ate = absolute_trajectory_error_np(np.stack([r.world_T_cam[:3, 3] for r in est.records if r.frame_id in gt_pos]),
                                       np.stack([gt_pos[i] for i in ids]))
    depth = {}
    for name in runs:
        tmp = out / f"{name}_depth_only"  # the depth maps alone: the SfM run's mesh is in its own world frame
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for sub in ("depth", "prior"):
            shutil.copytree(out / name / sub, tmp / sub)
        res = evaluate_outputs(str(TUM), str(tmp), reader_options={"max_frames": args.frames})
        depth[name] = {k: res["depth"]["prediction"][k] for k in ("abs_rel", "delta_125")} | {"frames": res["num_frames"]}
    from monoprior.evaluation.results import machine_info

    doc = {"name": "sfm_tum", "command": "python scripts/sfm_tum.py " + " ".join(argv or sys.argv[1:]),
           "machine": machine_info(), "date": time.strftime("%Y-%m-%d"),
           "data": {"frames": args.frames, "posed": len(est.records), "unposed": sfm["unposed"], "models": sfm["models"],
                    "ate_m": ate, "metric_scale": sfm["metric_scale"], "scale_spread": sfm["scale_spread"],
                    "scale_error": abs(1.0 / ate["scale"] - 1.0), "sfm_seconds": sfm["seconds"],
                    "run_seconds": {k: round(v, 1) for k, v in runs.items()}, "depth": depth}}
    Path(args.results).parent.mkdir(parents=True, exist_ok=True)
    Path(args.results).write_text(json.dumps(doc, indent=2) + "\n")
    d = doc["data"]
    print(f"TUM fr1_xyz, first {args.frames} frames, images only: {d['posed']} posed ({len(d['unposed'])} without pose), "
          f"{len(d['models'])} model(s)")
    print(f"| ATE RMSE (sim3-aligned) | {100 * ate['rmse']:.2f} cm (median {100 * ate['median']:.2f}, max {100 * ate['max']:.2f}) |")
    print(f"| metric scale error (from the prior) | {100 * d['scale_error']:.1f} % (per-frame spread {100 * d['scale_spread']:.1f} %) |")
    for name, m in depth.items():
        print(f"| depth AbsRel, {name} | {m['abs_rel']:.3f} (delta<1.25 {m['delta_125']:.1f} %, {m['frames']} frames) |")
    print(f"| seconds | SfM {sum(d['sfm_seconds'].values()):.0f} ({', '.join(f'{k} {v:.0f}' for k, v in d['sfm_seconds'].items())}); "
          f"run with SfM {d['run_seconds']['sfm']:.0f}, with true poses {d['run_seconds']['true_poses']:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
