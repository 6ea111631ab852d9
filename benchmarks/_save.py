"""``--save [DIR]`` of the benchmarks: also write the printed figures as a result file ``DIR/<name>.json``
(and :func:`add_sequence_options` / :func:`sequence_or_sample`, the options and default sequence of those that
run ``monoprior run`` or the adaptation).

Shared by every ``benchmarks/bench_*.py`` (``from _save import add_save_option, save_benchmark``:
a script's own folder is on ``sys.path`` when it runs as ``python benchmarks/bench_x.py``). Only the
standard library at import time, so a script still sets its thread variables before torch and numpy
load; :func:`save_benchmark` imports :mod:`monoprior.evaluation.results` when it writes.
A result file holds ``{"name", "command", "machine", "date", "data"}``; ``data`` is
``{"settings": <the script's options>, **figures}``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

RESULTS_DIR = Path(__file__).resolve().parents[1] / "results"


def add_sequence_options(parser: argparse.ArgumentParser) -> None:
    """``--sequence`` (default: the built-in sample, :func:`sequence_or_sample`), ``--max-frames`` (60) and
    ``--threads`` (1): the options of the benchmarks that time ``monoprior run`` or the adaptation on one sequence."""
    parser.add_argument("--sequence", default=None, help="sequence to run (default: the built-in synthetic sample)")
    parser.add_argument("--max-frames", type=int, default=60)
    parser.add_argument("--threads", type=int, default=1)


def sequence_or_sample(sequence: str | None, folder: str | Path) -> str:
    """``sequence``, or the built-in synthetic sample rendered into ``folder``/sample (not timed by the
    caller): the default sequence of the benchmarks that run ``monoprior run`` or the adaptation."""
    if sequence is not None:
        return str(sequence)
    from monoprior.synthetic import sample

    out = str(Path(folder) / "sample")
    sample(out)
    return out


def add_save_option(parser: argparse.ArgumentParser, name: str) -> None:
    """Add ``--save [DIR]`` (DIR default: ``results/`` at the repository root) writing ``DIR/<name>.json``."""
    parser.add_argument("--save", nargs="?", type=Path, const=RESULTS_DIR, default=None, metavar="DIR",
                        help=f"also write the figures as the result file DIR/{name}.json (DIR default: results/ at the "
                             "repository root)")
    parser.set_defaults(_result_name=name)


def settings_of(args: argparse.Namespace, drop=()) -> dict:
    """The script's options (all of them but ``--save`` and ``drop``) for the result file."""
    skip = {"save", "_result_name", *drop}
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k not in skip}


def save_benchmark(args: argparse.Namespace, data: dict, drop=()) -> Path | None:
    """With ``--save``: write ``{"settings": ..., **data}`` as ``args.save/<name>.json`` and name it on stderr
    (stdout stays the script's table or JSON line)."""
    if getattr(args, "save", None) is None:
        return None
    from monoprior.evaluation.results import save_result

    p = save_result(args.save, args._result_name, {"settings": settings_of(args, drop), **data})
    print(f"result file: {p}", file=sys.stderr, flush=True)
    return p
