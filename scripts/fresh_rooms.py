#!/usr/bin/env python
"""Fresh rooms: does run's default, picked by the default rule on the validation sets, stay the best on
whole sequences that no choice has read?

The six procedural rooms of ``scripts/clip_gate.py`` (scene indices 7000-7005, the validation rooms'
generator; made by the command in its docstring), read whole, exact and with ``icl_val_posedrift``'s
correlated pose error. Rows of the estimators table (``scripts/estimators.py``, same flags): run's
default (``DEFAULT_ROW``), its fallback where it cannot adapt when this was written (``hybrid-frame-flip``), the network alone and
the plane sweep. A confirmation, written down before any room was measured: it chooses nothing (the
rule's sets are fixed); a row other than the default with the lowest mean is reported as such, for
the rule's next revision to weigh. No test set is read.

    OMP_NUM_THREADS=1 python scripts/fresh_rooms.py [--rows a,b]

Writes results/fresh_rooms.json (per row and set the protocol's AbsRel, δ<1.25, scale MAD, seconds per
keyframe, and the adaptation's record per room). Resumes: a measured cell is kept; processes measuring
other rows into the same file keep each other's cells.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SETS = ("fresh_rooms", "fresh_rooms_posedrift")


def measure_rows(ests: dict, sets: dict, runs: Path, out: Path, result: str, data: dict, command: str) -> dict:
    """The missing cells of each row of ``ests`` (name -> estimator of the estimators table) on each of
    ``sets``, into ``out/result.json`` (``data`` beside the rows), one cell at a time; the file is re-read
    before each cell, so processes measuring other rows into it keep each other's cells. An adapted row
    adapts as run does by default (``adapt_or_skip``); its cells record each sequence's adaptation."""
    from monoprior.cli.cmd_run import adapt_or_skip
    from monoprior.evaluation.results import save_result
    from monoprior.pipeline.validation import evaluate

    path = out / f"{result}.json"

    def stored() -> dict:
        return json.loads(path.read_text())["data"]["rows"] if path.is_file() else {}

    for name, est in ests.items():
        for s, seqs in sets.items():
            if s in (stored().get(name) or {}).get("sets", {}):
                continue
            t = time.time()
            cell = evaluate(est, {s: seqs}, out_root=runs / name, threads=1, configure=adapt_or_skip if est.adapt else None)[s]
            adapted = []
            for k, vs in enumerate(seqs):
                run_json = runs / name / s / f"{k}_{vs.sequence.name}" / "run.json"
                a = json.loads(run_json.read_text()).get("adaptation") if run_json.is_file() else None
                if a is not None:
                    adapted.append({k2: a.get(k2) for k2 in ("ran", "why", "tuples", "held_out_tuples", "chosen_step", "stop_reason")})
            rows = stored()
            rows.setdefault(name, {"run_args": est.run_args(), "sets": {}})["sets"][s] = json.loads(
                json.dumps({**cell, **({"adaptation": adapted} if adapted else {})}, default=str))
            p = cell.get("prediction", {})
            print(f"{name:26s} {s:26s} AbsRel {p.get('abs_rel', float('nan')):.4f} ({time.time() - t:.0f} s)", flush=True)
            save_result(out, result, {"rows": rows, **data}, command=command)
    return stored()


def held_out_check(names: tuple, cols: tuple, runs: Path, out: Path, result: str, command: str) -> dict:
    """The rows of a check decided on held-out data alone (``scripts/fallback_check.py`` and the online
    checks; ``cols``: :func:`monoprior.evaluation.result_tables.held_out_check_sets`): for each
    estimators-table row of ``names``, its stored cells of the rule's held-out sources and of the default
    rule's sets (:func:`copy_estimator_cells`),
    then its cells of the fresh rooms of ``cols`` (``fresh_rooms_<batch>``: the scene indices of
    ``clip_gate.fresh_batch(batch)``, made on first use as ``scripts/clip_gate.py`` makes its rooms): exact, under ``icl_val_posedrift``'s drift and
    ``tum_val_posenoise``'s jitter (``<prefix>_posedrift``, ``<prefix>_posenoise``), measured by
    :func:`measure_rows` into ``out/result.json``."""
    from clip_gate import fresh_batch, room_sets  # scripts/clip_gate.py, beside this script
    from estimators import estimators  # scripts/estimators.py
    from monoprior.evaluation.result_tables import HELD_OUT_SETS, RULE_SETS
    from monoprior.io.datasplit import load_split
    from monoprior.pipeline.validation import validation_sets, with_reader_option

    sets = tuple(s for s, _ in cols)
    ests = estimators()
    stored = set(HELD_OUT_SETS) | set(RULE_SETS)
    split = load_split(REPO / "configs" / "data_split.json")
    prefix = next(s for s in sets if s not in stored)  # the fresh rooms, exact
    exact, drift = room_sets(split, REPO, *fresh_batch(prefix.rsplit("_", 1)[-1]))
    jitter = dict(validation_sets(split, REPO, only=["tum_val_posenoise"]).sets["tum_val_posenoise"][0].options)["pose_noise"]
    made = {prefix: exact, f"{prefix}_posedrift": drift, f"{prefix}_posenoise": with_reader_option(exact, "pose_noise", jitter)}
    copy_estimator_cells({n: ests[n] for n in names}, stored, out, result, {"sets": list(sets)}, command)
    return measure_rows({n: ests[n] for n in names}, made, runs, out, result, {"sets": list(sets)}, command)


def copy_estimator_cells(ests: dict, sets, out: Path, result: str, data: dict, command: str) -> None:
    """Each row's (name -> estimator) cells of ``sets`` as results/estimators.json stores them, into
    ``out/result.json`` beside its own (``data`` beside the rows); a missing one: exit, naming the
    command that measures it."""
    from monoprior.evaluation.results import save_result

    table = json.loads((REPO / "results" / "estimators.json").read_text())["data"]["rows"]
    missing = [f"{n} {s}" for n in ests for s in sets if s not in (table.get(n) or {}).get("sets", {})]
    if missing:
        raise SystemExit(f"results/estimators.json lacks {', '.join(missing)}: python scripts/estimators.py --only "
                         f"{','.join(ests)} --no-test")
    path = out / f"{result}.json"
    rows = json.loads(path.read_text())["data"]["rows"] if path.is_file() else {}
    for name, est in ests.items():
        r = rows.setdefault(name, {"run_args": est.run_args(), "sets": {}})
        for s in sets:
            r["sets"][s] = {"prediction": table[name]["sets"][s]["prediction"], "from": "results/estimators.json"}
    save_result(out, result, {"rows": rows, **data}, command=command)


def check_arguments(doc: str, result: str, rows, sets: str | None = None, sets_help: str | None = None, argv=None):
    """A paired check's command line: ``--runs`` (its run folders, ``runs/RESULT``), ``--out`` (``results/``),
    ``--rows`` (default: every one of ``rows``) and ``--sets`` (default ``sets``; None: the script's own)."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--runs", default=str(REPO / "runs" / result))
    ap.add_argument("--out", default=str(REPO / "results"))
    ap.add_argument("--rows", default=",".join(rows))
    ap.add_argument("--sets", default=sets, help=sets_help)
    return ap.parse_args(argv)


def held_out_main(doc: str, result: str, names: tuple, cols: tuple, argv=None) -> tuple[dict, str]:
    """A held-out check's command line (``--runs``, ``--out``): :func:`held_out_check`, then the pick of its
    rule (the lowest mean AbsRel over ``cols`` at three decimals, a tie keeping ``names[0]``, the incumbent:
    :func:`monoprior.evaluation.result_tables.fallback_rule_pick`) printed and saved with the rows into
    ``out/result.json``. ``(rows, pick)``."""
    from monoprior.evaluation.result_tables import fallback_rule_pick
    from monoprior.evaluation.results import save_result

    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--runs", default=str(REPO / "runs" / result))
    ap.add_argument("--out", default=str(REPO / "results"))
    args = ap.parse_args(argv)
    out, command = Path(args.out), f"python scripts/{result}.py"
    rows = held_out_check(names, cols, Path(args.runs), out, result, command)
    pick = fallback_rule_pick(rows, incumbent=names[0], cols=cols)
    print(f"the rule over the held-out sets picks: {pick}", flush=True)
    save_result(out, result, {"rows": rows, "sets": [s for s, _ in cols], "pick": pick}, command=command)
    return rows, pick


def main(argv=None) -> int:
    from monoprior.evaluation.result_tables import DEFAULT_ROW

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default=str(REPO / "runs" / "fresh_rooms"))
    ap.add_argument("--out", default=str(REPO / "results"))
    ap.add_argument("--rows", default=",".join((DEFAULT_ROW, "hybrid-frame-flip", "network", "geometric")))
    args = ap.parse_args(argv)

    from clip_gate import fresh_sets  # scripts/clip_gate.py, beside this script
    from estimators import estimators  # scripts/estimators.py
    from monoprior.io.datasplit import load_split

    ests = estimators()
    sets = {s: v for s, v in fresh_sets(load_split(REPO / "configs" / "data_split.json"), REPO).items() if s in SETS}
    measure_rows({r: ests[r] for r in args.rows.split(",") if r}, sets, Path(args.runs), Path(args.out), "fresh_rooms",
                 {"sets": list(SETS)}, "python scripts/fresh_rooms.py")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
