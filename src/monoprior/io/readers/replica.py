"""Replica as rendered for NICE-SLAM: ``<scene>/results/frameNNNNNN.jpg`` and ``depthNNNNNN.png``
(uint16, metres = value / 6553.5), ``<scene>/traj.txt`` (one row-major 4x4 camera-to-world per line,
OpenCV axes; line i belongs to frame i), ``cam_params.json`` in the scene folder or its parent
(``{"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}}``; NICE-SLAM's Replica default is
1200x680, fx = fy = 600, cx = 599.5, cy = 339.5, scale 6553.5).

Pixel centres: NICE-SLAM's renders put pixel centres at +0.5, so its ``cx, cy`` are converted to our
integer-centre convention by subtracting 0.5 (599.5 -> 599.0). Measured on the four office0 frames by
rendering the Replica mesh along their poses: median |depth difference| 0.18 mm with the conversion
against 1.4 mm without (tests/test_synthetic_replica.py).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..sequence import FrameRecord, frame_id_from_path
from ._common import K_from, ReaderOptions, Skips, depth_scale, finish, list_images, numeric_rows, read_text, resolve_K

NAME = "replica"
# NICE-SLAM values (+0.5 pixel centres) converted to integer centres
PIXEL_CENTRE_SHIFT = -0.5
DEFAULT_K = K_from(600.0, 600.0, 599.5 + PIXEL_CENTRE_SHIFT, 339.5 + PIXEL_CENTRE_SHIFT)
DEFAULT_SCALE = 6553.5


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "traj.txt").is_file() and (path / "results").is_dir()


def _cam_params(root: Path):
    for cand in (root / "cam_params.json", root.parent / "cam_params.json"):
        if cand.is_file():
            try:
                cam = json.loads(read_text(cand))["camera"]
                return K_from(float(cam["fx"]), float(cam["fy"]), float(cam["cx"]) + PIXEL_CENTRE_SHIFT,
                              float(cam["cy"]) + PIXEL_CENTRE_SHIFT), float(cam.get("scale", DEFAULT_SCALE)), cand
            except (ValueError, KeyError, TypeError) as e:
                raise InputError(cand, f"not a NICE-SLAM cam_params.json ({type(e).__name__}: {e})") from None
    return None, DEFAULT_SCALE, None


def read(path: Path, opts: ReaderOptions):
    root = Path(path)
    K_found, scale_found, cam_file = _cam_params(root)
    K = resolve_K(opts, K_found, root, DEFAULT_K)
    notes = [] if cam_file else ["no cam_params.json: using NICE-SLAM's Replica intrinsics (600, 600, 599.5, 339.5)"]
    scale = depth_scale(opts, scale_found)
    rows = numeric_rows(root / "traj.txt")
    colours = list_images(root / "results", "frame*")
    if not colours:
        raise InputError(root / "results", "no frameNNNNNN.jpg images")
    has_depth = any((root / "results").glob("depth*.png"))  # then a missing depth file skips its frame
    skips = Skips(strict=opts.strict)
    recs = []
    for c in colours:
        fid = frame_id_from_path(c)
        m = re.search(r"(\d+)$", fid)
        i = int(m.group(1)) if m else -1
        if not (0 <= i < len(rows)):
            skips.add(fid, "no pose line in traj.txt", root / "traj.txt")
            continue
        if len(rows[i]) != 16:
            raise InputError(root / "traj.txt", f"line {i + 1} has {len(rows[i])} values, expected 16 (a row-major 4x4)")
        d = root / "results" / f"depth{m.group(1)}.png"
        recs.append(FrameRecord(frame_id=fid, color_path=c, world_T_cam=np.asarray(rows[i], dtype=np.float64).reshape(4, 4),
                                K_color=K, depth_path=d if has_depth else None, depth_scale=scale))
    return finish(root.name, root, NAME, recs, opts, skips=skips, notes=notes)
