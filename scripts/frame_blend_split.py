#!/usr/bin/env python
"""Can a run tell, frame by frame, which of two estimators will be closer to GT?

Reads the estimators table's run folders of two rows on the validation sets (``python
scripts/estimators.py`` writes them under runs/estimators/) and, per keyframe, a statistic that a run
can compute without GT:

* ``--by blend-move`` (the default): rows ``--online --hybrid-mode frame`` and ``--online`` (blend);
  ``d`` = the median |log(blend depth / frame depth)| over the pixels both predict: how far blend
  moves the frame output. A switch on it would need frame to win the low half and blend the high half
  on every set.
* ``--by parallax``: rows run's default and the network alone; ``d`` = the keyframe's widest source
  baseline over the median of the default's depth (the views' parallax). A switch to the network
  where the views barely triangulate would need the network to win the low half on the held-out sets.

It prints, per set, the mean per-frame AbsRel of each row over the frames with the lower and the higher
half of ``d``, and the correlation of ``d`` with (first row's AbsRel - second's). Sets whose run
folders are missing are named with the command that makes them. Validation sets only; it chooses
nothing.

    python scripts/frame_blend_split.py [--by blend-move|parallax]
"""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SETS = ("tum_val", "icl_val", "synthetic_val", "record3d_door", "tum_val_posenoise", "icl_val_posedrift", "synthetic_far_val")


def _depth_mm(run: Path, fid: str) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(run / "depth" / f"{fid}.png"), dtype=np.float64)


def blend_move(run_a: Path, run_b: Path, fid: str) -> float:
    a, b = _depth_mm(run_a, fid), _depth_mm(run_b, fid)
    both = (a > 0) & (b > 0)
    return float(np.median(np.abs(np.log(b[both] / a[both]))))


@functools.lru_cache(maxsize=None)
def _baselines(run: Path) -> dict[str, float]:
    """{frame id: widest source baseline in metres} of a run folder's frames.json (read once per run)."""
    return {f["frame_id"]: f["max_baseline_m"] for f in json.loads((run / "frames.json").read_text())["frames"]
            if "max_baseline_m" in f}


def parallax(run_a: Path, run_b: Path, fid: str) -> float:
    d = _depth_mm(run_a, fid)
    return float(_baselines(run_a)[fid] / (np.median(d[d > 0]) / 1000.0))


SPLITS = {  # statistic, (first row, second row), the rows' words
    "blend-move": (blend_move, ("hybrid-frame-online", "hybrid-blend-online"), ("frame", "blend")),
    "parallax": (parallax, ("hybrid-frame-adapt-flip", "network"), ("default", "network")),
}


def frame_rows(run_a: Path, run_b: Path, stat) -> list[tuple[float, float, float]]:
    """``(d, first row's AbsRel, second row's AbsRel)`` per keyframe that both runs scored."""
    per = [{e["frame_id"]: e["abs_rel"] for e in json.loads((r / "metrics.json").read_text())["per_frame"]["prediction"]}
           for r in (run_a, run_b)]
    return [(stat(run_a, run_b, fid), ea, per[1][fid]) for fid, ea in per[0].items() if fid in per[1]]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--by", choices=list(SPLITS), default="blend-move")
    args = ap.parse_args(argv)
    stat, rows, words = SPLITS[args.by]
    root = REPO / "runs" / "estimators"
    print(f"| set | keyframes | median d | low-d half: {' / '.join(words)} AbsRel | high-d half: {' / '.join(words)} AbsRel "
          f"| corr(d, {' - '.join(words)}) |")
    print("|---|---|---|---|---|---|")
    for s in SETS:
        runs = [sorted(p for p in (root / row / s).glob("*") if (p / "metrics.json").is_file()) for row in rows]
        if not runs[0] or [p.name for p in runs[0]] != [p.name for p in runs[1]]:
            print(f"| {s} | not measured: python scripts/estimators.py --only {','.join(rows)} --no-test | | | | |")
            continue
        r = np.array([x for a, b in zip(*runs) for x in frame_rows(a, b, stat)])
        order = np.argsort(r[:, 0])
        lo, hi = r[order[: len(r) // 2]], r[order[len(r) // 2:]]
        print(f"| {s} | {len(r)} | {np.median(r[:, 0]):.3f} | {lo[:, 1].mean():.3f} / {lo[:, 2].mean():.3f} | "
              f"{hi[:, 1].mean():.3f} / {hi[:, 2].mean():.3f} | {np.corrcoef(r[:, 0], r[:, 1] - r[:, 2])[0, 1]:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
