"""Reading and writing colour and depth images, with one-line errors for bad files."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from PIL import Image

from .atomic import atomic_path
from .errors import InputError

# Images above this many pixels are refused before decoding (a 16k x 16k frame is not a video frame).
MAX_PIXELS = 64_000_000
Image.MAX_IMAGE_PIXELS = MAX_PIXELS


def is_file(path: str | Path) -> bool:
    """``Path.is_file`` that is False (not an exception) for names the OS refuses (too long, NUL byte)."""
    try:
        return Path(path).is_file()
    except (OSError, ValueError):
        return False


def _missing(path: Path) -> str:
    try:
        return "file not found" if not path.exists() else "not a regular file"
    except (OSError, ValueError) as e:
        return f"unusable file name ({type(e).__name__}: {e})"


def _open(path: Path) -> Image.Image:
    path = Path(path)
    if not is_file(path):
        raise InputError(path, _missing(path))
    try:
        im = Image.open(path)
        w, h = im.size
        if w <= 0 or h <= 0:
            raise InputError(path, f"image has zero size {w}x{h}")
        if w * h > MAX_PIXELS:
            raise InputError(path, f"image is {w}x{h}, larger than the {MAX_PIXELS} pixel limit")
        im.load()
        return im
    except InputError:
        raise
    except Image.DecompressionBombError as e:
        raise InputError(path, f"image too large to decode safely ({e})") from None
    except Exception as e:  # PIL raises many types for corrupt data
        raise InputError(path, f"cannot decode image ({type(e).__name__}: {e})") from None


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) from the file header, without decoding the pixels."""
    path = Path(path)
    if not is_file(path):
        raise InputError(path, _missing(path))
    if path.suffix.lower() == ".exr":
        from .phone import exr_size

        return exr_size(path)
    if path.suffix.lower() == ".npy":
        try:
            shape = np.load(path, mmap_mode="r", allow_pickle=False).shape
        except Exception as e:
            raise InputError(path, f"cannot read array header ({type(e).__name__}: {e})") from None
        if len(shape) not in (2, 3):
            raise InputError(path, f"depth array has shape {shape}, expected a 2-D array")
        return int(shape[1]), int(shape[0])
    try:
        with Image.open(path) as im:
            return im.size
    except Exception as e:
        raise InputError(path, f"cannot read image header ({type(e).__name__}: {e})") from None


def read_color(path: str | Path) -> np.ndarray:
    """RGB uint8 (H, W, 3). Greyscale and RGBA inputs are converted; 16-bit colour is scaled."""
    im = _open(Path(path))
    if im.mode in ("I;16", "I;16B", "I;16L", "I"):
        a = np.asarray(im, dtype=np.float64)
        a = np.clip(a / max(1.0, a.max()) * 255.0, 0, 255).astype(np.uint8)
        return np.repeat(a[..., None], 3, axis=2)
    if im.mode != "RGB":
        im = im.convert("RGB")
    return np.ascontiguousarray(np.asarray(im, dtype=np.uint8))


def read_depth(path: str | Path, scale: float, invalid: tuple[float, ...] = (0.0,)) -> np.ndarray:
    """Depth in metres (float32, NaN invalid) from a 16-bit PNG (raw / ``scale``), a float TIFF, a float
    EXR in metres (``scale`` does not apply; EXR needs the ``openexr`` package), or a ``.npy`` array:
    float values are metres, integer values raw units like a PNG's (raw / ``scale``, ``invalid``
    values NaN; e.g. Stray Scanner's uint16 millimetres)."""
    path = Path(path)
    if path.suffix.lower() == ".exr":
        from .phone import read_exr_depth

        return read_exr_depth(path, path)
    if path.suffix.lower() == ".npy":
        if not is_file(path):
            raise InputError(path, _missing(path))
        try:
            a = np.load(path, allow_pickle=False)
        except Exception as e:
            raise InputError(path, f"cannot read depth array ({type(e).__name__}: {e})") from None
        if a.ndim == 3 and a.shape[-1] == 1:
            a = a[..., 0]
        if a.ndim != 2 or not np.issubdtype(a.dtype, np.number):
            raise InputError(path, f"depth array has shape {a.shape} / dtype {a.dtype}, expected a 2-D number array")
        d = a.astype(np.float32)
        if np.issubdtype(a.dtype, np.integer):
            bad = np.isin(d, np.asarray(invalid, dtype=np.float32))
            d /= np.float32(scale)
            d[bad] = np.nan
        d[~np.isfinite(d) | (d <= 0)] = np.nan
        return d
    im = _open(path)
    a = np.asarray(im)
    if a.ndim == 3:
        raise InputError(path, f"depth image has {a.shape[2]} channels, expected a single-channel 16-bit image")
    if a.dtype == np.uint8:
        raise InputError(path, "depth image is 8-bit; expected 16-bit depth (uint16)")
    if a.dtype == np.bool_ or im.mode == "1":
        raise InputError(path, "depth image is 1-bit (black and white); expected 16-bit depth (uint16)")
    raw = a.astype(np.float32)
    bad = ~np.isfinite(raw)
    for v in invalid:
        bad |= raw == v
    d = raw / np.float32(scale)
    d[bad | (d <= 0)] = np.nan
    return d


def read_depth_record(record) -> np.ndarray | None:
    """Depth of a :class:`~monoprior.io.sequence.FrameRecord` (None when it has none)."""
    if record.depth_path is None:
        return None
    return read_depth(record.depth_path, record.depth_scale, record.depth_invalid)


def depth_to_uint16_mm(depth_m: np.ndarray) -> np.ndarray:
    """Metres (NaN/<=0 invalid) -> uint16 millimetres with 0 = no depth; clipped to 65.535 m."""
    d = np.asarray(depth_m, dtype=np.float64)
    bad = ~np.isfinite(d) | (d <= 0)
    mm = np.clip(np.round(np.where(bad, 0.0, d) * 1000.0), 0, 65535).astype(np.uint16)
    return mm


def write_depth_png(path: str | Path, depth_m: np.ndarray) -> None:
    """Atomically write a uint16 millimetre PNG (0 = no depth). NaN is never written."""
    write_mm_png(path, depth_to_uint16_mm(depth_m))


def write_mm_png(path: str | Path, mm_hw: np.ndarray) -> None:
    """Atomically write uint16 millimetres (0 = no depth) as a 16-bit PNG. zlib level 1: a depth map
    upsampled from the network's grid encodes 2.6x faster than at the default 6, 16 % larger."""
    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(mm_hw.astype(np.uint16))).save(tmp, format="PNG", compress_level=1)


def read_mm_png(path: str | Path) -> np.ndarray | None:
    """uint16 millimetres of a single-channel PNG written by :func:`write_mm_png`, or None when it is
    missing or unreadable (a run's own outputs: no InputError, the caller recomputes the frame)."""
    try:
        with Image.open(path) as im:
            a = np.asarray(im)
    except Exception:  # noqa: BLE001 - any unreadable file counts as not written
        return None
    if a.ndim != 2:
        return None
    return a.astype(np.uint16)


def write_confidence_png(path: str | Path, confidence_hw: np.ndarray) -> None:
    """Atomically write a confidence in [0, 1] as an 8-bit PNG (``round(255 * c)``; NaN as 0)."""
    c = np.clip(np.nan_to_num(np.asarray(confidence_hw, dtype=np.float64), nan=0.0), 0.0, 1.0)
    with atomic_path(path) as tmp:
        Image.fromarray(np.round(255.0 * c).astype(np.uint8)).save(tmp, format="PNG", compress_level=1)


def read_confidence_png(path: str | Path) -> np.ndarray:
    """A confidence written by :func:`write_confidence_png` as float32 in [0, 1]."""
    with Image.open(path) as im:
        a = np.asarray(im)
    if a.ndim != 2 or a.dtype != np.uint8:
        raise InputError(path, f"not an 8-bit single-channel confidence PNG (shape {a.shape}, {a.dtype})")
    return a.astype(np.float32) / np.float32(255.0)


def mm_to_m(mm_hw: np.ndarray) -> np.ndarray:
    """uint16 mm -> float32 metres with NaN for 0."""
    d = mm_hw.astype(np.float32) / np.float32(1000.0)
    d[mm_hw == 0] = np.nan
    return d


def write_color(path: str | Path, image_hw3: np.ndarray, quality: int = 95) -> None:
    """Atomically write an RGB uint8 image (PNG or JPEG by extension)."""
    im = Image.fromarray(np.ascontiguousarray(image_hw3.astype(np.uint8)))
    fmt = "JPEG" if Path(path).suffix.lower() in (".jpg", ".jpeg") else "PNG"
    with atomic_path(path) as tmp:
        im.save(tmp, format=fmt, **({"quality": quality} if fmt == "JPEG" else {}))


def warn_once(msg: str, category=UserWarning) -> None:
    warnings.warn(msg, category, stacklevel=3)
