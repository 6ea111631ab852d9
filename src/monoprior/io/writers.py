"""Writers for the ``dvmvs`` layout (the project's interchange layout).

``images/<id>.png``, ``depth/<id>.png`` (uint16 mm, 0 invalid), ``poses.txt`` (one row-major 4x4
camera-to-world per line, in sorted image order), ``K.txt`` (3x3). Optional extras written by the
synthetic generator: ``normals/<id>.npy`` (float16 camera-frame unit normals, facing the camera) and
``mesh.ply``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np

from .atomic import write_text_atomic
from .images import write_color, write_depth_png


def format_pose_line(world_T_cam_44: np.ndarray) -> str:
    return " ".join(f"{v:.9g}" for v in np.asarray(world_T_cam_44, dtype=np.float64).reshape(-1))


def write_K(path: str | Path, K_33: np.ndarray) -> None:
    rows = [" ".join(f"{v:.9g}" for v in row) for row in np.asarray(K_33, dtype=np.float64)]
    write_text_atomic(path, "\n".join(rows) + "\n")


def _write_png(path: Path, array: np.ndarray, compress_level: int) -> None:
    from PIL import Image

    from .atomic import atomic_path

    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(array)).save(tmp, format="PNG", compress_level=int(compress_level))


def write_dvmvs_frame(out_dir: str | Path, frame_id: str, image_hw3: np.ndarray, depth_m: np.ndarray | None = None,
                      normals_hw3: np.ndarray | None = None, compress_level: int | None = None) -> None:
    """Write one frame's images (atomically). Poses and K are written by :func:`write_dvmvs_poses`.

    ``compress_level`` (0-9): zlib level of the PNGs; None keeps PIL's default (6). Level 1 writes
    about 3x faster for slightly larger files (used by the synthetic generator).
    """
    out = Path(out_dir)
    if compress_level is None:
        write_color(out / "images" / f"{frame_id}.png", image_hw3)
    else:
        _write_png(out / "images" / f"{frame_id}.png", image_hw3.astype(np.uint8), compress_level)
    if depth_m is not None:
        if compress_level is None:
            write_depth_png(out / "depth" / f"{frame_id}.png", depth_m)
        else:
            from .images import depth_to_uint16_mm

            _write_png(out / "depth" / f"{frame_id}.png", depth_to_uint16_mm(depth_m), compress_level)
    if normals_hw3 is not None:
        (out / "normals").mkdir(parents=True, exist_ok=True)
        from .atomic import atomic_path

        with atomic_path(out / "normals" / f"{frame_id}.npy") as tmp:
            np.save(tmp, np.asarray(normals_hw3, dtype=np.float16))


def write_dvmvs_poses(out_dir: str | Path, frame_ids: Iterable[str], poses_n44: Iterable[np.ndarray], K_33: np.ndarray) -> None:
    """Write ``poses.txt`` (sorted by frame id, as the reader expects) and ``K.txt``."""
    pairs = sorted(zip(frame_ids, poses_n44), key=lambda p: p[0])
    write_text_atomic(Path(out_dir) / "poses.txt", "\n".join(format_pose_line(T) for _, T in pairs) + "\n")
    write_K(Path(out_dir) / "K.txt", K_33)
