"""Helpers for the fuzz tests: one small valid sequence per reader format, file mutators, and the
"clean failure" oracle.

The oracle (:func:`check_clean`) is the contract of docs/interfaces.md for bad input: reading a
sequence either raises :class:`InputError` with a one-line message, or returns a sequence whose
frames each load or raise :class:`InputError` (which ``iter_frames`` turns into a skipped frame with
a :class:`FrameSkippedWarning`). Any other exception is a bug.
"""

from __future__ import annotations

import json
import shutil
import struct
import warnings
import zlib
from pathlib import Path

import numpy as np

from monoprior.io.errors import FrameSkippedWarning, InputError
from test_readers_helpers import (K, depth_u16, quat_xyzw, render_color, render_depth, save_png, trajectory,
                                  write_7scenes, write_colmap, write_dvmvs, write_manifest, write_nerfstudio,
                                  write_tum)

N_FRAMES = 3
CORPUS = Path(__file__).resolve().parent / "fuzz_corpus"

# options each format needs for the 80x60 fixture (the layouts' default intrinsics are 640x480)
K_OPT = {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2])}


def _write_icl(root: Path, n: int) -> None:
    root.mkdir(parents=True, exist_ok=True)
    F = np.diag([1.0, -1.0, 1.0, 1.0])
    assoc, gt = [], []
    for i, T in enumerate(trajectory(n)):
        z = render_depth(T)
        save_png(root / "rgb" / f"{i}.png", render_color(T, z=z))
        save_png(root / "depth" / f"{i}.png", depth_u16(z, 5000.0))
        assoc.append(f"{i} depth/{i}.png {i} rgb/{i}.png")
        Tl = F @ T @ F
        q = quat_xyzw(Tl[:3, :3])
        p = Tl[:3, 3]
        gt.append(f"{i} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
    (root / "associations.txt").write_text("\n".join(assoc) + "\n")
    (root / "traj.gt.freiburg").write_text("\n".join(gt) + "\n")


def _write_scannet(root: Path, n: int) -> None:
    for i, T in enumerate(trajectory(n)):
        z = render_depth(T)
        save_png(root / "color" / f"{i}.png", render_color(T, z=z))
        save_png(root / "depth" / f"{i}.png", depth_u16(z, 1000.0))
        (root / "pose").mkdir(parents=True, exist_ok=True)
        np.savetxt(root / "pose" / f"{i}.txt", T)
    (root / "intrinsic").mkdir(parents=True, exist_ok=True)
    K4 = np.eye(4)
    K4[:3, :3] = K
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", K4)
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", K4)


def _write_replica(root: Path, n: int) -> None:
    rows = []
    for i, T in enumerate(trajectory(n)):
        z = render_depth(T)
        save_png(root / "results" / f"frame{i:06d}.png", render_color(T, z=z))
        save_png(root / "results" / f"depth{i:06d}.png", depth_u16(z, 6553.5))
        rows.append(" ".join(f"{v:.12g}" for v in T.reshape(-1)))
    (root / "traj.txt").write_text("\n".join(rows) + "\n")
    cam = {"camera": {"w": 80, "h": 60, "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "scale": 6553.5}}
    (root / "cam_params.json").write_text(json.dumps(cam))


def _write_redwood(root: Path, n: int) -> None:
    blocks = []
    for i, T in enumerate(trajectory(n)):
        z = render_depth(T)
        save_png(root / "color" / f"{i:05d}.png", render_color(T, z=z))
        save_png(root / "depth" / f"{i:05d}.png", depth_u16(z, 1000.0))
        blocks.append(f"{i} {i} {n}\n" + "\n".join(" ".join(f"{v:.12g}" for v in r) for r in T))
    (root / "trajectory.log").write_text("\n".join(blocks) + "\n")


def _write_gmu(root: Path, n: int) -> None:
    from scipy.io import savemat

    root = root / "gmu_scene_002"

    from monoprior.io.readers.gmu import SCENE_SCALES

    s = SCENE_SCALES[2]
    Fx = np.diag([-1.0, 1, 1, 1])
    arr = np.empty((1, n), dtype=[("intr", object), ("Rw2c", object), ("Tw2c", object), ("imgName", object)])
    for i, T in enumerate(trajectory(n)):
        z = render_depth(T)
        save_png(root / "Images" / f"rgb_{i + 1}.png", render_color(T, z=z))
        save_png(root / "Depths" / f"depth_{i + 1}.png", depth_u16(z, 1000.0))
        Tm = T.copy()
        Tm[:3, 3] *= s
        c = np.linalg.inv(Fx @ Tm @ Fx)
        arr[0, i] = (np.array([64.0, 0.0, 0.0]), c[:3, :3], c[:3, 3][None], f"rgb_{i + 1}.png")
    savemat(root / "scene_2_reconstruct_info_frame_sort.mat", {"frames": arr})


def _write_7scenes(root: Path, n: int) -> None:
    write_7scenes(root / "seq-01", n=n, intrinsics_in_parent=False, colour_ext="jpg")


def _write_tum(root: Path, n: int) -> None:
    write_tum(root, n=n)


# name -> (writer(root, n), path to read relative to root, reader options)
FORMATS = {
    "dvmvs": (lambda r, n: write_dvmvs(r, n), ".", {}),
    "7scenes": (_write_7scenes, "seq-01", {}),
    "tum": (_write_tum, ".", dict(K_OPT)),
    "icl": (_write_icl, ".", dict(K_OPT)),
    "scannet": (_write_scannet, ".", {}),
    "replica": (_write_replica, ".", {}),
    "redwood": (_write_redwood, ".", dict(K_OPT)),
    "nerfstudio": (lambda r, n: write_nerfstudio(r, n), ".", {}),
    "colmap": (lambda r, n: write_colmap(r, n), ".", {"scale": 1.0}),
    "gmu": (_write_gmu, "gmu_scene_002", dict(K_OPT)),
    "manifest": (lambda r, n: write_manifest(r, n), ".", {}),
}
try:  # the phone readers' fixture needs the optional EXR writer (the 'phone' extra)
    import OpenEXR  # noqa: F401

    def _write_record3d(root: Path, n: int) -> None:
        from test_phone_readers import write_record3d

        write_record3d(root, frames=[2 * k for k in range(n)], n_poses=2 * n)

    FORMATS["record3d"] = (_write_record3d, ".", {})
except ImportError:
    pass


def build_fixture(fmt: str, root: Path, n: int = N_FRAMES) -> Path:
    """Write a valid ``fmt`` sequence of ``n`` frames under ``root``; returns the path to read."""
    writer, rel, _ = FORMATS[fmt]
    root.mkdir(parents=True, exist_ok=True)
    writer(root, n)
    return root / rel


def fresh_copy(src: Path, dst: Path) -> Path:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, symlinks=True)
    return dst


def files_of(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file())


# ---------------------------------------------------------------------------------------------
# the oracle


class Outcome:
    """What happened: 'error' (InputError message), 'ok' (frames loaded, skipped)."""

    def __init__(self, kind: str, message: str = "", loaded: int = 0, skipped: int = 0, frames: int = 0):
        self.kind, self.message, self.loaded, self.skipped, self.frames = kind, message, loaded, skipped, frames

    def __repr__(self):
        return f"Outcome({self.kind!r}, {self.message[:120]!r}, loaded={self.loaded}, skipped={self.skipped})"


def check_clean(path: Path, fmt: str | None, **opts) -> Outcome:
    """Read ``path`` and every frame; return the outcome or raise AssertionError on a contract breach.

    Allowed: InputError (one line) from read_sequence, or a sequence whose frames load or raise
    InputError (skipped with FrameSkippedWarning by iter_frames). Loaded frames must be well formed.
    """
    from monoprior.io.readers import read_sequence

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            seq = read_sequence(path, format=fmt, **opts)
        except InputError as e:
            msg = str(e)
            assert "\n" not in msg and msg.strip(), f"InputError message is not one non-empty line: {msg!r}"
            return Outcome("error", msg)
        loaded = 0
        for fr in seq.iter_frames():
            loaded += 1
            assert fr.image.dtype == np.uint8 and fr.image.ndim == 3 and fr.image.shape[2] == 3, fr.image.shape
            assert fr.image.shape[0] > 0 and fr.image.shape[1] > 0
            assert fr.world_T_cam.shape == (4, 4) and np.all(np.isfinite(fr.world_T_cam)), fr.world_T_cam
            if fr.depth is not None:
                assert fr.depth.dtype == np.float32 and fr.depth.ndim == 2
                d = fr.depth[np.isfinite(fr.depth)]
                assert np.all(d > 0), "valid depth must be positive"
    skipped_warned = sum(issubclass(w.category, FrameSkippedWarning) for w in caught)
    if len(seq.skipped) and not skipped_warned:
        raise AssertionError(f"{len(seq.skipped)} frame(s) skipped without a FrameSkippedWarning")
    return Outcome("ok", "", loaded, len(seq.skipped), len(seq))


# ---------------------------------------------------------------------------------------------
# crafted files


def png_chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def png_with_header(width: int, height: int, bit_depth: int = 8, colour_type: int = 2, idat: bytes | None = None) -> bytes:
    """A PNG whose IHDR claims ``width x height`` (valid CRCs) with a tiny IDAT: a few hundred bytes
    on disk however large the claimed image is."""
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour_type, 0, 0, 0)
    if idat is None:
        idat = zlib.compress(b"\x00" * 64)
    return b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + png_chunk(b"IDAT", idat) + png_chunk(b"IEND", b"")


def jpeg_with_header(width: int, height: int) -> bytes:
    """A small valid JPEG with its SOF0 frame size patched to ``width x height``."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (16, 16), (90, 120, 30)).save(buf, format="JPEG")
    b = bytearray(buf.getvalue())
    i = b.find(b"\xff\xc0")
    struct.pack_into(">HH", b, i + 5, height, width)
    return bytes(b)


# ---------------------------------------------------------------------------------------------
# serialisable mutations (what hypothesis draws and what tests/fuzz_corpus/cases.json replays)

BAD_TOKENS = ["nan", "NaN", "inf", "-inf", "1e400", "-1e400", "abc", "0", "-1", "1e-300", "1e300", "0x10",
              "\uff11", "1,5", "--", "None", "\x00", "1" * 400, "", "e", "+", "1e", "١"]

TEXT_SUFFIXES = {".txt", ".json", ".log", ".freiburg", ".match"}


def is_text(p: Path) -> bool:
    return p.suffix.lower() in TEXT_SUFFIXES


def _crafted(kind: str) -> bytes:
    """Bytes of a crafted image replacing a colour or depth file."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    if kind == "png_huge":
        return png_with_header(100_000, 100_000)
    if kind == "png_wide":
        return png_with_header(2**31 - 1, 1)
    if kind == "png_zero":
        return png_with_header(0, 0)
    if kind == "png_just_over_limit":
        return png_with_header(8001, 8000)
    if kind == "jpeg_huge":
        return jpeg_with_header(60000, 60000)
    if kind == "jpeg_zero":
        return jpeg_with_header(0, 16)
    if kind == "png_bad_bitdepth":
        return png_with_header(80, 60, bit_depth=3, colour_type=2)
    if kind == "png_rgb16":
        return png_rgb16()
    if kind == "png_gray8":
        Image.fromarray(np.full((60, 80), 100, np.uint8)).save(buf, "PNG")
    elif kind == "png_gray16":
        Image.fromarray(np.full((60, 80), 2000, np.uint16)).save(buf, "PNG")
    elif kind == "png_gray16_tiny":  # 2 m written as 2 (metres stored where millimetres belong)
        Image.fromarray(np.full((60, 80), 2, np.uint16)).save(buf, "PNG")
    elif kind == "png_rgb8":
        Image.fromarray(np.full((60, 80, 3), 100, np.uint8)).save(buf, "PNG")
    elif kind == "png_rgba":
        Image.fromarray(np.full((60, 80, 4), 100, np.uint8)).save(buf, "PNG")
    elif kind == "png_bilevel":
        Image.fromarray(np.ones((60, 80), bool)).save(buf, "PNG")
    elif kind == "png_palette":
        Image.fromarray(np.full((60, 80, 3), 100, np.uint8)).convert("P").save(buf, "PNG")
    elif kind == "png_la":
        Image.fromarray(np.full((60, 80, 2), 100, np.uint8), mode="LA").save(buf, "PNG")
    elif kind == "png_1x1":
        Image.fromarray(np.full((1, 1, 3), 100, np.uint8)).save(buf, "PNG")
    elif kind == "png_other_size":
        Image.fromarray(np.full((37, 53, 3), 100, np.uint8)).save(buf, "PNG")
    elif kind == "tiff_float":
        Image.fromarray(np.full((60, 80), 2.0, np.float32)).save(buf, "TIFF")
    elif kind == "tiff_float_nan":
        Image.fromarray(np.full((60, 80), np.nan, np.float32)).save(buf, "TIFF")
    elif kind == "gif":
        Image.fromarray(np.full((60, 80, 3), 100, np.uint8)).save(buf, "GIF")
    elif kind == "bmp":
        Image.fromarray(np.full((60, 80, 3), 100, np.uint8)).save(buf, "BMP")
    elif kind == "cmyk_jpeg":
        Image.new("CMYK", (80, 60), (10, 20, 30, 40)).save(buf, "JPEG")
    elif kind == "png_only_signature":
        return b"\x89PNG\r\n\x1a\n"
    elif kind == "png_no_iend":
        return png_with_header(80, 60)[:-12]
    else:
        raise KeyError(kind)
    return buf.getvalue()


def png_rgb16() -> bytes:
    """A 16-bit-per-channel RGB PNG (colour type 2, bit depth 16) written by hand (PIL cannot)."""
    h, w = 60, 80
    rows = b"".join(b"\x00" + np.full((w, 3), 40000, ">u2").tobytes() for _ in range(h))
    ihdr = struct.pack(">IIBBBBB", w, h, 16, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + png_chunk(b"IDAT", zlib.compress(rows)) + png_chunk(b"IEND", b"")


CRAFTED = ["png_huge", "png_wide", "png_zero", "png_just_over_limit", "jpeg_huge", "jpeg_zero", "png_bad_bitdepth",
           "png_rgb16", "png_gray8", "png_gray16", "png_gray16_tiny", "png_rgb8", "png_rgba", "png_bilevel", "png_palette", "png_la",
           "png_1x1", "png_other_size", "tiff_float", "tiff_float_nan", "gif", "bmp", "cmyk_jpeg",
           "png_only_signature", "png_no_iend"]


def apply_mutation(root: Path, m: dict) -> None:
    """Apply one mutation ``m`` (``{"op": ..., "file": relative path, ...}``) to the tree at ``root``."""
    op = m["op"]
    p = root / m["file"] if "file" in m else None
    if op == "delete_dir":
        d = root / m["dir"]
        if d.exists():
            shutil.rmtree(d)
        return
    if p is not None and (p.is_dir() or not p.parent.is_dir()):
        return  # an earlier mutation replaced or removed it
    if op == "symlink_out":  # the file becomes a link to something outside the tree
        p.unlink(missing_ok=True)
        p.symlink_to(m.get("target", "/etc/hostname"))
        return
    if op == "replace_dir":  # the file becomes a folder
        p.unlink(missing_ok=True)
        p.mkdir()
        return
    if op == "write_text":  # creates the file if needed
        p.write_bytes(m["text"].encode("utf-8", errors="surrogateescape"))
        return
    if not p.is_file():
        return
    data = p.read_bytes()
    if op == "truncate":
        data = data[: min(len(data), int(m["at"]))]
    elif op == "flip":
        b = bytearray(data)
        for pos, val in m["bytes"]:
            if b:
                b[pos % len(b)] ^= (val % 255) + 1
        data = bytes(b)
    elif op == "garbage":
        data = bytes(m["data"]) if isinstance(m["data"], list) else m["data"].encode("latin-1")
    elif op == "empty":
        data = b""
    elif op == "delete":
        p.unlink()
        return
    elif op == "insert":
        ins = m["data"].encode("latin-1") if isinstance(m["data"], str) else bytes(m["data"])
        at = int(m["at"]) % (len(data) + 1)
        data = data[:at] + ins + data[at:]
    elif op == "crafted":
        data = _crafted(m["kind"])
    elif op == "copy_corpus":
        data = (CORPUS / "files" / m["src"]).read_bytes()
    elif op in ("token", "drop_line", "dup_line", "add_line", "swap_lines", "replace_line"):
        lines = data.decode("utf-8", errors="surrogateescape").split("\n")
        if op == "token":
            tok_lines = [(i, l.split(" ")) for i, l in enumerate(lines) if l.strip() and not l.startswith("#")]
            if not tok_lines:
                return
            i, toks = tok_lines[m["line"] % len(tok_lines)]
            toks[m["col"] % len(toks)] = m["value"]
            lines[i] = " ".join(toks)
        elif op == "drop_line" and lines:
            del lines[m["line"] % len(lines)]
        elif op == "dup_line" and lines:
            k = m["line"] % len(lines)
            lines.insert(k, lines[k])
        elif op == "add_line":
            lines.insert(m["line"] % (len(lines) + 1), m["value"])
        elif op == "replace_line":
            lines[m["line"] % len(lines)] = m["value"]
        elif op == "swap_lines" and len(lines) > 1:
            a, b = m["line"] % len(lines), m["other"] % len(lines)
            lines[a], lines[b] = lines[b], lines[a]
        data = "\n".join(lines).encode("utf-8", errors="surrogateescape")
    elif op == "json":
        data = json_mutate(data, m).encode("utf-8", errors="surrogatepass")
    else:
        raise KeyError(op)
    p.write_bytes(data)


def _json_paths(obj, prefix=()):
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _json_paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _json_paths(v, prefix + (i,))


def json_mutate(data: bytes, m: dict) -> str:
    """Replace (or delete) one node of a JSON document: ``m = {"node": k, "value": v | "delete": True}``."""
    try:
        obj = json.loads(data)
    except ValueError:
        return data.decode("utf-8", errors="replace")
    paths = list(_json_paths(obj))
    path = paths[m["node"] % len(paths)]
    if not path:
        obj = None if m.get("delete") else m["value"]
    else:
        parent = obj
        for k in path[:-1]:
            parent = parent[k]
        if m.get("delete"):
            del parent[path[-1]]
        else:
            parent[path[-1]] = m["value"]
    return json.dumps(obj, allow_nan=True)
