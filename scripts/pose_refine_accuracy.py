#!/usr/bin/env python
"""Pose refinement accuracy: how close ``--refine-poses`` brings perturbed poses to the truth, and how long it takes.

Held out: the first three procedural rooms of fresh batch K (scene indices 7060-7062, made on first use
as ``scripts/clip_gate.py`` makes its rooms, that nothing had read), read as ``monoprior run`` reads a
validation room under three pose errors: ``posenoise`` (5 mm and 0.2 degrees per axis, independent per
frame), ``rotjitter`` (0.2 degrees per axis, exact centres) and ``posedrift`` (``icl_val_posedrift``'s
drift), each with its seed. Each room's poses are refined with ``monoprior.io.pose_refine``'s defaults
(no depth is estimated). Per set, the means over its rooms of: the median error of the relative
rotation between frames three apart (degrees, against the rendered truth), the median error of their
relative camera centre (mm), before and after; the adjustment's seconds and the whole refinement's.

The question it answered first: should the bundle adjustment's solver be the Schur-complement
Levenberg-Marquardt of ``geometry.bundle`` (analytic Jacobians) rather than scipy's ``least_squares``
(``trf`` / ``lsmr``, finite differences; the code at 692cea1)? Written down before either was measured
here (only the benchmark's rendered walk had been seen: 15 s -> 2 s for one round, relative rotation
0.45 -> 0.013 degrees with the new one, 0.027 after scipy's two rounds): the new solver stays if, on each
of the three sets, its mean relative rotation error and its mean relative centre error after refinement
are each at most 10 % above scipy's (or below 0.02 degrees / 0.2 mm) and its adjustment seconds summed
over the nine rooms are lower; otherwise scipy's comes back. Each row is this script run with that
code on the path: ``--row schur`` here, ``--row scipy`` with ``PYTHONPATH`` pointing at a 692cea1
worktree's ``src``. No test set is read.

    OMP_NUM_THREADS=1 python scripts/pose_refine_accuracy.py [--row schur] [--sets a,b]

Writes results/pose_refine_accuracy.json (resumes: a measured row / set is kept) and prints its table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOMS = 3
GAP = 3
SETS = ("fresh_rooms_k_posenoise", "fresh_rooms_k_rotjitter", "fresh_rooms_k_posedrift")


def room_sequences() -> dict:
    """Per set, ``(room folder, pose_noise option)`` of each of its rooms."""
    from clip_gate import fresh_batch, room_sets  # scripts/clip_gate.py, beside this script
    from monoprior.io.datasplit import load_split, refuse_test_folders

    split = load_split(REPO / "configs" / "data_split.json")
    first, _ = fresh_batch("K")
    rooms, drift = room_sets(split, REPO, first, ROOMS)
    refuse_test_folders([vs.sequence for vs in rooms], "used to measure the pose refinement", REPO)
    drift_noise = dict(drift[0].options)["pose_noise"]
    noise = {"fresh_rooms_k_posenoise": "0.005,0.2", "fresh_rooms_k_rotjitter": "0,0.2", "fresh_rooms_k_posedrift": drift_noise}
    return {s: [(vs.sequence, noise[s]) for vs in rooms] for s in SETS}


def relative_errors(poses, truth, gap: int = GAP) -> tuple[float, float]:
    """Median error of the relative rotation (degrees) and of the relative centre (mm) between frames ``gap`` apart."""
    import numpy as np

    from monoprior.geometry.poses import relative_pose_errors_np

    rot, cen = relative_pose_errors_np(poses, truth, gap)
    return float(np.median(rot)), float(1000 * np.median(cen))


def measure(folder: Path, noise: str, work: Path) -> dict:
    import numpy as np

    from monoprior.io.pose_refine import PoseRefineOptions, refine_poses
    from monoprior.io.readers import read_sequence

    truth = np.stack([r.world_T_cam for r in read_sequence(folder).records])
    given_seq = read_sequence(folder, pose_noise=noise)
    given = np.stack([r.world_T_cam for r in given_seq.records])
    t0 = time.perf_counter()
    refined, res = refine_poses(given_seq, work, PoseRefineOptions(threads=1))
    total = time.perf_counter() - t0
    after = np.stack([r.world_T_cam for r in refined.records])
    (rb, cb), (ra, ca) = relative_errors(given, truth), relative_errors(after, truth)
    return {"room": folder.name, "rot_before_deg": rb, "rot_after_deg": ra, "centre_before_mm": cb, "centre_after_mm": ca,
            "adjustment_s": res.seconds.get("adjustment"), "total_s": round(total, 2), "refined": res.refined,
            "points": res.points, "observations": res.observations}


def summary(rooms: list[dict]) -> dict:
    keys = ("rot_before_deg", "rot_after_deg", "centre_before_mm", "centre_after_mm", "adjustment_s", "total_s")
    return {k: round(sum(float(r[k] or 0.0) for r in rooms) / len(rooms), 4) for k in keys}


def decide(rows: dict) -> str | None:
    """The rule of the module docstring, once both rows have every set."""
    if any(s not in rows.get(n, {}) for n in ("schur", "scipy") for s in SETS):
        return None
    new, old = rows["schur"], rows["scipy"]
    ok = all((new[s]["summary"]["rot_after_deg"] <= 1.1 * old[s]["summary"]["rot_after_deg"]
              or new[s]["summary"]["rot_after_deg"] < 0.02)
             and (new[s]["summary"]["centre_after_mm"] <= 1.1 * old[s]["summary"]["centre_after_mm"]
                  or new[s]["summary"]["centre_after_mm"] < 0.2) for s in SETS)
    faster = (sum(r["adjustment_s"] for s in SETS for r in new[s]["rooms"])
              < sum(r["adjustment_s"] for s in SETS for r in old[s]["rooms"]))
    return "schur" if ok and faster else "scipy"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--row", default="schur", help="the label of the solver on the path (schur / scipy)")
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument("--runs", default=str(REPO / "runs" / "pose_refine_accuracy"))
    ap.add_argument("--out", default=str(REPO / "results"))
    args = ap.parse_args(argv)
    from monoprior.evaluation.results import save_result

    out = Path(args.out)
    prev = out / "pose_refine_accuracy.json"
    rows = json.loads(prev.read_text())["data"]["rows"] if prev.is_file() else {}
    seqs = room_sequences()
    for s in [s for s in args.sets.split(",") if s]:
        if s in rows.get(args.row, {}):
            continue
        rooms = [measure(folder, noise, Path(args.runs) / args.row / s / folder.name) for folder, noise in seqs[s]]
        # re-read: another process may have saved its row meanwhile
        rows = json.loads(prev.read_text())["data"]["rows"] if prev.is_file() else rows
        rows.setdefault(args.row, {})[s] = {"rooms": rooms, "summary": summary(rooms)}
        save_result(out, "pose_refine_accuracy", {"rows": rows, "sets": list(SETS), "gap": GAP, "batch": "K", "rooms": ROOMS,
                                                  "pick": decide(rows)}, command="python scripts/pose_refine_accuracy.py")
        print(f"{args.row} {s}: {rows[args.row][s]['summary']}", flush=True)
    pick = decide(rows)
    print(f"pick: {pick}" if pick else "not every cell measured yet: no pick", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
