#!/usr/bin/env python
"""How well do untrained matching features match? Rank Percentile of a plane-sweep correlation
volume built from the matching encoder alone, pretrained (ImageNet) vs randomly initialised.

    python scripts/matching_rank.py [--max-keyframes 30] [--sets icl_val,tum_val] [--json OUT]

For every online keyframe tuple of the validation folders (configs/data_split.json's evaluation
sets under data/: ``select_online_tuples``, 7 sources, seed 0, loaded as training loads them with
``TupleDataset``), the keyframe's and sources' matching features (1/4 resolution) are
L2-normalised per pixel and warped exactly as the network's cost volume does
(:meth:`monoprior.model.cost_volume.FeatureVolume.metadata_parts`); the volume is the mean cosine
over the valid sources, per depth plane. No MLP is involved, so the figure measures the features.
Rows: the ``lite`` MobileNetV2 trunk from the ImageNet TFLite weights and from a seeded random
init, each with the random head (1x1-128-3x3-16, InstanceNorm) and as raw trunk features (24
channels), and the SimpleRecon ResNet stem at random init (the encoder the first shipped weights
trained from scratch). Rank Percentile: 0 = the GT plane scores best, 0.5 = chance.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from monoprior.training import datasplit as ds  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SPLIT = REPO / ds.SPLIT_FILE

TFLITE = REPO / ".." / "shared" / "models" / "tf2_mobilenet_v2_1.0_224_ptq.tflite"


def correlation_volume(model, batch, feats_fn):
    import torch

    geo, depths = model.plane_sweep_geometry(batch)
    b, s = batch["src_images_bs3hw"].shape[:2]
    img = model.normalise(batch["image_b3hw"])
    src = model.normalise(batch["src_images_bs3hw"].flatten(0, 1))
    ref = feats_fn(img)
    srcf = feats_fn(src).unflatten(0, (b, s))
    ref = ref / ref.norm(dim=1, keepdim=True).clamp(min=1e-6)
    srcf = srcf / srcf.norm(dim=2, keepdim=True).clamp(min=1e-6)
    if ref.shape[-2:] != (geo.h, geo.w):
        raise ValueError(f"features at {tuple(ref.shape[-2:])}, plane sweep at {(geo.h, geo.w)}")
    parts = dict(model.cost_volume.metadata_parts(ref, srcf, depths, geo))
    dots, mask = parts["dot"], parts["mask"]  # (B, S, D, H, W)
    return dots.sum(1) / mask.sum(1).clamp(min=1), depths


def main(argv=None) -> int:
    import torch

    from monoprior.evaluation.cost_volume import cost_volume_metrics
    from monoprior.io.frame_selection import select_online_tuples
    from monoprior.io.readers import read_sequence
    from monoprior.model import MPFModel, get_config
    from monoprior.training.data import TrainTuple, TupleDataset

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-keyframes", type=int, default=30, help="keyframes per sequence (default 30)")
    ap.add_argument("--sets", default="icl_val,tum_val")
    ap.add_argument("--json", default=None)
    ap.add_argument("--split", default=str(SPLIT))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    split = ds.load_split(args.split)
    root = split.data_root(REPO)
    cfg = get_config("lite")
    torch.manual_seed(0)
    pre = MPFModel(cfg, image_encoder_weights=TFLITE).eval()
    torch.manual_seed(0)
    scratch = MPFModel(cfg).eval()
    torch.manual_seed(0)
    resnet = MPFModel(replace(cfg, matching_encoder="resnet18", matching_stem_channels=32)).eval()
    variants = {
        "MobileNetV2 trunk, ImageNet (raw 24-ch)": (pre, pre.matching_encoder.trunk),
        "MobileNetV2 trunk, random init (raw 24-ch)": (scratch, scratch.matching_encoder.trunk),
        "MobileNetV2 trunk, ImageNet + random head (16-ch)": (pre, pre.matching_encoder),
        "MobileNetV2 trunk, random init + random head (16-ch)": (scratch, scratch.matching_encoder),
        "ResNet stem (SimpleRecon layout), random init + random head (16-ch)": (resnet, resnet.matching_encoder),
    }
    sets = split.eval_sets(root)
    out = {}
    for set_name in [s.strip() for s in args.sets.split(",") if s.strip()]:
        acc = {v: [] for v in variants}
        for folder in sets.get(set_name, []):
            seq = read_sequence(folder, format="dvmvs")
            tuples = select_online_tuples(seq.poses(), num_sources=7, seed=0)[: args.max_keyframes]
            dset = TupleDataset([seq], [TrainTuple(0, int(k), tuple(int(s) for s in srcs)) for k, srcs in tuples],
                                cfg.image_width, cfg.image_height)
            for i in range(len(dset)):
                batch = {k: (v[None] if torch.is_tensor(v) else v) for k, v in dset[i].items()}
                with torch.no_grad():
                    for name, (model, fn) in variants.items():
                        vol, planes = correlation_volume(model, batch, fn)
                        m = cost_volume_metrics(vol, planes, batch["depth_b1hw"], gt_downsample="median")
                        acc[name].append(m["rank_percentile"])
        out[set_name] = {v: (sum(a) / len(a) if a else None) for v, a in acc.items()}
        out[set_name]["keyframes"] = len(next(iter(acc.values())))
    print("| matching features (no training) | " + " | ".join(f"{s} Rank Percentile" for s in out) + " |")
    print("|---|" + "---|" * len(out))
    for v in variants:
        print(f"| {v} | " + " | ".join(f"{out[s][v]:.3f}" if out[s][v] is not None else "–" for s in out) + " |")
    print("keyframes: " + ", ".join(f"{s} {out[s]['keyframes']}" for s in out))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
