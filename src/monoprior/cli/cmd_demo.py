"""``monoprior demo [--out DIR]``: the built-in synthetic sample through the main job, offline.

Generates the built-in sample (:func:`monoprior.synthetic.sample`: 40 frames of a furnished room with
exact depth), runs :func:`monoprior.pipeline.run_job` on it with the self-contained default
weights shipped in the package (the MPF ``lite`` model trained with the project's own ``learned``
prior, whose weights ship too), and prints the depth metrics table and where the report and the
mesh are. Nothing outside the installed package is read; nothing is downloaded.
"""

from __future__ import annotations

import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from tyro.conf import arg

NAME = "demo"
HELP = "run the built-in synthetic sample end to end with the shipped default weights (offline)"
DESCRIPTION = (
    "Generate the built-in synthetic sample (40 frames, 160x120, exact GT depth), predict depth online "
    "with the shipped default MPF weights and the project's own 'learned' prior, fuse a TSDF mesh, and "
    "print the metrics of the prediction and of the prior alone. Writes DIR/sample/ (the sequence) and "
    "DIR/run/ (depth/, prior/, frames.json, metrics.json, mesh.ply, report.html). Offline; about a "
    "minute on a 2-core CPU."
)

# The demo's prior; its MPF weights and prior weights are the registry's default for it
# (weights_registry.resolve_run_defaults: the entry with default_for_prior "learned", shipped
# mpf-lite-learned + learned-prior-lite)
DEFAULT_PRIOR = "learned"

_COLUMNS = (("abs_diff", "AbsDiff (m)", "{:.4f}"), ("abs_rel", "AbsRel", "{:.4f}"), ("sq_rel", "SqRel", "{:.4f}"),
            ("rmse", "RMSE (m)", "{:.4f}"), ("delta_105", "δ<1.05 %", "{:.1f}"), ("delta_125", "δ<1.25 %", "{:.1f}"))


TREE = True  # the command line is generated from DemoCommand


@dataclass
class DemoCommand:
    """``monoprior demo``'s options."""

    out: Annotated[str, arg(metavar="DIR")] = "out/demo"
    """output folder"""
    weights: Annotated[str | None, arg(metavar="W")] = None
    """MPF weights: a registered name or a .safetensors file (default: the shipped default for the prior)"""
    prior: Annotated[str, arg(metavar="P")] = DEFAULT_PRIOR
    """monocular prior"""
    prior_weights: Annotated[str | None, arg(metavar="W")] = None
    """prior weights: a registered name or a path (default: those the default weights were trained with)"""
    device: str = "auto"
    """auto, cpu or cuda[:N]"""
    threads: int | None = None
    """torch CPU threads"""
    max_frames: int | None = None
    """use only the first N frames of the sample (quick checks)"""
    progress: bool = True
    """show a progress bar"""


def resolve_defaults(weights: str | None, prior: str | None, prior_weights: str | None):
    """(weights, prior, prior_weights) to run with: :func:`~monoprior.evaluation.weights_registry.resolve_run_defaults`
    (the one resolution of default weights, the same as ``monoprior run``'s). When no default is
    installed (a checkout without shipped weights) the weights stay None, with a warning: the run
    then uses an untrained model, and the printed metrics say so."""
    from monoprior.evaluation.weights_registry import resolve_run_defaults

    weights, prior, prior_weights, _ = resolve_run_defaults(weights, prior, prior_weights)
    if weights is None:
        warnings.warn(f"no default weights for the {prior!r} prior are installed (monoprior/weights/registry.json): "
                      "the demo runs an UNTRAINED model", stacklevel=2)
    return weights, prior, prior_weights


def metrics_table(metrics: dict | None) -> str:
    """Markdown table of the depth metrics of the prediction and of the prior alone."""
    if not metrics or not metrics.get("depth"):
        return "(no depth metrics: the sample has no GT depth?)"
    names = {"prediction": "MPF (prediction)", "prior": "prior alone"}
    lines = ["| | " + " | ".join(h for _, h, _ in _COLUMNS) + " |", "|---|" + "---|" * len(_COLUMNS)]
    for key, m in metrics["depth"].items():
        cells = []
        for k, _, f in _COLUMNS:
            v = m.get(k)
            cells.append("–" if v is None else f.format(v))
        lines.append(f"| {names.get(key, key)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def run_demo(out: str | Path, weights=None, prior=DEFAULT_PRIOR, prior_weights=None,
             device: str = "auto", threads: int | None = None, max_frames: int | None = None, progress: bool = True):
    """Generate the sample under ``out/sample`` and run the main job into ``out/run``; returns the
    :class:`~monoprior.pipeline.RunSummary`."""
    from monoprior.pipeline import RunConfig, run_job
    from monoprior.io.errors import InputError
    from monoprior.synthetic import sample, sample_config
    from monoprior.synthetic.generate import SAMPLE_SEED

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(out, "--out exists and is not a folder")
    sample_dir = out / "sample"
    stamp = sample_dir / "synth.json"
    want = sample_config()
    meta = {}
    if stamp.is_file():
        import json

        try:
            meta = json.loads(stamp.read_text())
        except ValueError:
            meta = {}
    if (meta.get("seed"), meta.get("frames"), meta.get("width"), meta.get("height")) != (
            SAMPLE_SEED, want.frames, want.width, want.height):
        sample(sample_dir)  # missing, stale or foreign: (re)generate (deterministic)
    weights, prior, prior_weights = resolve_defaults(weights, prior, prior_weights)
    cfg = RunConfig.from_options(str(sample_dir), str(out / "run"), format="dvmvs", model="mpf", weights=weights, prior=prior,
                                 prior_weights=prior_weights, device=device, threads=threads, max_frames=max_frames,
                                 progress=progress)
    return run_job(cfg)


def parse_argv(argv: list[str]) -> DemoCommand:
    from monoprior.cli.tree import parse

    return parse(DemoCommand, argv, prog="monoprior demo", description=DESCRIPTION)


def main(argv: list[str]) -> int:
    from monoprior.cli.main import set_threads

    args = parse_argv(argv)
    set_threads(args.threads)
    summary = run_demo(args.out, args.weights, args.prior, args.prior_weights, args.device, args.threads,
                       args.max_frames, progress=args.progress)
    out = Path(summary.out)
    print(f"monoprior demo: {summary.line()}")
    print()
    print("Depth on the built-in synthetic sample (SimpleRecon protocol, frame average):")
    print(metrics_table(summary.metrics))
    if summary.metrics and summary.metrics.get("mesh"):
        m = summary.metrics["mesh"].get("prediction", {})
        if m:
            f = m.get("fscore")
            print(f"\nMesh vs a mesh fused from GT depth: F-score {f:.3f}" if f is not None else "")
    if summary.untrained:
        print("\nWARNING: UNTRAINED weights: the numbers above are meaningless.")
    print()
    print(f"report: {out / 'report.html'}")
    if (out / "mesh.ply").is_file():
        print(f"mesh:   {out / 'mesh.ply'}")
    print(f"depth:  {out / 'depth'}/ (uint16 mm PNGs), metrics: {out / 'metrics.json'}")
    sys.stdout.flush()
    return 0
