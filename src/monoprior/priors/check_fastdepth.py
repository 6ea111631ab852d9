"""Check the FastDepth torch port against the TFLite runtime and measure its metric accuracy.

    python -m monoprior.priors.check_fastdepth --model ../shared/models/fast_depth_224.tflite \\
        --icl ../shared/data/icl_nuim/living_room_traj2 --stride 20 [--extra FRAME.png ...] [--json]

For every ``stride``-th ICL-NUIM frame (GT depth = png / 5000, evaluated where 0.5 < GT < 10 m):
torch-vs-TFLite difference of the raw uint8 output (in quantisation steps), AbsRel, delta < 1.25,
median GT/prediction scale, and the median angle between the prior's normals and normals of the GT
depth. ``--extra`` adds frames (e.g. 3DMatch, ScanNet) to the torch-vs-TFLite comparison only.
Prints a summary table (or one JSON object).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from ..geometry import K_33_to_44, normals_from_depth, valid_sobel_mask
from ..io.images import read_color, read_depth
from . import get_prior

ICL_K = [[481.20, 0.0, 319.5], [0.0, 480.0, 239.5], [0.0, 0.0, 1.0]]


def _img(path) -> torch.Tensor:
    return torch.from_numpy(read_color(path).copy()).permute(2, 0, 1)[None].float() / 255.0


def run(model: str, icl: str, stride: int = 20, extra: list[str] | None = None) -> dict:
    ours = get_prior("fastdepth", model)
    ref = get_prior("fastdepth-tflite", model)
    icl_dir = Path(icl)
    n_frames = len(list((icl_dir / "rgb").glob("*.jpg"))) or len(list((icl_dir / "rgb").glob("*.png")))
    K = K_33_to_44(torch.tensor(ICL_K, dtype=torch.float32))[None]
    rows, diffs, t_ours, t_ref = [], [], [], []
    for f in range(0, n_frames, stride):
        rgb = icl_dir / "rgb" / f"{f}.jpg"
        if not rgb.is_file():
            rgb = icl_dir / "rgb" / f"{f}.png"
        img = _img(rgb)
        t0 = time.perf_counter()
        q = ours.raw_output(img)
        t1 = time.perf_counter()
        q_ref = ref.raw_output(img)
        t2 = time.perf_counter()
        t_ours.append(t1 - t0)
        t_ref.append(t2 - t1)
        d = (q - q_ref).abs()
        diffs.append((float(d.max()), float(d.mean())))
        out = ours.predict(img, K)
        gt = torch.from_numpy(read_depth(icl_dir / "depth" / f"{f}.png", 5000.0))[None, None]
        pred = out.depth_b1hw
        m = torch.isfinite(gt) & (gt > 0.5) & (gt < 10.0) & (pred > 0)
        g, p = gt[m], pred[m]
        gt0 = torch.nan_to_num(gt, nan=0.0)
        n_gt = normals_from_depth(gt0, K, exact=True)
        nm = valid_sobel_mask(gt0 > 0) & m
        cos = (out.normals_b3hw * n_gt).sum(1, keepdim=True).clamp(-1, 1)[nm]
        rows.append({
            "frame": f,
            "absrel": float(((p - g).abs() / g).mean()),
            "delta1": float((torch.maximum(p / g, g / p) < 1.25).float().mean()),
            "scale_gt_over_pred": float((g / p).median()),
            "normal_median_deg": float(torch.rad2deg(torch.acos(cos)).median()),
            "max_step_diff": diffs[-1][0],
        })
    extra_rows = []
    for e in extra or []:
        img = _img(e)
        d = (ours.raw_output(img) - ref.raw_output(img)).abs()
        extra_rows.append({"frame": str(e), "max_step_diff": float(d.max()), "mean_step_diff": float(d.mean())})
        diffs.append((float(d.max()), float(d.mean())))
    a = np.array([[r["absrel"], r["delta1"], r["scale_gt_over_pred"], r["normal_median_deg"]] for r in rows])
    return {
        "frames": len(rows),
        "stride": stride,
        "torch_vs_tflite_max_steps": max(x[0] for x in diffs),
        "torch_vs_tflite_mean_steps": float(np.mean([x[1] for x in diffs])),
        "frames_compared": len(diffs),
        "absrel_mean": float(a[:, 0].mean()),
        "absrel_median": float(np.median(a[:, 0])),
        "delta1_mean": float(a[:, 1].mean()),
        "scale_gt_over_pred_median": float(np.median(a[:, 2])),
        "normal_median_deg_mean": float(a[:, 3].mean()),
        "torch_s_per_frame": float(np.median(t_ours)),
        "tflite_s_per_frame": float(np.median(t_ref)),
        "threads": torch.get_num_threads(),
        "per_frame": rows,
        "extra": extra_rows,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--icl", required=True)
    ap.add_argument("--stride", type=int, default=20)
    ap.add_argument("--extra", nargs="*", default=[])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    res = run(args.model, args.icl, args.stride, args.extra)
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"FastDepth on {res['frames']} ICL-NUIM frames (every {res['stride']}th), {res['threads']} thread(s)")
    print(f"  torch vs TFLite (XNNPACK) over {res['frames_compared']} frames: max {res['torch_vs_tflite_max_steps']:.0f} "
          f"steps, mean {res['torch_vs_tflite_mean_steps']:.4f} steps")
    print(f"  AbsRel mean {res['absrel_mean']:.3f}  median {res['absrel_median']:.3f}  delta<1.25 {res['delta1_mean']:.3f}  "
          f"median GT/pred scale {res['scale_gt_over_pred_median']:.3f}")
    print(f"  normals: median angle to GT-depth normals {res['normal_median_deg_mean']:.1f} deg (mean over frames)")
    print(f"  time per frame (224x224 network): torch {res['torch_s_per_frame'] * 1000:.0f} ms, "
          f"TFLite {res['tflite_s_per_frame'] * 1000:.0f} ms")
    for r in res["extra"]:
        print(f"  {r['frame']}: max {r['max_step_diff']:.0f} steps, mean {r['mean_step_diff']:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
