"""The main job behind ``monoprior run`` (and ``monoprior demo``): online depth, TSDF mesh, report.

:func:`run_job` feeds a posed sequence frame by frame to the :class:`~.online.OnlineDepthEstimator`
and writes, under ``out``:

* ``depth/<frame_id>.png`` and ``prior/<frame_id>.png``: uint16 millimetres at the colour image's
  resolution (nearest upsampling of the prediction, as the test protocol), 0 = no value;
* ``frames.json``: each predicted frame's id, source ids and per-stage timings (rewritten
  atomically every few frames, so an interrupted run keeps a consistent record);
* ``mesh.ply``: TSDF fusion of the predicted depths (unless ``fuse=False``);
* ``metrics.json`` when the sequence has GT depth: the protocol's depth metrics of the prediction
  and of the prior alone on the same frames, and mesh metrics against a mesh fused from GT depth
  with the same fuser (or a given GT mesh);
* ``report.html`` (with an interactive 3-D view of the mesh and the camera path when plotly is installed); ``run.json`` (the options, checked on ``--resume``).

Determinism and resume: every downstream quantity (metrics, fusion, thumbnails) is computed from
the millimetre values exactly as written to disk, and an untrained model is built from a fixed
seed, so ``resume=True`` (which skips frames whose PNGs exist, re-reading them instead) gives files
identical to an uninterrupted run. Fusion runs at the model's output resolution: the written PNG
is nearest-resized back to it.

Memory stays flat over sequence length: the estimator keeps only frames that can still be
sources; the job keeps per-frame metric numbers, a few report thumbnails and the voxel blocks.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from monoprior.io.atomic import atomic_path, finite_json, write_json_atomic
from monoprior.io.errors import FrameSkippedWarning, InputError
from monoprior.io.images import depth_to_uint16_mm

from .online import OnlineConfig, OnlineDepthEstimator
from .weights_registry import file_sha256

FRAMES_JSON_EVERY = 10  # rewrite frames.json every this many predicted frames
REPORT_FRAMES = 8
MIN_BASELINE_M = 0.01  # below this camera travel to every source, a prediction has no multi-view signal


class UntrainedWarning(UserWarning):
    """The model has random weights: its depth means nothing."""


@dataclass
class RunConfig:
    sequence: str
    out: str
    format: str | None = None
    reader_options: dict = field(default_factory=dict)
    weights: str | None = None  # .safetensors path or registered name; None: the shipped default for the
    # prior if installed (weights_registry.resolve_run_defaults), else untrained; "untrained": random init
    model_config: object = "lite"  # preset name or ModelConfig, used when there are no weights
    model: str = "mpf"  # "mpf" (the network) or "geometric" (training-free plane sweep, model.geometric;
    # takes no weights, a GeometricConfig as model_config, and no prior unless one is given)
    prior: str | None = None  # None: "fastdepth" when prior_weights is given, else "none"
    prior_weights: str | None = None
    prior_cache: str | None = None  # folder for a PriorCache (optional)
    device: str = "auto"
    threads: int | None = None
    frames: str = "keyframes"  # or "all"
    fuse: bool = True
    resume: bool = False
    max_frames: int | None = None
    voxel_size: float = 0.04
    fusion_max_depth: float = 3.0
    gt_mesh: str | None = None
    report_frames: int = REPORT_FRAMES
    mesh_samples: int = 200_000
    progress: bool = True
    seed: int = 0


@dataclass
class RunSummary:
    out: Path
    frames_read: int
    frames_predicted: int
    frames_resumed: int
    frames_skipped: int
    seconds: float
    timings: dict  # stage -> mean seconds per predicted frame
    metrics: dict | None
    untrained: bool
    mesh_vertices: int | None
    note: str | None = None  # e.g. which shipped default weights were chosen

    def line(self) -> str:
        fps = self.frames_read / max(self.seconds, 1e-9)
        s = (f"{self.frames_read} frames read, {self.frames_predicted} predicted"
             f"{f' ({self.frames_resumed} resumed)' if self.frames_resumed else ''}"
             f"{f', {self.frames_skipped} skipped' if self.frames_skipped else ''} in {self.seconds:.1f} s "
             f"({fps:.2f} frames/s, {sum(self.timings.values()):.3f} s per predicted frame)")
        if self.metrics and self.metrics.get("depth"):
            d = self.metrics["depth"]
            p, q = d.get("prediction", {}).get("abs_rel"), d.get("prior", {}).get("abs_rel")
            if p is not None:
                s += f"; AbsRel {p:.3f}" + (f" (prior {q:.3f})" if q is not None else "")
        if self.mesh_vertices is not None:
            s += f"; mesh {self.mesh_vertices} vertices"
        if self.untrained:
            s += "; UNTRAINED weights"
        return s + f" -> {self.out}"


# ---------------------------------------------------------------------------------------- helpers
def resolve_device(device: str | None) -> torch.device:
    d = (device or "auto").lower()
    if d == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if d.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(None, f"--device {device}: no CUDA device is available (use --device cpu)")
    try:
        return torch.device(d)
    except RuntimeError:
        raise InputError(None, f"--device must be auto, cpu or cuda[:N], got {device!r}") from None


def build_model(weights: str | None, model_config="lite", device="cpu", seed: int = 0, kind: str = "mpf"):
    """``(model, weights_path or None)``. No weights: a seeded random init of the preset (warned).
    ``kind="geometric"``: the training-free estimator (``model_config`` a GeometricConfig, else its defaults)."""
    from monoprior.model import MPFModel, ModelConfig, get_config, load_weights

    from .weights_registry import resolve_weights

    if kind == "geometric":
        from monoprior.model.geometric import GeometricConfig, GeometricDepthModel, geometric_config_from_dict

        if weights is not None:
            raise InputError(None, "--model geometric is training-free: it takes no --weights")
        gcfg = model_config if isinstance(model_config, GeometricConfig) else GeometricConfig()
        if isinstance(model_config, (str, Path)) and str(model_config).lower().endswith(".json"):  # --config FILE.json
            try:
                gcfg = geometric_config_from_dict(json.loads(Path(model_config).read_text()))
            except (OSError, ValueError) as e:
                raise InputError(model_config, f"bad geometric config ({e})") from None
        return GeometricDepthModel(gcfg).to(device).eval(), None
    if kind != "mpf":
        raise InputError(None, f"--model must be 'mpf' or 'geometric', got {kind!r}")
    path = resolve_weights(weights)
    if path is not None:
        return load_weights(path, device=device).eval(), path
    cfg = model_config if isinstance(model_config, ModelConfig) else get_config(str(model_config))
    warnings.warn("no trained MPF weights given (--weights): using a randomly initialised "
                  f"'{cfg.name}' model, so the predicted depth is UNTRAINED and meaningless", UntrainedWarning, stacklevel=2)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = MPFModel(cfg)
    return model.to(device).eval(), None


def build_prior(name: str | None, weights: str | None, device):
    from monoprior.priors import canonical_name, get_prior

    if name is None:
        name = "fastdepth" if weights else "none"
    return get_prior(canonical_name(name), weights=weights, device=device)


def resize_nearest(a_hw: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Nearest resize as ``F.interpolate(mode="nearest")`` (the protocol's upsampling)."""
    if tuple(a_hw.shape[:2]) == tuple(hw):
        return a_hw
    a = np.ascontiguousarray(a_hw)
    t = torch.from_numpy(a if a.flags.writeable else a.copy())
    dt = t.dtype
    t = t.to(torch.float64) if dt != torch.float64 else t
    out = F.interpolate(t[None, None], size=tuple(hw), mode="nearest")[0, 0]
    return out.to(dt).numpy()


def resize_area_rgb(img_hw3: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    if tuple(img_hw3.shape[:2]) == tuple(hw):
        return img_hw3
    t = torch.from_numpy(np.array(img_hw3, dtype=np.uint8, copy=True)).permute(2, 0, 1)[None].float()
    mode = "area" if (hw[0] <= img_hw3.shape[0] and hw[1] <= img_hw3.shape[1]) else "bilinear"
    out = F.interpolate(t, size=tuple(hw), mode=mode, **({} if mode == "area" else {"align_corners": False}))
    return out[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()


def scale_K(K_33: np.ndarray, from_wh: tuple[int, int], to_wh: tuple[int, int]) -> np.ndarray:
    from monoprior.geometry import resize_intrinsics

    return resize_intrinsics(np.asarray(K_33, dtype=np.float64).copy(), from_wh, to_wh)


def write_mm_png(path: Path, mm_hw: np.ndarray) -> None:
    from PIL import Image

    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(mm_hw.astype(np.uint16))).save(tmp, format="PNG")


def read_mm_png(path: Path) -> np.ndarray | None:
    """uint16 array of one of our PNGs, or None when it is missing or unreadable."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            a = np.asarray(im)
    except Exception:  # noqa: BLE001 - any unreadable file counts as not written
        return None
    if a.ndim != 2:
        return None
    return a.astype(np.uint16)


def mm_to_m(mm_hw: np.ndarray) -> np.ndarray:
    """uint16 mm -> float32 metres with NaN for 0."""
    d = mm_hw.astype(np.float32) / np.float32(1000.0)
    d[mm_hw == 0] = np.nan
    return d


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


def check_disk_space(out: Path, frames: int, width: int, height: int, mode: str) -> None:
    """InputError when the disk under ``out`` obviously cannot hold the run's outputs."""
    probe = out
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    try:
        free = shutil.disk_usage(probe).free
    except OSError:
        return
    predicted = frames if mode == "all" else max(1, frames // 3)
    # two uint16 PNGs per predicted frame (nearest-upsampled depth compresses to ~2-10 % of raw on
    # ICL-NUIM; 15 % allows for noisy priors), plus the mesh and the report
    need = int(predicted * 2 * width * height * 2 * 0.15 + 64 * 2**20)
    if free < need:
        raise InputError(out, f"only {free / 2**20:.0f} MiB free on this disk; this run needs about {need / 2**20:.0f} MiB")


def _export_mesh(mesh, path: Path) -> None:
    with atomic_path(path) as tmp:
        mesh.export(str(tmp), file_type="ply")


class FrameEvaluator:
    """Per-frame depth metrics (prediction and prior) and GT fusion, shared by run and evaluate."""

    def __init__(self, scene: str, with_prior: bool = True):
        from .depth import DepthMetricsAccumulator

        self.scene = scene
        self.pred = DepthMetricsAccumulator()
        self.prior = DepthMetricsAccumulator() if with_prior else None
        self.coverage: list[float] = []
        self.prior_coverage: list[float] = []

    def add(self, frame_id: str, pred_mm: np.ndarray, gt_m: np.ndarray, prior_mm: np.ndarray | None = None) -> dict:
        """Metrics of one frame from the written millimetre maps (any resolution; nearest-resized to the
        GT's). Pixels without a value (0) are left out of that map's metrics; coverage is recorded."""
        gt = np.asarray(gt_m, dtype=np.float32)
        valid_gt = np.isfinite(gt) & (gt > 0.5) & (gt < 10.0)
        m = self._one(self.pred, self.coverage, frame_id, resize_nearest(pred_mm, gt.shape), gt, valid_gt)
        if self.prior is not None and prior_mm is not None:
            self._one(self.prior, self.prior_coverage, frame_id, resize_nearest(prior_mm, gt.shape), gt, valid_gt)
        return m

    def _one(self, acc, coverage, frame_id, mm, gt, valid_gt):
        has = mm > 0
        if valid_gt.any():
            coverage.append(float((has & valid_gt).sum() / valid_gt.sum()))
        g = np.where(has, gt, np.float32(np.nan))
        return acc.add_frame(np.where(has, mm.astype(np.float32) / np.float32(1000.0), np.float32(1.0)), g, self.scene, frame_id)

    def results(self) -> dict:
        depth = {}
        if len(self.pred):
            depth["prediction"] = self.pred.frame_average()
        if self.prior is not None and len(self.prior):
            depth["prior"] = self.prior.frame_average()
        return {
            "depth": depth,
            "depth_scene_avg": {k: v for k, v in (("prediction", self.pred.scene_average() if len(self.pred) else None),
                                                  ("prior", self.prior.scene_average() if self.prior is not None and len(self.prior) else None)) if v},
            "num_frames": len(self.pred),
            "num_frames_without_valid_gt": self.pred.skipped,
            "prediction_coverage": float(np.mean(self.coverage)) if self.coverage else None,
            "prior_coverage": float(np.mean(self.prior_coverage)) if self.prior_coverage else None,
            "per_frame": {"prediction": self.pred.to_dict()["frames"],
                          **({"prior": self.prior.to_dict()["frames"]} if self.prior is not None else {})},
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


def make_run_fuser(voxel_size: float, max_depth: float, device, with_color: bool = True):
    from monoprior.fusion import make_fuser

    return make_fuser("torch", voxel_size=voxel_size, max_depth=max_depth, with_color=with_color, device=str(device))


# ---------------------------------------------------------------------------------------- the job
class _Thumbs:
    """Keeps at most ``n`` report frames, spread evenly over the sequence (deterministically)."""

    def __init__(self, num_frames: int, n: int, width: int = 256):
        n = max(0, min(n, num_frames))
        self.targets = sorted({round(k * (num_frames - 1) / max(n - 1, 1)) for k in range(n)}) if n else []
        self.width = width
        self.frames = []
        self._next = 0

    def wants(self, index: int) -> bool:
        return self._next < len(self.targets) and index >= self.targets[self._next]

    def add(self, index, frame_id, color, pred_mm, prior_mm, gt_m):
        from .report import ReportFrame

        while self._next < len(self.targets) and self.targets[self._next] <= index:
            self._next += 1
        h, w = color.shape[:2]
        tw = min(self.width, w)
        th = max(1, round(h * tw / w))
        gt = None if gt_m is None else resize_nearest(np.asarray(gt_m, np.float32), (th, tw))
        self.frames.append(ReportFrame(frame_id, resize_area_rgb(color, (th, tw)),
                                       pred=mm_to_m(resize_nearest(pred_mm, (th, tw))),
                                       prior=None if prior_mm is None else mm_to_m(resize_nearest(prior_mm, (th, tw))),
                                       gt=gt))


def _load_resume_state(out: Path, fingerprint: dict) -> dict:
    run_json = out / "run.json"
    if not run_json.is_file():
        return {}
    try:
        old = json.loads(run_json.read_text())
    except ValueError:
        raise InputError(run_json, "unreadable run.json: cannot resume; rerun without --resume") from None
    if old.get("fingerprint") != fingerprint:
        diff = sorted(k for k in set(old.get("fingerprint", {})) | set(fingerprint)
                      if old.get("fingerprint", {}).get(k) != fingerprint.get(k))
        raise InputError(out, f"cannot resume: the outputs there were made with other options ({', '.join(diff)}); "
                         "rerun without --resume or choose another --out")
    entries = {}
    fj = out / "frames.json"
    if fj.is_file():
        try:
            for e in json.loads(fj.read_text()).get("frames", []):
                entries[e["frame_id"]] = e
        except (ValueError, KeyError, TypeError, AttributeError):
            entries = {}
    return entries


def _clear_outputs(out: Path) -> None:
    for sub in ("depth", "prior"):
        d = out / sub
        if d.is_dir():
            for p in d.glob("*.png"):
                p.unlink()
    for name in ("frames.json", "metrics.json", "mesh.ply", "report.html"):
        (out / name).unlink(missing_ok=True)


def run_job(cfg: RunConfig) -> RunSummary:
    """Run the main job (module docstring). Bad input raises InputError; bad frames are skipped."""
    from tqdm import tqdm

    from monoprior.io.readers import read_sequence
    from monoprior.model import config_to_dict

    from .mesh import mesh_metrics
    from .report import MeshView, Report, render_mesh_view, write_report

    t_start = time.perf_counter()
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    if cfg.frames not in ("keyframes", "all"):
        raise InputError(None, f"--frames must be 'keyframes' or 'all', got {cfg.frames!r}")
    if cfg.voxel_size <= 0 or not math.isfinite(cfg.voxel_size):
        raise InputError(None, f"--voxel-size must be a positive number of metres, got {cfg.voxel_size}")
    device = resolve_device(cfg.device)
    opts = dict(cfg.reader_options)
    if cfg.max_frames is not None:
        if cfg.max_frames < 1:
            raise InputError(None, f"--max-frames must be >= 1, got {cfg.max_frames}")
        opts["max_frames"] = int(cfg.max_frames)
    seq = read_sequence(cfg.sequence, format=cfg.format, **opts)
    n = len(seq)
    if n == 0:
        raise InputError(cfg.sequence, "the sequence has no readable frames")
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise InputError(out, "--out exists and is not a folder")
    rec0 = seq.records[0]
    w0, h0 = rec0.color_size or (640, 480)
    check_disk_space(out, n, w0, h0, cfg.frames)

    from .weights_registry import resolve_run_defaults

    geometric = cfg.model == "geometric"
    if geometric:  # no MPF weights to default to; the prior only when asked for
        from .weights_registry import resolve_prior_weights

        weights_spec, prior_name, prior_weights, note = cfg.weights, cfg.prior, resolve_prior_weights(cfg.prior_weights), None
    else:
        weights_spec, prior_name, prior_weights, note = resolve_run_defaults(cfg.weights, cfg.prior, cfg.prior_weights)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UntrainedWarning)
        model, weights_path = build_model(weights_spec, cfg.model_config, device, cfg.seed, kind=cfg.model)
    untrained = weights_path is None and not geometric
    for w in caught:
        warnings.warn(str(w.message), w.category, stacklevel=2)
    prior = build_prior(prior_name, prior_weights, device)
    prior_cache = None
    if cfg.prior_cache:
        from monoprior.priors import PriorCache

        prior_cache = PriorCache(cfg.prior_cache)
    mcfg = model.cfg
    fuse_hw = (mcfg.image_height // 2, mcfg.image_width // 2)  # the model's s0 output size

    fingerprint = {
        "sequence": str(Path(cfg.sequence).resolve()), "format": seq.format, "frames_available": n,
        "reader_options": finite_json(opts), "weights": (f"{weights_path}#{file_sha256(weights_path)[:16]}" if weights_path else "none (geometric)" if geometric else f"untrained-seed{cfg.seed}"),
        "model_config": config_to_dict(mcfg), "prior": prior.cache_key, "frames": cfg.frames,
        "voxel_size": cfg.voxel_size, "fusion_max_depth": cfg.fusion_max_depth, "fuse": cfg.fuse,
        "prior_cache": bool(cfg.prior_cache),
    }
    out.mkdir(parents=True, exist_ok=True)
    old_entries = _load_resume_state(out, fingerprint) if cfg.resume else {}
    for sub in (out, out / "depth", out / "prior"):  # leftovers of a killed run's atomic writes
        if sub.is_dir():
            for p in sub.glob(".tmp-*"):
                p.unlink(missing_ok=True)
    if not cfg.resume and (out / "run.json").is_file():
        _clear_outputs(out)
    write_json_atomic(out / "run.json", {"fingerprint": fingerprint, "untrained": untrained})
    (out / "depth").mkdir(exist_ok=True)
    (out / "prior").mkdir(exist_ok=True)

    est = OnlineDepthEstimator(model, prior, OnlineConfig(frames=cfg.frames, seed=cfg.seed), device=device,
                               prior_cache=prior_cache, sequence_name=str(Path(cfg.sequence).resolve()))
    has_gt = seq.has_depth
    from .cost_volume import multiscale_cost_volume_metrics
    evaluator = FrameEvaluator(seq.name, with_prior=prior.name != "none") if has_gt else None
    fuser = make_run_fuser(cfg.voxel_size, cfg.fusion_max_depth, device) if cfg.fuse else None
    gt_fuser = make_run_fuser(cfg.voxel_size, cfg.fusion_max_depth, device) if (cfg.fuse and has_gt and not cfg.gt_mesh) else None
    thumbs = _Thumbs(n, cfg.report_frames)
    entries: list[dict] = []
    skipped: list[dict] = []
    stage_sum: dict[str, float] = defaultdict(float)
    n_timed = 0
    n_resumed = 0
    n_nonfinite = 0
    n_small_baseline = 0
    gt_unreadable = 0

    def frames_doc(complete: bool) -> dict:
        return finite_json({"sequence": str(cfg.sequence), "name": seq.name, "format": seq.format, "num_frames": n,
                            "complete": complete, "untrained": untrained, "selection": cfg.frames,
                            "frames": entries, "skipped": skipped})

    bar = tqdm(total=n, desc="monoprior run", unit="frame", disable=not cfg.progress, file=sys.stderr,
               dynamic_ncols=True, leave=False)
    try:
        for i in range(n):
            rec = seq.records[i]
            fid = rec.frame_id
            bar.update(1)
            t0 = time.perf_counter()
            try:
                image = seq.load_color(rec)
            except InputError as e:
                skipped.append({"frame_id": fid, "reason": str(e)})
                warnings.warn(f"skipping frame {fid}: {e}", FrameSkippedWarning, stacklevel=2)
                continue
            if image.ndim != 3 or image.shape[2] != 3:
                skipped.append({"frame_id": fid, "reason": f"colour image has shape {image.shape}"})
                warnings.warn(f"skipping frame {fid}: colour image has shape {image.shape}", FrameSkippedWarning, stacklevel=2)
                continue
            t_load = time.perf_counter() - t0
            H, W = image.shape[:2]
            dpath, ppath = out / "depth" / f"{fid}.png", out / "prior" / f"{fid}.png"
            pred_mm = prior_mm = None
            if cfg.resume and dpath.is_file() and ppath.is_file():
                pred_mm, prior_mm = read_mm_png(dpath), read_mm_png(ppath)
                if pred_mm is None or prior_mm is None or pred_mm.shape != (H, W) or prior_mm.shape != (H, W):
                    pred_mm = prior_mm = None
            old = old_entries.get(fid, {})
            # a written frame whose cost-volume metrics were lost with an unsaved frames.json is
            # recomputed (deterministically: the same bytes are written again)
            if pred_mm is not None and has_gt and rec.depth_path is not None and "cost_volume" not in old:
                pred_mm = prior_mm = None
            done = pred_mm is not None
            pred = est.feed(i, fid, image, rec.K_color, rec.world_T_cam, compute=not done,
                            keep_volumes=has_gt and rec.depth_path is not None)
            srcs, is_kf = est.last_selection
            if srcs is None:
                continue
            timings: dict[str, float] | None
            baseline = max(float(np.linalg.norm(rec.world_T_cam[:3, 3] - seq.records[j].world_T_cam[:3, 3])) for j in srcs)
            if baseline < MIN_BASELINE_M:
                n_small_baseline += 1
            cv = None
            if done:
                n_resumed += 1
                timings = old.get("timings")
                cv = old.get("cost_volume")
            else:
                timings = {"load": t_load, **pred.timings}
                t = time.perf_counter()
                pred_mm = depth_to_uint16_mm(resize_nearest(pred.depth_hw, (H, W)))
                prior_mm = depth_to_uint16_mm(resize_nearest(pred.prior_depth_hw, (H, W)))
                write_mm_png(dpath, pred_mm)
                write_mm_png(ppath, prior_mm)
                timings["write"] = time.perf_counter() - t
                n_nonfinite += pred.nonfinite

            gt = None
            if has_gt and rec.depth_path is not None:
                t = time.perf_counter()
                try:
                    gt = seq.load_depth(rec)
                except InputError as e:
                    gt_unreadable += 1
                    warnings.warn(f"frame {fid}: GT depth unreadable, not evaluated ({e})", FrameSkippedWarning, stacklevel=2)
                if gt is not None and evaluator is not None:
                    evaluator.add(fid, pred_mm, gt, prior_mm if evaluator.prior is not None else None)
                if gt is not None and not done and pred.volumes is not None:
                    cv = finite_json(multiscale_cost_volume_metrics(pred.volumes, torch.from_numpy(np.array(gt))))
                if timings is not None and not done:
                    timings["metrics"] = time.perf_counter() - t

            if fuser is not None:
                t = time.perf_counter()
                K_f = scale_K(rec.K_color, (W, H), (fuse_hw[1], fuse_hw[0]))
                d_f = resize_nearest(pred_mm, fuse_hw).astype(np.float32) / np.float32(1000.0)
                fuser.integrate(d_f, K_f, rec.world_T_cam, resize_area_rgb(image, fuse_hw))
                if gt_fuser is not None and gt is not None:
                    gh, gw = gt.shape
                    K_g = scale_K(rec.K_color if rec.K_depth is None else rec.K_depth, (gw, gh), (fuse_hw[1], fuse_hw[0]))
                    gt_fuser.integrate(np.nan_to_num(resize_nearest(gt, fuse_hw), nan=0.0), K_g, rec.world_T_cam)
                if timings is not None and not done:
                    timings["fusion"] = time.perf_counter() - t

            if thumbs.wants(i):
                thumbs.add(i, fid, image, pred_mm, prior_mm if prior.name != "none" else None, gt)
            if timings is not None and not done:
                for k, v in timings.items():
                    stage_sum[k] += v
                n_timed += 1
            entries.append({"frame_id": fid, "index": i, "keyframe": bool(is_kf),
                            "sources": [seq.records[j].frame_id for j in srcs], "max_baseline_m": baseline, "timings": timings,
                            **({"cost_volume": cv} if cv is not None else {}),
                            **({"resumed": True} if done else {})})
            if len(entries) % FRAMES_JSON_EVERY == 0:
                write_json_atomic(out / "frames.json", frames_doc(False))
            bar.set_postfix(predicted=len(entries), refresh=False)
    finally:
        bar.close()
        if entries:
            write_json_atomic(out / "frames.json", frames_doc(False))

    if not entries:
        warnings.warn("no frame was predicted (too few frames with valid poses, or no camera motion)", stacklevel=2)
    if n_small_baseline:
        warnings.warn(f"{n_small_baseline} predicted frame(s) had less than {100 * MIN_BASELINE_M:.0f} cm of camera motion to "
                      "all their sources (pure rotation or a still camera): multi-view matching has nothing to work with "
                      "there, so their depth rests on the monocular cues alone", stacklevel=2)
    if n_nonfinite:
        warnings.warn(f"{n_nonfinite} predicted pixels were not finite and were written as 0 (no depth)", stacklevel=2)

    # ------------------------------------------------------------------ mesh and metrics
    mesh = None
    mesh_res = None
    t = time.perf_counter()
    if fuser is not None:
        import trimesh

        _export_mesh(fuser.extract_mesh(), out / "mesh.ply")
        # metrics and the render use the mesh as written (so `monoprior evaluate` gives the same numbers)
        mesh = trimesh.load(str(out / "mesh.ply"), force="mesh", process=False)
        gt_mesh = None
        if cfg.gt_mesh:
            gt_mesh = load_gt_mesh(cfg.gt_mesh)
        elif gt_fuser is not None and gt_fuser.frames_integrated:
            gt_mesh = gt_fuser.extract_mesh()
        if gt_mesh is not None and len(getattr(gt_mesh, "vertices", [])):
            mesh_res = mesh_metrics(mesh, gt_mesh, num_samples=cfg.mesh_samples)
            mesh_res["gt"] = str(cfg.gt_mesh) if cfg.gt_mesh else "fused from GT depth with the same fuser"
    t_mesh = time.perf_counter() - t

    metrics = None
    if evaluator is not None or mesh_res is not None:
        metrics = evaluator.results() if evaluator is not None else {"depth": {}}
        metrics.update({"sequence": str(cfg.sequence), "dataset": guess_dataset(seq), "format": seq.format, "untrained": untrained, "model": cfg.model,
                        "protocol": "SimpleRecon: nearest upsampling to GT res, 0.5 < GT < 10 m, per-frame then frame average",
                        "gt_unreadable_frames": gt_unreadable})
        if mesh_res is not None:
            metrics["mesh"] = {"prediction": mesh_res}
        cvs = cost_volume_summary(entries)
        if cvs is not None:
            metrics["cost_volume"] = cvs
        write_json_atomic(out / "metrics.json", finite_json(metrics))

    timings_mean = {k: v / n_timed for k, v in stage_sum.items()} if n_timed else {}
    elapsed = time.perf_counter() - t_start
    summary = RunSummary(out, n - len(skipped), len(entries), n_resumed, len(skipped) + len(seq.skipped), elapsed,
                         {k: v for k, v in timings_mean.items() if not k.startswith("model.")}, metrics, untrained,
                         None if mesh is None else int(len(mesh.vertices)), note)
    write_json_atomic(out / "frames.json", {**frames_doc(True), "summary": finite_json({
        "seconds": elapsed, "frames_per_second": summary.frames_read / max(elapsed, 1e-9),
        "mean_timings_s": timings_mean, "mesh_seconds": t_mesh, "resumed": n_resumed})})

    info = {"sequence": str(cfg.sequence), "format": seq.format, "frames read": summary.frames_read,
            "frames predicted": len(entries), "selection": cfg.frames, "skipped frames": summary.frames_skipped,
            "weights": "UNTRAINED (random init, seed %d): depth is meaningless" % cfg.seed if untrained
            else "none: training-free geometric estimator (plane-sweep ZNCC)" if geometric
            else (f"{weights_spec} ({weights_path})" if str(weights_spec) != str(weights_path) else str(weights_path)),
            "model": f"{mcfg.name} ({mcfg.image_width}x{mcfg.image_height}, {mcfg.ablation})", "prior": prior.cache_key,
            "device": str(device), "run time": f"{elapsed:.1f} s ({summary.frames_read / max(elapsed, 1e-9):.2f} frames/s)"}
    if metrics and metrics.get("prediction_coverage") is not None:
        cov = f"prediction {100 * metrics['prediction_coverage']:.1f}%"
        if metrics.get("prior_coverage") is not None:
            cov += f", prior {100 * metrics['prior_coverage']:.1f}%"
        info["valid-GT pixels with a value"] = cov
    rows = {}
    if metrics and metrics.get("depth"):
        for k, v in metrics["depth"].items():
            rows[k] = v
    report = Report(title=f"monoprior run: {seq.name}", frames=thumbs.frames, metrics=rows,
                    timings={k: v for k, v in timings_mean.items() if not k.startswith("model.")},
                    sub_timings={k[6:]: v for k, v in timings_mean.items() if k.startswith("model.")},
                    info=info, warnings=(["The MPF weights are untrained (random initialisation): the predicted depth is "
                                          "meaningless. Pass --weights."] if untrained else []),
                    mesh_metrics=mesh_res, cost_volume=(metrics or {}).get("cost_volume"),
                    mesh_image=render_mesh_view(mesh) if mesh is not None else None,
                    mesh_view=MeshView.from_trimesh(mesh, [r.world_T_cam for r in seq.records]) if mesh is not None else None)
    write_report(out / "report.html", report)
    return summary


def guess_dataset(seq) -> str | None:
    """The benchmark a sequence belongs to, for published rows: the layout where it names the data
    (ScanNet, TUM, GMU), 7-Scenes only when its path says so (3DMatch uses the same layout)."""
    if seq.format in ("scannet", "tum", "gmu"):
        return seq.format
    path = str(seq.root).lower().replace("-", "").replace("_", "")
    if seq.format == "7scenes" and "7scenes" in path:
        return "7scenes"
    return None


def evaluate_outputs(sequence: str, pred_dir: str, format: str | None = None, reader_options: dict | None = None,
                     gt_mesh: str | None = None, mesh_samples: int = 200_000, progress: bool = False,
                     dataset: str | None = None) -> dict:
    """Metrics of the depth PNGs in ``pred_dir/depth`` (and ``pred_dir/prior``) against the sequence's
    GT, exactly as :func:`run_job` computes them, plus mesh metrics of ``pred_dir/mesh.ply`` against
    ``gt_mesh`` or a mesh fused from the GT depth of the same frames with the run's fuser settings
    (``pred_dir/run.json``; defaults 4 cm, 3 m). Returns a results dict for :mod:`.tables`."""
    from tqdm import tqdm

    from monoprior.io.readers import read_sequence

    from .mesh import mesh_metrics

    pdir = Path(pred_dir)
    ddir = pdir / "depth"
    if not ddir.is_dir():
        raise InputError(ddir, "no depth/ folder of predicted PNGs here (expected the --out folder of monoprior run)")
    seq = read_sequence(sequence, format=format, **(reader_options or {}))
    if not seq.has_depth:
        raise InputError(sequence, "the sequence has no GT depth to evaluate against")
    voxel, max_depth, fuse_hw = 0.04, 3.0, None
    rj = pdir / "run.json"
    if rj.is_file():
        try:
            fp = json.loads(rj.read_text()).get("fingerprint", {})
            voxel = float(fp.get("voxel_size", voxel))
            max_depth = float(fp.get("fusion_max_depth", max_depth))
            mc = fp.get("model_config") or {}
            if "image_width" in mc:
                fuse_hw = (int(mc["image_height"]) // 2, int(mc["image_width"]) // 2)
        except (ValueError, TypeError, AttributeError):
            pass
    has_mesh = (pdir / "mesh.ply").is_file()
    ev = FrameEvaluator(seq.name, with_prior=(pdir / "prior").is_dir())
    gt_fuser = make_run_fuser(voxel, max_depth, "cpu") if (has_mesh and not gt_mesh) else None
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
        prior_mm = read_mm_png(pdir / "prior" / f"{rec.frame_id}.png") if ev.prior is not None else None
        if ev.prior is not None and prior_mm is not None and not prior_mm.any():
            prior_mm = None  # the "none" prior wrote zeros
        try:
            gt = seq.load_depth(rec)
        except InputError as e:
            warnings.warn(f"frame {rec.frame_id}: GT depth unreadable, not evaluated ({e})", FrameSkippedWarning, stacklevel=2)
            continue
        n_pred += 1
        ev.add(rec.frame_id, pred_mm, gt, prior_mm)
        if gt_fuser is not None:
            hw = fuse_hw or pred_mm.shape
            gh, gw = gt.shape
            K_g = scale_K(rec.K_color if rec.K_depth is None else rec.K_depth, (gw, gh), (hw[1], hw[0]))
            gt_fuser.integrate(np.nan_to_num(resize_nearest(gt, hw), nan=0.0), K_g, rec.world_T_cam)
    if n_pred == 0:
        raise InputError(ddir, "no predicted depth PNG matches a frame of the sequence that has GT depth")
    res = ev.results()
    results = {"dataset": dataset or guess_dataset(seq), "format": seq.format, "sequence": str(sequence), "pred": str(pdir),
               "depth": res["depth"], "depth_scene_avg": res["depth_scene_avg"], "num_frames": res["num_frames"],
               "prediction_coverage": res["prediction_coverage"], "prior_coverage": res["prior_coverage"],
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
        ref = None
        if gt_mesh:
            ref = load_gt_mesh(gt_mesh)
        elif gt_fuser is not None and gt_fuser.frames_integrated:
            ref = gt_fuser.extract_mesh()
        if ref is not None and len(ref.vertices):
            m = mesh_metrics(mesh, ref, num_samples=mesh_samples)
            m["gt"] = str(gt_mesh) if gt_mesh else "fused from GT depth with the same fuser"
            results["mesh"] = {"prediction": m}
    return results


__all__ = ["FrameEvaluator", "cost_volume_summary", "evaluate_outputs", "guess_dataset", "mean_nested", "RunConfig", "RunSummary", "UntrainedWarning", "build_model", "build_prior", "check_disk_space",
           "finite_json", "make_run_fuser", "mm_to_m", "read_mm_png", "resize_nearest", "resolve_device", "run_job", "scale_K"]
