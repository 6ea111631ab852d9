"""Validation of MPF weights, the geometric estimator or a prior on the validation sets of a data
split (``configs/data_split.json``), by the path of ``monoprior run`` and its protocol.

One evaluation path for the campaign's tables and the product: each validation sequence is run
with :func:`~monoprior.pipeline.job.run_job` (online keyframes, the prior and the model as the run
builds them, fusion off unless asked) into a folder, and scored by the run's own
:class:`~monoprior.evaluation.protocol.FrameEvaluator` (its ``metrics.json``): the millimetre maps as
written, every valid GT pixel (holes filled by the nearest value), measured coverage. ``monoprior
evaluate`` on the same folder gives the same figures.

The sets (:func:`validation_sets`): ``evaluation.sets`` of the split. A folder that is a temporal
split's validation tail (``temporal``: ICL-NUIM kt2, TUM fr1_xyz) is evaluated on the
**native** sequence (``source``) from the tail's first frame, ``n - round(n * val_tail_fraction)``
over the ``n`` posed frames the reader returns (the reader's ``start``), so the GT is the native
640x480 depth; any other entry (``synth_val/*``) names dvmvs folders under the data root, each
evaluated whole. A set with no folder on this machine is left out and named in the notes.

A prior alone is the ``prior`` row of any evaluation with that prior (the prior's maps on the same
keyframes, written beside the prediction).
"""

from __future__ import annotations

import dataclasses
import glob
import json
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from monoprior.io.datasplit import TEST_SETS_FILE, refuse_test_folders, test_set_folders

ROWS = ("prediction", "prior")


@dataclass(frozen=True)
class ValSequence:
    """One sequence of a validation set, as ``monoprior run`` reads it."""

    sequence: Path
    format: str | None = None
    start: int = 0  # the reader's start: the first validation frame among the posed frames
    frames: int | None = None  # posed frames from ``start`` on (None: not counted)
    # further reader options of ``monoprior run`` (name, value): ("crop", "x,y,w,h"), ("pose_noise", "m,deg"), ...
    options: tuple = ()

    @property
    def reader_options(self) -> dict:
        return {**({"start": int(self.start)} if self.start else {}), **dict(self.options)}

    def command(self) -> str:
        """The ``monoprior run`` arguments that read this sequence."""
        return (f"{self.sequence}" + (f" --format {self.format}" if self.format else "") + (f" --start {self.start}" if self.start else "")
                + "".join(f" --{k.replace('_', '-')} {v}" for k, v in self.options))


@dataclass
class ValidationSets:
    sets: dict[str, list[ValSequence]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)  # sets left out, and why


def _resolve(repo: Path, p: str | Path) -> Path:
    p = Path(p)
    return (p if p.is_absolute() else (repo / p)).resolve()


def _count_posed(source: Path) -> int:
    from monoprior.io.readers import read_sequence

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return len(read_sequence(source))


def posed_frames(vs: ValSequence) -> int:
    """The posed frames ``monoprior run`` reads of ``vs``: its ``frames``, else all from its ``start``."""
    return int(vs.frames) if vs.frames is not None else max(_count_posed(vs.sequence) - int(vs.start), 0)


def test_set_names(repo: str | Path) -> set[str]:
    """The test sets' names (``configs/test_sets.json``), whether or not their folders are here: what a
    tool that chooses settings must skip."""
    return set(test_set_folders(repo))


def load_test_sets(repo: str | Path, path: str | Path | None = None) -> ValidationSets:
    """The test sets (``configs/test_sets.json``, or ``path``): sequence folders relative to ``repo``,
    each read natively. Test only: a table's own column, never a training source or a selection; the
    data split (:func:`validation_sets`) does not name them."""
    repo = Path(repo)
    out = ValidationSets()
    folders = test_set_folders(repo, path)
    if not folders:
        out.notes.append(f"no test sets: {_resolve(repo, path if path is not None else TEST_SETS_FILE)} not found")
        return out
    for name, srcs in folders.items():
        seqs = []
        for src in srcs:
            if src.is_dir():
                seqs.append(ValSequence(src, None, 0, None))
            else:
                out.notes.append(f"{name}: {src} not found, left out")
        if seqs:
            out.sets[name] = seqs
    return out


def validation_sets(split, repo: str | Path, data_root: str | Path | None = None,
                    only: list[str] | None = None, perturbed: bool = True, native: bool = True) -> ValidationSets:
    """The split's (a :class:`monoprior.io.datasplit.DataSplit`) ``evaluation.sets`` as sequences to run
    (module docstring). Relative paths are the split's: ``source`` under ``repo``, data folders under
    ``data_root`` (default: the split's ``root`` under ``repo``). ``only``: these set names. The test sets
    are not the split's: :func:`load_test_sets`. ``perturbed``: also the split's copies of sets read with pose
    error (``evaluation.perturbed``, :class:`monoprior.io.datasplit.PerturbedSet`). ``native``: also the
    split's real held-out sequences (``evaluation.native``: folders relative to ``repo``, each read whole by
    its own reader). A set that names a test set's folder (``configs/test_sets.json`` under ``repo``) is an
    InputError: test sets are never selected on."""
    repo = Path(repo)
    root = _resolve(repo, data_root if data_root is not None else split.root)
    tails = split.tails()
    out = ValidationSets()
    copies = {n: p for n, p in (split.evaluation.perturbed.items() if perturbed else ()) if only is None or n in only}
    bases = {p.base for p in copies.values()}  # read once, for themselves and for their perturbed copies
    for name, entries in split.evaluation.sets.items():
        if only is not None and name not in only and name not in bases:
            continue
        seqs: list[ValSequence] = []
        for e in entries:
            if e in tails:
                src = _resolve(repo, tails[e].source)
                if not src.is_dir():
                    out.notes.append(f"{name}: {src} not found, left out")
                    continue
                n = _count_posed(src)
                start = tails[e].val_start(n)
                seqs.append(ValSequence(src, None, start, n - start))
            else:
                pat = str(root / e)
                found = [Path(h) for h in sorted(glob.glob(pat))] if any(c in e for c in "*?[") else [Path(pat)]
                found = [f for f in found if f.is_dir()]
                if not found:
                    out.notes.append(f"{name}: no folder {pat} (build it with scripts/build_training_data.py), left out")
                seqs.extend(ValSequence(f, "dvmvs") for f in found)
        if seqs:
            out.sets[name] = seqs
    for name, folders in (split.evaluation.native.items() if native else ()):
        if only is not None and name not in only:
            continue
        found = [_resolve(repo, f) for f in folders]
        out.notes += [f"{name}: {f} not found, left out" for f in found if not f.is_dir()]
        if any(f.is_dir() for f in found):
            out.sets[name] = [ValSequence(f) for f in found if f.is_dir()]
    for name, p in copies.items():  # copies read with pose error (--pose-noise)
        if not out.sets.get(p.base):
            out.notes.append(f"{name}: its set {p.base} is not here, left out")
            continue
        out.sets[name] = with_reader_option(out.sets[p.base], "pose_noise", p.pose_noise)
    if only is not None:  # a base read only for its copies
        out.sets = {k: v for k, v in out.sets.items() if k in only}
    # selection and gating read these sets: a test set's folder among them is an InputError naming it
    refuse_test_folders([v.sequence for seqs in out.sets.values() for v in seqs], "validation data (selected on)", repo)
    return out


def with_reader_option(seqs: list[ValSequence], name: str, value) -> list[ValSequence]:
    """The sequences read with one more reader option (e.g. ``("pose_noise", "T,R")``)."""
    return [dataclasses.replace(v, options=(*v.options, (name, value))) for v in seqs]


@dataclass
class Estimator:
    """What is evaluated: the RunConfig fields that choose the model and the prior."""

    weights: str | None = None  # .safetensors or a registered name ("mpf" only)
    model: str = "mpf"  # or "geometric"
    prior: str | None = None
    prior_weights: str | None = None
    model_config: object = None  # RunConfig.model_config (None: its default); e.g. a HybridConfig
    geometric: dict | None = None  # --estimator.geometric.* overrides ({field: value}; None: the defaults)
    filter: bool = False  # score the consistency-filtered depth (--filter) as well: the "filtered" row
    adapt: bool = False  # test-time adaptation first, by run's default rule (evaluate() needs its ``configure`` hook)
    # keyframes averaged into each one (run's --view-window): 0 each keyframe's own depth (what the campaign's
    # selection has always scored), None the run's default averaging
    view_window: int | None = 0
    view_space: str | None = None  # run's --view-space (None: its default)
    size: str | None = None  # run's --size (None: its default, auto)
    flip: bool = False  # run's --flip (test-time flip average; False is --no-flip, whatever run's default)
    smooth_poses: int | None = None  # run's --smooth-poses K (0: poses as read; None: its default, auto)
    smooth_causal: bool | None = None  # run's --smooth-causal (None: its default, fits around each pose)
    adapt_seed: int = 0  # run's --adapt-seed (the adaptation's tuple order)
    adapt_pseudo_far: float | None = None  # run's --adapt-pseudo-far (pseudo-labels inside that share of the sweep's planes)
    # run's --refine-poses (the poses bundle-adjusted against the images first); "auto": --refine-poses-auto; "off":
    # --no-refine-poses-auto (never refined, run's default before it refined jittering poses); False: run's default
    refine_poses: bool | str = False
    scaled_trigger: bool | None = None  # run's --scaled-jitter-trigger (True) / --no-scaled-jitter-trigger (False); None: its default
    refine_focal: bool = False  # run's --refine-focal (with refine_poses True: the focal lengths estimated in the same adjustment)

    def run_args(self) -> str:
        a = [f"--model {self.model}"] if self.model != "mpf" else []
        a += [f"--weights {self.weights}"] if self.weights else []
        a += [f"--prior {self.prior}"] if self.prior else []
        a += [f"--prior-weights {self.prior_weights}"] if self.prior_weights else []
        mode = getattr(self.model_config, "mode", None)
        # an adapted row with the default combination is run's default (blend where it cannot adapt): no --hybrid-mode
        a += [f"--hybrid-mode {mode}"] if mode and not (self.adapt and mode == type(self.model_config)().mode) else []
        if self.model_config is not None and dataclasses.is_dataclass(self.model_config):
            default = type(self.model_config)()
            a += [_flag("estimator.hybrid", f.name, getattr(self.model_config, f.name))
                  for f in dataclasses.fields(self.model_config)
                  if f.name != "mode" and getattr(self.model_config, f.name) != getattr(default, f.name)]
        a += [_flag("estimator.geometric", k, v) for k, v in (self.geometric or {}).items()]
        a += ["--filter"] if self.filter else []
        a += [] if self.adapt else ["--no-adapt"]
        a += [f"--view-window {self.view_window}"] if self.view_window is not None else []
        a += [f"--view-space {self.view_space}"] if self.view_space is not None else []
        a += [f"--size {self.size}"] if self.size is not None else []
        a += ["--flip"] if self.flip else [] if self.model == "geometric" else ["--no-flip"]  # run flips a network by default
        a += [f"--smooth-poses {self.smooth_poses}"] if self.smooth_poses is not None else []
        a += ["--smooth-causal"] if self.smooth_causal else []
        a += [f"--adapt-seed {self.adapt_seed}"] if self.adapt and self.adapt_seed else []
        a += [f"--adapt-pseudo-far {self.adapt_pseudo_far}"] if self.adapt and self.adapt_pseudo_far is not None else []
        a += {"auto": ["--refine-poses-auto"], "off": ["--no-refine-poses-auto"]}.get(self.refine_poses, ["--refine-poses"] if self.refine_poses else [])
        a += [] if self.scaled_trigger is None else ["--scaled-jitter-trigger" if self.scaled_trigger else "--no-scaled-jitter-trigger"]
        a += ["--refine-focal"] if self.refine_focal else []
        return " ".join(a)


def _flag(section: str, name: str, value) -> str:
    """The command-line option that sets ``section.name`` of the run's tree to ``value`` (its
    :func:`~monoprior.config.option_flag`; a bool as tyro's flag, ``--x.no-name`` for False)."""
    from monoprior.config import option_flag

    from .config import RunConfig

    flag = option_flag(RunConfig, f"{section}.{name}")
    if isinstance(value, bool):
        head, _, opt = flag.rpartition(".")
        return flag if value else f"{head}.no-{opt}"
    return f"{flag} {'none' if value is None else value}"


def default_network() -> dict:
    """``run``'s default network and prior (the shipped default weights), as :class:`Estimator` fields."""
    from monoprior.evaluation.weights_registry import resolve_run_defaults

    spec, prior, prior_weights, _ = resolve_run_defaults(None, None, None)
    return dict(weights=spec, prior=prior, prior_weights=str(prior_weights) if prior_weights else None)


def run_sequence(est: Estimator, vs: ValSequence, out: Path, device: str = "cpu", threads: int | None = 1,
                 cost_volume_metrics: bool = False, max_frames: int | None = None, fuse: bool = False, configure=None):
    """``monoprior run`` of one validation sequence into ``out``: ``(RunSummary, metrics.json dict)``.
    ``configure``: ``RunConfig -> RunConfig`` before the run (the CLI's default adaptation,
    ``monoprior.cli.cmd_run.adapt_or_skip``; required when ``est.adapt``)."""
    from .config import RunConfig
    from .job import run_job

    import dataclasses

    from .config import ReaderConfig

    reader = ReaderConfig.from_options(vs.format, vs.reader_options)
    if max_frames is not None:  # the caller's cap, else the sequence's own (a clip's --max-frames)
        reader = dataclasses.replace(reader, max_frames=max_frames)
    if est.smooth_poses is not None:
        reader = dataclasses.replace(reader, smooth_poses=int(est.smooth_poses))
    if est.smooth_causal is not None:
        reader = dataclasses.replace(reader, smooth_causal=bool(est.smooth_causal))
    cfg = RunConfig.from_options(str(vs.sequence), str(out), reader=reader, weights=est.weights, model=est.model,
                                 prior=est.prior, prior_weights=est.prior_weights, device=device, threads=threads,
                                 filter=est.filter, fuse=fuse, report_frames=0, progress=False,
                                 cost_volume_metrics=cost_volume_metrics, view_window=est.view_window,
                                 flip=est.flip, **({"size": est.size} if est.size is not None else {}),
                                 **({"view_space": est.view_space} if est.view_space is not None else {}))
    if est.model_config is not None:  # a HybridConfig
        cfg = dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator, hybrid=est.model_config))
    if est.geometric:
        cfg = dataclasses.replace(cfg, estimator=dataclasses.replace(
            cfg.estimator, geometric=dataclasses.replace(cfg.estimator.geometric, **est.geometric)))
    cfg = dataclasses.replace(cfg, adapt=dataclasses.replace(cfg.adapt, enabled=None if est.adapt else False,
                                                             seed=int(est.adapt_seed), pseudo_far=est.adapt_pseudo_far))
    if est.refine_poses:
        auto = est.refine_poses == "auto"
        cfg = dataclasses.replace(cfg, poses=dataclasses.replace(cfg.poses, refine=est.refine_poses is True, auto=auto))
    if est.scaled_trigger is not None:
        cfg = dataclasses.replace(cfg, poses=dataclasses.replace(cfg.poses, scaled_trigger=bool(est.scaled_trigger)))
    if est.refine_focal:
        cfg = dataclasses.replace(cfg, poses=dataclasses.replace(cfg.poses, refine_focal=True))
    if est.adapt:
        if configure is None:
            raise ValueError("an adapted estimator needs the configure hook that adapts (the CLI's adapt_or_skip)")
        cfg = configure(cfg)
    summary = run_job(cfg)
    mj = Path(out) / "metrics.json"
    metrics = json.loads(mj.read_text()) if mj.is_file() else {}
    return summary, metrics


def _weighted(rows: list[tuple[dict, int]]) -> dict:
    """Frame-weighted mean of per-sequence frame averages (= the frame average over the set)."""
    rows = [(r, n) for r, n in rows if r and n]
    if len(rows) == 1:
        return dict(rows[0][0])
    tot = sum(n for _, n in rows)
    keys = list(dict.fromkeys(k for r, _ in rows for k in r))
    out = {}
    for k in keys:
        vals = [(r[k], n) for r, n in rows if isinstance(r.get(k), (int, float))]
        if vals:
            out[k] = sum(v * n for v, n in vals) / sum(n for _, n in vals)
    return out if tot else {}


def _adaptation_summary(a) -> dict | None:
    """What one sequence's test-time adaptation did (``metrics.json`` ``adaptation``), for the tables."""
    if not isinstance(a, dict):
        return None
    if not a.get("ran"):
        return {"ran": False, "why": a.get("why")}
    return {"ran": True, "seconds": a.get("seconds"), "steps": a.get("steps"), "chosen_step": a.get("chosen_step"),
            "stop_reason": a.get("stop_reason"), "held_out_pseudo_l1_before": a.get("held_out_pseudo_l1_before"),
            "held_out_pseudo_l1_after": a.get("held_out_pseudo_l1_after"), "sha256": a.get("sha256"), "reused": a.get("reused")}


def set_row(runs: list[tuple[ValSequence, object, dict, list]], cost_volume: bool) -> dict:
    """One set's row from its sequences' ``(ValSequence, RunSummary, metrics, frames.json entries)``."""
    from monoprior.evaluation.depth import scale_spread
    from monoprior.evaluation.protocol import PROTOCOL, cost_volume_summary

    row: dict = {"sequences": [vs.command() for vs, *_ in runs], "protocol": PROTOCOL}
    for key in ROWS:
        parts = [((m.get("depth") or {}).get(key), len((m.get("per_frame") or {}).get(key) or [])) for _, _, m, _ in runs]
        merged = _weighted(parts)
        if merged:
            # the spread of the per-frame scale over the whole set (a median is no mean of medians)
            merged.update(scale_spread(f.get("scale_ratio") for _, _, m, _ in runs
                                       for f in ((m.get("per_frame") or {}).get(key) or []) if isinstance(f, dict)))
            row[key] = merged
    row["coverage"] = {k: row[k].get("coverage") for k in ROWS if k in row}  # % of valid-GT pixels, measured
    row["frames"] = sum(int(m.get("num_frames") or 0) for _, _, m, _ in runs)  # scored keyframes
    row["keyframes"] = sum(int(s.frames_predicted) for _, s, _, _ in runs)
    secs = sum(float(s.seconds) for _, s, _, _ in runs)
    row["seconds"] = round(secs, 2)
    row["seconds_per_keyframe"] = secs / max(row["keyframes"], 1)
    if any(isinstance(m.get("adaptation"), dict) for _, _, m, _ in runs):  # test-time adaptation before the runs
        row["adaptation"] = [_adaptation_summary(m.get("adaptation")) for _, _, m, _ in runs]
    row["gt_pixels_outside_prediction"] = sum(int(m.get("gt_pixels_outside_prediction") or 0) for _, _, m, _ in runs)
    if cost_volume:
        cvs = cost_volume_summary([e for *_, ents in runs for e in ents])
        if cvs is not None:
            row["cost_volume"] = cvs
    return row


def evaluate(est: Estimator, sets: ValidationSets | dict, out_root: str | Path | None = None, device: str = "cpu",
             threads: int | None = 1, cost_volume_metrics: bool = False, max_frames: int | None = None,
             log=None, configure=None) -> dict:
    """``{set: row}`` of ``est`` on ``sets`` (:func:`validation_sets`): per row ``prediction`` and
    ``prior`` (the protocol's frame averages: abs_rel, delta_125, ..., coverage), ``coverage``,
    ``frames`` (scored), ``keyframes``, ``seconds``, ``seconds_per_keyframe``, ``sequences`` (the
    ``monoprior run`` arguments), and ``cost_volume`` (Table 7) with ``cost_volume_metrics``. The run
    folders go under ``out_root`` (``<set>/<k>_<sequence name>``), else a temporary folder."""
    sets = sets.sets if isinstance(sets, ValidationSets) else sets
    tmp = None
    if out_root is None:
        tmp = tempfile.TemporaryDirectory(prefix="monoprior-validation-")
        out_root = tmp.name
    try:
        results = {}
        for name, seqs in sets.items():
            runs = []
            for k, vs in enumerate(seqs):
                out = Path(out_root) / name / f"{k}_{vs.sequence.name}"
                t = time.perf_counter()
                summary, metrics = run_sequence(est, vs, out, device, threads, cost_volume_metrics, max_frames, configure=configure)
                fj = out / "frames.json"
                ents = [e for e in json.loads(fj.read_text()).get("frames", []) if isinstance(e, dict)] if fj.is_file() else []
                runs.append((vs, summary, metrics, ents))
                if log is not None:
                    log(f"{name}: {vs.command()} {est.run_args()}: {summary.frames_predicted} keyframes in "
                        f"{time.perf_counter() - t:.0f} s")
            results[name] = set_row(runs, cost_volume_metrics)
        return results
    finally:
        if tmp is not None:
            tmp.cleanup()


def evaluate_test_sets(est: Estimator, sets: ValidationSets | dict, log_file: str | Path, **kwargs) -> dict:
    """:func:`evaluate` on test sets, what the runs print (their adaptation, keyframes, warnings) going to
    ``log_file`` instead of the console: a test sequence reaches whoever measures it as its table cells
    alone, so what it looks like cannot prompt a choice (configs/test_sets.json). Errors still raise."""
    import contextlib

    log_file = Path(log_file)
    log_file.parent.mkdir(parents=True, exist_ok=True)
    with open(log_file, "a", encoding="utf-8") as f, contextlib.redirect_stderr(f), contextlib.redirect_stdout(f):
        return evaluate(est, sets, **{**kwargs, "log": None})


__all__ = ["TEST_SETS_FILE", "Estimator", "ValSequence", "ValidationSets", "default_network", "evaluate", "evaluate_test_sets", "load_test_sets", "run_sequence", "set_row", "test_set_names", "with_reader_option",
           "validation_sets"]
