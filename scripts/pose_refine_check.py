#!/usr/bin/env python
"""Pose refinement check: should ``monoprior run`` bundle-adjust the given poses (``--refine-poses``) by default?

``--refine-poses`` (``monoprior.io.pose_refine``) matches SIFT tracks across the sequence's own frames and
bundle-adjusts the poses, each held near its given value (0.5 degrees, 5 mm). Explored first on the
validation tails alone, without adaptation (run's blend fallback, ``--no-adapt``): the relative
rotations of the ICL-NUIM tail under drift came from 0.19 to 0.12 degrees off (3 frames apart; 0.14 with
a 2 mm prior, which is why the prior is 5 mm), AbsRel 0.127 -> 0.106; the TUM tail with 5 mm / 0.2 degree
jitter 0.080 -> 0.087 (13 of its 15 keyframes better, one far worse, where the plane sweep fails on both
readings); the TUM tail as read (real motion capture) 0.084 -> 0.088, the plane sweep alone on it 0.159 ->
0.153; the exact ICL-NUIM tail 0.102 -> 0.105 (feature noise moves exact poses). With run's default (adaptation)
on the TUM tail as read (the 256x192 copy of the training data's folder, not the guard's native
frames): 0.056 -> 0.067, because with the refined poses the adaptation's held-out gain passes the gate
that keeps the initial weights as read (chosen step 240 against 0), and the adapted weights are worse
there. So the TUM guard below is expected to fail; its native cell is measured all the same. Those
cells prompted this check and decide nothing.

Held out: the first three procedural rooms of fresh batch J (scene indices 7054-7056, made on first use
as ``scripts/clip_gate.py`` makes its rooms, that nothing has read), as ``monoprior run`` reads a
validation room, under two pose errors a tracker leaves: ``posenoise`` (``tum_val_posenoise``'s jitter: 5 mm
and 0.2 degrees per axis, independent per frame; run's default smooths these) and ``rotjitter`` (0.2 degrees
per axis with exact centres, which run's default reads as they are). Guards: the same rooms exact, the
TUM tail as read (real motion capture) and the iPhone door (real ARKit poses). (First written with all six
rooms and ``icl_val_posedrift``'s drift as a third error; cut to this, for the session's time, before any
cell had been measured: a room takes about five minutes with the default's adaptation.)

Rows: ``default`` (run's default, ``DEFAULT_ROW``) and ``default-refined`` (the same with ``--refine-poses``).
The decision, written down before any of these cells was measured: ``--refine-poses`` becomes run's default
if its mean AbsRel over the two perturbed fresh sets is below the default's at three decimals and no
guard cell is above the default's by more than 0.003 (the adaptation's run-to-run range on one machine,
README's seeds table); otherwise it stays an option. Each set's cell is the frame-weighted mean over its
sequences, as in every check. No test set is read.

The refined row was measured whole a third time after the bundle adjustment's solver changed
(Levenberg-Marquardt with the points' Schur complement instead of scipy's ``least_squares``, chosen by
``scripts/pose_refine_accuracy.py``): with scipy's solver it had read 0.061 / 0.055 / 0.060 / 0.071 /
0.065 on the five sets (its TUM and iPhone cells after the refinement's minutes, 176 s and 213 s
there, had been found counting against the adaptation's 300 s budget, which now starts after the
refinement), with the current one 0.059 / 0.055 / 0.056 / 0.077 / 0.066: the pick is the same.

    OMP_NUM_THREADS=1 python scripts/pose_refine_check.py [--rows default,default-refined] [--sets a,b]

Writes results/pose_refine_check.json (the cells, each refined run's record, the pick) and prints the pick.
Resumes: a measured cell is kept; processes measuring other rows or sets into it keep each other's cells.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROWS = ("default", "default-refined")
PERTURBED = {"fresh_rooms_j_posenoise": "0.005,0.2", "fresh_rooms_j_rotjitter": "0,0.2"}
ROOMS = 3  # the first three rooms of fresh batch J
GUARDS = ("fresh_rooms_j", "tum_val", "record3d_door")
SETS = (*PERTURBED, *GUARDS)
GUARD_TOLERANCE = 0.003


def check_sets() -> dict:
    """The five sets of the module docstring, as ``monoprior run`` reads them."""
    from clip_gate import fresh_batch, room_sets  # scripts/clip_gate.py, beside this script
    from monoprior.io.datasplit import load_split, refuse_test_folders
    from monoprior.pipeline.validation import validation_sets, with_reader_option

    split = load_split(REPO / "configs" / "data_split.json")
    first, _ = fresh_batch("J")
    rooms, _ = room_sets(split, REPO, first, ROOMS)
    v = validation_sets(split, REPO, only=["tum_val", "record3d_door"]).sets
    sets = {**{name: with_reader_option(rooms, "pose_noise", noise) for name, noise in PERTURBED.items()},
            "fresh_rooms_j": rooms, "tum_val": v["tum_val"], "record3d_door": v["record3d_door"]}
    # a test set's sequence chooses nothing: refused in one line before anything of it is read
    refuse_test_folders([vs.sequence for seqs in sets.values() for vs in seqs], "used to choose whether run refines poses", REPO)
    return sets


def refinement_records(runs: Path, sets: dict, row: str = "default-refined") -> dict:
    """Per set, each refined run's (``row``'s) ``pose_refine/refined.json`` result (what the refinement did)."""
    out = {}
    for s, seqs in sets.items():
        recs = []
        for k, vs in enumerate(seqs):
            f = runs / row / s / f"{k}_{vs.sequence.name}" / "pose_refine" / "refined.json"
            if f.is_file():
                recs.append(json.loads(f.read_text())["result"])
        if recs:
            out[s] = recs
    return out


def guarded_pick(rows: dict, base: str, candidate: str, perturbed: tuple, guards: tuple,
                 tolerance: float = GUARD_TOLERANCE) -> tuple[str, dict]:
    """``(row, AbsRel at three decimals)``: ``candidate`` if its mean AbsRel over ``perturbed`` is below
    ``base``'s at three decimals and no cell of ``guards`` is above ``base``'s by more than ``tolerance``,
    else ``base`` (this script's rule, and ``refine_auto_check.py``'s)."""
    sets = (*perturbed, *guards)
    a = {n: {s: round(rows[n]["sets"][s]["prediction"]["abs_rel"], 3) for s in sets} for n in (base, candidate)}
    mean = {n: round(sum(a[n][s] for s in perturbed) / len(perturbed), 3) for n in (base, candidate)}
    better = mean[candidate] < mean[base]
    guarded = all(a[candidate][s] <= a[base][s] + tolerance for s in guards)
    return (candidate if better and guarded else base), {"abs_rel": a, "perturbed_mean": mean}


def pick(rows: dict) -> tuple[str, dict]:
    """The rule of the module docstring on the measured cells: ``(row, AbsRel at three decimals)``."""
    return guarded_pick(rows, "default", "default-refined", tuple(PERTURBED), GUARDS)


def main(argv=None) -> int:
    from fresh_rooms import check_arguments  # scripts/fresh_rooms.py

    args = check_arguments(__doc__, "pose_refine_check", ROWS, ",".join(SETS), argv=argv)

    from estimators import estimators  # scripts/estimators.py
    from fresh_rooms import measure_rows  # scripts/fresh_rooms.py
    from monoprior.evaluation.result_tables import DEFAULT_ROW

    sets = check_sets()
    wanted = {s: sets[s] for s in args.sets.split(",") if s}
    base = estimators()[DEFAULT_ROW]
    # the rows as measured, whatever run's default has become since (it refines jittering poses, counting a
    # close-up's jitter at its scale): the default then read the poses as given, the other refined them all
    base = dataclasses.replace(base, scaled_trigger=False)
    ests = {"default": dataclasses.replace(base, refine_poses="off"), "default-refined": dataclasses.replace(base, refine_poses=True)}
    ests = {n: ests[n] for n in args.rows.split(",") if n}
    out, runs, command = Path(args.out), Path(args.runs), "python scripts/pose_refine_check.py"
    data = {"sets": list(SETS), "perturbed": PERTURBED, "guards": list(GUARDS), "guard_tolerance": GUARD_TOLERANCE,
            "batch": "J", "rooms": ROOMS}
    rows = measure_rows(ests, wanted, runs, out, "pose_refine_check", data, command)
    data["refinement"] = refinement_records(runs, sets)
    return save_pick(out, "pose_refine_check", rows, data, command, ROWS, SETS, pick, "--refine-poses")


def save_pick(out: Path, name: str, rows: dict, data: dict, command: str, names, sets, pick_rows, option: str) -> int:
    """Save a refinement check's result ``name`` (``data`` beside the ``rows``), with the rule's pick
    (``pick_rows(rows) -> (row, figures)``) once each row of ``names`` has every one of ``sets``; print what
    it decides."""
    from monoprior.evaluation.results import save_result

    if any(s not in (rows.get(n) or {}).get("sets", {}) for n in names for s in sets):
        print("not every cell measured yet: no pick", flush=True)
        save_result(out, name, {"rows": rows, **data}, command=command)
        return 0
    row, figures = pick_rows(rows)
    print(f"AbsRel at three decimals {figures}: the rule picks {row} "
          f"({option + (' becomes run default' if row != 'default' else ' stays an option')})", flush=True)
    save_result(out, name, {"rows": rows, **data, **figures, "pick": row}, command=command)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
