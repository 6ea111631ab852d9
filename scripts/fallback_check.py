#!/usr/bin/env python
"""Fallback check: which combination should ``monoprior run`` use where it cannot adapt?

Run's fallback (``--online``, a single keyframe tuple, poses that jitter: ``FALLBACK_ROW``, the default
without its adaptation) is ``--hybrid-mode frame --flip``, the default rule's pick over the rows without
adaptation, a pick that its five room-scale columns make (the two tails, whose rooms trained the network,
weigh most). On the sources no training read, fill and blend beat it: the procedural rooms and the iPhone
capture (the estimators table) and the fresh rooms (``scripts/fresh_rooms.py``, which prompted this and so
cannot decide it). This decides it on held-out data only, as the issue asks selection to:

- ``synthetic_val`` and ``record3d_door``: the default rule's held-out sources (cells of the estimators
  table, ``python scripts/estimators.py --only hybrid-fill-flip,hybrid-blend-flip --no-test``);
- ``fresh_rooms_b`` and ``fresh_rooms_b_posedrift``: six more procedural rooms that nothing has read
  (scene indices 7006-7011, made on first use as ``scripts/clip_gate.py`` makes its rooms), exact and
  under ``icl_val_posedrift``'s pose error.

Rows: ``hybrid-frame-flip`` (the fallback now), ``hybrid-fill-flip``, ``hybrid-blend-flip`` (the same
with the other combination). The decision, written down before any of the new cells was measured: the
row with the lowest mean AbsRel over the four sets, at three decimals (a tie keeps the fallback), is
run's fallback; the rule's six sets are reported beside it and decide nothing. Another row picked:
run's fallback path takes that combination (a change of its own, with ``fallback_rule_pick``). No test
set is read.

It picked ``hybrid-blend-flip`` (held-out mean 0.111 against 0.127 for frame, 0.116 for fill). Run's
fallback path does not take it yet: run must then choose the combination once it knows whether it
adapted (the next change; ``--hybrid-mode blend --no-adapt`` gives it meanwhile).

    OMP_NUM_THREADS=1 python scripts/fallback_check.py

Writes results/fallback_check.json and prints the pick. Resumes: a measured cell is kept.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROWS = ("hybrid-frame-flip", "hybrid-fill-flip", "hybrid-blend-flip")
FRESH_B = (7006, 6)  # scene indices 7006-7011
HELD_OUT = ("synthetic_val", "record3d_door")  # the default rule's held-out sources (estimators table cells)
SETS = HELD_OUT + ("fresh_rooms_b", "fresh_rooms_b_posedrift")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default=str(REPO / "runs" / "fallback_check"))
    ap.add_argument("--out", default=str(REPO / "results"))
    args = ap.parse_args(argv)

    from clip_gate import room_sets  # scripts/clip_gate.py, beside this script
    from estimators import estimators  # scripts/estimators.py
    from monoprior.evaluation.result_tables import FALLBACK_ROW, RULE_SETS, default_rule_pick
    from monoprior.evaluation.results import save_result
    from monoprior.io.datasplit import load_split
    from monoprior.pipeline.validation import evaluate

    assert FALLBACK_ROW == ROWS[0]
    ests = estimators()
    table = json.loads((REPO / "results" / "estimators.json").read_text())["data"]["rows"]
    missing = [f"{n} {s}" for n in ROWS for s in set(HELD_OUT) | set(RULE_SETS) if s not in (table.get(n) or {}).get("sets", {})]
    if missing:
        raise SystemExit(f"results/estimators.json lacks {', '.join(missing)}: python scripts/estimators.py --only "
                         f"{','.join(ROWS)} --no-test")
    rooms, drift = room_sets(load_split(REPO / "configs" / "data_split.json"), REPO, *FRESH_B)
    fresh = {"fresh_rooms_b": rooms, "fresh_rooms_b_posedrift": drift}
    path = Path(args.out) / "fallback_check.json"
    rows = json.loads(path.read_text())["data"]["rows"] if path.is_file() else {}
    for name in ROWS:
        r = rows.setdefault(name, {"run_args": ests[name].run_args(), "sets": {}})
        for s in set(HELD_OUT) | set(RULE_SETS):  # the estimators table's cells, as stored
            r["sets"][s] = {"prediction": table[name]["sets"][s]["prediction"], "from": "results/estimators.json"}
        for s, seqs in fresh.items():
            if s in r["sets"]:
                continue
            t = time.time()
            r["sets"][s] = json.loads(json.dumps(evaluate(ests[name], {s: seqs}, out_root=Path(args.runs) / name, threads=1)[s],
                                                 default=str))
            print(f"{name:20s} {s:26s} AbsRel {r['sets'][s]['prediction']['abs_rel']:.4f} ({time.time() - t:.0f} s)", flush=True)
            save_result(Path(args.out), "fallback_check", {"rows": rows, "sets": list(SETS)}, command="python scripts/fallback_check.py")
    pick = default_rule_pick(rows, incumbent=FALLBACK_ROW, sets=SETS, held_out=SETS)
    print(f"the rule over the held-out sets picks: {pick}", flush=True)
    save_result(Path(args.out), "fallback_check", {"rows": rows, "sets": list(SETS), "pick": pick}, command="python scripts/fallback_check.py")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
