"""A run on a video or an image folder without poses: SfM (:mod:`monoprior.io.sfm`), then the metric
scale from the monocular prior, then the usual run.

**Scale.** SfM poses have an arbitrary scale. On up to ``frames`` posed frames spread over model 0,
the prior's depth is sampled (nearest, at the model's input size) at each pixel of a triangulated
point, and the ratio prior depth / point depth is taken; the scale is the median over frames of the
per-frame medians (robust to a prior that is wrong on some frames or regions), its spread the
median absolute deviation of the per-frame medians over that median. The translations are
multiplied by it. A run with ``--prior none`` has no metric cue: its depth is in the model's units,
and the report says so.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from monoprior.io.errors import InputError
from monoprior.io.frame_selection import evenly_spaced


@dataclasses.dataclass
class SfMRun:
    """What the SfM stage gave a run (recorded in run.json, metrics.json and the report)."""

    result: object  # monoprior.io.sfm.SfMResult
    scale: float | None = None
    scale_spread: float | None = None
    scale_frames: int = 0

    def as_dict(self) -> dict:
        r = self.result
        return {"frames": len(r.frames), "models": [{k: m[k] for k in ("dir", "points", "reprojection_px")} | {"frames": len(m["frames"])}
                                                    for m in r.models],
                "unposed": r.unposed, "seconds": r.seconds, "metric_scale": self.scale, "scale_spread": self.scale_spread,
                "scale_frames": self.scale_frames, "model_dir": str(r.model_dir(0))}

    def line(self) -> str:
        s = self.result.summary()
        if self.scale is None:
            return s + "; no metric scale (no prior): depth in the SfM model's units"
        return s + f"; metric scale {self.scale:.4g} from the prior (spread {100 * (self.scale_spread or 0):.1f} % over {self.scale_frames} frames)"


def sfm_config(cfg):
    """The :class:`~monoprior.io.sfm.SfMConfig` of a run's options (``--K`` / fx.. held fixed)."""
    from monoprior.io.readers._common import ReaderOptions
    from monoprior.io.sfm import SfMConfig

    opts = cfg.reader.options()
    K = ReaderOptions.from_kwargs(**{k: v for k, v in opts.items() if k in ("K", "fx", "fy", "cx", "cy")}).explicit_K()
    kw = {} if cfg.reader.max_frames is None else {"first": max(3, int(cfg.reader.max_frames))}
    return SfMConfig(K=None if K is None else (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), threads=int(cfg.threads or 1),
                     seed=int(cfg.seed), **kw)


def read_model(result, k: int = 0, scale: float | None = None):
    """SfM model ``k`` as a sequence, by the COLMAP reader (its distortion removed at load), its
    translations times ``scale`` (the reader's own ``scale=``); without one, in the model's units."""
    import warnings

    from monoprior.io.readers import read_sequence

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the arbitrary-scale warning: the scale comes from the prior
        seq = read_sequence(result.model_dir(k), format="colmap", scale=1.0 if scale is None else float(scale),
                            images=str(result.image_dir))
    if scale is None:
        seq.scale_known = False
    else:
        seq.notes = [n for n in seq.notes if "arbitrary scale" not in n] + [f"metric scale {scale:.4g} from the prior (SfM poses)"]
    return seq


def open_unposed(cfg, log=None):
    """``(PosedSequence of model 0 in the SfM's units, SfMRun)`` for a video or an image folder."""
    from pathlib import Path

    from monoprior.io.sfm import run_sfm

    res = run_sfm(cfg.sequence, Path(cfg.out) / "sfm", sfm_config(cfg), log=log)
    return read_model(res, 0), SfMRun(res)


def metric_scale(seq, sparse: dict, prior, prepare, frames: int = 30) -> tuple[float | None, float | None, int]:
    """``(scale, spread, frames used)`` of an SfM sequence from the prior (module docstring); None
    when the prior gives no depth at the points."""
    if getattr(prior, "name", "none") == "none":
        return None, None, 0
    idx = [i for i, r in enumerate(seq.records) if r.color_path.name in sparse and len(sparse[r.color_path.name][1]) >= 10]
    if not idx:
        return None, None, 0
    picks = evenly_spaced(idx, frames)
    per_frame = []
    for i in picks:
        try:
            f = seq[i]
        except InputError:
            continue
        img, K = prepare(f.image, f.K_color)
        d = prior.predict(img, K, frame_ids=[f.frame_id]).depth_b1hw[0, 0].detach().float().cpu().numpy()
        uv, z = sparse[seq.records[i].color_path.name]
        h, w = f.image.shape[:2]
        H, W = d.shape
        u = np.rint((uv[:, 0] + 0.5) * W / w - 0.5).astype(np.int64)
        v = np.rint((uv[:, 1] + 0.5) * H / h - 0.5).astype(np.int64)
        ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        p = np.zeros(len(z))
        p[ok] = d[v[ok], u[ok]]
        good = ok & np.isfinite(p) & (p > 0) & (z > 0)
        if good.sum() >= 10:
            per_frame.append(float(np.median(p[good] / z[good])))
    if not per_frame:
        return None, None, 0
    m = float(np.median(per_frame))
    spread = float(np.median(np.abs(np.asarray(per_frame) - m)) / m)
    return m, spread, len(per_frame)


def model_scale(result, k: int, prior, model_cfg, device) -> tuple[float | None, float | None, int]:
    """:func:`metric_scale` of SfM model ``k`` with the run's prior, at the model's input size."""
    from monoprior.io.sfm import sparse_depths

    from .online import prepare_frame

    def prepare(img, K):
        return prepare_frame(img, K, model_cfg.image_width, model_cfg.image_height, device)

    return metric_scale(read_model(result, k), sparse_depths(result.model_dir(k)), prior, prepare)


def set_metric_scale(seq, sfm: SfMRun, m, device):
    """Model 0 at the prior's metric scale (module docstring); unchanged without a metric cue. Fills
    ``sfm``'s scale fields and records the SfM run on the run's models ``m`` (``job.Models``: its note)."""
    scale, spread, n = model_scale(sfm.result, 0, m.prior, m.model.cfg, device)
    sfm.scale, sfm.scale_spread, sfm.scale_frames = scale, spread, n
    m.sfm = sfm
    m.note = "; ".join(x for x in (m.note, sfm.line()) if x)
    return seq if scale is None else read_model(sfm.result, 0, scale)


def run_other_models(cfg, sfm: SfMRun, prior, model_cfg, device, run) -> list[dict]:
    """Run each SfM model after model 0 on its own (``OUT/models/<k>/``: its own world frame and
    metric scale from the prior), with the run's options; ``run`` is the job function. Returns one
    entry per model (its folder, frames, scale, and the run's summary line)."""
    import warnings
    from pathlib import Path

    done = []
    res = sfm.result
    for k in range(1, len(res.models)):
        mdir = res.model_dir(k)
        scale, spread, n = model_scale(res, k, prior, model_cfg, device)
        out = Path(cfg.out) / "models" / str(k)
        from .config import ReaderConfig

        reader = ReaderConfig(format="colmap", images=str(res.image_dir), scale=1.0 if scale is None else scale)
        sub = dataclasses.replace(cfg, sequence=str(mdir), out=str(out), reader=reader)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            summary = run(sub)
        done.append({"model": k, "dir": str(out), "frames": len(res.models[k]["frames"]), "metric_scale": scale,
                     "scale_spread": spread, "summary": summary.line()})
    return done


__all__ = ["SfMRun", "metric_scale", "model_scale", "open_unposed", "read_model", "run_other_models", "set_metric_scale",
           "sfm_config"]
