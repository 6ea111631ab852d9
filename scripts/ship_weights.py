#!/usr/bin/env python
"""Produce the weights shipped in ``src/monoprior/weights/`` with their model cards and registry.

    python scripts/train_learned_prior.py                     # runs/learned_prior/learned_prior.safetensors
    python scripts/ship_weights.py prior                      # ship the learned prior (fp16) + card
    python scripts/ship_weights.py finetune --prior fastdepth # the ablation row (--row, default +F) continued with FastDepth maps
    python scripts/ship_weights.py finetune --prior learned   # the same row continued with the learned prior's maps
    python scripts/ship_weights.py export                     # evaluate, fp16, model cards, registry.json

Shipped (package data, safetensors, fp16, each well under 25 MB):

* ``mpf-lite-fastdepth``: the full model (+F,M,V) for the FastDepth prior: the ablation's +F,M,V run
  (runs/ablation/FMV) continued by ``finetune --prior fastdepth`` when that run exists. The user
  supplies ``fast_depth_224.tflite`` at run time (``--prior fastdepth --prior-weights PATH``).
* ``mpf-lite-learned``: the self-contained default: the same +F,M,V weights continued with the
  project's own ``learned`` prior (``finetune --prior learned``).
* ``learned-prior-lite``: the ``learned`` prior network (scripts/train_learned_prior.py).

Every metric in a card is measured on the shipped (fp16) file (scripts/_evaluate.py protocol).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _datasplit as ds  # noqa: E402

WEIGHTS_DIR = ds.REPO / "src" / "monoprior" / "weights"
RUNS = ds.REPO / "runs"
CONFIGS = ds.REPO / "configs" / "ablation"
NAMES = {"fastdepth": "mpf-lite-fastdepth", "learned": "mpf-lite-learned"}
PRIOR_NAME = "learned-prior-lite"
COLS = (("abs_diff", "AbsDiff (m)", "{:.4f}"), ("abs_rel", "AbsRel", "{:.4f}"), ("sq_rel", "SqRel", "{:.4f}"),
        ("delta_105", "δ<1.05 (%)", "{:.2f}"), ("delta_125", "δ<1.25 (%)", "{:.2f}"))


def sha256(path: Path) -> str:
    from monoprior.evaluation.weights_registry import file_sha256

    return file_sha256(path)


def to_fp16(src: Path, dst: Path, extra: dict | None = None) -> None:
    """Copy a safetensors file with floating tensors in float16 (metadata kept, plus ``extra``)."""
    import torch
    from safetensors import safe_open
    from safetensors.torch import save_file

    from monoprior.io.atomic import atomic_path

    with safe_open(str(src), framework="pt") as f:
        meta = dict(f.metadata() or {})
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    for k, v in tensors.items():
        if v.is_floating_point():
            if v.abs().max() > 60000:
                raise SystemExit(f"{src}: tensor {k} does not fit float16")
            tensors[k] = v.to(torch.float16).contiguous()
    meta.update({str(k): (v if isinstance(v, str) else json.dumps(v)) for k, v in (extra or {}).items()})
    meta["dtype"] = "float16"
    dst.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(dst) as tmp:
        save_file(tensors, str(tmp), metadata=meta)


def ship_prior(args) -> int:
    src = Path(args.src or RUNS / "learned_prior" / "learned_prior.safetensors")
    if not src.is_file():
        raise SystemExit(f"{src} not found: run scripts/train_learned_prior.py first")
    dst = WEIGHTS_DIR / f"{PRIOR_NAME}.safetensors"
    to_fp16(src, dst, {"trained_by": "scripts/train_learned_prior.py"})
    print(f"shipped {dst} ({dst.stat().st_size / 2**20:.1f} MiB)")
    return 0


# ------------------------------------------------------------------------------------------ finetune
def finetune(args) -> int:
    import torch

    from monoprior.io.atomic import write_json_atomic
    from monoprior.model import read_config
    from monoprior.model.config import config_differences
    from monoprior.training.config import apply_overrides, load_config_file, train_config_from_dict
    from monoprior.training.run import fit

    torch.set_num_threads(1)
    os.chdir(ds.REPO)
    init = Path(args.init or RUNS / "ablation" / args.row / "weights.safetensors")
    t_wait = time.monotonic()
    while not (init.is_file() and (init.parent / "train_summary.json").is_file()
               and json.loads((init.parent / "train_summary.json").read_text()).get("finished")):
        if time.monotonic() - t_wait > args.wait:
            raise SystemExit(f"{init} not ready (no finished run beside it)")
        time.sleep(10)
    if args.prior == "learned" and not (WEIGHTS_DIR / f"{PRIOR_NAME}.safetensors").is_file():
        raise SystemExit("ship the learned prior first: scripts/ship_weights.py prior")
    cfg = train_config_from_dict(load_config_file(CONFIGS / f"ship_{args.prior}.yaml"))
    ov = [("model.ablation", args.row)]
    if args.steps:
        ov.append(("optim.max_steps", str(args.steps)))
    if args.max_time:
        ov.append(("trainer.max_time_s", str(args.max_time)))
    ov.append(("trainer.init_weights", _rel(init)))
    cfg = apply_overrides(cfg, ov)
    diff = config_differences(read_config(init), cfg.model)
    if diff:  # a continuation, not a change of architecture
        raise SystemExit(f"{init} is not a {args.row} model (differs in {', '.join(diff)}); pick it with --row")
    out = Path(cfg.trainer.out_dir)
    last = out / "checkpoints" / "last.ckpt"
    res = fit(cfg, resume=last if last.is_file() else None, quiet=True)
    summary_path = out / "train_summary.json"
    prev = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    write_json_atomic(summary_path, {
        "prior": args.prior, "init": _rel(init), "init_steps": ds.weights_global_step(init),
        "global_step": res.global_step, "max_steps": cfg.optim.max_steps, "batch_size": cfg.data.batch_size,
        "stopped_early": res.stopped_early, "nonfinite_steps": res.nonfinite_steps, "train_tuples": res.train_tuples,
        "seconds": round(float(prev.get("seconds", 0.0)) + res.seconds, 1), "weights": str(res.weights),
        "finished": not res.stopped_early})
    print(f"finetune {args.prior}: step {res.global_step}/{cfg.optim.max_steps} in {res.seconds:.0f} s -> {res.weights}")
    return 0


def _rel(p: Path) -> str:
    p = Path(p).resolve()
    return str(p.relative_to(ds.REPO)) if p.is_relative_to(ds.REPO) else str(p)


# ------------------------------------------------------------------------------------------ export
def _fmt(v, f):
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f.format(v)


def metrics_table(res: dict, rows=(("prediction", "MPF (this model)"), ("prior", "prior alone"))) -> str:
    lines = ["| Set | Method | " + " | ".join(c[1] for c in COLS) + " | keyframes |", "|---|---|" + "---|" * (len(COLS) + 1)]
    for set_name, r in res.items():
        for key, label in rows:
            m = r.get(key)
            if m:
                lines.append(f"| {set_name} | {label} | " + " | ".join(_fmt(m.get(k), f) for k, _, f in COLS)
                             + f" | {r.get('frames')} |")
    return "\n".join(lines)


def _train_lines(summary_path: Path) -> tuple[str, int | None]:
    if not summary_path.is_file():
        return "(no training summary found)", None
    s = json.loads(summary_path.read_text())
    steps = s.get("global_step")
    return json.dumps({k: s.get(k) for k in ("global_step", "max_steps", "batch_size", "seconds", "train_tuples",
                                             "nonfinite_steps", "init", "init_steps") if k in s}), steps


ROW_LABELS = {"F": "+F", "FM": "+F,M", "FMV": "+F,M,V"}
ROW_DESC = {"F": "prior fusion into the cost volume (Confidencer + Fusion MLP); no multi-scale fusion volumes, "
                 "no virtual-plane loss",
            "FM": "prior fusion into the cost volume and multi-scale fusion volumes; no virtual-plane loss",
            "FMV": "prior fusion into the cost volume, multi-scale fusion volumes, trained with the virtual-plane loss"}
ROW_WHY = {"F": ("the row with the lowest AbsRel among the prior-using rows of the Table 6 ablation on this machine "
                 "(docs/ablation.md); at this CPU budget the rows with multi-scale fusion volumes trained worse."),
           "FM": "chosen with `--row FM`; docs/ablation.md compares it with the other rows.",
           "FMV": "the paper's full model (`--row FMV`); docs/ablation.md compares it with the other rows."}

CARD = """# {name}

{summary}

* **File**: `{file}` ({size:.1f} MiB, safetensors, float16; SHA-256 `{sha}`), loaded with
  `monoprior run SEQ {usage}`.
* **Architecture**: MPF `lite` preset, ablation row `{row}` (SimpleRecon backbone with MobileNetV2 image
  encoder, 256x192 input, 32 depth planes 0.25-5 m, 7 source frames; {row_desc}). Why this row:
  {row_why} Full config in the file's metadata
  (`monoprior_model_config`).
* **Prior**: {prior}
* **Training data** (`configs/data_split.json`, built by `scripts/build_training_data.py`): ICL-NUIM
  living room kt2 (first 75 % of the trajectory), 20 procedural synthetic rooms (`monoprior synth`), the
  Replica office0 mesh rendered along its trajectory; DeepVideoMVS crawler tuples. Randomly
  initialised (no ImageNet weights).
* **Training**: {training}, AdamW, batch 2, on CPU threads (learning rates and schedules: the
  configs under `configs/ablation/`). Stages: {stages}.
* **Reproduce**: `python scripts/build_training_data.py && python scripts/ablation.py && {reproduce}`.

## Metrics (measured on this file)

Online DeepVideoMVS keyframes of the validation sequences, SimpleRecon protocol (nearest upsampling
to the GT, 0.5 m < GT < 10 m, no scaling, frame average). `icl_val`: the last quarter of ICL-NUIM kt2
(never trained on, but the same room as training); `synthetic_val`: 2 procedural rooms never trained on.

{metrics}

## Limits

Trained for {total_steps} optimiser steps at batch 2 on a 2-core CPU, on three small sources (one real-looking
room, procedural rooms, one scanned office). The paper's recipe is 110k steps at batch 16 on ScanNetV2.
Expect much larger errors on real video than above, and rely on the prior ({prior_short}) for scale.
This file is for the demo and for trying the tool; train your own (`monoprior train`,
`configs/train_paper_scannet.yaml`) for real use.
"""

PRIOR_CARD = """# {name}

The project's own `learned` monocular prior (`monoprior.priors.learned.LearnedDepthNormalNet`,
{params:,} parameters): metric depth, a depth confidence, camera-frame normals and a normal
concentration, from one image. It makes the default model self-contained (nothing outside the
repository is needed).

* **File**: `{file}` ({size:.1f} MiB, safetensors, float16; SHA-256 `{sha}`); used by
  `monoprior run SEQ` (default) and `--prior learned --prior-weights PATH`.
* **Training** (`scripts/train_learned_prior.py`): {training}. Every frame of the training sequences
  of `configs/data_split.json` (ICL-NUIM kt2 first 75 %, the procedural training rooms, Replica office0 renders) at
  256x192, colour jitter + horizontal flip, Laplace NLL on log depth + von Mises-Fisher NLL on normals
  from GT depth, AdamW, randomly initialised.

## Metrics (measured on this file, as the prior of mpf-lite-learned)

{metrics}

## Limits

A 1.5 M-parameter network trained for minutes on a CPU on three small sources: it knows roughly how
far walls and furniture are in rooms like those, not much more. On real video its scale can be far
off; use a strong metric prior (Metric3Dv2, Depth Anything V2 metric) where you can.
"""


def _prior_card(prior_file: Path, summary_path: Path, res: dict) -> str:
    """The learned prior's model card from its training summary and the evaluation ``res``."""
    from monoprior.priors.learned import load_learned_weights

    s = json.loads(summary_path.read_text())
    return PRIOR_CARD.format(
        name=PRIOR_NAME, params=load_learned_weights(prior_file).num_parameters,
        file=f"monoprior/weights/{prior_file.name}", size=prior_file.stat().st_size / 2**20, sha=sha256(prior_file),
        training=json.dumps({k: s.get(k) for k in ("steps", "batch_size", "lr", "seconds", "train_frames",
                                                  "nonfinite_steps")}),
        metrics=metrics_table(res, rows=(("prior", "learned prior alone"),)))


def export(args) -> int:
    import _evaluate

    from monoprior.io.atomic import write_json_atomic, write_text_atomic

    split = ds.load_split(args.split)
    root = ds.data_root(split, args.data)
    registry = {}
    reg_path = WEIGHTS_DIR / "registry.json"
    prior_file = WEIGHTS_DIR / f"{PRIOR_NAME}.safetensors"
    for prior in (args.only,) if args.only else ("fastdepth", "learned"):
        name = NAMES[prior]
        ft = RUNS / "ship" / prior
        ft_summary = ft / "train_summary.json"
        abl = RUNS / "ablation" / args.row
        row = ROW_LABELS[args.row]
        shared = [("shared first stage (base, no prior)", RUNS / "ablation" / "shared" / "train_summary.json")]
        shared = [st for st in shared if st[1].is_file()]
        use_ft = not (prior == "fastdepth" and args.fastdepth_source == "ablation")
        if use_ft and (ft / "weights.safetensors").is_file() and ft_summary.is_file():
            src, stages = ft / "weights.safetensors", [*shared, (f"ablation {row} (FastDepth maps)", abl / "train_summary.json"),
                                                       (f"continued with {prior} maps", ft_summary)]
        elif prior == "fastdepth" and (abl / "weights.safetensors").is_file():
            src, stages = abl / "weights.safetensors", [*shared, (f"ablation {row} (FastDepth maps)", abl / "train_summary.json")]
        else:
            print(f"{name}: no trained weights (runs/ship/{prior} or runs/ablation/{args.row}): skipped", file=sys.stderr)
            continue
        if prior == "learned" and not prior_file.is_file():
            print(f"{name}: the learned prior is not shipped: skipped", file=sys.stderr)
            continue
        dst = WEIGHTS_DIR / f"{name}.safetensors"
        to_fp16(src, dst, {"shipped_name": name, "prior": prior})
        pw = ds.fastdepth_weights(split) if prior == "fastdepth" else prior_file
        print(f"evaluating {dst.name} with the {prior} prior ...", file=sys.stderr)
        res = _evaluate.evaluate(dst, split, root, prior=prior, prior_weights=pw, max_keyframes=args.max_keyframes)
        total_steps, stage_txt = 0, []
        for label, sp in stages:
            line, steps = _train_lines(sp)
            stage_txt.append(f"{label}: {line}")
            total_steps += steps or 0
        usage = "--prior fastdepth --prior-weights fast_depth_224.tflite" if prior == "fastdepth" else "(the default)"
        summary = (f"The MPF model (ablation row {row}) for the FastDepth prior (the NYU-trained `fast_depth_224.tflite`, which you "
                   "supply at run time; it is not shipped)." if prior == "fastdepth" else
                   f"The self-contained default: the MPF model (ablation row {row}) for the project's own `learned` prior "
                   f"(`{PRIOR_NAME}`, shipped beside it), so `monoprior run SEQ` and `monoprior demo` need nothing "
                   "outside the repository.")
        card = CARD.format(
            name=name, summary=summary, file=f"monoprior/weights/{dst.name}", size=dst.stat().st_size / 2**20,
            sha=sha256(dst), usage=usage,
            prior=("FastDepth (MobileNetV1 + NNConv5, NYU Depth v2, int8 TFLite run through the project's torch "
                   "port); its confidence channels are zero." if prior == "fastdepth" else
                   f"`learned` (`{PRIOR_NAME}`, see its card)."),
            training=f"{total_steps} optimiser steps in total", stages="; ".join(stage_txt),
            reproduce=((f"python scripts/ship_weights.py finetune --prior fastdepth --row {args.row} && "
                        f"python scripts/ship_weights.py export --row {args.row}" if use_ft else
                        f"python scripts/ship_weights.py export --fastdepth-source ablation --row {args.row}")
                       if prior == "fastdepth" else
                       f"python scripts/ship_weights.py finetune --prior learned --row {args.row} && "
                       f"python scripts/ship_weights.py export --fastdepth-source ablation --row {args.row}"),
            row=row, row_desc=ROW_DESC[args.row], row_why=ROW_WHY[args.row],
            metrics=metrics_table(res), prior_short="FastDepth" if prior == "fastdepth" else "the learned prior",
            total_steps=total_steps)
        write_text_atomic(WEIGHTS_DIR / f"{name}.md", card)
        write_json_atomic(RUNS / "ship" / f"{name}.eval.json", res)
        registry[name] = {
            "file": dst.name, "sha256": sha256(dst), "kind": "mpf", "prior": prior,
            "default_for_prior": prior, "card": f"{name}.md", "training_steps": total_steps,
            "description": (f"MPF lite {row} for the FastDepth prior (supply fast_depth_224.tflite)" if prior == "fastdepth"
                            else f"MPF lite {row} for the learned prior ({PRIOR_NAME}); the self-contained default"),
        }
        if prior == "learned":
            registry[name]["prior_weights"] = PRIOR_NAME
            lp_summary = RUNS / "learned_prior" / "summary.json"
            if not lp_summary.is_file():  # the prior was not retrained here: its card stays as written
                print(f"{PRIOR_NAME}: no {lp_summary}: its model card is left as it is", file=sys.stderr)
            else:
                write_text_atomic(WEIGHTS_DIR / f"{PRIOR_NAME}.md", _prior_card(prior_file, lp_summary, res))
            registry[PRIOR_NAME] = {"file": prior_file.name, "sha256": sha256(prior_file), "kind": "prior",
                                    "prior": "learned", "card": f"{PRIOR_NAME}.md",
                                    "description": "the project's own learned monocular prior (depth + normals), used by mpf-lite-learned"}
    if not registry:
        print("nothing exported", file=sys.stderr)
        return 1
    old = json.loads(reg_path.read_text()) if reg_path.is_file() else {}
    old.update(registry)
    write_json_atomic(reg_path, old)
    if NAMES["learned"] in registry:  # the demo's default changed: measure the demo with it
        print("running monoprior demo with the new default ...", file=sys.stderr)
        old[NAMES["learned"]]["demo_metrics"] = demo_metrics()
        write_json_atomic(reg_path, old)
    print(f"registry: {reg_path}: {', '.join(old)}")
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
    p = sub.add_parser("prior", help="ship the learned prior (fp16)")
    p.add_argument("--src", default=None)
    p = sub.add_parser("finetune", help="continue an ablation row's weights with a prior's maps")
    p.add_argument("--prior", choices=("fastdepth", "learned"), required=True)
    p.add_argument("--steps", type=int, default=None, help="steps of this stage (default: the config's, 150)")
    p.add_argument("--max-time", type=float, default=0.0, help="wall-clock budget (s); resumable")
    p.add_argument("--init", default=None, help="weights to start from (default runs/ablation/ROW/weights.safetensors)")
    p.add_argument("--wait", type=float, default=3600.0, help="seconds to wait for the init weights to appear")
    p = sub.add_parser("export", help="evaluate, fp16, model cards, registry")
    p.add_argument("--max-keyframes", type=int, default=None)
    p.add_argument("--only", choices=("fastdepth", "learned"), default=None, help="export only this model")
    p.add_argument("--fastdepth-source", choices=("finetune", "ablation"), default="finetune",
                   help="ship the continued run (default) or the ablation row's weights as mpf-lite-fastdepth")
    for name in ("finetune", "export"):
        sub.choices[name].add_argument("--row", choices=tuple(ROW_LABELS), default="F",
                                       help="the ablation row the shipped models come from (default F: the best "
                                            "prior-using row of docs/ablation.md)")
    for p in sub.choices.values():
        p.add_argument("--split", default=str(ds.DEFAULT_SPLIT))
        p.add_argument("--data", default=None)
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    return {"prior": ship_prior, "finetune": finetune, "export": export}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
