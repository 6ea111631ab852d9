#!/usr/bin/env python
"""Short clips: does ``monoprior run`` gain by adapting a sequence too short for the adaptation's held-out check?

The adaptation holds some keyframe tuples out to stop early and to gate the adapted weights only from
6 tuples (``HOLDOUT_MIN_TUPLES``); a clip of a few seconds gives fewer. Below that, run's default
adapts on every tuple for ``max_epochs`` passes, unchecked, from 2 tuples (``RUN_MIN_TUPLES``, chosen by
this table). This measures, on clips of the default rule's validation sequences (``RULE_SETS``:
consecutive clips from each validation start, each the shortest that gives 5, then 3, then 5...
keyframe tuples as run selects them, ending at its last keyframe; the sets named as the rule names
them), the rows:

- ``none``: the default without adaptation (``monoprior run CLIP --no-adapt``);
- ``adapt``: the default with it (``monoprior run CLIP --adapt``: every clip adapted, none held out);
- ``adapt-check1``: one tuple held out (``--adapt --adapt-holdout 1``), so that early stopping and the
  gate (the initial weights unless the held-out pseudo-label error drops by a quarter) act on a clip.

The decision was fixed before any clip was measured (the run's default then adapted only from 6
tuples): adapt clips of 2-5 tuples by default if the default rule (``default_rule_pick``) over the two
rows on the clip sets picks ``adapt``; it did, and run's default now does (the rule's incumbent is
``adapt`` since). The third row was added afterwards, once the first two had been measured and the
SUN3D test cells of the adapted default read (docs/adapt.md "Short clips"): the default takes one
held-out tuple on clips if the rule over the three rows (incumbent ``adapt``) picks it. Validation
sets only (no test set is read).

A fourth row, ``adapt-labelled`` (no adaptation where nothing is held out and the pseudo-labels cover
less than 5 % of the pixels), was designed from these clips' adaptation records (which clips lost), so
it is shown here but not decided here: its rule and its clips are ``scripts/clip_gate.py``'s
(``result_tables.SHORT_CLIPS_RULE_ROWS`` are the rows this table's rule picks between).

    OMP_NUM_THREADS=1 python scripts/short_clips.py

Writes results/short_clips.json (per row and set the protocol's AbsRel, δ<1.25, scale MAD, and per
clip its tuples and whether it adapted) and prints the rule's pick. Resumes: a measured cell is kept.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


TUPLES = (5, 3)  # the clips' keyframe tuples, alternating: the top of the range the gate refuses, and fewer


def keyframe_tuples(est, vs) -> list[int]:
    """The posed-frame positions (from ``vs.start``) of the frames ``monoprior run`` predicts, in order,
    as its keyframe selection picks them on the sequence read as run reads it (its poses, its depth
    range's scale)."""
    from monoprior.pipeline.config import ReaderConfig, RunConfig
    from monoprior.pipeline.job import load_models, open_sequence, run_depth_range
    from monoprior.pipeline.online import OnlineConfig, OnlineSelector

    reader = ReaderConfig.from_options(vs.format, vs.reader_options)
    cfg = RunConfig.from_options(str(vs.sequence), "unused", reader=reader, weights=est.weights, model=est.model,
                                 prior=est.prior, prior_weights=est.prior_weights, threads=1, progress=False)
    seq, _ = open_sequence(cfg)
    m = load_models(cfg, "cpu", seq)
    selector = OnlineSelector(OnlineConfig(frames="keyframes", seed=cfg.seed, scene_scale=run_depth_range(cfg, seq, m, "cpu").scale),
                              m.model.cfg.num_sources)
    return [i for i, rec in enumerate(seq.records) if selector.select(i, rec.world_T_cam).sources]


def clips(est, seqs: list) -> list:
    """Consecutive clips of each validation sequence, each the shortest from its start that gives
    :data:`TUPLES` keyframe tuples in turn (the selection starts afresh at a clip's first frame)."""
    from monoprior.pipeline.validation import posed_frames

    out = []
    for vs in seqs:
        n = posed_frames(vs)
        start, k = 0, 0
        while start < n:
            sub = dataclasses.replace(vs, start=vs.start + start, options=tuple(vs.options))
            picked = [i for i in keyframe_tuples(est, sub) if start + i < n]
            want = TUPLES[k % len(TUPLES)]
            if len(picked) < want:
                break
            length = picked[want - 1] + 1
            out.append(dataclasses.replace(sub, options=tuple(vs.options) + (("max_frames", length),)))
            start, k = start + length, k + 1
    return out


def no_adaptation(cfg):
    """``--no-adapt``."""
    return dataclasses.replace(cfg, adapt=dataclasses.replace(cfg.adapt, enabled=False),
                               adaptation={"ran": False, "why": "--no-adapt"})


def labelled_gate(share: float):
    """Adapt as ``--adapt`` does, unless nothing is held out and the pseudo-labels cover less than
    ``share`` of the pixels: then not adapted, saying why (``run_adaptation``'s ``min_unchecked_labelled``)."""
    def hook(cfg):
        from monoprior.cli.cmd_adapt import NothingToAdapt
        from monoprior.cli.cmd_run import adapt_then_configure

        try:
            return adapt_then_configure(cfg, min_unchecked_labelled=share)
        except NothingToAdapt as e:
            return dataclasses.replace(cfg, adapt=dataclasses.replace(cfg.adapt, enabled=False),
                                       adaptation={"ran": False, "why": e.problem})
    return hook


GATE_SHARE = 0.05  # the labelled-share gate's threshold (scripts/clip_gate.py, where it is decided)


def row_hooks() -> dict:
    """Row name -> (the run's config hook, the ``monoprior run`` flags it stands for)."""
    from monoprior.cli.cmd_run import adapt_then_configure

    return {"none": (no_adaptation, " --no-adapt"), "adapt": (adapt_then_configure, " --adapt"),
            "adapt-check1": (lambda cfg: adapt_then_configure(dataclasses.replace(cfg, adapt=dataclasses.replace(cfg.adapt, holdout=1))),
                             " --adapt --adapt-holdout 1"),
            "adapt-labelled": (labelled_gate(GATE_SHARE), f" (adapted unless the pseudo-labels cover < {100 * GATE_SHARE:g} % of the pixels)")}


def measure(est, sets: dict, names: list[str], runs: Path, out: Path, result: str, command: str) -> dict:
    """Each row of ``names`` (:func:`row_hooks`) on each set of clips; resumes from ``out/result.json``
    (a measured cell is kept; other clips are measured afresh), which it re-reads before adding a cell:
    processes measuring other rows into the same file keep each other's cells. Returns the rows."""
    from monoprior.evaluation.results import save_result
    from monoprior.pipeline.validation import evaluate

    hooks = row_hooks()
    prev = out / f"{result}.json"

    def stored() -> dict:
        rows = json.loads(prev.read_text())["data"]["rows"] if prev.is_file() else {}
        return {} if any(r.get("tuples") != list(TUPLES) for r in rows.values()) else rows  # other clips: afresh

    for s, seqs in sets.items():
        for row in names:
            hook, flags = hooks[row]
            if s in (stored().get(row) or {}).get("sets", {}) or not seqs:
                continue
            t = time.time()
            ran: list = []

            def configure(cfg, hook=hook):
                new = hook(cfg)
                a = new.adaptation or {}
                ran.append({"tuples": a.get("tuples"), "ran": bool(a.get("ran")), "why": a.get("why"), "steps": a.get("steps"),
                            "chosen_step": a.get("chosen_step"), "stop_reason": a.get("stop_reason"),
                            "labelled_share": (a.get("pseudo_labels") or {}).get("labelled_share")})
                return new

            cell = evaluate(est, {s: seqs}, out_root=runs / row, threads=1, configure=configure)[s]
            rows = stored()
            r = rows.setdefault(row, {"tuples": list(TUPLES), "run_args": est.run_args() + flags, "sets": {}})
            r["sets"][s] = json.loads(json.dumps({**cell, "clips": ran}, default=str))
            p = cell.get("prediction", {})
            print(f"{row:14s} {s:18s} {len(seqs)} clips AbsRel {p.get('abs_rel', float('nan')):.4f} "
                  f"adapted {sum(c['ran'] for c in ran)}/{len(ran)} ({time.time() - t:.0f} s)", flush=True)
            save_result(out, result, {"rows": rows}, command=command)
    return stored()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default=str(REPO / "runs" / "short_clips"))
    ap.add_argument("--out", default=str(REPO / "results"))
    args = ap.parse_args(argv)

    from estimators import estimators  # scripts/estimators.py, beside this script
    from monoprior.evaluation.result_tables import DEFAULT_ROW, RULE_SETS, SHORT_CLIPS_DEFAULT, SHORT_CLIPS_RULE_ROWS, default_rule_pick
    from monoprior.evaluation.results import save_result
    from monoprior.io.datasplit import load_split
    from monoprior.pipeline.validation import validation_sets

    est = estimators()[DEFAULT_ROW]  # the estimators table's default row: run's default, as its flags say
    sets = {s: clips(est, seqs) for s, seqs in
            validation_sets(load_split(REPO / "configs" / "data_split.json"), REPO, only=list(RULE_SETS)).sets.items()}
    command = "python scripts/short_clips.py"
    rows = measure(est, sets, ["none", "adapt", "adapt-check1", "adapt-labelled"], Path(args.runs), Path(args.out),
                   "short_clips", command)
    pick = default_rule_pick({n: rows[n] for n in SHORT_CLIPS_RULE_ROWS if n in rows}, incumbent=SHORT_CLIPS_DEFAULT)
    print(f"the default rule over the clip sets picks: {pick} (of {', '.join(SHORT_CLIPS_RULE_ROWS)})", flush=True)
    save_result(Path(args.out), "short_clips", {"rows": rows, "pick": pick}, command=command)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
