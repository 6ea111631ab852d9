#!/usr/bin/env python
"""How run's default and the estimators beside it degrade when the focal lengths they are given are
wrong (``monoprior run --focal-error F``: fx and fy of every frame times F, pixels, poses and GT as read),
as with a camera's nominal intrinsics instead of calibrated ones: 5 % too short and too long.

Rows of the estimators table (``scripts/estimators.py``, same flags): run's default (``DEFAULT_ROW``, with
its adaptation), its fallback where it does not adapt (``FALLBACK_ROW``, also ``--no-adapt``), the network
alone and the plane sweep. Sets: the TUM and ICL-NUIM validation tails and the iPhone capture (a held-out
source, its LiDAR depth in its own camera: both cameras' focal lengths scale, so the GT's pixels meet the
image's where they did). The exact column is each row's cell of results/estimators.json, as stored. A
robustness table: it chooses nothing, and no test set is read.

    OMP_NUM_THREADS=1 python scripts/focal_error_val.py [--rows a,b] [--factors 0.95,1.05]

Writes results/focal_error.json (per row and set the protocol's AbsRel, δ<1.25, the median and MAD of the
per-frame GT / prediction ratio). Resumes: a measured cell is kept; processes measuring other rows into
the same file keep each other's cells.
"""

from __future__ import annotations

import argparse
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SETS = ("tum_val", "icl_val", "record3d_door")
FACTORS = (0.95, 1.05)


def set_name(s: str, f: float) -> str:
    return f"{s}_focal{f:g}"


def main(argv=None) -> int:
    from monoprior.evaluation.result_tables import DEFAULT_ROW, FALLBACK_ROW

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", default=",".join((DEFAULT_ROW, FALLBACK_ROW, "network", "geometric")))
    ap.add_argument("--factors", default=",".join(f"{f:g}" for f in FACTORS))
    ap.add_argument("--runs", default=str(REPO / "runs" / "focal_error"))
    ap.add_argument("--out", default=str(REPO / "results"))
    args = ap.parse_args(argv)

    from estimators import estimators  # scripts/estimators.py, beside this script
    from fresh_rooms import copy_estimator_cells, measure_rows  # scripts/fresh_rooms.py
    from monoprior.io.datasplit import load_split
    from monoprior.pipeline.validation import validation_sets, with_reader_option

    names = [n for n in args.rows.split(",") if n]
    factors = [float(f) for f in args.factors.split(",") if f]
    ests = estimators()
    base = validation_sets(load_split(REPO / "configs" / "data_split.json"), REPO, only=list(SETS), perturbed=False).sets
    sets = {set_name(s, f): with_reader_option(base[s], "focal_error", f) for f in factors for s in SETS}
    out, command = Path(args.out), "python scripts/focal_error_val.py"
    data = {"sets": list(SETS), "factors": sorted({*FACTORS, *factors})}
    copy_estimator_cells({n: ests[n] for n in names}, SETS, out, "focal_error", data, command)  # the calibrated column
    measure_rows({n: ests[n] for n in names}, sets, Path(args.runs), out, "focal_error", data, command)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
