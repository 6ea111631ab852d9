#!/usr/bin/env python
"""Ship the learned prior, and the helpers the training campaign (scripts/campaign.py) ships MPF
weights with: the fp16 conversion and the demo's recorded metrics.

    python scripts/train_learned_prior.py --out runs/learned_prior      # the learned prior
    python scripts/ship_weights.py prior [--src runs/learned_prior/learned_prior.safetensors]

Shipped (package data, safetensors, fp16, each well under 25 MB): ``mpf-lite-fastdepth`` and the
default ``mpf-lite-learned`` (scripts/campaign.py, with their ``.card.json``), ``learned-prior-lite``
(this script, its card from the training run's summary).
"""

from __future__ import annotations

import argparse
import json
import sys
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
    args = ap.parse_args(argv)
    return ship_prior(args)


if __name__ == "__main__":
    sys.exit(main())
