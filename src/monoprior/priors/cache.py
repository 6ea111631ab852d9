"""A disk cache of prior outputs, so training and evaluation never recompute a frozen prior.

Key: (sequence, frame id, prior, resolution, intrinsics). Layout::

    <root>/<prior name>-<weights id>/<sequence name>-<hash of the sequence path/name>/<H>x<W>-<K hash>/<frame id>.safetensors

Each file holds ``depth`` (1, H, W), ``normals`` (3, H, W) and ``confidence`` (2, H, W) in float16
(about 0.05 % relative precision: 5 mm at 10 m) plus metadata. Files are written to a temporary
name and renamed (``io/atomic.py``), so DataLoader workers can share one cache: a reader sees a
complete file or none, and two workers computing the same entry write identical content. A file
that cannot be read (e.g. a disk-full leftover) counts as a miss and is rewritten.
"""

from __future__ import annotations

import hashlib
import os
import re
import warnings
from pathlib import Path
from typing import Sequence

import torch

from .base import MonoPrior, PriorOutput

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def _safe(name: str, limit: int = 48) -> str:
    return _SAFE.sub("_", name)[:limit] or "x"


def sequence_key(sequence: str | os.PathLike) -> str:
    """Readable, collision-safe folder name for a sequence (its name plus a hash of its full path
    when it is an existing path, else of the name)."""
    s = str(sequence)
    p = Path(s)
    ident = str(p.resolve()) if p.exists() else s
    return f"{_safe(p.name or s)}-{hashlib.sha256(ident.encode()).hexdigest()[:12]}"


def intrinsics_key(K_44: torch.Tensor | None) -> str:
    if K_44 is None:
        return "K"
    k = K_44.detach().double().cpu()[..., :3, :3].reshape(-1)
    vals = ",".join(f"{float(v):.3f}" for v in k)
    return "K" + hashlib.sha256(vals.encode()).hexdigest()[:10]


class PriorCache:
    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.hits = 0
        self.misses = 0

    def path(self, sequence, frame_id: str, prior: MonoPrior | str, hw: tuple[int, int], K_44=None) -> Path:
        pk = prior.cache_key if isinstance(prior, MonoPrior) else str(prior)
        h, w = int(hw[0]), int(hw[1])
        return (self.root / _safe(pk, 96) / sequence_key(sequence) / f"{h}x{w}-{intrinsics_key(K_44)}"
                / f"{_safe(str(frame_id), 128)}.safetensors")

    def get(self, sequence, frame_id, prior, hw, K_44=None, device="cpu") -> PriorOutput | None:
        from safetensors.torch import load_file

        p = self.path(sequence, frame_id, prior, hw, K_44)
        if not p.is_file():
            self.misses += 1
            return None
        try:
            t = load_file(str(p), device="cpu")
            out = PriorOutput(t["depth"][None], t["normals"][None], t["confidence"][None])
            if tuple(out.depth_b1hw.shape[-2:]) != (int(hw[0]), int(hw[1])):
                raise ValueError("resolution mismatch")
        except Exception as e:  # unreadable entry: treat as missing
            warnings.warn(f"prior cache: ignoring unreadable entry {p} ({type(e).__name__}: {e})", stacklevel=2)
            self.misses += 1
            return None
        self.hits += 1
        return out.to(device=device, dtype=torch.float32)

    def put(self, sequence, frame_id, prior, output: PriorOutput, index: int = 0, K_44=None) -> Path:
        from safetensors.torch import save_file

        from ..io.atomic import atomic_path

        hw = tuple(output.depth_b1hw.shape[-2:])
        p = self.path(sequence, frame_id, prior, hw, K_44)
        tensors = {
            "depth": output.depth_b1hw[index].detach().to("cpu", torch.float16).contiguous(),
            "normals": output.normals_b3hw[index].detach().to("cpu", torch.float16).contiguous(),
            "confidence": output.confidence_b2hw[index].detach().to("cpu", torch.float16).contiguous(),
        }
        pk = prior.cache_key if isinstance(prior, MonoPrior) else str(prior)
        with atomic_path(p) as tmp:
            save_file(tensors, str(tmp), metadata={"prior": pk, "sequence": str(sequence), "frame_id": str(frame_id)})
        return p

    def get_or_compute(self, prior: MonoPrior, image_b3hw: torch.Tensor, K_b44: torch.Tensor, sequence,
                       frame_ids: Sequence[str]) -> PriorOutput:
        """Cached outputs for a batch; computes (in one batched call) and stores only the misses."""
        b, _, h, w = image_b3hw.shape
        if len(frame_ids) != b:
            raise ValueError("need one frame id per image")
        outs: list[PriorOutput | None] = [
            self.get(sequence, f, prior, (h, w), K_b44[i], device=image_b3hw.device) for i, f in enumerate(frame_ids)]
        todo = [i for i, o in enumerate(outs) if o is None]
        if todo:
            idx = torch.tensor(todo, device=image_b3hw.device)
            new = prior.predict(image_b3hw.index_select(0, idx), K_b44.index_select(0, idx),
                                frame_ids=[frame_ids[i] for i in todo])
            for j, i in enumerate(todo):
                self.put(sequence, frame_ids[i], prior, new, index=j, K_44=K_b44[i])
                # return what a later cache hit returns (float16-rounded), so results never depend
                # on whether the cache was warm
                outs[i] = PriorOutput(*(t[j:j + 1].to(torch.float16).float() for t in new.as_tuple()))
        return PriorOutput.cat(outs)
