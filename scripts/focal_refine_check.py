#!/usr/bin/env python
"""Focal refinement check: does ``--refine-poses --refine-focal`` recover what wrong focal lengths cost?

Run's default takes the intrinsics as given, and focal lengths 5 % off raise its AbsRel on the
validation tails by a third up to double (README "Focal length error", ``scripts/focal_error_val.py``).
``--refine-focal`` (``PosesConfig.refine_focal``, with ``--refine-poses``) estimates one factor on fx and
fy per distinct camera in the pose refinement's bundle adjustment (``geometry.bundle.bundle_adjust_np``;
the tracks triangulated again with the focal lengths found so far, ``io.pose_refine``). Explored before
this check on validation data only (the factors found, no AbsRel): on a validation room given 0.95 and
1.05 it found the rendered focal lengths to half a per cent; on both real captures it found longer
ones than their calibration, the same from either start (the calibrated ones, or 1.05 times them):
the TUM tail 1.038-1.040 times its calibration (read from its 256x192 copy in data/; at full
resolution, as the check reads it, 1.016-1.017), the iPhone door 1.027 times ARKit's (standard
deviations under a pixel's noise 0.008 and 0.001: their images and poses agree on it, whatever
causes it: rolling shutter, time offsets, or the calibration). Whether depth is then better or worse
is what the real sets' cells measure.

Sets (nothing has read the fresh rooms; no test set is read):

- ``fresh_rooms_n_focal0.95`` / ``fresh_rooms_n_focal1.05``: the first three procedural rooms of fresh
  batch N (scene indices 7078-7080, made on first use as ``scripts/clip_gate.py`` makes its rooms),
  exact poses, given focal lengths times 0.95 / 1.05 (``--focal-error``);
- ``fresh_rooms_n``: the same rooms with their focal lengths as rendered (where the focal lengths are right);
- ``tum_val_focal1.05`` / ``record3d_door_focal1.05``, ``tum_val`` / ``record3d_door``: the TUM tail and
  the iPhone door (validation sets, real captures) given 1.05 and as calibrated, reported beside the rule:
  whether a real capture's images and poses tell its focal length.

Rows (every one run's default, ``DEFAULT_ROW``, its poses' options pinned as measured): ``default`` (the
poses and focal lengths as given: ``--no-refine-poses-auto``), ``default-refined`` (``--refine-poses``),
``default-refined-focal`` (``--refine-poses --refine-focal``). The calibrated real sets' ``default`` cells
are not measured (they are run's default as read: the estimators table's cells).

The rule, written down before any of these cells was measured: README recommends ``--refine-poses
--refine-focal`` for nominal focal lengths if, over the two fresh-room focal-error sets, it recovers at
least half of what the error costs, ``mean(default(F) - refined-focal(F)) >= 0.5 * mean(default(F) -
default(exact))`` at three decimals, and on the exact rooms it is no worse than ``default-refined`` by
more than 0.003 (``GUARD_TOLERANCE``, the refinement checks' tolerance); otherwise it is documented as
not recovering. Either way it stays an option (run's default does not refine the poses of a capture
whose centres do not jitter).

The rule does not recommend it: on the rooms it found the rendered focal lengths to about a per cent
from every start (0.993-1.013), recovered 0.005 of the errors' 0.009 cost, but as rendered it scored
0.093 against ``--refine-poses``' 0.083 (one short, rotation-dominated room predicted too near whatever
the focal length: a focal length too short had hidden it). On the real captures, deciding nothing,
it recovered most of a 5 % error (TUM 0.111 -> 0.078, the door 0.075 -> 0.063) and, as calibrated,
found 1.016 (TUM) and 1.027 (the door) times their calibration.

    OMP_NUM_THREADS=1 python scripts/focal_refine_check.py [--rows default,default-refined,default-refined-focal] [--sets a,b]

Writes results/focal_refine_check.json (the cells, each refined run's record with the factors found,
the rule's figures and verdict). Resumes: a measured cell is kept; processes measuring other rows or sets
into it keep each other's cells.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROWS = ("default", "default-refined", "default-refined-focal")
BATCH, ROOMS = "N", 3  # the first three rooms of fresh batch N
FACTORS = (0.95, 1.05)
ROOM_SETS = ("fresh_rooms_n_focal0.95", "fresh_rooms_n_focal1.05", "fresh_rooms_n")
REAL_SETS = ("tum_val_focal1.05", "record3d_door_focal1.05", "tum_val", "record3d_door")
FROM_ESTIMATORS = {"default": ("tum_val", "record3d_door")}  # run's default as read: the estimators table's cells
GUARD_TOLERANCE = 0.003
RECOVERED = 0.5  # the share of the focal error's cost the rule asks for


def check_sets() -> dict:
    """Every set of the module docstring, as ``monoprior run`` reads it."""
    from clip_gate import fresh_batch, room_sets  # scripts/clip_gate.py, beside this script
    from monoprior.io.datasplit import load_split, refuse_test_folders
    from monoprior.pipeline.validation import validation_sets, with_reader_option

    split = load_split(REPO / "configs" / "data_split.json")
    first, _ = fresh_batch(BATCH)
    rooms, _ = room_sets(split, REPO, first, ROOMS)
    v = validation_sets(split, REPO, only=["tum_val", "record3d_door"], perturbed=False).sets
    sets = {**{f"fresh_rooms_n_focal{f:g}": with_reader_option(rooms, "focal_error", f) for f in FACTORS}, "fresh_rooms_n": rooms,
            "tum_val_focal1.05": with_reader_option(v["tum_val"], "focal_error", 1.05),
            "record3d_door_focal1.05": with_reader_option(v["record3d_door"], "focal_error", 1.05), **v}
    # a test set's sequence chooses nothing: refused in one line before anything of it is read
    refuse_test_folders([vs.sequence for seqs in sets.values() for vs in seqs], "used to judge --refine-focal", REPO)
    return sets


def rule(rows: dict) -> tuple[str, dict]:
    """The module docstring's rule on the measured cells: ``("recommended" | "not recovering", figures)``."""
    a = {n: {s: round(rows[n]["sets"][s]["prediction"]["abs_rel"], 3) for s in ROOM_SETS} for n in ROWS}
    wrong = ROOM_SETS[:2]
    cost = round(sum(a["default"][s] - a["default"]["fresh_rooms_n"] for s in wrong) / len(wrong), 3)
    gain = round(sum(a["default"][s] - a["default-refined-focal"][s] for s in wrong) / len(wrong), 3)
    guard = a["default-refined-focal"]["fresh_rooms_n"] <= a["default-refined"]["fresh_rooms_n"] + GUARD_TOLERANCE
    ok = cost > 0 and gain >= RECOVERED * cost and guard
    return ("recommended" if ok else "not recovering"), {"abs_rel": a, "cost": cost, "recovered": gain, "guard_kept": guard}


def copy_default_cells(est, name: str, out: Path, data: dict, command: str) -> None:
    """The ``default`` row's cells of :data:`FROM_ESTIMATORS` as results/estimators.json stores row ``name``'s."""
    from monoprior.evaluation.results import save_result

    table = json.loads((REPO / "results" / "estimators.json").read_text())["data"]["rows"][name]["sets"]
    path = out / "focal_refine_check.json"
    rows = json.loads(path.read_text())["data"]["rows"] if path.is_file() else {}
    r = rows.setdefault("default", {"run_args": est.run_args(), "sets": {}})
    for s in FROM_ESTIMATORS["default"]:
        r["sets"][s] = {"prediction": table[s]["prediction"], "from": f"results/estimators.json {name}"}
    save_result(out, "focal_refine_check", {"rows": rows, **data}, command=command)


def main(argv=None) -> int:
    from fresh_rooms import check_arguments, measure_rows  # scripts/fresh_rooms.py

    args = check_arguments(__doc__, "focal_refine_check", ROWS, sets_help="default: every set of the module docstring", argv=argv)
    from estimators import estimators  # scripts/estimators.py
    from monoprior.evaluation.result_tables import DEFAULT_ROW
    from monoprior.evaluation.results import save_result
    from pose_refine_check import refinement_records  # scripts/pose_refine_check.py

    sets = check_sets()
    wanted = {s: sets[s] for s in (args.sets.split(",") if args.sets else sets) if s}
    base = dataclasses.replace(estimators()[DEFAULT_ROW], scaled_trigger=True)
    ests = {"default": dataclasses.replace(base, refine_poses="off"),
            "default-refined": dataclasses.replace(base, refine_poses=True),
            "default-refined-focal": dataclasses.replace(base, refine_poses=True, refine_focal=True)}
    ests = {n: ests[n] for n in args.rows.split(",") if n}
    out, runs, command = Path(args.out), Path(args.runs), "python scripts/focal_refine_check.py"
    data = {"sets": [*ROOM_SETS, *REAL_SETS], "factors": list(FACTORS), "batch": BATCH, "rooms": ROOMS,
            "guard_tolerance": GUARD_TOLERANCE, "recovered_share": RECOVERED}
    if "default" in ests:  # run's default as read, stored by the estimators table (the trigger is quiet on both)
        copy_default_cells(ests["default"], DEFAULT_ROW, out, data, command)
    skip = {(n, s) for n, ss in FROM_ESTIMATORS.items() for s in ss}
    for name, est in ests.items():  # one row at a time, its real sets after its rooms
        mine = {s: seqs for s, seqs in wanted.items() if (name, s) not in skip}
        rows = measure_rows({name: est}, mine, runs, out, "focal_refine_check", data, command)
    rows = json.loads((out / "focal_refine_check.json").read_text())["data"]["rows"]
    data["refinement"] = {n: refinement_records(runs, sets, row=n) for n in ("default-refined", "default-refined-focal")}
    if any(s not in (rows.get(n) or {}).get("sets", {}) for n in ROWS for s in ROOM_SETS):
        print("not every room cell measured yet: no verdict", flush=True)
        save_result(out, "focal_refine_check", {"rows": rows, **data}, command=command)
        return 0
    verdict, figures = rule(rows)
    print(f"AbsRel at three decimals {figures}: --refine-focal is {verdict}", flush=True)
    save_result(out, "focal_refine_check", {"rows": rows, **data, **figures, "verdict": verdict}, command=command)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
