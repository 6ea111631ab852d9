"""The per-source validation tables of docs/ablation.md (and the README's), from what the training
campaign saved: every Table 6 row, the prior alone, the training-free geometric estimator and the
shipped weights, for both shipped priors. Written by ``python scripts/campaign.py --tables`` (into the
repository ``repo``); every evaluation is cached beside the weights it measured (keyed by the file's
SHA-256)."""

from __future__ import annotations

import sys
from pathlib import Path

from monoprior.evaluation.result_tables import VALIDATION_SETS as SOURCES
from monoprior.evaluation.tables import format_value as _fmt
from monoprior.evaluation.weights_registry import WEIGHTS_DIR
from monoprior.io.datasplit import DataSplit, load_split, resolve
from monoprior.training.datasplit import SPLIT_FILE

from .evaluation import NAMES, PRIOR_NAME, evaluate, run_summary

ROW_LABELS = {"shared": "shared stage (base, 128x96)", "base": "base (SimpleRecon)", "F": "+F", "FM": "+F,M",
              "FMV": "+F,M,V"}
ROW_ORDER = ("shared", "base", "F", "FM", "FMV")


def _cell(res: dict, src: str, key: str = "prediction") -> str:
    m = ((res or {}).get(src) or {}).get(key) or {}
    return f"{_fmt(m.get('abs_rel'))} / {_fmt(m.get('delta_125'), '{:.1f}')}"


def geometric_results(repo: Path, prior: str, split: DataSplit, root: Path, cache: Path) -> dict:
    return evaluate(None, prior, split, repo, root, cache, model="geometric", test=True)


def collect(repo: Path, runs: Path, split: DataSplit, root: Path) -> list[tuple[str, str, dict, str]]:
    """(label, prior, results, key) rows in table order."""
    rows: list[tuple[str, str, dict, str]] = []
    evals = {}
    for r in ("shared", "base", "F", "FM", "FMV"):
        w = runs / r / "weights.safetensors"
        if w.is_file():
            evals[r] = evaluate(w, "fastdepth", split, repo, root, runs / r / "eval_fastdepth.json", test=True)
    geo = geometric_results(repo, "fastdepth", split, root, runs / "geometric_fastdepth.eval.json")
    rows.append(("FastDepth prior alone", "fastdepth", geo, "prior"))  # its maps on the same keyframes
    rows.append(("geometric (plane sweep, FastDepth fills holes)", "fastdepth", geo, "prediction"))
    for r, e in evals.items():
        rows.append((ROW_LABELS[r], "fastdepth", e, "prediction"))
    for prior, name in (("fastdepth", NAMES["fastdepth"]), ("learned", NAMES["learned"])):
        w = WEIGHTS_DIR / f"{name}.safetensors"
        if w.is_file():
            res = evaluate(w, prior, split, repo, root, runs / f"shipped_{name}.eval.json", test=True)
            if prior == "learned":
                rows.append(("learned prior alone", "learned", res, "prior"))
                rows.append(("geometric (plane sweep, learned prior fills holes)", "learned",
                             geometric_results(repo, "learned", split, root, runs / "geometric_learned.eval.json"),
                             "prediction"))
            rows.append((f"shipped `{name}`", prior, res, "prediction"))
    return rows


FEW_FRAME = (("3dmatch", "3DMatch / SUN3D (5 frames)"),
             ("scannet_sample/scans_test/scene0707_00", "ScanNet scene0707_00 (3 frames)"),
             ("redwood_rgbd", "Redwood living room (5 frames)"))


def few_frame_results(repo: Path, runs: Path, model: str, prior: str, weights: Path | None) -> dict:
    """``monoprior run --frames all`` on each few-frame real set of ../shared/data (cached by the
    weights' SHA-256): {set: {"prediction": abs_rel, delta, "prior": ..., "frames": n}}."""
    import json
    import tempfile

    from monoprior.evaluation.weights_registry import file_sha256
    from monoprior.io.atomic import write_json_atomic
    from monoprior.pipeline import RunConfig, run_job

    key = f"{model}:{prior}:{file_sha256(weights) if weights else '-'}"
    cache = runs / "few_frame.eval.json"
    allc = json.loads(cache.read_text()) if cache.is_file() else {}
    if key in allc:
        return allc[key]
    split = load_split(repo / SPLIT_FILE)
    pw = str(resolve(repo, split.prior.weights)) if prior == "fastdepth" else PRIOR_NAME
    res = {}
    for rel_path, _ in FEW_FRAME:
        src = repo.parent / "shared" / "data" / rel_path
        if not src.is_dir():
            continue
        with tempfile.TemporaryDirectory() as tmp:
            run_job(RunConfig.from_options(str(src), tmp, weights=str(weights) if weights else None, model=model, prior=prior,
                                           prior_weights=pw, frames="all", threads=1, progress=False, report_frames=0,
                                           fuse=False))  # depth metrics only: no mesh
            m = json.loads((Path(tmp) / "metrics.json").read_text())
        res[rel_path] = {"frames": m["num_frames"],
                         **{k: {"abs_rel": m["depth"][k]["abs_rel"], "delta_125": m["depth"][k]["delta_125"]}
                            for k in ("prediction", "prior") if k in m["depth"]}}
    allc[key] = res
    write_json_atomic(cache, allc)
    return res


def few_frame_table(repo: Path, runs: Path) -> str:
    rows = []
    for prior in ("fastdepth", "learned"):
        name = NAMES[prior]
        w = WEIGHTS_DIR / f"{name}.safetensors"
        geo = few_frame_results(repo, runs, "geometric", prior, None)
        rows.append((f"{prior} prior alone", geo, "prior"))
        rows.append((f"geometric ({prior} fills holes)", geo, "prediction"))
        if w.is_file():
            rows.append((f"shipped `{name}`", few_frame_results(repo, runs, "mpf", prior, w), "prediction"))
    head = "| method | " + " | ".join(f"{t} AbsRel / δ<1.25 %" for _, t in FEW_FRAME) + " |"
    lines = [head, "|" + "---|" * (len(FEW_FRAME) + 1)]
    for label, res, key in rows:
        lines.append(f"| {label} | " + " | ".join(_cell(res, s, key) for s, _ in FEW_FRAME) + " |")
    return "\n".join(lines)


def depth_table(rows) -> str:
    from monoprior.evaluation.result_tables import depth_table as table, validation_row

    return table([validation_row(label, prior, key, res) for label, prior, res, key in rows])


def cost_volume_table(rows) -> str:
    """Table 7's Rank Percentile before / after the Fusion MLP, every scale, read as a cost (1 - RP)."""
    lines = ["| method | source | " + " | ".join(f"scale {i} before -> after" for i in (1, 2, 3)) + " |",
             "|---|---|---|---|---|"]
    for label, _prior, res, key in rows:
        if key != "prediction" or label.startswith("geometric"):  # no Fusion MLP; a ZNCC score (see the depth table)
            continue
        for src, title in SOURCES[:2]:
            cv = ((res or {}).get(src) or {}).get("cost_volume") or {}
            before, after = cv.get("before") or {}, cv.get("after") or {}
            if not before:
                continue
            cells = []
            for r in sorted(before, key=lambda r: -int(r.split("x")[0])):
                b = before[r].get("rank_percentile")
                a = (after.get(r) or {}).get("rank_percentile")
                cells.append(f"{r}: {_fmt(None if b is None else 1 - b)} -> {_fmt(None if a is None else 1 - a)}")
            lines.append(f"| {label} | {title} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def training_table(runs: Path) -> str:
    lines = ["| stage | row | input | batch | steps | tuples seen | train tuples | wall time | tuples/s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for d in sorted(p for p in runs.iterdir() if p.is_dir() and (p / "train_summary.json").is_file()):
        s = run_summary(d)
        steps, b = s.get("global_step"), s.get("batch_size")
        secs = s.get("seconds") or 0
        lines.append(f"| {d.name} | {s.get('ablation')} | {'x'.join(str(v) for v in s.get('image_size') or [])} | {b} | "
                     f"{steps} | {steps * b if steps and b else '–'} | {s.get('train_tuples')} | {secs / 60:.0f} min | "
                     f"{_fmt(steps * b / secs if steps and b and secs else None, '{:.2f}')} |")
    return "\n".join(lines)


def val_curve(runs: Path) -> str:
    """Validation loss / AbsRel logged during training (Lightning CSV), per stage."""
    import csv

    out = []
    for d in sorted(p for p in runs.iterdir() if (p / "logs" / "metrics.csv").is_file()):
        pts = []
        with open(d / "logs" / "metrics.csv") as f:
            for row in csv.DictReader(f):
                if row.get("val/abs_rel"):
                    pts.append((int(row["step"]) + 1, float(row["val/abs_rel"]), float(row.get("val/loss") or "nan")))
        if pts:
            out.append(f"| {d.name} | " + ", ".join(f"{s}: {a:.3f}" for s, a, _ in pts) + " |")
    if not out:
        return "(no validation logged)"
    return "| stage | validation AbsRel (val tuples, during training) at step |\n|---|---|\n" + "\n".join(out)


def write_docs(repo: Path, runs: Path, split: DataSplit, root: Path) -> str:
    """docs/ablation.md, results/validation.json and the README's generated tables of ``repo``."""
    from monoprior.io.atomic import write_json_atomic, write_text_atomic

    from monoprior.evaluation.result_tables import MissingResult, render_blocks, validation_row
    from monoprior.evaluation.results import load_results, save_result

    rows = collect(repo, runs, split, root)
    write_json_atomic(runs / "tables.json", [{"label": a, "prior": b, "key": k, "results": c} for a, b, c, k in rows])
    have = {a for a, _, _, _ in rows}
    missing = [f"Not in this table yet: the rows {', '.join(ROW_LABELS[r] for r in ROW_ORDER if ROW_LABELS[r] not in have)} "
               "(no weights of theirs under runs/campaign/ on the machine that wrote it)."] \
        if any(ROW_LABELS[r] not in have for r in ROW_ORDER) else []
    save_result(repo / "results", "validation",
                {"rows": [validation_row(a, b, k, c) for a, b, c, k in rows], "missing": missing,
                 "sets": {s: t for s, t in SOURCES}}, command="python scripts/campaign.py --tables")
    parts = [HEAD, "## Depth on the validation sources\n\n" + depth_table(rows),
             "## Cost volume before and after the Fusion MLP (Table 7, Rank Percentile as a cost)\n\n"
             + cost_volume_table(rows) + "\n\nDepth Margin and Quadfit MAE (docs/method.md §7) assume the score "
             "orientation (argmax = best) and are kept in `runs/campaign/*/eval_*.json`; for these cost-oriented "
             "volumes they are not meaningful, so they are not tabulated.",
             "## The few-frame real sets\n\n`monoprior run SET --frames all` on the real few-frame sets of "
             "../shared/data (every frame with a preceding source is predicted; published protocol). Their frames "
             "are also sources of the single-view training tuples (except 3DMatch, the test-only study room), so "
             "they are not unseen data, and with 2-4 predicted frames each they are anecdotes, not benchmarks.\n\n" + few_frame_table(repo, runs),
             "## Training (this machine, scripts/campaign.py)\n\n" + training_table(runs),
             "## Validation during training\n\n" + val_curve(runs)]
    notes = repo / "configs" / "campaign" / "notes.md"
    if notes.is_file():
        parts.append(notes.read_text(encoding="utf-8").strip())
    text = "\n\n".join(parts) + "\n"
    write_text_atomic(repo / "docs" / "ablation.md", text)
    readme = repo / "README.md"
    r = readme.read_text(encoding="utf-8")
    try:
        new = render_blocks(r, load_results(repo / "results"))  # the README's generated tables
    except MissingResult as e:
        print(f"README.md not rewritten: {e}", file=sys.stderr)
        return text
    if new != r:
        write_text_atomic(readme, new)
    return text


HEAD = """# Table 6 ablation and the shipped weights, on this machine's data

Generated by `python scripts/campaign.py --tables` from the saved runs (`runs/campaign/`) and the
shipped files; do not edit the numbers by hand (the findings at the end are hand-written).

**Protocol.** `monoprior run` on each validation sequence (`monoprior.pipeline.validation`: TUM
fr1_xyz and ICL-NUIM kt2 read natively from their validation tail's first frame, `--start`; the
synthetic rooms from data/synth_val), scored by the run's own protocol, as `monoprior evaluate`
scores its folder: the online keyframes, the millimetre maps as written, every native GT pixel
with 0.5 m < d < 10 m scored (a hole takes the nearest predicted value), no scaling, frame average
(SimpleRecon's protocol). Coverage is the measured share of valid GT pixels where the map has its
own value. TUM fr1_xyz and ICL-NUIM are split in time: their validation parts (last 30 % / 25 %) are never trained on, but they are the
same desk / room as their training parts, so they are not proof of generalisation. Rank Percentile:
the fused cost volume at 1/4 of the input against GT (0 = the GT plane scores best, 0.5 = chance,
1 = it scores worst), as docs/method.md §7 defines it (higher score = better hypothesis); in brackets the
same volume read as a cost (1 - RP, exact with ties counted half). Nothing in SimpleRecon's or MPF's
losses fixes the sign of the matching MLP's output (the decoder reads the volume as features), and
the trained networks here settled on the cost orientation: read the bracketed figure for them.

**Rows.** All Table 6 rows start from one shared stage (the base model from the ImageNet encoders,
trained at 128x96), then train the same own steps at 256x192 with the same data, seed and schedule;
the modules a row adds start as the identity (zero-initialised Fusion MLP and fusion-volume
projection), so the rows differ only in what the paper ablates. The geometric estimator is
training-free (`monoprior run --model geometric`, docs/geometric.md)."""
