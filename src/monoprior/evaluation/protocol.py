"""The evaluation protocol of a run's outputs, shared by ``monoprior run`` and ``monoprior evaluate``.

Depth is scored from the millimetre maps exactly as written (``depth/`` and ``prior/`` PNGs, 0 = no
value), brought onto the GT's pixel grid, against the SimpleRecon protocol's valid GT (finite,
0.5 < GT < 10 m):

* **The GT's grid.** When the GT depth is the colour camera's (``K_depth`` None, or the colour
  intrinsics rescaled to the GT's size), the map is nearest-resized to the GT's resolution
  (:func:`~monoprior.geometry.resize_nearest`). When the depth image has its own intrinsics
  (``K_depth``, e.g. ScanNet's 640x480 depth beside its 1296x968 colour, same optical centre), the
  map is sampled at each GT pixel through the two intrinsics (nearest, integer pixel centres); a
  valid GT pixel whose ray leaves the prediction's image is not scored by any row and is counted
  (``gt_pixels_outside_prediction``).

* **Published-protocol rows** (``prediction``, ``prior``: the rows printed next to published
  SimpleRecon numbers) score **every valid GT pixel**. A pixel where the map has no value (a hole)
  is filled with the value of the nearest pixel that has one (Euclidean distance transform at the
  GT resolution), so a hole costs what a nearest-neighbour guess costs instead of being dropped, and
  both rows are scored on the same pixels: the GT's. A frame whose map has no value at all is
  scored as a constant :data:`EMPTY_FILL_M` guess. **Coverage** (the share of valid-GT pixels where
  the map has its own value) is reported in its own column.
* **Masked rows** (``masked``: depth with a confidence mask, e.g. the ``--filter`` output) are
  scored on their own pixels only and kept in their own rows (``depth_masked``), each with its
  coverage: they answer "how good is what is kept", not the published question.

Mesh (:data:`MESH_PROTOCOL`): without a user GT mesh a run also fuses a reference mesh from the
**full-resolution** GT depth of the frames it fuses, each with its own intrinsics (:func:`gt_depth_K`),
at :data:`REFERENCE_VOXEL_M` voxels up to the run's fusion max depth (:class:`GTReference`), and
scores its mesh by points sampled on both meshes (:func:`~monoprior.evaluation.mesh.sampled_mesh_metrics`):
accuracy and precision over the predicted points the GT depth sees (DoubleTake's visibility rule),
completeness and recall over every reference point, at 5 cm. A user GT mesh (``--gt-mesh``) is scored
by TransformerFusion's rule (:data:`MESH_PROTOCOL_GT_MESH`: its vertices, every predicted point).
"""

from __future__ import annotations

import json
import math
import sys
import warnings
from pathlib import Path

import numpy as np

from monoprior.geometry import Remap, intrinsics_pixel_map, resize_nearest

from monoprior.io.errors import FrameSkippedWarning, InputError
from monoprior.io.images import read_mm_png

MIN_GT_M, MAX_GT_M = 0.5, 10.0  # SimpleRecon's valid GT
EMPTY_FILL_M = 1.0  # the guess a map without any value is scored as
# voxel size of the mesh reference fused from full-resolution GT depth, chosen by measurement: GT
# depth given as the prediction (fused at the run's 4 cm from the fusion-resolution maps) scores
# F 0.991 / 0.993 and accuracy 0.85 / 0.68 cm against it on the TUM fr1_xyz / ICL-NUIM kt2
# validation parts (results/mesh_val.json); at 1 cm TUM's Kinect noise and thin structures, which a
# 4 cm TSDF cannot hold, bring that to F 0.969, accuracy 1.04 cm
REFERENCE_VOXEL_M = 0.02
MESH_THRESHOLD_M = 0.05


def scaled_gt_range(scene_scale: float) -> tuple[float, float] | None:
    """The valid GT depths of a run whose scene ``--depth-range`` scaled by ``scene_scale``: SimpleRecon's
    0.5-10 m scaled with the scene, or None (SimpleRecon's own) at scale 1."""
    return None if scene_scale == 1.0 else (MIN_GT_M / scene_scale, MAX_GT_M / scene_scale)


def depth_protocol(min_gt_m: float = MIN_GT_M, max_gt_m: float = MAX_GT_M) -> str:
    """The depth protocol in words; a GT range other than SimpleRecon's is labelled as such."""
    rng = f"{min_gt_m:g} < GT < {max_gt_m:g} m"
    if (min_gt_m, max_gt_m) != (MIN_GT_M, MAX_GT_M):
        rng += f" (a stated range, not SimpleRecon's {MIN_GT_M:g}-{MAX_GT_M:g} m)"
    return ("SimpleRecon: nearest upsampling to GT res, " + rng + ", every valid GT pixel scored "
            "(holes filled by the nearest predicted value; coverage reported apart), per-frame then frame average; "
            "GT depth in its own camera (K_depth): the prediction sampled at each GT pixel through the two "
            "intrinsics (nearest), valid GT pixels outside the prediction's image not scored "
            "(counted: gt_pixels_outside_prediction)")


PROTOCOL = depth_protocol()


def mesh_protocol(voxel_m: float = REFERENCE_VOXEL_M) -> str:
    """The published mesh protocol against the reference fused from GT depth, in words."""
    from .mesh import REFERENCE_POINTS_PER_M2

    return (f"DoubleTake / TransformerFusion: 200k points sampled on the predicted mesh (seed 0) and "
            f"{REFERENCE_POINTS_PER_M2 // 1000}k per m2 on the reference (seed 1), the reference a TSDF of the "
            f"fused frames' full-resolution GT depth at {voxel_m * 100:g} cm voxels; accuracy and precision "
            f"over the predicted points the GT depth sees (DoubleTake's rule, 0.3 m), completeness and recall "
            f"over every reference point, threshold {MESH_THRESHOLD_M * 100:g} cm")


MESH_PROTOCOL = mesh_protocol()
MESH_PROTOCOL_GT_MESH = ("TransformerFusion: 200k points sampled on the predicted mesh (seed 0) against the GT mesh's "
                         f"vertices, every predicted point scored, threshold {MESH_THRESHOLD_M * 100:g} cm")


def scale_K(K_33: np.ndarray, from_wh: tuple[int, int], to_wh: tuple[int, int]) -> np.ndarray:
    from monoprior.geometry import resize_intrinsics

    return resize_intrinsics(np.asarray(K_33, dtype=np.float64).copy(), from_wh, to_wh)


def fill_holes_nearest(mm_hw: np.ndarray) -> np.ndarray:
    """Every 0 (no value) replaced by the nearest non-zero value; all-zero maps by :data:`EMPTY_FILL_M`."""
    holes = mm_hw == 0
    if not holes.any():
        return mm_hw
    if holes.all():
        return np.full_like(mm_hw, round(EMPTY_FILL_M * 1000))
    from scipy.ndimage import distance_transform_edt

    idx = distance_transform_edt(holes, return_distances=False, return_indices=True)
    return mm_hw[tuple(idx)]


def gt_depth_K(rec, gt_hw: tuple[int, int]) -> np.ndarray:
    """Intrinsics of the record's GT depth map as loaded, of shape ``gt_hw``: ``rec.K_depth`` (the
    depth camera, at ``rec.depth_size`` when known) or else ``rec.K_color`` (at the colour image's
    size), resized to the map's own size with integer pixel centres (:func:`scale_K`)."""
    from monoprior.io.images import image_size

    h, w = int(gt_hw[0]), int(gt_hw[1])
    if rec.K_depth is not None:
        K = rec.K_depth
        sensor = getattr(rec, "depth_sensor", None)  # registered depth: K_depth is at the registered size
        wh = (sensor.out_wh if sensor is not None else rec.depth_size) or (w, h)
    else:
        K = rec.K_color
        wh = rec.color_size or image_size(rec.color_path)
    if tuple(wh) == (w, h):
        return np.asarray(K, dtype=np.float64).copy()
    return scale_K(K, tuple(wh), (w, h))


def make_run_fuser(voxel_size: float, max_depth: float, device, with_color: bool = True):
    from monoprior.fusion import make_fuser

    # SimpleRecon's weight ramps from 0.5 m to the 3 m limit: the ramp follows the limit (a close-range
    # run's limit of 48 cm would otherwise lie below its start and weigh every depth 0)
    return make_fuser("torch", voxel_size=voxel_size, max_depth=max_depth, min_depth=0.5 * float(max_depth) / 3.0,
                      with_color=with_color, device=str(device))


def load_gt_mesh(path):
    """A user's GT mesh, with a one-line InputError when it is missing or unreadable."""
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise InputError(p, "GT mesh not found")
    try:
        return trimesh.load(str(p), force="mesh", process=False)
    except Exception as e:  # noqa: BLE001
        raise InputError(p, f"cannot read GT mesh ({type(e).__name__}: {e})") from None


def frame_cameras(rec, pred_hw: tuple[int, int], gt_hw: tuple[int, int]):
    """``(pred_K_33, gt_K_33)`` for :meth:`FrameEvaluator.add`: the colour intrinsics at the map's
    resolution and the depth image's (``K_depth``) at the GT's; ``(None, None)`` when the record's
    depth is the colour camera's (``K_depth`` None: a nearest resize)."""
    if rec.K_depth is None:
        return None, None
    from monoprior.io.images import image_size
    from monoprior.io.sensors import depth_intrinsics

    cw, ch = rec.color_size if rec.color_size else image_size(rec.color_path)
    return scale_K(rec.K_color, (cw, ch), (pred_hw[1], pred_hw[0])), depth_intrinsics(rec, gt_hw)


class FrameEvaluator:
    """Per-frame depth metrics of the written maps (module docstring), accumulated over a sequence."""

    def __init__(self, scene: str, with_prior: bool = True, score_mask=None, gt_range_m: tuple[float, float] | None = None):
        self.scene = scene
        self.with_prior = with_prior
        # the valid GT depths (SimpleRecon's 0.5-10 m unless a run states another: a close-range capture)
        self.min_gt, self.max_gt = (float(gt_range_m[0]), float(gt_range_m[1])) if gt_range_m else (MIN_GT_M, MAX_GT_M)
        # optional ``(gt_K_33, gt_hw) -> bool (H, W)``: only these GT pixels are scored (e.g. those a
        # sensor prior was not given, monoprior.priors.sensor); the caller passes ``gt_K_33``
        self.score_mask = score_mask
        self.rows: dict = {}  # row name -> DepthMetricsAccumulator (published protocol)
        self.masked: dict = {}  # row name -> DepthMetricsAccumulator (own pixels only)
        self.coverage: dict[str, list[float]] = {}
        self.gt_pixels_outside = 0  # valid GT pixels outside the prediction's image (K_depth), not scored
        self.frames_with_gt_outside = 0
        self._remaps: dict = {}  # (K_pred, K_gt, map hw, GT hw) -> Remap, one per camera pair

    @property
    def prior(self):  # the "prior" row's accumulator, if any frame had one
        return self.rows.get("prior")

    def _acc(self, table: dict, name: str):
        from .depth import DepthMetricsAccumulator

        if name not in table:
            table[name] = DepthMetricsAccumulator(self.min_gt, self.max_gt)
        return table[name]

    def add(self, frame_id: str, pred_mm: np.ndarray, gt_m: np.ndarray, prior_mm: np.ndarray | None = None,
            masked: dict[str, np.ndarray] | None = None, pred_K_33: np.ndarray | None = None,
            gt_K_33: np.ndarray | None = None) -> dict:
        """Metrics of one frame from the written millimetre maps (any resolution); returns the
        prediction's. ``masked``: {row name: mm map} scored on its own pixels only. ``pred_K_33``:
        the colour camera's intrinsics at ``pred_mm``'s resolution, ``gt_K_33``: the GT depth's at its
        own (:func:`frame_cameras`); without them, or when they are one camera at two sizes, the maps
        are nearest-resized to the GT (module docstring)."""
        gt = np.asarray(gt_m, dtype=np.float32)
        valid_gt = np.isfinite(gt) & (gt > self.min_gt) & (gt < self.max_gt)
        if self.score_mask is not None:
            if gt_K_33 is None:
                raise ValueError("an evaluator with a score_mask needs the GT's intrinsics (gt_K_33)")
            keep = np.asarray(self.score_mask(gt_K_33, gt.shape), dtype=bool)
            valid_gt &= keep
            gt = np.where(keep, gt, np.float32(np.nan))
        remap = self._remap(pred_mm.shape, gt.shape, pred_K_33, gt_K_33)
        if remap is not None:
            outside = ~remap.inside_hw
            n_out = int((valid_gt & outside).sum())
            self.gt_pixels_outside += n_out
            self.frames_with_gt_outside += n_out > 0
            valid_gt &= ~outside
            gt = np.where(outside, np.float32(np.nan), gt)
        maps = {"prediction": pred_mm, **({"prior": prior_mm} if self.with_prior and prior_mm is not None else {})}
        out = None
        for name, mm in maps.items():
            m = self._score(self.rows, name, frame_id, self._on_gt(mm, remap, gt.shape), gt, valid_gt, fill=True)
            out = m if out is None else out
        for name, mm in (masked or {}).items():
            self._score(self.masked, name, frame_id, self._on_gt(mm, remap, gt.shape), gt, valid_gt, fill=False)
        return out

    def _remap(self, pred_hw, gt_hw, pred_K_33, gt_K_33) -> Remap | None:
        """The sampling of a ``pred_hw`` map at each pixel of the GT's grid through the intrinsics;
        None when the GT is the colour camera (a nearest resize)."""
        if pred_K_33 is None or gt_K_33 is None:
            return None
        Kp, Kg = np.asarray(pred_K_33, dtype=np.float64), np.asarray(gt_K_33, dtype=np.float64)
        key = (Kp.tobytes(), Kg.tobytes(), tuple(pred_hw), tuple(gt_hw))
        if key not in self._remaps:
            same = np.allclose(scale_K(Kp, (pred_hw[1], pred_hw[0]), (gt_hw[1], gt_hw[0])), Kg, rtol=0.0, atol=1e-6)
            self._remaps[key] = None if same else Remap(intrinsics_pixel_map(Kp, Kg, gt_hw), tuple(pred_hw))
        return self._remaps[key]

    @staticmethod
    def _on_gt(mm: np.ndarray, remap: Remap | None, gt_hw) -> np.ndarray:
        """A mm map (0 = no value) on the GT's grid; 0 outside the map's image."""
        if remap is None:
            return resize_nearest(mm, gt_hw)
        if tuple(mm.shape) != remap.src_hw:  # every map of a frame is written at the colour resolution
            raise ValueError(f"map of shape {mm.shape} beside a prediction of shape {remap.src_hw}")
        return np.nan_to_num(remap.nearest(mm, fill=0.0), nan=0.0).astype(mm.dtype)

    def _score(self, table, name, frame_id, mm, gt, valid_gt, fill: bool) -> dict:
        has = mm > 0
        if valid_gt.any():
            self.coverage.setdefault(name, []).append(float((has & valid_gt).sum() / valid_gt.sum()))
        acc = self._acc(table, name)
        if fill:
            return acc.add_frame(fill_holes_nearest(mm).astype(np.float32) / np.float32(1000.0), gt, self.scene, frame_id)
        g = np.where(has, gt, np.float32(np.nan))
        return acc.add_frame(np.where(has, mm.astype(np.float32) / np.float32(1000.0), np.float32(1.0)), g, self.scene, frame_id)

    def _cov(self, name: str) -> float | None:
        c = self.coverage.get(name)
        return float(np.mean(c)) if c else None

    def _rows(self, table: dict) -> dict:
        return {k: {**acc.frame_average(), **acc.scale_spread(), "coverage": 100.0 * (self._cov(k) or 0.0)}
                for k, acc in table.items() if len(acc)}

    def results(self) -> dict:
        pred = self.rows.get("prediction")
        return {
            "protocol": depth_protocol(self.min_gt, self.max_gt),
            "depth": self._rows(self.rows),
            "depth_masked": self._rows(self.masked),
            "depth_scene_avg": {k: acc.scene_average() for k, acc in self.rows.items() if len(acc)},
            "num_frames": len(pred) if pred is not None else 0,
            "num_frames_without_valid_gt": pred.skipped if pred is not None else 0,
            "prediction_coverage": self._cov("prediction"),
            "prior_coverage": self._cov("prior"),
            "gt_pixels_outside_prediction": self.gt_pixels_outside,
            "frames_with_gt_outside_prediction": self.frames_with_gt_outside,
            "per_frame": {k: acc.to_dict()["frames"] for k, acc in {**self.rows, **self.masked}.items()},
        }


def mean_nested(dicts: list[dict]) -> dict:
    """Element-wise mean of nested dicts of numbers (non-finite values and ``n_valid`` left out)."""
    out: dict = {}
    keys = list(dict.fromkeys(k for d in dicts for k in d))
    for k in keys:
        vals = [d[k] for d in dicts if k in d and d[k] is not None]
        if not vals:
            continue
        if isinstance(vals[0], dict):
            out[k] = mean_nested([v for v in vals if isinstance(v, dict)])
        elif k != "n_valid":
            fin = [float(v) for v in vals if isinstance(v, (int, float)) and math.isfinite(float(v))]
            if fin:
                out[k] = float(np.mean(fin))
    return out


def cost_volume_summary(entries: list[dict]) -> dict | None:
    """Frame average of the per-frame cost-volume metrics stored in frames.json entries."""
    cvs = [e["cost_volume"] for e in entries if isinstance(e.get("cost_volume"), dict)]
    if not cvs:
        return None
    return {**mean_nested(cvs), "num_frames": len(cvs)}


def guess_dataset(seq) -> str | None:
    """The benchmark a sequence belongs to, for published rows: the layout where it names the data
    (ScanNet, TUM, GMU), 7-Scenes only when its path says so (3DMatch uses the same layout)."""
    if seq.format in ("scannet", "tum", "gmu"):
        return seq.format
    path = str(seq.root).lower().replace("-", "").replace("_", "")
    if seq.format == "7scenes" and "7scenes" in path:
        return "7scenes"
    return None


class GTReference:
    """What a run's mesh is scored against without a user GT mesh: the TSDF mesh of the fused frames'
    full-resolution GT depth, each with its own intrinsics (:func:`gt_depth_K`), at ``voxel_size``
    (:data:`REFERENCE_VOXEL_M`) up to ``max_depth`` (the run's fusion max depth), and the visibility
    those depths give (:class:`~monoprior.evaluation.mesh.DepthVisibility`, DoubleTake's rule, at
    full resolution).

    With ``load_depth`` (``record -> GT depth``, the sequence's own loader) nothing of a frame is kept
    but its record: :meth:`add` queues it, the TSDF integrates the queued frames in their order when
    the mesh is first asked for (:meth:`extract_mesh`), and the visibility reads each frame's depth
    again when it is evaluated. Memory is then the TSDF's (the scene's surface) and one map, however
    many frames are fused, and a run's network does not share the cores with 2 cm fusion of full-size
    maps while it runs. :meth:`integrate` fuses a map at hand at once (keeping it for the visibility
    when there is no ``load_depth``). ``seconds``: the time spent integrating so far."""

    def __init__(self, max_depth: float, device, voxel_size: float = REFERENCE_VOXEL_M, load_depth=None):
        from .mesh import DepthVisibility

        self.voxel_size, self.max_depth = float(voxel_size), float(max_depth)
        self.fuser = make_run_fuser(self.voxel_size, self.max_depth, device, with_color=False)
        self.visibility = DepthVisibility()
        self.load_depth = load_depth
        self._queued: list = []  # records added but not yet integrated, in frame order
        self.seconds = 0.0

    @property
    def frames_integrated(self) -> int:
        """The frames the reference holds (queued ones included)."""
        return self.fuser.frames_integrated + len(self._queued)

    def _lazy_view(self, rec):
        def load():
            gt = self.load_depth(rec)
            return gt, gt_depth_K(rec, gt.shape), rec.world_T_cam
        return load

    def add(self, rec) -> None:
        """Queue one frame whose GT depth ``load_depth`` reads (integrated by :meth:`extract_mesh`)."""
        if self.load_depth is None:
            raise ValueError("GTReference.add needs load_depth; integrate() a map at hand instead")
        self._queued.append(rec)
        self.visibility.add_lazy(self._lazy_view(rec))

    def integrate(self, rec, gt_m: np.ndarray) -> None:
        """One frame's GT depth (metres, NaN / 0 none) at its own resolution, fused now (after any
        queued frames)."""
        self._integrate_queued()
        self._fuse(rec, gt_m)
        if self.load_depth is not None:
            self.visibility.add_lazy(self._lazy_view(rec))
        else:
            self.visibility.add(np.nan_to_num(np.asarray(gt_m, dtype=np.float32), nan=0.0), gt_depth_K(rec, gt_m.shape),
                                rec.world_T_cam)

    def _fuse(self, rec, gt_m: np.ndarray) -> None:
        import time

        t0 = time.perf_counter()
        d = np.nan_to_num(np.asarray(gt_m, dtype=np.float32), nan=0.0)
        self.fuser.integrate(d, gt_depth_K(rec, gt_m.shape), rec.world_T_cam)
        self.seconds += time.perf_counter() - t0

    def _integrate_queued(self) -> None:
        queued, self._queued = self._queued, []
        for rec in queued:
            self._fuse(rec, self.load_depth(rec))

    def extract_mesh(self):
        self._integrate_queued()
        return self.fuser.extract_mesh()

    def describe(self) -> dict:
        return {"source": "TSDF of the fused frames' full-resolution GT depth (their own intrinsics)",
                "voxel_size": self.voxel_size, "max_depth": self.max_depth, "frames": self.frames_integrated}


VISIBLE_NOTE = ("accuracy and precision over the predicted points that the GT depth sees (up to 0.3 m behind it, "
                "in some fused frame; DoubleTake's visibility rule); all_points: the same over every predicted point")


def mesh_result(mesh, gt_mesh_path, gt_ref: GTReference | None, mesh_samples: int) -> dict | None:
    """Mesh metrics (None without a reference): against the user's GT mesh by TransformerFusion's rule
    (:data:`MESH_PROTOCOL_GT_MESH`), else against ``gt_ref`` by the published protocol
    (:data:`MESH_PROTOCOL`; ``"all_points"``: the same over every predicted point)."""
    from .mesh import mesh_metrics, sampled_mesh_metrics

    if gt_mesh_path:
        ref = load_gt_mesh(gt_mesh_path)
        if not len(getattr(ref, "vertices", [])):
            return None
        m = mesh_metrics(mesh, ref, threshold=MESH_THRESHOLD_M, num_samples=mesh_samples)
        return {"protocol": MESH_PROTOCOL_GT_MESH, **m, "gt": str(gt_mesh_path)}
    if gt_ref is None or not gt_ref.frames_integrated:
        return None
    ref = gt_ref.extract_mesh()
    if not len(ref.faces):
        return None
    m = sampled_mesh_metrics(mesh, ref, gt_ref.visibility, threshold=MESH_THRESHOLD_M, num_samples=mesh_samples)
    ref_info = {**gt_ref.describe(), **{f"sampled_{k}": v for k, v in m.pop("reference_sampling").items()}}
    return {"protocol": mesh_protocol(gt_ref.voxel_size), **m, "visibility": VISIBLE_NOTE, "reference": ref_info,
            "gt": f"fused from the full-resolution GT depth at {gt_ref.voxel_size * 100:g} cm voxels"}


def _run_fingerprint(pdir: Path) -> dict:
    rj = pdir / "run.json"
    if rj.is_file():
        try:
            fp = json.loads(rj.read_text()).get("fingerprint", {})
            return fp if isinstance(fp, dict) else {}
        except (ValueError, AttributeError):
            pass
    return {}


def _run_max_depth(pdir: Path) -> float:
    """The fusion max depth of the run that wrote ``pdir`` (default 3 m): the reference's max depth."""
    try:
        return float(_run_fingerprint(pdir).get("fusion_max_depth", 3.0))
    except (ValueError, TypeError):
        return 3.0


def gt_as_prediction(run_dir, out_dir) -> Path:
    """A run folder whose prediction is the GT depth, for ``evaluate_outputs``: for each frame of the
    run in ``run_dir`` (its ``frames.json`` order) the GT depth as ``out_dir/depth/<frame_id>.png`` (mm,
    at the GT's resolution), and ``out_dir/mesh.ply`` fused from those PNGs as ``monoprior run`` fuses
    its predictions: nearest-resized to the run's fusion resolution (the model's s0 size), the GT's
    intrinsics scaled there, the run's voxel size and fusion max depth (``run.json``, copied)."""
    import shutil

    from monoprior.io.atomic import atomic_path
    from monoprior.io.images import depth_to_uint16_mm, write_mm_png
    from monoprior.io.readers import read_sequence

    rdir, odir = Path(run_dir), Path(out_dir)
    fp = _run_fingerprint(rdir)
    if "sequence" not in fp or not (rdir / "frames.json").is_file():
        raise InputError(rdir, "not a monoprior run folder (run.json with a fingerprint and frames.json expected)")
    mc = fp.get("model_config") or {}
    fuse_hw = (int(mc.get("image_height", 192)) // 2, int(mc.get("image_width", 256)) // 2)
    seq = read_sequence(fp["sequence"], format=fp.get("format"), **(fp.get("reader_options") or {}))
    by_id = {r.frame_id: r for r in seq.records}
    (odir / "depth").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(rdir / "run.json", odir / "run.json")
    fuser = make_run_fuser(float(fp.get("voxel_size", 0.04)), float(fp.get("fusion_max_depth", 3.0)), "cpu", with_color=False)
    for e in json.loads((rdir / "frames.json").read_text()).get("frames", []):
        rec = by_id.get(e.get("frame_id"))
        if rec is None or rec.depth_path is None:
            continue
        gt = seq.load_depth(rec)
        mm = depth_to_uint16_mm(gt)
        write_mm_png(odir / "depth" / f"{rec.frame_id}.png", mm)
        K_f = scale_K(gt_depth_K(rec, gt.shape), (gt.shape[1], gt.shape[0]), (fuse_hw[1], fuse_hw[0]))
        fuser.integrate(resize_nearest(mm, fuse_hw).astype(np.float32) / np.float32(1000.0), K_f, rec.world_T_cam)
    with atomic_path(odir / "mesh.ply") as tmp:
        fuser.extract_mesh().export(str(tmp), file_type="ply")
    return odir


def _check_prediction_shape(path, pred_hw, rec) -> None:
    """InputError when a prediction has another shape than the colour frame it is of (the run read the
    frames with other options, e.g. ``--crop``): scoring it would misalign every pixel."""
    from monoprior.io.images import image_size

    cw, ch = rec.color_size if rec.color_size else image_size(rec.color_path)
    h, w = pred_hw
    if abs(w * ch - h * cw) > 0.01 * cw * ch:
        raise InputError(path, f"is {w}x{h} but the sequence's colour frames are {cw}x{ch}: read the sequence with "
                         "the run's own reader options (its run.json 'config.reader', e.g. --crop)")


def evaluate_outputs(sequence: str, pred_dir: str, format: str | None = None, reader_options: dict | None = None,
                     gt_mesh: str | None = None, mesh_samples: int = 200_000, progress: bool = False,
                     dataset: str | None = None) -> dict:
    """Metrics of the depth PNGs in ``pred_dir/depth`` (and ``pred_dir/prior``; ``pred_dir/depth_filtered``
    as masked rows) against the sequence's GT, exactly as ``monoprior run`` computes them, plus mesh
    metrics of ``pred_dir/mesh.ply`` against ``gt_mesh`` (:data:`MESH_PROTOCOL_GT_MESH`) or the
    :class:`GTReference` of the same frames' full-resolution GT depth up to the run's fusion max depth
    (``pred_dir/run.json``; default 3 m) by :data:`MESH_PROTOCOL`. Returns a results dict for :mod:`.tables`."""
    from tqdm import tqdm

    from monoprior.io.readers import read_sequence

    pdir = Path(pred_dir)
    ddir = pdir / "depth"
    if not ddir.is_dir():
        raise InputError(ddir, "no depth/ folder of predicted PNGs here (expected the --out folder of monoprior run)")
    from monoprior.io.sequence import parse_crop

    ran = (_run_fingerprint(pdir).get("reader_options") or {}).get("crop")
    if parse_crop(ran) != parse_crop((reader_options or {}).get("crop")):
        raise InputError(pdir / "run.json", f"the run cropped the frames with --crop {ran}" if ran else
                         "the run read the frames whole: evaluate them without --crop")
    seq = read_sequence(sequence, format=format, **(reader_options or {}))
    if not seq.has_depth:
        raise InputError(sequence, "the sequence has no GT depth to evaluate against")
    max_depth = _run_max_depth(pdir)
    has_mesh = (pdir / "mesh.ply").is_file()
    ev = FrameEvaluator(seq.name, with_prior=(pdir / "prior").is_dir())
    fdir = pdir / "depth_filtered"
    gt_ref = GTReference(max_depth, "cpu", load_depth=seq.load_depth) if (has_mesh and not gt_mesh) else None
    n_pred = 0
    unreadable = []
    for rec in tqdm(seq.records, desc="monoprior evaluate", unit="frame", disable=not progress, file=sys.stderr, leave=False):
        p = ddir / f"{rec.frame_id}.png"
        if not p.is_file() or rec.depth_path is None:
            continue
        pred_mm = read_mm_png(p)
        if pred_mm is None:
            unreadable.append(rec.frame_id)
            warnings.warn(f"{p}: unreadable prediction, frame skipped", FrameSkippedWarning, stacklevel=2)
            continue
        prior_mm = read_mm_png(pdir / "prior" / f"{rec.frame_id}.png") if ev.with_prior else None
        if prior_mm is not None and not prior_mm.any():
            prior_mm = None  # the "none" prior wrote zeros
        filt = read_mm_png(fdir / f"{rec.frame_id}.png") if fdir.is_dir() else None
        try:
            gt = seq.load_depth(rec)
        except InputError as e:
            warnings.warn(f"frame {rec.frame_id}: GT depth unreadable, not evaluated ({e})", FrameSkippedWarning, stacklevel=2)
            continue
        n_pred += 1
        _check_prediction_shape(p, pred_mm.shape, rec)
        pred_K, gt_K = frame_cameras(rec, pred_mm.shape, gt.shape)
        ev.add(rec.frame_id, pred_mm, gt, prior_mm, masked={"prediction_filtered": filt} if filt is not None else None,
               pred_K_33=pred_K, gt_K_33=gt_K)
        if gt_ref is not None:
            gt_ref.integrate(rec, gt)
    if n_pred == 0:
        raise InputError(ddir, "no predicted depth PNG matches a frame of the sequence that has GT depth")
    res = ev.results()
    results = {"dataset": dataset or guess_dataset(seq), "format": seq.format, "sequence": str(sequence), "pred": str(pdir),
               **{k: res[k] for k in ("protocol", "depth", "depth_masked", "depth_scene_avg", "num_frames",
                                      "prediction_coverage", "prior_coverage", "gt_pixels_outside_prediction",
                                      "frames_with_gt_outside_prediction")},
               "unreadable_predictions": unreadable}
    fj = pdir / "frames.json"
    if fj.is_file():
        try:
            ents = [e for e in json.loads(fj.read_text()).get("frames", []) if isinstance(e, dict)]
        except (ValueError, AttributeError):
            ents = []
        cvs = cost_volume_summary([e for e in ents if (ddir / f"{e.get('frame_id')}.png").is_file()])
        if cvs is not None:
            results["cost_volume"] = cvs  # computed by the run from the model's volumes (not from PNGs)
    if has_mesh:
        import trimesh

        mesh = trimesh.load(str(pdir / "mesh.ply"), force="mesh", process=False)
        m = mesh_result(mesh, gt_mesh, gt_ref, mesh_samples)
        if m is not None:
            results["mesh"] = {"prediction": m}
    return results


__all__ = ["EMPTY_FILL_M", "FrameEvaluator", "MESH_PROTOCOL", "MESH_PROTOCOL_GT_MESH", "MESH_THRESHOLD_M", "PROTOCOL",
           "REFERENCE_VOXEL_M", "cost_volume_summary", "evaluate_outputs", "fill_holes_nearest", "frame_cameras",
           "gt_depth_K", "GTReference", "gt_as_prediction", "guess_dataset", "load_gt_mesh", "make_run_fuser", "mean_nested",
           "mesh_protocol", "mesh_result", "scale_K", "scaled_gt_range"]
