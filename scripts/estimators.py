"""Depth of each estimator that ``monoprior run`` offers, on the validation sets and the test set, by
the run's own protocol (:mod:`monoprior.pipeline.validation`): the table that chooses ``run``'s
default estimator (on the validation sets only) and reports the test set beside it.

    python scripts/estimators.py                       # every estimator, results/estimators.json
    python scripts/estimators.py --only hybrid-fill --sets tum_val
    python scripts/estimators.py --experiments         # the hint networks trained here, results/hint_experiments.json
                                                       # (validation sets only: experiments never read the test set)
    python scripts/estimators.py --seeds 0,1,2         # the default row with each adaptation seed, results/adapt_spread.json
                                                       # (validation sets only: the adaptation's run-to-run spread)

Each row is a ``monoprior run`` option set (``ESTIMATORS``); each run's folder is kept under
``--runs`` (default runs/estimators/<row>/<set>/) and its figures are reused while the row's
options and the weights are unchanged (``--redo ROWS`` measures those rows' cells of ``--sets`` again).

Adapted rows whose adaptation is one and the same (same weights, prior, poses, flip and size: the
options they differ in act after it, e.g. the hybrid's scale rule or the view averaging's mean) share
it: the group's first row adapts each sequence, the others reuse its adapted weights
(:func:`adaptation_group`), so their differences are paired and the adaptation's run-to-run spread
(docs/adapt.md "Run to run") does not enter them. A cell records whose adaptation it used. Every row's validation cells come first, then the default
rule's pick is printed, then the test cells; the table is saved after each cell, so a killed run
resumes where it stopped.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import time
from dataclasses import asdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def estimators() -> dict:
    from monoprior.model.hybrid import HybridConfig
    from monoprior.pipeline.validation import Estimator, default_network

    net = default_network()
    avg = dict(view_window=None)  # the run's default view averaging, as every row's run has it
    rows = {
        "geometric": Estimator(model="geometric", prior=net["prior"], prior_weights=net["prior_weights"], **avg),
        "network": Estimator(**net, **avg),
    }
    for mode in ("fill", "local", "frame", "blend"):
        rows[f"hybrid-{mode}"] = Estimator(model="hybrid", model_config=HybridConfig(mode=mode), **net, **avg)
    rows["hybrid-local-wide"] = Estimator(model="hybrid", model_config=HybridConfig(mode="local", scale_window=63, scale_shrink=200.0),
                                          **net, **avg)
    frame = HybridConfig(mode="frame")
    # --online: the causal single pass (no adaptation, no averaging over later keyframes, poses as read)
    rows["hybrid-frame-online"] = Estimator(model="hybrid", model_config=frame, view_window=0, smooth_poses=0, **net)
    # test-time adaptation (run's default budget and rule) before the frame combination, then the view averaging,
    # without the flip average (--no-flip: run's default until the rule read the door, README "Estimators"); and the
    # adaptation without the averaging. The no-flip row first: it leads its adaptation group (the rows below
    # that differ from it only after the adaptation reuse its adaptation, so they pair with it)
    rows["hybrid-frame-adapt"] = Estimator(model="hybrid", model_config=frame, adapt=True, **net, **avg)
    rows["hybrid-frame-adapt-single"] = Estimator(model="hybrid", model_config=frame, adapt=True, view_window=0, **net)
    # the frame combination extended beyond the network's 5 m planes by the registered far-range network
    # (mpf-lite-far) where either network puts a pixel beyond 4 m (--estimator.hybrid.far-weights auto,
    # docs/geometric.md "Planes to 10 m"), with and without the default's adaptation
    far = HybridConfig(mode="frame", far_weights="auto")
    rows["hybrid-frame-adapt-far"] = Estimator(model="hybrid", model_config=far, adapt=True, **net, **avg)
    rows["hybrid-frame-far"] = Estimator(model="hybrid", model_config=far, **net, **avg)
    # the test-time flip average (--flip) on the frame combination, without and with adaptation (with: run's default)
    rows["hybrid-frame-flip"] = Estimator(model="hybrid", model_config=frame, flip=True, **net, **avg)
    rows["hybrid-frame-adapt-flip"] = Estimator(model="hybrid", model_config=frame, adapt=True, flip=True, **net, **avg)
    # the default smooths poses that jitter above 2 mm (--smooth-poses auto); read as they are (--smooth-poses 0)
    # and always smoothed (--smooth-poses 3: README "Pose error")
    rows["hybrid-frame-adapt-as-read"] = Estimator(model="hybrid", model_config=frame, adapt=True, smooth_poses=0, **net, **avg)
    rows["hybrid-frame-adapt-smooth"] = Estimator(model="hybrid", model_config=frame, adapt=True, smooth_poses=3, **net, **avg)
    # the frame's scale weighed against the network's own by the sweep's sources' agreement
    # (--estimator.hybrid.network-scale-sigma 0.1: chosen on the validation sets, exact and with pose error)
    trust = HybridConfig(mode="frame", network_scale_sigma=0.1)
    rows["hybrid-frame-trust"] = Estimator(model="hybrid", model_config=trust, **net, **avg)
    rows["hybrid-frame-adapt-trust"] = Estimator(model="hybrid", model_config=trust, adapt=True, **net, **avg)
    # the default with the views averaged in inverse depth (--view-space inverse: unbiased under a keyframe's
    # scale error from pose jitter, docs/filtering.md)
    rows["hybrid-frame-adapt-harmonic"] = Estimator(model="hybrid", model_config=frame, adapt=True, view_space="inverse", **net, **avg)
    # the frame's scale measured only on the kept matches whose network depth lies inside 80 % of the sweep's
    # planes (--estimator.hybrid.scale-far-fraction 0.8): a surface the network puts beyond them is one the
    # sweep's 5 m planes cannot measure (docs/geometric.md)
    inside = HybridConfig(mode="frame", scale_far_fraction=0.8)
    rows["hybrid-frame-inside"] = Estimator(model="hybrid", model_config=inside, **net, **avg)
    rows["hybrid-frame-adapt-inside"] = Estimator(model="hybrid", model_config=inside, adapt=True, **net, **avg)
    # the same three variants of the flip default (they reuse its adaptation, so they pair with it)
    for variant in ("trust", "harmonic", "inside"):
        rows[f"hybrid-frame-adapt-flip-{variant}"] = dataclasses.replace(rows[f"hybrid-frame-adapt-{variant}"], flip=True)
    # the fallback (the default without adaptation) with the other combinations (scripts/fallback_check.py)
    for mode in ("fill", "blend"):
        rows[f"hybrid-{mode}-flip"] = dataclasses.replace(rows["hybrid-frame-flip"], model_config=HybridConfig(mode=mode))
    # --online with the other combinations (scripts/online_check.py)
    for mode in ("fill", "blend"):
        rows[f"hybrid-{mode}-online"] = dataclasses.replace(rows["hybrid-frame-online"], model_config=HybridConfig(mode=mode))
    # --online with its poses smoothed by trailing fits over 7 / 15 frames (scripts/online_smooth_check.py)
    for k in (3, 7):
        rows[f"hybrid-blend-online-causal{k}"] = dataclasses.replace(rows["hybrid-blend-online"], smooth_poses=k, smooth_causal=True)
    # ... only where they jitter above 2 mm (--smooth-poses auto --smooth-causal: scripts/online_jitter_check.py)
    rows["hybrid-blend-online-causal-auto"] = dataclasses.replace(rows["hybrid-blend-online"], smooth_poses=None, smooth_causal=True)
    # the default with the other combinations (its adaptation reused: paired with it)
    for mode in ("fill", "local", "blend"):
        rows[f"hybrid-{mode}-adapt-flip"] = dataclasses.replace(rows["hybrid-frame-adapt-flip"], model_config=HybridConfig(mode=mode))
    return rows


def experiment_rows() -> dict:
    """The plane-sweep hint networks of configs/experiments/sweep_hints*.yaml, the prior-pathway
    networks of configs/experiments/prior_gain.yaml and prior_decisive.yaml and the prior anchor of
    prior_anchor.yaml and the far-planes network of far_planes.yaml, when trained here (issue "Generalise"; not shipped):
    each with the sweep's hints alone, blended as the hybrid blends, and without hints (the network
    alone: no sweep, so no hint)."""
    from monoprior.model.hybrid import HybridConfig
    from monoprior.pipeline.validation import Estimator, default_network

    rows = {}
    for tag, run in (("hinted", "sweep_hints"), ("hinted-scale", "sweep_hints_scale"), ("prior-gain", "prior_gain"),
                     ("prior-decisive", "prior_decisive")):
        w = REPO / "runs" / "experiments" / run / "weights.safetensors"
        if not w.is_file():
            continue
        hint = {**default_network(), "weights": str(w)}
        rows[f"{tag}-network"] = Estimator(model="hybrid", model_config=HybridConfig(mode="network"), **hint)
        rows[f"{tag}-no-hint"] = Estimator(**hint)
        rows[f"{tag}-blend"] = Estimator(model="hybrid", model_config=HybridConfig(mode="blend"), **hint)
        if tag.startswith("prior-"):  # the run's default combination around it
            rows[f"{tag}-frame"] = Estimator(model="hybrid", model_config=HybridConfig(mode="frame"), **hint)
    # the prior anchor (configs/experiments/prior_anchor.yaml): the shipped network frozen, the anchor's gate
    # trained on top; as the estimators table runs the network, the default's combination and the default
    # itself (with the run's view averaging and adaptation), so each row pairs with that table's row of the name
    # (on the jittered tail: with the default's as-read row, hybrid-frame-adapt-as-read)
    w = REPO / "runs" / "experiments" / "prior_anchor" / "weights.safetensors"
    if w.is_file():
        # the poses as read (--smooth-poses 0): the anchor was measured beside the default's as-read row
        anchored, avg, frame = {**default_network(), "weights": str(w), "smooth_poses": 0}, dict(view_window=None), HybridConfig(mode="frame")
        rows["prior-anchor-network"] = Estimator(**anchored, **avg)
        rows["prior-anchor-hybrid-frame"] = Estimator(model="hybrid", model_config=frame, **anchored, **avg)
        rows["prior-anchor-hybrid-frame-adapt"] = Estimator(model="hybrid", model_config=frame, adapt=True, **anchored, **avg)
    # the far range (configs/experiments/far_planes.yaml, then far_planes_continue.yaml): the shipped network
    # continued with planes to 10 m on the shipped tuples plus training halls; beside it the shipped weights with the same planes declared
    # and no training for them (zero shot), so the table shows what the training did
    for tag, run in (("far-planes-zero-shot", "far_planes_zero_shot"), ("far-planes", "far_planes"),
                     ("far-planes-2", "far_planes_continue")):
        w = REPO / "runs" / "experiments" / run / "weights.safetensors"
        if not w.is_file():
            continue
        far, avg, frame = {**default_network(), "weights": str(w)}, dict(view_window=None), HybridConfig(mode="frame")
        rows[f"{tag}-network"] = Estimator(**far, **avg)
        rows[f"{tag}-hybrid-frame"] = Estimator(model="hybrid", model_config=frame, **far, **avg)
        # the network inside the hybrid, as it is (--hybrid-mode network): given the sweep's matches as hints
        rows[f"{tag}-hinted-network"] = Estimator(model="hybrid", model_config=HybridConfig(mode="network"), **far, **avg)
        # the frame combination around the network without the sweep's hints (--estimator.hybrid.hints False)
        rows[f"{tag}-hybrid-frame-no-hints"] = Estimator(model="hybrid", model_config=HybridConfig(mode="frame", hints=False),
                                                         **far, **avg)
        if tag != "far-planes-zero-shot":
            rows[f"{tag}-hybrid-frame-adapt"] = Estimator(model="hybrid", model_config=frame, adapt=True, **far, **avg)
            # the frame's scale weighed against the network's own by the sweep's sources' agreement (the estimators
            # table's trust rows, --estimator.hybrid.network-scale-sigma 0.1)
            trust = HybridConfig(mode="frame", network_scale_sigma=0.1)
            rows[f"{tag}-hybrid-frame-trust"] = Estimator(model="hybrid", model_config=trust, **far, **avg)
            rows[f"{tag}-hybrid-frame-adapt-trust"] = Estimator(model="hybrid", model_config=trust, adapt=True, **far, **avg)
            # the frame's scale from the kept matches the network puts inside 80 % of the sweep's 5 m planes
            # (--estimator.hybrid.scale-far-fraction 0.8): beyond, the sweep cannot measure
            inside = HybridConfig(mode="frame", scale_far_fraction=0.8)
            rows[f"{tag}-hybrid-frame-inside"] = Estimator(model="hybrid", model_config=inside, **far, **avg)
            rows[f"{tag}-hybrid-frame-adapt-inside"] = Estimator(model="hybrid", model_config=inside, adapt=True, **far, **avg)
            # and the adaptation's pseudo-labels censored the same way (--adapt-pseudo-far 0.8)
            rows[f"{tag}-hybrid-frame-adapt-far"] = Estimator(model="hybrid", model_config=frame, adapt=True, adapt_pseudo_far=0.8,
                                                              **far, **avg)
            rows[f"{tag}-hybrid-frame-adapt-far-inside"] = Estimator(model="hybrid", model_config=inside, adapt=True,
                                                                     adapt_pseudo_far=0.8, **far, **avg)
    # the far-range network continued on real rooms scaled 1-2.5x (configs/experiments/far_planes_real.yaml) as the
    # default's far network, without and with the default's adaptation (shared with the estimators table's default)
    w = REPO / "runs" / "experiments" / "far_planes_real" / "weights.safetensors"
    if w.is_file():
        net, avg = default_network(), dict(view_window=None)
        real = HybridConfig(mode="frame", far_weights=str(w))
        rows["far-real-frame"] = Estimator(model="hybrid", model_config=real, **net, **avg)
        rows["far-real-default"] = Estimator(model="hybrid", model_config=real, adapt=True, **net, **avg)
    return rows


def adaptation_group(est) -> str | None:
    """What an adapted row's test-time adaptation depends on (None: the row does not adapt). The
    adaptation fine-tunes the network alone on the sequence as read, so it depends on the weights, the
    prior, the reader's poses (``smooth_poses``), ``flip`` (mirrored steps), ``size`` and the plane sweep's
    settings (``geometric``: the pseudo-labels); not on the
    hybrid's combination nor on the view averaging. The adaptation's own fingerprint is checked again
    when its weights are reused (``run_adaptation``), so a wrong grouping adapts afresh, never mixes."""
    if not est.adapt:
        return None
    return json.dumps({k: getattr(est, k) for k in ("weights", "prior", "prior_weights", "flip", "smooth_poses", "size",
                                                  "adapt_seed", "adapt_pseudo_far", "geometric", "smooth_causal")},
                      sort_keys=True, default=str)


def shared_adaptation(rows: dict, name: str, runs_root: Path, used: list):
    """The ``configure`` hook of row ``name``: the run's default adaptation (``adapt_or_skip``), but
    reusing the complete adaptation of its :func:`adaptation_group`'s first row (the default row when
    it is in the group) for the same set and sequence when that row's run folder holds one; the first
    row itself, measured again (e.g. with other far-range weights), reuses the group's adaptation from
    another member's folder, so the rows stay paired. ``used`` gets, for each run in turn, the row whose
    adaptation it used (``name`` itself when it adapted)."""
    import dataclasses
    import shutil

    from monoprior.cli.cmd_run import ADAPT_DIR, adapt_or_skip
    from monoprior.evaluation.result_tables import DEFAULT_ROW
    from monoprior.training.adapt import CARD_FILE, WEIGHTS_FILE, read_card

    group = adaptation_group(rows[name])
    members = [n for n, e in rows.items() if group is not None and adaptation_group(e) == group]
    leader = DEFAULT_ROW if DEFAULT_ROW in members else (members[0] if members else name)

    def complete(row: str, rel: Path) -> Path | None:
        src = Path(runs_root) / row / rel / ADAPT_DIR
        return src if read_card(src) is not None and (src / WEIGHTS_FILE).is_file() else None

    def configure(cfg):
        out = Path(cfg.out)
        rel = out.relative_to(Path(runs_root) / name)
        donors = [leader] if leader != name else [m for m in members if m != name]
        donor = next((m for m in donors if complete(m, rel) is not None), None)
        if donor is None:
            used.append(name)
            return adapt_or_skip(cfg)
        src = complete(donor, rel)
        dst = out / ADAPT_DIR
        shutil.rmtree(dst, ignore_errors=True)
        dst.mkdir(parents=True)
        for f in (WEIGHTS_FILE, CARD_FILE):  # the complete adaptation only, no checkpoint of a killed one
            shutil.copy2(src / f, dst / f)
        new = adapt_or_skip(dataclasses.replace(cfg, resume=True))  # resume: reuse it if its fingerprint matches
        used.append(donor if (new.adaptation or {}).get("reused") else name)
        return dataclasses.replace(new, resume=False)

    return configure


def checkout_free(key: dict) -> dict:
    """``key`` with a file of the package (the default prior's weights, which ``default_network`` gives
    as an absolute path) named from ``src/`` on: the same row measured in another checkout or worktree of
    the repository is the same row (the network's weights are pinned by their hash)."""
    p = key.get("prior_weights")
    if isinstance(p, str) and "/src/monoprior/" in p.replace("\\", "/"):
        return {**key, "prior_weights": "src/monoprior/" + p.replace("\\", "/").rsplit("/src/monoprior/", 1)[1]}
    return key


def same_key(stored: dict | None, key: dict, est) -> bool:
    """Whether a stored row measured ``key``: equal, or equal but for config fields added since, which
    ``est`` leaves at their defaults (a new option that changes nothing by default reuses the row), and
    but for where the repository is checked out (:func:`checkout_free`)."""
    from dataclasses import fields

    if stored is None:
        return False
    stored, key = checkout_free(stored), checkout_free(key)
    if stored == key:
        return True
    # Estimator fields added since, at their defaults
    filled = {**{f.name: f.default for f in fields(type(est)) if f.name not in stored}, **stored}
    mc = est.model_config
    if hasattr(mc, "__dataclass_fields__") and isinstance(stored.get("model_config"), dict):
        defaults = asdict(type(mc)())
        filled["model_config"] = {**{k: v for k, v in defaults.items() if k not in stored["model_config"]},
                                  **stored["model_config"]}
    if isinstance(stored.get("adapt_config"), dict) and isinstance(key.get("adapt_config"), dict):
        from monoprior.training.adapt import AdaptConfig  # adaptation options added since, at their defaults

        filled["adapt_config"] = {**{k: v for k, v in asdict(AdaptConfig()).items() if k not in stored["adapt_config"]},
                                  **stored["adapt_config"]}
    return json.loads(json.dumps(filled, default=str)) == key


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default=None, help="comma-separated rows (default: all)")
    ap.add_argument("--sets", default=None, help="comma-separated set names (default: every validation set and the test set)")
    ap.add_argument("--runs", default=str(REPO / "runs" / "estimators"))
    ap.add_argument("--out", default=str(REPO / "results"))
    ap.add_argument("--no-test", action="store_true", help="validation sets only")
    ap.add_argument("--seeds", default=None,
                    help="comma-separated adaptation seeds: the default row with each (results/adapt_spread.json, validation sets only)")
    ap.add_argument("--redo", default=None, help="comma-separated rows whose stored cells of the sets measured (--sets) are measured again")
    ap.add_argument("--experiments", action="store_true",
                    help="the hint experiments' rows instead (results/hint_experiments.json)")
    args = ap.parse_args(argv)

    from monoprior.evaluation.result_tables import DEFAULT_ROW, default_rule_pick
    from monoprior.training import adapt as adapt_module
    from monoprior.cli.cmd_run import FALLBACK_MODE
    from monoprior.training.adapt import AdaptConfig
    from monoprior.evaluation.results import save_result
    from monoprior.evaluation.weights_registry import FAR_AUTO, far_weights_for, file_sha256, resolve_weights
    from monoprior.pipeline.validation import evaluate, evaluate_test_sets, load_test_sets, validation_sets

    from monoprior.io.datasplit import load_split

    split = load_split(REPO / "configs" / "data_split.json")
    val_sets = validation_sets(split, REPO).sets
    # the shipped estimators' table gets the test set's column (the default is chosen on the validation
    # sets); an experiment is development, and never reads the test set
    test_sets = {} if (args.no_test or args.experiments or args.seeds) else load_test_sets(REPO).sets
    if args.sets:
        val_sets, test_sets = ({k: v for k, v in d.items() if k in args.sets.split(",")} for d in (val_sets, test_sets))
    rows = experiment_rows() if args.experiments else estimators()
    name_out = "hint_experiments" if args.experiments else "estimators"
    # the adaptation groups' first rows are found among all, whatever --only says (an experiment's row around the
    # shipped network shares the estimators table's default adaptation)
    all_rows = {**estimators(), **rows} if args.experiments else dict(rows)
    if args.seeds:  # seed 0 is the default row's own adaptation (shared below), the others adapt afresh
        from dataclasses import replace

        rows = {f"seed{int(k)}": replace(rows[DEFAULT_ROW], adapt_seed=int(k)) for k in args.seeds.split(",")}
        name_out = "adapt_spread"
        all_rows.update(rows)
    redo = set(args.redo.split(",")) if args.redo else set()
    if args.only:
        rows = {k: v for k, v in rows.items() if k in args.only.split(",")}
    prev = Path(args.out) / f"{name_out}.json"
    table = json.loads(prev.read_text())["data"]["rows"] if prev.is_file() else {}
    for name, est in rows.items():
        wpath = resolve_weights(est.weights) if est.weights else None  # a registered name -> its file
        key = {**{k: (asdict(v) if hasattr(v, "__dataclass_fields__") else v) for k, v in vars(est).items()},
               "weights_sha256": file_sha256(wpath) if wpath and Path(wpath).is_file() else est.weights}
        if est.adapt:  # the adaptation's options are part of what was measured
            key["adapt_config"] = asdict(AdaptConfig())
            key["adapt_min_tuples"] = adapt_module.RUN_MIN_TUPLES  # run's gate: which sequences adapt at all
            key["adapt_fallback_mode"] = FALLBACK_MODE  # the combination of a sequence the gate does not adapt
        far_spec = getattr(est.model_config, "far_weights", None)
        if far_spec is not None:  # the far-range network's file (only where there is one: other rows' keys as before)
            far_path = resolve_weights(far_weights_for(est.prior) if far_spec == FAR_AUTO else far_spec)
            key["far_weights_sha256"] = file_sha256(far_path) if far_path else None
        row = dict(table.get(name) or {})
        if not same_key(row.get("key"), json.loads(json.dumps(key, default=str)), est):
            row = {"key": key, "sets": {}}
        elif name in redo:  # the cells of the sets this run measures, the others kept
            row["sets"] = {s: c for s, c in (row.get("sets") or {}).items() if s not in {**val_sets, **test_sets}}
        table[name] = json.loads(json.dumps({**row, "run_args": est.run_args()}, default=str))

    command = "python scripts/estimators.py" + (" --experiments" if args.experiments else "") + (
        f" --seeds {args.seeds}" if args.seeds else "")

    def measure(sets: dict, test: bool = False) -> None:
        """The missing cells of ``sets`` for every row; the table is saved after each (a killed run keeps them).
        The default row first: the rows of its adaptation group reuse its adaptation. A test set's runs print
        into ``RUNS/<row>/test_runs.log``, not here (:func:`evaluate_test_sets`)."""
        for name, est in sorted(rows.items(), key=lambda kv: kv[0] != DEFAULT_ROW):
            for s, seqs in sets.items():
                if s in table[name]["sets"]:
                    continue
                t = time.time()
                used: list = []
                run = functools.partial(evaluate_test_sets, log_file=Path(args.runs) / name / "test_runs.log") if test else evaluate
                r = run(est, {s: seqs}, out_root=Path(args.runs) / name, threads=1,
                        configure=shared_adaptation(all_rows, name, Path(args.runs), used))
                if est.adapt:  # per sequence, whose adaptation the run used (this row's own, or its group's first row's)
                    r[s]["adaptation_from"] = used
                table[name]["sets"][s] = json.loads(json.dumps(r[s], default=str))
                p = r[s].get("prediction", {})
                print(f"{name:14s} {s:14s} AbsRel {p.get('abs_rel', float('nan')):.3f} d<1.25 {p.get('delta_125', float('nan')):.1f} "
                      f"scale MAD {p.get('scale_ratio_mad', float('nan')):.3f} ({time.time() - t:.0f} s)", flush=True)
                save_result(Path(args.out), name_out, {"rows": table},
                            command=command)

    measure(val_sets)
    if test_sets:  # every validation cell first: the rule has picked before any test figure exists in this run
        if not args.experiments and not args.seeds:
            print(f"the default rule, on the validation sets, picks: {default_rule_pick(table)}", flush=True)
        measure(test_sets, test=True)
    save_result(Path(args.out), name_out, {"rows": table},
                command=command)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
