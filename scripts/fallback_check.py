#!/usr/bin/env python
"""Fallback check: which combination should ``monoprior run`` use where it cannot adapt?

Run's fallback (``--online``, a single keyframe tuple, poses that jitter: ``FALLBACK_ROW``, the default
without its adaptation) is ``--hybrid-mode frame --flip``, the default rule's pick over the rows without
adaptation, a pick that its five room-scale columns make (the two tails, whose rooms trained the network,
weigh most). On the sources no training read, fill and blend beat it: the procedural rooms and the iPhone
capture (the estimators table) and the fresh rooms (``scripts/fresh_rooms.py``, which prompted this and so
cannot decide it). This decides it on held-out data only, as the issue asks selection to:

- ``synthetic_val`` and ``record3d_door``: the default rule's held-out sources (cells of the estimators
  table, ``python scripts/estimators.py --only hybrid-fill-flip,hybrid-blend-flip --no-test``);
- ``fresh_rooms_b`` and ``fresh_rooms_b_posedrift``: six more procedural rooms that nothing has read
  (scene indices 7006-7011, made on first use as ``scripts/clip_gate.py`` makes its rooms), exact and
  under ``icl_val_posedrift``'s pose error.

Rows: ``hybrid-frame-flip`` (the fallback now), ``hybrid-fill-flip``, ``hybrid-blend-flip`` (the same
with the other combination). The decision, written down before any of the new cells was measured: the
row with the lowest mean AbsRel over the four sets, at three decimals (a tie keeps the fallback), is
run's fallback; the rule's six sets are reported beside it and decide nothing. Another row picked:
run's fallback path takes that combination (a change of its own, with ``fallback_rule_pick``). No test
set is read.

A guard, written down after that pick and after the first sequence where the switch acted had been
measured (the TUM tail read with jitter and without smoothing, ``hybrid-frame-adapt-as-read``: 0.105
with blend), and before this was: the fallback acts mostly where poses jitter above 2 mm after
smoothing, and the held-out sets above have exact poses or drift. So ``fresh_rooms_b_posenoise`` (the
same rooms with ``tum_val_posenoise``'s independent jitter, read as run reads them: smoothed when they
jitter) is measured for every row too: blend stays run's fallback only if its AbsRel there is not
worse than frame's at three decimals; else the fallback stays frame.

It picked ``hybrid-blend-flip`` (held-out mean 0.111 against 0.127 for frame, 0.116 for fill) and the
guard kept it: where run cannot adapt, and with ``--no-adapt`` (these rows are its runs), the hybrid
combines as blend unless ``--hybrid-mode`` is given (``cmd_run.FALLBACK_MODE``).

    OMP_NUM_THREADS=1 python scripts/fallback_check.py

Writes results/fallback_check.json and prints the pick. Resumes: a measured cell is kept.
"""

from __future__ import annotations

ROWS = ("hybrid-frame-flip", "hybrid-fill-flip", "hybrid-blend-flip")


def main(argv=None) -> int:
    from fresh_rooms import held_out_main  # scripts/fresh_rooms.py, beside this script
    from monoprior.evaluation.result_tables import FALLBACK_CHECK_SETS

    # the rule: fallback_rule_pick's over these sets (the rows do not adapt), a tie keeping ROWS[0], the fallback then
    rows, pick = held_out_main(__doc__, "fallback_check", ROWS, FALLBACK_CHECK_SETS, argv)
    guard = {n: round(rows[n]["sets"]["fresh_rooms_b_posenoise"]["prediction"]["abs_rel"], 3) for n in ("hybrid-frame-flip", pick)}
    print(f"the jitter guard (fresh rooms B with jitter, AbsRel at three decimals): {guard}: "
          f"{'kept' if guard[pick] <= guard['hybrid-frame-flip'] else 'the fallback stays hybrid-frame-flip'}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
