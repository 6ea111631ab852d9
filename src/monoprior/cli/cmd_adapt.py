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

from monoprior.io.errors import InputError

NAME = "adapt"
HELP = "fine-tune MPF weights on a posed sequence without GT (photometric + plane-sweep pseudo-labels)"
DESCRIPTION = (
    "Self-supervised test-time adaptation: the keyframe tuples `monoprior run` would predict, the frozen encoders' "
    "features cached, and the cost-volume, fusion and decoder parts fine-tuned within --adapt-time seconds on a "
    "photometric reprojection loss with the known poses, pseudo-labels from the training-free plane sweep that pass "
    "the multi-view consistency filter, edge-aware smoothness and a pull towards the initial weights; early stopping "
    "on held-out keyframes. Writes OUT/adapted.safetensors and OUT/adapted.card.json (use them with "
    "`monoprior run --weights OUT/adapted.safetensors --prior ...`, or run `monoprior run --adapt`). "
    "--resume continues a killed adaptation. Takes `monoprior run`'s options (the reader, --weights, --prior, "
    "--adapt-time, --adapt-lr, --adapt-fp32...); those of the depth filter, fusion and evaluation do nothing here."
)


def adapt_config(options):
    """training.adapt.AdaptConfig from the run tree's ``adapt`` section (AdaptOptions)."""
    from monoprior.training.adapt import AdaptConfig

    kw = {"time_s": float(options.time), "dtype": "float32" if options.fp32 else "float16", "seed": int(options.seed)}
    if options.lr is not None:
        kw["lr"] = float(options.lr)
    if options.pseudo_far is not None:
        kw["pseudo_far_fraction"] = float(options.pseudo_far)
    if options.holdout is not None:
        kw["holdout"] = int(options.holdout)
    cfg = AdaptConfig(**kw)
    cfg.validate()
    return cfg


class NothingToAdapt(InputError):
    """The run has nothing adaptation could fine-tune (no network, untrained weights, no keyframe tuple):
    ``monoprior adapt`` fails with it, ``monoprior run`` (which adapts by default) runs without."""


def run_adaptation(run_cfg, acfg, out, resume: bool = False, progress: bool = True, step_hook=None,
                   min_tuples: int = 1, max_jitter_m: float | None = None, min_unchecked_labelled: float | None = None) -> dict:
    """Adapt ``run_cfg``'s weights to ``run_cfg``'s sequence into ``out``; returns the card (with
    ``prior`` and ``prior_weights``, what a run with the adapted weights must use). With ``resume``, a
    complete adaptation of the same inputs is reused and a killed one continued. Fewer than
    ``min_tuples`` keyframe tuples, or metric poses that jitter by more than ``max_jitter_m`` per axis
    as read (``monoprior inspect``'s "pose jitter", after any ``--smooth-poses``), times the run's depth-range
    scale: :class:`NothingToAdapt`; so is an adaptation that would hold no tuple out (nothing checks it)
    with pseudo-labels on less than ``min_unchecked_labelled`` of the pixels (it would fit the photometric
    loss alone, which carries any pose error)."""
    from monoprior.evaluation.weights_registry import file_sha256
    from monoprior.io.atomic import finite_json
    from monoprior.io.errors import InputError
    from monoprior.pipeline.adapt_data import gather_tuples, prepare_tuples, pseudo_label_filter_config
    from monoprior.pipeline.config import resolve_device
    from monoprior.pipeline.job import load_models, open_sequence, resolve_auto_refinement, run_depth_range
    from monoprior.pipeline.workers import prepare_process
    from monoprior.training.adapt import adapt_model, comparable_fingerprint, read_card, read_state, split_tuples

    started = time.perf_counter()
    # the network a --flip run predicts with sees both orientations: adapt it on both (half the steps mirrored)
    acfg = dataclasses.replace(acfg, mirror_share=0.5 if run_cfg.estimator.flipped() else 0.0)
    acfg.validate()
    run_cfg.check()
    if run_cfg.model == "geometric":
        raise NothingToAdapt(None, "adaptation fine-tunes the MPF network: --model geometric has no weights to adapt")
    if run_cfg.model == "hybrid":  # the hybrid's network is what adapts; the run then combines the adapted network
        run_cfg = dataclasses.replace(run_cfg, estimator=dataclasses.replace(run_cfg.estimator, model="mpf"))
    prepare_process(run_cfg.threads)
    device = resolve_device(run_cfg.device)
    seq, opts = open_sequence(run_cfg)
    run_cfg = resolve_auto_refinement(run_cfg, seq)
    if run_cfg.poses.refine:  # the pose refinement's minutes are not the adaptation's budget (--adapt-time)
        started = time.perf_counter()
    m = load_models(run_cfg, device, seq)
    m.model.flip_average = False  # the adaptation fits the network itself; a run's --flip averages the adapted one
    if m.untrained or m.weights_path is None:
        raise NothingToAdapt(None, "adaptation needs trained MPF weights to start from (--weights, or the shipped default for the prior)")
    out = Path(out)
    sha = file_sha256(m.weights_path)
    base = {"weights": str(m.weights_spec), "path": str(m.weights_path), "sha256": sha, "prior": m.prior.cache_key}
    fingerprint = {"sequence": str(Path(run_cfg.sequence).resolve()), "format": seq.format, "frames_available": len(seq),
                   "reader_options": finite_json(opts), "weights": f"{m.weights_path}#{sha[:16]}", "prior": m.prior.cache_key,
                   "seed": run_cfg.seed}
    if run_cfg.poses.refine:  # refined poses give other tuples and pseudo-labels (absent otherwise: fingerprints as before)
        fingerprint["poses"] = run_cfg.poses.fingerprint()
    # the run's depth range (the same choice run_job makes): the tuples, the prior and the pseudo-labels in
    # the units the run's network sees; scale 1 (room-scale scenes) leaves the fingerprint as it was
    depth_range = run_depth_range(run_cfg, seq, m, device)
    if depth_range.scale != 1.0:
        fingerprint["scene_scale"] = depth_range.scale
    if max_jitter_m is not None and seq.scale_known:
        from monoprior.io.inspect import centre_jitter_m

        j = centre_jitter_m(seq)
        # what the pseudo-labels feel is the jitter against the keyframes' baselines, which the buffer picks in
        # the network's units: the jitter times the run's scale (a close-up scaled up feels its jitter scaled up)
        if j is not None and j * depth_range.scale > max_jitter_m:
            scaled = f" ({1000 * j * depth_range.scale:.1f} mm at the run's depth-range scale {depth_range.scale:.3g})" \
                if depth_range.scale != 1.0 else ""
            raise NothingToAdapt(run_cfg.sequence, f"the poses jitter by {1000 * j:.1f} mm per axis{scaled}, above "
                                 f"{1000 * max_jitter_m:g} mm: the plane sweep's pseudo-labels carry the pose error, "
                                 "and fitting them can raise the depth error (docs/adapt.md, \"Run to run\"); "
                                 "--smooth-poses 3 smooths the poses first, --adapt adapts anyway")
    # the pseudo-labels' plane sweep: the run's --estimator.geometric.* at the network's size and sources (the
    # hybrid's own sweep); in the fingerprint only when set, so default runs keep theirs
    from monoprior.model.geometric import GeometricConfig
    from monoprior.model.hybrid import hybrid_geometric_config

    if run_cfg.estimator.geometric != GeometricConfig():
        fingerprint["geometric"] = dataclasses.asdict(run_cfg.estimator.geometric)
    geometric_cfg = hybrid_geometric_config(m.model.cfg, run_cfg.estimator.geometric)
    prior_name = m.prior.name
    prior_weights = _prior_weights(run_cfg, m)
    if resume:
        card = read_card(out)
        same = card is not None and comparable_fingerprint(
            {k: v for k, v in card.get("fingerprint", {}).items() if k not in ("tuples", "stride")}) \
            == comparable_fingerprint(finite_json({"adapt_config": acfg.fingerprint(), **fingerprint}))
        if same and (out / card.get("weights_file", "")).is_file() and file_sha256(out / card["weights_file"]) == card.get("sha256"):
            if progress:
                print(f"monoprior adapt: reusing the complete adaptation in {out}", file=sys.stderr)
            return {**card, "prior_name": prior_name, "prior_weights": prior_weights, "reused": True}
    state = read_state(out) if resume else None
    mcfg = m.model.cfg
    data = gather_tuples(seq, mcfg.image_width, mcfg.image_height, mcfg.num_sources, run_cfg.seed, progress,
                         scene_scale=depth_range.scale)
    if not data.tuples:
        raise NothingToAdapt(run_cfg.sequence, "no keyframe tuple to adapt on (too few frames with valid poses, or no camera motion)")
    if len(data.tuples) < min_tuples:
        raise NothingToAdapt(run_cfg.sequence, f"{len(data.tuples)} keyframe tuple(s): too few to adapt on by default "
                             f"(needs {min_tuples}; --adapt adapts anyway)")
    remaining = acfg.time_s - (time.perf_counter() - started)
    stride = int(state["stride"]) if state is not None and "stride" in state else None
    prepare_tuples(data, m.prior, device, geometric_cfg=geometric_cfg, filter_cfg=pseudo_label_filter_config(),
                   far_fraction=acfg.pseudo_far_fraction,
                   budget_s=max(acfg.prepare_share * remaining, 1e-3), stride=stride, progress=progress)
    if min_unchecked_labelled is not None and not split_tuples(len(data.tuples), acfg.holdout)[1]:
        share = data.label_stats()["labelled_share"]
        if share < min_unchecked_labelled:
            raise NothingToAdapt(run_cfg.sequence, f"pseudo-labels on {100 * share:.1f} % of the pixels of {len(data.tuples)} "
                                 f"keyframe tuple(s), none held out: an unchecked adaptation needs "
                                 f"{100 * min_unchecked_labelled:g} % (docs/adapt.md \"Short clips\"; --adapt adapts anyway)")
    res = adapt_model(m.model, data, acfg, out, fingerprint, base, started=started, resume=resume, device=device,
                      progress=progress, step_hook=step_hook)
    return {**res.card, "prior_name": prior_name, "prior_weights": prior_weights, "reused": False}


def _prior_weights(run_cfg, m) -> str | None:
    from monoprior.evaluation.weights_registry import resolve_run_defaults

    _, _, pw, _ = resolve_run_defaults(run_cfg.estimator.weights, run_cfg.prior.name, run_cfg.prior.weights)
    return pw


def summary_line(card: dict) -> str:
    """One line of an adaptation's figures."""
    def f(v, fmt="{:.4f}"):
        return "n/a" if v is None else fmt.format(v)

    lb, la = card.get("losses_before") or {}, card.get("losses_after") or {}
    from monoprior.pipeline.finish import held_out_phrase

    return (f"{card['steps']} steps in {card['seconds']:.0f} s ({card['stop_reason']}), {card['tuples']} tuples "
            f"({card['held_out_tuples']} held out); {held_out_phrase(card)}; probe loss {f(lb.get('loss'))} -> {f(la.get('loss'))} "
            f"(photometric {f(lb.get('photometric'))} -> {f(la.get('photometric'))})")


TREE = True  # the command line is generated from the run's config tree (its reader, estimator, prior, adapt sections)


def parse_argv(argv: list[str]):
    from monoprior.cli.cmd_run import config_from_argv

    return config_from_argv(argv, prog="monoprior adapt", description=DESCRIPTION)


def main(argv: list[str]) -> int:
    from monoprior.cli.main import set_threads

    cfg = parse_argv(argv)
    set_threads(cfg.threads)
    card = run_adaptation(cfg, adapt_config(cfg.adapt), cfg.out, resume=cfg.resume, progress=cfg.progress)
    print(f"monoprior adapt: {summary_line(card)} -> {Path(cfg.out) / card['weights_file']}")
    sys.stdout.flush()
    return 0
