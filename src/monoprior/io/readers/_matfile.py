"""GMU Kitchens pose files (MATLAB ``.mat``) parsed in a child process.

SciPy's MATLAB reader can crash the interpreter on a corrupt file: a four-byte change in a valid
GMU ``*_reconstruct_info_frame_sort.mat`` makes ``scipy.io.loadmat`` (SciPy 1.17) read out of
bounds and die with SIGSEGV (found by tests/fuzz_atheris.py; reproducer in
tests/fuzz_corpus/files/gmu_loadmat_segfault.mat). A crash there would take ``monoprior run`` down
with no message, so the file is parsed by this module run as a script (``python -I _matfile.py
FILE``; it imports only numpy and scipy) and the frames come back as JSON. A crashed or failing
child is an :class:`~monoprior.io.errors.InputError` in the caller.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path


def _field(fr, name: str, pos: int, pos_short: int):
    if hasattr(fr, name):
        return getattr(fr, name)
    names = getattr(fr, "_fieldnames", None) or []
    idx = pos if len(names) >= 5 else pos_short
    return getattr(fr, names[idx])


def parse(path: str) -> dict:
    """``{"frames": [[image name, Rw2c 3x3 list, Tw2c 3 list], ...]}`` or ``{"error": message}``."""
    import numpy as np
    from scipy.io import loadmat

    try:
        m = loadmat(str(path), squeeze_me=True, struct_as_record=False)
    except Exception as e:  # noqa: BLE001 - scipy raises many types for corrupt files
        return {"error": f"cannot read MATLAB file ({type(e).__name__}: {' '.join(str(e).split())})"}
    if "frames" not in m:
        return {"error": "has no 'frames' struct array"}
    out = []
    for fr in np.atleast_1d(m["frames"]):
        try:
            R = np.asarray(_field(fr, "Rw2c", 2, 1), dtype=np.float64).reshape(3, 3)
            T = np.asarray(_field(fr, "Tw2c", 3, 2), dtype=np.float64).reshape(3)
            name = str(_field(fr, "imgName", 4, 3))
        except (AttributeError, IndexError, ValueError, TypeError) as e:
            return {"error": f"a frame entry lacks Rw2c/Tw2c/imgName ({type(e).__name__}: {' '.join(str(e).split())})"}
        out.append([Path(name).name, R.tolist(), T.tolist()])
    return {"frames": out}


def parse_isolated(path: str | Path, timeout: float = 300.0) -> dict:
    """:func:`parse` in a child interpreter; a crash or timeout becomes ``{"error": ...}``."""
    try:
        r = subprocess.run([sys.executable, "-I", str(Path(__file__).resolve()), str(path)],
                           capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"the MATLAB parser did not finish in {timeout:.0f} s (corrupt file?)"}
    if r.returncode < 0:
        return {"error": f"the MATLAB parser crashed (signal {-r.returncode}): the file is corrupt"}
    try:
        return json.loads(r.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        tail = " ".join((r.stderr or "").strip().splitlines()[-1:])
        return {"error": f"the MATLAB parser failed (exit {r.returncode}): {tail[:200]}"}


if __name__ == "__main__":
    print(json.dumps(parse(sys.argv[1])))
