"""How much each estimator's depth follows its monocular prior, on real keyframes: results/prior_sensitivity.json.

    python scripts/prior_sensitivity.py [--keyframes 12] [--sets tum_val,icl_val]

For each validation sequence, the run's own online estimator (shipped default weights and prior)
predicts its keyframes; on each keyframe's tuple the estimator is run again with
* **decisive views** (the tuple as selected): the prior multiplied by 1.5;
* **ambiguous views** (every source replaced by the keyframe itself, image and pose: no parallax):
  the prior as given and multiplied by 1.2.
Reported per estimator and set: the median over keyframes of the per-frame median ratio of the
outputs, ``decisive_x1.5`` (ideal: 1, the views decide; acceptance: within 5 %) and
``ambiguous_x1.2`` (ideal: 1.2, the prior is the only metric cue; acceptance: 1.2 +- 0.05).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


class Probe(torch.nn.Module):
    """Wraps an estimator: returns its output on the batch, and records its responses to the prior."""

    def __init__(self, model):
        super().__init__()
        self.model = model
        self.records: list[dict] = []

    @property
    def cfg(self):
        return self.model.cfg

    def compute_matching_features(self, images):
        return self.model.compute_matching_features(images)

    def forward(self, batch, timings=None):
        out = self.model(batch, timings=timings)
        if "prior_depth_b1hw" not in batch:
            return out
        d = lambda o: o["depth_pred_s0_b1hw"].float()  # noqa: E731

        def ratio(a, b) -> float:
            ok = (a > 0) & (b > 0) & torch.isfinite(a) & torch.isfinite(b)
            return float((a[ok] / b[ok]).median()) if bool(ok.any()) else float("nan")

        with_prior = lambda b, f: {**b, "prior_depth_b1hw": b["prior_depth_b1hw"] * f}  # noqa: E731
        s = batch["src_images_bs3hw"].shape[1]
        amb = {k: v for k, v in batch.items() if k != "src_matching_feats_bschw"}
        amb["src_images_bs3hw"] = batch["image_b3hw"][:, None].expand(-1, s, -1, -1, -1).clone()
        for k, r in (("src_world_T_cam_bs44", "world_T_cam_b44"), ("src_cam_T_world_bs44", "cam_T_world_b44"),
                     ("src_K_bs44", "K_b44")):
            amb[k] = batch[r][:, None].expand(-1, s, -1, -1).clone()
        if "matching_feats_bchw" in batch:
            amb["src_matching_feats_bschw"] = batch["matching_feats_bchw"][:, None].expand(-1, s, -1, -1, -1).clone()
        a0 = self.model(amb)
        self.records.append({
            "decisive_x1.5": ratio(d(self.model(with_prior(batch, 1.5))), d(out)),
            "ambiguous_x1.2": ratio(d(self.model(with_prior(amb, 1.2))), d(a0)),
        })
        return out


def measure(kind: str, seq_path: Path, start: int, keyframes: int, weights: str | None = None) -> dict:
    from monoprior.evaluation.weights_registry import resolve_run_defaults
    from monoprior.io.readers import read_sequence
    from monoprior.pipeline.config import build_model, build_prior
    from monoprior.pipeline.online import OnlineDepthEstimator

    spec, prior_name, prior_weights, _ = resolve_run_defaults(None, None, None)  # the default learned prior
    model, _ = build_model(weights or spec, None, "cpu", kind=kind)
    probe = Probe(model)
    est = OnlineDepthEstimator(probe, build_prior(prior_name, prior_weights, "cpu"))
    seq = read_sequence(seq_path, start=start) if start else read_sequence(seq_path)
    for i in range(len(seq)):
        fr = seq[i]
        est.feed(i, fr.frame_id, fr.image, fr.K_color, fr.world_T_cam)
        if len(probe.records) >= keyframes:
            break
    recs = probe.records
    return {k: float(np.nanmedian([r[k] for r in recs])) for k in recs[0]} | {"keyframes": len(recs)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--keyframes", type=int, default=12)
    ap.add_argument("--sets", default="tum_val,icl_val")
    ap.add_argument("--estimators", default="mpf,hybrid")
    ap.add_argument("--out", default=str(REPO / "results"))
    ap.add_argument("--weights", default=None, help="MPF weights to probe (default: the shipped default), with the default prior")
    ap.add_argument("--name", default="prior_sensitivity", help="result file name under --out")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from monoprior.evaluation.results import save_result
    from monoprior.pipeline.validation import validation_sets

    from monoprior.io.datasplit import load_split

    split = load_split(REPO / "configs" / "data_split.json")
    sets = validation_sets(split, REPO, only=args.sets.split(",")).sets
    rows = []
    with torch.no_grad():
        for name, seqs in sets.items():
            vs = seqs[0]
            for kind in args.estimators.split(","):
                r = {"set": name, "estimator": kind, "weights": args.weights or "shipped default", "sequence": vs.command(),
                     **measure(kind, vs.sequence, vs.start, args.keyframes, args.weights)}
                print(json.dumps(r), flush=True)
                rows.append(r)
    cmd = "python scripts/prior_sensitivity.py" + "".join(f" {a}" for a in (argv if argv is not None else sys.argv[1:]))
    save_result(Path(args.out), args.name, {"rows": rows}, command=cmd)
    return 0


if __name__ == "__main__":
    sys.exit(main())
