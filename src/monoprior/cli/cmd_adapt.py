"""``monoprior adapt SEQUENCE --out OUT``: self-supervised test-time adaptation of MPF weights to one
posed sequence (no GT), written to OUT/adapted.safetensors with OUT/adapted.card.json (docs/adapt.md).

:func:`run_adaptation` composes the stages: the pipeline's tuple gathering and pseudo-labels
(monoprior/pipeline/adapt_data.py) and the training loop (monoprior/training/adapt.py); ``monoprior
run --adapt`` calls it before its final pass.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

NAME = "adapt"
HELP = "fine-tune MPF weights on a posed sequence without GT (photometric + plane-sweep pseudo-labels)"
DESCRIPTION = (
    "Self-supervised test-time adaptation: the keyframe tuples `monoprior run` would predict, the frozen encoders' "
    "features cached, and the cost-volume, fusion and decoder parts fine-tuned within --adapt-time seconds on a "
    "photometric reprojection loss with the known poses, pseudo-labels from the training-free plane sweep that pass "
    "the multi-view consistency filter, edge-aware smoothness and a pull towards the initial weights; early stopping "
    "on held-out keyframes. Writes OUT/adapted.safetensors and OUT/adapted.card.json (use them with "
    "`monoprior run --weights OUT/adapted.safetensors --prior ...`, or run `monoprior run --adapt`). "
    "--resume continues a killed adaptation."
)


def add_adapt_options(p, with_switch: bool = False) -> None:
    from monoprior.training.adapt import DEFAULT_TIME_S

    g = p.add_argument_group("test-time adaptation (docs/adapt.md)")
    if with_switch:
        g.add_argument("--adapt", action="store_true",
                       help="fine-tune the weights on this sequence first (self-supervised, no GT; OUT/adapt/), then run with them")
    g.add_argument("--adapt-time", type=float, default=DEFAULT_TIME_S, metavar="S",
                   help=f"seconds the whole adaptation may take (default {DEFAULT_TIME_S:.0f}: 300 keyframes on 2 CPU cores)")
    g.add_argument("--adapt-lr", type=float, default=None, metavar="LR", help="Adam learning rate (default 5e-5)")
    g.add_argument("--adapt-fp32", action="store_true", help="write the adapted weights in float32 (default float16)")


def adapt_config_from_args(args):
    from monoprior.training.adapt import AdaptConfig

    kw = {"time_s": float(args.adapt_time), "dtype": "float32" if args.adapt_fp32 else "float16"}
    if args.adapt_lr is not None:
        kw["lr"] = float(args.adapt_lr)
    cfg = AdaptConfig(**kw)
    cfg.validate()
    return cfg


def run_adaptation(run_cfg, acfg, out, resume: bool = False, progress: bool = True, step_hook=None) -> dict:
    """Adapt ``run_cfg``'s weights to ``run_cfg``'s sequence into ``out``; returns the card (with
    ``prior`` and ``prior_weights``, what a run with the adapted weights must use). With ``resume``, a
    complete adaptation of the same inputs is reused and a killed one continued."""
    from monoprior.evaluation.weights_registry import file_sha256
    from monoprior.io.atomic import finite_json
    from monoprior.io.errors import InputError
    from monoprior.pipeline.adapt_data import gather_tuples, prepare_tuples, pseudo_label_filter_config
    from monoprior.pipeline.config import resolve_device
    from monoprior.pipeline.job import load_models, open_sequence
    from monoprior.training.adapt import adapt_model, read_card, read_state

    started = time.perf_counter()
    acfg.validate()
    run_cfg.check()
    if run_cfg.model == "geometric":
        raise InputError(None, "adaptation fine-tunes the MPF network: --model geometric has no weights to adapt")
    if run_cfg.model == "hybrid":  # the hybrid's network is what adapts; the run then combines the adapted network
        from monoprior.model.hybrid import HybridConfig

        mc = run_cfg.model_config
        run_cfg = dataclasses.replace(run_cfg, model="mpf", model_config="lite" if isinstance(mc, HybridConfig) else mc)
    if run_cfg.threads:
        import torch

        torch.set_num_threads(int(run_cfg.threads))
    device = resolve_device(run_cfg.device)
    seq, opts = open_sequence(run_cfg)
    m = load_models(run_cfg, device, seq)
    if m.untrained or m.weights_path is None:
        raise InputError(None, "adaptation needs trained MPF weights to start from (--weights, or the shipped default for the prior)")
    out = Path(out)
    sha = file_sha256(m.weights_path)
    base = {"weights": str(m.weights_spec), "path": str(m.weights_path), "sha256": sha, "prior": m.prior.cache_key}
    fingerprint = {"sequence": str(Path(run_cfg.sequence).resolve()), "format": seq.format, "frames_available": len(seq),
                   "reader_options": finite_json(opts), "weights": f"{m.weights_path}#{sha[:16]}", "prior": m.prior.cache_key,
                   "seed": run_cfg.seed}
    prior_name = m.prior.name
    prior_weights = _prior_weights(run_cfg, m)
    if resume:
        card = read_card(out)
        same = card is not None and {k: v for k, v in card.get("fingerprint", {}).items() if k not in ("tuples", "stride")} \
            == finite_json({"adapt_config": acfg.fingerprint(), **fingerprint})
        if same and (out / card.get("weights_file", "")).is_file() and file_sha256(out / card["weights_file"]) == card.get("sha256"):
            if progress:
                print(f"monoprior adapt: reusing the complete adaptation in {out}", file=sys.stderr)
            return {**card, "prior_name": prior_name, "prior_weights": prior_weights, "reused": True}
    state = read_state(out) if resume else None
    mcfg = m.model.cfg
    data = gather_tuples(seq, mcfg.image_width, mcfg.image_height, mcfg.num_sources, run_cfg.seed, progress)
    if not data.tuples:
        raise InputError(run_cfg.sequence, "no keyframe tuple to adapt on (too few frames with valid poses, or no camera motion)")
    remaining = acfg.time_s - (time.perf_counter() - started)
    stride = int(state["stride"]) if state is not None and "stride" in state else None
    prepare_tuples(data, m.prior, device, filter_cfg=pseudo_label_filter_config(),
                   budget_s=max(acfg.prepare_share * remaining, 1e-3), stride=stride, progress=progress)
    res = adapt_model(m.model, data, acfg, out, fingerprint, base, started=started, resume=resume, device=device,
                      progress=progress, step_hook=step_hook)
    return {**res.card, "prior_name": prior_name, "prior_weights": prior_weights, "reused": False}


def _prior_weights(run_cfg, m) -> str | None:
    from monoprior.evaluation.weights_registry import resolve_run_defaults

    _, _, pw, _ = resolve_run_defaults(run_cfg.weights, run_cfg.prior, run_cfg.prior_weights)
    return pw


def summary_line(card: dict) -> str:
    """One line of an adaptation's figures."""
    def f(v, fmt="{:.4f}"):
        return "n/a" if v is None else fmt.format(v)

    lb, la = card.get("losses_before") or {}, card.get("losses_after") or {}
    return (f"{card['steps']} steps in {card['seconds']:.0f} s ({card['stop_reason']}), {card['tuples']} tuples "
            f"({card['held_out_tuples']} held out); held-out pseudo-label log-L1 {f(card.get('held_out_pseudo_l1_before'))} -> "
            f"{f(card.get('held_out_pseudo_l1_after'))}; probe loss {f(lb.get('loss'))} -> {f(la.get('loss'))} "
            f"(photometric {f(lb.get('photometric'))} -> {f(la.get('photometric'))})")


def add_arguments(p) -> None:
    from monoprior.cli.common import add_sequence_arguments

    add_sequence_arguments(p)
    p.add_argument("--out", required=True, metavar="OUT", help="output folder (adapted.safetensors, adapted.card.json)")
    p.add_argument("--weights", default=None, metavar="W",
                   help="MPF weights to start from: a .safetensors file or a registered name (default: the shipped default "
                        "weights for the prior)")
    p.add_argument("--prior", default=None, metavar="P", help="monocular prior (default: that of the shipped default weights)")
    p.add_argument("--prior-weights", default=None, metavar="PATH", help="weights file/folder of the prior, or a registered name")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda[:N] (default auto)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--resume", action="store_true", help="continue a killed adaptation in OUT (or reuse a complete one)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_adapt_options(p)


def run(args) -> int:
    from monoprior.cli.common import reader_options
    from monoprior.cli.main import set_threads
    from monoprior.pipeline import RunConfig

    set_threads(args.threads)
    opts = reader_options(args)
    max_frames = opts.pop("max_frames", None)
    acfg = adapt_config_from_args(args)
    cfg = RunConfig(sequence=args.sequence, out=args.out, format=args.format, reader_options=opts, weights=args.weights,
                    prior=args.prior, prior_weights=args.prior_weights, device=args.device,
                    threads=args.threads, max_frames=max_frames, progress=not args.no_progress)
    card = run_adaptation(cfg, acfg, args.out, resume=args.resume, progress=not args.no_progress)
    print(f"monoprior adapt: {summary_line(card)} -> {Path(args.out) / card['weights_file']}")
    sys.stdout.flush()
    return 0
