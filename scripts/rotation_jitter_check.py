#!/usr/bin/env python
"""Rotation jitter check: should ``--smooth-poses auto`` smooth poses whose rotations jitter?

Run's default smooths the poses (``--smooth-poses 3``) when their camera centres jitter by more than
2 mm per axis (``monoprior.io.inspect.auto_smoothing``); it never looks at the rotations. The pose-error
table (README "Pose error", validation tails) shows rotation jitter alone costing the default's
combination where the centres are exact: 0.2 degrees per axis, independent per frame, raises its AbsRel
on the ICL-NUIM tail from 0.082 to 0.114, and ``--smooth-poses 3`` brings it back to 0.092; on the TUM tail
it does little either way. A tracker's rotation noise with exact centres passes the 2 mm test.

The trigger: the median rotation residual against the same 7-frame quadratic fit (``pose_jitter``'s
``jitter_rotation_deg``) above :data:`ROTATION_HINT_DEG`. Its value comes from the residuals of the
validation sequences as read (no estimator run), written down here first:

    exact poses     renders 0.023-0.048 deg (ICL-NUIM tail, procedural rooms and halls),
                    ARKit (iPhone door) 0.085 deg, TUM motion capture at 15 fps 0.195 deg
    rotation jitter 0.05 deg: 0.065-0.103; 0.1 deg: 0.12-0.23; 0.2 deg: 0.233-0.324 (TUM)

so 0.15 degrees fires on 0.2 degrees of jitter everywhere, on no render nor the phone, and on the TUM
tail as read (its motion-capture rotations residual 0.195 degrees, where the pose-error table has the
unadapted combination at 0.058 as read and 0.057 smoothed). The check, run's default itself on:

- ``fresh_rooms_f_rotjitter``: the six procedural rooms of fresh batch F (scene indices 7030-7035,
  made on first use as ``scripts/clip_gate.py`` makes its rooms, that nothing has read) with seeded
  independent rotation jitter of 0.2 degrees per axis and exact centres (``--pose-noise 0,0.2``);
- ``tum_val``: the TUM tail, exact, the one validation set of the default rule where the trigger fires
  on poses as read.

Rows: ``default-as-read`` (``--smooth-poses 0``: what run's default does on both sets now, since their
centres' jitter is below 2 mm; the script checks it) and ``default-smoothed`` (``--smooth-poses 3``: what
the trigger makes of them). The decision, written down before any of these cells was measured: the
trigger becomes part of ``--smooth-poses auto`` if the smoothed row's AbsRel on the jittered fresh
rooms (the set's cell over its six rooms, as every check's) is below the as-read row's at three decimals and its TUM tail AbsRel is not above it at
three decimals; otherwise auto stays as it is. Then, with the trigger, the estimators table's cells of
the sets where it fires are measured again. No test set is read. The SUN3D test column of the
estimators table has had an always-smoothed row (``--no-flip --smooth-poses 3``) since before this was
written, and it is better there than the rows as read: known, and not a column here.

It picked ``default-as-read`` (the jittered rooms 0.120 as read, 0.123 smoothed; the TUM tail 0.056
both): ``--smooth-poses auto`` is unchanged. After the pick, ``--diagnostic`` measured the same two
readings without adaptation (run's fallback, ``FALLBACK_ROW``) on the jittered rooms: 0.128 as read,
0.122 smoothed, so the adaptation takes the smoothing's place (README "Pose error").

    OMP_NUM_THREADS=1 python scripts/rotation_jitter_check.py [--rows default-as-read,default-smoothed] [--diagnostic]

Writes results/rotation_jitter_check.json (the residuals of each sequence, the cells, the pick) and
prints the pick. Resumes: a measured cell is kept; processes measuring other rows into it keep each
other's cells.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROTATION_HINT_DEG = 0.15
ROWS = {"default-as-read": 0, "default-smoothed": 3}  # row -> --smooth-poses
# after the pick: the same without adaptation (run's fallback, FALLBACK_ROW), on the jittered rooms alone;
# they decide nothing (does the adaptation take the place of the smoothing?)
DIAGNOSTIC_ROWS = {"no-adapt-as-read": 0, "no-adapt-smoothed": 3}
SETS = ("fresh_rooms_f_rotjitter", "tum_val")
JITTER = "0,0.2"  # --pose-noise: 0 m on the centres, 0.2 degrees per rotation axis, independent per frame


def residuals(sets: dict) -> dict:
    """Per set, each sequence's ``pose_jitter`` as read (the centres' RMS residual in metres, the median
    rotation residual in degrees)."""
    from monoprior.io.inspect import pose_jitter
    from monoprior.io.readers import read_sequence

    out = {}
    for s, seqs in sets.items():
        out[s] = []
        for v in seqs:
            opts = {**v.reader_options, **({"max_frames": v.frames} if v.frames else {})}
            out[s].append({"sequence": str(v.sequence), **pose_jitter(read_sequence(v.sequence, v.format, **opts).poses())})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default=str(REPO / "runs" / "rotation_jitter_check"))
    ap.add_argument("--out", default=str(REPO / "results"))
    ap.add_argument("--rows", default=",".join(ROWS))
    ap.add_argument("--diagnostic", action="store_true", help="measure DIAGNOSTIC_ROWS (on the jittered rooms) instead")
    args = ap.parse_args(argv)

    from clip_gate import fresh_batch, room_sets  # scripts/clip_gate.py, beside this script
    from estimators import estimators  # scripts/estimators.py
    from fresh_rooms import measure_rows  # scripts/fresh_rooms.py
    from monoprior.evaluation.result_tables import DEFAULT_ROW, FALLBACK_ROW
    from monoprior.evaluation.results import save_result
    from monoprior.io.datasplit import load_split
    from monoprior.io.inspect import JITTER_HINT_M
    from monoprior.pipeline.validation import validation_sets, with_reader_option

    split = load_split(REPO / "configs" / "data_split.json")
    rooms, _ = room_sets(split, REPO, *fresh_batch("F"))
    sets = {"fresh_rooms_f_rotjitter": with_reader_option(rooms, "pose_noise", JITTER),
            "tum_val": validation_sets(split, REPO, only=["tum_val"], perturbed=False, native=False).sets["tum_val"]}
    res = residuals(sets)
    for s, rs in res.items():
        for r in rs:
            print(f"{s:24s} {Path(r['sequence']).name:28s} centres {1000 * r['jitter_centre_m']:.2f} mm, "
                  f"rotation {r['jitter_rotation_deg']:.3f} deg", flush=True)
            if r["jitter_centre_m"] > JITTER_HINT_M:
                raise SystemExit(f"{r['sequence']}: its centres jitter above {1000 * JITTER_HINT_M:g} mm, so run's default "
                                 "smooths it already: not a set of this check")
    out, command = Path(args.out), "python scripts/rotation_jitter_check.py"
    data = {"sets": list(SETS), "residuals": res, "rotation_hint_deg": ROTATION_HINT_DEG, "pose_noise": JITTER}
    if args.diagnostic:
        base = estimators()[FALLBACK_ROW]
        wanted = [n for n in args.rows.split(",") if n in DIAGNOSTIC_ROWS] or list(DIAGNOSTIC_ROWS)
        ests = {n: dataclasses.replace(base, smooth_poses=DIAGNOSTIC_ROWS[n]) for n in wanted}
        measure_rows(ests, {SETS[0]: sets[SETS[0]]}, Path(args.runs), out, "rotation_jitter_check", data, command)
        return 0
    base = estimators()[DEFAULT_ROW]
    ests = {n: dataclasses.replace(base, smooth_poses=ROWS[n]) for n in args.rows.split(",") if n}
    rows = measure_rows(ests, sets, Path(args.runs), out, "rotation_jitter_check", data, command)
    if any(s not in (rows.get(n) or {}).get("sets", {}) for n in ROWS for s in SETS):
        print("not every row measured yet: no pick", flush=True)
        return 0
    a = {n: {s: round(rows[n]["sets"][s]["prediction"]["abs_rel"], 3) for s in SETS} for n in ROWS}
    s, r = a["default-smoothed"], a["default-as-read"]
    adopt = s["fresh_rooms_f_rotjitter"] < r["fresh_rooms_f_rotjitter"] and s["tum_val"] <= r["tum_val"]
    pick = "default-smoothed" if adopt else "default-as-read"
    print(f"AbsRel at three decimals {a}: the rule picks {pick} "
          f"({'the rotation trigger joins --smooth-poses auto' if adopt else '--smooth-poses auto stays as it is'})", flush=True)
    save_result(out, "rotation_jitter_check", {"rows": rows, **data, "pick": pick}, command=command)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
