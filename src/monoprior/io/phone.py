"""What the phone RGB-D layouts (Record3D, Stray Scanner) share: optional packages, float EXR depth,
ARKit camera axes and ARKit's per-pixel depth confidence.

* **Optional packages** (the ``phone`` extra, ``pip install 'monoprior-fusion[phone]'``): ``openexr``
  for EXR depth, ``av`` (PyAV) for ``.mp4`` colour, ``lzfse`` for the lzfse-compressed depth of
  a ``.r3d`` file (or ``pyliblzfse``, imported as ``liblzfse``, which the public ``.r3d`` loaders use:
  the same ``decompress``). A missing one is an :class:`~monoprior.io.errors.InputError` naming the file that
  needs it and the ``pip install`` command (:func:`need`).
* **EXR depth** (:func:`read_exr_depth`, :func:`exr_size`): one float channel in metres (``R``, as
  Record3D writes it, else ``Z`` / ``Y`` / ``depth`` / the only channel); non-finite and <= 0 values
  are invalid (NaN). Nothing is clipped: depth closer than any model's range is kept as it is.
* **ARKit axes**: ARKit's camera is x right, y up, z backwards (OpenGL's); a camera-to-world pose is
  brought to OpenCV axes by ``world_T_cam @ diag(1, -1, -1, 1)`` (:func:`arkit_to_opencv`). Record3D
  writes ARKit's axes; Stray Scanner writes OpenCV's already (its reader's docstring).
* **Confidence** (:func:`load_depth_confident`): ARKit rates each LiDAR depth pixel 0 (low),
  1 (medium) or 2 (high); depth whose confidence is below ``record.extra["min_confidence"]`` is NaN.
  The confidence map is ``record.extra["confidence_path"]`` (an 8-bit PNG at the depth resolution;
  levels 0/1/2 as stored, or 0/127/255 scaled), absent: nothing is masked.
"""

from __future__ import annotations

import importlib
import io
from pathlib import Path

import numpy as np

from ..geometry.poses import GL_TO_CV_44
from .errors import InputError

PHONE_EXTRA = "pip install 'monoprior-fusion[phone]'"
# import name -> (PyPI name, what it is for)
PACKAGES = {
    "OpenEXR": ("openexr", "EXR depth"),
    "av": ("av", "video colour (PyAV)"),
    "lzfse": ("lzfse", "lzfse-compressed .r3d depth"),
}
# import name -> other packages of the same API, tried in turn when it is not installed (PyPI name, import name)
STAND_INS = {"lzfse": (("pyliblzfse", "liblzfse"),)}

ARKIT_TO_OPENCV_44 = GL_TO_CV_44  # right-multiply a camera-to-world pose: ARKit (GL) camera axes -> OpenCV
CONFIDENCE_LEVELS = (0, 1, 2)  # ARKit: low, medium, high
DEFAULT_MIN_CONFIDENCE = 2


def need(module: str, where: str | Path | None):
    """Import an optional package of the ``phone`` extra, or an InputError naming ``where`` (the file
    that needs it) and the install command."""
    pypi, what = PACKAGES.get(module, (module, module))
    for name, mod in ((pypi, module), *STAND_INS.get(module, ())):
        try:
            return importlib.import_module(mod)
        except ImportError as e:
            if getattr(e, "name", mod) not in (mod, None):  # installed, but one of its own imports fails
                raise InputError(where, f"reading this needs the Python package '{name}' ({what}), which is installed but "
                                 f"cannot be imported ({type(e).__name__}: {e}): pip install --force-reinstall {name}") from None
    others = "".join(f" or '{n}'" for n, _ in STAND_INS.get(module, ()))
    raise InputError(where, f"reading this needs the Python package '{pypi}'{others} ({what}), which is not installed: "
                     f"pip install {pypi} (or {PHONE_EXTRA})")


def arkit_to_opencv(world_T_cam_arkit: np.ndarray) -> np.ndarray:
    """Camera-to-world with ARKit camera axes (x right, y up, z backwards) -> OpenCV axes."""
    return np.asarray(world_T_cam_arkit, dtype=np.float64) @ ARKIT_TO_OPENCV_44


# ---------------------------------------------------------------------------------------------
# EXR


def _exr_file(src, where, header_only: bool):
    """``OpenEXR.File`` of a path or of bytes; InputError when it is not a readable EXR."""
    exr = need("OpenEXR", where)
    if not isinstance(src, (bytes, bytearray)):
        p = Path(src)
        if not p.is_file():
            raise InputError(p, "file not found" if not p.exists() else "not a regular file")
    try:
        if isinstance(src, (bytes, bytearray)):
            return exr.File(io.BytesIO(bytes(src)), separate_channels=True, header_only=header_only, num_threads=1)
        return exr.File(str(src), separate_channels=True, header_only=header_only, num_threads=1)
    except Exception as e:  # OpenEXR raises RuntimeError / ValueError / ... for damaged files
        raise InputError(where, f"cannot read EXR ({type(e).__name__}: {str(e)[:120]})") from None


def exr_size(src, where=None) -> tuple[int, int]:
    """(width, height) of an EXR from its header (no pixels decoded)."""
    where = src if where is None else where
    with _exr_file(src, where, header_only=True) as f:
        try:
            lo, hi = f.header()["dataWindow"]
        except Exception as e:  # a damaged file can open and still fail here (no parts, no header)
            raise InputError(where, f"cannot read EXR header ({type(e).__name__}: {str(e)[:120]})") from None
    return int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)


_DEPTH_CHANNELS = ("R", "Z", "Y", "depth", "Depth", "D")


def read_exr_depth(src, where=None, scale: float = 1.0, invalid: tuple[float, ...] = (0.0,)) -> np.ndarray:
    """Float32 (H, W) depth in metres (raw / ``scale``) from an EXR file or its bytes; NaN where the
    raw value is non-finite, <= 0 or one of ``invalid``."""
    where = src if where is None else where
    with _exr_file(src, where, header_only=False) as f:
        try:
            ch = f.channels()
        except Exception as e:  # a damaged file can open and still fail here (no parts, bad chunks)
            raise InputError(where, f"cannot read EXR pixels ({type(e).__name__}: {str(e)[:120]})") from None
        names = list(ch)
        name = next((n for n in _DEPTH_CHANNELS if n in ch), names[0] if len(names) == 1 else None)
        if name is None:
            raise InputError(where, f"EXR has channels {', '.join(names)}; none of them is a depth channel "
                             f"({', '.join(_DEPTH_CHANNELS)})")
        try:
            a = np.asarray(ch[name].pixels)
        except Exception as e:
            raise InputError(where, f"cannot read EXR pixels ({type(e).__name__}: {str(e)[:120]})") from None
    if a.ndim == 3 and a.shape[-1] >= 1:
        a = a[..., 0]
    if a.ndim != 2 or not np.issubdtype(a.dtype, np.number):
        raise InputError(where, f"EXR channel {name} has shape {a.shape} / dtype {a.dtype}, expected a 2-D float image")
    raw = a.astype(np.float32)
    bad = ~np.isfinite(raw)
    for v in invalid:
        bad |= raw == np.float32(v)
    d = raw / np.float32(scale)
    d[bad | (d <= 0)] = np.nan
    return d


# ---------------------------------------------------------------------------------------------
# confidence


def confidence_from_array(a: np.ndarray, where) -> np.ndarray:
    """ARKit confidence levels (uint8 0/1/2) from a map: levels as stored, or an 8-bit map scaled to
    0..255 (0 / 127-128 / 255) brought back to levels."""
    a = np.asarray(a)
    if a.ndim == 3:
        a = a[..., 0]
    if a.ndim != 2:
        raise InputError(where, f"confidence map has shape {a.shape}, expected a 2-D image")
    if a.size and a.max() > 2:
        return np.clip(np.rint(a.astype(np.float32) / 127.5), 0, 2).astype(np.uint8)
    return a.astype(np.uint8)


def read_confidence_png(path: Path) -> np.ndarray:
    from PIL import Image

    from .images import is_file

    path = Path(path)
    if not is_file(path):
        raise InputError(path, "confidence file not found")
    try:
        with Image.open(path) as im:
            a = np.asarray(im)
    except Exception as e:  # PIL raises many types for damaged files
        raise InputError(path, f"cannot decode confidence image ({type(e).__name__}: {e})") from None
    return confidence_from_array(a, path)


def mask_low_confidence(depth: np.ndarray, conf: np.ndarray, min_confidence: int, where) -> np.ndarray:
    """``depth`` with NaN where ``conf < min_confidence`` (shapes must match)."""
    if conf.shape != depth.shape:
        raise InputError(where, f"confidence map is {conf.shape[1]}x{conf.shape[0]}, the depth map "
                         f"{depth.shape[1]}x{depth.shape[0]}: they must have one size")
    if min_confidence <= 0:
        return depth
    d = np.array(depth, dtype=np.float32, copy=True)
    d[conf < min_confidence] = np.nan
    return d


def load_depth_confident(record) -> np.ndarray | None:
    """The default depth loader followed by the confidence mask of the record (module docstring)."""
    from .sensors import load_depth

    d = load_depth(record)
    if d is not None and record.depth_size is not None and (d.shape[1], d.shape[0]) != tuple(record.depth_size):
        raise InputError(record.depth_path, f"depth map is {d.shape[1]}x{d.shape[0]}, the sequence's "
                         f"{record.depth_size[0]}x{record.depth_size[1]} (its K_depth would be wrong)")
    return mask_record_depth(record, d)


def mask_record_depth(record, depth: np.ndarray | None) -> np.ndarray | None:
    if depth is None:
        return None
    min_conf = int(record.extra.get("min_confidence", DEFAULT_MIN_CONFIDENCE))
    if min_conf <= 0:
        return depth
    path = record.extra.get("confidence_path")
    if path is not None:
        return mask_low_confidence(depth, read_confidence_png(Path(path)), min_conf, path)
    return depth


__all__ = ["ARKIT_TO_OPENCV_44", "CONFIDENCE_LEVELS", "DEFAULT_MIN_CONFIDENCE", "PHONE_EXTRA", "arkit_to_opencv",
           "confidence_from_array", "exr_size", "load_depth_confident", "mask_low_confidence", "mask_record_depth",
           "need", "read_confidence_png", "read_exr_depth"]
