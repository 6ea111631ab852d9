"""7-Scenes / 3DMatch layout: ``frame-XXXXXX.color.{png,jpg}``, ``frame-XXXXXX.depth.png`` (uint16 mm;
0 and 65535 invalid), ``frame-XXXXXX.pose.txt`` (4x4 camera-to-world).

Intrinsics: ``camera-intrinsics.txt`` (3x3) in the sequence folder or its parent, else the 7-Scenes
default fx = fy = 585, cx = 320, cy = 240 at 640x480 (the depth camera's; 7-Scenes colour and depth
are not registered). A scene root holding ``seq-NN/`` folders is read through ``sequence=``
(or alone when it holds a single sequence); :func:`list_sequences` lists them.
"""

from __future__ import annotations

from pathlib import Path


from ..errors import InputError
from ..images import image_size
from ..sequence import FrameRecord, frame_id_from_path
from ._common import (K_from, ReaderOptions, Skips, choose_subsequence, depth_scale, finish, natural_key,
                      read_K_file, read_pose_file, resolve_K, subfolders_matching)

NAME = "7scenes"
DEFAULT_K = K_from(585.0, 585.0, 320.0, 240.0)


def _colour_files(folder: Path) -> list[Path]:
    out = [p for p in folder.glob("frame-*.color.*") if p.suffix.lower() in (".png", ".jpg", ".jpeg")]
    return sorted(out, key=lambda p: natural_key(p.name))


def _is_seq(p: Path) -> bool:
    return any(p.glob("frame-*.pose.txt"))


def list_sequences(root: Path) -> list[Path]:
    """Sequence folders at ``root``: itself, its ``seq-NN/`` children, or ``<scene>/seq-NN/`` below it."""
    if _is_seq(root):
        return [root]
    direct = subfolders_matching(root, _is_seq)
    if direct:
        return direct
    return [s for scene in subfolders_matching(root, lambda p: True) for s in subfolders_matching(scene, _is_seq)]


def detect(path: Path) -> bool:
    return path.is_dir() and bool(list_sequences(path))


def read(path: Path, opts: ReaderOptions):
    root = Path(path)
    seq_dir = root if _is_seq(root) else choose_subsequence(root, list_sequences(root), opts, "sequence")
    # (a dataset root's sequences are named "<scene>/seq-NN", see choose_subsequence)
    found = None
    for cand in (seq_dir / "camera-intrinsics.txt", seq_dir.parent / "camera-intrinsics.txt"):
        if cand.is_file():
            found = read_K_file(cand)
            break
    K = resolve_K(opts, found, seq_dir, DEFAULT_K)
    notes = [] if found is not None or opts.explicit_K() is not None else [
        "no camera-intrinsics.txt: using the 7-Scenes default fx=fy=585, cx=320, cy=240 (depth camera)"]
    scale = depth_scale(opts, 1000.0)
    colours = _colour_files(seq_dir)
    if not colours:
        raise InputError(seq_dir, "no frame-XXXXXX.color.png/jpg files")
    if found is None and opts.explicit_K() is None and image_size(colours[0]) != (640, 480):
        raise InputError(seq_dir, f"no camera-intrinsics.txt, and the images are {'x'.join(map(str, image_size(colours[0])))}, "
                         f"not the 640x480 of the 7-Scenes default intrinsics; give K=... (--K)")
    has_depth = any(seq_dir.glob("frame-*.depth.png"))  # then a missing depth file skips its frame
    skips = Skips(strict=opts.strict)
    recs = []
    for c in colours:
        fid = frame_id_from_path(c)
        pose_path = seq_dir / f"{fid}.pose.txt"
        if not pose_path.is_file():
            skips.add(fid, "pose file missing", pose_path)
            continue
        T = read_pose_file(pose_path)
        d = seq_dir / f"{fid}.depth.png"
        recs.append(FrameRecord(frame_id=fid, color_path=c, world_T_cam=T, K_color=K,
                                depth_path=d if has_depth else None, depth_scale=scale, depth_invalid=(0.0, 65535.0),
                                K_depth=opts.explicit_K_depth()))
    # name: "<scene>/seq-NN" (the scene folder is the sequence folder's parent)
    return finish(f"{seq_dir.parent.name}/{seq_dir.name}", seq_dir, NAME, recs, opts, skips=skips, notes=notes)
