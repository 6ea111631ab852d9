"""What ``monoprior inspect`` reports about a posed sequence, and the ``--check`` pose test.

:func:`summarize` reads headers and a few sampled depth maps only. :func:`check_poses` reprojects
ground-truth depth between nearby frame pairs under several pose interpretations (as given,
inverted, OpenGL camera axes, left-handed y flip) and a range of translation scales, and says which
interpretation makes the depth maps agree.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from ..geometry.poses import GL_TO_CV_44, smooth_trajectory_np
from .errors import InputError
from .frame_selection import evenly_spaced
from .images import image_size
from .sensors import depth_intrinsics
from .sequence import PosedSequence

_F_Y = np.diag([1.0, -1.0, 1.0, 1.0])

def _negate_translation(T: np.ndarray) -> np.ndarray:
    out = np.array(T, dtype=np.float64)
    out[:3, 3] *= -1.0
    return out


# name -> (function of a camera-to-world pose, plain-words diagnosis when it fits best)
CONVENTIONS = {
    "as_given": (lambda T: T, "poses and depth agree"),
    "inverted": (lambda T: np.linalg.inv(T), "poses look INVERTED: they are probably cam_T_world (world-to-camera); "
                 "invert them to get world_T_cam"),
    "opengl": (lambda T: T @ GL_TO_CV_44, "poses look like OpenGL camera axes (y up, z backward): "
               "right-multiply by diag(1, -1, -1, 1) to get OpenCV axes"),
    "inverted_opengl": (lambda T: np.linalg.inv(T) @ GL_TO_CV_44, "poses look INVERTED and in OpenGL camera axes"),
    "left_handed": (lambda T: _F_Y @ T @ _F_Y, "poses look left-handed (y flipped, as ICL-NUIM's raw poses): "
                    "use F @ T @ F with F = diag(1, -1, 1, 1)"),
    "negated_translation": (_negate_translation, "poses' translations look NEGATED (rotations right, "
                            "the camera centres mirrored through the origin, as a camera read with one axis mirrored "
                            "gives): negate the translation of each world_T_cam"),
}


@dataclass
class CheckResult:
    pairs: list[tuple[int, int]]
    medians_m: dict[str, float | None]  # per convention, pooled median |depth disagreement|
    overlap: dict[str, float]  # fraction of sampled pixels landing on valid depth in the other frame
    best: str
    best_scale: float  # translation factor minimising the disagreement for the best convention
    median_at_best_scale_m: float | None
    depth_median_m: float
    verdict: str
    ok: bool
    pair_medians_m: list[float | None] = field(default_factory=list)
    # the focal lengths (check_focal): factor -> median disagreement with fx, fy times it; the factor it
    # names (None: none fits clearly better, or not checked); its verdict
    focal_medians_m: dict[float, float | None] = field(default_factory=dict)
    focal_factor: float | None = None
    focal_verdict: str | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["pairs"] = [list(p) for p in self.pairs]
        return d


def _bilinear_valid(depth: np.ndarray, u: np.ndarray, v: np.ndarray):
    """Bilinear depth at (u, v) (integer pixel centres) where all four neighbours are valid."""
    h, w = depth.shape
    u0 = np.floor(u).astype(np.int64)
    v0 = np.floor(v).astype(np.int64)
    inside = (u0 >= 0) & (v0 >= 0) & (u0 + 1 < w) & (v0 + 1 < h)
    out = np.full(u.shape, np.nan)
    if not inside.any():
        return out
    u0i, v0i = u0[inside], v0[inside]
    a, b = u[inside] - u0i, v[inside] - v0i
    d00 = depth[v0i, u0i]
    d01 = depth[v0i, u0i + 1]
    d10 = depth[v0i + 1, u0i]
    d11 = depth[v0i + 1, u0i + 1]
    val = (1 - a) * (1 - b) * d00 + a * (1 - b) * d01 + (1 - a) * b * d10 + a * b * d11
    # reject samples across depth edges (neighbours more than 5% apart)
    lo = np.minimum(np.minimum(d00, d01), np.minimum(d10, d11))
    hi = np.maximum(np.maximum(d00, d01), np.maximum(d10, d11))
    val = np.where(hi - lo <= 0.05 * lo, val, np.nan)
    out[inside] = val
    return out


def backproject_sampled(di: np.ndarray, Ki: np.ndarray, step: int = 4) -> np.ndarray:
    """(3, N) camera-frame points of every ``step``-th pixel with valid depth."""
    h, w = di.shape
    vv, uu = np.mgrid[0:h:step, 0:w:step]
    z = di[vv, uu].astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    u, v, z = uu[ok].astype(np.float64), vv[ok].astype(np.float64), z[ok]
    return np.stack([(u - Ki[0, 2]) / Ki[0, 0] * z, (v - Ki[1, 2]) / Ki[1, 1] * z, z])


def points_disagreement(P_3n: np.ndarray, j_T_i: np.ndarray, dj: np.ndarray, Kj: np.ndarray):
    """|z of the points seen from j - depth_j there| and the fraction that landed on valid depth."""
    if P_3n.shape[1] == 0:
        return np.zeros(0), 0.0
    Q = j_T_i[:3, :3] @ P_3n + j_T_i[:3, 3:4]
    zq = Q[2]
    front = zq > 1e-6
    zs = np.where(front, zq, 1.0)
    uq = np.where(front, Kj[0, 0] * Q[0] / zs + Kj[0, 2], -1e9)
    vq = np.where(front, Kj[1, 1] * Q[1] / zs + Kj[1, 2], -1e9)
    dq = _bilinear_valid(dj, uq, vq)
    good = np.isfinite(dq) & front
    return np.abs(zq[good] - dq[good]), float(good.mean())


def pair_disagreement(di, Ki, Ti, dj, Kj, Tj, step: int = 4):
    """|z predicted in j - depth_j| for pixels of i (every ``step``-th pixel) and the overlap fraction."""
    return points_disagreement(backproject_sampled(di, Ki, step), np.linalg.inv(Tj) @ Ti, dj, Kj)


def _rotation_angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0))))


def choose_pairs(poses: np.ndarray, n_pairs: int = 10, min_rot_deg: float = 5.0, min_dist: float = 0.1,
                 max_gap: int = 40) -> list[tuple[int, int]]:
    """About ``n_pairs`` (i, j>i) pairs with a moderate baseline, spread along the sequence.

    For each anchor, j is the first later frame whose relative rotation reaches ``min_rot_deg``
    (an angle that does not change when poses are inverted or their axes flipped) or whose camera
    centre moved ``min_dist``, at most ``max_gap`` frames later.
    """
    n = len(poses)
    if n < 2:
        return []
    if n <= n_pairs + 1:
        return [(i, i + 1) for i in range(n - 1)]

    def partner(i: int) -> int:
        j_end = min(n - 1, i + max_gap)
        for k in range(i + 1, j_end + 1):
            rot = _rotation_angle_deg(poses[i][:3, :3].T @ poses[k][:3, :3])
            dist = float(np.linalg.norm(poses[k][:3, 3] - poses[i][:3, 3]))
            if rot >= min_rot_deg or dist >= min_dist:
                return k
        return j_end

    # leave room after the last anchor for a typical gap (that of the first anchor)
    last = max(0, n - 1 - (partner(0) - 0))
    anchors = np.linspace(0, last, n_pairs).round().astype(int)
    out = [(int(i), int(partner(int(i)))) for i in anchors]
    return sorted(set(out))


class _PairScorer:
    """The median reprojection disagreement of GT depth over frame pairs under a pose convention and a
    translation scale (depth maps loaded once; a pair whose depth is unreadable is dropped)."""

    def __init__(self, seq: PosedSequence, pairs: list[tuple[int, int]], step: int, maps: dict | None = None):
        """``maps``: depth maps already loaded (frame index -> array or None), e.g. another scorer's
        ``maps`` over the same frames with other intrinsics (:func:`check_focal`)."""
        self.seq, self.poses, self.step = seq, seq.poses(), step
        self.maps: dict[int, np.ndarray | None] = {} if maps is None else maps
        self._depth: dict[int, tuple[np.ndarray, np.ndarray] | None] = {}
        self.pairs = [(i, j) for i, j in pairs if seq.records[i].depth_path is not None and seq.records[j].depth_path is not None
                      and self.depth(i) is not None and self.depth(j) is not None]
        self.points = {(i, s): backproject_sampled(*self.depth(i), s) for i, _ in self.pairs for s in (step, 2 * step)}

    def depth(self, i: int):
        if i not in self._depth:
            r = self.seq.records[i]
            if i not in self.maps:
                try:
                    self.maps[i] = self.seq.load_depth(r)
                except InputError:
                    self.maps[i] = None  # an unreadable depth map drops its pairs
            d = self.maps[i]
            self._depth[i] = None if d is None else (d, depth_intrinsics(r, d.shape))
        return self._depth[i]

    def __call__(self, fn, scale: float = 1.0, coarse: bool = False):
        """``(median disagreement or None, mean overlap, per-pair medians)`` under convention ``fn``."""
        diffs, overlaps, pm = [], [], []
        for i, j in self.pairs:
            dj, Kj = self.depth(j)
            Ti, Tj = fn(self.poses[i]).copy(), fn(self.poses[j]).copy()
            Ti[:3, 3] *= scale
            Tj[:3, 3] *= scale
            d, ov = points_disagreement(self.points[(i, 2 * self.step if coarse else self.step)], np.linalg.inv(Tj) @ Ti, dj, Kj)
            diffs.append(d)
            overlaps.append(ov)
            pm.append(float(np.median(d)) if d.size >= 20 else None)
        alld = np.concatenate(diffs) if diffs else np.zeros(0)
        ov = float(np.mean(overlaps)) if overlaps else 0.0
        return (float(np.median(alld)) if alld.size >= 50 and ov >= 0.01 else None), ov, pm

    def valid_depths(self) -> np.ndarray:
        return np.concatenate([self.points[(i, self.step)][2] for i, _ in self.pairs])


def _best_scale(scorer: _PairScorer, fn, e0: float) -> tuple[float, float]:
    """``(scale, its disagreement)``: the translation scale that agrees best, a coarse log grid over
    1e-3..1e3 refined around its best; (1, ``e0``) when none beats the poses as they are."""
    grid = 10.0 ** np.linspace(-3, 3, 25)
    coarse = [(e, s) for s in grid if (e := scorer(fn, s, coarse=True)[0]) is not None]
    s_coarse = min(coarse)[1] if coarse else 1.0
    e_best, s_best = e0, 1.0
    for s in s_coarse * 10.0 ** np.linspace(-0.25, 0.25, 9):
        e = scorer(fn, float(s))[0]
        if e is not None and e < e_best:
            e_best, s_best = e, float(s)
    return s_best, e_best


def _verdict(score, best: str, s_best: float, e_best: float, depth_med: float) -> tuple[str, bool]:
    """The one-line verdict of a check and whether the poses can be used as they are."""
    tol = max(0.02, 0.01 * depth_med) if math.isfinite(depth_med) else 0.02
    given = score("as_given")
    if best != "as_given" and score(best) < 0.5 * given:
        return CONVENTIONS[best][1] + f" (median disagreement {_fmt(score(best))} vs {_fmt(given)} as given)", False
    if e_best < 0.5 * score(best) and not (0.8 <= s_best <= 1.25):
        return (f"poses look MIS-SCALED relative to depth: translations x {s_best:.3g} agree best "
                f"(median {_fmt(e_best)} vs {_fmt(score(best))}); check the depth units or give scale="), False
    if given <= tol:
        inv = score("inverted")
        verdict = f"poses and depth agree (median disagreement {_fmt(given)}; inverted poses: {_fmt(inv)})"
        if inv < 2.0 * given:
            verdict += "; the baselines are too small to rule out inverted poses"
        return verdict, True
    return (f"poses and depth DISAGREE (median {_fmt(given)} at median depth {depth_med:.2f} m) under every "
            f"convention tried; check intrinsics, depth scale and pose source"), False


def check_poses(seq: PosedSequence, n_pairs: int = 10, step: int = 4, pairs: list[tuple[int, int]] | None = None) -> CheckResult | None:
    """Reproject GT depth between frame pairs under each pose convention; None without depth."""
    if not seq.has_depth:
        return None
    scorer = _PairScorer(seq, pairs if pairs is not None else choose_pairs(seq.poses(), n_pairs), step)
    if not scorer.pairs:
        return None
    medians, overlap, pair_medians = {}, {}, []
    for name, (fn, _) in CONVENTIONS.items():
        medians[name], overlap[name], pm = scorer(fn)
        if name == "as_given":
            pair_medians = pm
    valid_depths = scorer.valid_depths()
    depth_med = float(np.median(valid_depths)) if valid_depths.size else float("nan")

    def score(name):
        return math.inf if medians[name] is None else medians[name]

    best = min(CONVENTIONS, key=score)
    if not math.isfinite(score(best)):
        why = ("no valid depth in the chosen frames" if valid_depths.size == 0
               else "the frame pairs do not overlap under any pose convention")
        return CheckResult(scorer.pairs, medians, overlap, best, 1.0, None, depth_med, f"cannot check: {why}", False, pair_medians)
    s_best, e_best = _best_scale(scorer, CONVENTIONS[best][0], score(best))
    verdict, ok = _verdict(score, best, s_best, e_best, depth_med)
    # the focal lengths: what a wrong K looks like (an agreeing check's factor; a failed one's other explanation)
    focal, factor, focal_verdict = check_focal(seq, scorer.pairs, step, CONVENTIONS[best][0], score(best), scorer.maps,
                                               rival_m=None if ok else e_best)
    if not ok and factor is not None:
        # the depth's disagreement is a wrong K's, not the poses': say so first (the focal line gives the factor)
        verdict = "FOCAL LENGTHS look wrong rather than the poses (the focal line below); " + verdict
    return CheckResult(scorer.pairs, medians, overlap, best, float(s_best), float(e_best), depth_med, verdict, ok, pair_medians,
                       focal, factor, focal_verdict)


FOCAL_COARSE = tuple(2.0 ** (k / 4) for k in range(-4, 5) if k)  # 0.5 .. 2: a K of another image size, a wrong lens
FOCAL_FINE = tuple(2.0 ** (k / 16) for k in (-3, -2, -1, 1, 2, 3))  # about 4 % steps around the coarse best
FOCAL_MARGIN = 0.75
"""a factor is reported where its median disagreement is below this share of the given focal lengths'
(or, on a failed check, of the best translation scale's too). Measured with ``monoprior inspect SEQ
--check --focal-error F``: as calibrated, nothing is reported on ICL-NUIM kt2, TUM fr1_xyz or the iPhone
door; 5 % too long is told on ICL-NUIM and the built-in sample, not on TUM (its depth noise hides it) nor
on the door (close range: flat); 10 % off is told on TUM too, still not on the door; twice is told on
all four, also where the poses' verdict alone reads it as mis-scaled translations (TUM) or disagreeing
poses (ICL-NUIM): such a verdict then begins by saying the focal lengths look wrong"""


def check_focal(seq: PosedSequence, pairs: list, step: int, fn, given_m: float, maps: dict | None = None,
                rival_m: float | None = None) -> tuple[dict, float | None, str | None]:
    """The depth reprojected between ``pairs`` (under the pose convention ``fn``, whose median with the
    focal lengths as given is ``given_m``) with every frame's fx and fy times other factors
    (:func:`monoprior.io.sequence.misstate_focal`): :data:`FOCAL_COARSE` from half to twice, then
    :data:`FOCAL_FINE` around the best of them. ``maps``: the depth maps already loaded, as the check's
    scorer holds them; ``rival_m``: a failed check's median with its best translation scale, which the
    focal lengths' must beat too. ``(factor -> median, the factor named, verdict)``: the best factor where
    its median is under :data:`FOCAL_MARGIN` of ``given_m`` (and of ``rival_m``), else None and a verdict
    saying none fits clearly better; ``({}, None, None)`` where the focal lengths cannot be scaled (a
    separate depth sensor)."""
    from .sequence import misstate_focal

    def at(f):
        return _PairScorer(misstate_focal(seq, f), pairs, step, maps)(fn)[0]

    def key(f):
        return math.inf if medians[f] is None else medians[f]

    medians = {1.0: given_m}
    try:
        medians.update({f: at(f) for f in FOCAL_COARSE})
        centre = min(medians, key=key)
        medians.update({centre * f: at(centre * f) for f in FOCAL_FINE})
    except InputError:
        return {}, None, None
    best = min(medians, key=key)
    bar = FOCAL_MARGIN * min(given_m, math.inf if rival_m is None else rival_m)
    if best != 1.0 and medians[best] is not None and medians[best] < bar:
        rival = "" if rival_m is None else f", {_fmt(rival_m)} with the best translation scale"
        return medians, best, (f"the focal lengths look too {'long' if best < 1 else 'short'}: the depth agrees best with them times "
                         f"{best:.2f} ({_fmt(medians[best])} against {_fmt(given_m)} as given{rival}); calibrated ones "
                         "(--K fx,fy,cx,cy) matter as much as the poses (README \"Focal length error\")")
    return medians, None, (f"no other focal length fits the depth clearly better (times {min(medians):.2f} to {max(medians):.2f}: "
                     f"none under {FOCAL_MARGIN:g} of the {_fmt(given_m)} as given); a few per cent off can hide in a real "
                     "sensor's depth noise")


def choose_reading(seq: PosedSequence, readings: dict, n_pairs: int = 3, step: int = 8, margin: float = 0.5) -> tuple[str, str]:
    """Which of a layout's candidate readings of its poses its depth agrees with, for readers whose
    documentation leaves the camera axes open. ``readings`` maps a name to a function of a pose as read
    (the first: the reading the reader trusts without depth). The depth is reprojected between up to
    ``n_pairs`` wide frame pairs (25 cm or 20 degrees apart, within 60 frames: readings that differ
    in the translations' sign disagree more with the baseline) under each; the reading with the
    lowest median wins where it is under ``margin`` times every other's, else the first is kept.
    ``(name, why)``: ``why`` gives each reading's median ("no overlap" under 50 reprojected pixels)."""
    names = list(readings)
    if not seq.has_depth:
        return names[0], "no depth to tell the readings apart"
    scorer = _PairScorer(seq, choose_pairs(seq.poses(), n_pairs, min_rot_deg=20.0, min_dist=0.25, max_gap=60), step)
    med = {}
    for name, fn in readings.items():
        m = scorer(fn)[0] if scorer.pairs else None
        med[name] = math.inf if m is None else m
    said = (f"depth reprojected between {len(scorer.pairs)} frame pairs: median "
            + ", ".join(f"{_fmt(med[n]) if math.isfinite(med[n]) else 'no overlap'} {n}" for n in names))
    best = min(names, key=lambda n: med[n])
    if math.isfinite(med[best]) and all(med[best] < margin * med[n] for n in names if n != best):
        return best, said
    return names[0], said + f"; neither clearly agrees (kept {names[0]}: check with monoprior inspect --check)"


def read_as_depth_agrees(seq: PosedSequence, readings: dict) -> PosedSequence:
    """``seq``, read with the first of ``readings``, in place with the reading :func:`choose_reading`
    finds its depth agreeing with, and a note saying which and why: the last step of a reader whose
    layout leaves the camera axes open (GMU Kitchens, Stray Scanner)."""
    name, why = choose_reading(seq, readings)
    for r in seq.records:
        r.world_T_cam = readings[name](r.world_T_cam)
    seq.notes.append(f"camera axes: {name} ({why})")
    return seq


def _fmt(m: float | None) -> str:
    if m is None or not math.isfinite(m):
        return "n/a (no overlap)"
    return f"{m * 1000:.1f} mm" if m < 1.0 else f"{m:.2f} m"


def summarize(seq: PosedSequence, depth_samples: int = 5) -> dict:
    """Format, frame count, resolutions, intrinsics, depth units / valid fraction, trajectory."""
    recs = seq.records
    first = recs[0]
    idx = sorted({0, len(recs) // 2, len(recs) - 1})
    sizes = sorted({r.color_size or image_size(r.color_path) for r in (recs[i] for i in idx)})
    w, h = sizes[0]
    out = {
        "format": seq.format,
        "name": seq.name,
        "path": str(seq.root),
        "frames": len(recs),
        "skipped": len(seq.skipped),
        "width": int(w),
        "height": int(h),
        "resolutions": [list(s) for s in sizes],
        "K": np.asarray(first.K_color).tolist(),
        "K_depth": None if first.K_depth is None else np.asarray(first.K_depth).tolist(),
        "has_depth": seq.has_depth,
        # what the loaders do to the stored pixels (docs/formats.md "Lens distortion, two-camera sensors")
        "undistortion": sorted({r.undistort.describe() for r in recs if r.undistort is not None and not r.undistort.is_identity}) or None,
        "depth_registration": sorted({r.depth_sensor.describe() for r in recs if r.depth_sensor is not None}) or None,
        "scale_known": seq.scale_known,
        "notes": list(seq.notes),
    }
    if seq.has_depth:
        drecs = [r for r in recs if r.depth_path is not None]
        pick = evenly_spaced(drecs, depth_samples)
        fracs, vals = [], []
        dsize = None
        unreadable = 0
        for r in pick:
            try:
                d = seq.load_depth(r)
            except InputError as e:
                unreadable += 1
                out["notes"].append(f"unreadable depth: {e}")
                continue
            dsize = (d.shape[1], d.shape[0])
            m = np.isfinite(d)
            fracs.append(float(m.mean()))
            vals.append(d[m][:: max(1, m.sum() // 20000)])
        v = np.concatenate(vals) if vals else np.zeros(0)
        out.update({
            "depth_width": dsize[0] if dsize else None, "depth_height": dsize[1] if dsize else None,
            "depth_scale": first.depth_scale,
            "depth_units": _units(first.depth_scale, first.depth_path),
            "depth_valid_fraction": float(np.mean(fracs)) if fracs else 0.0,
            "depth_sampled_frames": len(pick) - unreadable,
            "depth_median_m": float(np.median(v)) if v.size else None,
            "depth_p05_m": float(np.percentile(v, 5)) if v.size else None,
            "depth_p95_m": float(np.percentile(v, 95)) if v.size else None,
        })
    P = seq.poses()
    c = P[:, :3, 3]
    steps = np.linalg.norm(np.diff(c, axis=0), axis=1) if len(c) > 1 else np.zeros(0)
    out["trajectory_length_m"] = float(steps.sum())
    out["trajectory_extent_m"] = (c.max(0) - c.min(0)).tolist()
    out["max_step_m"] = float(steps.max()) if steps.size else 0.0
    ts = [r.timestamp for r in recs if r.timestamp is not None]
    if len(ts) > 1:
        out["duration_s"] = float(max(ts) - min(ts))
    out.update(pose_jitter(P))
    return out


JITTER_HALF_WINDOW = 3  # the fit of --smooth-poses 3: 7 frames
JITTER_HINT_M = 0.002
"""a centre residual above this (per axis, RMS) is more than smooth hand-held motion leaves: exact poses
measured 0.18 mm (ARKit phone), 0.75 mm (TUM motion capture, 15 fps), 1.2 mm (ICL-NUIM); 5 mm of
independent jitter leaves 4.1-4.3 mm (README "Pose error")"""


def pose_jitter(world_T_cams_n44: np.ndarray) -> dict:
    """How far each pose is from a local quadratic fit over its 7 neighbouring frames (the fit of
    ``--smooth-poses 3``): the camera centres' residual per axis (RMS, ``jitter_centre_m``) and the median
    rotation residual (``jitter_rotation_deg``). Smooth motion leaves little; independent per-frame
    tracking noise about 0.8x its size; drift (correlated noise) none. Empty below 8 poses."""
    T = np.asarray(world_T_cams_n44, dtype=np.float64)
    if len(T) < 2 * JITTER_HALF_WINDOW + 2:
        return {}
    S = smooth_trajectory_np(T, JITTER_HALF_WINDOW)
    r = (T[:, :3, 3] - S[:, :3, 3])[JITTER_HALF_WINDOW:-JITTER_HALF_WINDOW]  # the ends are extrapolated fits
    rot = [_rotation_angle_deg(a[:3, :3].T @ b[:3, :3]) for a, b in zip(T, S)][JITTER_HALF_WINDOW:-JITTER_HALF_WINDOW]
    return {"jitter_centre_m": float(np.sqrt(np.mean(r ** 2))), "jitter_rotation_deg": float(np.median(rot))}


def centre_jitter_m(seq) -> float | None:
    """A read sequence's camera-centre jitter (:func:`pose_jitter`'s ``jitter_centre_m``, in the poses'
    units; None below 8 poses): what ``monoprior run``'s report gives and its default adaptation checks."""
    return pose_jitter(seq.poses()).get("jitter_centre_m") if len(seq.records) else None


def jitter_fires(jitter_m: float, scene_scale: float = 1.0) -> bool:
    """Whether a centre jitter (metres per axis, as read) is above :data:`JITTER_HINT_M` as run's trigger counts
    it: times ``scene_scale`` where that is above 1 (a close-up scaled up into the planes feels its jitter
    scaled up; ``--scaled-jitter-trigger``), in metres as read elsewhere."""
    return jitter_m * max(float(scene_scale), 1.0) > JITTER_HINT_M


def jitter_words(jitter_m: float, scene_scale: float = 1.0, digits: int = 1) -> str:
    """The jitter as run's notes and warnings give it: in mm per axis as read, and where ``scene_scale`` is
    above 1 also at that scale (what :func:`jitter_fires` compares)."""
    s = float(scene_scale)
    return (f"{1000 * jitter_m:.{digits}f} mm per axis as read"
            + (f", {1000 * jitter_m * s:.{digits}f} mm at the depth-range scale {s:.3g}" if s > 1.0 else ""))


def auto_smoothing(seq, scene_scale: float = 1.0) -> tuple[int, float | None]:
    """``(half-window, jitter)``: what ``--smooth-poses auto`` (``monoprior run``'s and ``adapt``'s default)
    does to a read sequence: the fit of ``--smooth-poses 3`` when its metric camera centres jitter by more
    than :data:`JITTER_HINT_M` per axis (per-frame tracking noise, not hand-held motion), else 0 (poses as
    read: exact, smooth or drifting ones, and poses of arbitrary scale, whose millimetres mean nothing).
    The jitter is :func:`centre_jitter_m` as read (None below 8 poses), compared times ``scene_scale``
    where that is above 1 (a close-up scaled up into the planes feels its jitter scaled up)."""
    j = centre_jitter_m(seq)
    return (JITTER_HALF_WINDOW if j is not None and seq.scale_known and jitter_fires(j, scene_scale) else 0), j


def _units(scale: float, path) -> str:
    if str(path).lower().endswith(".npy"):
        try:
            integer = np.issubdtype(np.load(path, mmap_mode="r", allow_pickle=False).dtype, np.integer)
        except (OSError, ValueError):
            integer = False
        if not integer:
            return "metres (float array)"
    if str(path).lower().endswith((".exr", ".r3d")):
        return "metres (float)"
    names = {1000.0: "millimetres", 5000.0: "1/5000 m (TUM / ICL-NUIM)", 6553.5: "1/6553.5 m (Replica)", 1.0: "metres"}
    return f"raw / {scale:g} = metres" + (f" ({names[scale]})" if scale in names else "")


def format_report(info: dict) -> str:
    """Human-readable report of :func:`summarize` (+ ``check`` when present)."""
    L = [f"format      {info['format']}   ({info['path']})",
         f"frames      {info['frames']}" + (f"   ({info['skipped']} skipped)" if info["skipped"] else ""),
         f"colour      {', '.join(f'{a}x{b}' for a, b in info['resolutions'])}",
         "K_color     " + _kstr(info["K"])]
    if info.get("K_depth") is not None:
        L.append("K_depth     " + _kstr(info["K_depth"]))
    if info.get("network_input"):
        (a, b), (c, d) = info["network_input"], info["network_trained"]
        L.append(f"network     run's input {a}x{b} (--size auto: the frames' shape at the trained {c}x{d}'s pixel count)"
                 if (a, b) != (c, d) else f"network     run's input {a}x{b}, as trained")
    if info.get("has_depth"):
        stats = (f", median {info['depth_median_m']:.3f} m, 5-95% {info['depth_p05_m']:.3f}-{info['depth_p95_m']:.3f} m"
                 if info.get("depth_median_m") is not None else ", no valid depth in the sampled frames")
        L.append(f"depth       {info['depth_width']}x{info['depth_height']}, {info['depth_units']}, "
                 f"valid {100 * info['depth_valid_fraction']:.1f}% (over {info['depth_sampled_frames']} sampled frames){stats}")
    else:
        L.append("depth       none")
    ex = info["trajectory_extent_m"]
    L.append(f"trajectory  length {info['trajectory_length_m']:.3f} m, extent {ex[0]:.3f} x {ex[1]:.3f} x {ex[2]:.3f} m, "
             f"largest step {info['max_step_m']:.3f} m" + ("" if info["scale_known"] else "   (scale ARBITRARY)"))
    if info.get("jitter_centre_m") is not None:
        j = info["jitter_centre_m"]
        s = float(info.get("jitter_trigger_scale") or 1.0)  # the depth-range scale run counts a close-up's jitter at
        unit = f"{1000 * j:.2f} mm" if info["scale_known"] else f"{j:.4g} units"
        scaled = f", {1000 * j * s:.2f} mm at the depth-range scale {s:.3g} that run counts it at" if s > 1.0 and info["scale_known"] else ""
        L.append(f"pose jitter {unit} per axis (centres' RMS residual of a quadratic fit over 7 frames{scaled}), rotation "
                 f"{info['jitter_rotation_deg']:.3f} deg (median)"
                 + (f"   (above the {1000 * JITTER_HINT_M:g} mm smooth hand-held motion leaves: per-frame tracking noise, "
                    "which biases the plane sweep's scale on short baselines; monoprior run refines them against the images "
                    "and smooths what remains by default (--refine-poses-auto with pycolmap, then --smooth-poses auto, "
                    "as --smooth-poses 3); --view-space inverse is the other answer)"
                    if info["scale_known"] and jitter_fires(j, s) else ""))
    for n in info["notes"]:
        L.append(f"note        {n}")
    chk = info.get("check")
    if chk is not None:
        L.append(f"check       {len(chk['pairs'])} frame pairs, median depth disagreement:")
        for name, m in chk["medians_m"].items():
            L.append(f"              {name:<16} {_fmt(m):>18}   overlap {100 * chk['overlap'][name]:.0f}%")
        L.append(f"verdict     {chk['verdict']}")
        if chk.get("focal_verdict"):
            L.append(f"focal       {chk['focal_verdict']}")
    elif "check" in info:
        L.append("check       not possible (no depth)")
    return "\n".join(L)


def _kstr(K) -> str:
    K = np.asarray(K)
    return f"fx={K[0, 0]:.3f} fy={K[1, 1]:.3f} cx={K[0, 2]:.3f} cy={K[1, 2]:.3f}"
