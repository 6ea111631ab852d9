#!/usr/bin/env python
"""Ship the learned prior, and the helpers the training campaign (scripts/campaign.py) ships MPF
weights with: the fp16 conversion and the demo's recorded metrics.

    python scripts/train_learned_prior.py --out runs/learned_prior      # the learned prior
    python scripts/ship_weights.py prior [--src runs/learned_prior/learned_prior.safetensors]
    python -m monoprior train --config configs/experiments/far_planes.yaml --max-time 4800   # the far network
    python scripts/ship_weights.py far [--src runs/experiments/far_planes/weights.safetensors] [--cards-only]

Shipped (package data, safetensors, fp16, each well under 25 MB): ``mpf-lite-fastdepth`` and the
default ``mpf-lite-learned`` (scripts/campaign.py, with their ``.card.json``), ``learned-prior-lite``
(this script, its card from the training run's summary), ``mpf-lite-far`` (this script: the far-range
network that extends the hybrid's depth beyond its network's 5 m planes, ``--estimator.hybrid.far-weights auto``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from monoprior.campaign.export import to_fp16  # noqa: E402 - the one fp16 conversion
from monoprior.training import datasplit as ds  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SPLIT = REPO / ds.SPLIT_FILE

WEIGHTS_DIR = REPO / "src" / "monoprior" / "weights"
RUNS = REPO / "runs"
PRIOR_NAME = "learned-prior-lite"

PRIOR_CARD = """# {name}

The project's own `learned` monocular prior (`monoprior.priors.learned.LearnedDepthNormalNet`,
{params:,} parameters): metric depth, a depth confidence, camera-frame normals and a normal
concentration, from one image. It makes the default model self-contained (nothing outside the
repository is needed).

* **File**: `{file}` ({size:.1f} MiB, safetensors, float16; SHA-256 `{sha}`); used by
  `monoprior run SEQ` (default) and `--prior learned --prior-weights PATH`.
* **Training** (`scripts/train_learned_prior.py`): {training}. Every frame with depth of the training
  sequences of `configs/data_split.json` (TUM fr1_xyz first 70 %, ICL-NUIM kt2 first 75 %, procedural
  rooms with DTD photos, Replica office0 renders, single-view tuples) at 256x192, colour jitter +
  horizontal flip, Laplace NLL on log depth + von Mises-Fisher NLL on normals from GT depth, AdamW,
  randomly initialised.

## Validation (every frame of the validation sequences, 0.5 m < GT < 10 m, the prior alone)

| sequence | AbsRel | AbsDiff (m) | δ<1.25 (%) |
|---|---|---|---|
{metrics}

The MPF model cards give the prior alone on the online keyframes as well.

## Limits

A 1.5 M-parameter network trained for about 20 minutes on a CPU on a few sources: TUM fr1_xyz
validation is the same desk as its training part, so its figure there is not generalisation. On
real video of other rooms its scale can be far off; use a strong metric prior (Metric3Dv2, Depth
Anything V2 metric) where you can: the MPF model's Confidencer is trained to distrust a failing prior.
"""


def sha256(path: Path) -> str:
    from monoprior.evaluation.weights_registry import file_sha256

    return file_sha256(path)


def ship_prior(args) -> int:
    from monoprior.io.atomic import write_json_atomic, write_text_atomic
    from monoprior.priors.learned import load_learned_weights

    src = Path(args.src or RUNS / "learned_prior" / "learned_prior.safetensors")
    if not src.is_file():
        raise SystemExit(f"{src} not found: run scripts/train_learned_prior.py first")
    dst = WEIGHTS_DIR / f"{PRIOR_NAME}.safetensors"
    to_fp16(src, dst, {"trained_by": "scripts/train_learned_prior.py"})
    summary = src.parent / "summary.json"
    if summary.is_file():
        s = json.loads(summary.read_text())
        rows = "\n".join(f"| {k} | {v['abs_rel']:.4f} | {v['abs_diff']:.4f} | {v['delta_125']:.1f} |"
                         for k, v in (s.get("val") or {}).items())
        training = json.dumps({k: s.get(k) for k in ("steps", "batch_size", "lr", "seconds", "train_frames", "nonfinite_steps")})
        write_text_atomic(WEIGHTS_DIR / f"{PRIOR_NAME}.md", PRIOR_CARD.format(
            name=PRIOR_NAME, params=load_learned_weights(dst).num_parameters, file=f"monoprior/weights/{dst.name}",
            size=dst.stat().st_size / 2**20, sha=sha256(dst), training=training, metrics=rows))
    reg_path = WEIGHTS_DIR / "registry.json"
    reg = json.loads(reg_path.read_text()) if reg_path.is_file() else {}
    reg[PRIOR_NAME] = {"file": dst.name, "sha256": sha256(dst), "kind": "prior", "prior": "learned",
                       "card": f"{PRIOR_NAME}.md",
                       "description": "the project's own learned monocular prior (depth + normals), used by mpf-lite-learned"}
    write_json_atomic(reg_path, reg)
    print(f"shipped {dst} ({dst.stat().st_size / 2**20:.1f} MiB)")
    return 0


FAR_NAME = "mpf-lite-far"
FAR_CONFIG = "configs/experiments/far_planes.yaml"

FAR_CARD = """# {name}

MPF `lite` (+F,M,V, with the plane sweep's hints) whose 32 planes and sigmoid output reach 0.25-10 m
instead of the default network's 0.25-5 m. It is not a depth estimator of its own in `run`: with
`--estimator.hybrid.far-weights auto` (this file for the `learned` prior; off by default) the hybrid runs
it beside `mpf-lite-learned` and takes its depth only where either network puts a pixel beyond 4 m (80 %
of the default network's planes, which cut the far range there), aligned per frame to the hybrid's
output on the pixels both put inside. For halls (walls well beyond 5 m); it costs rooms whose far wall lies near
5 m. docs/geometric.md, "Planes to 10 m", has the measurements.

* **File**: `{file}` ({size:.1f} MiB, safetensors, float16; SHA-256 `{sha}`).
* **Training** (`python -m monoprior train --config {config}`, one CPU thread, {seconds}): the shipped
  `mpf-lite-learned` ({base_steps} steps, its card) continued for {steps} steps at 5e-5 (batch 2) with
  its planes widened to 10 m, on the shipped training list plus six procedural halls 9-14 m across
  (`configs/data_split.json` `synthetic.far_train_*`, scenes 4000-4005, built by
  `scripts/build_training_data.py`), with scene-scale augmentation (x0.6-1.6, half the tuples) and the
  `learned` prior (`learned-prior-lite`). {cumulative} optimiser steps in total.
* **Selection**: chosen over its 1,400-step continuation (`far_planes_continue.yaml`) on the validation sets only
  (`python scripts/estimators.py --experiments`, the halls `synth_far_val` are scenes 3000-3001).

## Validation (`run`'s protocol, AbsRel; results/hint_experiments.json)

{table}

## Limits

Trained for {cumulative} optimiser steps (batch 2-4) on a 2-core CPU, the last {steps} of them (about half an hour); the far range it learned comes from six procedural halls,
not from real far-range video, which none of the project's real training sources has. Alone it is no
better than the default network at room scale, and inside the hybrid's frame combination it is worse
on TUM (its hints): that is why it only extends the hybrid's output. On the built-in sample (a room
no training saw, its far wall near 5 m) it puts the 4-5 m wall too far: the hybrid's AbsRel there
0.096 without it, 0.112 with it; the default leaves it out.
"""


def ship_far(args) -> int:
    """The far-range network (``mpf-lite-far``): fp16 copy, card and registry entry."""
    from monoprior.io.atomic import write_json_atomic, write_text_atomic
    from monoprior.model.weights import read_config

    src = Path(args.src or RUNS / "experiments" / "far_planes" / "weights.safetensors")
    if not src.is_file():
        raise SystemExit(f"{src} not found: train it first (python -m monoprior train --config {FAR_CONFIG})")
    dst = WEIGHTS_DIR / f"{FAR_NAME}.safetensors"
    mcfg = read_config(src)
    steps = ds.weights_global_step(src) or 0
    reg_path = WEIGHTS_DIR / "registry.json"
    reg = json.loads(reg_path.read_text()) if reg_path.is_file() else {}
    base_steps = int(reg["mpf-lite-learned"]["training_steps"])
    if not (args.cards_only and dst.is_file()):  # (a re-export changes the file's hash: the metadata's order is not fixed)
        to_fp16(src, dst, {"trained_by": f"python -m monoprior train --config {FAR_CONFIG}", "base": "mpf-lite-learned",
                           "cumulative_steps": str(base_steps + steps)})
    log = src.parent.parent / f"{src.parent.name}.log"
    import re

    found = re.findall(r"finished at step \d+ .*? in ([\d.]+) s", log.read_text()) if log.is_file() else []
    seconds = f"{float(found[-1]):,.0f} s" if found else ""
    rows = ["| row | TUM val | ICL val | rooms | TUM jitter | ICL drift | halls |", "|---|---|---|---|---|---|---|"]
    sets = ("tum_val", "icl_val", "synthetic_val", "tum_val_posenoise", "icl_val_posedrift", "synthetic_far_val")
    for file, name, label in (("hint_experiments", "far-planes-network", "this network alone (float32, before export)"),
                              ("hint_experiments", "far-planes-hybrid-frame", "its own hybrid frame combination (float32)"),
                              ("estimators", "hybrid-frame-adapt", "the default without the flip average (`--no-flip`), without it"),
                              ("estimators", "hybrid-frame-adapt-far", "the same extended by it (`--no-flip --estimator.hybrid.far-weights auto`)")):
        res = REPO / "results" / f"{file}.json"
        table = json.loads(res.read_text())["data"]["rows"] if res.is_file() else {}
        if name in table:
            cells = [((table[name].get("sets") or {}).get(k) or {}).get("prediction", {}).get("abs_rel") for k in sets]
            rows.append(f"| {label} | " + " | ".join("–" if c is None else f"{c:.3f}" for c in cells) + " |")
    tails = REPO / "results" / "far_tails.json"
    if tails.is_file():  # the built-in sample and the doubled tails (scripts/far_tails.py)
        t = json.loads(tails.read_text())["data"]["rows"]
        rows += ["", "| `scripts/far_tails.py` | built-in sample | TUM val x2 | ICL val x2 |", "|---|---|---|---|"]
        for name, label in (("no-far", "the default (without it)"), ("far", "with it")):
            rows.append(f"| {label} | " + " | ".join(f"{t[name][k]['abs_rel']:.3f}" if k in t.get(name, {}) else "–"
                                                      for k in ("sample", "tum_val", "icl_val")) + " |")
    base_card = json.loads((WEIGHTS_DIR / "mpf-lite-learned.card.json").read_text())
    tuples = src.parent / "tuples_train.txt"
    stage = {"stage": "far_planes", "steps": steps, "batch_size": 2, "image_size": [mcfg.image_width, mcfg.image_height],
             "ablation": mcfg.ablation, "prior": "learned", "seconds": float(found[-1]) if found else None,
             "train_tuples": sum(1 for ln in tuples.read_text().splitlines() if ln.strip()) if tuples.is_file() else None,
             "config": FAR_CONFIG, "sweep_hints": True, "scene_scale": {"prob": 0.5, "scale_range": [0.6, 1.6]},
             "max_depth": float(mcfg.max_depth)}
    card = {"name": FAR_NAME, "row": base_card.get("row"), "prior": "learned", "base": "mpf-lite-learned",
            "cumulative_steps": base_steps + steps, "stages": [*base_card.get("stages", []), stage],
            "data": [*base_card.get("data", []), "synthetic.far_train_* (data/synth_far_train)"],
            "sha256": None, "exported": None}
    write_text_atomic(WEIGHTS_DIR / f"{FAR_NAME}.md", FAR_CARD.format(
        name=FAR_NAME, file=f"monoprior/weights/{dst.name}", size=dst.stat().st_size / 2**20, sha=sha256(dst), config=FAR_CONFIG,
        seconds=seconds or "about 30 minutes", base_steps=base_steps, steps=steps, cumulative=base_steps + steps,
        table="\n".join(rows)))
    old = WEIGHTS_DIR / f"{FAR_NAME}.card.json"
    kept = json.loads(old.read_text()).get("exported") if args.cards_only and old.is_file() else None
    card["sha256"], card["exported"] = sha256(dst), kept or time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    write_json_atomic(WEIGHTS_DIR / f"{FAR_NAME}.card.json", card)
    reg[FAR_NAME] = {"file": dst.name, "sha256": sha256(dst), "kind": "mpf", "prior": "learned", "far_for_prior": "learned",
                     "prior_weights": "learned-prior-lite", "card": f"{FAR_NAME}.md", "training_steps": base_steps + steps,
                     "max_depth_m": float(mcfg.max_depth),
                     "description": "MPF lite with planes to 10 m: extends the hybrid's depth beyond its network's 5 m planes (--estimator.hybrid.far-weights auto)"}
    write_json_atomic(reg_path, reg)
    print(f"{'kept' if args.cards_only else 'shipped'} {dst} ({dst.stat().st_size / 2**20:.1f} MiB, {base_steps + steps} cumulative steps), its card rewritten")
    return 0


def demo_metrics() -> dict:
    """``monoprior demo``'s depth metrics (whole built-in sample, shipped default, 1 thread), recorded in
    registry.json: the README quotes them and tests/test_demo.py checks a fresh demo against them."""
    import tempfile

    from monoprior.cli.cmd_demo import run_demo

    with tempfile.TemporaryDirectory() as d:
        summary = run_demo(d, threads=1, progress=False)
    depth = summary.metrics["depth"]
    keys = ("abs_rel", "delta_125")
    return {"command": "monoprior demo --threads 1", "num_frames": summary.metrics["num_frames"],
            **{f"{who}_{k}": round(float(depth[who][k]), 4) for who in ("prediction", "prior") for k in keys}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("prior", help="ship the learned prior (fp16), its card and registry entry")
    p.add_argument("--src", default=None)
    p = sub.add_parser("far", help="ship the far-range network mpf-lite-far (fp16), its card and registry entry")
    p.add_argument("--src", default=None)
    p.add_argument("--cards-only", action="store_true", help="keep the shipped file, rewrite its card and registry entry")
    args = ap.parse_args(argv)
    return ship_prior(args) if args.cmd == "prior" else ship_far(args)


if __name__ == "__main__":
    sys.exit(main())
