#!/usr/bin/env python
"""Online smoothing check: should ``monoprior run --online`` smooth its poses with a trailing fit?

``--online`` reads the poses as they are (``--smooth-poses 0``): the default's smoothing fits each pose
over the 7 frames around it, 3 of them after it, which a causal pass does not have. Poses that jitter
cost the online pass much (``scripts/online_check.py``: fresh rooms 0.155 exact, 0.218 with TUM-style
jitter). ``--smooth-causal`` fits each pose over the 2K + 1 frames up to it instead (a quadratic fit
evaluated at its last frame: constant acceleration kept exactly, independent jitter shrinks by a
little over a tenth for K = 3 and about a third for K = 7; drift is left). This decides whether
``--online`` takes it, on held-out data only:

- ``synthetic_val`` and ``record3d_door``: the default rule's held-out sources (cells of the estimators
  table, ``python scripts/estimators.py --only hybrid-blend-online-causal3,hybrid-blend-online-causal7 --no-test``);
- ``fresh_rooms_d``, ``fresh_rooms_d_posedrift`` and ``fresh_rooms_d_posenoise``: six more procedural rooms
  that nothing has read (scene indices 7018-7023, made on first use as ``scripts/clip_gate.py`` makes its
  rooms), exact, under ``icl_val_posedrift``'s drift and under ``tum_val_posenoise``'s jitter.

Rows: ``hybrid-blend-online`` (``--online`` now: poses as read), ``hybrid-blend-online-causal3`` and
``hybrid-blend-online-causal7`` (``--smooth-poses 3`` / ``7 --smooth-causal``: trailing fits over 7 / 15
frames). The decision, written down before any cell of the two new rows was measured: the row with the
lowest mean AbsRel over the five sets, at three decimals (a tie keeps the poses as read), is what
``--online`` does with its poses; the default rule's six sets are reported beside it and decide nothing.
No test set is read.

    OMP_NUM_THREADS=1 python scripts/online_smooth_check.py

Writes results/online_smooth_check.json and prints the pick. Resumes: a measured cell is kept.
"""

from __future__ import annotations

ROWS = ("hybrid-blend-online", "hybrid-blend-online-causal3", "hybrid-blend-online-causal7")


def main(argv=None) -> int:
    from fresh_rooms import held_out_main  # scripts/fresh_rooms.py, beside this script
    from monoprior.evaluation.result_tables import ONLINE_SMOOTH_CHECK_SETS

    held_out_main(__doc__, "online_smooth_check", ROWS, ONLINE_SMOOTH_CHECK_SETS, argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
