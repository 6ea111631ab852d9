#!/usr/bin/env python
"""Online check: which combination should ``monoprior run --online`` (the causal single pass) use?

``--online`` combines as frame (``hybrid-frame-online``: no adaptation, no averaging over later keyframes,
poses as read, one network pass). Where run cannot adapt, it now combines as blend, the lowest mean on
held-out data without adaptation (``scripts/fallback_check.py``: rows with the view averaging, smoothed
poses and the flip average). Those rows are not the online pass, so that check does not decide this one.
This decides it on held-out data only:

- ``synthetic_val`` and ``record3d_door``: the default rule's held-out sources (cells of the estimators
  table, ``python scripts/estimators.py --only hybrid-fill-online,hybrid-blend-online --no-test``);
- ``fresh_rooms_c``, ``fresh_rooms_c_posedrift`` and ``fresh_rooms_c_posenoise``: six more procedural rooms
  that nothing has read (scene indices 7012-7017, made on first use as ``scripts/clip_gate.py`` makes its
  rooms), exact, under ``icl_val_posedrift``'s drift and under ``tum_val_posenoise``'s independent jitter
  (the online pass reads poses as they are: live poses jitter, so the jitter set is one of the five).

Rows: ``hybrid-frame-online`` (``--online`` now), ``hybrid-fill-online``, ``hybrid-blend-online``. The
decision, written down before any of the new cells was measured: the row with the lowest mean AbsRel over
the five sets, at three decimals (a tie keeps frame), is ``--online``'s combination; the default rule's
six sets are reported beside it and decide nothing. Another row picked: ``--online`` takes that
combination (a change of its own). No test set is read.

    OMP_NUM_THREADS=1 python scripts/online_check.py

Writes results/online_check.json and prints the pick. Resumes: a measured cell is kept.
"""

from __future__ import annotations

ROWS = ("hybrid-frame-online", "hybrid-fill-online", "hybrid-blend-online")


def main(argv=None) -> int:
    from fresh_rooms import held_out_main  # scripts/fresh_rooms.py, beside this script
    from monoprior.evaluation.result_tables import ONLINE_CHECK_SETS

    held_out_main(__doc__, "online_check", ROWS, ONLINE_CHECK_SETS, argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
