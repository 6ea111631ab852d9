"""Command lines generated from the typed config trees (tyro): one parser per tree, ``--config FILE``
(JSON / YAML, or a run's ``OUT/run.json``) giving the defaults that the command line then overrides,
and the old spellings of a few options rewritten to the tree's names before parsing.

Why tyro: measured on this machine for a 30-field tree (import + parse), argparse 0.03 s, tyro 0.09-0.11 s,
jsonargparse 0.17-0.19 s; tyro builds the parser from dataclasses, their attribute docstrings and
``Annotated`` aliases alone (jsonargparse adds its own nesting syntax), groups ``--help`` by section,
and names the field in a type error. A run or an import of torch dwarfs either
(``benchmarks/bench_cli_startup.py``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence


def config_file_argument(argv: Sequence[str]) -> tuple[str | None, list[str]]:
    """``(the value of --config, argv without it)``."""
    argv = list(argv)
    for i, a in enumerate(argv):
        if a == "--config" and i + 1 < len(argv):
            return argv[i + 1], argv[:i] + argv[i + 2:]
        if a.startswith("--config="):
            return a.split("=", 1)[1], argv[:i] + argv[i + 1:]
    return None, argv


def rewrite(argv: Sequence[str], renames: dict[str, tuple[str, ...]], optional_values: dict[str, str]) -> list[str]:
    """Old spellings -> the tree's: each ``renames`` key is replaced by its tokens (``--fuse-geometric`` ->
    ``--mesh-from both``); an option of ``optional_values`` given without a value gets that value."""
    out: list[str] = []
    argv = list(argv)
    for i, a in enumerate(argv):
        name, eq, val = a.partition("=")
        if name in renames:
            out += list(renames[name]) + ([val] if eq else [])
            continue
        out.append(a)
        if a in optional_values and (i + 1 == len(argv) or argv[i + 1].startswith("--")):
            out.append(optional_values[a])
    return out


def parse(cls, argv: Sequence[str], prog: str, description: str, default=None,
          check: Callable | None = None):
    """The ``cls`` tree from the command line (tyro), starting from ``default``; ``check(tree)`` then
    raises for values that no type rules out (its message printed as ``error: ...``, exit 2)."""
    import tyro

    cfg = tyro.cli(cls, args=list(argv), prog=prog, description=description, default=default)
    if check is not None:
        check(cfg)
    return cfg


def check_tree(cfg) -> None:
    """:func:`monoprior.config.validate` of a parsed tree, its ConfigError as an InputError naming the
    option as the command line spells it (:func:`monoprior.config.option_flag`)."""
    from monoprior.config import ConfigError, option_flag, validate
    from monoprior.io.errors import InputError

    try:
        validate(cfg)
    except ConfigError as e:
        raise InputError(None, f"{option_flag(type(cfg), e.key)}: {e.problem}" if e.key else e.problem) from None
