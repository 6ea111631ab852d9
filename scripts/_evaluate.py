"""Evaluate saved MPF weights on the validation sets of configs/data_split.json (used by
scripts/campaign.py and scripts/_tables.py).

Protocol: for every validation sequence, the online DeepVideoMVS keyframe tuples
(``select_online_tuples``, 7 sources, seed 0, causal: the frames ``monoprior run`` predicts); the
tuple is loaded as training loads it (``TupleDataset`` without augmentation, prior maps from the
prior cache); the model's final depth (``depth_pred_s0_b1hw``, 1/2 input resolution) is upsampled
with nearest to the GT (native 640x480 for ICL-NUIM and TUM, the data folder's 256x192 otherwise) and scored
with :func:`monoprior.evaluation.depth.depth_metrics` (0.5 m < GT < 10 m). The prior alone is scored
on the same frames, and the cost volume before / after the Fusion MLP with
:func:`monoprior.evaluation.cost_volume.multiscale_cost_volume_metrics` (paper Table 7).
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from pathlib import Path

import _datasplit as ds

DEPTH_KEYS = ("abs_diff", "abs_rel", "sq_rel", "delta_105", "delta_125")


def _native_gt(split: dict, folder: Path):
    """(sequence, {data frame id: native index}) for the folders of a temporal split (ICL-NUIM,
    TUM fr1_xyz), else None."""
    for c in ds.temporal_sections(split).values():
        if folder.name in (c.get("train_dir"), c.get("val_dir")):
            break
    else:
        return None
    src = ds.repo_path(c["source"])
    if not src.is_dir():
        return None
    import warnings

    from monoprior.io.readers import read_sequence

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        seq = read_sequence(src)
    return seq, {ds.data_frame_id(c, r.frame_id, i): i for i, r in enumerate(seq.records)}


def _mean(dicts: list[dict]) -> dict:
    if not dicts:
        return {}
    keys = [k for k in dicts[0] if k != "n_valid"]
    out = {}
    for k in keys:
        vals = [d[k] for d in dicts if d.get(k) is not None and math.isfinite(d[k])]
        out[k] = float(sum(vals) / len(vals)) if vals else math.nan
    return out


def _cv_mean(per_frame: list[dict]) -> dict:
    """Frame average of multiscale cost-volume metric dicts."""
    acc: dict = defaultdict(lambda: defaultdict(list))
    for fr in per_frame:
        for stage, by_res in fr.items():
            for res, m in by_res.items():
                acc[(stage, res)]["_"].append(m)
    out: dict = {}
    for (stage, res), d in acc.items():
        out.setdefault(stage, {})[res] = _mean(d["_"])
    return out


def evaluate(weights: str | Path | None, split: dict, root: Path, prior: str = "fastdepth", prior_weights=None,
             sets: dict | None = None, device: str = "cpu", max_keyframes: int | None = None, model=None,
             progress: bool = True, batch_size: int = 4) -> dict:
    """Metrics of ``weights`` (or ``model``) per evaluation set:
    ``{set: {"prediction": {...}, "prior": {...}, "cost_volume": {...}, "frames": n, "seconds": s}}``.
    With ``weights=None`` and ``model=None`` only the prior is scored."""
    import numpy as np
    import torch
    from tqdm import tqdm

    from monoprior.evaluation.benchmark import uses_prior
    from monoprior.evaluation.cost_volume import multiscale_cost_volume_metrics
    from monoprior.evaluation.depth import DepthMetricsAccumulator
    from monoprior.io.frame_selection import select_online_tuples
    from monoprior.io.readers import read_sequence
    from monoprior.model import load_weights
    from monoprior.training.data import PriorStore, TrainTuple, TupleDataset

    if model is None and weights is not None:
        model = load_weights(weights, device=device)
    if model is not None:
        model.eval()
    width, height = (int(v) for v in split["image_size"])
    if model is not None:  # the model's own input size (e.g. the campaign's low-resolution stage)
        width, height = int(model.cfg.image_width), int(model.cfg.image_height)
    store = None
    if prior and prior != "none":
        pw = prior_weights if prior_weights is not None else (ds.fastdepth_weights(split) if prior == "fastdepth" else None)
        store = PriorStore(prior, ds.prior_cache_root(split), width, height, str(pw) if pw else None, "cpu")
    sets = sets if sets is not None else ds.eval_sets(split, root)
    results = {}
    for set_name, folders in sets.items():
        t0 = time.perf_counter()
        pred_acc, prior_acc, cv_frames = DepthMetricsAccumulator(), DepthMetricsAccumulator(), []
        for folder in folders:
            seq = read_sequence(folder, format="dvmvs")
            nat = _native_gt(split, folder)
            tuples = select_online_tuples(seq.poses(), num_sources=7, seed=0)
            if max_keyframes:
                tuples = tuples[:max_keyframes]
            dset = TupleDataset([seq], [TrainTuple(0, int(k), tuple(int(s) for s in srcs)) for k, srcs in tuples],
                                width, height, augment=None, prior_store=store)
            loader = torch.utils.data.DataLoader(dset, batch_size=batch_size, shuffle=False, num_workers=0)
            it = tqdm(loader, desc=f"eval {set_name}/{folder.name}", unit="batch", disable=not progress, leave=False)
            for batch in it:
                out = None
                if model is not None:
                    b = {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in batch.items()}
                    if not uses_prior(model.cfg):
                        b = {k: v for k, v in b.items() if not k.startswith("prior_")}
                    with torch.no_grad():
                        out = model(b)
                for j in range(batch["image_b3hw"].shape[0]):
                    ti = int(batch["tuple_index"][j])
                    fid = seq.records[dset.tuples[ti].kf].frame_id
                    if nat is not None and fid in nat[1]:
                        gt = nat[0].load_depth(nat[0].records[nat[1][fid]])
                    else:
                        gt = batch["depth_b1hw"][j, 0].numpy()
                    gt = np.asarray(gt, dtype=np.float32)
                    if out is not None:
                        pred = out["depth_pred_s0_b1hw"][j, 0].float().cpu()
                        pred_acc.add_frame(pred, gt, folder.name, fid)
                        nb = out["depth_pred_s0_b1hw"].shape[0]
                        one = {k: (v[j:j + 1] if torch.is_tensor(v) and v.dim() >= 1 and v.shape[0] == nb else v)
                               for k, v in out.items()}
                        cv_frames.append(multiscale_cost_volume_metrics(one, batch["depth_b1hw"][j:j + 1].to(device)))
                    if "prior_depth_b1hw" in batch:
                        prior_acc.add_frame(batch["prior_depth_b1hw"][j, 0].clamp(min=1e-3), gt, folder.name, fid)
        r = {"frames": len(pred_acc) if model is not None else len(prior_acc), "seconds": round(time.perf_counter() - t0, 1),
             "sequences": [f.name for f in folders]}
        if model is not None:
            r["prediction"] = pred_acc.frame_average()
            r["prediction_scene_avg"] = pred_acc.scene_average()
            r["cost_volume"] = _cv_mean(cv_frames)
        if len(prior_acc):
            r["prior"] = prior_acc.frame_average()
            r["prior_name"] = prior
        results[set_name] = r
    return results
