#!/usr/bin/env python
"""Short clips: does ``monoprior run`` gain by adapting a sequence too short for the adaptation's held-out check?

The adaptation holds some keyframe tuples out to stop early and to gate the adapted weights only from
6 tuples (``HOLDOUT_MIN_TUPLES``); a clip of a few seconds gives fewer. Below that, run's default
adapts on every tuple for ``max_epochs`` passes, unchecked, from 2 tuples (``RUN_MIN_TUPLES``, chosen by
this table). This measures, on clips of the default rule's validation sequences (``RULE_SETS``:
consecutive clips from each validation start, each the shortest that gives 5, then 3, then 5...
keyframe tuples as run selects them, ending at its last keyframe; the sets named as the rule names
them), two rows:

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
    out = []
    for vs in seqs:
        n = vs.frames
        start, k = 0, 0
        while True:
            sub = dataclasses.replace(vs, start=vs.start + start, options=tuple(vs.options))
            picked = [i for i in keyframe_tuples(est, sub) if n is None or start + i < n]
            want = TUPLES[k % len(TUPLES)]
            if len(picked) < want:
                break
            length = picked[want - 1] + 1
            out.append(dataclasses.replace(sub, options=tuple(vs.options) + (("max_frames", length),)))
            start, k = start + length, k + 1
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default=str(REPO / "runs" / "short_clips"))
    ap.add_argument("--out", default=str(REPO / "results"))
    args = ap.parse_args(argv)

    from estimators import estimators  # scripts/estimators.py, beside this script
    from monoprior.cli.cmd_run import adapt_then_configure
    from monoprior.evaluation.result_tables import DEFAULT_ROW, RULE_SETS, SHORT_CLIPS_DEFAULT, default_rule_pick
    from monoprior.evaluation.results import save_result
    from monoprior.io.datasplit import load_split
    from monoprior.pipeline.validation import evaluate, validation_sets

    est = estimators()[DEFAULT_ROW]  # the estimators table's default row: run's default, as its flags say
    sets = {s: clips(est, seqs) for s, seqs in
            validation_sets(load_split(REPO / "configs" / "data_split.json"), REPO, only=list(RULE_SETS)).sets.items()}
    def no_adaptation(cfg):
        return dataclasses.replace(cfg, adapt=dataclasses.replace(cfg.adapt, enabled=False),
                                   adaptation={"ran": False, "why": "--no-adapt"})

    def check1(cfg):
        return adapt_then_configure(dataclasses.replace(cfg, adapt=dataclasses.replace(cfg.adapt, holdout=1)))

    hooks = {"none": no_adaptation, "adapt": adapt_then_configure, "adapt-check1": check1}
    prev = Path(args.out) / "short_clips.json"
    rows: dict = json.loads(prev.read_text())["data"]["rows"] if prev.is_file() else {}
    if rows and any(r.get("tuples") != list(TUPLES) for r in rows.values()):
        rows = {}  # other clips: measured afresh
    command = "python scripts/short_clips.py"
    for s, seqs in sets.items():
        for row, hook in hooks.items():
            r = rows.setdefault(row, {"tuples": list(TUPLES), "run_args": est.run_args() + {"none": " --no-adapt", "adapt": " --adapt",
                                                                   "adapt-check1": " --adapt --adapt-holdout 1"}[row],
                                      "sets": {}})
            if s in r["sets"] or not seqs:
                continue
            t = time.time()
            ran: list = []

            def configure(cfg, hook=hook):
                new = hook(cfg)
                ran.append({"tuples": (new.adaptation or {}).get("tuples"), "ran": bool((new.adaptation or {}).get("ran")),
                            "why": (new.adaptation or {}).get("why"), "steps": (new.adaptation or {}).get("steps"),
                            "chosen_step": (new.adaptation or {}).get("chosen_step"),
                            "stop_reason": (new.adaptation or {}).get("stop_reason")})
                return new

            cell = evaluate(est, {s: seqs}, out_root=Path(args.runs) / row, threads=1, configure=configure)[s]
            r["sets"][s] = json.loads(json.dumps({**cell, "clips": ran}, default=str))
            p = cell.get("prediction", {})
            print(f"{row:8s} {s:18s} {len(seqs)} clips AbsRel {p.get('abs_rel', float('nan')):.4f} "
                  f"adapted {sum(c['ran'] for c in ran)}/{len(ran)} ({time.time() - t:.0f} s)", flush=True)
            save_result(Path(args.out), "short_clips", {"rows": rows}, command=command)
    pick = default_rule_pick(rows, incumbent=SHORT_CLIPS_DEFAULT)
    print(f"the default rule over the clip sets picks: {pick}", flush=True)
    save_result(Path(args.out), "short_clips", {"rows": rows, "pick": pick}, command=command)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
