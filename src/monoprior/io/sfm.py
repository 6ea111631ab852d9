"""Poses for a video or a folder of images that has none: structure from motion with pycolmap
(``monoprior run VIDEO.mp4`` / ``monoprior run IMAGE_DIR``; the ``sfm`` extra).

1. **Frames.** A video is sampled by motion (:func:`sample_video`): a frame is kept when the grey
   image (at 80 px wide) differs from the last kept one by ``motion_threshold`` (mean absolute
   difference, 0-1), or ``max_gap`` frames after it, and blurred frames (a low variance of the
   Laplacian against their neighbours) are passed over; an image folder gives its images in natural
   order (evenly thinned to ``max_frames``). They are written (video) or linked (images) under
   ``OUT/sfm/images``.
2. **SfM** (:func:`run_sfm`), all on the CPU: SIFT features (one camera for every frame: the given
   ``K``, or a SIMPLE_RADIAL camera that the mapper estimates and refines), sequential matching
   (``overlap`` neighbours, quadratic overlap for loop candidates: no vocabulary tree to download),
   incremental mapping that may give several models. Each model is written as a COLMAP text model
   ``OUT/sfm/sparse/<k>/`` (largest first), with ``OUT/sfm/sfm.json`` (the frames, the models,
   which frames got no pose, the seconds). A later run with the same inputs and options reuses it.
3. The run then reads model 0 with the COLMAP reader (its distortion removed at load) and sets its
   metric scale from the prior (:mod:`monoprior.pipeline.sfm`).

A failure (too little motion, too few matches, no model) is an :class:`~monoprior.io.errors.InputError`
that says what to try.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .atomic import atomic_path, write_json_atomic
from .errors import InputError
from .frame_selection import evenly_spaced

VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
SFM_VERSION = 1


@dataclass(frozen=True)
class SfMConfig:
    """Options of the structure-from-motion stage (module docstring)."""

    max_frames: int = 300  # more frames than this are thinned evenly
    first: int | None = None  # only the first N images (an image folder) or kept frames (a video): --max-frames
    motion_threshold: float = 0.04  # video: mean |grey difference| since the last kept frame
    max_gap: int = 30  # video: a frame is kept at least every max_gap frames
    K: tuple | None = None  # (fx, fy, cx, cy) in this project's pixel centres, when known: held fixed
    max_features: int = 4096
    overlap: int = 10  # sequential matching: each frame with its next `overlap` frames (and quadratic steps)
    threads: int = 1
    min_model_frames: int = 10  # smaller models are dropped (their frames count as without pose)
    seed: int = 0

    def __post_init__(self):
        if self.max_frames < 3:
            raise ValueError(f"SfM needs max_frames >= 3, got {self.max_frames}")
        if self.K is not None and len(self.K) != 4:
            raise ValueError(f"SfM K must be (fx, fy, cx, cy), got {self.K}")


@dataclass
class SfMResult:
    """What :func:`run_sfm` made under ``root`` (``OUT/sfm``)."""

    root: Path
    frames: list[str]  # image names given to the mapper, in order
    models: list[dict] = field(default_factory=list)  # largest first: dir, frames, points, reprojection_px
    unposed: list[str] = field(default_factory=list)  # frames in no kept model
    seconds: dict = field(default_factory=dict)

    @property
    def image_dir(self) -> Path:
        return self.root / "images"

    def model_dir(self, k: int = 0) -> Path:
        return self.root / "sparse" / str(k)

    def summary(self) -> str:
        sizes = " + ".join(str(len(m["frames"])) for m in self.models)
        s = f"SfM posed {len(self.models[0]['frames'])} of {len(self.frames)} frames in model 0"
        if len(self.models) > 1:
            s += f" (models: {sizes}, in {self.root / 'sparse'}; model 0 runs in OUT, each other one in OUT/models/<k>)"
        if self.unposed:
            s += f"; {len(self.unposed)} frame(s) got no pose"
        return s + f" ({sum(self.seconds.values()):.0f} s)"


def is_unposed_input(path: str | Path) -> bool:
    """A video file, or a folder whose layout no reader knows but that holds images."""
    p = Path(path)
    if p.is_file():
        return p.suffix.lower() in VIDEO_SUFFIXES
    if not p.is_dir():
        return False
    from .readers import detect_format

    try:
        detect_format(p, look_below=False)
        return False
    except InputError:
        return any(q.suffix.lower() in IMAGE_SUFFIXES for q in p.iterdir() if q.is_file())


def _need_pycolmap(path):
    from .optional import import_pycolmap

    return import_pycolmap(path, "has no poses, and estimating them", " (or give the poses: docs/formats.md)")


def _small_grey(img_hw3: np.ndarray, width: int = 80) -> np.ndarray:
    h, w = img_hw3.shape[:2]
    step = max(1, w // width)
    g = img_hw3[::step, ::step].astype(np.float32).mean(-1) / 255.0
    return g - g.mean()


def _sharpness(grey: np.ndarray) -> float:
    lap = grey[1:-1, 2:] + grey[1:-1, :-2] + grey[2:, 1:-1] + grey[:-2, 1:-1] - 4 * grey[1:-1, 1:-1]
    return float(lap.var())


def sample_video(path: Path, out_dir: Path, cfg: SfMConfig, log=None) -> list[str]:
    """Frames of a video chosen by motion (module docstring), written as ``frame_NNNNNN.jpg``."""
    import imageio.v3 as iio

    from .video import video_frames

    vf = video_frames(path)
    n = len(vf)
    if n < 3:
        raise InputError(path, f"has {n} frame(s): SfM needs a moving camera over at least 3")
    out_dir.mkdir(parents=True, exist_ok=True)
    kept: list[int] = []
    last = None
    pending = None  # (index, grey, sharpness) of the best candidate since the threshold was crossed
    for i in range(n):
        img = vf[i]
        g = _small_grey(img)
        if last is None:
            kept.append(i)
            last = (i, g, img)
            continue
        moved = float(np.abs(g - last[1]).mean()) >= cfg.motion_threshold or i - last[0] >= cfg.max_gap
        if not moved:
            continue
        sharp = _sharpness(g)
        if pending is None:
            pending = (i, g, img, sharp)
            if i + 1 < n:
                continue
        elif sharp > pending[3]:
            pending = (i, g, img, sharp)  # the sharper of two consecutive candidates
        j, gj, imgj, _ = pending
        kept.append(j)
        last = (j, gj, imgj)
        pending = None
        if cfg.first is not None and len(kept) >= cfg.first:
            break
    if len(kept) > cfg.max_frames:
        kept = evenly_spaced(kept, cfg.max_frames)
    names = []
    for i in kept:
        name = f"frame_{i:06d}.jpg"
        dst = out_dir / name
        if not dst.is_file():
            with atomic_path(dst) as tmp:
                iio.imwrite(tmp, vf[i], extension=".jpg", quality=95)
        names.append(name)
    if log:
        log(f"video: {len(names)} of {n} frames kept by motion")
    return names


def link_images(folder: Path, out_dir: Path, cfg: SfMConfig) -> list[str]:
    """The folder's images in natural order (evenly thinned to ``max_frames``), linked into ``out_dir``."""
    from .readers._common import natural_key

    files = sorted((q for q in folder.iterdir() if q.is_file() and q.suffix.lower() in IMAGE_SUFFIXES),
                   key=lambda q: natural_key(q.name))
    if cfg.first is not None:
        files = files[: cfg.first]
    if len(files) < 3:
        raise InputError(folder, f"has {len(files)} image(s): SfM needs a moving camera over at least 3")
    if len(files) > cfg.max_frames:
        files = evenly_spaced(files, cfg.max_frames)
    out_dir.mkdir(parents=True, exist_ok=True)
    for q in files:
        dst = out_dir / q.name
        if dst.is_symlink() or dst.exists():
            if dst.resolve() == q.resolve():
                continue
            dst.unlink()
        try:
            dst.symlink_to(q.resolve())
        except OSError:  # a file system without links
            import shutil

            shutil.copyfile(q, dst)
    return [q.name for q in files]


def _fingerprint(path: Path, cfg: SfMConfig) -> dict:
    p = Path(path).resolve()
    st = p.stat()
    listing = sorted(q.name for q in p.iterdir()) if p.is_dir() else [p.name]
    fp = {"version": SFM_VERSION, "input": str(p), "size": st.st_size if p.is_file() else len(listing),
          "mtime": st.st_mtime if p.is_file() else None, "listing": listing[:5000], "config": asdict(cfg)}
    return json.loads(json.dumps(fp))  # as sfm.json stores it (tuples become lists)


def match_sequential(pycolmap, db: Path, overlap: int, threads: int) -> None:
    """pycolmap's sequential matching on the CPU, with geometric verification: each image with its next
    ``overlap`` images and quadratic steps beyond, no loop detection (no vocabulary tree to download)."""
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = int(overlap)
    pairing.quadratic_overlap = True
    pairing.loop_detection = False
    match = pycolmap.FeatureMatchingOptions()
    match.num_threads = int(threads)
    match.use_gpu = False
    pycolmap.match_sequential(db, matching_options=match, pairing_options=pairing, device=pycolmap.Device.cpu)


def run_sfm(path: str | Path, root: str | Path, cfg: SfMConfig | None = None, log=None) -> SfMResult:
    """Frames, SfM and the models under ``root`` (module docstring); reused when ``root/sfm.json``
    was made from the same input with the same options."""
    cfg = cfg or SfMConfig()
    path, root = Path(path), Path(root)
    pycolmap = _need_pycolmap(path)
    fp = _fingerprint(path, cfg)
    done = root / "sfm.json"
    if done.is_file():
        try:
            d = json.loads(done.read_text())
            if d.get("fingerprint") == fp and all((root / m["dir"]).is_dir() for m in d["models"]):
                if log:
                    log(f"SfM: reusing {done}")
                return SfMResult(root, d["frames"], d["models"], d["unposed"], d["seconds"])
        except (ValueError, KeyError, TypeError):
            pass
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    images = root / "images"
    frames = sample_video(path, images, cfg, log) if path.is_file() else link_images(path, images, cfg)
    seconds = {"frames": time.perf_counter() - t0}
    db = root / "database.db"
    db.unlink(missing_ok=True)
    reader = pycolmap.ImageReaderOptions()
    if cfg.K is not None:
        fx, fy, cx, cy = (float(v) for v in cfg.K)
        reader.camera_model = "PINHOLE"
        reader.camera_params = f"{fx},{fy},{cx + 0.5},{cy + 0.5}"  # COLMAP's pixel centres are at +0.5
    else:
        reader.camera_model = "SIMPLE_RADIAL"
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = int(cfg.threads)
    ext.use_gpu = False
    ext.sift.max_num_features = int(cfg.max_features)
    t = time.perf_counter()
    pycolmap.extract_features(db, images, image_names=frames, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=ext, device=pycolmap.Device.cpu)
    seconds["features"] = time.perf_counter() - t
    t = time.perf_counter()
    match_sequential(pycolmap, db, cfg.overlap, cfg.threads)
    seconds["matching"] = time.perf_counter() - t
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = int(cfg.threads)
    opts.random_seed = int(cfg.seed)
    opts.min_model_size = int(cfg.min_model_frames)
    if cfg.K is not None:
        opts.ba_refine_focal_length = False
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = False
    t = time.perf_counter()
    scratch = root / "mapper"
    scratch.mkdir(exist_ok=True)
    recs = pycolmap.incremental_mapping(db, images, scratch, options=opts)
    seconds["mapping"] = time.perf_counter() - t
    kept = sorted((r for r in recs.values() if r.num_reg_images() >= cfg.min_model_frames), key=lambda r: -r.num_reg_images())
    if not kept:
        biggest = max((r.num_reg_images() for r in recs.values()), default=0)
        raise InputError(path, f"SfM found no model of {cfg.min_model_frames}+ frames (largest: {biggest} of {len(frames)}): "
                         "too little camera motion or too few matches. Try: more camera translation (not only rotation), "
                         "a slower camera (less blur), more texture, a lower --sfm-motion for video, or give the intrinsics (--K)")
    models = []
    for k, r in enumerate(kept):
        d = root / "sparse" / str(k)
        d.mkdir(parents=True, exist_ok=True)
        r.write_text(str(d))
        names = sorted(img.name for img in r.images.values() if img.has_pose)
        models.append({"dir": str(d.relative_to(root)), "frames": names, "points": int(r.num_points3D()),
                       "reprojection_px": float(r.compute_mean_reprojection_error())})
    posed = {n for m in models for n in m["frames"]}
    unposed = [f for f in frames if f not in posed]
    result = SfMResult(root, frames, models, unposed, {k: round(v, 2) for k, v in seconds.items()})
    write_json_atomic(done, {"fingerprint": fp, "frames": frames, "models": models, "unposed": unposed, "seconds": result.seconds})
    db.unlink(missing_ok=True)
    return result


def sparse_depths(model_dir: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per image name of a COLMAP text model: ``(uv_n2, depth_n)``, the pixels (this project's pixel
    centres, in the distorted image) of its points that have a 3-D point, and that point's depth in
    the camera (the model's units). Read from ``images.txt`` and ``points3D.txt`` (no pycolmap)."""
    from ..geometry.poses import pose_from_tq_np

    model_dir = Path(model_dir)
    pts = {}
    with open(model_dir / "points3D.txt") as f:
        for line in f:
            if line.startswith("#") or not line.strip():
                continue
            v = line.split()
            pts[int(v[0])] = np.array([float(v[1]), float(v[2]), float(v[3])])
    out = {}
    with open(model_dir / "images.txt") as f:
        lines = [ln for ln in f if not ln.startswith("#")]
    for head, obs in zip(lines[0::2], lines[1::2]):
        v = head.split()
        if len(v) < 10:
            continue
        qw, qx, qy, qz, tx, ty, tz = (float(x) for x in v[1:8])
        cam_T_world = pose_from_tq_np([tx, ty, tz], [qx, qy, qz, qw])
        R, t = cam_T_world[:3, :3], cam_T_world[:3, 3]
        o = obs.split()
        uv, depth = [], []
        for j in range(0, len(o) - 2, 3):
            pid = int(o[j + 2])
            if pid < 0 or pid not in pts:
                continue
            z = float((R @ pts[pid] + t)[2])
            if z > 0:
                uv.append((float(o[j]) - 0.5, float(o[j + 1]) - 0.5))
                depth.append(z)
        out[" ".join(v[9:])] = (np.asarray(uv, dtype=np.float64).reshape(-1, 2), np.asarray(depth, dtype=np.float64))
    return out


__all__ = ["IMAGE_SUFFIXES", "SfMConfig", "SfMResult", "VIDEO_SUFFIXES", "is_unposed_input", "link_images", "match_sequential", "run_sfm",
           "sample_video", "sparse_depths"]
