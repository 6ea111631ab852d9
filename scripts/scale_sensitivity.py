#!/usr/bin/env python
"""What scaling a room-scale scene away from its metric size costs (``monoprior run --depth-range``):
the TUM fr1_xyz and ICL-NUIM kt2 validation tails, whose planes ``auto`` keeps as trained, run again
with the scene scaled by 0.64 (``--depth-range 0.39 7.8``: planes over 0.39-7.8 m, the scale a
far-end rule gave a room whose sweep reached 4.6 m), for the default, its combination without
adaptation and the network alone; both scored on SimpleRecon's 0.5-10 m (``--eval-range 0.5 10``).

    OMP_NUM_THREADS=1 python scripts/scale_sensitivity.py

Writes results/scale_sensitivity.json (AbsRel, scale, scored keyframes per row, set and range).
Validation sets only; docs/capture.md ("Depth range") reads it. The scaled runs select other
keyframes (the buffer's thresholds scale with the scene), so each cell scores its own keyframes.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROWS = {"default": "", "frame": "--no-adapt --hybrid-mode frame", "network": "--model mpf --no-adapt"}
RANGES = ("auto", "0.39 7.8")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default=str(REPO / "runs" / "scale_sensitivity"))
    ap.add_argument("--out", default=str(REPO / "results"))
    args = ap.parse_args(argv)

    from monoprior.evaluation.results import save_result
    from monoprior.io.datasplit import load_split
    from monoprior.pipeline.validation import validation_sets

    sets = validation_sets(load_split(REPO / "configs" / "data_split.json"), REPO, only=["tum_val", "icl_val"]).sets
    rows: dict = {}
    for s, seqs in sets.items():
        v = seqs[0]
        for row, extra in ROWS.items():
            for rng in RANGES:
                out = Path(args.runs) / s / row / rng.replace(" ", "_")
                cmd = (f"{sys.executable} -m monoprior run {v.command()} --out {out} --threads 1 --no-progress --no-fuse "
                       f"{extra} --depth-range {rng} --eval-range 0.5 10")
                subprocess.run(cmd, shell=True, check=True, capture_output=True, cwd=REPO)
                metrics = json.loads((out / "metrics.json").read_text())
                depth_range = json.loads((out / "run.json").read_text())["depth_range"]
                rows.setdefault(row, {}).setdefault(s, {})[rng] = {
                    "abs_rel": metrics["depth"]["prediction"]["abs_rel"], "scene_scale": depth_range["scene_scale"],
                    "keyframes": metrics.get("num_frames"), "run_args": f"{extra} --depth-range {rng} --eval-range 0.5 10".strip()}
                print(s, row, rng, round(rows[row][s][rng]["abs_rel"], 4), flush=True)
                save_result(Path(args.out), "scale_sensitivity", {"rows": rows}, command="python scripts/scale_sensitivity.py")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
