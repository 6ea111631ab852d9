"""Training data: tuples (1 keyframe + S sources) from posed sequences, and the torch Dataset that
turns a tuple into the batch dict of docs/interfaces.md.

* :func:`build_tuples`: DeepVideoMVS crawler tuples (:func:`monoprior.io.frame_selection.crawl_training_tuples`)
  or a SimpleRecon tuple file, over any mix of sequences (every reader, synthetic sequences too).
* :class:`TupleDataset`: loads the frames of a tuple, resizes images to the model input size
  (intrinsics via :func:`monoprior.geometry.resize_intrinsics`), resamples GT depth of the keyframe
  and the sources into the input camera (nearest, NaN invalid, SimpleRecon's 1e-3 < d < 10 m
  validity), attaches the frozen prior's maps (from a :class:`PriorStore`: each frame's prior runs at
  most once, results on disk), and applies the training augmentation with a per-sample generator.
  Sources are sorted by ascending pose distance to the keyframe (SimpleRecon's canonical order).
* :class:`StepBatchSampler`: a resumable, rank-aware, step-based batch sampler: the run is one long
  "epoch" of ``total_batches`` batches, drawn from per-pass permutations seeded by (seed, pass), so
  the batch at step k is fixed by the seed and a resumed run continues with exactly the batches it
  would have seen.
"""

from __future__ import annotations

import os
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from monoprior.geometry import invert_intrinsics, pose_distance_np, resize_intrinsics
from monoprior.io.errors import InputError

from .augment import AugmentConfig, augment_sample


@dataclass(frozen=True)
class TrainTuple:
    seq: int  # index into the dataset's sequence list
    kf: int  # frame index in that sequence
    srcs: tuple[int, ...]


# --------------------------------------------------------------------------------------------- tuples


def single_view_tuple(seq) -> tuple[int, list[int]] | None:
    """The one tuple of a sequence synthesised from a single RGB-D frame (its ``single_view.json``,
    :mod:`monoprior.synthetic.from_rgbd`), as frame indices; None for any other sequence."""
    root = Path(str(seq.root))
    if not (root / "single_view.json").is_file():
        return None
    from monoprior.synthetic.from_rgbd import read_single_view_record

    r = read_single_view_record(root)
    try:
        return seq.index_of(r.kf_id), [seq.index_of(s) for s in r.src_ids]
    except KeyError as e:
        raise InputError(root / "single_view.json", f"frame {e.args[0]} is not in the sequence") from None


def crawl_sequence(seq, num_sources: int, crawl_step: int = 3, max_uses: int = 2) -> list[tuple[int, list[int]]]:
    """DeepVideoMVS training tuples of one sequence (frame indices). A sequence synthesised from one
    RGB-D frame (a few cm of camera path, too short for the crawler) gives its recorded tuple, with
    its sources cut to ``num_sources``."""
    from monoprior.io.frame_selection import CrawlConfig, crawl_training_tuples

    single = single_view_tuple(seq)
    if single is not None:
        kf, srcs = single
        return [(kf, srcs[:num_sources])] if len(srcs) >= num_sources else []

    cfg = CrawlConfig(tuple_length=num_sources + 1, crawl_step=crawl_step, max_uses=max_uses)
    return crawl_training_tuples(seq.poses(), cfg)


def tuples_from_file(path: str | Path, sequences: Sequence, num_sources: int) -> list[TrainTuple]:
    """Tuples of a SimpleRecon tuple file whose scan ids name one of ``sequences``."""
    from monoprior.io.frame_selection import read_tuple_file

    by_name = {s.name: i for i, s in enumerate(sequences)}
    out = []
    missing = set()
    for r in read_tuple_file(path, num_sources=num_sources):
        if r.scan_id not in by_name:
            missing.add(r.scan_id)
            continue
        si = by_name[r.scan_id]
        seq = sequences[si]
        try:
            out.append(TrainTuple(si, seq.index_of(r.kf_id), tuple(seq.index_of(s) for s in r.src_ids)))
        except KeyError as e:
            raise InputError(path, f"frame {e.args[0]} of scan {r.scan_id} is not in the sequence") from None
    if not out:
        raise InputError(path, f"no tuple names a loaded sequence (scan ids {sorted(missing)[:5]} ...)")
    return out


def build_tuples(sequences: Sequence, num_sources: int, crawl_step: int = 3, max_uses: int = 2,
                 tuples_file: str | None = None) -> list[TrainTuple]:
    """Training tuples of every sequence (frames without GT depth are never used as keyframes)."""
    if tuples_file:
        return tuples_from_file(tuples_file, sequences, num_sources)
    out = []
    for si, seq in enumerate(sequences):
        for kf, srcs in crawl_sequence(seq, num_sources, crawl_step, max_uses):
            if seq.records[kf].depth_path is None:
                continue
            out.append(TrainTuple(si, int(kf), tuple(int(s) for s in srcs)))
    return out


def split_tuples(tuples: list[TrainTuple], val_fraction: float, seed: int = 0):
    """Deterministic hold-out of ``val_fraction`` of the tuples (at least one when fraction > 0)."""
    if val_fraction <= 0 or len(tuples) < 2:
        return list(tuples), []
    rng = random.Random(seed)
    idx = list(range(len(tuples)))
    rng.shuffle(idx)
    n_val = max(1, int(round(val_fraction * len(tuples))))
    val = sorted(idx[:n_val])
    train = sorted(idx[n_val:])
    return [tuples[i] for i in train], [tuples[i] for i in val]


# --------------------------------------------------------------------------------------------- frames


def image_to_tensor(image_hw3: np.ndarray, width: int, height: int) -> torch.Tensor:
    """uint8 (H, W, 3) -> float (3, height, width) in [0, 1], antialiased bilinear resize."""
    t = torch.from_numpy(np.array(image_hw3, dtype=np.uint8, copy=True)).permute(2, 0, 1).float().div_(255.0)
    if t.shape[1:] != (height, width):
        t = F.interpolate(t[None], size=(height, width), mode="bilinear", align_corners=False, antialias=True)[0]
    return t.clamp_(0.0, 1.0)


def tensor_to_image(image_3hw: torch.Tensor) -> np.ndarray:
    """float (3, H, W) in [0, 1] -> uint8 (H, W, 3), rounded (the inverse of :func:`image_to_tensor`'s scaling)."""
    return (image_3hw.permute(1, 2, 0).numpy() * 255.0 + 0.5).clip(0, 255).astype(np.uint8)


def resample_depth(depth_hw: np.ndarray, K_depth_33: np.ndarray, K_out_33: np.ndarray, width: int, height: int,
                   min_depth: float = 1e-3, max_depth: float = 10.0) -> torch.Tensor:
    """GT depth seen from the output camera ``K_out`` (same pose as the depth camera), nearest
    sampling, NaN where invalid or outside (min_depth, max_depth). Returns (1, height, width).

    For a plain resize this is nearest-neighbour resizing with integer pixel centres; it also
    handles colour and depth images with different intrinsics (ScanNet's 1296x968 vs 640x480).
    """
    d = np.asarray(depth_hw, dtype=np.float32)
    hd, wd = d.shape
    M = np.asarray(K_depth_33, dtype=np.float64) @ np.linalg.inv(np.asarray(K_out_33, dtype=np.float64))
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    p = M @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    ud = np.rint(p[0] / p[2]).astype(np.int64)
    vd = np.rint(p[1] / p[2]).astype(np.int64)
    inside = (ud >= 0) & (ud < wd) & (vd >= 0) & (vd < hd)
    out = np.full(u.size, np.nan, dtype=np.float32)
    out[inside] = d[vd[inside], ud[inside]]
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(out) | (out <= min_depth) | (out >= max_depth)
    out[bad] = np.nan
    return torch.from_numpy(out.reshape(1, height, width))


def _K44(K_33) -> torch.Tensor:
    K = torch.eye(4, dtype=torch.float64)
    K[:3, :3] = torch.as_tensor(np.asarray(K_33, dtype=np.float64))
    return K


def load_frame_at_size(seq, index: int, width: int, height: int, min_depth: float = 1e-3, max_depth: float = 10.0):
    """Frame ``index`` of ``seq`` as training sees it: ``(frame, image_3hw, K_44, depth_1hw or None)``
    with the image resized (antialiased bilinear), K scaled to match, and GT depth resampled into that
    camera (nearest, NaN invalid)."""
    fr = seq[index]
    h0, w0 = fr.image.shape[:2]
    image = image_to_tensor(fr.image, width, height)
    K = resize_intrinsics(_K44(fr.K_color), (w0, h0), (width, height))
    depth = None
    if fr.depth is not None:
        depth = resample_depth(fr.depth, fr.depth_K, K[:3, :3].numpy(), width, height, min_depth, max_depth)
    return fr, image, K, depth


def rgbd_frames_at_size(seq, indices, width: int, height: int, name: str | None = None):
    """``(name, image_hw3 uint8, depth_hw, K_33, world_T_cam, info)`` of frames ``indices`` of ``seq``
    at the training size (:func:`load_frame_at_size`), the input of
    :func:`monoprior.synthetic.from_rgbd.write_tuples_from_frames`. Frames without depth, and corrupt
    frames (with a warning), are left out."""
    import re
    import warnings

    base = re.sub(r"[^A-Za-z0-9_.-]", "_", name or seq.name)
    for i in indices:
        try:
            fr, image, K, depth = load_frame_at_size(seq, int(i), width, height)
        except InputError as e:
            warnings.warn(f"{e}: frame skipped", stacklevel=2)
            continue
        if depth is None:
            continue
        img = tensor_to_image(image)
        fid = re.sub(r"[^A-Za-z0-9_.-]", "_", str(fr.frame_id))
        yield (f"{base}_{fid}", img, depth[0].numpy(), K[:3, :3].numpy(), fr.world_T_cam,
               {"sequence": str(seq.root), "frame_id": str(fr.frame_id)})


# --------------------------------------------------------------------------------------------- priors


class PriorStore:
    """The frozen prior's maps per frame at the model input size, computed at most once per frame.

    Results live in a :class:`monoprior.priors.PriorCache` (keyed by sequence, frame, prior,
    resolution and intrinsics). The prior network is built lazily, only for a cache miss: after
    :meth:`TupleDataset.fill_prior_cache` ran in the main process, DataLoader workers only read.
    """

    def __init__(self, name: str, root: str | Path, width: int, height: int, weights: str | None = None,
                 device: str = "cpu", options: dict | None = None):
        self.name, self.root, self.width, self.height = name, Path(root), int(width), int(height)
        self.weights, self.device = weights, device
        self.options = dict(options or {})
        self._prior = None
        self._key: str | None = None
        self._cache = None
        self.computed = 0  # frames this process ran the prior on

    def __getstate__(self):  # DataLoader workers: never pickle the network
        s = dict(self.__dict__)
        s["_prior"] = None
        return s

    @property
    def prior(self):
        if self._prior is None:
            from monoprior.priors import get_prior

            self._prior = get_prior(self.name, weights=self.weights, device=self.device, **self.options)
            self._key = self._prior.cache_key
        return self._prior

    @property
    def cache(self):
        if self._cache is None:
            from monoprior.priors import PriorCache

            self._cache = PriorCache(self.root)
        return self._cache

    @property
    def key(self) -> str:
        if self._key is None:
            self._key = self.prior.cache_key
        return self._key

    def get(self, sequence: str, frame_id: str, image_3hw: torch.Tensor, K_44: torch.Tensor) -> dict[str, torch.Tensor]:
        """Maps ``depth`` (1, H, W), ``normals`` (3, H, W), ``confidence`` (2, H, W) of one frame."""
        K = K_44.float()
        out = self.cache.get(sequence, frame_id, self.key, (self.height, self.width), K)
        if out is None:
            out = self.cache.get_or_compute(self.prior, image_3hw[None].float().to(self.device),
                                            K[None].to(self.device), sequence, [frame_id])
            self.computed += 1
        out = out.to(device="cpu", dtype=torch.float32)
        return {"depth": out.depth_b1hw[0], "normals": out.normals_b3hw[0], "confidence": out.confidence_b2hw[0]}


def sequence_cache_name(seq) -> str:
    """What identifies a sequence in the prior cache: its folder when it exists, else its name."""
    root = Path(str(seq.root))
    return str(root) if root.exists() else str(seq.name)


# --------------------------------------------------------------------------------------------- dataset


class TupleDataset(torch.utils.data.Dataset):
    """Training tuples -> batch-dict samples (docs/interfaces.md), unbatched (a DataLoader adds B).

    Index with an int (no augmentation randomness beyond ``seed``) or with ``(index, sample_seed)``
    as :class:`StepBatchSampler` does; the augmentation generator is seeded with ``sample_seed`` so a
    sample is a pure function of its index and seed.
    """

    def __init__(self, sequences: Sequence, tuples: Sequence[TrainTuple], width: int, height: int,
                 augment: AugmentConfig | None = None, prior_store: PriorStore | None = None,
                 gt_min_depth: float = 1e-3, gt_max_depth: float = 10.0, seed: int = 0,
                 sort_sources: bool = True):
        self.sequences = list(sequences)
        self.tuples = list(tuples)
        self.width, self.height = int(width), int(height)
        self.augment = augment
        self.prior_store = prior_store
        self.gt_min_depth, self.gt_max_depth = gt_min_depth, gt_max_depth
        self.seed = int(seed)
        self.sort_sources = sort_sources

    def __len__(self) -> int:
        return len(self.tuples)

    def _frame(self, seq, idx: int):
        return load_frame_at_size(seq, idx, self.width, self.height, self.gt_min_depth, self.gt_max_depth)

    def sample(self, index: int, sample_seed: int | None = None) -> dict:
        t = self.tuples[index]
        seq = self.sequences[t.seq]
        srcs = list(t.srcs)
        if self.sort_sources:
            kf_pose = seq.records[t.kf].world_T_cam
            srcs.sort(key=lambda j: pose_distance_np(seq.records[j].world_T_cam, kf_pose)[0])
        frames = [self._frame(seq, i) for i in [t.kf] + srcs]
        nan = lambda: torch.full((1, self.height, self.width), float("nan"))  # noqa: E731
        depths = [d if d is not None else nan() for _, _, _, d in frames]
        poses = torch.stack([torch.as_tensor(fr.world_T_cam, dtype=torch.float64) for fr, _, _, _ in frames])
        # Re-centre the world on the keyframe's camera centre (in float64) before the float32 cast, so
        # relative poses stay exact for trajectories kilometres from the origin. Only relative poses
        # enter the model and the losses, so this changes nothing else.
        poses[:, :3, 3] -= poses[0, :3, 3].clone()
        inv = torch.linalg.inv(poses)
        Ks = torch.stack([K for _, _, K, _ in frames])
        s = {
            "image_b3hw": frames[0][1],
            "src_images_bs3hw": torch.stack([f[1] for f in frames[1:]]),
            "K_b44": Ks[0].float(),
            "src_K_bs44": Ks[1:].float(),
            "invK_b44": invert_intrinsics(Ks[0]).float(),
            "world_T_cam_b44": poses[0].float(),
            "cam_T_world_b44": inv[0].float(),
            "src_world_T_cam_bs44": poses[1:].float(),
            "src_cam_T_world_bs44": inv[1:].float(),
            "depth_b1hw": depths[0],
            "src_depth_bs1hw": torch.stack(depths[1:]),
            "flipped": torch.tensor(False),
            "tuple_index": torch.tensor(index),
        }
        if self.prior_store is not None:
            m = self.prior_store.get(sequence_cache_name(seq), frames[0][0].frame_id, frames[0][1], Ks[0])
            s["prior_depth_b1hw"] = m["depth"]
            s["prior_normals_b3hw"] = m["normals"]
            s["prior_confidence_b2hw"] = m["confidence"]
        if self.augment is not None:
            gen = torch.Generator().manual_seed(self.seed * 1_000_003 + index if sample_seed is None else int(sample_seed))
            s = augment_sample(s, self.augment, gen)
        return s

    def __getitem__(self, item):
        if isinstance(item, (tuple, list)):
            return self.sample(int(item[0]), int(item[1]))
        return self.sample(int(item))

    def frames_used(self) -> list[tuple[int, int]]:
        """(sequence, frame) pairs that are keyframes of some tuple (the prior runs on these)."""
        return sorted({(t.seq, t.kf) for t in self.tuples})

    def fill_prior_cache(self, progress: bool = False) -> int:
        """Run the prior once on every keyframe missing from the cache (main process, before training).
        Returns the number of frames computed."""
        if self.prior_store is None:
            return 0
        before = self.prior_store.computed
        items = self.frames_used()
        if progress:
            from tqdm import tqdm

            items = tqdm(items, desc="prior cache", unit="frame")
        for si, fi in items:
            seq = self.sequences[si]
            fr, image, K, _ = self._frame(seq, fi)
            self.prior_store.get(sequence_cache_name(seq), fr.frame_id, image, K)
        return self.prior_store.computed - before


# --------------------------------------------------------------------------------------------- sampler


class StepBatchSampler(torch.utils.data.Sampler):
    """``total_batches`` batches of ``(index, sample_seed)`` pairs for one rank.

    The global sample stream is the concatenation of permutations of ``range(n)`` seeded by
    ``(seed, pass)``; global batch k is ``stream[k B_g : (k + 1) B_g]`` with ``B_g = batch_size *
    world_size``, and rank r takes its ``batch_size`` slice. ``start_batch`` skips the first batches
    without loading them (exact resume). ``sample_seed`` identifies the position in the stream, so
    the augmentation of a sample does not depend on workers or ranks.
    """

    def __init__(self, n: int, batch_size: int, total_batches: int, seed: int = 0, rank: int = 0,
                 world_size: int = 1, start_batch: int = 0, shuffle: bool = True):
        if n <= 0:
            raise ValueError("no training samples")
        self.n, self.batch_size, self.total_batches = int(n), int(batch_size), int(total_batches)
        self.seed, self.rank, self.world_size = int(seed), int(rank), int(world_size)
        self.start_batch = int(start_batch)
        self.shuffle = shuffle

    def __len__(self) -> int:
        return max(0, self.total_batches - self.start_batch)

    def _perm(self, p: int) -> list[int]:
        if not self.shuffle:
            return list(range(self.n))
        g = torch.Generator().manual_seed(self.seed * 7919 + p)
        return torch.randperm(self.n, generator=g).tolist()

    def __iter__(self):
        gb = self.batch_size * self.world_size
        pos = self.start_batch * gb  # global stream position of the first sample of this batch
        cache_pass, perm = -1, None
        for _ in range(len(self)):
            batch = []
            for j in range(self.rank * self.batch_size, (self.rank + 1) * self.batch_size):
                q = pos + j
                p, i = divmod(q, self.n)
                if p != cache_pass:
                    cache_pass, perm = p, self._perm(p)
                batch.append((perm[i], self.seed * 1_000_003 + q))
            pos += gb
            yield batch


def worker_init_fn(worker_id: int) -> None:
    """One torch thread per DataLoader worker (the thread budget, docs/method.md §9.1)."""
    torch.set_num_threads(1)
    os.environ["OMP_NUM_THREADS"] = "1"


def collate(samples: list[dict]) -> dict:
    return torch.utils.data.default_collate(samples)


def epochs_equivalent(total_batches: int, batch_size: int, world_size: int, n: int) -> float:
    return total_batches * batch_size * world_size / max(1, n)


__all__ = [
    "PriorStore",
    "StepBatchSampler",
    "TrainTuple",
    "TupleDataset",
    "build_tuples",
    "collate",
    "crawl_sequence",
    "image_to_tensor",
    "load_frame_at_size",
    "tensor_to_image",
    "rgbd_frames_at_size",
    "single_view_tuple",
    "resample_depth",
    "split_tuples",
    "tuples_from_file",
    "worker_init_fn",
]
