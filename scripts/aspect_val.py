#!/usr/bin/env python
"""Frames of another shape than the 4:3 the network was trained at: the input size ``monoprior run
--size`` chooses (``auto``: the trained pixel count at the frames' own aspect ratio; ``trained``: the
trained 256x192, squashing them), on crops of the validation sets and on a real portrait capture.

    OMP_NUM_THREADS=1 python scripts/aspect_val.py [--rows network,hybrid-frame] [--out runs/aspect]

Sets: the TUM fr1_xyz and ICL-NUIM kt2 validation tails (``configs/data_split.json``) read whole (4:3),
cropped to 16:9 landscape (``--crop 0,60,640,360``) and to 3:4 portrait (``--crop 140,0,360,480``;
depth is read whole, so the GT pixels outside the crop are simply not scored), and the iPhone LiDAR
capture ``../shared/data/record3d_door`` (portrait 480x640, near range: its depth range and GT range
follow ``--depth-range auto``). Rows: the network alone and the hybrid's frame mode, both with the
run's view averaging and without adaptation (the default's adaptation costs minutes per run and
does not touch the input size). Validation data only: the test sets are never read.
Writes results/aspect.json (README "Frame shape").
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CROPS = {"4:3": None, "16:9": "0,60,640,360", "3:4": "140,0,360,480"}  # of the 640x480 validation frames
DOOR = REPO.parent / "shared" / "data" / "record3d_door"
SIZES = ("trained", "auto")


def estimators() -> dict:
    from monoprior.model.hybrid import HybridConfig
    from monoprior.pipeline.validation import Estimator, default_network

    net = default_network()
    return {"network": dict(**net, view_window=None),
            "hybrid-frame": dict(model="hybrid", model_config=HybridConfig(mode="frame"), **net, view_window=None)}


def sets() -> dict:
    """``{set name: [ValSequence]}``: each validation tail at each crop, and the door."""
    from monoprior.io.datasplit import load_split
    from monoprior.pipeline.validation import ValSequence, validation_sets, with_reader_option

    base = validation_sets(load_split(REPO / "configs" / "data_split.json"), REPO, only=["tum_val", "icl_val"]).sets
    out = {}
    for name, seqs in base.items():
        for shape, crop in CROPS.items():
            out[f"{name} {shape}"] = with_reader_option(seqs, "crop", crop) if crop else seqs
    if DOOR.is_dir():
        out["record3d_door 3:4"] = [ValSequence(DOOR)]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", default=",".join(estimators()))
    ap.add_argument("--out", default=str(REPO / "runs" / "aspect"))
    ap.add_argument("--results", default=str(REPO / "results" / "aspect.json"))
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)

    import json

    from monoprior.evaluation.results import save_result
    from monoprior.pipeline.validation import Estimator, evaluate

    res_path = Path(args.results)
    all_sets = sets()
    for row in args.rows.split(","):
        for size in SIZES:
            est = Estimator(size=size, **estimators()[row])
            key = f"{row} --size {size}"
            todo = {k: v for k, v in all_sets.items() if not (size == "auto" and k.endswith("4:3") and "door" not in k)}
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                r = evaluate(est, todo, out_root=Path(args.out) / row / size, threads=args.threads,
                             log=lambda s: print(s, flush=True))
            figures = {s: {"abs_rel": v["prediction"]["abs_rel"], "delta_125": v["prediction"]["delta_125"],
                             "scale_ratio_mad": v["prediction"]["scale_ratio_mad"], "keyframes": v["keyframes"],
                             "seconds_per_keyframe": v["seconds_per_keyframe"], "sequences": v["sequences"],
                             "run_args": est.run_args()} for s, v in r.items()}
            # re-read before writing: rows of another process running beside this one are kept
            rows = json.loads(res_path.read_text())["data"]["rows"] if res_path.is_file() else {}
            rows[key] = figures
            save_result(res_path, "aspect", {"rows": rows, "crops": CROPS})
            print(key, {s: round(v["abs_rel"], 4) for s, v in figures.items()}, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
