"""Helpers shared by every reader: options, text parsing, intrinsics, pose checks, finishing.

A reader module defines ``NAME``, ``detect(path) -> bool`` and ``read(path, opts) -> PosedSequence``
and registers itself in :mod:`monoprior.io.readers`. Everything common (option parsing, matrix
files, intrinsics sanity checks, rigid-pose checks with per-frame skipping, stride / max_frames,
the depth-scale plausibility check) lives here so the readers only describe their layout.
"""

from __future__ import annotations

import dataclasses
import math
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ...geometry.poses import rigidity_error
from ..errors import FrameSkippedWarning, InputError
from ..images import image_size, read_depth
from ..sequence import FrameRecord, PosedSequence

IMAGE_EXTS = (".png", ".jpg", ".jpeg")


@dataclass
class ReaderOptions:
    """Options understood by :func:`monoprior.io.readers.read_sequence` (unknown names are an error).

    * ``K`` (3x3 or 4x4) or ``fx, fy, cx, cy``: intrinsics of the colour images, overriding the
      layout's (integer pixel centres). ``K_depth`` likewise for the depth images.
    * ``scale``: multiply every camera translation by this, for any layout (COLMAP / nerfstudio
      models in arbitrary units; GMU Kitchens' per-scene factor is applied unless this is given).
    * ``depth_scale``: raw depth value / depth_scale = metres, overriding the layout's default.
    * ``tolerance``: TUM timestamp association tolerance in seconds.
    * ``stride``, ``start``, ``max_frames``: frame sub-sampling (applied after invalid frames are
      dropped; ``max_frames`` counts the frames kept).
    * ``sequence``: pick one sequence of a multi-sequence root (``seq-02``, ``scene0707_00``).
    * ``camera``: TUM camera (``fr1``, ``fr2``, ``fr3``) when the folder name does not tell.
    * ``trajectory``: the Redwood ``.log`` file (name or path) or the GMU ``.mat`` pose file.
    * ``images``: COLMAP image folder.
    * ``allow_outside``: manifest paths may leave the manifest's folder.
    * ``strict``: per-frame faults raise :class:`InputError` instead of skipping the frame.
    * ``check_depth_scale``: read one depth map and refuse implausible depth scales (default on).
    * ``undistort``: remove the known lens distortion of the colour images (TUM fr1/fr2, COLMAP
      SIMPLE_RADIAL / RADIAL / OPENCV / FULL_OPENCV, nerfstudio OPENCV) and of depth registered to
      them (default on; K is kept, see :mod:`monoprior.io.sensors`).
    * ``register_depth``: re-project depth from its own camera into the colour camera where the
      layout's depth and colour cameras differ (7-Scenes; default on).
    * ``crop``: ``"x,y,w,h"``: crop every colour image (after undistortion) to this box, its K with it;
      depth stays whole in its own camera (:func:`monoprior.io.sequence.crop_sequence`).
    * ``pose_noise``: ``"t_m,r_deg[,frames]"``: seeded Gaussian noise on every pose (a robustness study,
      :func:`monoprior.io.sequence.perturb_poses`), independent per frame or correlated over ``frames``.
    * ``focal_error``: a factor: every record's focal lengths (``K_color``'s and ``K_depth``'s fx, fy) times
      it, the pixels loaded as read (a robustness study, :func:`monoprior.io.sequence.misstate_focal`).
    * ``smooth_poses``: half-window K: each pose replaced by a local quadratic fit over its 2K + 1
      neighbouring frames (:func:`monoprior.io.sequence.smooth_poses`), after ``pose_noise``.
    * ``smooth_causal``: the ``smooth_poses`` fit over the 2K + 1 frames up to each pose (no later frame).
    * ``min_confidence``: phone LiDAR layouts (Record3D, Stray Scanner): depth whose ARKit confidence
      (0 low, 1 medium, 2 high) is below this is invalid (default 2; 0 keeps all depth).
    """

    K: object = None
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    K_depth: object = None
    scale: float | None = None
    depth_scale: float | None = None
    tolerance: float = 0.02
    stride: int = 1
    start: int = 0
    max_frames: int | None = None
    sequence: str | None = None
    camera: str | None = None
    trajectory: str | None = None
    images: str | None = None
    allow_outside: bool = False
    strict: bool = False
    check_depth_scale: bool = True
    undistort: bool = True
    register_depth: bool = True
    min_confidence: int = 2
    crop: object = None
    pose_noise: object = None
    focal_error: float | None = None
    smooth_poses: int = 0
    smooth_causal: bool = False

    @classmethod
    def from_kwargs(cls, **kw) -> "ReaderOptions":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(kw) - names)
        if unknown:
            raise InputError(None, f"unknown reader option(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}")
        opts = cls(**{k: v for k, v in kw.items() if v is not None})
        if opts.stride < 1:
            raise InputError(None, f"stride must be >= 1, got {opts.stride}")
        if opts.start < 0:
            raise InputError(None, f"start must be >= 0, got {opts.start}")
        if opts.max_frames is not None and opts.max_frames < 1:
            raise InputError(None, f"max_frames must be >= 1, got {opts.max_frames}")
        if isinstance(opts.min_confidence, bool) or opts.min_confidence not in (0, 1, 2):
            raise InputError(None, f"min_confidence must be 0, 1 or 2 (ARKit confidence levels), got {opts.min_confidence!r}")
        from ..sequence import parse_crop, parse_pose_noise

        opts.crop = parse_crop(opts.crop)
        opts.pose_noise = parse_pose_noise(opts.pose_noise)
        if isinstance(opts.smooth_poses, bool) or not isinstance(opts.smooth_poses, int) or opts.smooth_poses < 0:
            raise InputError(None, f"smooth_poses must be a half-window of frames >= 0, got {opts.smooth_poses!r}")
        if not isinstance(opts.smooth_causal, bool):
            raise InputError(None, f"smooth_causal must be true or false, got {opts.smooth_causal!r}")
        for name in ("scale", "depth_scale", "tolerance", "focal_error"):
            v = getattr(opts, name)
            if v is not None and not (np.isfinite(v) and v > 0):
                raise InputError(None, f"{name} must be a positive number, got {v}")
        return opts

    def explicit_K(self) -> np.ndarray | None:
        """The user's colour intrinsics (K or fx/fy/cx/cy), or None."""
        given = [v is not None for v in (self.fx, self.fy, self.cx, self.cy)]
        if self.K is not None and any(given):
            raise InputError(None, "give either K or fx/fy/cx/cy, not both")
        if self.K is not None:
            return as_K(self.K, "option K")
        if any(given):
            if not all(given):
                raise InputError(None, "fx, fy, cx and cy must be given together")
            return K_from(self.fx, self.fy, self.cx, self.cy)
        return None

    def explicit_K_depth(self) -> np.ndarray | None:
        return None if self.K_depth is None else as_K(self.K_depth, "option K_depth")


def K_from(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def as_K(value, where: str | Path) -> np.ndarray:
    """A 3x3 float64 K from a 3x3 / 4x4 array-like (the 4x4 form must be [[K, 0], [0, 1]])."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(where, "intrinsics are not a numeric matrix") from None
    if a.shape == (9,):
        a = a.reshape(3, 3)
    if a.shape == (16,):
        a = a.reshape(4, 4)
    if a.shape == (4, 4):
        a = a[:3, :3]
    if a.shape != (3, 3):
        raise InputError(where, f"intrinsics have shape {a.shape}, expected 3x3 (or 4x4)")
    if not np.all(np.isfinite(a)):
        raise InputError(where, "intrinsics contain inf or NaN")
    if np.abs(a[2] - np.array([0.0, 0.0, 1.0])).max() > 1e-6 or abs(a[1, 0]) > 1e-9:
        raise InputError(where, f"intrinsics are not an upper-triangular pinhole matrix with last row [0, 0, 1]: {a.tolist()}")
    return a


def check_K(K: np.ndarray, size_wh: tuple[int, int], where: str | Path) -> None:
    """Refuse intrinsics that cannot belong to an image of ``size_wh`` (width, height)."""
    w, h = size_wh
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if fx <= 0 or fy <= 0:
        raise InputError(where, f"focal lengths must be positive, got fx={fx:g} fy={fy:g}")
    # A field of view above ~175 degrees or below ~0.5 degrees is not a pinhole video camera.
    for name, f, n in (("fx", fx, w), ("fy", fy, h)):
        if f < n / 25.0 or f > 100.0 * n:
            raise InputError(where, f"focal length {name}={f:g} is implausible for a {w}x{h} image "
                             f"(field of view {math.degrees(2 * math.atan(n / (2 * f))):.2f} degrees); wrong units or wrong image size?")
    if max(fx, fy) / min(fx, fy) > 3.0:
        raise InputError(where, f"fx={fx:g} and fy={fy:g} differ by more than 3x")
    if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        raise InputError(where, f"principal point ({cx:g}, {cy:g}) lies outside the {w}x{h} image; "
                         f"intrinsics for another resolution?")


# ---------------------------------------------------------------------------------------------
# text files


def read_text(path: Path) -> str:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found" if not path.exists() else "not a regular file")
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise InputError(path, f"cannot read ({e.strerror or e})") from None


def content_lines(path: Path, comment: str = "#"):
    """``(line number, stripped line)`` of each non-empty, non-comment line of a text file."""
    for lineno, line in enumerate(read_text(path).splitlines(), 1):
        s = line.strip()
        if s and not s.startswith(comment):
            yield lineno, s


def numeric_rows(path: Path, comment: str = "#") -> list[list[float]]:
    """Whitespace/comma-separated numbers per non-empty, non-comment line."""
    rows = []
    for lineno, s in content_lines(path, comment):
        try:
            rows.append([float(v) for v in re.split(r"[\s,]+", s)])
        except ValueError:
            raise InputError(path, f"line {lineno} is not numeric: {s[:60]!r}") from None
    return rows


def read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A matrix of ``shape`` from a text file (any layout of the right number of values)."""
    vals = [v for row in numeric_rows(path) for v in row]
    n = shape[0] * shape[1]
    if len(vals) != n:
        raise InputError(path, f"has {len(vals)} numbers, expected {n} ({shape[0]}x{shape[1]} matrix)")
    return np.asarray(vals, dtype=np.float64).reshape(shape)


def read_K_file(path: Path) -> np.ndarray:
    """3x3 or 4x4 intrinsics from a text file."""
    vals = [v for row in numeric_rows(path) for v in row]
    if len(vals) not in (9, 16):
        raise InputError(path, f"has {len(vals)} numbers, expected a 3x3 or 4x4 intrinsics matrix")
    return as_K(np.asarray(vals), path)


def read_pose_file(path: Path) -> np.ndarray:
    """A 4x4 pose from a text file. Values are not checked for rigidity here (see finish())."""
    return read_matrix(path, (4, 4))


def natural_key(s: str):
    """Sort key: digit runs compare as numbers (frame2 < frame10)."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(s))]


def list_images(folder: Path, pattern: str = "*") -> list[Path]:
    return sorted((p for p in Path(folder).glob(pattern) if p.suffix.lower() in IMAGE_EXTS and p.is_file()),
                  key=lambda p: natural_key(p.name))


def scale_translation(T: np.ndarray, s: float | None) -> np.ndarray:
    if s is None or s == 1.0:
        return T
    T = np.array(T, dtype=np.float64)
    T[:3, 3] *= s
    return T


# ---------------------------------------------------------------------------------------------
# finishing a sequence


@dataclass
class Skips:
    """Frames dropped while reading, reported once as a summary warning."""

    items: list[tuple[str, str]] = field(default_factory=list)
    strict: bool = False

    def add(self, frame: str, reason: str, path: Path | None = None) -> None:
        if self.strict:
            raise InputError(path, f"frame {frame}: {reason}")
        self.items.append((frame, reason))

    def warn(self, seq_root: Path) -> None:
        if not self.items:
            return
        by_reason: dict[str, list[str]] = {}
        for f, r in self.items:
            by_reason.setdefault(r, []).append(f)
        parts = [f"{len(v)} x {r} (first: {v[0]})" for r, v in by_reason.items()]
        warnings.warn(f"{seq_root}: skipped {len(self.items)} frame(s): " + "; ".join(parts), FrameSkippedWarning, stacklevel=4)


def pick(records: Sequence, opts: ReaderOptions) -> list:
    out = list(records)[opts.start :: opts.stride]
    if opts.max_frames is not None:
        out = out[: opts.max_frames]
    return out


DEPTH_FACTORS = (1000.0, 5000.0, 6553.5, 10.0, 100.0, 1e4, 1e5, 1e6)


def likely_depth_factor(median_m: float) -> float:
    """The common unit factor (1000, 5000, 6553.5, powers of ten, or their inverses) that brings a
    median depth closest to 2 m (log distance)."""
    cands = list(DEPTH_FACTORS) + [1.0 / f for f in DEPTH_FACTORS]
    return min(cands, key=lambda f: abs(math.log(median_m / f / 2.0)))


def check_depth_plausible(depth_m: np.ndarray, path: Path, depth_scale: float) -> None:
    """Refuse a depth map whose median is outside 0.05-50 m (a wrong unit, most likely)."""
    v = depth_m[np.isfinite(depth_m)]
    if v.size == 0:
        return
    med = float(np.median(v))
    if 0.05 <= med <= 50.0:
        return
    f = likely_depth_factor(med)
    hint = {1000.0: " (millimetres read as metres?)", 0.001: " (metres read as millimetres?)"}.get(f, "")
    raise InputError(path, f"median depth {med:.4g} m is implausible (expected 0.05-50 m): the depth scale looks wrong "
                     f"by a factor of about {f:g}{hint}; raw/{depth_scale:g} was used, try depth_scale={depth_scale * f:g}")


def finish(name: str, root: Path, fmt: str, candidates: Iterable[FrameRecord], opts: ReaderOptions,
           skips: Skips | None = None, notes: list[str] | None = None, scale_known: bool = True,
           check_files: bool = True, scale_applied: bool = False, load_color=None, load_depth=None,
           probe_color=None) -> PosedSequence:
    """Validate poses and files, apply start/stride/max_frames, check K and depth scale once.

    ``load_color`` / ``load_depth`` / ``probe_color``: the sequence's loaders where the layout's pixels
    are not one image file per frame (video, archives) or need more than the default loaders
    (confidence masks); the depth-scale check then reads its depth map with ``load_depth``.

    ``opts.scale`` multiplies every translation here (unless the reader already applied it).
    Per-frame faults (non-rigid or non-finite pose, missing colour/depth file) drop the frame with a
    :class:`FrameSkippedWarning` summary and are listed in ``seq.skipped``. An empty result, or
    intrinsics / depth scale that cannot be right, raise :class:`InputError`.
    """
    root = Path(root)
    skips = skips or Skips(strict=opts.strict)
    skips.strict = opts.strict
    valid = []
    for r in candidates:
        if opts.scale is not None and not scale_applied:
            r.world_T_cam = scale_translation(r.world_T_cam, opts.scale)
        why = rigidity_error(r.world_T_cam)
        if why is not None:
            skips.add(r.frame_id, why, r.color_path)
            continue
        valid.append(r)
    chosen = pick(valid, opts)
    records = []
    for r in chosen:
        if check_files and not Path(r.color_path).is_file():
            skips.add(r.frame_id, "colour file missing", r.color_path)
            continue
        if check_files and r.depth_path is not None and not Path(r.depth_path).is_file():
            skips.add(r.frame_id, "depth file missing", r.depth_path)
            continue
        records.append(r)
    skips.warn(root)
    if not records:
        why = f"; {len(skips.items)} frame(s) skipped, e.g. {skips.items[0][0]}: {skips.items[0][1]}" if skips.items else ""
        raise InputError(root, f"no usable frames in this {fmt} sequence{why}")
    # intrinsics checked against the image header of the first frame using each distinct K
    # (one header read per distinct K, no decoding)
    seen: set[tuple] = set()
    for r in records:
        key = (r.K_color.tobytes(), None if r.K_depth is None else r.K_depth.tobytes(),
               None if r.depth_sensor is None else r.depth_sensor.K_33.tobytes())
        if key in seen:
            continue
        seen.add(key)
        if r.color_size is None:
            r.color_size = image_size(r.color_path)
        check_K(r.K_color, r.color_size, r.color_path)
        if r.depth_path is not None and r.depth_sensor is not None:
            check_K(r.depth_sensor.K_33, image_size(r.depth_path), r.depth_path)
        elif r.depth_path is not None and (r.K_depth is not None or r.depth_size is not None):
            if r.depth_size is None:
                r.depth_size = image_size(r.depth_path)
            check_K(r.K_depth if r.K_depth is not None else r.K_color, r.depth_size, r.depth_path)
        if len(seen) > 64:  # per-frame intrinsics (e.g. zooming cameras): the first 64 suffice
            break
    seq = PosedSequence(name=name, root=root, format=fmt, records=records, skipped=list(skips.items),
                        notes=list(notes or []), scale_known=scale_known, load_color=load_color,
                        load_depth=load_depth, probe_color=probe_color)
    with_depth = [r for r in records if r.depth_path is not None]
    if opts.check_depth_scale and with_depth:
        mid = with_depth[len(with_depth) // 2]
        d = load_depth(mid) if load_depth is not None else read_depth(mid.depth_path, mid.depth_scale, mid.depth_invalid)
        check_depth_plausible(d, mid.depth_path, mid.depth_scale)
    return seq


def depth_scale(opts: ReaderOptions, default: float) -> float:
    return float(opts.depth_scale) if opts.depth_scale is not None else default


def resolve_K(opts: ReaderOptions, found: np.ndarray | None, where: Path | str, default: np.ndarray | None = None,
              what: str = "intrinsics") -> np.ndarray:
    """Explicit option > file found in the layout > the layout's default; else an InputError."""
    K = opts.explicit_K()
    if K is not None:
        return K
    if found is not None:
        return found
    if default is not None:
        return default
    raise InputError(where, f"no {what} found; give K=... or fx/fy/cx/cy")


def subfolders_matching(root: Path, test) -> list[Path]:
    try:
        return sorted((p for p in Path(root).iterdir() if p.is_dir() and test(p)), key=lambda p: natural_key(p.name))
    except OSError:
        return []


def choose_subsequence(root: Path, subs: list[Path], opts: ReaderOptions, what: str) -> Path:
    """One of several sequences under a root: ``opts.sequence`` or the only one."""
    names = [p.relative_to(root).as_posix() for p in subs]
    if opts.sequence is not None:
        for p, n in zip(subs, names):
            if opts.sequence in (n, p.name) and (opts.sequence == n or sum(q.name == opts.sequence for q in subs) == 1):
                return p
        raise InputError(root, f"has no {what} {opts.sequence!r}; it holds {', '.join(names) or 'none'}")
    if len(subs) == 1:
        return subs[0]
    raise InputError(root, f"holds {len(subs)} {what}s ({', '.join(names[:6])}{', ...' if len(subs) > 6 else ''}); "
                     f"pick one with sequence=NAME (--sequence) or pass its folder")
