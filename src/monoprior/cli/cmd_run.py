"""``monoprior run SEQUENCE --out DIR``: online depth, prior, TSDF mesh, metrics and an HTML report.

The options are the fields of :class:`monoprior.pipeline.config.RunConfig` (the command line is
generated from it: ``--help`` lists them by section); ``--config FILE`` gives the defaults, e.g. a
previous run's ``OUT/run.json``, which repeats that run.
"""

from __future__ import annotations

import sys

NAME = "run"
HELP = "predict depth online for a posed sequence, fuse a TSDF mesh, write metrics and a report"
DESCRIPTION = (
    "Process a posed RGB(-D) sequence one frame at a time: the DeepVideoMVS keyframe buffer "
    "selects keyframes (or every frame with --frames all) and their earlier source frames, the monocular "
    "prior and the estimator (by default the hybrid, after test-time adaptation) predict depth, each "
    "keyframe's depth is averaged with its agreeing neighbours' (--view-window), and the depths are fused "
    "into a TSDF mesh; --online is the causal single pass. Writes "
    "DIR/depth/<frame_id>.png and DIR/prior/<frame_id>.png (uint16 mm at the colour resolution, 0 = none; "
    "DIR/depth_single/: each keyframe's own depth before the averaging), "
    "DIR/frames.json, DIR/mesh.ply, DIR/report.html and, with GT depth, DIR/metrics.json. "
    "--resume skips frames whose outputs exist and gives the same files as an uninterrupted run. "
    "--config FILE (JSON or YAML of RunConfig fields, or a run's OUT/run.json) gives the defaults."
)
TREE = True  # the command line is generated from its config tree (cli.main hands it argv)


# old spellings of options, rewritten to the tree's names before parsing
RENAMES = {"--hybrid-mode": ("--estimator.hybrid.mode",), "--fuse-geometric": ("--mesh-from", "both"),
           # --online, the causal single pass: no adaptation, no averaging over later keyframes, and no pose
           # smoothing by default (its fit looks 3 frames ahead; --smooth-poses K after --online still smooths), and
           # one pass of the network (no flip average: live use; --flip after --online still flips)
           "--online": ("--adapt", "False", "--view-window", "0", "--smooth-poses", "0", "--flip", "False"),
           "--no-adapt": ("--adapt", "False"), "--no-flip": ("--flip", "False")}
# given bare: the sensor prior's default cell; --adapt: adapt whatever the tuples; --flip: always flip
OPTIONAL_VALUES = {"--sensor-holdout": "0.1", "--prior.sensor-holdout": "0.1", "--adapt": "True", "--flip": "True"}


def read_config_file(path: str) -> dict:
    """The RunConfig mapping of ``--config FILE``: a run's ``run.json`` (its ``config``), a file of
    RunConfig fields, or (the older form of ``--model geometric --config FILE.json``) a file of the plane
    sweep's GeometricConfig fields, read as the ``estimator.geometric`` section."""
    import dataclasses

    from monoprior.config import ConfigError, load_file
    from monoprior.io.errors import InputError
    from monoprior.model.geometric import GeometricConfig
    from monoprior.pipeline.config import RunConfig

    try:
        data = load_file(path)
    except ConfigError as e:
        raise InputError(path, e.problem) from None
    if isinstance(data.get("config"), dict) and "fingerprint" in data:  # OUT/run.json
        return data["config"]
    run_keys = {f.name for f in dataclasses.fields(RunConfig)}
    geo_keys = {f.name for f in dataclasses.fields(GeometricConfig)}
    if data and not set(data) & run_keys and set(data) <= geo_keys:
        return {"estimator": {"geometric": data}}
    return data


def config_from_argv(argv: list[str], prog: str = "monoprior run", description: str = DESCRIPTION):
    """The RunConfig of a command line: ``--config FILE`` (or a model preset name, the older
    ``--config lite``) gives the defaults, the options override them; checked (InputError naming the field)."""
    from monoprior.cli.tree import config_file_argument, parse, rewrite
    from monoprior.config import ConfigError, from_dict
    from monoprior.io.errors import InputError
    from monoprior.model import PRESETS
    from monoprior.pipeline.config import RunConfig

    given = [b for a, b in zip(argv, argv[1:]) if a == "--mesh-from"] + [a[12:] for a in argv if a.startswith("--mesh-from=")]
    if "--fuse-geometric" in argv and any(m != "both" for m in given):
        raise InputError(None, f"--fuse-geometric is --mesh-from both, not --mesh-from {given[0]}")
    path, argv = config_file_argument(rewrite(argv, RENAMES, OPTIONAL_VALUES))
    default = None
    if path in PRESETS:
        argv = [*argv, "--estimator.preset", path]
    elif path is not None:
        data = read_config_file(path)
        base = RunConfig(sequence=str(data.get("sequence", "")), out=str(data.get("out", "")))
        try:
            default = from_dict(RunConfig, data, base=base)
        except ConfigError as e:
            raise InputError(path, str(e)) from None
    return parse(RunConfig, argv, prog=prog, description=description, default=default, check=lambda cfg: cfg.check())


ADAPT_DIR = "adapt"  # OUT/adapt/: the adapted weights and their card (run --adapt)
# the hybrid's combination in a run without adaptation (the default combination, frame, is the adapted
# network's): blend, the lowest mean on held-out data, where run cannot adapt and with --no-adapt
# (scripts/fallback_check.py; result_tables.FALLBACK_ROW) and in the online pass (scripts/online_check.py)
FALLBACK_MODE = "blend"


def unadapted_combination(cfg, keep_mode: bool = False):
    """``(cfg, note)`` of a run that goes on without adaptation: a hybrid whose combination is the default
    one (frame, the adapted network's) and not asked for (``keep_mode``: :func:`hybrid_mode_given`)
    combines as :data:`FALLBACK_MODE` and ``note`` says so; otherwise ``cfg`` as it is and no note."""
    import dataclasses

    from monoprior.model.hybrid import HybridConfig

    hybrid = cfg.estimator.hybrid
    if cfg.model != "hybrid" or keep_mode or hybrid.mode != HybridConfig().mode or hybrid.mode == FALLBACK_MODE:
        return cfg, None
    estimator = dataclasses.replace(cfg.estimator, hybrid=dataclasses.replace(hybrid, mode=FALLBACK_MODE))
    return dataclasses.replace(cfg, estimator=estimator), (
        f"without adaptation the hybrid combines as {FALLBACK_MODE} (the best on held-out data without adaptation, "
        f"README; --hybrid-mode {hybrid.mode} keeps {hybrid.mode})")


def adapt_then_configure(cfg, min_tuples: int = 1, max_jitter_m: float | None = None,
                         min_unchecked_labelled: float | None = None):
    """``run --adapt``: adapt the run's weights to its sequence into OUT/adapt/ (reused or continued
    with --resume), then the run's config with the adapted weights, their prior and the figures."""
    import dataclasses
    from pathlib import Path

    from monoprior.cli.cmd_adapt import adapt_config, run_adaptation, summary_line

    acfg = adapt_config(cfg.adapt)
    out = Path(cfg.out) / ADAPT_DIR
    card = run_adaptation(cfg, acfg, out, resume=cfg.resume, progress=cfg.progress, min_tuples=min_tuples,
                          max_jitter_m=max_jitter_m, min_unchecked_labelled=min_unchecked_labelled)
    print(f"monoprior run: adaptation: {summary_line(card)}", file=sys.stderr)
    keep = ("base", "steps", "chosen_step", "stop_reason", "seconds", "budget_s", "seconds_preparing", "seconds_per_step",
            "resumed_from_step", "keyframes", "tuples", "stride", "training_tuples", "held_out_tuples", "pseudo_labels",
            "losses_before", "losses_after", "held_out_pseudo_l1_before", "held_out_pseudo_l1_after", "sha256", "reused")
    figures = {"ran": True, "weights": str(out / card["weights_file"]), **{k: card.get(k) for k in keep}}
    # the run that follows, as run.json records it: the adapted weights, no second adaptation
    return dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator, weights=str(out / card["weights_file"])),
                               prior=dataclasses.replace(cfg.prior, name=card["prior_name"], weights=card["prior_weights"]),
                               adapt=dataclasses.replace(cfg.adapt, enabled=False), adaptation=figures)


def hybrid_mode_given(argv: list[str]) -> bool:
    """Whether a ``run`` command line sets the hybrid's combination: ``--hybrid-mode`` /
    ``--estimator.hybrid.mode``, or ``--config FILE`` with ``estimator.hybrid.mode`` (a run's run.json
    records it). The parser takes no abbreviations, so these are its only spellings."""
    from monoprior.cli.tree import config_file_argument
    from monoprior.model import PRESETS

    flags = ("--hybrid-mode", "--estimator.hybrid.mode")
    if any(a in flags or a.startswith(tuple(f + "=" for f in flags)) for a in argv):
        return True
    path, _ = config_file_argument(argv)
    if path is None or path in PRESETS:
        return False
    hybrid = (read_config_file(path).get("estimator") or {}).get("hybrid") or {}
    return isinstance(hybrid, dict) and "mode" in hybrid


def adapt_or_skip(cfg, keep_mode: bool = False):
    """Adapt first (:func:`adapt_then_configure`). By default (``adapt.enabled`` None) a run with nothing to
    adapt (``--model geometric``, untrained weights, fewer keyframe tuples than the held-out check needs)
    or with metric poses that jitter above ``monoprior inspect``'s hint (the pseudo-labels would carry the
    pose error) goes on without, saying why, combined as :func:`unadapted_combination` says (``keep_mode``:
    the user gave ``--hybrid-mode``); ``--adapt`` adapts whatever the tuples and poses, or fails in one line."""
    import dataclasses

    from monoprior.cli.cmd_adapt import NothingToAdapt
    from monoprior.io.inspect import JITTER_HINT_M
    from monoprior.training.adapt import RUN_MIN_TUPLES

    if cfg.adapt.enabled:  # asked for: adapt, or fail in one line
        return adapt_then_configure(cfg)
    try:
        return adapt_then_configure(cfg, min_tuples=RUN_MIN_TUPLES, max_jitter_m=JITTER_HINT_M)
    except NothingToAdapt as e:
        cfg, note = unadapted_combination(cfg, keep_mode)
        why = e.problem + (f"; {note}" if note else "")
        print(f"monoprior run: no test-time adaptation: {why}", file=sys.stderr)
        return dataclasses.replace(cfg, adapt=dataclasses.replace(cfg.adapt, enabled=False),
                                   adaptation={"ran": False, "why": why})


def parse_argv(argv: list[str]):
    return config_from_argv(argv)


def configure_adaptation(cfg, argv: list[str]):
    """The config ``run`` goes on with: adapted (or not) by :func:`adapt_or_skip`; with ``--no-adapt`` /
    ``--online``, combined as :func:`unadapted_combination` says, and run.json's ``adaptation`` (the report)
    saying so unless the config already records one (a run.json given as ``--config``). A ``--hybrid-mode``
    in ``argv`` is kept."""
    import dataclasses

    keep_mode = hybrid_mode_given(argv)
    if cfg.adapt.enabled is not False:
        return adapt_or_skip(cfg, keep_mode=keep_mode)
    cfg, note = unadapted_combination(cfg, keep_mode)
    if note:
        print(f"monoprior run: {note}", file=sys.stderr)
    if cfg.adaptation is None:
        asked = next((f for f in ("--online", "--no-adapt") if f in argv), "adapt.enabled false")
        why = asked + (f"; {note}" if note else "")
        cfg = dataclasses.replace(cfg, adaptation={"ran": False, "why": why})
    return cfg


def main(argv: list[str]) -> int:
    from monoprior.cli.main import set_threads
    from monoprior.pipeline import run_job

    cfg = parse_argv(argv)
    set_threads(cfg.threads)
    cfg = configure_adaptation(cfg, argv)
    summary = run_job(cfg)
    if summary.note:
        print(f"monoprior run: {summary.note}")
    print(f"monoprior run: {summary.line()}")
    sys.stdout.flush()
    return 0
