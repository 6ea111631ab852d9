"""The one in-memory representation of a posed RGB(-D) sequence.

A reader returns a :class:`PosedSequence`: a list of lightweight :class:`FrameRecord` (paths,
intrinsics, pose; no pixels) plus loaders. Pixels are read only when a frame is indexed, so nothing
reads the whole sequence into memory.

Conventions:
* ``world_T_cam``: 4x4 float64 camera-to-world pose, OpenCV camera axes (x right, y down, z forward).
* ``K_color`` / ``K_depth``: 3x3 float64 intrinsics for the colour and depth images (integer pixel
  centres, see :mod:`monoprior.geometry.camera`); ``K_depth`` is None when it equals ``K_color`` at
  the same resolution.
* depth: float32 metres, NaN where invalid, in the colour camera; images without lens distortion.
  Readers record a known distortion (``undistort``) or a separate depth camera (``depth_sensor``)
  and the default loaders (:mod:`monoprior.io.sensors`) undistort / register at load time.
* frame id: the colour file's name without extension and without a trailing ``.color``.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator, Sequence

import numpy as np

from ..geometry.distortion import LensDistortion
from .errors import FrameSkippedWarning, InputError

if TYPE_CHECKING:
    from .sensors import DepthSensor


def frame_id_from_path(path: str | Path) -> str:
    """Frame id of a colour file: its name without extension and without a trailing ``.color``."""
    name = Path(path).name
    stem = name.rsplit(".", 1)[0] if "." in name else name
    if stem.endswith(".color"):
        stem = stem[: -len(".color")]
    return stem


@dataclass
class FrameRecord:
    """Everything known about one frame without reading its pixels."""

    frame_id: str
    color_path: Path
    world_T_cam: np.ndarray  # (4, 4) float64, camera-to-world, OpenCV axes
    K_color: np.ndarray  # (3, 3) float64
    color_size: tuple[int, int] | None = None  # (width, height), if known without decoding
    depth_path: Path | None = None
    K_depth: np.ndarray | None = None  # (3, 3), None when equal to K_color
    depth_size: tuple[int, int] | None = None  # (width, height)
    depth_scale: float = 1000.0  # raw value / depth_scale = metres
    depth_invalid: tuple[float, ...] = (0.0,)  # raw values meaning "no depth"
    timestamp: float | None = None
    extra: dict = field(default_factory=dict)
    # lens distortion the loaders remove from the colour image (and from depth registered to it);
    # K_color is its pinhole part and describes the undistorted image (monoprior.io.sensors)
    undistort: LensDistortion | None = None
    # the raw depth image's own camera, when it is not the colour camera: the loaders register depth
    # into the colour camera, so K_depth / depth maps always describe depth in the colour camera
    depth_sensor: "DepthSensor | None" = None


@dataclass
class Frame:
    """A loaded frame."""

    frame_id: str
    image: np.ndarray  # (H, W, 3) uint8 RGB
    world_T_cam: np.ndarray  # (4, 4) float64
    K_color: np.ndarray  # (3, 3) float64 for ``image``
    depth: np.ndarray | None = None  # (Hd, Wd) float32 metres, NaN invalid
    K_depth: np.ndarray | None = None  # (3, 3) for ``depth``; None when equal to K_color
    timestamp: float | None = None
    index: int = -1

    @property
    def cam_T_world(self) -> np.ndarray:
        return np.linalg.inv(self.world_T_cam)

    @property
    def depth_K(self) -> np.ndarray:
        """Intrinsics of the depth image (``K_depth`` or ``K_color``)."""
        return self.K_color if self.K_depth is None else self.K_depth

    @property
    def depth_mask(self) -> np.ndarray | None:
        return None if self.depth is None else np.isfinite(self.depth)


@dataclass
class PosedSequence:
    """A lazily loaded posed sequence. Index it to get a :class:`Frame`."""

    name: str
    root: Path
    format: str
    records: list[FrameRecord]
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (frame id or file, reason)
    notes: list[str] = field(default_factory=list)  # reader remarks (e.g. "scale is arbitrary")
    scale_known: bool = True  # False for e.g. COLMAP without --scale
    load_color: Callable[[FrameRecord], np.ndarray] | None = None
    load_depth: Callable[[FrameRecord], np.ndarray | None] | None = None
    # a cheap check that a frame's colour image can be used, without decoding it (raises InputError);
    # None: there is none, frames are decoded to find out. The default loader's checks the file header.
    probe_color: Callable[[FrameRecord], None] | None = None

    def __post_init__(self):
        if self.load_color is None or self.load_depth is None:
            from .sensors import load_color, load_depth, probe_color

            if self.load_color is None and self.probe_color is None:
                self.probe_color = probe_color
            self.load_color = self.load_color or load_color
            self.load_depth = self.load_depth or load_depth

    def __len__(self) -> int:
        return len(self.records)

    @property
    def frame_ids(self) -> list[str]:
        return [r.frame_id for r in self.records]

    @property
    def has_depth(self) -> bool:
        return any(r.depth_path is not None for r in self.records)

    def index_of(self, frame_id: str) -> int:
        for i, r in enumerate(self.records):
            if r.frame_id == frame_id:
                return i
        raise KeyError(frame_id)

    def __getitem__(self, i: int) -> Frame:
        """Load frame ``i``. Raises :class:`InputError` when its files cannot be read."""
        r = self.records[i]
        image = self.load_color(r)
        depth = self.load_depth(r) if r.depth_path is not None else None
        return Frame(
            frame_id=r.frame_id,
            image=image,
            world_T_cam=r.world_T_cam,
            K_color=r.K_color,
            depth=depth,
            K_depth=r.K_depth,
            timestamp=r.timestamp,
            index=i,
        )

    def iter_frames(self, indices: Sequence[int] | None = None, skip_bad: bool = True) -> Iterator[Frame]:
        """Yield loaded frames; a frame whose files fail to load is skipped with a warning."""
        for i in range(len(self)) if indices is None else indices:
            try:
                yield self[i]
            except InputError as e:
                if not skip_bad:
                    raise
                self.skipped.append((self.records[i].frame_id, str(e)))
                warnings.warn(f"skipping frame {self.records[i].frame_id}: {e}", FrameSkippedWarning, stacklevel=2)

    def poses(self) -> np.ndarray:
        """(N, 4, 4) camera-to-world poses."""
        return np.stack([r.world_T_cam for r in self.records]) if self.records else np.zeros((0, 4, 4))

    def subset(self, indices: Sequence[int]) -> "PosedSequence":
        """A sequence of the given frames (same loaders)."""
        return dataclasses.replace(self, records=[self.records[i] for i in indices], skipped=list(self.skipped))


def parse_numbers(value, count: int | tuple[int, ...], what: str, form: str) -> list[str]:
    """The ``count`` (or one of the counts) comma- or space-separated fields of an option (a string or a
    sequence); InputError naming ``what`` and its ``form`` otherwise."""
    parts = value.replace(" ", ",").strip(",").split(",") if isinstance(value, str) else list(value)
    parts = [str(v).strip() for v in parts if str(v).strip() != ""]
    if len(parts) not in ((count,) if isinstance(count, int) else tuple(count)):
        raise InputError(None, f"{what} must be '{form}', got {value!r}")
    return parts


def parse_crop(value) -> tuple[int, int, int, int] | None:
    """``"x,y,w,h"`` (or a 4-sequence) of a colour-image crop -> ints; None for None. InputError when
    it is not four integers with positive width and height and a non-negative corner."""
    if value is None:
        return None
    try:
        x, y, w, h = (int(v) for v in parse_numbers(value, 4, "crop", "x,y,w,h"))
    except ValueError:
        raise InputError(None, f"crop must be 'x,y,w,h' in colour pixels, got {value!r}") from None
    if x < 0 or y < 0 or w < 1 or h < 1:
        raise InputError(None, f"crop must have x, y >= 0 and w, h >= 1, got {value!r}")
    return x, y, w, h


def crop_sequence(seq: PosedSequence, crop: tuple[int, int, int, int]) -> PosedSequence:
    """The sequence with every colour image cropped to ``crop = (x, y, w, h)`` (after undistortion) and
    ``K_color`` moved with it (``cx - x``, ``cy - y``). Depth is not cropped: each record's ``K_depth``
    and ``depth_size`` become the uncropped depth camera's, so a depth map (GT, a sensor prior) is
    still read whole and seen through its own intrinsics. InputError when the crop leaves the first
    frame's image."""
    from .images import image_size
    from .sensors import depth_intrinsics

    x, y, w, h = crop
    if not seq.records:
        return seq
    r0 = seq.records[0]
    cw, ch = r0.color_size or image_size(r0.color_path)
    if x + w > cw or y + h > ch:
        raise InputError(r0.color_path, f"crop {x},{y},{w},{h} leaves the {cw}x{ch} colour image")
    depth_hw = None
    if seq.has_depth:
        first = next((r for r in seq.records if r.depth_path is not None), None)
        if first.K_depth is None:
            d = seq.load_depth(first)
            depth_hw = None if d is None else d.shape[:2]
    recs = []
    for r in seq.records:
        K = r.K_color.copy()
        K[0, 2] -= x
        K[1, 2] -= y
        kw = {}
        if r.depth_path is not None and r.K_depth is None and depth_hw is not None:
            kw = dict(K_depth=depth_intrinsics(r, depth_hw), depth_size=(int(depth_hw[1]), int(depth_hw[0])))
        recs.append(dataclasses.replace(r, K_color=K, color_size=(w, h), **kw))
    load_color = seq.load_color

    def cropped_color(rec):
        img = load_color(rec)
        if img.shape[0] < y + h or img.shape[1] < x + w:
            raise InputError(rec.color_path, f"is {img.shape[1]}x{img.shape[0]}: crop {x},{y},{w},{h} leaves it")
        return np.ascontiguousarray(img[y:y + h, x:x + w])

    return _with_records(seq, recs, f"colour images cropped to {w}x{h} at ({x}, {y}) (--crop); depth read whole", cropped_color)


def _with_records(seq: PosedSequence, recs: list, note: str, load_color=None) -> PosedSequence:
    """The sequence with ``recs`` (the same frames, described otherwise) in place of its records, each
    frame's pixels loaded through its record as read (its undistortion and depth registration unchanged):
    by ``load_color`` (a loader of the record as read; default the sequence's own) and the sequence's
    depth loader and probe; ``note`` added to its notes."""
    as_read = {r.frame_id: r for r in seq.records}
    load_color = load_color or seq.load_color
    load_depth, probe = seq.load_depth, seq.probe_color

    def original(rec):
        return as_read.get(rec.frame_id, rec)

    return dataclasses.replace(
        seq, records=recs, load_color=lambda rec: load_color(original(rec)), load_depth=lambda rec: load_depth(original(rec)),
        probe_color=None if probe is None else (lambda rec: probe(original(rec))), notes=[*seq.notes, note])


def parse_pose_noise(value) -> tuple[float, float, float] | None:
    """``"t_m,r_deg[,frames]"`` (or a 2- or 3-sequence) of :func:`perturb_poses` -> floats (frames 0 when
    not given); None for None."""
    if value is None:
        return None
    form = "metres,degrees[,frames]"
    try:
        vals = [float(v) for v in parse_numbers(value, (2, 3), "pose_noise", form)]
    except ValueError:
        raise InputError(None, f"pose_noise must be '{form}', got {value!r}") from None
    t, r, c = (*vals, 0.0)[:3]
    if not all(np.isfinite(v) and v >= 0 for v in (t, r, c)):
        raise InputError(None, f"pose_noise must be numbers >= 0 ('{form}'), got {value!r}")
    return t, r, c


def correlated_noise(rng, n: int, corr_frames: float) -> np.ndarray:
    """``(n, 3)`` standard Gaussian noise, independent per frame (``corr_frames`` 0) or correlated along
    the frames: white noise filtered by a Gaussian of ``corr_frames`` frames (std), rescaled so that
    each frame's noise stays standard (unit variance per axis)."""
    x = rng.standard_normal((n, 3))
    if corr_frames <= 0 or n < 2:
        return x
    half = int(np.ceil(4 * corr_frames))
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / corr_frames) ** 2)
    k /= np.sqrt((k ** 2).sum())
    pad = rng.standard_normal((n + 2 * half, 3))
    return np.stack([np.convolve(pad[:, a], k, mode="valid") for a in range(3)], axis=1)


def misstate_focal(seq: PosedSequence, factor: float) -> PosedSequence:
    """The sequence as an estimator sees it with wrong focal lengths (a robustness study: nominal instead
    of calibrated intrinsics): every record's ``K_color`` and ``K_depth`` with fx and fy times ``factor``
    about their principal points. The pixels load as read (undistortion and depth registration through
    the records as read), and since both cameras scale alike the GT's pixels still meet the colour
    image's where they did (a depth map in the colour camera is compared by a resize; one in its own
    camera, e.g. a phone's LiDAR map, through the two K, whose ratio is kept). InputError for a separate
    depth sensor (7-Scenes' raw depth: its registration needs the true intrinsics)."""
    if any(r.depth_sensor is not None for r in seq.records):
        raise InputError(seq.root, "focal_error needs depth in the colour camera (or none): this layout registers "
                         "depth from a separate sensor")
    f = float(factor)

    def scaled(K):
        if K is None:
            return None
        K = np.array(K, dtype=np.float64, copy=True)
        K[0, 0] *= f
        K[1, 1] *= f
        return K

    recs = [dataclasses.replace(r, K_color=scaled(r.K_color), K_depth=scaled(r.K_depth)) for r in seq.records]
    return _with_records(seq, recs, f"focal lengths given times {f:g} (--focal-error; pixels and GT as read)")


def perturb_poses(seq: PosedSequence, sigma_t_m: float, sigma_r_deg: float, corr_frames: float = 0.0,
                  seed: int = 0) -> PosedSequence:
    """The sequence with seeded Gaussian noise on every pose (a robustness study: how an estimator
    degrades with tracking or SfM error): each camera centre moves by ``sigma_t_m`` metres per axis,
    each camera rotates by a random axis-angle of ``sigma_r_deg`` degrees per component
    (``world_T_cam[:3, :3] @ R``); independently per frame, or with ``corr_frames`` > 0 correlated over
    about that many frames (:func:`correlated_noise`: a tracker's error drifts rather than jitters, so
    nearby frames share most of it and trajectory smoothing cannot remove it). The pixels and GT depth
    are untouched."""
    from ..geometry.poses import so3_exp_np

    rng = np.random.default_rng(int(seed))
    n = len(seq.records)
    if corr_frames > 0:
        w_all = np.deg2rad(float(sigma_r_deg)) * correlated_noise(rng, n, corr_frames)
        t_all = float(sigma_t_m) * correlated_noise(rng, n, corr_frames)
    recs = []
    for i, r in enumerate(seq.records):
        if corr_frames > 0:
            w, dt = w_all[i], t_all[i]
        else:  # the independent case draws as it always has (same seed, same poses)
            w = np.deg2rad(float(sigma_r_deg)) * rng.standard_normal(3)
            dt = float(sigma_t_m) * rng.standard_normal(3)
        T = np.array(r.world_T_cam, dtype=np.float64, copy=True)
        T[:3, :3] = T[:3, :3] @ so3_exp_np(w)
        T[:3, 3] += dt
        recs.append(dataclasses.replace(r, world_T_cam=T))
    how = f", correlated over {corr_frames:g} frames" if corr_frames > 0 else ""
    return dataclasses.replace(seq, records=recs, notes=[*seq.notes, f"poses perturbed: {sigma_t_m:g} m, {sigma_r_deg:g} deg "
                                                       f"per axis{how}, seed {seed} (--pose-noise)"])


def smoothing_window(half_window: int, causal: bool = False) -> str:
    """The smoothing's window in words (the sequence's notes): ``"7 frames"``, causal ``"the 7 frames up to each"``."""
    n = f"{2 * int(half_window) + 1} frames"
    return f"the {n} up to each" if causal else n


def smooth_poses(seq: PosedSequence, half_window: int, causal: bool = False) -> PosedSequence:
    """The sequence with each pose replaced by a local quadratic fit over its ``2 * half_window + 1``
    neighbouring frames, or with ``causal`` the ``2 * half_window + 1`` frames up to it
    (:func:`monoprior.geometry.poses.smooth_trajectory_np`): independent per-frame jitter of tracked or
    reconstructed poses shrinks, smooth motion is kept (``--smooth-poses``, ``--smooth-causal``)."""
    from ..geometry.poses import smooth_trajectory_np

    if int(half_window) <= 0 or len(seq.records) < 4:
        return seq
    T = smooth_trajectory_np(np.stack([r.world_T_cam for r in seq.records]), int(half_window), causal=causal)
    recs = [dataclasses.replace(r, world_T_cam=T[i]) for i, r in enumerate(seq.records)]
    flags = "--smooth-poses, --smooth-causal" if causal else "--smooth-poses"
    note = f"poses smoothed over {smoothing_window(half_window, causal)} ({flags})"
    return dataclasses.replace(seq, records=recs, notes=[*seq.notes, note])
