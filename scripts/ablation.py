#!/usr/bin/env python
"""The paper's Table 6 ablation on this machine's data: train the ``lite`` model four times (base,
+F, +F,M, +F,M,V; same data, seed, schedule and step budget), evaluate every saved checkpoint on the
ICL-NUIM validation frames and the synthetic validation scenes, and write docs/ablation.md.

    python scripts/build_training_data.py          # once: data/ (see configs/data_split.json)
    python scripts/ablation.py --parallel 2        # train what is missing (resumes), evaluate, write the doc
    python scripts/ablation.py --table-only        # no training: tables from the saved checkpoints

Runs live in ``runs/ablation/<variant>/`` (Lightning checkpoints, ``weights.safetensors``, logs);
training resumes from ``checkpoints/last.ckpt`` when interrupted. Evaluations are cached in
``runs/ablation/<variant>/eval.json`` keyed by the weights file's SHA-256, so ``--table-only``
re-evaluates a checkpoint only when it changed (``--reevaluate`` forces it). Every number in the
doc comes from the saved weights.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _datasplit as ds  # noqa: E402

VARIANTS = ("base", "F", "FM", "FMV")
SHARED = "shared"  # the common first stage every row starts from (configs/ablation/shared.yaml)
LABELS = {"base": "base (SimpleRecon)", "F": "+F", "FM": "+F,M", "FMV": "+F,M,V", SHARED: "shared first stage (base)"}
RUNS = ds.REPO / "runs" / "ablation"
DOC = ds.REPO / "docs" / "ablation.md"
CONFIGS = ds.REPO / "configs" / "ablation"
COLS = (("abs_diff", "AbsDiff (m)", "{:.4f}"), ("abs_rel", "AbsRel", "{:.4f}"), ("sq_rel", "SqRel", "{:.4f}"),
        ("delta_105", "δ<1.05 (%)", "{:.2f}"), ("delta_125", "δ<1.25 (%)", "{:.2f}"))
SET_TITLES = {"icl_val": "ICL-NUIM living room kt2, validation (last quarter of the trajectory)",
              "synthetic_val": "Synthetic validation scenes (procedural rooms never trained on)"}


def sha256(path: Path) -> str:
    from monoprior.evaluation.weights_registry import file_sha256

    return file_sha256(path)


# ------------------------------------------------------------------------------------------ training
def variant_config(variant: str, steps: int, max_time_s: float = 0.0, runs: Path = RUNS):
    from monoprior.training.config import apply_overrides, load_config_file, train_config_from_dict

    cfg = train_config_from_dict(load_config_file(CONFIGS / f"{variant}.yaml"))
    ov = [("optim.max_steps", str(steps)), ("trainer.out_dir", str(runs / variant))]
    if cfg.trainer.init_weights:  # the shared stage of this runs folder
        ov.append(("trainer.init_weights", str(runs / SHARED / "weights.safetensors")))
    if max_time_s:
        ov.append(("trainer.max_time_s", str(max_time_s)))
    return apply_overrides(cfg, ov)


def train_one(variant: str, steps: int, max_time_s: float, runs: Path) -> int:
    """Train (or resume) one variant in this process; writes train_summary.json."""
    import torch

    from monoprior.io.atomic import write_json_atomic
    from monoprior.training.run import fit

    torch.set_num_threads(1)
    os.chdir(ds.REPO)  # config paths (data/..., ../shared/...) are relative to the repository root
    cfg = variant_config(variant, steps, max_time_s, runs)
    out = Path(cfg.trainer.out_dir)
    last = out / "checkpoints" / "last.ckpt"
    summary_path = out / "train_summary.json"
    prev = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    res = fit(cfg, resume=last if last.is_file() else None, quiet=True)
    seconds = float(prev.get("seconds", 0.0)) + res.seconds
    write_json_atomic(summary_path, {
        "variant": variant, "global_step": res.global_step, "max_steps": steps, "batch_size": cfg.data.batch_size,
        "stopped_early": res.stopped_early, "nonfinite_steps": res.nonfinite_steps, "train_tuples": res.train_tuples,
        "seconds": round(seconds, 1), "sessions": int(prev.get("sessions", 0)) + 1, "weights": str(res.weights),
        "finished": (not res.stopped_early) and res.global_step >= steps,
        "init_weights": cfg.trainer.init_weights or None,
        "init_steps": ds.weights_global_step(Path(cfg.trainer.init_weights)) if cfg.trainer.init_weights else 0,
    })
    print(f"{variant}: step {res.global_step}/{steps} in {res.seconds:.0f} s", file=sys.stderr)
    return 0


def is_trained(variant: str, steps: int, runs: Path) -> bool:
    s = runs / variant / "train_summary.json"
    w = runs / variant / "weights.safetensors"
    if not (s.is_file() and w.is_file()):
        return False
    d = json.loads(s.read_text())
    return bool(d.get("finished")) and int(d.get("max_steps", -1)) == steps


def train_all(variants, steps: int, parallel: int, max_time_s: float, runs: Path) -> None:
    todo = [v for v in variants if not is_trained(v, steps, runs)]
    running: list[tuple[str, subprocess.Popen, object]] = []
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    while todo or running:
        while todo and len(running) < max(1, parallel):
            v = todo.pop(0)
            (runs / v).mkdir(parents=True, exist_ok=True)
            log = open(runs / v / "train.log", "a")
            cmd = [sys.executable, str(Path(__file__).resolve()), "--train-one", v,
                   "--shared-steps" if v == SHARED else "--steps", str(steps), "--runs", str(runs), "--max-time", str(max_time_s)]
            print(f"training {v} ({steps} steps): log {runs / v / 'train.log'}", file=sys.stderr)
            running.append((v, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ds.REPO), log))
        time.sleep(2)
        for item in list(running):
            v, p, log = item
            if p.poll() is not None:
                log.close()
                running.remove(item)
                if p.returncode != 0:
                    raise SystemExit(f"training {v} failed (exit {p.returncode}); see {runs / v / 'train.log'}")


# ------------------------------------------------------------------------------------------ evaluation
def evaluate_variant(variant: str, split: dict, root: Path, runs: Path, reevaluate: bool = False,
                     max_keyframes: int | None = None) -> dict | None:
    import _evaluate

    from monoprior.io.atomic import write_json_atomic

    w = runs / variant / "weights.safetensors"
    if not w.is_file():
        return None
    digest = sha256(w)
    cache = runs / variant / "eval.json"
    if cache.is_file() and not reevaluate:
        d = json.loads(cache.read_text())
        if d.get("weights_sha256") == digest and d.get("max_keyframes") == max_keyframes:
            return d
    t = time.perf_counter()
    res = _evaluate.evaluate(w, split, root, prior="fastdepth", max_keyframes=max_keyframes)
    summary = runs / variant / "train_summary.json"
    d = {"variant": variant, "weights": str(w.resolve().relative_to(ds.REPO)) if w.resolve().is_relative_to(ds.REPO) else str(w),
         "weights_sha256": digest, "global_step": ds.weights_global_step(w), "max_keyframes": max_keyframes,
         "train": json.loads(summary.read_text()) if summary.is_file() else {}, "results": res,
         "eval_seconds": round(time.perf_counter() - t, 1)}
    write_json_atomic(cache, d)
    return d


# ------------------------------------------------------------------------------------------ tables
def _fmt(v, fmt: str) -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


def steps_label(e: dict) -> str:
    """A row's training steps: its own, after the shared first stage it started from ("800 + 300")."""
    own = e.get("global_step")
    init = int((e.get("train") or {}).get("init_steps") or 0)
    return f"{init} + {own}" if init else str(own)


def depth_table(evals: dict, set_name: str) -> str:
    header = ["Variant", "steps"] + [c[1] for c in COLS]
    rows = []
    prior = next((e["results"][set_name].get("prior") for e in evals.values() if set_name in e["results"]
                  and e["results"][set_name].get("prior")), None)
    if prior:
        rows.append(["FastDepth prior alone", "–"] + [_fmt(prior.get(k), f) for k, _, f in COLS])
    for v, e in evals.items():
        m = e["results"].get(set_name, {}).get("prediction", {})
        rows.append([LABELS[v], steps_label(e)] + [_fmt(m.get(k), f) for k, _, f in COLS])
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    n = next((e["results"][set_name]["frames"] for e in evals.values() if set_name in e["results"]), 0)
    return "\n".join(lines) + f"\n\n{n} keyframes."


def cv_table(evals: dict, set_name: str) -> str:
    keys = (("rank_percentile", "Rank Percentile ↓", "{:.3f}"), ("depth_margin", "Depth Margin ↑", "{:.3f}"),
            ("quadfit_mae", "Quadfit MAE (m) ↓", "{:.3f}"))
    header = ["Variant", "Resolution"] + [f"{h} before → after" for _, h, _ in keys]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for v, e in evals.items():
        cv = e["results"].get(set_name, {}).get("cost_volume", {})
        before, after = cv.get("before", {}), cv.get("after", {})
        for res in sorted(before, key=lambda r: -int(r.split("x")[0])):
            cells = [f"{_fmt(before[res].get(k), f)} → {_fmt(after.get(res, {}).get(k), f)}" for k, _, f in keys]
            lines.append("| " + " | ".join([LABELS[v], res] + cells) + " |")
    return "\n".join(lines)


def _change(reduction: float) -> str:
    return f"{100 * reduction:.1f} % lower" if reduction >= 0 else f"{-100 * reduction:.1f} % higher"


def targets(evals: dict, set_name: str) -> list[str]:
    """The issue's targets, each as a line saying met / missed and by how much."""
    out = []
    ar = {v: e["results"].get(set_name, {}).get("prediction", {}).get("abs_rel") for v, e in evals.items()}
    prior = next((e["results"][set_name].get("prior", {}).get("abs_rel") for e in evals.values()
                  if set_name in e["results"]), None)
    full, base = ar.get("FMV"), ar.get("base")
    if full is not None and base:
        red = 1 - full / base
        out.append(f"- +F,M,V vs base: AbsRel {full:.4f} vs {base:.4f}, {_change(red)} (target >= 10 % lower): "
                   + ("**met**" if red >= 0.10 else f"**missed** by {100 * (0.10 - red):.1f} points"))
    if full is not None and prior:
        red = 1 - full / prior
        out.append(f"- +F,M,V vs FastDepth alone: AbsRel {full:.4f} vs {prior:.4f}, {_change(red)} (target >= 30 % lower): "
                   + ("**met**" if red >= 0.30 else f"**missed** by {100 * (0.30 - red):.1f} points"))
    order = [v for v in VARIANTS if ar.get(v) is not None]
    for a, b in zip(order, order[1:]):
        ok = ar[b] <= ar[a]
        out.append(f"- {LABELS[b]} no worse than {LABELS[a]}: AbsRel {ar[b]:.4f} vs {ar[a]:.4f}: "
                   + ("**met**" if ok else f"**missed** ({100 * (ar[b] / ar[a] - 1):+.1f} %)"))
    return out


def training_table(evals: dict) -> str:
    lines = ["| Variant | steps (shared + own) | batch | tuples seen | train tuples | wall time (own) | non-finite steps skipped |", "|---|---|---|---|---|---|---|"]
    for v, e in evals.items():
        t = e.get("train", {})
        steps, b = t.get("global_step"), t.get("batch_size")
        seen = (steps + int(t.get("init_steps") or 0)) * b if steps is not None and b else None
        lines.append(f"| {LABELS[v]} | {steps_label(e)} | {b} | {seen} | {t.get('train_tuples')} | "
                     f"{_fmt(t.get('seconds', 0) / 60 if t.get('seconds') else None, '{:.1f} min')} | {t.get('nonfinite_steps')} |")
    return "\n".join(lines)


def readme_table(evals: dict) -> str:
    """The README's ablation table: AbsRel / δ<1.25 on both validation sets."""
    lines = ["| Variant | ICL-NUIM val AbsRel | ICL-NUIM val δ<1.25 | synthetic val AbsRel | synthetic val δ<1.25 |",
             "|---|---|---|---|---|"]
    def cell(m, k, f):
        return _fmt((m or {}).get(k), f)
    any_e = next(iter(evals.values()), None)
    if any_e:
        p_icl = any_e["results"].get("icl_val", {}).get("prior")
        p_syn = any_e["results"].get("synthetic_val", {}).get("prior")
        lines.append(f"| FastDepth prior alone | {cell(p_icl, 'abs_rel', '{:.4f}')} | {cell(p_icl, 'delta_125', '{:.1f}')} | "
                     f"{cell(p_syn, 'abs_rel', '{:.4f}')} | {cell(p_syn, 'delta_125', '{:.1f}')} |")
    for v, e in evals.items():
        a = e["results"].get("icl_val", {}).get("prediction")
        b = e["results"].get("synthetic_val", {}).get("prediction")
        lines.append(f"| {LABELS[v]} | {cell(a, 'abs_rel', '{:.4f}')} | {cell(a, 'delta_125', '{:.1f}')} | "
                     f"{cell(b, 'abs_rel', '{:.4f}')} | {cell(b, 'delta_125', '{:.1f}')} |")
    return "\n".join(lines)


def write_doc(evals: dict, split: dict, steps: int, doc: Path, runs: Path, shared_steps: int = 0) -> str:
    from monoprior.io.atomic import write_text_atomic

    sets = [s for s in ("icl_val", "synthetic_val") if any(s in e["results"] for e in evals.values())]
    parts = [DOC_HEAD.format(steps=steps, shared_steps=shared_steps)]
    parts.append("## Training\n\n" + training_table(evals))
    for s in sets:
        parts.append(f"## Depth: {SET_TITLES.get(s, s)}\n\n" + depth_table(evals, s))
        parts.append("Targets (issue 7), on this set:\n\n" + "\n".join(targets(evals, s)))
    for s in sets:
        parts.append(f"## Cost volume before → after the Fusion MLP (paper Table 7): {SET_TITLES.get(s, s)}\n\n"
                     + cv_table(evals, s) + "\n\nFor base there is no Fusion MLP (after = before). Rank Percentile: "
                     "0 = the GT plane scores highest; Depth Margin: softmax mass on the GT plane minus the best "
                     "plane more than one plane away; Quadfit MAE: sub-plane depth error of the volume's argmax.")
    notes = CONFIGS / "notes.md"
    if notes.is_file():  # hand-written findings (the numbers above are generated; the reading of them is not)
        parts.append(notes.read_text(encoding="utf-8").strip())
    parts.append("## README table\n\n" + readme_table(evals))
    parts.append(DOC_TAIL)
    text = "\n\n".join(parts) + "\n"
    write_text_atomic(doc, text)
    return text


DOC_HEAD = """# Table 6 ablation on this machine's data

Generated by `python scripts/ablation.py` from the saved checkpoints in `runs/ablation/` (regenerate
with `python scripts/ablation.py --table-only`). Do not edit the numbers by hand.

**Setup.** The `lite` model (256x192 input, 32 planes, MobileNetV2 image encoder; no ImageNet
weights, so nothing derived from third-party files is shipped) in two stages, on 2 CPU cores:

1. a **shared first stage**: the base model (SimpleRecon, no prior) trained from random
   initialisation for {shared_steps} steps at a constant learning rate (`configs/ablation/shared.yaml`,
   two threads). It plays the part of SimpleRecon's ImageNet initialisation, made by this project
   from its own data;
2. each row (`base`: SimpleRecon; `+F`: prior fusion into the cost volume; `+F,M`: + multi-scale
   fusion volumes; `+F,M,V`: + the virtual-plane loss) starts from those weights (tensors a row adds
   keep their seeded initialisation; the zero-initialised Fusion MLP makes `+F` start exactly as the
   base model) and trains {steps} more steps with its own architecture and objective: identical data,
   seed (0), optimiser (AdamW, lr 2e-4, x0.1 at 70 % and x0.01 at 90 % of the row's steps), batch
   (2), one CPU thread each. The base row continues the shared stage for the same steps, so every
   row has the same total budget.

The prior is the frozen NYU-trained FastDepth (`../shared/models/fast_depth_224.tflite`), cached
once per frame. The shared stage is evaluated as a row of its own: what the rows' own stages add.

**Data** (`configs/data_split.json`, built by `python scripts/build_training_data.py` into `data/`):
ICL-NUIM living room kt2 with a temporal split (the first 75 % of the posed frames train, the last
25 % are validation only), procedural synthetic rooms from `monoprior synth` (20 training scenes of
150 frames, 2 other rooms of 100 frames for validation), and the Replica office0 mesh rendered along
its trajectory (500 frames, training only). Training tuples: the DeepVideoMVS crawler (1 keyframe + 7
sources).

**Evaluation** (`scripts/_evaluate.py`): the online DeepVideoMVS keyframes of each validation
sequence (what `monoprior run` predicts), the final depth (1/2 input resolution) upsampled with
nearest to the GT (native 640x480 for ICL-NUIM), SimpleRecon's metrics (0.5 m < GT < 10 m, no
scaling, frame average). The FastDepth row is the prior alone on the same frames."""

DOC_TAIL = """## Commands

```
python scripts/build_training_data.py            # data/ (ICL split, synthetic rooms, Replica renders, prior cache)
python scripts/ablation.py --parallel 2          # the four trainings (resumable) + evaluation + this file
python scripts/ablation.py --table-only          # this file again from the saved checkpoints
```

## Limits (read before quoting these numbers)

* The budget is tiny: about a thousand batches of 2 per row on CPU threads, from random
  initialisation. SimpleRecon and MPF train for 110k steps at batch 16 on ScanNetV2 (1.8 M samples,
  about 800 times more, from ImageNet-initialised encoders). Differences between rows are of the size of run-to-run noise at this budget (one
  seed per row); the table says whether the prior helps *early in training on this data*, not whether
  the paper's Table 6 reproduces.
* ICL-NUIM validation is the same room as ICL-NUIM training (a later part of the trajectory); the
  synthetic validation rooms are new rooms of the same generator. Neither measures generalisation to
  real sequences the project never saw, which is what matters for users.
* FastDepth is trained on NYU (real Kinect indoor scenes) and is frozen; the "prior alone" row is
  what it gives on the same frames at the same resolution (no scaling).
* The evaluation sets are small (tens of keyframes), so differences of a few percent are noise.
* Training from scratch keeps the shipped weights free of third-party-derived parameters; an
  ImageNet-initialised encoder (the lite layout takes the MobileNetV2 TFLite weights) would learn
  faster but its weights could not be shipped."""


# ------------------------------------------------------------------------------------------ main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=None, help="each row's own steps (default: the configs', 300)")
    ap.add_argument("--shared-steps", type=int, default=None,
                    help="steps of the shared first stage every row starts from (default: shared.yaml's, 800)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated subset of base,F,FM,FMV")
    ap.add_argument("--parallel", type=int, default=1, help="trainings at a time, one thread each (default 1)")
    ap.add_argument("--max-time", type=float, default=0.0, help="safety wall-clock budget per training session (s); "
                    "a run stopped by it is resumed on the next call")
    ap.add_argument("--table-only", action="store_true", help="no training: evaluate saved checkpoints, write the doc")
    ap.add_argument("--no-eval", action="store_true", help="train only")
    ap.add_argument("--reevaluate", action="store_true", help="ignore cached evaluations")
    ap.add_argument("--max-keyframes", type=int, default=None, help="evaluate at most this many keyframes per sequence (trials)")
    ap.add_argument("--split", default=str(ds.DEFAULT_SPLIT))
    ap.add_argument("--data", default=None, help="data root (default: the split's, data/)")
    ap.add_argument("--runs", default=str(RUNS), help="runs folder (default runs/ablation)")
    ap.add_argument("--doc", default=str(DOC), help="markdown output (default docs/ablation.md)")
    ap.add_argument("--train-one", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    runs = Path(args.runs).resolve()
    from monoprior.training.config import load_config_file

    if args.steps is None:
        args.steps = int(load_config_file(CONFIGS / "FMV.yaml")["optim"]["max_steps"])
    if args.shared_steps is None:
        args.shared_steps = int(load_config_file(CONFIGS / f"{SHARED}.yaml")["optim"]["max_steps"])
    if args.train_one:
        return train_one(args.train_one, args.shared_steps if args.train_one == SHARED else args.steps, args.max_time, runs)
    import torch

    torch.set_num_threads(1)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        ap.error(f"unknown variant(s) {bad}; choose from {VARIANTS}")
    split = ds.load_split(args.split)
    root = ds.data_root(split, args.data)
    if not (root / "train_sequences.txt").is_file():
        ap.error(f"no training data under {root}: run python scripts/build_training_data.py first")
    if not args.table_only:
        if any(variant_config(v, args.steps, runs=runs).trainer.init_weights for v in variants):
            train_all([SHARED], args.shared_steps, 1, args.max_time, runs)  # alone: it uses both threads
        train_all(variants, args.steps, args.parallel, args.max_time, runs)
    if args.no_eval:
        return 0
    evals = {}
    shared_w = runs / SHARED / "weights.safetensors"
    for v in ([SHARED] if shared_w.is_file() else []) + variants:
        e = evaluate_variant(v, split, root, runs, args.reevaluate, args.max_keyframes)
        if e is None:
            print(f"{v}: no saved weights in {runs / v}: left out of the table", file=sys.stderr)
            continue
        evals[v] = e
    if not evals:
        print("nothing to tabulate", file=sys.stderr)
        return 1
    from monoprior.io.atomic import write_json_atomic

    write_json_atomic(runs / "results.json", evals)
    text = write_doc(evals, split, args.steps, Path(args.doc), runs, shared_steps=args.shared_steps)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
