"""Redwood / Open3D RGB-D layout: ``color/NNNNN.jpg|png``, ``depth/NNNNN.png`` (uint16 mm), optional
``rgbd.match`` (``depth/X.png color/X.jpg`` pairs) and a ``.log`` trajectory: per frame a header line
``i j n`` then a 4x4 camera-to-world matrix (OpenCV axes); the block whose first header number is
``k`` belongs to the k-th frame in sorted order.

``trajectory.log`` is used when present, else the only ``*.log``; pick another with
``trajectory=NAME``. Intrinsics default to the PrimeSense default fx = fy = 525, cx = 319.5,
cy = 239.5 at 640x480 (what Open3D uses for these files); give ``K=`` for other cameras.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..paths import escapes
from ..sequence import FrameRecord, frame_id_from_path
from ._common import K_from, ReaderOptions, Skips, depth_scale, finish, list_images, numeric_rows, read_text, resolve_K

NAME = "redwood"
PRIMESENSE_K = K_from(525.0, 525.0, 319.5, 239.5)


def _logs(root: Path) -> list[Path]:
    return sorted(root.glob("*.log"))


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "color").is_dir() and (path / "depth").is_dir() and bool(_logs(path))


def read_log(path: Path) -> dict[int, np.ndarray]:
    """Redwood ``.log``: {frame index: 4x4}."""
    rows = numeric_rows(path)
    if len(rows) % 5:
        raise InputError(path, f"has {len(rows)} numeric lines, expected blocks of 5 (header + 4x4)")
    out = {}
    for b in range(0, len(rows), 5):
        head, mat = rows[b], rows[b + 1 : b + 5]
        if len(head) != 3 or any(len(r) != 4 for r in mat):
            raise InputError(path, f"block at line {b + 1} is not 'i j n' followed by four rows of 4 numbers")
        if not all(math.isfinite(v) and v == int(v) for v in head):
            raise InputError(path, f"block at line {b + 1}: header {head} is not three integers 'i j n'")
        out[int(head[0])] = np.asarray(mat, dtype=np.float64)
    return out


def _trajectory(root: Path, opts: ReaderOptions) -> Path:
    if opts.trajectory:
        p = Path(opts.trajectory)
        p = p if p.is_absolute() else root / p
        if not p.is_file():
            raise InputError(p, "trajectory file not found")
        return p
    if (root / "trajectory.log").is_file():
        return root / "trajectory.log"
    logs = _logs(root)
    if len(logs) == 1:
        return logs[0]
    raise InputError(root, f"several .log files ({', '.join(p.name for p in logs)}); pick one with trajectory=NAME")


def _pairs(root: Path, allow_outside: bool = False) -> list[tuple[Path, Path | None, bool]]:
    match = root / "rgbd.match"
    if match.is_file():
        out = []
        for lineno, line in enumerate(read_text(match).splitlines(), 1):
            parts = line.split()
            if not parts:
                continue
            if len(parts) != 2:
                raise InputError(match, f"line {lineno} is not 'depth_file color_file'")
            d, c = (parts if "depth" in parts[0] else parts[::-1])
            out.append((root / c, root / d, not allow_outside and (escapes(c) or escapes(d))))
        return out
    out = []
    for c in list_images(root / "color"):
        out.append((c, root / "depth" / f"{c.stem}.png", False))  # a missing depth file skips its frame
    return out


def read(path: Path, opts: ReaderOptions):
    root = Path(path)
    log = _trajectory(root, opts)
    poses = read_log(log)
    K = resolve_K(opts, None, root, PRIMESENSE_K)
    notes = [f"trajectory {log.name}"] + ([] if opts.explicit_K() is not None else ["PrimeSense default intrinsics (525, 525, 319.5, 239.5)"])
    scale = depth_scale(opts, 1000.0)
    skips = Skips(strict=opts.strict)
    recs = []
    for k, (c, d, outside) in enumerate(_pairs(root, opts.allow_outside)):
        fid = frame_id_from_path(c)
        if outside:
            skips.add(fid, "file path leaves the sequence folder (allow_outside=True permits it)", root / "rgbd.match")
            continue
        if k not in poses:
            skips.add(fid, f"no pose in {log.name}", log)
            continue
        recs.append(FrameRecord(frame_id=fid, color_path=c, world_T_cam=poses[k], K_color=K, depth_path=d, depth_scale=scale))
    return finish(root.name, root, NAME, recs, opts, skips=skips, notes=notes)
