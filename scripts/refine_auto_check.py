#!/usr/bin/env python
"""Refinement trigger check: should ``monoprior run`` refine the poses by default where they jitter?

``scripts/pose_refine_check.py`` kept ``--refine-poses`` an option: on fresh batch J it lowered run's
default error under 5 mm / 0.2 degree jitter (0.068 -> 0.059) and under 0.2 degree rotation jitter, but
on the TUM tail as read (real motion capture, whose centres jitter by well under 2 mm) the refined poses
let the adaptation keep weights that are worse there (0.056 -> 0.077). ``--refine-poses-auto``
(``PosesConfig.auto``) refines only where the poses' camera centres jitter by more than 2 mm per axis as
read: the trigger of ``--smooth-poses auto`` (``monoprior.io.inspect.auto_smoothing``; ``monoprior inspect``'s
"pose jitter"), which the TUM tail as read, the iPhone door, exact renders and ICL-NUIM's drift stay below.
It then smooths what the refined poses still jitter, as auto smoothing does. Batch J's cells prompted this
question, so they cannot decide it.

Held out: the first three procedural rooms of fresh batch L (scene indices 7066-7068, made on first use as
``scripts/clip_gate.py`` makes its rooms, that nothing has read), as ``monoprior run`` reads a validation
room, under two tracker jitters that fire the trigger: ``posenoise`` (``tum_val_posenoise``'s 5 mm and 0.2
degrees per axis, independent per frame) and ``mild`` (3 mm and 0.1 degrees, just above the trigger).
Guard: the TUM tail with ``tum_val_posenoise``'s jitter (the one set of the default rule where the trigger
fires; a training source's room, where the explicit refinement lost). On every other set of the default
rule (the TUM and ICL-NUIM tails as read, the validation rooms, the ICL-NUIM tail under drift, the iPhone
door) and on the batch L rooms exact, the trigger's jitter is measured and recorded; where it stays below
2 mm the auto row runs exactly as the default there (nothing is refined), and any such set where it fires
is measured as a guard too.

Rows: ``default`` (run's default, ``DEFAULT_ROW``) and ``default-refine-auto`` (the same with
``--refine-poses-auto``). The decision, written down before any of these cells was measured:
``--refine-poses-auto`` becomes run's default if its mean AbsRel over the two jittered fresh sets is below
the default's at three decimals and no guard cell is above the default's by more than 0.003 (the
adaptation's run-to-run range on one machine, README's seeds table); otherwise it stays an option. Each
set's cell is the frame-weighted mean over its sequences, as in every check. No test set is read.

    OMP_NUM_THREADS=1 python scripts/refine_auto_check.py [--rows default,default-refine-auto] [--sets a,b]

Writes results/refine_auto_check.json (the cells, the trigger's jitter on every set, each refined run's
record, the pick) and prints the pick. Resumes: a measured cell is kept; processes measuring other rows or
sets into it keep each other's cells.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROWS = ("default", "default-refine-auto")
BATCH, ROOMS = "L", 3  # the first three rooms of fresh batch L
PERTURBED = {"fresh_rooms_l_posenoise": "0.005,0.2", "fresh_rooms_l_mild": "0.003,0.1"}
GUARDS = ("tum_val_posenoise",)
# the default rule's other sets and the exact rooms: the trigger's jitter is recorded; measured only where it fires
QUIET = ("fresh_rooms_l", "tum_val", "icl_val", "synthetic_val", "icl_val_posedrift", "record3d_door")
GUARD_TOLERANCE = 0.003


def check_sets() -> dict:
    """Every set of the module docstring, as ``monoprior run`` reads it."""
    from clip_gate import fresh_batch, room_sets  # scripts/clip_gate.py, beside this script
    from monoprior.io.datasplit import load_split, refuse_test_folders
    from monoprior.pipeline.validation import validation_sets, with_reader_option

    split = load_split(REPO / "configs" / "data_split.json")
    first, _ = fresh_batch(BATCH)
    rooms, _ = room_sets(split, REPO, first, ROOMS)
    v = validation_sets(split, REPO, only=[s for s in (*GUARDS, *QUIET) if s != "fresh_rooms_l"]).sets
    sets = {**{name: with_reader_option(rooms, "pose_noise", noise) for name, noise in PERTURBED.items()},
            "fresh_rooms_l": rooms, **v}
    # a test set's sequence chooses nothing: refused in one line before anything of it is read
    refuse_test_folders([vs.sequence for seqs in sets.values() for vs in seqs], "used to choose whether run refines poses", REPO)
    return sets


def trigger_jitter(sets: dict) -> dict:
    """Per set, each sequence's camera-centre jitter as run reads it (metres per axis; None where it cannot
    be measured) and whether ``--refine-poses-auto`` fires on it."""
    from monoprior.io.inspect import auto_smoothing
    from monoprior.io.readers import read_sequence

    out = {}
    for s, seqs in sets.items():
        rows = []
        for vs in seqs:
            k, j = auto_smoothing(read_sequence(vs.sequence, format=vs.format, **vs.reader_options))
            rows.append({"sequence": vs.sequence.name, "jitter_m": j, "fires": bool(k)})
        out[s] = rows
    return out


def pick(rows: dict, guards: tuple) -> tuple[str, dict]:
    """The rule of the module docstring on the measured cells: ``(row, AbsRel at three decimals)``."""
    from pose_refine_check import guarded_pick  # scripts/pose_refine_check.py: the same rule

    return guarded_pick(rows, "default", "default-refine-auto", tuple(PERTURBED), guards, GUARD_TOLERANCE)


def main(argv=None) -> int:
    from fresh_rooms import check_arguments, measure_rows  # scripts/fresh_rooms.py

    args = check_arguments(__doc__, "refine_auto_check", ROWS, sets_help="default: the jittered rooms and every guard", argv=argv)
    from estimators import estimators  # scripts/estimators.py
    from monoprior.evaluation.result_tables import DEFAULT_ROW
    from pose_refine_check import refinement_records, save_pick  # scripts/pose_refine_check.py

    sets = check_sets()
    jitter = trigger_jitter(sets)
    fired = tuple(s for s in QUIET if any(r["fires"] for r in jitter[s]))
    guards = (*GUARDS, *fired)
    print("trigger: " + "; ".join(f"{s} {'fires' if any(r['fires'] for r in rs) else 'quiet'} "
                                  f"(max {max((r['jitter_m'] or 0) for r in rs) * 1000:.2f} mm)" for s, rs in jitter.items()), flush=True)
    measured = (*PERTURBED, *guards)
    wanted = {s: sets[s] for s in (args.sets.split(",") if args.sets else measured) if s}
    base = estimators()[DEFAULT_ROW]
    # the rows as measured, whatever run's default has become since (it counts a close-up's jitter at its scale)
    base = dataclasses.replace(base, scaled_trigger=False)
    ests = {"default": dataclasses.replace(base, refine_poses="off"), "default-refine-auto": dataclasses.replace(base, refine_poses="auto")}
    ests = {n: ests[n] for n in args.rows.split(",") if n}
    out, runs, command = Path(args.out), Path(args.runs), "python scripts/refine_auto_check.py"
    data = {"sets": list(measured), "perturbed": PERTURBED, "guards": list(guards), "guard_tolerance": GUARD_TOLERANCE,
            "batch": BATCH, "rooms": ROOMS, "trigger": jitter}
    rows = measure_rows(ests, wanted, runs, out, "refine_auto_check", data, command)
    data["refinement"] = refinement_records(runs, {s: sets[s] for s in measured}, row="default-refine-auto")
    return save_pick(out, "refine_auto_check", rows, data, command, ROWS, measured, lambda r: pick(r, guards),
                     "--refine-poses-auto")


if __name__ == "__main__":
    raise SystemExit(main())
