#!/usr/bin/env python
"""Online jitter check: should ``monoprior run --online`` smooth its poses with the trailing fit only where
they jitter?

``scripts/online_smooth_check.py`` kept ``--online``'s poses as read: the trailing fit over 7 frames
(``--smooth-poses 3 --smooth-causal``) gained under TUM-style jitter (fresh rooms D: 0.119 against 0.131)
and lost more on exact and drifting poses. The default's ``--smooth-poses auto`` smooths only poses whose
centres jitter above 2 mm per axis (``monoprior inspect``'s pose jitter, measured on the whole sequence:
a live tracker's jitter is a property known before the run), which would keep the exact and drifting
poses as they are. That question came from fresh rooms D's cells, so they cannot decide it. This decides
it on held-out data only:

- ``synthetic_val`` and ``record3d_door``: the default rule's held-out sources (cells of the estimators
  table, ``python scripts/estimators.py --only hybrid-blend-online-causal-auto --no-test``);
- ``fresh_rooms_e``, ``fresh_rooms_e_posedrift`` and ``fresh_rooms_e_posenoise``: six more procedural rooms
  that nothing has read (scene indices 7024-7029, made on first use as ``scripts/clip_gate.py`` makes its
  rooms), exact, under ``icl_val_posedrift``'s drift and under ``tum_val_posenoise``'s jitter.

Rows: ``hybrid-blend-online`` (``--online`` now: poses as read), ``hybrid-blend-online-causal-auto``
(``--smooth-poses auto --smooth-causal``: the trailing fit over 7 frames where the poses jitter above
2 mm). The decision, written down before any cell of the new row was measured: the row with the lowest
mean AbsRel over the five sets, at three decimals (a tie keeps the poses as read), is what ``--online``
does with its poses; the default rule's six sets are reported beside it and decide nothing. No test set
is read.

    OMP_NUM_THREADS=1 python scripts/online_jitter_check.py

Writes results/online_jitter_check.json and prints the pick. Resumes: a measured cell is kept.
"""

from __future__ import annotations

ROWS = ("hybrid-blend-online", "hybrid-blend-online-causal-auto")


def main(argv=None) -> int:
    from fresh_rooms import held_out_main  # scripts/fresh_rooms.py, beside this script
    from monoprior.evaluation.result_tables import ONLINE_JITTER_CHECK_SETS

    held_out_main(__doc__, "online_jitter_check", ROWS, ONLINE_JITTER_CHECK_SETS, argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
