"""Posed-sequence readers: one module per layout, auto-detected, each selectable by name.

``read_sequence(path, format=None, **options) -> PosedSequence``; ``detect_format(path) -> str``;
``READERS`` maps a format name to its module (``NAME``, ``detect(path)``, ``read(path, opts)``).
Options are listed in :class:`~monoprior.io.readers._common.ReaderOptions`. docs/formats.md
describes every layout and its conventions.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..sequence import PosedSequence
from . import colmap, dvmvs, gmu, icl, manifest, nerfstudio, record3d, redwood, replica, scannet, sevenscenes, stray, tum
from ._common import ReaderOptions

# Detection order: the most specific layouts first (a manifest or transforms.json names itself;
# Record3D's metadata.json + rgb/ and Stray Scanner's odometry.csv are named files of their apps;
# ICL-NUIM is a TUM variant; dvmvs's poses.txt + K.txt is the most generic).
_ORDER = [manifest, nerfstudio, colmap, record3d, stray, icl, tum, gmu, scannet, replica, redwood, sevenscenes, dvmvs]
READERS = {m.NAME: m for m in _ORDER}
FORMATS = list(READERS)


def detect_format(path: str | Path, look_below: bool = True) -> str:
    """Name of the layout at ``path``; InputError when none matches (``look_below``: naming the folders
    up to two levels below it whose layout is detected, for a user who passed the folder above)."""
    p = Path(path)
    if not p.exists():
        raise InputError(p, "file or folder not found")
    name = _detect(p)
    if name is not None:
        return name
    below = _sequences_below(p) if look_below and p.is_dir() else []
    if below:
        raise InputError(p, "no sequence layout here, but below it: "
                         f"{', '.join(f'{q.relative_to(p).as_posix()} ({n})' for q, n in below)}; pass that folder")
    raise InputError(p, f"cannot tell the sequence layout (known formats: {', '.join(FORMATS)}); "
                     f"pass format=... (--format) or write a manifest (docs/formats.md)")


def _detect(p: Path) -> str | None:
    for m in _ORDER:
        try:
            if m.detect(p):
                return m.NAME
        except OSError:
            continue
    return None


def _sequences_below(p: Path, depth: int = 2, most: int = 3, budget: int = 64) -> list[tuple[Path, str]]:
    """Up to ``most`` folders at most ``depth`` levels below ``p`` (``budget`` folders looked at, in name
    order) whose layout is detected: where to point a user who passed the folder above a sequence."""
    found, frontier, seen = [], [p], 0
    for _ in range(depth):
        nxt = []
        for d in frontier:
            try:
                subs = sorted(q for q in d.iterdir() if q.is_dir() and not q.name.startswith("."))
            except OSError:
                continue
            for q in subs:
                if seen >= budget or len(found) >= most:
                    return found
                seen += 1
                name = _detect(q)
                if name is None:
                    nxt.append(q)
                else:
                    found.append((q, name))
        frontier = nxt
    return found


def read_sequence(path: str | Path, format: str | None = None, **options) -> PosedSequence:
    """Read a posed sequence lazily (no pixels are decoded except one depth map for the scale check).

    ``format``: one of :data:`FORMATS` (auto-detected when None). ``options``: see
    :class:`ReaderOptions` (``K=``, ``fx/fy/cx/cy``, ``scale=``, ``depth_scale=``, ``tolerance=``,
    ``stride=``, ``start=``, ``max_frames=``, ``sequence=``, ...).
    """
    p = Path(path)
    opts = ReaderOptions.from_kwargs(**options)
    if not p.exists():
        raise InputError(p, "file or folder not found")
    if format is None:
        format = detect_format(p)
    key = str(format).lower()
    if key not in READERS:
        raise InputError(None, f"unknown format {format!r}; known: {', '.join(FORMATS)}")
    try:
        seq = READERS[key].read(p, opts)
        if opts.crop is not None:
            from ..sequence import crop_sequence

            seq = crop_sequence(seq, opts.crop)
        if opts.focal_error is not None:
            from ..sequence import misstate_focal

            seq = misstate_focal(seq, opts.focal_error)
        if opts.pose_noise is not None:
            from ..sequence import perturb_poses

            seq = perturb_poses(seq, *opts.pose_noise)
        if opts.smooth_poses:
            from ..sequence import smooth_poses

            seq = smooth_poses(seq, opts.smooth_poses, causal=opts.smooth_causal)
        return seq
    except OSError as e:  # e.g. a file name from a list file that is too long, a permission error
        raise InputError(e.filename or p, f"cannot read ({e.strerror or type(e).__name__})") from None
    except RecursionError:
        raise InputError(p, "a file is nested too deeply to parse (corrupt or hostile JSON?)") from None
    except ValueError as e:
        if "null byte" not in str(e):
            raise
        raise InputError(p, "a file name read from the sequence contains a NUL byte") from None


__all__ = ["FORMATS", "READERS", "ReaderOptions", "detect_format", "read_sequence"]
