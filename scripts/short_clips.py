#!/usr/bin/env python
"""Short clips: should ``monoprior run`` adapt a sequence too short for the adaptation's held-out check?

By default run adapts only from 6 keyframe tuples (``HOLDOUT_MIN_TUPLES``: some are held out to stop
early and to gate the adapted weights); a clip of a few seconds gives fewer and runs without
adaptation (the fallback, docs/geometric.md "Where the sequence cannot adapt"). ``--adapt`` adapts
whatever the tuple count: below 6 on every tuple, for ``max_epochs`` passes, with no held-out check.
This measures both on clips of the default rule's validation sequences (``RULE_SETS``: consecutive,
non-overlapping windows of ``--frames`` posed frames from each validation start, as many whole ones as
fit), the sets named as the rule names them:

- ``default``: ``monoprior run CLIP`` (adapts where the clip has 6 tuples or more, else the fallback);
- ``short``: ``monoprior run CLIP --adapt`` (adapts every clip; from 6 tuples the same as ``default``).

The decision, fixed before any clip was measured: run adapts clips with 2-5 tuples by default if the
default rule (``default_rule_pick``, incumbent ``default``) over these two rows on the clip sets picks
``short``; otherwise the gate stays at 6. Validation sets only (no test set is read).

    OMP_NUM_THREADS=1 python scripts/short_clips.py [--frames 50]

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


def clips(seqs: list, frames: int, count_posed) -> list:
    """The whole ``frames``-frame windows of each validation sequence, from its start on."""
    out = []
    for vs in seqs:
        n = vs.frames if vs.frames is not None else count_posed(vs.sequence) - vs.start
        for i in range(n // frames):
            out.append(dataclasses.replace(vs, start=vs.start + i * frames, options=tuple(vs.options) + (("max_frames", frames),)))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=50, help="posed frames per clip")
    ap.add_argument("--runs", default=str(REPO / "runs" / "short_clips"))
    ap.add_argument("--out", default=str(REPO / "results"))
    args = ap.parse_args(argv)

    from monoprior.cli.cmd_run import adapt_or_skip, adapt_then_configure
    from monoprior.evaluation.result_tables import RULE_SETS, default_rule_pick
    from monoprior.evaluation.results import save_result
    from monoprior.io.datasplit import load_split
    from monoprior.model.hybrid import HybridConfig
    from monoprior.pipeline.validation import Estimator, _count_posed, default_network, evaluate, validation_sets

    # the estimators table's default row (scripts/estimators.py): run's default, as its flags say
    est = Estimator(model="hybrid", model_config=HybridConfig(mode="frame"), adapt=True, flip=True, view_window=None,
                    **default_network())
    sets = {s: clips(seqs, args.frames, _count_posed) for s, seqs in
            validation_sets(load_split(REPO / "configs" / "data_split.json"), REPO, only=list(RULE_SETS)).sets.items()}
    hooks = {"default": adapt_or_skip, "short": adapt_then_configure}
    prev = Path(args.out) / "short_clips.json"
    rows: dict = json.loads(prev.read_text())["data"]["rows"] if prev.is_file() else {}
    if rows and any(r.get("frames") != args.frames for r in rows.values()):
        rows = {}  # another clip length: measured afresh
    command = f"python scripts/short_clips.py --frames {args.frames}"
    for s, seqs in sets.items():
        for row, hook in hooks.items():
            r = rows.setdefault(row, {"frames": args.frames, "run_args": est.run_args() + (" --adapt" if row == "short" else ""),
                                      "sets": {}})
            if s in r["sets"] or not seqs:
                continue
            t = time.time()
            ran: list = []

            def configure(cfg, hook=hook):
                new = hook(cfg)
                ran.append({"tuples": (new.adaptation or {}).get("tuples"), "ran": bool((new.adaptation or {}).get("ran")),
                            "why": (new.adaptation or {}).get("why"), "steps": (new.adaptation or {}).get("steps")})
                return new

            cell = evaluate(est, {s: seqs}, out_root=Path(args.runs) / row, threads=1, configure=configure)[s]
            r["sets"][s] = json.loads(json.dumps({**cell, "clips": ran}, default=str))
            p = cell.get("prediction", {})
            print(f"{row:8s} {s:18s} {len(seqs)} clips AbsRel {p.get('abs_rel', float('nan')):.4f} "
                  f"adapted {sum(c['ran'] for c in ran)}/{len(ran)} ({time.time() - t:.0f} s)", flush=True)
            save_result(Path(args.out), "short_clips", {"rows": rows}, command=command)
    pick = default_rule_pick(rows, incumbent="default")
    print(f"the default rule over the clip sets picks: {pick}", flush=True)
    save_result(Path(args.out), "short_clips", {"rows": rows, "pick": pick}, command=command)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
