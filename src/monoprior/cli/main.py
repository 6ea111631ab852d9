"""``monoprior`` entry point: one sub-command per module in this package.

Each command module defines ``NAME`` and ``HELP``, and either ``TREE = True`` with ``parse_argv(argv)`` (its
config) and ``main(argv) -> int``
(its command line generated from a typed config tree, :mod:`monoprior.cli.tree`) or
``add_arguments(parser)`` and ``run(args) -> int``. Bad input (:class:`~monoprior.io.errors.InputError`,
:class:`~monoprior.config.ConfigError`) prints one line ``error: ...`` and exits 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import warnings

COMMANDS = ["inspect", "synth", "run", "adapt", "evaluate", "benchmark", "train", "demo"]


def _load_commands():
    mods = []
    for name in COMMANDS:
        modname = f"monoprior.cli.cmd_{name}"
        try:
            mods.append(importlib.import_module(modname))
        except ModuleNotFoundError as e:
            if e.name != modname:
                raise
    return mods


def build_parser() -> argparse.ArgumentParser:
    from monoprior import __version__

    parser = argparse.ArgumentParser(prog="monoprior", description="MonoPrior-Fusion: metric depth and meshes from posed RGB video")
    parser.add_argument("--version", action="version", version=f"monoprior {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _load_commands():
        if getattr(mod, "TREE", False):  # parsed by its own generated parser (main() hands it argv)
            sub.add_parser(mod.NAME, help=mod.HELP, add_help=False)
            continue
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=getattr(mod, "DESCRIPTION", mod.HELP))
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def _tree_command(argv: list[str]):
    """The module of a tree-generated command named by ``argv[0]``, or None."""
    if not argv or argv[0] not in COMMANDS:
        return None
    mod = importlib.import_module(f"monoprior.cli.cmd_{argv[0]}")
    return mod if getattr(mod, "TREE", False) else None


def set_threads(threads: int | None) -> None:
    """A command's process settings: the torch CPU thread budget (``--threads``) and glibc's allocator
    (:func:`monoprior.pipeline.workers.prepare_process`)."""
    from monoprior.pipeline.workers import prepare_process

    prepare_process(threads)
    if threads:
        os.environ["OMP_NUM_THREADS"] = str(int(threads))


def _format_warning(message, category, filename, lineno, line=None):
    return f"warning: {message}\n"


def main(argv: list[str] | None = None) -> int:
    from monoprior.config import ConfigError
    from monoprior.io.errors import InputError

    warnings.formatwarning = _format_warning
    argv = list(sys.argv[1:] if argv is None else argv)
    tree = _tree_command(argv)
    if tree is not None:
        run = lambda: tree.main(argv[1:])  # noqa: E731
    else:
        parser = build_parser()
        args = parser.parse_args(argv)
        if not getattr(args, "_run", None):
            parser.print_help()
            return 2
        run = lambda: args._run(args)  # noqa: E731
    try:
        rc = run()
    except (InputError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `monoprior inspect --json | head`: the reader went away
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 0
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
