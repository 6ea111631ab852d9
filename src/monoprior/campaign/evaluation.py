"""A weights file's validation figures, cached by its hash and the protocol (module doc of the package)."""

from __future__ import annotations

import datetime as _dt
import json
import time
from collections.abc import Callable
from pathlib import Path

from monoprior.evaluation.weights_registry import WEIGHTS_DIR
from monoprior.io.datasplit import DataSplit, resolve

NAMES = {"fastdepth": "mpf-lite-fastdepth", "learned": "mpf-lite-learned"}  # the shipped network for each prior
PRIOR_NAME = "learned-prior-lite"  # the shipped weights of the learned prior
# bump when monoprior.pipeline.validation, the run's protocol (evaluation/protocol.py) or the metrics change
# what they measure (cached evaluations are redone)
EVAL_PROTOCOL = ("3: monoprior run on the native validation sequences (pipeline.validation), the run's protocol: "
                 "written mm maps, every valid GT pixel, holes filled by the nearest value, coverage measured")
SCORE_SETS = ("tum_val", "icl_val", "synthetic_val")  # mean AbsRel over these (those present) ranks candidates


def now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def score(results: dict, key: str = "prediction") -> float | None:
    """Mean AbsRel over the validation sources present (lower is better); None if none."""
    vals = [results[s][key]["abs_rel"] for s in SCORE_SETS if s in results and results[s].get(key)
            and results[s][key].get("abs_rel") is not None]
    return float(sum(vals) / len(vals)) if vals else None


def run_summary(out_dir: Path) -> dict:
    """A training run folder's ``train_summary.json`` ({} before it has one)."""
    p = Path(out_dir) / "train_summary.json"
    return json.loads(p.read_text()) if p.is_file() else {}


def evaluate(weights: Path | None, prior: str, split: DataSplit, repo: Path, root: Path, cache: Path, model: str = "mpf",
             test: bool = False, test_file: Path | None = None, log: Callable[[str], None] = print) -> dict:
    """Validation results of ``weights`` (``model="geometric"``: the training-free estimator, no
    weights) with ``prior``, by :func:`monoprior.pipeline.validation.evaluate` (``monoprior run`` on
    each validation sequence, scored by the run's protocol; Table 7 metrics for the network); cached
    in ``cache`` by the file's SHA-256 and :data:`EVAL_PROTOCOL`. ``test=True`` (the tables only,
    never a selection or an export): the test sets too (``configs/test_sets.json`` under ``repo``, or
    ``test_file``; not the split's), cached beside them."""
    from monoprior.evaluation.weights_registry import file_sha256
    from monoprior.io.atomic import write_json_atomic
    from monoprior.pipeline.validation import Estimator, evaluate_test_sets, load_test_sets, validation_sets
    from monoprior.pipeline.validation import evaluate as validate

    repo = Path(repo)
    digest = file_sha256(weights) if weights is not None else f"model:{model}"
    pw = resolve(repo, split.prior.weights) if prior == "fastdepth" else WEIGHTS_DIR / f"{PRIOR_NAME}.safetensors"
    est = Estimator(weights=str(weights) if weights is not None else None, model=model, prior=prior, prior_weights=str(pw))
    d = json.loads(cache.read_text()) if cache.is_file() else {}
    if not (d.get("sha256") == digest and d.get("prior") == prior and d.get("protocol") == EVAL_PROTOCOL):
        sets = validation_sets(split, repo, root, perturbed=False, native=False)  # selection's sets: the exact-pose ones of the split's sources
        for note in sets.notes:
            log(note)
        t = time.time()
        res = validate(est, sets, threads=1, cost_volume_metrics=model == "mpf", log=log)
        w = Path(weights).resolve() if weights is not None else None
        d = {"sha256": digest, "prior": prior, "protocol": EVAL_PROTOCOL, "results": res, "seconds": round(time.time() - t, 1),
             "date": now_iso(), "model": model, "skipped_sets": sets.notes,
             "weights": (str(w.relative_to(repo.resolve())) if w.is_relative_to(repo.resolve()) else str(w)) if w else None}
        write_json_atomic(cache, d)
    if not test:
        return d["results"]
    if "test_results" not in d:
        tsets = load_test_sets(repo, test_file)
        for note in tsets.notes:
            log(note)
        log_file = cache.with_name(cache.stem + ".test_runs.log")  # what the test runs print: not the console
        d["test_results"] = evaluate_test_sets(est, tsets, log_file, threads=1, cost_volume_metrics=False) if tsets.sets else {}
        write_json_atomic(cache, d)
    return {**d["results"], **d["test_results"]}
