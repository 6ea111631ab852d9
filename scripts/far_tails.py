#!/usr/bin/env python
"""Real validation video at the far range: the TUM fr1_xyz and ICL-NUIM kt2 validation tails read with
their translations and GT doubled (``--scale 2 --depth-scale 2500``: the same images of a room twice the
size, GT to about 8 m), the default run with the far-range network (``--estimator.hybrid.far-weights
auto``) against the same run without it (``none``, run's default) and, with ``--far-weights W``, with other
far-range weights, all on one adaptation per set (the first run's, so the rows are paired). The
built-in sample (``monoprior.synthetic.sample``: a furnished room of seed 8, which no training saw, its
far wall near 5 m; 5 keyframes) is read as it is, without adaptation (``--no-adapt``), as set ``sample``.

    OMP_NUM_THREADS=1 python scripts/far_tails.py [--far-weights runs/experiments/far_planes_real/weights.safetensors]

Writes results/far_tails.json (AbsRel, δ<1.25, scale MAD, keyframes per row and set). Validation sets
only: docs/geometric.md ("The far-range network in the default") reads it.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCALE = "--scale 2 --depth-scale 2500"  # both tails store depth as metres x 5000


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default=str(REPO / "runs" / "far_tails"))
    ap.add_argument("--out", default=str(REPO / "results"))
    ap.add_argument("--far-weights", action="append", default=[],
                    help="other far-range weights to run as the default's far network (repeatable)")
    args = ap.parse_args(argv)

    from monoprior.evaluation.results import save_result
    from monoprior.io.datasplit import load_split
    from monoprior.pipeline.validation import validation_sets

    from monoprior.synthetic import sample

    sets = validation_sets(load_split(REPO / "configs" / "data_split.json"), REPO, only=["tum_val", "icl_val"]).sets
    sample_dir = Path(args.runs) / "sample_sequence"
    if not (sample_dir / "synth.json").is_file():
        sample(sample_dir)
    prev = Path(args.out) / "far_tails.json"
    rows: dict = json.loads(prev.read_text())["data"]["rows"] if prev.is_file() else {}
    command = "python scripts/far_tails.py" + "".join(f" --far-weights {w}" for w in args.far_weights)
    runs = [(s, f"{seqs[0].command()} {SCALE}") for s, seqs in sets.items()] + [("sample", f"{sample_dir} --no-adapt --hybrid-mode frame")]
    for s, read in runs:
        base = f"{sys.executable} -m monoprior run {read} --threads 1 --no-progress --no-fuse"
        first = Path(args.runs) / s / "far"
        variants = {"far": "--estimator.hybrid.far-weights auto", "no-far": "--estimator.hybrid.far-weights none",
                    **{f"far:{w}": f"--estimator.hybrid.far-weights {w}" for w in args.far_weights}}
        for row, extra in variants.items():
            if s in rows.get(row, {}):
                continue
            out = Path(args.runs) / s / row.replace(":", "_").replace("/", "_")
            adapted = next((first / "adapt").glob("*.safetensors"), None)
            if row == "far" or adapted is None:  # (the sample: not adapted, every row as it is)
                cmd = f"{base} --out {out} {extra}"
            else:  # the first run's adapted weights, no second adaptation: paired with it
                cmd = f"{base} --out {out} --weights {adapted} --prior learned --no-adapt --hybrid-mode frame {extra}"
            subprocess.run(cmd, shell=True, check=True, capture_output=True, cwd=REPO)
            p = json.loads((out / "metrics.json").read_text())["depth"]["prediction"]
            rows.setdefault(row, {})[s] = {"abs_rel": p["abs_rel"], "delta_125": p["delta_125"], "scale_ratio_mad": p["scale_ratio_mad"],
                                           "keyframes": json.loads((out / "metrics.json").read_text()).get("num_frames"),
                                           "run_args": (f"{SCALE} {extra}" if s != "sample" else extra).strip()}
            print(s, row, round(p["abs_rel"], 4), flush=True)
            save_result(Path(args.out), "far_tails", {"rows": rows}, command=command)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
