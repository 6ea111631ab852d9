"""Refine a posed sequence's poses against its own images: SIFT tracks and a bundle adjustment that
holds every pose near its given value (``monoprior run SEQ --refine-poses``; the ``sfm`` extra).

The plane sweep, and the default's metric scale with it, read a tenth of a degree of rotation error
between two views as a pixel of misalignment; trackers (ARKit, a headset, a visual odometry) and
reconstructions leave that much per frame. This stage makes the relative poses agree with the images
and leaves the rest as given:

1. **Frames.** At most ``max_frames`` of the sequence, evenly spaced (``io.frame_selection.evenly_spaced``),
   decoded as the run decodes them (undistorted), their longer side at most ``max_side`` pixels, written
   under ``WORK/images``.
2. **Tracks.** pycolmap's SIFT (one camera per distinct K, held fixed) and sequential matching
   (``overlap`` neighbours, quadratic steps, geometric verification); the verified matches joined into
   tracks (connected components; a track that meets one image twice is dropped), each track of at
   least ``min_track`` images triangulated from the given poses (``geometry.bundle.triangulate_tracks_np``).
3. **Adjustment.** ``geometry.bundle.bundle_adjust_np``: robust reprojection error plus a prior of
   ``sigma_rot_deg`` / ``sigma_centre_m`` per pose, so the world frame and its metric scale stay the
   given ones and a frame with nothing to match keeps its pose. With ``refine_focal`` also one focal-length
   factor per distinct K (its ``fx``, ``fy`` times it, the principal point kept; prior ``sigma_focal``), for
   intrinsics that are nominal rather than calibrated. Twice: the observations the first
   round leaves more than ``outlier_px`` off are dropped, and a frame left with fewer than
   ``min_frame_observations`` keeps its given pose. Frames between the thinned ones get
   their neighbours' corrections interpolated.
4. ``WORK/refined.json`` (written atomically) keeps the poses (and focal factors) with a fingerprint of the given poses,
   intrinsics and options: a rerun or a resumed run reuses it.

Too few tracks (under ``min_points`` points) leaves the poses as given, with the reason in the result.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from .atomic import write_json_atomic
from .errors import InputError
from .frame_selection import evenly_spaced
from .sfm import match_sequential

FOCAL_ROUNDS = 4  # refine_focal: triangulations with the focal lengths found so far, at most
FOCAL_TOLERANCE = 1e-3  # refine_focal: a round that moves every focal factor by less (in log) is the last
REFINE_VERSION = 2  # 2: the Levenberg-Marquardt adjustment (a record of scipy's solver is not reused)
RECORD = "refined.json"  # under the work folder: the poses, their fingerprint and the result


@dataclass(frozen=True)
class PoseRefineOptions:
    """Options of the pose refinement (module docstring)."""

    max_frames: int = 300  # more frames than this are thinned evenly; the others get interpolated corrections
    max_side: int = 640  # images are matched with their longer side at most this (K scaled with them)
    max_features: int = 2048
    overlap: int = 8  # sequential matching: each frame with its next `overlap` frames (and quadratic steps)
    min_track: int = 3  # images a track must span to be adjusted
    min_points: int = 50  # fewer triangulated points: the poses stay as given
    sigma_rot_deg: float = 0.5  # how far each given rotation is taken to be off
    sigma_centre_m: float = 0.005  # how far each given camera centre is taken to be off (the sequence's units)
    loss_px: float = 1.0  # robust loss scale, pixels at the matched size
    outlier_px: float = 3.0  # observations further off than this after the first round are dropped for the second
    min_frame_observations: int = 15  # a frame left with fewer keeps its given pose
    max_iterations: int = 50  # Levenberg-Marquardt steps per adjustment round
    threads: int = 1  # feature extraction and matching (the run's --threads); above 1 faster, and the poses vary run to run by hundredths of a mm
    refine_focal: bool = False  # also one focal-length factor per distinct K (fx, fy times it, the principal point kept)
    sigma_focal: float = 0.1  # with refine_focal: how far (a fraction, in log) the given focal lengths are taken to be off

    def __post_init__(self):
        for name in ("max_frames", "max_side", "max_features", "overlap", "min_track", "min_points", "max_iterations", "threads",
                     "min_frame_observations"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"pose refinement {name} must be >= 1, got {getattr(self, name)}")
        if self.min_track < 2:
            raise ValueError(f"pose refinement min_track must be >= 2, got {self.min_track}")
        for name in ("sigma_rot_deg", "sigma_centre_m", "loss_px", "outlier_px", "sigma_focal"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"pose refinement {name} must be a positive number, got {v}")


@dataclass
class PoseRefineResult:
    """What the refinement did: ``refined`` False (with ``why``) when the poses stay as given."""

    refined: bool
    why: str = ""
    frames: int = 0  # frames adjusted (the others interpolated)
    points: int = 0
    observations: int = 0
    reprojection_px: tuple[float, float] = (0.0, 0.0)  # median before / after, at the matched size
    rotation_deg: float = 0.0  # median correction of the adjusted frames
    centre_mm: float = 0.0  # median centre shift (the sequence's units x 1000)
    focal_factor: list = field(default_factory=list)  # with refine_focal: each distinct K's factor on fx, fy (in the order of first use)
    focal_std: list = field(default_factory=list)  # its standard deviation (near sigma_focal: the motion does not tell it)
    seconds: dict = field(default_factory=dict)
    steps: int = 0  # Levenberg-Marquardt steps, both rounds
    converged: bool = True  # False: the last round stopped at max_iterations
    reused: bool = False

    def line(self) -> str:
        if not self.refined:
            return f"poses as given ({self.why})"
        b, a = self.reprojection_px
        return (f"poses refined by bundle adjustment over {self.frames} frames ({self.points} points, {self.observations} "
                f"observations): median reprojection {b:.2f} -> {a:.2f} px, median correction {self.rotation_deg:.3f} deg, "
                f"{self.centre_mm:.2f} mm" + "".join(f", focal lengths x {f:.4f} (+- {s:.4f})"
                                                    for f, s in zip(self.focal_factor, self.focal_std))
                + (f", in {self.seconds['total']:.0f} s" if "total" in self.seconds else "")
                + ("" if self.converged else f"; not converged in {self.steps} steps"))

    def as_dict(self) -> dict:
        d = asdict(self)
        d["reprojection_px"] = list(self.reprojection_px)
        d["line"] = self.line()
        return d


def _need_pycolmap():
    from .optional import import_pycolmap

    return import_pycolmap(None, "--refine-poses")


def _fingerprint(seq, opts: PoseRefineOptions) -> str:
    h = hashlib.sha256()
    # the threads change the time; above one also the poses, by hundredths of a millimetre (pycolmap's matching
    # is not deterministic across threads: tests/test_pose_refine.py), so a record made with other threads is reused
    options = {k: v for k, v in asdict(opts).items() if k != "threads"}
    if not opts.refine_focal:  # a record made before the option existed is reused
        options = {k: v for k, v in options.items() if k not in ("refine_focal", "sigma_focal")}
    h.update(json.dumps({"version": REFINE_VERSION, "options": options, "format": seq.format}, sort_keys=True).encode())
    for r in seq.records:
        h.update(r.frame_id.encode())
        h.update(np.ascontiguousarray(r.world_T_cam, np.float64).tobytes())
        h.update(np.ascontiguousarray(r.K_color, np.float64).tobytes())
    return h.hexdigest()


def apply_poses(seq, world_T_cam_n44: np.ndarray, note: str, focal_factor_n: np.ndarray | None = None):
    """The sequence with every record's pose replaced (in order), the note added; with ``focal_factor_n``
    every record's focal lengths (``K_color``'s and ``K_depth``'s fx, fy: a depth map's K keeps its ratio
    to the colour camera's) times its factor."""
    from ..geometry.bundle import scaled_focal_np

    def scaled(K, f):
        return K if K is None or f == 1.0 else scaled_focal_np(np.asarray(K, float)[None], np.array([f]))[0]

    factors = np.ones(len(seq.records)) if focal_factor_n is None else np.asarray(focal_factor_n, float)
    recs = [replace(r, world_T_cam=np.array(T, float), K_color=scaled(r.K_color, f), K_depth=scaled(r.K_depth, f))
            for r, T, f in zip(seq.records, world_T_cam_n44, factors)]
    return replace(seq, records=recs, notes=[*seq.notes, note])


def _intrinsics_key(K) -> tuple:
    """What makes two records one camera for the focal factor: their fx, fy, cx, cy."""
    K = np.asarray(K, float)
    return tuple(np.round(K[[0, 1, 0, 1], [0, 1, 2, 2]], 6))


def _tracks(db_path: Path, image_ids: dict, min_track: int):
    """``(obs_image_id, obs_uv, obs_track, n_tracks)`` from the verified matches of a COLMAP database."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    pycolmap = _need_pycolmap()
    db = pycolmap.Database.open(str(db_path))
    try:
        ids = sorted(image_ids)
        kps = {i: np.asarray(db.read_keypoints(i))[:, :2] - 0.5 for i in ids}  # COLMAP's pixel centres are at +0.5
        offset, total = {}, 0
        for i in ids:
            offset[i] = total
            total += len(kps[i])
        a_list, b_list = [], []
        pair_ids, geoms = db.read_two_view_geometries()
        for pid, g in zip(pair_ids, geoms):
            m = np.asarray(g.inlier_matches)
            if len(m) == 0:
                continue
            i, j = pycolmap.pair_id_to_image_pair(pid)
            a_list.append(offset[i] + m[:, 0])
            b_list.append(offset[j] + m[:, 1])
    finally:
        db.close()
    if not a_list or total == 0:
        return np.zeros(0, int), np.zeros((0, 2)), np.zeros(0, int), 0
    a, b = np.concatenate(a_list), np.concatenate(b_list)
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(total, total))
    _, label = connected_components(graph, directed=False)
    image_of = np.concatenate([np.full(len(kps[i]), i) for i in ids])
    uv = np.concatenate([kps[i] for i in ids])
    matched = np.zeros(total, bool)
    matched[a] = matched[b] = True
    node = np.where(matched)[0]
    lab, img = label[node], image_of[node]
    size = np.bincount(lab)
    # a track that meets one image twice is inconsistent: drop it
    pairs = np.unique(np.stack([lab, img], 1), axis=0)
    distinct = np.bincount(pairs[:, 0], minlength=len(size))
    good = (size >= min_track) & (distinct == size)
    keep = good[lab]
    node, lab = node[keep], lab[keep]
    uniq, track = np.unique(lab, return_inverse=True)
    return image_of[node], uv[node], track, len(uniq)


def refine_poses(seq, work: str | Path, opts: PoseRefineOptions | None = None, log=None):
    """``(sequence, PoseRefineResult)``: ``seq`` with its poses refined (module docstring), or as it is
    with the reason. ``work`` holds the images, the database and ``refined.json``."""
    from ..geometry.bundle import interpolate_corrections_np, scaled_focal_np
    from ..geometry.camera import resize_intrinsics

    opts = opts or PoseRefineOptions()
    work = Path(work)
    fp = _fingerprint(seq, opts)
    done = work / RECORD
    if done.is_file():
        try:
            d = json.loads(done.read_text())
            if d.get("fingerprint") == fp:
                res = PoseRefineResult(**{k: v for k, v in d["result"].items() if k != "line"})
                res.reprojection_px, res.reused = tuple(res.reprojection_px), True
                if log:
                    log(f"pose refinement: reusing {done}")
                if not res.refined:
                    return replace(seq, notes=[*seq.notes, res.line()]), res
                return apply_poses(seq, np.array(d["world_T_cam"], float), res.line(), d.get("focal_factor")), res
        except (ValueError, KeyError, TypeError):
            pass
    pycolmap = _need_pycolmap()
    from PIL import Image

    t0 = time.perf_counter()
    if work.exists():
        shutil.rmtree(work)
    images = work / "images"
    images.mkdir(parents=True)
    chosen = evenly_spaced(list(range(len(seq))), opts.max_frames)
    names, index_of, Ks = [], {}, {}
    for i in chosen:
        try:
            f = seq[i]
        except InputError as e:  # an unreadable frame keeps its pose (the run skips it with its own warning)
            if log:
                log(f"pose refinement: frame {seq.records[i].frame_id} skipped ({e})")
            continue
        h, w = f.image.shape[:2]
        s = min(1.0, opts.max_side / max(h, w))
        img = Image.fromarray(f.image)
        if s < 1.0:
            img = img.resize((max(1, round(w * s)), max(1, round(h * s))), Image.BILINEAR)
        K = resize_intrinsics(np.array(f.K_color, float), (w, h), img.size)  # pixel centres kept
        name = f"{len(names):06d}.jpg"
        img.save(images / name, quality=95)
        names.append(name)
        index_of[name] = i
        Ks[name] = K
    seconds = {"frames": round(time.perf_counter() - t0, 2)}
    if len(names) < opts.min_track:
        return _kept(seq, work, fp, f"{len(names)} readable frames, fewer than {opts.min_track}", seconds)
    db_path = work / "database.db"
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = int(opts.threads)
    ext.use_gpu = False
    ext.sift.max_num_features = int(opts.max_features)
    groups: dict[tuple, list[str]] = {}
    for n in names:
        groups.setdefault(_intrinsics_key(Ks[n]), []).append(n)
    t = time.perf_counter()
    for (fx, fy, cx, cy), members in groups.items():  # one fixed PINHOLE camera per distinct K
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "PINHOLE"
        reader.camera_params = f"{fx},{fy},{cx + 0.5},{cy + 0.5}"
        pycolmap.extract_features(db_path, images, image_names=members, camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
    seconds["features"] = round(time.perf_counter() - t, 2)
    t = time.perf_counter()
    match_sequential(pycolmap, db_path, opts.overlap, opts.threads)
    seconds["matching"] = round(time.perf_counter() - t, 2)
    db = pycolmap.Database.open(str(db_path))
    try:
        image_ids = {im.image_id: im.name for im in db.read_all_images()}
    finally:
        db.close()
    obs_img, obs_uv, obs_track, n_tracks = _tracks(db_path, image_ids, opts.min_track)
    cam_names = sorted(image_ids.values())
    cam_of_name = {n: k for k, n in enumerate(cam_names)}
    cam_of_id = np.full(max(image_ids) + 1, -1)
    for i, n in image_ids.items():
        cam_of_id[i] = cam_of_name[n]
    obs_cam = cam_of_id[obs_img.astype(int)]
    T0 = np.stack([seq.records[index_of[n]].world_T_cam for n in cam_names]).astype(float)
    K_n33 = np.stack([Ks[n] for n in cam_names])
    record_key = [_intrinsics_key(r.K_color) for r in seq.records]
    cameras = list(dict.fromkeys(record_key[index_of[n]] for n in cam_names))  # the distinct K, in order of first use
    focal_group = np.array([cameras.index(record_key[index_of[n]]) for n in cam_names]) if opts.refine_focal else None
    t = time.perf_counter()
    tracks = (obs_cam, obs_track, obs_uv, n_tracks)
    factor = np.ones(len(cameras))  # each distinct K's focal factor so far (refine_focal)
    fit = first = None
    steps = 0
    for _ in range(FOCAL_ROUNDS if opts.refine_focal else 1):
        # with refine_focal the tracks are triangulated again with the focal lengths found so far: a wrong focal
        # length leaves most tracks' rays apart by more than the triangulation accepts, so a first round sees few
        K_now = K_n33 if focal_group is None else scaled_focal_np(K_n33, factor[focal_group])
        now = _adjust(T0, K_now, tracks, opts, focal_group)
        if isinstance(now, str):
            if fit is None:
                return _kept(seq, work, fp, f"{now} from {len(names)} frames, fewer than {opts.min_points} (too little "
                             "texture or parallax)", seconds)
            break
        fit, first, steps = now, first or now, steps + now.steps
        if focal_group is None:
            break
        factor = factor * fit.result.focal_factor_g
        if np.max(np.abs(np.log(fit.result.focal_factor_g))) < FOCAL_TOLERANCE:
            break
    r, obs_cam, obs_pt, use = fit.result, fit.obs_cam, fit.obs_pt, fit.use
    before = first.before_px
    seconds["adjustment"] = round(time.perf_counter() - t, 2)
    given = np.stack([rec.world_T_cam for rec in seq.records]).astype(float)
    adjusted = {index_of[n]: r.world_T_cam_n44[k] for k, n in enumerate(cam_names)}
    poses = interpolate_corrections_np(given, adjusted)
    focal = [round(float(f), 6) for f in factor] if opts.refine_focal else []
    focal_std = [round(float(f * s), 6) for f, s in zip(factor, r.focal_std_g / r.focal_factor_g)] if opts.refine_focal else []
    per_record = [focal[cameras.index(k)] if focal and k in cameras else 1.0 for k in record_key]
    per_frame = np.bincount(obs_cam[use], minlength=len(cam_names))
    seen = per_frame > 0
    res = PoseRefineResult(True, frames=int(seen.sum()), points=int(len(np.unique(obs_pt[use]))), observations=int(use.sum()),
                           reprojection_px=(round(before, 3), round(r.reproj_after_px, 3)),
                           rotation_deg=round(float(np.median(r.rotation_deg_n[seen])), 4),
                           centre_mm=round(1000 * float(np.median(r.centre_shift_n[seen])), 3), seconds=seconds,
                           steps=steps, converged=r.converged, focal_factor=focal, focal_std=focal_std)
    res.seconds["total"] = round(time.perf_counter() - t0, 2)
    frames = [{"frame_id": seq.records[index_of[n]].frame_id, "observations": int(per_frame[k]),
               "rotation_deg": round(float(r.rotation_deg_n[k]), 4), "centre_mm": round(1000 * float(r.centre_shift_n[k]), 3)}
              for k, n in enumerate(cam_names)]
    write_json_atomic(done, {"fingerprint": fp, "result": res.as_dict(), "frames": frames, "world_T_cam": poses.tolist(),
                             **({"focal_factor": per_record} if focal else {})})
    db_path.unlink(missing_ok=True)
    shutil.rmtree(images, ignore_errors=True)
    if log:
        log(res.line())
    return apply_poses(seq, poses, res.line(), per_record if focal else None), res


@dataclass
class _Fit:
    """One triangulation and two-round adjustment (:func:`_adjust`)."""

    result: object  # geometry.bundle.BundleResult of the second round
    obs_cam: np.ndarray
    obs_pt: np.ndarray
    use: np.ndarray  # the observations the second round kept
    before_px: float  # median reprojection at the given poses and K
    steps: int


def _adjust(T0, K_n33, tracks, opts: PoseRefineOptions, focal_group):
    """The tracks triangulated from the given poses ``T0`` and ``K_n33``, then adjusted twice: the
    observations the first round leaves more than ``outlier_px`` off are dropped, and so are the
    observations of a frame left with fewer than ``min_frame_observations`` (it keeps its given pose).
    A :class:`_Fit`, or the reason (a string) where fewer than ``min_points`` points triangulate."""
    from ..geometry.bundle import bundle_adjust_np, project_np, scaled_focal_np, triangulate_tracks_np

    obs_cam, obs_track, obs_uv, n_tracks = tracks
    X, ok = triangulate_tracks_np(T0, K_n33, obs_cam, obs_track, obs_uv, n_tracks) if n_tracks else (np.zeros((0, 3)), np.zeros(0, bool))
    if int(ok.sum()) < opts.min_points:
        return f"{int(ok.sum())} triangulated points"
    remap = np.full(n_tracks, -1)
    remap[ok] = np.arange(int(ok.sum()))
    keep = ok[obs_track]
    obs_cam, obs_pt, obs_uv = obs_cam[keep], remap[obs_track[keep]], obs_uv[keep]

    def adjust(X0, use):
        return bundle_adjust_np(T0, K_n33, obs_cam[use], obs_pt[use], obs_uv[use], X0, np.radians(opts.sigma_rot_deg),
                                opts.sigma_centre_m, loss_px=opts.loss_px, max_iterations=opts.max_iterations,
                                focal_group_n=focal_group, sigma_focal=opts.sigma_focal)

    use = np.ones(len(obs_uv), bool)
    r = adjust(X[ok], use)
    K_fit = K_n33 if focal_group is None else scaled_focal_np(K_n33, r.focal_factor_g[focal_group])
    uv, _ = project_np(r.world_T_cam_n44, K_fit, obs_cam, r.X_m3, obs_pt)
    use = np.linalg.norm(uv - obs_uv, axis=1) <= opts.outlier_px
    use &= (np.bincount(obs_cam[use], minlength=len(T0)) >= opts.min_frame_observations)[obs_cam]
    r2 = adjust(r.X_m3, use)
    return _Fit(r2, obs_cam, obs_pt, use, r.reproj_before_px, r.iterations + r2.iterations)


def _kept(seq, work: Path, fp: str, why: str, seconds: dict):
    """``(seq as given with a note, result)``, recorded so that a rerun does not match again."""
    res = PoseRefineResult(False, why=why, seconds=seconds)
    write_json_atomic(work / RECORD, {"fingerprint": fp, "result": res.as_dict()})
    (work / "database.db").unlink(missing_ok=True)
    shutil.rmtree(work / "images", ignore_errors=True)
    return replace(seq, notes=[*seq.notes, res.line()]), res


__all__ = ["RECORD", "PoseRefineOptions", "PoseRefineResult", "apply_poses", "refine_poses"]
