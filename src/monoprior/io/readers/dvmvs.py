"""DeepVideoMVS export layout (the project's interchange layout, see io/writers.py).

``images/<id>.png|jpg``, ``depth/<id>.png`` (uint16 mm, 0 invalid, same names), ``poses.txt`` (one
row-major 4x4 camera-to-world per line, in sorted image order), ``K.txt`` (3x3).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..sequence import FrameRecord, frame_id_from_path
from ._common import ReaderOptions, depth_scale, finish, list_images, numeric_rows, read_K_file, resolve_K

NAME = "dvmvs"


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "poses.txt").is_file() and (path / "images").is_dir()


def read(path: Path, opts: ReaderOptions):
    root = Path(path)
    images = list_images(root / "images")
    if not images:
        raise InputError(root / "images", "no .png/.jpg images")
    # dvmvs sorts by name (ids are zero-padded); the writer does the same
    images = sorted(images, key=lambda p: p.name)
    rows = numeric_rows(root / "poses.txt")
    for i, r in enumerate(rows):
        if len(r) != 16:
            raise InputError(root / "poses.txt", f"pose {i + 1} has {len(r)} values, expected 16 (a row-major 4x4)")
    if len(rows) != len(images):
        raise InputError(root / "poses.txt", f"has {len(rows)} poses for {len(images)} images in images/")
    K_file = root / "K.txt"
    K = resolve_K(opts, read_K_file(K_file) if K_file.is_file() else None, K_file)
    scale = depth_scale(opts, 1000.0)
    recs = []
    for img, row in zip(images, rows):
        fid = frame_id_from_path(img)
        d = root / "depth" / f"{fid}.png"
        recs.append(FrameRecord(frame_id=fid, color_path=img, world_T_cam=np.asarray(row, dtype=np.float64).reshape(4, 4),
                                K_color=K, depth_path=d if (root / "depth").is_dir() else None, depth_scale=scale,
                                K_depth=opts.explicit_K_depth()))
    return finish(root.name, root, NAME, recs, opts)
