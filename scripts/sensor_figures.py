#!/usr/bin/env python
"""The lens-distortion and two-camera figures of docs/formats.md ("Lens distortion, two-camera
sensors"), printed as a table:

* TUM fr1 (real, ``../shared/data/tum/rgbd_dataset_freiburg1_xyz``): ``inspect --check`` median
  reprojection with and without undistortion.
* A synthetic 7-Scenes Kinect (monoprior.synthetic; colour from a 525 RGB camera, depth and poses
  from a 585 depth camera 2.6 cm beside it): the depth the reader gives compared pixel by pixel with
  the colour camera's exact depth, registered and not, and ``inspect --check`` on both.

    OMP_NUM_THREADS=1 python scripts/sensor_figures.py [--frames 12] [--out /tmp/kinect7]
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _mm(v) -> str:
    return "n/a" if v is None else f"{1000 * v:.2f} mm"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--out", default="/tmp/kinect7")
    ap.add_argument("--tum", default=str(REPO / ".." / "shared" / "data" / "tum" / "rgbd_dataset_freiburg1_xyz"))
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    from monoprior.io.images import read_depth
    from monoprior.io.inspect import check_poses
    from monoprior.io.readers import read_sequence
    from monoprior.synthetic.kinect import write_7scenes_two_camera

    rows = []
    if Path(a.tum).is_dir():
        for und in (False, True):
            res = check_poses(read_sequence(a.tum, undistort=und))
            rows.append((f"TUM fr1_xyz, {'undistorted' if und else 'as stored (--no-undistort)'}", "inspect --check median",
                         _mm(res.medians_m["as_given"])))
    seq_dir = Path(a.out) / "chess" / "seq-01"
    _, exact = write_7scenes_two_camera(seq_dir, n=a.frames, step=5)
    for reg in (False, True):
        seq = read_sequence(seq_dir, register_depth=reg)
        errs = []
        for i, r in enumerate(seq.records):
            # not registered: the depth camera's image taken pixel by pixel as colour's (the old reader)
            d = seq[i].depth if reg else read_depth(r.depth_path, r.depth_scale, r.depth_invalid)
            ok = np.isfinite(d) & np.isfinite(exact[i])
            errs.append(np.abs(d - exact[i])[ok])
        e = np.concatenate(errs)
        name = f"synthetic 7-Scenes Kinect, depth {'registered' if reg else 'NOT registered'}"
        rows.append((name, "|depth - exact colour depth| median", _mm(float(np.median(e)))))
        rows.append((name, "pixels within 1 cm", f"{100 * np.mean(e < 0.01):.1f} %"))
        rows.append((name, "inspect --check median", _mm(check_poses(seq).medians_m["as_given"])))
    w = max(len(r[0]) for r in rows)
    print(f"{'sequence':<{w}}  {'figure':<36}  value")
    for r in rows:
        print(f"{r[0]:<{w}}  {r[1]:<36}  {r[2]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
