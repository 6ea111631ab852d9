#!/usr/bin/env python
"""View confidence check: does run's ``OUT/confidence/`` rank the default's depth errors, and at which
spread scale?

Run's view averaging (docs/filtering.md) gives each pixel a view confidence
(:mod:`monoprior.fusion.consistency`): ``(1 + n) / (1 + 2 * window) / (1 + s / sigma)``, ``n`` the
neighbouring keyframes whose surface agrees with the pixel's within 30 %, ``s`` the standard deviation of
log depth over the averaged estimates. Rows: ``sigma`` 0.01, 0.02, 0.05, ``count`` (the agreeing views
alone: an infinite sigma) and ``random`` (a seeded random order: what keeping a share of the pixels does
without any confidence). Each keyframe's confidence is computed again from the run folder's own maps,
exactly as the run's ViewAverageStage computes it (the averaged depth is checked against the run's
``depth/``), quantised as the run writes it (8 bits).

Per row and set: the AbsRel and δ<1.25 of each frame's most confident 75 / 50 / 25 % of the pixels with a
prediction (ties in a seeded random order), scored by the run's protocol on those pixels alone (a masked
row), and ``area``: the mean AbsRel over the three shares (a sparsification curve's area; lower is
better).

Sets: the default rule's six validation sets, read from the run folders of the estimators table's default
row (``runs/estimators/hybrid-frame-adapt-flip/<set>/``), choose ``sigma``; two held-out sets confirm,
read from ``scripts/fresh_rooms.py``'s folders of the same row: fresh batch A's six rooms, exact and under
drift (whole sequences that no confidence choice has read). No test set is read.

The decision, written down before any cell was measured: the ``sigma`` row (0.01, 0.02, 0.05 or
``count``) with the lowest mean ``area`` over the six validation sets (three decimals; a tie keeps 0.02,
the value the first look on three of them suggested) becomes
:data:`monoprior.fusion.consistency.VIEW_CONFIDENCE_SIGMA`. The confidence acts if, on each held-out set,
the picked row's 50 % AbsRel is below the ``random`` row's at three decimals.

    OMP_NUM_THREADS=1 python scripts/confidence_check.py [--runs runs/estimators] [--fresh-runs runs/fresh_rooms]

Writes results/confidence_check.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
ROW = "hybrid-frame-adapt-flip"  # the estimators table's default row (DEFAULT_ROW)
VALIDATION = ("tum_val", "icl_val", "synthetic_val", "tum_val_posenoise", "icl_val_posedrift", "record3d_door")
HELD_OUT = ("fresh_rooms", "fresh_rooms_posedrift")
SIGMAS = {"0.01": 0.01, "0.02": 0.02, "0.05": 0.05, "count": float("inf")}
TIE = "0.02"
SHARES = (0.75, 0.5, 0.25)
WINDOW, REL = 8, 0.3  # run's view averaging (--view-window 8 --view-rel 0.3)


def confidences(frames: list, sigma: float) -> tuple[dict, dict]:
    """``({frame_id: averaged depth}, {frame_id: view confidence})`` of the run's view averaging."""
    from monoprior.fusion.consistency import filter_depth_sequence_with_confidence, view_average_config

    cfg = view_average_config(WINDOW, REL, confidence_sigma=1e30 if not np.isfinite(sigma) else sigma)
    out = filter_depth_sequence_with_confidence(frames, cfg)
    return {fid: d for fid, d, _ in out}, {fid: c for fid, _, c in out}


def top_share(conf_hw: np.ndarray, has_hw: np.ndarray, share: float, rng) -> np.ndarray:
    """The mask of the ``share`` most confident pixels of ``has_hw`` (ties in ``rng``'s random order)."""
    idx = np.flatnonzero(has_hw)
    order = idx[np.lexsort((rng.random(idx.size), -conf_hw.reshape(-1)[idx]))]
    keep = np.zeros(conf_hw.size, bool)
    keep[order[: int(round(share * idx.size))]] = True
    return keep.reshape(conf_hw.shape)


def measure_run(run: Path) -> dict:
    """Every row's shares on one run folder (module docstring)."""
    from view_average_sweep import run_views  # scripts/, beside this script

    from monoprior.evaluation.protocol import FrameEvaluator, frame_cameras, scaled_gt_range
    from monoprior.geometry import resize_nearest
    from monoprior.io.datasplit import refuse_test_folders
    from monoprior.io.images import depth_to_uint16_mm, read_mm_png

    # a test set's run folder never chooses anything: refused before it is read
    refuse_test_folders([json.loads((run / "run.json").read_text())["config"]["sequence"]], "used to choose the view confidence",
                        REPO)
    v = run_views(run)
    seq, recs, ids = v["seq"], v["recs"], v["ids"]
    H, W = v["maps"][0].shape
    metrics = json.loads((run / "metrics.json").read_text())
    scale = float((metrics.get("depth_range") or {}).get("scene_scale") or 1.0)
    ev = FrameEvaluator(seq.name, with_prior=False, gt_range_m=scaled_gt_range(scale))  # as the run scored it
    per_sigma = {name: confidences(v["frames"], s) for name, s in SIGMAS.items()}
    rng = np.random.default_rng(0)
    for i in ids:
        written = read_mm_png(run / "depth" / f"{i}.png")
        avg = resize_nearest(depth_to_uint16_mm(np.nan_to_num(per_sigma[TIE][0][i], nan=0.0)), (H, W))
        if not np.array_equal(avg, written):
            raise SystemExit(f"{run}: the averaged depth of frame {i} differs from the run's depth/: not the run's averaging")
        rec = recs[i]
        if rec.depth_path is None:
            continue
        gt = seq.load_depth(rec)
        has = written > 0
        masked = {}
        for name, (_, conf) in per_sigma.items():
            c = np.round(255.0 * np.clip(resize_nearest(conf[i], (H, W)), 0, 1)) / 255.0  # as written
            for q in SHARES:
                masked[f"{name}@{q}"] = np.where(top_share(c, has, q, rng), written, 0).astype(np.uint16)
        for q in SHARES:
            masked[f"random@{q}"] = np.where(top_share(rng.random((H, W)), has, q, rng), written, 0).astype(np.uint16)
        pred_K, gt_K = frame_cameras(rec, written.shape, gt.shape)
        ev.add(i, written, gt, masked=masked, pred_K_33=pred_K, gt_K_33=gt_K)
    res = ev.results()
    frames = res["num_frames"]
    return {"frames": frames, "all": {k: res["depth"]["prediction"][k] for k in ("abs_rel", "delta_125")},
            **{k: {m: r[m] for m in ("abs_rel", "delta_125", "coverage")} for k, r in res["depth_masked"].items()}}


def set_cell(runs: list[dict]) -> dict:
    """A set's cell: the frame-weighted mean of its sequences' figures, and each row's area."""
    n = sum(r["frames"] for r in runs)
    keys = [k for k in runs[0] if k != "frames"]
    cell = {k: {m: sum(r[k][m] * r["frames"] for r in runs) / n for m in ("abs_rel", "delta_125")} for k in keys}
    for name in (*SIGMAS, "random"):
        cell[name] = {"area": float(np.mean([cell[f"{name}@{q}"]["abs_rel"] for q in SHARES])),
                      **{f"abs_rel@{q}": cell[f"{name}@{q}"]["abs_rel"] for q in SHARES}}
    return {"frames": n, "all": cell["all"], "rows": {name: cell[name] for name in (*SIGMAS, "random")},
            "shares": {k: cell[k] for k in keys if "@" in k}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default=str(REPO / "runs" / "estimators"), help="scripts/estimators.py's run folders")
    ap.add_argument("--fresh-runs", default=str(REPO / "runs" / "fresh_rooms"), help="scripts/fresh_rooms.py's run folders")
    ap.add_argument("--out", default=str(REPO / "results"))
    args = ap.parse_args(argv)
    import torch

    from monoprior.evaluation.results import save_result

    torch.set_num_threads(1)
    cells = {}
    for s, root in [*((s, args.runs) for s in VALIDATION), *((s, args.fresh_runs) for s in HELD_OUT)]:
        folder = Path(root) / ROW / s
        runs = sorted(p for p in folder.iterdir() if (p / "run.json").is_file()) if folder.is_dir() else []
        if not runs:
            raise SystemExit(f"{folder}: no run folders (run scripts/estimators.py / scripts/fresh_rooms.py first)")
        cells[s] = set_cell([measure_run(r) for r in runs])
        print(s, json.dumps({k: round(v["area"], 4) for k, v in cells[s]["rows"].items()}),
              f"all {cells[s]['all']['abs_rel']:.4f}", flush=True)
    mean_area = {name: float(np.mean([cells[s]["rows"][name]["area"] for s in VALIDATION])) for name in SIGMAS}
    best = min(SIGMAS, key=lambda n: (round(mean_area[n], 3), n != TIE))
    acts = {s: round(cells[s]["rows"][best]["abs_rel@0.5"], 3) < round(cells[s]["rows"]["random"]["abs_rel@0.5"], 3)
            for s in HELD_OUT}
    print(f"mean area over the validation sets {json.dumps({k: round(v, 4) for k, v in mean_area.items()})}: "
          f"the rule picks sigma {best}; on the held-out sets its 50 % beats random: {acts}", flush=True)
    save_result(args.out, "confidence_check", {"sets": cells, "validation": list(VALIDATION), "held_out": list(HELD_OUT),
                                              "shares": list(SHARES), "mean_area": mean_area, "pick": best, "acts": acts},
                command="python scripts/confidence_check.py")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
