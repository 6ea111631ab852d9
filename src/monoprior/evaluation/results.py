"""Result files: every figure the README quotes is read from a JSON file under ``results/`` that a
named command wrote (a benchmark's ``--save``, the campaign's ``--tables``, ``scripts/mesh_val.py``).

A result file is ``{"name", "command", "machine", "date", "data"}``: ``command`` is the command line
that wrote it (re-run it to regenerate the file), ``machine`` what ``lscpu`` / ``nproc`` / torch
say about where it ran (timings only compare within one file), ``data`` the figures.
:func:`save_result` writes one atomically; :func:`load_results` reads a folder of them.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path

RESULTS_DIRNAME = "results"


def machine_info() -> dict:
    """CPU model, core count, load and library versions of this machine (for a result file)."""
    model = platform.processor() or platform.machine()
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                model = line.split(":", 1)[1].strip()
                break
    except (OSError, subprocess.SubprocessError):
        pass
    info = {"cpu": model, "cores": os.cpu_count(), "python": platform.python_version()}
    try:
        info["load_1min"] = round(os.getloadavg()[0], 2)
    except OSError:
        pass
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
    except ImportError:
        pass
    return info


def command_line(argv: list[str] | None = None) -> str:
    """The command that is running, as a user would type it (``python benchmarks/x.py --a b``)."""
    argv = list(sys.argv if argv is None else argv)
    if argv and argv[0].endswith(".py"):
        try:
            argv[0] = os.path.relpath(argv[0])
        except ValueError:
            pass
        argv = ["python", *argv]
    elif argv and Path(argv[0]).name in ("monoprior", "__main__.py"):
        argv[0] = "monoprior"
    return " ".join(shlex.quote(a) for a in argv)


def save_result(path: str | Path, name: str, data, command: str | None = None) -> Path:
    """Write ``data`` (made :func:`plain`) as the result file ``path`` (a folder: ``path/name.json``), atomically."""
    from monoprior.io.atomic import write_json_atomic

    p = Path(path)
    if p.suffix != ".json":
        p = p / f"{name}.json"
    p.parent.mkdir(parents=True, exist_ok=True)
    payload = {"name": name, "command": command or command_line(),
               "machine": machine_info(), "date": _dt.date.today().isoformat(), "data": plain(data)}
    write_json_atomic(p, payload)
    return p


def plain(obj):
    """``obj`` as plain JSON: tuples to lists, paths to strings, numpy scalars to numbers, NaN / inf to None."""
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if hasattr(obj, "tolist") and callable(obj.tolist):  # numpy / torch scalars and arrays
        return plain(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def load_results(folder: str | Path) -> dict[str, dict]:
    """``{name: result}`` of every ``*.json`` result file in ``folder``."""
    out = {}
    for p in sorted(Path(folder).glob("*.json")):
        try:
            r = json.loads(p.read_text())
        except ValueError as e:
            raise ValueError(f"{p}: not a JSON result file ({e})") from None
        if not isinstance(r, dict) or "data" not in r:
            raise ValueError(f"{p}: not a result file (no 'data')")
        out[r.get("name", p.stem)] = r
    return out


__all__ = ["RESULTS_DIRNAME", "command_line", "load_results", "machine_info", "plain", "save_result"]
