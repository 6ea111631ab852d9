#!/usr/bin/env python
"""The training campaign behind the shipped weights, sized for a 2-core CPU and resumable across
sessions (docs/training.md).

    python scripts/build_training_data.py            # once per machine: data/ (configs/data_split.json)
    nohup python scripts/campaign.py --hours 3 > runs/campaign.log 2>&1 &
    python scripts/campaign.py --status              # where it stands
    python scripts/campaign.py --tables              # docs tables from what is saved, no training

Stages, each resumable (a killed run continues from its checkpoint; a finished stage is skipped):

1. ``shared``: the base model (SimpleRecon, no prior) at low resolution (128x96) from the ImageNet
   encoders (configs/ablation/shared.yaml), one thread.
2. ``rows``: the four Table 6 rows (base, +F, +F,M, +F,M,V) at 256x192, each from the shared stage with
   the same own budget (configs/ablation/<row>.yaml), two at a time with one thread each. The
   modules a row adds start as the identity (zero-initialised Fusion MLP and fusion-volume
   projection), so all four rows start from the same function and differ only in what the paper
   ablates.
3. ``select``: every row and the prior alone are evaluated on the validation sources; the prior-using
   row with the lowest mean AbsRel over the sources is the candidate for ``mpf-lite-fastdepth``.
4. ``learned``: the candidate continued with the learned prior's maps (configs/ablation/ship_learned.yaml),
   the candidate for ``mpf-lite-learned``.
5. ``continue``: later sessions start from the committed fp16 weights (and the step count their card
   records) and train more at 256x192 (configs/campaign/continue_<prior>.yaml), in chunks, until the
   time is spent.

After stages 3-5 a candidate is exported (fp16 into src/monoprior/weights, model card, registry) only
when its validation score beats the one the committed card records (``--force-export`` overrides
that). The card's JSON (``<name>.card.json``) keeps the cumulative steps, the data, every stage and the
validation history, so a later session continues the count.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from monoprior import campaign as lib  # noqa: E402
from monoprior.campaign import export as shipping  # noqa: E402
from monoprior.training import datasplit as ds  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SPLIT = REPO / ds.SPLIT_FILE

RUNS = REPO / "runs" / "campaign"
# finished campaign stages kept in the repository (fp16, with their train summaries) so that a later
# session on a fresh machine continues from them instead of training them again
KEPT = REPO / "weights" / "campaign"
WEIGHTS_DIR = REPO / "src" / "monoprior" / "weights"
CONFIGS = REPO / "configs" / "campaign"
NAMES, PRIOR_NAME, SCORE_SETS, EVAL_PROTOCOL, score = lib.NAMES, lib.PRIOR_NAME, lib.SCORE_SETS, lib.EVAL_PROTOCOL, lib.score
now_iso = lib.evaluation.now_iso
ROWS = ("base", "F", "FM", "FMV")
PRIOR_ROWS = ("F", "FM", "FMV")
SHARED_MINUTES = 60.0
SETTINGS = {"reserve_s": 15 * 60.0}  # time kept for evaluations and export after the last training chunk
EXTRA_OVERRIDES: list[tuple[str, str]] = []  # --device-overrides: applied to every training job


def log(msg: str) -> None:
    print(f"[{_dt.datetime.now().strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def rel(p: Path) -> str:
    p = Path(p).resolve()
    return str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(p)


# ------------------------------------------------------------------------------------------ cards
def card_path(name: str) -> Path:
    return shipping.card_path(name, WEIGHTS_DIR)


def read_card(name: str) -> dict:
    return shipping.read_card(name, WEIGHTS_DIR)


# ------------------------------------------------------------------------------------------ training
def train_process(config: Path, out_dir: Path, overrides: list[tuple[str, str]], max_time_s: float,
                  threads: int = 1, stage_budget_s: float = 0.0) -> subprocess.Popen:
    """Start (or resume) one training run in a child process (one thread), logging beside it.
    ``stage_budget_s``: the stage is a wall-clock budget (summed over sessions) rather than its steps."""
    out_dir.mkdir(parents=True, exist_ok=True)
    if stage_budget_s:
        max_time_s = min(max_time_s, stage_budget_s - spent_seconds(out_dir))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--train-one", str(config), "--out", str(out_dir),
           "--max-time-s", str(max(60.0, max_time_s)), "--stage-budget-s", str(stage_budget_s)]
    for k, v in list(overrides) + EXTRA_OVERRIDES:
        cmd += ["--set", f"{k}={v}"]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    logf = open(out_dir / "train.log", "a")
    log(f"train {rel(out_dir)} (config {rel(config)}, budget {max_time_s / 60:.0f} min)")
    return subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, env=env, cwd=REPO)


class Heartbeat:
    """Wall time of every training session of a run folder, kept in ``heartbeat.json`` and rewritten
    every ``every_s`` seconds by a daemon thread, so that a session killed with its machine still
    counts (a run's ``train_summary.json`` is only written when a session ends normally)."""

    def __init__(self, out_dir: Path, every_s: float = 20.0):
        import threading

        self.path = out_dir / "heartbeat.json"
        self.sessions = sessions(out_dir) + [{"start": now_iso(), "seconds": 0.0}]
        self.t0, self.every_s = time.monotonic(), every_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._write()
        self._thread.start()

    def _write(self) -> None:
        from monoprior.io.atomic import write_json_atomic

        self.sessions[-1]["seconds"] = round(time.monotonic() - self.t0, 1)
        write_json_atomic(self.path, {"sessions": self.sessions})

    def _loop(self) -> None:
        while not self._stop.wait(self.every_s):
            self._write()

    def stop(self) -> float:
        """Stops the thread; the run's total seconds over all its sessions."""
        self._stop.set()
        self._thread.join()
        self._write()
        return float(sum(x["seconds"] for x in self.sessions))


def train_one(config: str, out: str, sets: list[str], max_time_s: float, stage_budget_s: float = 0.0) -> int:
    """In the child: build the TrainConfig, resume from the run's last checkpoint, write train_summary.json."""
    import torch

    from monoprior.io.atomic import write_json_atomic
    from monoprior.training.config import apply_overrides, load_config_file, train_config_from_dict
    from monoprior.training.run import fit

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    os.chdir(REPO)
    cfg = train_config_from_dict(load_config_file(config))
    ov = [tuple(s.split("=", 1)) for s in sets] + [("trainer.out_dir", out), ("trainer.max_time_s", str(max_time_s))]
    cfg = apply_overrides(cfg, ov)
    out_dir = Path(cfg.trainer.out_dir)
    last = out_dir / "checkpoints" / "last.ckpt"
    summary_path = out_dir / "train_summary.json"
    beat = Heartbeat(out_dir)
    try:
        res = fit(cfg, resume=last if last.is_file() else None, quiet=True)
    finally:
        total_s = beat.stop()
    init = cfg.trainer.init_weights
    write_json_atomic(summary_path, {
        "config": rel(Path(config)), "overrides": dict(ov), "global_step": res.global_step,
        "max_steps": cfg.optim.max_steps, "batch_size": cfg.data.batch_size,
        "image_size": [cfg.model.image_width, cfg.model.image_height], "ablation": cfg.model.ablation,
        "prior": cfg.data.prior, "stopped_early": res.stopped_early, "nonfinite_steps": res.nonfinite_steps,
        "train_tuples": res.train_tuples, "seconds": round(total_s, 1),
        "sessions": len(beat.sessions), "weights": rel(res.weights) if res.weights else None,
        "finished": ((not res.stopped_early) and res.global_step >= cfg.optim.max_steps)
                    or (stage_budget_s > 0 and total_s >= stage_budget_s - 60),
        "stage_budget_s": stage_budget_s or None,
        "init_weights": init or None, "init_steps": cumulative_steps_of(Path(init)) if init else 0,
        # the run's kept steps over its wall time in every session (work redone after a kill counts as time)
        "tuples_per_s": round(res.global_step * cfg.data.batch_size / max(1.0, total_s), 3),
    })
    print(f"step {res.global_step}/{cfg.optim.max_steps} in {res.seconds:.0f} s", file=sys.stderr)
    return 0


summary = lib.run_summary


def sessions(out_dir: Path) -> list[dict]:
    """The training sessions a run folder has had, killed ones included (``heartbeat.json``; a run from
    before heartbeats: one session of its ``train_summary.json`` seconds)."""
    hb = out_dir / "heartbeat.json"
    if hb.is_file():
        return list(json.loads(hb.read_text()).get("sessions", []))
    secs = summary(out_dir).get("seconds")
    return [{"start": None, "seconds": float(secs), "note": "train_summary"}] if secs else []


def spent_seconds(out_dir: Path) -> float:
    """Wall time a run folder has had over all its sessions."""
    return float(sum(x.get("seconds", 0.0) for x in sessions(out_dir)))


def finished(out_dir: Path) -> bool:
    return bool(summary(out_dir).get("finished")) and (out_dir / "weights.safetensors").is_file()


def cumulative_steps_of(weights: Path) -> int:
    """Total optimiser steps behind a weights file: its run's own steps plus what it started from
    (the shipped files' cards record it as ``cumulative_steps``)."""
    weights = Path(weights)
    for name in NAMES.values():
        if weights.resolve() == (WEIGHTS_DIR / f"{name}.safetensors").resolve():
            return int(read_card(name).get("cumulative_steps", 0))
    s = summary(weights.parent)
    if s:
        return int(s.get("global_step", 0)) + int(s.get("init_steps", 0))
    return int(ds.weights_global_step(weights) or 0)


def run_parallel(jobs: list[tuple], deadline: float, parallel: int = 2) -> None:
    """Run training jobs ``(config, out_dir, overrides[, stage_budget_s])``, ``parallel`` at a time,
    within ``deadline`` (minus the evaluation reserve)."""
    todo = [j for j in jobs if not finished(j[1])]
    running: list[tuple[Path, subprocess.Popen]] = []
    while todo or running:
        while todo and len(running) < parallel:
            left = deadline - time.time() - SETTINGS["reserve_s"]
            if left < 120:
                todo = []
                break
            cfg, out, ov, *budget = todo.pop(0)
            running.append((out, train_process(cfg, out, ov, left, stage_budget_s=budget[0] if budget else 0.0)))
        time.sleep(5)
        for item in list(running):
            out, p = item
            if p.poll() is not None:
                running.remove(item)
                s = summary(out)
                log(f"{rel(out)}: exit {p.returncode}, step {s.get('global_step')}/{s.get('max_steps')}"
                    f"{' (finished)' if s.get('finished') else ''}")
                if p.returncode != 0:
                    raise SystemExit(f"training failed: see {out / 'train.log'}")


# ------------------------------------------------------------------------------------------ evaluation
def evaluate(weights: Path | None, prior: str, split: ds.DataSplit, root: Path, cache: Path, model: str = "mpf",
             test: bool = False, test_file: Path | None = None) -> dict:
    """:func:`monoprior.campaign.evaluate` in this repository (cached validation figures of ``weights``)."""
    return lib.evaluate(weights, prior, split, REPO, root, cache, model=model, test=test, test_file=test_file, log=log)


# ------------------------------------------------------------------------------------------ export
def export(candidate: Path, prior: str, row: str, results: dict, stages: list[dict], split: ds.DataSplit,
           force: bool = False) -> bool:
    """Ship ``candidate`` as NAMES[prior] if its validation score beats the committed card's
    (:func:`monoprior.campaign.export.export` into this repository's weights), then its cards."""
    def committed_score(path: Path) -> float | None:
        return score(evaluate(path, prior, split, split.data_root(REPO), RUNS / f"committed_{NAMES[prior]}.eval.json"))

    done = shipping.export(candidate, prior, row, results, stages, split.train, WEIGHTS_DIR, committed_score, force, log)
    if done:
        recard(NAMES[prior])
    return done


def recard(name: str, demo: bool = True) -> None:
    """Registry entry and markdown card of a shipped file (and, for the demo's default, ``monoprior
    demo``'s metrics measured now: tests/test_demo.py checks them)."""
    from ship_weights import demo_metrics

    shipping.recard(name, WEIGHTS_DIR, demo_metrics if demo else None)


# ------------------------------------------------------------------------------------------ stages
def row_jobs(runs: Path) -> list[tuple[Path, Path, list]]:
    init = runs / "shared" / "weights.safetensors"
    return [(CONFIGS / f"{r}.yaml", runs / r, [("trainer.init_weights", rel(init))]) for r in ROWS]


def row_stages(runs: Path, row: str) -> list[dict]:
    return [stage_record("shared", runs / "shared"), stage_record(row, runs / row)]


def select_row(runs: Path, split: dict, root: Path) -> tuple[str, dict]:
    evals = {}
    for r in ROWS:
        w = runs / r / "weights.safetensors"
        if w.is_file():
            evals[r] = evaluate(w, "fastdepth", split, root, runs / r / "eval_fastdepth.json")
            log(f"row {r}: score {score(evals[r])}")
    cands = {r: score(e) for r, e in evals.items() if r in PRIOR_ROWS and score(e) is not None}
    if not cands:
        raise SystemExit("no trained prior row to select")
    best = min(cands, key=cands.get)
    return best, evals


def chain_job(prior: str, runs: Path, chunk_steps: int) -> tuple | None:
    """The next continuation chunk of a shipped model as a training job, or None.

    The chain starts from the committed file (and the cumulative steps its card records) and, within
    the runs folder, continues from the last chunk's weights whether or not they were exported
    (``runs/campaign/chain_<prior>.json``); each chunk draws a new sample order (seed = steps so far)."""
    chain = read_chain(prior, runs)
    if chain is None:
        return None
    out = runs / f"continue_{prior}_{int(chain['cumulative_steps']):06d}"
    ov = [("trainer.init_weights", chain["weights"]), ("model.ablation", chain["row"]), ("optim.max_steps", str(chunk_steps)),
          ("trainer.seed", str(int(chain["cumulative_steps"])))]
    return (CONFIGS / f"continue_{prior}.yaml", out, ov)


def read_chain(prior: str, runs: Path) -> dict | None:
    chain_path = runs / f"chain_{prior}.json"
    if chain_path.is_file():
        return json.loads(chain_path.read_text())
    name = NAMES[prior]
    card = read_card(name)
    if (WEIGHTS_DIR / f"{name}.safetensors").is_file() and card.get("cumulative_steps"):
        return {"weights": rel(WEIGHTS_DIR / f"{name}.safetensors"), "cumulative_steps": int(card["cumulative_steps"]),
                "row": card.get("row", "F"), "stages": card.get("stages", [])}
    return None


def keep_stages(runs: Path, stages=("shared", *ROWS)) -> list[str]:
    """Copy each finished stage's weights (fp16) and train summary into :data:`KEPT` (committed)."""
    from monoprior.io.atomic import write_json_atomic

    kept = []
    for st in stages:
        d = runs / st
        kept_summary = KEPT / f"{st}.summary.json"
        if not finished(d) or (kept_summary.is_file() and (KEPT / f"{st}.safetensors").is_file()
                               and json.loads(kept_summary.read_text()).get("global_step") == summary(d).get("global_step")):
            continue
        shipping.to_fp16(d / "weights.safetensors", KEPT / f"{st}.safetensors", {"campaign_stage": st})
        write_json_atomic(KEPT / f"{st}.summary.json", {**summary(d), "kept_as": "float16", "weights": rel(KEPT / f"{st}.safetensors")})
        kept.append(st)
    return kept


def restore_stages(runs: Path) -> list[str]:
    """Stages kept in :data:`KEPT` that ``runs`` lacks, laid out as finished run folders."""
    import shutil

    from monoprior.io.atomic import write_json_atomic

    restored = []
    for sj in sorted(KEPT.glob("*.summary.json")) if KEPT.is_dir() else []:
        st = sj.name[: -len(".summary.json")]
        d = runs / st
        if (d / "weights.safetensors").is_file():
            continue
        d.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(KEPT / f"{st}.safetensors", d / "weights.safetensors")
        s = json.loads(sj.read_text())
        write_json_atomic(d / "train_summary.json", {**s, "weights": rel(d / "weights.safetensors"), "restored_from": rel(sj)})
        restored.append(st)
    return restored


def experiment_stage(out: Path) -> dict:
    """A stage record of an experiment run (``monoprior train --config configs/experiments/...``), from
    its resolved config, its tuple file and the train log's last line."""
    import re

    import yaml

    cfg = yaml.safe_load((out / "config.yaml").read_text())
    m, d = cfg["model"], cfg["data"]
    log_text = (out.parent / f"{out.name}.log").read_text(errors="replace") if (out.parent / f"{out.name}.log").is_file() else ""
    hit = re.findall(r"finished at step (\d+) .*? in ([\d.]+) s", log_text)
    steps, seconds = (int(hit[-1][0]), float(hit[-1][1])) if hit else (int(cfg["optim"]["max_steps"]), None)
    tuples = sum(1 for ln in (out / "tuples_train.txt").read_text().splitlines() if ln.strip())
    return {"stage": out.name, "steps": steps, "batch_size": d["batch_size"], "image_size": [m["image_width"], m["image_height"]],
            "ablation": "FMV" if m.get("virtual_plane_loss") else m.get("ablation"), "prior": d["prior"], "seconds": seconds,
            "train_tuples": tuples, "config": f"configs/experiments/{out.name}.yaml",
            "tuples_per_s": round(steps * d["batch_size"] / seconds, 3) if seconds else None,
            "sweep_hints": bool(m.get("sweep_hints")), "scene_scale": d.get("scene_scale")}


def export_experiment(dirs: list[Path], split: dict, root: Path, force: bool = False) -> int:
    """``--export-experiment``: evaluate the last run's weights on the validation sets and export them
    as the shipped file of their prior when they score better (:func:`export`)."""
    import yaml

    prior = yaml.safe_load((dirs[-1] / "config.yaml").read_text())["data"]["prior"]
    name = NAMES[prior]
    stages = list(read_card(name).get("stages", [])) + [experiment_stage(d) for d in dirs]
    cand = dirs[-1] / "weights.safetensors"
    res = evaluate(cand, prior, split, root, RUNS / f"experiment_{dirs[-1].name}.eval.json")
    exported = export(cand, prior, "+".join(d.name for d in dirs), res, stages, split, force)
    print(f"{name}: {'exported' if exported else 'kept the shipped file'} (candidate score {score(res):.4f})")
    return 0


def stage_record(name: str, out: Path) -> dict:
    s = summary(out)
    return {"stage": name, "steps": int(s.get("global_step", 0)), "batch_size": s.get("batch_size"),
            "image_size": s.get("image_size"), "ablation": s.get("ablation"), "prior": s.get("prior"),
            "seconds": s.get("seconds"), "train_tuples": s.get("train_tuples"), "config": s.get("config"),
            "tuples_per_s": s.get("tuples_per_s")}


def chain_advance(prior: str, runs: Path, out: Path, start: dict) -> dict:
    """Record a finished chunk (or the learned stage) as the chain's new head."""
    from monoprior.io.atomic import write_json_atomic

    rec = stage_record(out.name, out)
    chain = {"weights": rel(out / "weights.safetensors"), "row": start["row"],
             "cumulative_steps": int(start["cumulative_steps"]) + rec["steps"], "stages": list(start["stages"]) + [rec]}
    write_json_atomic(runs / f"chain_{prior}.json", chain)
    return chain


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=3.0, help="wall-clock budget of this invocation (default 3)")
    ap.add_argument("--status", action="store_true", help="print where the campaign stands and exit")
    ap.add_argument("--tables", action="store_true", help="no training: evaluate what is saved, write the docs tables")
    ap.add_argument("--keep", action="store_true", help="copy the finished stages (fp16) into weights/campaign/ "
                    "to commit, so a fresh machine's campaign continues from them")
    ap.add_argument("--force-export", action="store_true", help="export the candidates even if not better")
    ap.add_argument("--recard", action="store_true", help="rewrite the shipped files' registry entries and cards "
                    "from their .card.json (and re-measure the demo); no training")
    ap.add_argument("--chunk-steps", type=int, default=400, help="steps per continuation chunk (default 400)")
    ap.add_argument("--reserve-minutes", type=float, default=SETTINGS["reserve_s"] / 60,
                    help="time kept for evaluation and export at the end (default 15)")
    ap.add_argument("--device-overrides", default="",
                    help="comma-separated key=value config overrides for every training job (e.g. on a GPU: "
                         "trainer.accelerator=gpu,trainer.precision=16-mixed,data.batch_size=8)")
    ap.add_argument("--export-experiment", nargs="+", default=None, metavar="RUN_DIR",
                    help="export the last of these experiment runs (each continued from the one before, the first "
                         "from the shipped file of its prior) as the shipped file of its prior, if its validation "
                         "score beats the shipped card's; the card gets their stages")
    ap.add_argument("--runs", default=str(RUNS))
    ap.add_argument("--split", default=str(SPLIT))
    ap.add_argument("--train-one", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--set", action="append", default=[], help=argparse.SUPPRESS)
    ap.add_argument("--max-time-s", type=float, default=0.0, help=argparse.SUPPRESS)
    ap.add_argument("--stage-budget-s", type=float, default=0.0, help=argparse.SUPPRESS)
    ap.add_argument("--shared-minutes", type=float, default=SHARED_MINUTES,
                    help=f"wall-clock budget of the shared low-resolution stage, summed over sessions (default {SHARED_MINUTES:.0f})")
    return ap


def _status(runs: Path) -> None:
    for d in sorted(runs.glob("*/")):
        s = summary(d)
        print(f"{d.name:28s} step {s.get('global_step')}/{s.get('max_steps')} "
              f"{'finished' if s.get('finished') else ''} {spent_seconds(d) / 60:.0f} min")
    for name in NAMES.values():
        c = read_card(name)
        print(f"{name}: {c.get('cumulative_steps')} cumulative steps, best score {c.get('best_score')}")


def _select_row_and_export(runs: Path, split: ds.DataSplit, root: Path, force: bool) -> None:
    """Once every Table 6 row has trained: the best on validation, exported as the FastDepth model and
    the head of its continuation chain."""
    from monoprior.io.atomic import write_json_atomic

    best, evals = select_row(runs, split, root)
    write_json_atomic(runs / "selected.json", {"row": best, "scores": {r: score(e) for r, e in evals.items()}})
    export(runs / best / "weights.safetensors", "fastdepth", best, evals[best], row_stages(runs, best), split, force)
    write_json_atomic(runs / "chain_fastdepth.json", {"weights": rel(runs / best / "weights.safetensors"), "row": best,
                                                      "cumulative_steps": sum(r["steps"] for r in row_stages(runs, best)),
                                                      "stages": row_stages(runs, best)})


def _continue_chains(runs: Path, split: ds.DataSplit, root: Path, deadline: float, chunk_steps: int, force: bool) -> None:
    """The learned-prior model (from the selected row) beside the FastDepth model's first chunk, then
    continuation chunks of both while time remains; each exported when it is better."""
    best = json.loads((runs / "selected.json").read_text())["row"]
    learned = runs / "learned"
    while time.time() < deadline - SETTINGS["reserve_s"] - 20 * 60:
        heads: dict[str, tuple] = {}
        if not finished(learned):
            start = {"weights": rel(runs / best / "weights.safetensors"), "row": best,
                     "cumulative_steps": sum(r["steps"] for r in row_stages(runs, best)), "stages": row_stages(runs, best)}
            heads["learned"] = ((CONFIGS / "learned.yaml", learned, [("trainer.init_weights", start["weights"]),
                                                                     ("model.ablation", best)]), start)
        for prior in ("fastdepth", "learned"):
            if prior not in heads and read_chain(prior, runs) is not None:
                heads[prior] = (chain_job(prior, runs, chunk_steps), read_chain(prior, runs))
        if not heads:
            return
        run_parallel([job for job, _ in heads.values()], deadline, parallel=2)
        progressed = False
        for prior, (job, start) in heads.items():
            out = job[1]
            if not finished(out):
                continue
            progressed = True
            chain = chain_advance(prior, runs, out, start)
            res = evaluate(out / "weights.safetensors", prior, split, root, out / f"eval_{prior}.json")
            export(out / "weights.safetensors", prior, chain["row"], res, chain["stages"], split, force)
        if not progressed:
            return


def main(argv=None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    if args.train_one:
        return train_one(args.train_one, args.out, args.set, args.max_time_s, args.stage_budget_s)
    runs = Path(args.runs).resolve()
    SETTINGS["reserve_s"] = args.reserve_minutes * 60
    EXTRA_OVERRIDES.extend(tuple(kv.split("=", 1)) for kv in args.device_overrides.split(",") if "=" in kv)
    split = ds.load_split(args.split)
    root = split.data_root(REPO)
    if args.status:
        _status(runs)
        return 0
    if args.keep:
        print("kept in weights/campaign/:", ", ".join(keep_stages(runs)) or "nothing finished")
        return 0
    restored = restore_stages(runs)
    if restored:
        log(f"restored the kept stages {', '.join(restored)} from weights/campaign/")
    if not (root / "train_sequences.txt").is_file():
        ap.error(f"no training data under {root}: run python scripts/build_training_data.py first")
    os.chdir(REPO)
    if args.recard:
        for name in NAMES.values():
            if card_path(name).is_file():
                recard(name)
        return 0
    if args.export_experiment:
        return export_experiment([Path(d) for d in args.export_experiment], split, root, args.force_export)
    if args.tables:
        from monoprior.campaign.tables import write_docs

        print(write_docs(REPO, runs, split, root))
        return 0
    deadline = time.time() + args.hours * 3600
    run_parallel([(CONFIGS / "shared.yaml", runs / "shared", [], args.shared_minutes * 60)], deadline, parallel=1)
    if finished(runs / "shared"):
        run_parallel(row_jobs(runs), deadline, parallel=2)
    if all(finished(runs / r) for r in ROWS) and not (runs / "selected.json").is_file():
        _select_row_and_export(runs, split, root, args.force_export)
    if (runs / "selected.json").is_file():
        _continue_chains(runs, split, root, deadline, args.chunk_steps, args.force_export)
    log("campaign: done for this invocation (python scripts/campaign.py --status)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
