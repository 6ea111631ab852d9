"""ScanNet, two layouts of one scan folder ``sceneXXXX_YY/``:

* SensReader export: ``color/N.jpg`` (1296x968), ``depth/N.png`` (640x480, uint16 mm),
  ``pose/N.txt`` (4x4 camera-to-world), ``intrinsic/intrinsic_color.txt`` and
  ``intrinsic_depth.txt`` (4x4).
* SimpleRecon: ``sensor_data/frame-XXXXXX.{color.jpg, depth.png, pose.txt}`` with the same
  ``intrinsic/`` folder (resized caches such as ``frame-XXXXXX.color.512.png`` are ignored).

Colour and depth have their own intrinsics (``K_color`` for 1296x968, ``K_depth`` for 640x480);
the ``<scene>.txt`` metadata (fx_color, mx_color, ...) is the fallback when ``intrinsic/`` is
missing. Poses with inf/NaN are invalid frames, skipped with a count. A folder of scans
(``scans/``, ``scans_test/``) is read through ``sequence=`` (or alone when it holds one scan).
"""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..sequence import FrameRecord, frame_id_from_path
from ._common import (K_from, ReaderOptions, Skips, choose_subsequence, depth_scale, finish, list_images,
                      natural_key, read_K_file, read_pose_file, read_text, subfolders_matching)

NAME = "scannet"


def _is_export(p: Path) -> bool:
    return (p / "color").is_dir() and (p / "pose").is_dir()


def _is_simplerecon(p: Path) -> bool:
    return (p / "sensor_data").is_dir()


def _is_scan(p: Path) -> bool:
    return p.is_dir() and (_is_export(p) or _is_simplerecon(p))


def detect(path: Path) -> bool:
    if not path.is_dir():
        return False
    if _is_scan(path) or (path.name == "sensor_data" and _is_scan(path.parent)):
        return True
    subs = subfolders_matching(path, _is_scan)
    return bool(subs) and all(s.name.startswith("scene") for s in subs)


def _meta_K(scan: Path, which: str):
    meta = scan / f"{scan.name}.txt"
    if not meta.is_file():
        return None
    kv = {}
    for line in read_text(meta).splitlines():
        if "=" in line:
            k, v = line.split("=", 1)
            kv[k.strip()] = v.strip()
    try:
        return K_from(float(kv[f"fx_{which}"]), float(kv[f"fy_{which}"]), float(kv[f"mx_{which}"]), float(kv[f"my_{which}"]))
    except (KeyError, ValueError):
        return None


def _intrinsics(scan: Path, opts: ReaderOptions):
    out = {}
    for which in ("color", "depth"):
        f = scan / "intrinsic" / f"intrinsic_{which}.txt"
        out[which] = read_K_file(f) if f.is_file() else _meta_K(scan, which)
    Kc = opts.explicit_K() if opts.explicit_K() is not None else out["color"]
    Kd = opts.explicit_K_depth() if opts.explicit_K_depth() is not None else out["depth"]
    if Kc is None:
        raise InputError(scan / "intrinsic" / "intrinsic_color.txt", "file not found (and no intrinsics in the scan's .txt); give K=...")
    if Kd is None:
        Kd = Kc
    return Kc, Kd


def read(path: Path, opts: ReaderOptions):
    root = Path(path)
    if root.name == "sensor_data" and _is_scan(root.parent):
        root = root.parent
    scan = root if _is_scan(root) else choose_subsequence(root, subfolders_matching(root, _is_scan), opts, "scan")
    Kc, Kd = _intrinsics(scan, opts)
    scale = depth_scale(opts, 1000.0)
    skips = Skips(strict=opts.strict)
    recs = []
    if _is_export(scan):
        colours = list_images(scan / "color")
        entries = [(c, scan / "depth" / f"{frame_id_from_path(c)}.png", scan / "pose" / f"{frame_id_from_path(c)}.txt") for c in colours]
        layout = "SensReader export"
    else:
        sd = scan / "sensor_data"
        colours = sorted((p for p in sd.glob("frame-*.color.*")
                          if p.suffix.lower() in (".jpg", ".png") and p.name.count(".") == 2), key=lambda p: natural_key(p.name))
        entries = [(c, sd / f"{frame_id_from_path(c)}.depth.png", sd / f"{frame_id_from_path(c)}.pose.txt") for c in colours]
        layout = "SimpleRecon sensor_data"
    if not entries:
        raise InputError(scan, f"no colour images in the {layout} layout")
    has_depth = any(d.exists() for _, d, _ in entries)  # then a missing depth file skips its frame
    for c, d, p in entries:
        fid = frame_id_from_path(c)
        if not p.is_file():
            skips.add(fid, "pose file missing", p)
            continue
        recs.append(FrameRecord(frame_id=fid, color_path=c, world_T_cam=read_pose_file(p), K_color=Kc,
                                depth_path=d if has_depth else None, depth_scale=scale, K_depth=Kd,
                                extra={"pose_path": str(p)}))
    return finish(scan.name, scan, NAME, recs, opts, skips=skips, notes=[f"ScanNet {layout}"])
