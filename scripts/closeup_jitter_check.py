#!/usr/bin/env python
"""Close-up jitter check: should run's jitter trigger be measured at the depth range's scale?

Run's default measures the poses' jitter (the camera centres' residual against a 7-frame quadratic fit,
``monoprior inspect``'s "pose jitter") twice. Its trigger (``--refine-poses-auto``, ``--smooth-poses
auto``) compares it in metres as read against 2 mm; its adaptation's gate compares it times the run's
depth-range scale, since ``--depth-range auto`` scales a close-up up into the trained planes and the
pseudo-labels then feel the jitter scaled up. On a close-up (the iPhone door: scale about 6) poses that
jitter by 0.3-2 mm therefore pass the trigger unrefined and unsmoothed and then fail the gate, so run
falls back to its unadapted combination. ``--scaled-jitter-trigger`` (``PosesConfig.scaled_trigger``, now the default)
measures the trigger as the gate does, at the run's depth-range scale where that is above 1 (rooms and
halls are unchanged): such poses are refined (and smoothed where they still jitter), and the gate then reads those.
No data prompted this: the two comparisons disagree by construction.

Held out, nothing has read them, both under 1 mm and 0.05 degrees of independent jitter per pose and
axis (``pose_noise 0.001,0.05``: below the trigger as read, above it at a close-up's scale):

- ``record3d_door_jitter``: the iPhone LiDAR door (the default rule's real held-out source; its poses as
  read jitter by 0.18 mm, quiet either way) with that jitter;
- ``fresh_rooms_m_closeup_jitter``: the first three procedural rooms of fresh batch M (scene indices
  7072-7074, made on first use as ``scripts/clip_gate.py`` makes its rooms), read at an eighth of their
  size (translations times 0.125, depth divided by 8: a 2-3 m room becomes a 25-40 cm model of one, its
  images unchanged, so the monocular prior misjudges its scale as it would a tabletop scene's), with
  that jitter.

Guards: every set of the default rule (the TUM and ICL-NUIM tails, the validation rooms, the TUM tail
under jitter, the ICL-NUIM tail under drift, the iPhone door), the validation halls and the batch M rooms
at an eighth of their size exact: the trigger's decision is recorded on each as the default and as the
candidate take it; a set where they differ is measured as a guard (on the others the two rows run the
same and are not measured).

Rows: ``default`` (run's default, ``DEFAULT_ROW``, as it was: ``--no-scaled-jitter-trigger``) and
``default-scaled-trigger`` (the same with ``--scaled-jitter-trigger``). The decision, written down before any of these cells was measured:
``--scaled-jitter-trigger`` becomes run's default if its mean AbsRel over the two jittered close-up sets
is below the default's at three decimals and no guard cell is above the default's by more than 0.003
(``scripts/pose_refine_check.guarded_pick``, the rule of the two refinement checks); otherwise it stays
an option. No test set is read.

It picked ``--scaled-jitter-trigger`` (mean 0.132 -> 0.068: the door 0.116 -> 0.067, the miniature rooms
0.148 -> 0.068; no guard: the two triggers agree on every other set), and run's default measures its
trigger at the depth range's scale. As read the jittered close-ups failed the adaptation's gate (4.1-7.2
mm at their scales of 4.8-8.5) and ran unadapted; with it their poses were refined (median reprojection
error 1.1-2.7 -> 0.2-0.4 px; then below the trigger at their scale, so not smoothed), and every one adapted.

    OMP_NUM_THREADS=1 python scripts/closeup_jitter_check.py [--rows default,default-scaled-trigger] [--sets a,b]

Writes results/closeup_jitter_check.json (the cells, the trigger on every set, each refined run's
record, the pick) and prints the pick. Resumes: a measured cell is kept; processes measuring other rows
or sets into it keep each other's cells.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROWS = ("default", "default-scaled-trigger")
BATCH, ROOMS = "M", 3  # the first three rooms of fresh batch M
MINIATURE = 0.125  # the rooms read at an eighth of their size
JITTER = "0.001,0.05"
PERTURBED = ("record3d_door_jitter", "fresh_rooms_m_closeup_jitter")
# every set of the default rule, the halls and the exact miniature rooms: measured only where the rows' triggers differ
QUIET = ("tum_val", "icl_val", "synthetic_val", "tum_val_posenoise", "icl_val_posedrift", "record3d_door",
         "synthetic_far_val", "fresh_rooms_m_closeup")
GUARD_TOLERANCE = 0.003


def miniature(seqs: list) -> list:
    """Validation rooms read at :data:`MINIATURE` of their size (translations times it, depth divided by it)."""
    from monoprior.pipeline.validation import with_reader_option

    return with_reader_option(with_reader_option(seqs, "scale", MINIATURE), "depth_scale", 1000.0 / MINIATURE)


def check_sets() -> dict:
    """Every set of the module docstring, as ``monoprior run`` reads it."""
    from clip_gate import fresh_batch, room_sets  # scripts/clip_gate.py, beside this script
    from monoprior.io.datasplit import load_split, refuse_test_folders
    from monoprior.pipeline.validation import validation_sets, with_reader_option

    split = load_split(REPO / "configs" / "data_split.json")
    first, _ = fresh_batch(BATCH)
    rooms, _ = room_sets(split, REPO, first, ROOMS)
    v = validation_sets(split, REPO, only=[s for s in QUIET if s != "fresh_rooms_m_closeup"]).sets
    small = miniature(rooms)
    sets = {"record3d_door_jitter": with_reader_option(v["record3d_door"], "pose_noise", JITTER),
            "fresh_rooms_m_closeup_jitter": with_reader_option(small, "pose_noise", JITTER),
            **v, "fresh_rooms_m_closeup": small}
    # a test set's sequence chooses nothing: refused in one line before anything of it is read
    refuse_test_folders([vs.sequence for seqs in sets.values() for vs in seqs], "used to choose run's jitter trigger", REPO)
    return sets


def trigger(sets: dict) -> dict:
    """Per set, each sequence's camera-centre jitter as read, the depth-range scale the candidate compares
    it at, and whether the trigger fires for the default and for the candidate."""
    from monoprior.io.inspect import auto_smoothing
    from monoprior.io.readers import read_sequence
    from monoprior.pipeline.config import RunConfig
    from monoprior.pipeline.job import trigger_scale

    out = {}
    for s, seqs in sets.items():
        rows = []
        for vs in seqs:
            seq = read_sequence(vs.sequence, format=vs.format, **vs.reader_options)
            cfg = RunConfig.from_options(str(vs.sequence), str(REPO / "runs" / "unused"))
            cfg = dataclasses.replace(cfg, poses=dataclasses.replace(cfg.poses, scaled_trigger=True))
            scale = trigger_scale(cfg, seq)
            k0, j = auto_smoothing(seq)
            k1, _ = auto_smoothing(seq, scale)
            rows.append({"sequence": vs.sequence.name, "jitter_m": j, "scale": scale, "fires": bool(k0), "fires_scaled": bool(k1)})
        out[s] = rows
    return out


def main(argv=None) -> int:
    from fresh_rooms import check_arguments, measure_rows  # scripts/fresh_rooms.py

    args = check_arguments(__doc__, "closeup_jitter_check", ROWS, sets_help="default: the jittered close-ups and every guard", argv=argv)
    from estimators import estimators  # scripts/estimators.py
    from monoprior.evaluation.result_tables import DEFAULT_ROW
    from pose_refine_check import guarded_pick, refinement_records, save_pick  # scripts/pose_refine_check.py

    sets = check_sets()
    fired = trigger(sets)
    guards = tuple(s for s in QUIET if any(r["fires"] != r["fires_scaled"] for r in fired[s]))
    print("trigger: " + "; ".join(f"{s} as read {sum(r['fires'] for r in rs)}/{len(rs)}, scaled {sum(r['fires_scaled'] for r in rs)}/{len(rs)} "
                                  f"(jitter max {max((r['jitter_m'] or 0) for r in rs) * 1000:.2f} mm, scale max "
                                  f"{max(r['scale'] for r in rs):.3g})" for s, rs in fired.items()), flush=True)
    measured = (*PERTURBED, *guards)
    wanted = {s: sets[s] for s in (args.sets.split(",") if args.sets else measured) if s}
    base = estimators()[DEFAULT_ROW]
    # the rows by their options (run's default before the check, and now): what they measured, whatever the default
    ests = {"default": dataclasses.replace(base, scaled_trigger=False), "default-scaled-trigger": dataclasses.replace(base, scaled_trigger=True)}
    ests = {n: ests[n] for n in args.rows.split(",") if n}
    out, runs, command = Path(args.out), Path(args.runs), "python scripts/closeup_jitter_check.py"
    data = {"sets": list(measured), "jitter": JITTER, "miniature": MINIATURE, "guards": list(guards),
            "guard_tolerance": GUARD_TOLERANCE, "batch": BATCH, "rooms": ROOMS, "trigger": fired}
    rows = measure_rows(ests, wanted, runs, out, "closeup_jitter_check", data, command)
    data["refinement"] = refinement_records(runs, {s: sets[s] for s in measured}, row="default-scaled-trigger")

    def pick(r):
        return guarded_pick(r, "default", "default-scaled-trigger", PERTURBED, guards, GUARD_TOLERANCE)

    return save_pick(out, "closeup_jitter_check", rows, data, command, ROWS, measured, pick, "--scaled-jitter-trigger")


if __name__ == "__main__":
    raise SystemExit(main())
