"""ICL-NUIM's TUM-compatible release: ``associations.txt`` (``t depth/N.png t rgb/N.jpg``; the
column order is recognised from the paths), ``*.gt.freiburg`` (``idx tx ty tz qx qy qz qw``, the pose
on line ``idx`` belongs to image ``idx``; image 0 has none and is skipped with a count).

ICL-NUIM poses are left-handed: ``T`` built from (t, q) becomes ``F @ T @ F`` with
``F = diag(1, -1, 1, 1)``, camera-to-world with OpenCV axes. Depth: uint16, metres = value / 5000.
Intrinsics (640x480): fx = 481.20, fy = 480.00, cx = 319.5, cy = 239.5.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..paths import escapes
from ..sequence import FrameRecord, frame_id_from_path
from ._common import content_lines, K_from, ReaderOptions, Skips, depth_scale, finish, resolve_K
from .tum import associate, read_trajectory

NAME = "icl"
ICL_K = K_from(481.20, 480.00, 319.5, 239.5)
F_LH = np.diag([1.0, -1.0, 1.0, 1.0])


def _freiburg(root: Path) -> Path | None:
    c = sorted(root.glob("*.gt.freiburg"))
    return c[0] if c else None


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "associations.txt").is_file() and _freiburg(path) is not None


def read_associations(path: Path) -> list[tuple[float, str, str | None]]:
    """(stamp, colour path, depth path) per line, in file order."""
    out = []
    for lineno, s in content_lines(path):
        parts = s.split()
        if len(parts) < 2:
            raise InputError(path, f"line {lineno} is not 't file [t file]': {s[:60]!r}")
        try:
            pairs = [(float(parts[k]), parts[k + 1]) for k in range(0, len(parts) - 1, 2)]
        except ValueError:
            raise InputError(path, f"line {lineno} is not 't file [t file]': {s[:60]!r}") from None
        colour = [p for p in pairs if "depth" not in p[1].lower()]
        depth = [p for p in pairs if "depth" in p[1].lower()]
        if not colour:
            raise InputError(path, f"line {lineno} names no colour image: {s[:60]!r}")
        out.append((colour[0][0], colour[0][1], depth[0][1] if depth else None))
    return out


def read(path: Path, opts: ReaderOptions):
    root = Path(path)
    gt = _freiburg(root)
    if gt is None:
        raise InputError(root, "no *.gt.freiburg trajectory")
    K = resolve_K(opts, None, root, ICL_K)
    assoc = read_associations(root / "associations.txt")
    stamps, poses = read_trajectory(gt)
    # the pose index equals the image number; association by stamp with a sub-frame tolerance
    idx = associate(np.asarray([a[0] for a in assoc]), stamps, min(opts.tolerance, 0.5))
    scale = depth_scale(opts, 5000.0)
    skips = Skips(strict=False)  # image 0 without pose is expected, never an error
    recs = []
    for (t, rel, drel), pi in zip(assoc, idx):
        fid = frame_id_from_path(rel)
        if not opts.allow_outside and (escapes(rel) or (drel is not None and escapes(drel))):
            skips.add(fid, "file path leaves the sequence folder (allow_outside=True permits it)", root / "associations.txt")
            continue
        if pi < 0 or poses[pi] is None:
            skips.add(fid, "no ground-truth pose", gt)
            continue
        T = F_LH @ poses[pi] @ F_LH
        recs.append(FrameRecord(frame_id=fid, color_path=root / rel, world_T_cam=T, K_color=K,
                                depth_path=(root / drel) if drel else None, depth_scale=scale, timestamp=t))
    return finish(root.name, root, NAME, recs, opts, skips=skips)
