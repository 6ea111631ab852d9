"""``monoprior train --config FILE [--resume CKPT] [--max-time T] [--SECTION.KEY VALUE ...]``."""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass, field
from typing import Annotated

from tyro import conf
from tyro.conf import arg

NAME = "train"
HELP = "train the MPF network (Lightning; resumable; every config option overridable)"
DESCRIPTION = (
    "Train MonoPrior-Fusion on posed sequences and/or synthetic data. The config file (JSON or YAML) "
    "has sections model, loss, data, optim, trainer; every option can be overridden on the command "
    "line as --SECTION.KEY VALUE (lists and mappings in YAML syntax, e.g. --data.sequences '[a, b]'). "
    "model.preset (lite, paper) and model.ablation (base, F, FM, FMV) pick the model section's starting "
    "point. On --resume the checkpoint's config is used; options that differ from it are printed, and "
    "options that change the run's maths are refused unless --override-checkpoint-config is given."
)

TREE = True  # the command line is generated from TrainCommand; --SECTION.KEY VALUE set TrainConfig fields


@dataclass
class TrainCommand:
    """``monoprior train``'s own options (the run's settings are TrainConfig's, given as --SECTION.KEY VALUE)."""

    config: Annotated[str | None, arg(metavar="FILE")] = None
    """JSON or YAML training config (configs/train_*.yaml)"""
    resume: Annotated[str | None, arg(metavar="CKPT")] = None
    """continue a run from its checkpoint (e.g. OUT/checkpoints/last.ckpt)"""
    max_time: Annotated[str | None, arg(metavar="T")] = None
    """wall-clock budget, seconds or HH:MM:SS; checkpoints and stops cleanly"""
    override_checkpoint_config: bool = False
    """on --resume, apply options that differ from the checkpoint's config (each is printed)"""
    print_config: bool = False
    """print the resolved config (YAML) and exit"""
    quiet: bool = False
    """no progress bar or summary"""
    overrides: conf.Suppress[list] = field(default_factory=list)  # the --SECTION.KEY VALUE pairs, in order


def parse_duration(text: str) -> float:
    """Seconds from ``SS``, ``MM:SS``, ``HH:MM:SS`` or ``DD:HH:MM:SS`` (fractions allowed in seconds)."""
    from monoprior.io.errors import InputError

    t = str(text).strip()
    if not re.fullmatch(r"\d+(\.\d*)?(:\d+(\.\d*)?){0,3}", t):
        raise InputError(None, f"--max-time {text!r}: expected seconds or [DD:]HH:MM:SS")
    parts = [float(p) for p in t.split(":")]
    mult = [1, 60, 3600, 86400]
    return float(sum(v * mult[i] for i, v in enumerate(reversed(parts))))


def dotted_overrides(words: list[str]) -> list[tuple[str, str]]:
    """``--SECTION.KEY VALUE`` / ``--SECTION.KEY=VALUE`` pairs (InputError for anything else); the keys
    are checked against TrainConfig when applied."""
    from monoprior.io.errors import InputError

    out, i = [], 0
    while i < len(words):
        w = words[i]
        if not (w.startswith("--") and "." in w.split("=", 1)[0]):
            raise InputError(None, f"unrecognised argument {w!r} (options: monoprior train --help; config keys: "
                             "--SECTION.KEY VALUE, --print-config lists them)")
        key, eq, val = w[2:].partition("=")
        if not eq:
            if i + 1 >= len(words):
                raise InputError(None, f"--{key} needs a value")
            val, i = words[i + 1], i + 1
        out.append((key, val))
        i += 1
    return out


def parse_argv(argv: list[str]) -> TrainCommand:
    import dataclasses

    import tyro

    from monoprior.training.config import TrainConfig, all_keys

    sections: dict[str, list[str]] = {}
    for key in all_keys(TrainConfig()):
        head, _, leaf = key.partition(".")
        sections.setdefault(head, []).append(leaf)
    keys = " ".join(f"[{head}] " + ", ".join(leaves) + "." for head, leaves in sections.items())
    epilog = ("Config overrides: any TrainConfig key as --SECTION.KEY VALUE, e.g. --model.num_depth_planes 32 "
              "--optim.lr 2e-4 --trainer.out_dir runs/x (--print-config shows every value). The keys: " + keys)
    cmd, rest = tyro.cli(TrainCommand, args=list(argv), prog="monoprior train", description=DESCRIPTION + " " + epilog,
                         return_unknown_args=True)
    return dataclasses.replace(cmd, overrides=dotted_overrides(list(rest)))


def resolve_config(args):
    """The config of the run: file (or checkpoint) + overrides, with the resume checks."""
    from monoprior.io.errors import InputError
    from monoprior.model import config_differences as model_differences
    from monoprior.training.config import (
        RESUME_SAFE_FIELDS,
        apply_overrides,
        config_differences,
        load_config_file,
        train_config_from_dict,
    )
    from monoprior.training.run import checkpoint_config

    overrides = list(args.overrides)
    if args.max_time is not None:
        overrides.append(("trainer.max_time_s", str(parse_duration(args.max_time))))
    if args.resume:
        ck = train_config_from_dict(checkpoint_config(args.resume))
        base = train_config_from_dict(load_config_file(args.config)) if args.config else ck
        cfg = apply_overrides(base, overrides)
        diffs = config_differences(ck, cfg)
        arch = model_differences(ck.model, cfg.model)
        if arch:
            raise InputError(args.resume, "the model architecture differs from the checkpoint's ("
                             + "; ".join(f"model.{k}: {a!r} -> {b!r}" for k, (a, b) in arch.items())
                             + "); its weights cannot be resumed into it")
        unsafe = {k: v for k, v in diffs.items() if k not in RESUME_SAFE_FIELDS}
        if unsafe and not args.override_checkpoint_config:
            raise InputError(args.resume, "options differ from the checkpoint's config: "
                             + "; ".join(f"{k}: checkpoint {a!r}, given {b!r}" for k, (a, b) in unsafe.items())
                             + ". Drop them to resume exactly, or pass --override-checkpoint-config to apply them")
        for k, (a, b) in diffs.items():
            print(f"resume: overriding {k}: checkpoint {a!r} -> {b!r}", file=sys.stderr)
        return cfg
    base = train_config_from_dict(load_config_file(args.config)) if args.config else train_config_from_dict({})
    return apply_overrides(base, overrides)


def main(argv: list[str]) -> int:
    from monoprior.training.config import train_config_to_dict

    args = parse_argv(argv)
    cfg = resolve_config(args)
    if args.print_config:
        import yaml

        print(yaml.safe_dump(train_config_to_dict(cfg), sort_keys=False), end="")
        return 0
    from monoprior.pipeline.workers import tune_allocator
    from monoprior.training.run import fit

    tune_allocator()  # as run does (README "Running on your own data")
    res = fit(cfg, resume=args.resume, quiet=args.quiet)
    if not args.quiet and res.rank == 0:
        state = "stopped by the time budget" if res.stopped_early else "finished"
        print(f"{state} at step {res.global_step} ({res.batches_seen} batches, {res.nonfinite_steps} non-finite steps "
              f"skipped) in {res.seconds:.1f} s; checkpoint {res.last_checkpoint}; weights {res.weights}")
        if res.stopped_early and res.last_checkpoint:
            print(f"continue with: monoprior train --resume {res.last_checkpoint}")
    return 0
