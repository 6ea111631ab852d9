#!/usr/bin/env python
"""The validation figures that need no trained Table 6 row: the FastDepth prior alone, the geometric
estimator (FastDepth or the learned prior fills its holes) and the two shipped weights (the learned prior alone beside
``mpf-lite-learned``), on the validation sets of configs/data_split.json, by
:mod:`monoprior.pipeline.validation` (``monoprior run`` + its protocol). Writes one JSON file:

    OMP_NUM_THREADS=1 python scripts/validation_figures.py --out results/validation.json
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def estimators(split: dict) -> dict:
    from monoprior.pipeline.validation import Estimator

    fd = str((REPO / split["prior"]["weights"]).resolve())
    return {
        "geometric_fastdepth": Estimator(model="geometric", prior="fastdepth", prior_weights=fd),
        "geometric_learned": Estimator(model="geometric", prior="learned", prior_weights="learned-prior-lite"),
        "mpf-lite-fastdepth": Estimator(weights="mpf-lite-fastdepth", prior="fastdepth", prior_weights=fd),
        "mpf-lite-learned": Estimator(weights="mpf-lite-learned", prior="learned", prior_weights="learned-prior-lite"),
    }


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        return next((ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name")), platform.processor())
    except OSError:
        return platform.processor()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="the JSON file to write")
    ap.add_argument("--split", default=str(REPO / "configs" / "data_split.json"))
    ap.add_argument("--data-root", default=None, help="where the split's data/ folders are (default: the split's root)")
    ap.add_argument("--only", nargs="*", default=None, help="these estimators (default: all)")
    ap.add_argument("--sets", nargs="*", default=None, help="these validation sets (default: all present)")
    ap.add_argument("--max-frames", type=int, default=None, help="read at most N frames of each sequence (a smoke test)")
    ap.add_argument("--runs-dir", default=None, help="keep the run folders here (default: temporary)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)

    import torch

    from monoprior.io.atomic import write_json_atomic
    from monoprior.pipeline.validation import evaluate, validation_sets

    torch.set_num_threads(args.threads)
    split = json.loads(Path(args.split).read_text(encoding="utf-8"))
    vsets = validation_sets(split, REPO, args.data_root, args.sets)
    for n in vsets.notes:
        print(n, file=sys.stderr)
    ests = {k: v for k, v in estimators(split).items() if args.only is None or k in args.only}
    t0 = time.time()
    results = {}
    for name, est in ests.items():
        runs = Path(args.runs_dir) / name if args.runs_dir else None
        results[name] = {"run_args": est.run_args(),
                         "sets": evaluate(est, vsets, runs, threads=args.threads, max_frames=args.max_frames,
                                          log=lambda s: print(s, file=sys.stderr, flush=True))}
    doc = {"command": "python " + " ".join(shlex.quote(a) for a in [str(Path(sys.argv[0])), *sys.argv[1:]]),
           "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"), "cpu": cpu_model(),
           "threads": args.threads, "seconds": round(time.time() - t0, 1),
           "sets": {k: [vs.command() for vs in v] for k, v in vsets.sets.items()}, "notes": vsets.notes,
           "rows": {"FastDepth prior alone": ["geometric_fastdepth", "prior"],
                    "geometric (FastDepth fills holes)": ["geometric_fastdepth", "prediction"],
                    "geometric (learned prior fills holes)": ["geometric_learned", "prediction"],
                    "shipped mpf-lite-fastdepth": ["mpf-lite-fastdepth", "prediction"],
                    "FastDepth prior alone (beside mpf-lite-fastdepth)": ["mpf-lite-fastdepth", "prior"],
                    "shipped mpf-lite-learned": ["mpf-lite-learned", "prediction"],
                    "learned prior alone": ["mpf-lite-learned", "prior"]},
           "results": results}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, doc)
    for label, (e, key) in doc["rows"].items():
        if e in results:
            cells = [f"{s} {((r.get(key) or {}).get('abs_rel') or float('nan')):.3f}" for s, r in results[e]["sets"].items()]
            print(f"{label}: " + ", ".join(cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
