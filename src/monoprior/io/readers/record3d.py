"""Record3D (iPhone / iPad LiDAR app), two forms of one capture:

* the **"EXR + JPG" export** folder: ``rgb/N.jpg`` (colour), ``depth/N.exr`` (float metres, one
  channel ``R``, at the LiDAR resolution, e.g. 192x256), ``metadata.json``, and, where the export has
  them, confidence maps ``conf/N.png`` (or ``confidence/N.png``) at the depth resolution;
* the **``.r3d`` file**: a zip of ``metadata`` (the same JSON), ``rgbd/N.jpg``, ``rgbd/N.depth``
  (lzfse-compressed float32 metres, ``dh x dw``, row-major) and ``rgbd/N.conf`` (lzfse uint8
  confidence); ``rgbd/N.exr`` depth is read too. The lzfse members need the ``lzfse`` package.

``metadata.json``: ``K`` (9 numbers, **column-major**: ``[fx, 0, 0, 0, fy, 0, cx, cy, 1]``) for the
colour image of ``w x h``; ``dw``, ``dh`` the depth size; ``fps``; ``frameTimestamps`` (optional, per
frame number); ``poses``: one ``[qx, qy, qz, qw, tx, ty, tz]`` per **frame number**, camera-to-world
in ARKit's camera axes (x right, y up, z backwards), converted to OpenCV's with
``world_T_cam @ diag(1, -1, -1, 1)``. Frames are matched to poses by the number in the file name
(``rgb/120.jpg`` is ``poses[120]``), never by position: an export may hold every 2nd frame or have
gaps.

Intrinsics: ``K`` belongs to ``w x h``; when the stored colour images have another size of the same
aspect (a downscaled copy) K is rescaled to it (a note says so). The depth intrinsics are K scaled to
the depth image's size with integer pixel centres (``c_depth = (c + 0.5) * s - 0.5``). Depth is
metres as stored (float, like float ``.npy`` depth: ``depth_scale`` does not apply); only non-finite and
<= 0 values are invalid, close depth (the LiDAR sees from about 0.1 m) is kept. Confidence (ARKit 0 low / 1 medium / 2 high): depth
below ``min_confidence`` (default 2) is NaN; ``min_confidence=0`` keeps all of it.

Not checked on a real file of that kind: the ``.r3d`` member names and encodings above (they agree with
the public loaders of such files, e.g. USA-Net's: ``metadata`` JSON with ``K`` column-major and the same
poses and axes, ``rgbd/N.depth`` lzfse float32 of ``dh x dw``, ``rgbd/N.conf`` uint8 with 2 high) and a
``conf/`` folder in the EXR export (its maps hold 0/1/2 or, 8-bit scaled, 0/127/255); the sample this
reader was checked on (an EXR + JPG export) has no confidence maps.
"""

from __future__ import annotations

import json
import math
import os
import threading
import zipfile
from collections import OrderedDict
from pathlib import Path

import numpy as np

from ...geometry.camera import scale_intrinsics
from ...geometry.poses import pose_from_tq_np
from ..errors import InputError
from ..images import image_size
from ..phone import arkit_to_opencv, confidence_from_array, load_depth_confident, mask_low_confidence, need, read_exr_depth
from ..sequence import FrameRecord
from ._common import IMAGE_EXTS, ReaderOptions, Skips, as_K, check_K, finish, list_images

NAME = "record3d"
CONF_DIRS = ("conf", "confidence")
MAX_METADATA_BYTES = 64 * 1024 * 1024


def _folder(path: Path) -> Path:
    return path.parent if path.is_file() and path.name == "metadata.json" else path


def detect(path: Path) -> bool:
    if path.is_file() and path.suffix.lower() == ".r3d":
        return zipfile.is_zipfile(path)
    p = _folder(path)
    return p.is_dir() and (p / "metadata.json").is_file() and (p / "rgb").is_dir()


# ---------------------------------------------------------------------------------------------
# metadata


def parse_metadata(text: str | bytes, where) -> dict:
    try:
        meta = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(where, f"is not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise InputError(where, f"holds a JSON {type(meta).__name__}, expected an object with K and poses")
    return meta


def metadata_K(meta: dict, where) -> np.ndarray:
    """The colour K from ``K`` (column-major 3x3, flattened)."""
    if "K" not in meta:
        raise InputError(where, "has no 'K' (the colour intrinsics)")
    v = meta["K"]
    try:
        a = np.asarray(v, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(where, f"'K' is not a list of numbers: {str(v)[:80]}") from None
    if a.size != 9:
        raise InputError(where, f"'K' has {a.size} numbers, expected 9 (a column-major 3x3)")
    K = a.reshape(3, 3).T  # column-major
    try:
        return as_K(K, where)
    except InputError:
        if np.all(np.isfinite(a)) and abs(a[8] - 1) < 1e-6 and a[6] == a[7] == 0 and (a[2] or a[5]):
            raise InputError(where, f"'K' {a.tolist()} looks row-major; Record3D writes it column-major "
                             f"([fx, 0, 0, 0, fy, 0, cx, cy, 1])") from None
        raise


def metadata_poses(meta: dict, where) -> list:
    """``poses`` as a list of 7-number rows (a whole-file error when the list is malformed)."""
    if "poses" not in meta:
        raise InputError(where, "has no 'poses' (one [qx, qy, qz, qw, tx, ty, tz] per frame)")
    poses = meta["poses"]
    if not isinstance(poses, list) or not poses:
        raise InputError(where, f"'poses' must be a non-empty list of [qx, qy, qz, qw, tx, ty, tz], got {str(poses)[:60]}")
    out = []
    for i, row in enumerate(poses):
        if not isinstance(row, list):
            raise InputError(where, f"poses[{i}] is not a list of 7 numbers (qx, qy, qz, qw, tx, ty, tz): {json.dumps(row)[:60]}")
        if len(row) != 7:
            raise InputError(where, f"poses[{i}] has {len(row)} values, expected 7 (qx, qy, qz, qw, tx, ty, tz)")
        try:
            out.append([float(x) for x in row])
        except (TypeError, ValueError):
            raise InputError(where, f"poses[{i}] is not numeric: {str(row)[:80]}") from None
    return out


def arkit_pose(row: list[float]) -> np.ndarray | None:
    """OpenCV camera-to-world from ``[qx, qy, qz, qw, tx, ty, tz]`` (ARKit axes); None for a zero or
    non-finite quaternion."""
    try:
        return arkit_to_opencv(pose_from_tq_np(row[4:7], row[0:4]))
    except ValueError:
        return None


def _size_entry(meta: dict, wk: str, hk: str, where) -> tuple[int, int] | None:
    if wk not in meta and hk not in meta:
        return None
    try:
        w, h = int(meta[wk]), int(meta[hk])
    except (KeyError, TypeError, ValueError):
        raise InputError(where, f"'{wk}' and '{hk}' must both be whole numbers, got {meta.get(wk)!r} x {meta.get(hk)!r}") from None
    if w <= 0 or h <= 0:
        raise InputError(where, f"'{wk}' x '{hk}' is {w}x{h}")
    return w, h


def _timestamps(meta: dict) -> tuple[list | None, float | None]:
    ts = meta.get("frameTimestamps")
    ts = ts if isinstance(ts, list) else None
    fps = meta.get("fps")
    fps = float(fps) if isinstance(fps, (int, float)) and not isinstance(fps, bool) and fps > 0 else None
    return ts, fps


def _timestamp(ts, fps, n: int) -> float | None:
    if ts is not None and n < len(ts) and isinstance(ts[n], (int, float)) and math.isfinite(ts[n]):
        return float(ts[n])
    return n / fps if fps else None


def colour_K(K: np.ndarray, meta_wh: tuple[int, int] | None, actual_wh: tuple[int, int], where, notes: list) -> np.ndarray:
    """K for the stored colour images: rescaled when they are a resized copy of ``w x h``."""
    if meta_wh is None or tuple(meta_wh) == tuple(actual_wh):
        return K
    (mw, mh), (aw, ah) = meta_wh, actual_wh
    if abs(mw / mh - aw / ah) > 0.01 * (aw / ah):
        raise InputError(where, f"colour images are {aw}x{ah} but 'w' x 'h' is {mw}x{mh} (another aspect ratio): "
                         f"K cannot be rescaled; give K=...")
    notes.append(f"K rescaled from the metadata's {mw}x{mh} to the {aw}x{ah} colour images")
    return scale_intrinsics(K, aw / mw, ah / mh)


def _frame_number(stem: str) -> int | None:
    return int(stem) if stem.isdigit() else None


def _scale_notes(opts: ReaderOptions) -> list[str]:
    return [] if opts.depth_scale is None else [f"depth_scale={opts.depth_scale:g} ignored: Record3D depth is float metres"]


def _min_conf_note(opts: ReaderOptions, found: bool) -> str:
    if not found:
        return "no confidence maps: all depth kept"
    return (f"depth with ARKit confidence below {opts.min_confidence} masked" if opts.min_confidence > 0
            else "confidence maps ignored (min_confidence=0)")


# ---------------------------------------------------------------------------------------------
# the EXR + JPG export folder


def _read_folder(root: Path, opts: ReaderOptions):
    meta_path = root / "metadata.json"
    if meta_path.stat().st_size > MAX_METADATA_BYTES:
        raise InputError(meta_path, f"is larger than {MAX_METADATA_BYTES // 2**20} MiB; not a Record3D metadata file")
    meta = parse_metadata(meta_path.read_bytes(), meta_path)
    poses = metadata_poses(meta, meta_path)
    K = metadata_K(meta, meta_path)
    ts, fps = _timestamps(meta)
    notes = ["Record3D EXR + JPG export; ARKit camera axes converted to OpenCV"] + _scale_notes(opts)
    colours = list_images(root / "rgb")
    if not colours:
        raise InputError(root / "rgb", "holds no .jpg / .png colour images")
    explicit = opts.explicit_K()
    colour_wh = image_size(colours[0])
    if explicit is not None:
        K = explicit
    else:
        K = colour_K(K, _size_entry(meta, "w", "h", meta_path), colour_wh, colours[0], notes)
    conf_dir = next((root / d for d in CONF_DIRS if (root / d).is_dir()), None)
    notes.append(_min_conf_note(opts, conf_dir is not None))
    scale = 1.0  # float metres
    skips = Skips(strict=opts.strict)
    cands = []
    for c in colours:
        n = _frame_number(c.stem)
        if n is None:
            skips.add(c.stem, "colour file name is not a frame number", c)
            continue
        if n >= len(poses):
            skips.add(c.stem, f"no pose for frame {n} in metadata.json ({len(poses)} poses)", meta_path)
            continue
        T = arkit_pose(poses[n])
        if T is None:
            skips.add(c.stem, "pose has a zero or non-finite quaternion", meta_path)
            continue
        extra = {"frame_number": n, "min_confidence": opts.min_confidence}
        conf = conf_dir / f"{c.stem}.png" if conf_dir is not None else None
        if conf is not None and conf.is_file():
            extra["confidence_path"] = str(conf)
        cands.append(FrameRecord(frame_id=c.stem, color_path=c, world_T_cam=T, K_color=K,
                                 depth_path=root / "depth" / f"{c.stem}.exr", depth_scale=scale,
                                 timestamp=_timestamp(ts, fps, n), extra=extra))
    if conf_dir is not None and cands and not any("confidence_path" in r.extra for r in cands):
        notes[-1] = f"{conf_dir.name}/ holds no N.png maps: all depth kept"
    # depth intrinsics: K at the depth images' size (the first depth file's header)
    first_depth = next((r.depth_path for r in cands if r.depth_path.is_file()), None)
    if first_depth is not None:
        Kd = opts.explicit_K_depth()
        dw, dh = image_size(first_depth)
        if Kd is None:
            Kd = scale_intrinsics(K, dw / colour_wh[0], dh / colour_wh[1])
        for r in cands:
            r.K_depth, r.depth_size = Kd, (dw, dh)
        meta_dwh = _size_entry(meta, "dw", "dh", meta_path)
        if meta_dwh is not None and meta_dwh != (dw, dh):
            notes.append(f"depth images are {dw}x{dh}, the metadata says {meta_dwh[0]}x{meta_dwh[1]}: the images' size is used")
    return finish(root.name, root, NAME, cands, opts, skips=skips, notes=notes, load_depth=load_depth_confident)


# ---------------------------------------------------------------------------------------------
# the .r3d archive


_ZIPS: OrderedDict = OrderedDict()
_ZIPS_LOCK = threading.Lock()


def _zip(path: Path) -> zipfile.ZipFile:
    """A process-wide open ZipFile per archive (zipfile reads are thread-safe; a forked process opens
    its own: the file offset is not shared)."""
    try:
        st = os.stat(path)
    except OSError as e:
        raise InputError(path, f"cannot read ({e.strerror or e})") from None
    key = (str(Path(path).resolve()), os.getpid(), st.st_mtime_ns, st.st_size)  # a rewritten file is reopened
    with _ZIPS_LOCK:
        z = _ZIPS.get(key)
        if z is None:
            try:
                z = zipfile.ZipFile(path)
            except (zipfile.BadZipFile, OSError) as e:
                raise InputError(path, f"is not a readable .r3d (zip) file ({e})") from None
            _ZIPS[key] = z
            while len(_ZIPS) > 4:
                _ZIPS.popitem(last=False)[1].close()
        return z


def _member(record, key: str) -> bytes:
    name = record.extra[key]
    try:
        return _zip(record.color_path).read(name)
    except KeyError:
        raise InputError(f"{record.color_path}:{name}", "missing from the archive") from None
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:  # bad CRC, truncated member...
        raise InputError(f"{record.color_path}:{name}", f"cannot read archive member ({e})") from None


def _decoded(record, key: str, dtype) -> np.ndarray:
    """An lzfse member as a (dh, dw) array."""
    where = f"{record.color_path}:{record.extra[key]}"
    lzfse = need("lzfse", where)
    try:
        raw = lzfse.decompress(_member(record, key))
    except InputError:
        raise
    except Exception as e:  # lzfse raises its own error type on damaged data
        raise InputError(where, f"cannot lzfse-decompress ({type(e).__name__}: {e})") from None
    w, h = record.depth_size
    a = np.frombuffer(raw, dtype=dtype)
    if a.size != w * h:
        raise InputError(where, f"holds {a.size} values, expected {w}x{h} = {w * h} (dw x dh in the metadata)")
    return a.reshape(h, w)


def load_r3d_color(record) -> np.ndarray:
    from io import BytesIO

    from PIL import Image

    where = f"{record.color_path}:{record.extra['rgb_member']}"
    try:
        with Image.open(BytesIO(_member(record, "rgb_member"))) as im:
            return np.ascontiguousarray(np.asarray(im.convert("RGB"), dtype=np.uint8))
    except InputError:
        raise
    except Exception as e:  # PIL raises many types for corrupt data
        raise InputError(where, f"cannot decode image ({type(e).__name__}: {e})") from None


def probe_r3d_color(record) -> None:
    z = _zip(record.color_path)
    try:
        z.getinfo(record.extra["rgb_member"])
    except KeyError:
        raise InputError(f"{record.color_path}:{record.extra['rgb_member']}", "missing from the archive") from None


def load_r3d_depth(record) -> np.ndarray:
    name = record.extra["depth_member"]
    where = f"{record.color_path}:{name}"
    if name.lower().endswith(".exr"):
        d = read_exr_depth(_member(record, "depth_member"), where, record.depth_scale)
    else:
        raw = _decoded(record, "depth_member", "<f4").astype(np.float32)
        d = raw / np.float32(record.depth_scale)
        d[~np.isfinite(d) | (d <= 0)] = np.nan
    if (d.shape[1], d.shape[0]) != tuple(record.depth_size):
        raise InputError(where, f"depth is {d.shape[1]}x{d.shape[0]}, expected {record.depth_size[0]}x{record.depth_size[1]}")
    min_conf = int(record.extra.get("min_confidence", 2))
    if min_conf > 0 and record.extra.get("conf_member"):
        conf = confidence_from_array(_decoded(record, "conf_member", np.uint8), where)
        d = mask_low_confidence(d, conf, min_conf, f"{record.color_path}:{record.extra['conf_member']}")
    return d


def _read_r3d(path: Path, opts: ReaderOptions):
    z = _zip(path)
    names = set(z.namelist())
    meta_name = "metadata" if "metadata" in names else ("metadata.json" if "metadata.json" in names else None)
    where_meta = f"{path}:metadata"
    if meta_name is None:
        raise InputError(path, "has no 'metadata' member: not a Record3D .r3d file")
    info = z.getinfo(meta_name)
    if info.file_size > MAX_METADATA_BYTES:
        raise InputError(where_meta, f"is larger than {MAX_METADATA_BYTES // 2**20} MiB")
    try:
        meta = parse_metadata(z.read(meta_name), where_meta)
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise InputError(where_meta, f"cannot read archive member ({e})") from None
    poses = metadata_poses(meta, where_meta)
    K = opts.explicit_K() if opts.explicit_K() is not None else metadata_K(meta, where_meta)
    wh = _size_entry(meta, "w", "h", where_meta)
    dwh = _size_entry(meta, "dw", "dh", where_meta)
    if wh is None or dwh is None:
        raise InputError(where_meta, "needs 'w', 'h' (colour size) and 'dw', 'dh' (depth size)")
    ts, fps = _timestamps(meta)
    frames = {}
    for n in names:
        if n.startswith("rgbd/"):
            stem, _, ext = n[5:].rpartition(".")
            if stem.isdigit() and "." + ext.lower() in IMAGE_EXTS:
                frames[int(stem)] = n
    if not frames:
        raise InputError(path, "holds no rgbd/N.jpg colour frames")
    notes = ["Record3D .r3d archive; ARKit camera axes converted to OpenCV"] + _scale_notes(opts)
    has_conf = any(f"rgbd/{n}.conf" in names for n in frames)
    notes.append(_min_conf_note(opts, has_conf))
    # the first frame's colour header: the size K belongs to (w x h), else rescale
    first = frames[min(frames)]
    from io import BytesIO

    from PIL import Image

    try:
        with Image.open(BytesIO(z.read(first))) as im:
            actual = im.size
    except Exception as e:  # noqa: BLE001 - PIL / zipfile errors alike
        raise InputError(f"{path}:{first}", f"cannot read image header ({type(e).__name__}: {e})") from None
    if opts.explicit_K() is None:
        K = colour_K(K, wh, actual, f"{path}:{first}", notes)
    Kd = opts.explicit_K_depth()
    if Kd is None:
        Kd = scale_intrinsics(K, dwh[0] / actual[0], dwh[1] / actual[1])
    check_K(Kd, dwh, where_meta)
    scale = 1.0  # float metres
    skips = Skips(strict=opts.strict)
    cands = []
    for n in sorted(frames):
        fid = str(n)
        if n >= len(poses):
            skips.add(fid, f"no pose for frame {n} in the metadata ({len(poses)} poses)", where_meta)
            continue
        depth = next((f"rgbd/{n}.{e}" for e in ("depth", "exr") if f"rgbd/{n}.{e}" in names), None)
        if depth is None:
            skips.add(fid, "depth member missing", path)
            continue
        T = arkit_pose(poses[n])
        if T is None:
            skips.add(fid, "pose has a zero or non-finite quaternion", where_meta)
            continue
        extra = {"frame_number": n, "rgb_member": frames[n], "depth_member": depth, "min_confidence": opts.min_confidence,
                 "conf_member": f"rgbd/{n}.conf" if f"rgbd/{n}.conf" in names else None}
        cands.append(FrameRecord(frame_id=fid, color_path=path, world_T_cam=T, K_color=K, color_size=actual,
                                 depth_path=path, K_depth=Kd, depth_size=dwh, depth_scale=scale,
                                 timestamp=_timestamp(ts, fps, n), extra=extra))
    return finish(path.stem, path, NAME, cands, opts, skips=skips, notes=notes, load_color=load_r3d_color,
                  load_depth=load_r3d_depth, probe_color=probe_r3d_color)


def read(path: Path, opts: ReaderOptions):
    p = Path(path)
    if p.is_file() and p.suffix.lower() == ".r3d":
        return _read_r3d(p, opts)
    root = _folder(p)
    if not (root / "metadata.json").is_file():
        raise InputError(root / "metadata.json", "file not found (a Record3D export folder has metadata.json, rgb/, depth/)")
    return _read_folder(root, opts)
