#!/usr/bin/env python
"""Can a run tell, frame by frame, whether the frame or the blend combination will be closer to GT?

Reads the estimators table's run folders of ``--online --hybrid-mode frame`` and ``--online`` (blend)
on the validation sets (``python scripts/estimators.py`` writes them under runs/estimators/), and per
keyframe takes ``d`` = the median |log(blend depth / frame depth)| over the pixels both predict: how
far blend moves the frame output, which a run can compute without GT. It prints, per set, the mean
per-frame AbsRel of each combination over the frames with the lower and the higher half of ``d``, and
the correlation of ``d`` with (frame AbsRel - blend AbsRel). A switch on ``d`` would need frame to win
the low half and blend the high half on every set. Validation sets only; it chooses nothing.

    python scripts/frame_blend_split.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SETS = ("tum_val", "icl_val", "synthetic_val", "record3d_door", "tum_val_posenoise", "icl_val_posedrift", "synthetic_far_val")
ROWS = ("hybrid-frame-online", "hybrid-blend-online")


def frame_rows(run_f: Path, run_b: Path) -> list[tuple[float, float, float]]:
    """``(d, frame AbsRel, blend AbsRel)`` per keyframe of one sequence's two runs."""
    from PIL import Image

    per = [json.loads((r / "metrics.json").read_text())["per_frame"]["prediction"] for r in (run_f, run_b)]
    out = []
    for ef, eb in zip(*per):
        a, c = (np.asarray(Image.open(r / "depth" / f"{ef['frame_id']}.png"), dtype=np.float64) for r in (run_f, run_b))
        both = (a > 0) & (c > 0)
        out.append((float(np.median(np.abs(np.log(c[both] / a[both])))), ef["abs_rel"], eb["abs_rel"]))
    return out


def main() -> int:
    root = REPO / "runs" / "estimators"
    print("| set | keyframes | median d | low-d half: frame / blend AbsRel | high-d half: frame / blend AbsRel | corr(d, frame - blend) |")
    print("|---|---|---|---|---|---|")
    for s in SETS:
        runs = [sorted(p for p in (root / row / s).glob("*") if (p / "metrics.json").is_file()) for row in ROWS]
        if not runs[0] or len(runs[0]) != len(runs[1]):
            print(f"| {s} | not measured: python scripts/estimators.py --only {','.join(ROWS)} --no-test | | | | |")
            continue
        r = np.array([x for f, b in zip(*runs) for x in frame_rows(f, b)])
        order = np.argsort(r[:, 0])
        lo, hi = r[order[: len(r) // 2]], r[order[len(r) // 2:]]
        print(f"| {s} | {len(r)} | {np.median(r[:, 0]):.3f} | {lo[:, 1].mean():.3f} / {lo[:, 2].mean():.3f} | "
              f"{hi[:, 1].mean():.3f} / {hi[:, 2].mean():.3f} | {np.corrcoef(r[:, 0], r[:, 1] - r[:, 2])[0, 1]:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
