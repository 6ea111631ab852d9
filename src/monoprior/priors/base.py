"""The monocular-prior interface shared by every prior.

A prior maps a batch of RGB images (``image_b3hw`` in [0, 1]) and their intrinsics (``K_b44`` at the
images' resolution) to a :class:`PriorOutput` at the same resolution:

* ``depth_b1hw``: metric depth in metres, 0 where the prior has no valid value;
* ``normals_b3hw``: unit camera-frame normals (OpenCV axes) **facing the camera** (``n . ray <= 0``,
  the project convention of :mod:`monoprior.geometry.normals`); zeros where unknown;
* ``confidence_b2hw``: channel 0 = tanh of the prior's depth confidence (0 if it has none),
  channel 1 = log of its normal concentration kappa (0 if it has none).

Priors are frozen at inference: ``predict`` runs under ``torch.no_grad`` (except the trainable
``learned`` prior, whose ``forward`` keeps gradients).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from ..io.errors import InputError


@dataclass
class PriorOutput:
    depth_b1hw: torch.Tensor
    normals_b3hw: torch.Tensor
    confidence_b2hw: torch.Tensor

    def to(self, device=None, dtype=None) -> "PriorOutput":
        return PriorOutput(*(t.to(device=device, dtype=dtype) for t in self.as_tuple()))

    def as_tuple(self):
        return self.depth_b1hw, self.normals_b3hw, self.confidence_b2hw

    def as_batch(self) -> dict[str, torch.Tensor]:
        """The model's batch-dict keys (docs/interfaces.md)."""
        return {
            "prior_depth_b1hw": self.depth_b1hw,
            "prior_normals_b3hw": self.normals_b3hw,
            "prior_confidence_b2hw": self.confidence_b2hw,
        }

    @staticmethod
    def empty(b: int, h: int, w: int, device=None, dtype=torch.float32) -> "PriorOutput":
        z = lambda c: torch.zeros(b, c, h, w, device=device, dtype=dtype)  # noqa: E731
        return PriorOutput(z(1), z(3), z(2))

    @staticmethod
    def cat(outputs: list["PriorOutput"]) -> "PriorOutput":
        return PriorOutput(*(torch.cat(ts, 0) for ts in zip(*(o.as_tuple() for o in outputs))))


def check_inputs(image_b3hw: torch.Tensor, K_b44: torch.Tensor) -> None:
    if image_b3hw.ndim != 4 or image_b3hw.shape[1] != 3:
        raise ValueError(f"image_b3hw must be (B, 3, H, W), got {tuple(image_b3hw.shape)}")
    if K_b44.ndim != 3 or K_b44.shape[0] != image_b3hw.shape[0] or K_b44.shape[-2:] not in ((4, 4), (3, 3)):
        raise ValueError(f"K_b44 must be (B, 4, 4) matching the batch, got {tuple(K_b44.shape)}")


_FULL_HASH_LIMIT = 64 << 20  # bytes; larger files are fingerprinted (size + first and last 4 MiB)


def _hash_file(h, p: Path) -> None:
    size = p.stat().st_size
    h.update(str(size).encode())
    with open(p, "rb") as f:
        if size <= _FULL_HASH_LIMIT:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        else:
            h.update(f.read(4 << 20))
            f.seek(size - (4 << 20))
            h.update(f.read(4 << 20))


def file_digest(path: str | os.PathLike, length: int = 16) -> str:
    """Short SHA-256 of a file, or of a folder's files (relative names and contents). Files above
    64 MiB are fingerprinted by their size and first and last 4 MiB, so multi-GB checkpoints load fast."""
    path = Path(path)
    h = hashlib.sha256()
    if path.is_dir():
        for p in sorted(q for q in path.rglob("*") if q.is_file()):
            h.update(str(p.relative_to(path)).encode())
            _hash_file(h, p)
    elif path.is_file():
        _hash_file(h, path)
    else:
        raise InputError(path, "weights not found")
    return h.hexdigest()[:length]


class MonoPrior:
    """Base class. Subclasses set ``name``/``needs_weights`` and implement :meth:`_predict`."""

    name: str = "prior"
    needs_weights: bool = False
    #: Identifies the weights (a content hash, or "none"); part of :class:`PriorCache` keys.
    weights_id: str = "none"

    def __init__(self, device: str | torch.device = "cpu"):
        self.device = torch.device(device)

    def to(self, device) -> "MonoPrior":
        self.device = torch.device(device)
        for m in self.modules():
            m.to(self.device)
        return self

    def modules(self) -> list[torch.nn.Module]:
        """torch modules the prior owns (moved by :meth:`to`)."""
        return []

    @property
    def cache_key(self) -> str:
        return f"{self.name}-{self.weights_id}"

    def predict(self, image_b3hw: torch.Tensor, K_b44: torch.Tensor, frame_ids=None) -> PriorOutput:
        """Prior maps at the images' resolution. ``frame_ids`` is used only by priors that read
        per-frame files (``precomputed``); the others ignore it."""
        check_inputs(image_b3hw, K_b44)
        if K_b44.shape[-1] == 3:
            from ..geometry import K_33_to_44

            K_b44 = K_33_to_44(K_b44)
        out_device = image_b3hw.device
        with torch.no_grad():
            out = self._predict(image_b3hw.to(self.device, torch.float32), K_b44.to(self.device, torch.float32))
        return out.to(out_device)

    __call__ = predict

    def _predict(self, image_b3hw: torch.Tensor, K_b44: torch.Tensor) -> PriorOutput:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, weights={self.weights_id!r}, device={str(self.device)!r})"


def require_weights(name: str, weights) -> Path:
    if weights is None:
        raise InputError(None, f"prior '{name}' needs weights: pass the path to its model file/folder")
    p = Path(weights).expanduser()
    if not p.exists():
        raise InputError(p, f"weights for prior '{name}' not found")
    return p
