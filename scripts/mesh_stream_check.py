#!/usr/bin/env python
"""Mesh stream check: now that run's default adapts its network, which depth should its mesh fuse?

Run's default mesh fuses the hybrid's matches stream (``--mesh-from matches``: the plane sweep's kept
matches and, in their holes, the network's depth rescaled locally to them, filtered with the plane
sweep's settings). That was chosen when the hybrid did not adapt (docs/filtering.md: matches against
``both`` on TUM fr1_xyz val, ICL-NUIM kt2 val and the two procedural rooms). Since then the default
adapts the network to the sequence first and its depth maps improved on every validation set (the
estimators table: the unadapted frame combination 0.082 against the default's 0.064 on the ICL-NUIM
tail), so the streams that carry the network's depth may now make the better mesh.

Rows, each run's default (``DEFAULT_ROW``: adaptation, frame combination, flip average, view averaging)
on the same adapted weights of each sequence (the ``matches`` row adapts, the others reuse its
adaptation: the rows are paired and the adaptation's run-to-run spread is not in their differences):

- ``matches``: run's default mesh (``--mesh-from matches``);
- ``estimator``: the default's own depth maps (``--mesh-from estimator --filter``: view-averaged, then
  filtered with the plane sweep's settings, as the hybrid's own depth is);
- ``both``: the sweep's filtered depth, the default's filtered depth in its holes (``--mesh-from both``).

Sets, scored by the published mesh protocol (``metrics.json`` ``mesh.prediction``: F@5cm over the
predicted points the GT depth sees):

- held out: ``synthetic_val`` (the default rule's two procedural rooms) and ``fresh_rooms_h`` (fresh batch H,
  scene indices 7042-7047, made on first use as ``scripts/clip_gate.py`` makes its rooms, that nothing has
  read), exact poses (a pose error would move the GT reference too);
- the guard: TUM fr1_xyz val and ICL-NUIM kt2 val as ``scripts/mesh_val.py`` reads them (the README mesh
  table's sequences and starts; the issue's mesh target is that ``--model geometric --filter`` row).

The iPhone door is not a set: at 15-30 cm the protocol's 5 cm threshold measures nothing.

The decision, written down before any cell was measured: the row with the highest mean over the two
held-out sets of each set's mean F (three decimals; a tie keeps ``matches``) becomes the hybrid's default
mesh stream if its F on TUM val and on ICL val is not below the ``plane_sweep`` row of
results/mesh_val.json at three decimals; otherwise ``matches`` stays. No test set is read.

    OMP_NUM_THREADS=1 python scripts/mesh_stream_check.py [--sets a,b] [--rows matches,estimator,both]

Writes results/mesh_stream_check.json (per row, set and sequence the mesh figures and the adaptation's
record) and prints the pick once every cell is measured. Resumes: a measured cell is kept; processes
measuring other sets into the same file keep each other's cells (``--sets`` splits the work; a set's
``matches`` cell must come before its other rows).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROWS = {"matches": ("matches", False), "estimator": ("estimator", True), "both": ("both", False)}  # mesh_from, --filter
# further rows of other checks (scripts/mesh_confidence_check.py): name -> (mesh_from, --filter, --filter-min-confidence)
LEADER = "matches"  # the row that adapts; the others reuse its adaptation
HELD_OUT = ("synthetic_val", "fresh_rooms_h")
GUARD = ("tum_val", "icl_val")
SETS = (*HELD_OUT, *GUARD)
RESULT = "mesh_stream_check"
KEYS = ("acc", "comp", "precision", "recall", "fscore")


def check_sets(repo: Path, batch: str = "H") -> dict:
    """The check's sets as ``monoprior run`` reads them (``{name: [ValSequence]}``; the fresh rooms of
    ``batch`` as ``fresh_rooms_<batch>``)."""
    from clip_gate import fresh_batch, room_sets  # scripts/, beside this script
    from mesh_val import SETS as MESH_VAL_SETS
    from monoprior.io.datasplit import load_split
    from monoprior.pipeline.validation import ValSequence, validation_sets

    split = load_split(repo / "configs" / "data_split.json")
    rooms, _ = room_sets(split, repo, *fresh_batch(batch))
    val = validation_sets(split, repo, only=["synthetic_val"], perturbed=False, native=False).sets
    return {"synthetic_val": val["synthetic_val"], f"fresh_rooms_{batch.lower()}": rooms,
            **{s: [ValSequence(sequence=MESH_VAL_SETS[s][0], start=MESH_VAL_SETS[s][1])] for s in GUARD}}


def measure(row: str, set_name: str, k: int, vs, runs: Path, stream: tuple | None = None, donors: Path | None = None) -> dict:
    """Run's default on sequence ``k`` of ``set_name`` with row ``row``'s mesh stream (``stream``:
    ``(mesh_from, --filter[, --filter-min-confidence])``, by default ``ROWS[row]``), fused and scored; a row
    other than :data:`LEADER` reuses the leader's adaptation of the same sequence (from ``donors``, by
    default ``runs``)."""
    from estimators import estimators  # scripts/estimators.py
    from monoprior.cli.cmd_run import ADAPT_DIR, adapt_or_skip
    from monoprior.evaluation.result_tables import DEFAULT_ROW
    from monoprior.io.datasplit import refuse_test_folders
    from monoprior.pipeline.validation import run_sequence
    from monoprior.training.adapt import CARD_FILE, WEIGHTS_FILE, read_card

    refuse_test_folders([vs.sequence], "used to choose the mesh stream", REPO)  # a test set chooses nothing
    rel = Path(set_name) / f"{k}_{vs.sequence.name}"
    out, donor = runs / row / rel, (donors or runs) / LEADER / rel
    mesh_from, filtered, *gate = stream or ROWS[row]

    def configure(cfg):
        cfg = dataclasses.replace(cfg, fusion=dataclasses.replace(cfg.fusion, mesh_from=mesh_from),
                                  filter=dataclasses.replace(cfg.filter, enabled=filtered, min_confidence=(gate or [None])[0]))
        if row == LEADER:
            return adapt_or_skip(cfg)
        leader_run = json.loads((donor / "run.json").read_text()) if (donor / "run.json").is_file() else None
        if leader_run is None:
            raise SystemExit(f"{donor}: the {LEADER} row of this sequence is not measured yet")
        if read_card(donor / ADAPT_DIR) is not None:
            dst = out / ADAPT_DIR
            shutil.rmtree(dst, ignore_errors=True)
            dst.mkdir(parents=True)
            for f in (WEIGHTS_FILE, CARD_FILE):
                shutil.copy2(donor / ADAPT_DIR / f, dst / f)
        new = adapt_or_skip(dataclasses.replace(cfg, resume=True))
        if (leader_run.get("adaptation") or {}).get("ran") and not (new.adaptation or {}).get("reused"):
            raise SystemExit(f"{out}: the {LEADER} row's adaptation was not reused")
        return dataclasses.replace(new, resume=False)

    t0 = time.time()
    _, metrics = run_sequence(estimators()[DEFAULT_ROW], vs, out, threads=1, fuse=True, configure=configure)
    m = (metrics.get("mesh") or {}).get("prediction")
    if m is None:
        raise SystemExit(f"{out}: no mesh figures in metrics.json")
    a = json.loads((out / "run.json").read_text()).get("adaptation") or {}
    return {"sequence": str(vs.sequence), "start": vs.start, **{k2: m[k2] for k2 in KEYS},
            "all_points_fscore": m["all_points"]["fscore"], "wall_s": round(time.time() - t0, 1),
            "adaptation": {k2: a.get(k2) for k2 in ("ran", "why", "reused", "chosen_step", "stop_reason")}}


def pick(rows: dict, plane_sweep: dict, names=ROWS, held_out=HELD_OUT) -> tuple[str | None, dict]:
    """The rule of the module docstring over rows ``names`` and sets ``held_out`` (the guard: :data:`GUARD`):
    ``(row, summary)``; ``row`` None while a cell is missing."""
    def mean(xs):
        return sum(xs) / len(xs)

    summary = {}
    sets = (*held_out, *GUARD)
    for r in names:
        cells = (rows.get(r) or {}).get("sets", {})
        if any(s not in cells for s in sets):
            return None, summary
        f = {s: mean([c["fscore"] for c in cells[s]]) for s in sets}
        summary[r] = {**{s: round(f[s], 4) for s in sets}, "held_out_mean": round(mean([f[s] for s in held_out]), 4),
                      "guard_ok": all(round(f[s], 3) >= round(plane_sweep[s], 3) for s in GUARD)}
    best = max(names, key=lambda r: (round(summary[r]["held_out_mean"], 3), r == LEADER))
    return (best if summary[best]["guard_ok"] else LEADER), summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default=str(REPO / "runs" / RESULT))
    ap.add_argument("--out", default=str(REPO / "results"))
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument("--rows", default=",".join(ROWS))
    args = ap.parse_args(argv)

    from monoprior.evaluation.results import save_result

    out, runs = Path(args.out), Path(args.runs)
    path = out / f"{RESULT}.json"
    command = "python scripts/mesh_stream_check.py"
    sets = check_sets(REPO)
    mesh_val = json.loads((out / "mesh_val.json").read_text())["data"]["rows"]
    plane_sweep = {r["set"]: r["fscore"] for r in mesh_val if r["run"] == "plane_sweep"}
    data = {"held_out": list(HELD_OUT), "guard": list(GUARD), "plane_sweep_fscore": plane_sweep}

    def stored() -> dict:
        return json.loads(path.read_text())["data"]["rows"] if path.is_file() else {}

    wanted = [r for r in ROWS if r in args.rows.split(",")]
    for s in args.sets.split(","):
        for r in sorted(wanted, key=lambda r: r != LEADER):
            if s in (stored().get(r) or {}).get("sets", {}):
                continue
            cell = [measure(r, s, k, vs, runs) for k, vs in enumerate(sets[s])]
            rows = stored()
            rows.setdefault(r, {"mesh_from": ROWS[r][0], "filter": ROWS[r][1], "sets": {}})["sets"][s] = cell
            save_result(out, RESULT, {"rows": rows, **data}, command=command)
            print(f"{r:10s} {s:14s} F@5cm {sum(c['fscore'] for c in cell) / len(cell):.4f} "
                  "(" + ", ".join(f"{c['fscore']:.3f}" for c in cell) + ")", flush=True)
    rows = stored()
    best, summary = pick(rows, plane_sweep)
    if best is None:
        print("not every cell measured yet: no pick", flush=True)
        return 0
    for r, v in summary.items():
        print(f"{r:10s} {json.dumps(v)}", flush=True)
    print(f"the rule picks {best} ({'run keeps --mesh-from matches' if best == LEADER else 'the hybrid fuses it by default'})",
          flush=True)
    save_result(out, RESULT, {"rows": rows, **data, "summary": summary, "pick": best}, command=command)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
