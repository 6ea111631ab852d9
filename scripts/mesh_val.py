#!/usr/bin/env python
"""Mesh figures of the validation parts under the published mesh protocol, end to end:
results/mesh_val.json.

    PYTHONPATH=src OMP_NUM_THREADS=1 python scripts/mesh_val.py [--work /tmp/mesh_val] [--out results/mesh_val.json]

For TUM fr1_xyz val (``--start 279``) and ICL-NUIM kt2 val (``--start 660``): ``monoprior run`` with
the plane sweep (``--model geometric --filter``), the network (``--prior fastdepth --weights
mpf-lite-fastdepth --filter --no-adapt``) and the hybrid with the shipped default weights (``--no-adapt
--hybrid-mode frame``, the default's combination): its own depth
filtered (``--mesh-from estimator``), ``--fuse-geometric`` (= ``--mesh-from both``: its plane sweep's
filtered depth, the hybrid's in its holes), ``--mesh-from sweep`` (the plane sweep's filtered depth
alone), ``--online`` (no adaptation, combined as blend; the default mesh stream, ``--mesh-from matches``: the sweep's kept
matches, the network's depth rescaled to them in their holes) and no option at all (``monoprior run SEQ``:
adaptation, then the same), each ``--threads 1``, and GT depth given as the prediction for the
same keyframes (:func:`monoprior.evaluation.protocol.gt_as_prediction`: the GT written as the run's
depth PNGs and fused as the run fuses, then ``evaluate_outputs``). Each row holds the run's
``metrics.json`` mesh figures (:data:`monoprior.evaluation.protocol.MESH_PROTOCOL`; ``visible``: the
headline accuracy / precision / F, over the predicted points the GT depth sees; ``all_points``: every
predicted point) and its wall time. Needs ``../shared/data`` and ``../shared/models``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
WEIGHTS = REPO.parent / "shared" / "models" / "fast_depth_224.tflite"
SETS = {"tum_val": (DATA / "tum" / "rgbd_dataset_freiburg1_xyz", 279),
        "icl_val": (DATA / "icl_nuim" / "living_room_traj2", 660)}
RUNS = {"plane_sweep": ["--model", "geometric", "--filter", "--prior-weights", str(WEIGHTS)],
        "network": ["--prior", "fastdepth", "--prior-weights", str(WEIGHTS), "--weights", "mpf-lite-fastdepth", "--filter",
                    "--no-adapt"],
        "hybrid": ["--model", "hybrid", "--hybrid-mode", "frame", "--filter", "--mesh-from", "estimator", "--no-adapt"],
        "hybrid_fuse": ["--model", "hybrid", "--hybrid-mode", "frame", "--fuse-geometric", "--no-adapt"],
        "hybrid_sweep": ["--mesh-from", "sweep", "--no-adapt", "--hybrid-mode", "frame"],
        "online": ["--online"],
        "default": []}


def row(set_name: str, run: str, command: str, m: dict, wall_s: float) -> dict:
    keys = ("acc", "precision", "fscore")
    return {"set": set_name, "run": run, "command": command, "protocol": m["protocol"],
            "acc_cm": 100 * m["acc"], "comp_cm": 100 * m["comp"], "precision": m["precision"], "recall": m["recall"],
            "fscore": m["fscore"],
            "visible": {**{("acc_cm" if k == "acc" else k): (100 * m[k] if k == "acc" else m[k]) for k in keys},
                        "num_points": m["num_visible_pred_points"]},
            "all_points": {"acc_cm": 100 * m["all_points"]["acc"], "precision": m["all_points"]["precision"],
                           "fscore": m["all_points"]["fscore"], "num_points": m["all_points"]["num_points"]},
            "reference": m["reference"], "wall_s": wall_s}


def main() -> None:
    import torch

    from monoprior.cli.main import main as cli
    from monoprior.evaluation.protocol import evaluate_outputs, gt_as_prediction

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", default="/tmp/mesh_val", help="folder for the run outputs")
    ap.add_argument("--out", default=str(REPO / "results" / "mesh_val.json"))
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument("--runs", default=",".join([*RUNS, "gt_depth"]),
                    help="comma-separated rows to re-run (default all; the others are kept from --out)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    work = Path(args.work)
    only = set(args.runs.split(","))
    prev = Path(args.out)
    rows = [r for r in (json.loads(prev.read_text())["data"]["rows"] if prev.is_file() else [])
            if not (r["set"] in args.sets.split(",") and r["run"] in only)]
    for set_name in args.sets.split(","):
        seq, start = SETS[set_name]
        for run, extra in RUNS.items():
            if run not in only and not (run == "plane_sweep" and "gt_depth" in only):
                continue
            out = work / f"{set_name}_{run}"
            argv = ["run", str(seq), "--start", str(start), *extra, "--threads", "1", "--no-progress", "--out", str(out)]
            t0 = time.perf_counter()
            if cli(argv) != 0:
                raise SystemExit(f"monoprior {' '.join(argv)} failed")
            m = json.loads((out / "metrics.json").read_text())["mesh"]["prediction"]
            rows.append(row(set_name, run, "monoprior " + " ".join(argv), m, time.perf_counter() - t0))
            print(json.dumps({k: rows[-1][k] for k in ("set", "run", "acc_cm", "comp_cm", "precision", "recall", "fscore")}), flush=True)
        if "gt_depth" not in only:
            continue
        t0 = time.perf_counter()
        gt_dir = gt_as_prediction(work / f"{set_name}_plane_sweep", work / f"{set_name}_gt")
        m = evaluate_outputs(str(seq), str(gt_dir), reader_options={"start": start})["mesh"]["prediction"]
        cmd = (f"gt_as_prediction({work / f'{set_name}_plane_sweep'}, {gt_dir}) then "
               f"monoprior evaluate {seq} --start {start} --pred {gt_dir}")
        rows.append(row(set_name, "gt_depth", cmd, m, time.perf_counter() - t0))
        print(json.dumps({k: rows[-1][k] for k in ("set", "run", "acc_cm", "comp_cm", "precision", "recall", "fscore")}), flush=True)
    from monoprior.evaluation.results import save_result

    print(f"wrote {save_result(args.out, 'mesh_val', {'rows': rows})}")


if __name__ == "__main__":
    main()
