#!/usr/bin/env python
"""How each estimator degrades with pose error: seeded Gaussian noise on every pose of the validation
tails (``monoprior run --pose-noise T,R[,L]``: T metres per axis on each camera centre, R degrees per axis of
rotation, independently per frame or correlated over about L frames), the run's protocol, view averaging,
no adaptation, no mesh.

    OMP_NUM_THREADS=1 python scripts/pose_noise_val.py [--levels 0,0 0.005,0 0,0.2 0.005,0.2 0.005,0.2,3] [--rows frame,frame-smooth,frame-trust,network,geometric]

``frame-smooth`` is the frame row with ``--smooth-poses 3`` (each pose a local quadratic fit over 7 frames);
``frame-trust`` the frame row with the sweep's scale weighed by its sources' agreement
(``--estimator.hybrid.network-scale-sigma 0.1``).
Writes results/pose_noise.json: per row, level and set, AbsRel, the median and the spread (MAD) of the
per-frame GT / prediction ratio. Validation sets only (TUM fr1_xyz and ICL-NUIM kt2 tails); the test
sets are never read. Real poses carry such errors (SfM, device tracking); the ones here are exact
(motion capture, renders), so this is where a pose-error regime can be studied without the test set.
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--levels", nargs="+", default=["0,0", "0.005,0", "0,0.2", "0.005,0.2", "0.005,0.2,3"])
    ap.add_argument("--rows", default="frame,frame-smooth,frame-trust,network,geometric")
    ap.add_argument("--out", default=str(REPO / "runs" / "pose_noise"))
    ap.add_argument("--results", default=str(REPO / "results" / "pose_noise.json"))
    args = ap.parse_args(argv)

    from monoprior.evaluation.results import save_result
    from monoprior.io.datasplit import load_split
    from monoprior.model.hybrid import HybridConfig
    from monoprior.io.sequence import parse_pose_noise
    from monoprior.pipeline.validation import Estimator, default_network, evaluate, validation_sets, with_reader_option

    net = default_network()
    # every row reads the poses as given (--smooth-poses 0: run's default, auto, would smooth the 5 mm levels,
    # as the frame-smooth row does) but frame-smooth, which always smooths them
    frame = dict(model="hybrid", model_config=HybridConfig(mode="frame"), view_window=None, **net)
    trust = Estimator(model="hybrid", model_config=HybridConfig(mode="frame", network_scale_sigma=0.1), view_window=None,
                      smooth_poses=0, **net)
    ests = {"frame": Estimator(**frame, smooth_poses=0), "frame-smooth": Estimator(**frame, smooth_poses=3), "frame-trust": trust,
            "network": Estimator(view_window=None, smooth_poses=0, **net),
            "geometric": Estimator(model="geometric", prior=net["prior"], prior_weights=net["prior_weights"], view_window=None,
                                   smooth_poses=0)}
    base = validation_sets(load_split(REPO / "configs" / "data_split.json"), REPO, only=["tum_val", "icl_val"]).sets
    rows = {}
    for name in args.rows.split(","):
        for level in args.levels:
            noisy = any(parse_pose_noise(level)[:2])
            sets = {s: with_reader_option(seqs, "pose_noise", level) if noisy else seqs for s, seqs in base.items()}
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                r = evaluate(ests[name], sets, out_root=Path(args.out) / name / level.replace(",", "_"), threads=1)
            rows.setdefault(name, {})[level] = {
                s: {"abs_rel": v["prediction"]["abs_rel"], "scale_ratio_median": v["prediction"]["scale_ratio_median"],
                    "scale_ratio_mad": v["prediction"]["scale_ratio_mad"], "keyframes": v["keyframes"], "sequences": v["sequences"]}
                for s, v in r.items()}
            print(name, level, {s: (round(x["abs_rel"], 4), round(x["scale_ratio_median"], 3)) for s, x in rows[name][level].items()},
                  flush=True)
            prev = Path(args.results)
            if prev.is_file():  # the rows and levels of an earlier run with other --rows or --levels are kept
                import json

                stored = json.loads(prev.read_text())["data"]["rows"]
                rows = {**stored, **{n: {**stored.get(n, {}), **levels} for n, levels in rows.items()}}
            save_result(prev, "pose_noise", command="python scripts/pose_noise_val.py", data={"rows": rows, "run_args": {k: e.run_args() for k, e in ests.items()}})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
