#!/usr/bin/env python
"""Mesh confidence check: does dropping the pixels of low view confidence before fusion make the
default's mesh better?

``scripts/mesh_stream_check.py`` kept run's mesh stream (``--mesh-from matches``): fusing the default's own
depth lost precision more than it gained completeness. The view confidence (``OUT/confidence/``,
``scripts/confidence_check.py``) ranks the default's depth errors on most sets, and
``--filter-min-confidence C`` drops every pixel below ``C`` from the fused stream. Rows, each run's
default on the same adapted weights of each sequence (paired), the threshold fixed here at 0.2 and
not tuned (about the lowest fifth of a long sequence's pixels; 1/17 means that no neighbour agrees):

- ``matches``: run's default mesh (``--mesh-from matches``);
- ``matches-conf``: the same stream, its pixels below 0.2 dropped (``--filter-min-confidence 0.2``);
- ``estimator-conf``: the default's own depth, filtered, its pixels below 0.2 dropped
  (``--mesh-from estimator --filter --filter-min-confidence 0.2``).

Sets, the published mesh protocol: held out, the default rule's two procedural rooms and fresh batch I
(scene indices 7048-7053, made on first use, that nothing has read; exact poses); the guard, the TUM
and ICL-NUIM tails as ``scripts/mesh_val.py`` reads them. The ``matches`` cells of the rooms and the tails
are those of results/mesh_stream_check.json (the same stream; the confidence does not change it), and the
other rows reuse that check's adaptations there; fresh batch I adapts afresh.

The decision, written down before any cell was measured: as mesh_stream_check.py's rule (the highest mean
over the held-out sets of each set's mean F@5cm, three decimals, a tie keeping ``matches``; adopted only if
not below ``--model geometric --filter`` on either tail at three decimals); a gated row that wins makes
``--filter-min-confidence 0.2`` part of run's default mesh. No test set is read.

    OMP_NUM_THREADS=1 python scripts/mesh_confidence_check.py [--sets a,b] [--rows ...]

Writes results/mesh_confidence_check.json. Resumes; ``--sets`` splits the work between processes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULT = "mesh_confidence_check"
GATE = 0.2
ROWS = {"matches": ("matches", False), "matches-conf": ("matches", False, GATE), "estimator-conf": ("estimator", True, GATE)}
HELD_OUT = ("synthetic_val", "fresh_rooms_i")


def main(argv=None) -> int:
    from mesh_stream_check import GUARD, LEADER, RESULT as STREAM_RESULT, check_sets, measure, pick  # scripts/

    from monoprior.evaluation.results import save_result

    sets_all = (*HELD_OUT, *GUARD)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default=str(REPO / "runs" / RESULT))
    ap.add_argument("--stream-runs", default=str(REPO / "runs" / STREAM_RESULT), help="mesh_stream_check.py's run folders")
    ap.add_argument("--out", default=str(REPO / "results"))
    ap.add_argument("--sets", default=",".join(sets_all))
    ap.add_argument("--rows", default=",".join(ROWS))
    args = ap.parse_args(argv)
    out, runs, stream_runs = Path(args.out), Path(args.runs), Path(args.stream_runs)
    path = out / f"{RESULT}.json"
    command = "python scripts/mesh_confidence_check.py"
    sets = check_sets(REPO, batch="I")
    stream = json.loads((out / f"{STREAM_RESULT}.json").read_text())["data"]
    plane_sweep = stream["plane_sweep_fscore"]
    data = {"held_out": list(HELD_OUT), "guard": list(GUARD), "plane_sweep_fscore": plane_sweep, "gate": GATE}

    def stored() -> dict:
        return json.loads(path.read_text())["data"]["rows"] if path.is_file() else {}

    wanted = [r for r in ROWS if r in args.rows.split(",")]
    for s in args.sets.split(","):
        reused = s in stream["rows"][LEADER]["sets"]  # the rooms and tails: mesh_stream_check.py's matches and adaptations
        for r in sorted(wanted, key=lambda r: r != LEADER):
            if s in (stored().get(r) or {}).get("sets", {}):
                continue
            if r == LEADER and reused:
                cell = stream["rows"][LEADER]["sets"][s]
            else:
                cell = [measure(r, s, k, vs, runs, stream=ROWS[r], donors=stream_runs if reused else None)
                        for k, vs in enumerate(sets[s])]
            rows = stored()
            rows.setdefault(r, {"stream": list(ROWS[r]), "sets": {}})["sets"][s] = cell
            save_result(out, RESULT, {"rows": rows, **data}, command=command)
            print(f"{r:15s} {s:14s} F@5cm {sum(c['fscore'] for c in cell) / len(cell):.4f} ("
                  + ", ".join(f"{c['fscore']:.3f}" for c in cell) + ")", flush=True)
    rows = stored()
    best, summary = pick(rows, plane_sweep, names=ROWS, held_out=HELD_OUT)
    if best is None:
        print("not every cell measured yet: no pick", flush=True)
        return 0
    for r, v in summary.items():
        print(f"{r:15s} {json.dumps(v)}", flush=True)
    print(f"the rule picks {best}", flush=True)
    save_result(out, RESULT, {"rows": rows, **data, "summary": summary, "pick": best}, command=command)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
