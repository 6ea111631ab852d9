"""``monoprior run`` on the real iPhone LiDAR capture ``../shared/data/record3d_door`` (a door handle at
0.15-0.3 m) with each prior and depth range, scored against the LiDAR depth on GT between 0.1 and
3 m (a stated range: SimpleRecon's 0.5 m lower bound excludes the whole capture).

    python scripts/door_eval.py            # every row, results/record3d_door.json
    python scripts/door_eval.py --rows 1   # only these rows (0-based, as listed), the others kept from the results file

Rows with ``--prior sensor`` withhold a checkerboard of cells from the prior and score only those
pixels (``--sensor-holdout``), since the LiDAR depth is also the GT. The mesh F-score uses the
published 5 cm threshold, a fifth of this scene's depth: read it as coarse.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DOOR = REPO.parent / "shared" / "data" / "record3d_door"
FASTDEPTH = REPO.parent / "shared" / "models" / "fast_depth_224.tflite"

ROWS = {
    "default (`monoprior run`: adaptation by its rule, hybrid, view averaging, mesh from matches)": {},
    "--online (hybrid, no adaptation, no view averaging, one network pass)": {"adapt.enabled": False, "view_window": 0, "flip": False},
    "default, planes as trained (--depth-range fixed)": {"depth_range": ("fixed",)},
    "--prior fastdepth": {"prior": "fastdepth", "prior_weights": str(FASTDEPTH)},
    "--prior sensor --sensor-holdout": {"prior": "sensor", "sensor_holdout": 0.1},
    "--prior sensor --sensor-holdout, planes as trained": {"prior": "sensor", "sensor_holdout": 0.1, "depth_range": ("fixed",)},
    "--model geometric (range auto)": {"model": "geometric"},
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(REPO / "runs" / "door"))
    ap.add_argument("--results", default=str(REPO / "results" / "record3d_door.json"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rows", default=None, help="comma-separated row numbers to run (default all); the others are kept from --results")
    args = ap.parse_args(argv)

    import torch

    from monoprior.cli.cmd_run import adapt_or_skip
    from monoprior.evaluation.result_tables import adaptation_cell
    from monoprior.evaluation.results import machine_info
    from monoprior.pipeline.config import RunConfig
    from monoprior.pipeline.job import run_job

    torch.set_num_threads(args.threads)
    only = None if args.rows is None else {int(k) for k in args.rows.split(",")}
    prev = json.loads(Path(args.results).read_text())["data"] if only is not None and Path(args.results).is_file() else {}
    rows = {}
    for i, (name, kw) in enumerate(ROWS.items()):
        if only is not None and i not in only:
            if name in prev:
                rows[name] = prev[name]
            continue
        if kw.get("prior") == "fastdepth" and not FASTDEPTH.is_file():
            continue
        out = Path(args.out) / f"row{i}"
        t = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cfg = RunConfig.from_options(str(DOOR), str(out), threads=args.threads, progress=False, eval_range=(0.1, 3.0), **kw)
            if cfg.adapt.enabled is not False:  # as `monoprior run` does: adapt by the default's rule first
                cfg = adapt_or_skip(cfg)
            run_job(cfg)
        m = json.loads((out / "metrics.json").read_text())
        dr = json.loads((out / "run.json").read_text())["depth_range"]
        p, q = m["depth"]["prediction"], m["depth"].get("prior") or {}
        rows[name] = {"abs_rel": p["abs_rel"], "delta_125": p["delta_125"], "prior_abs_rel": q.get("abs_rel"),
                      "keyframes": m["num_frames"], "planes_m": dr["planes_m"], "range_source": dr["source"],
                      "mesh_fscore_5cm": ((m.get("mesh") or {}).get("prediction") or {}).get("fscore"),
                      "adaptation": adaptation_cell(cfg.adaptation), "mesh_from": cfg.mesh_from,
                      "seconds": round(time.perf_counter() - t, 1), "options": kw}
    doc = {"name": "record3d_door", "command": "python scripts/door_eval.py " + " ".join(argv or sys.argv[1:]),
           "machine": machine_info(), "date": time.strftime("%Y-%m-%d"),
           "protocol": "SimpleRecon's depth protocol on GT between 0.1 and 3 m (a stated range); sensor rows on the withheld cells only",
           "data": rows}
    Path(args.results).parent.mkdir(parents=True, exist_ok=True)
    Path(args.results).write_text(json.dumps(doc, indent=2) + "\n")
    print("| run | AbsRel | δ<1.25 % | prior AbsRel | keyframes | planes | mesh F (5 cm) | adaptation | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        pa = "–" if r["prior_abs_rel"] is None else f"{r['prior_abs_rel']:.3f}"
        lo, hi = r["planes_m"]
        f = "–" if r["mesh_fscore_5cm"] is None else f"{r['mesh_fscore_5cm']:.2f}"
        print(f"| {name} | {r['abs_rel']:.3f} | {r['delta_125']:.1f} | {pa} | {r['keyframes']} | {100 * lo:.0f}-{100 * hi:.0f} cm | {f} | {r['adaptation']} | {r['seconds']:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
