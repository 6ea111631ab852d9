"""Virtual-plane (virtual-normal) loss, MPF Eq. 11-14 adapted from VNL (docs/method.md §4.4).

Random pixel triplets are drawn per image among valid GT pixels (Metric3D-style), the triplets whose
GT points are degenerate are dropped (near-collinear: some pair of edges with ``|cos| > 0.867``;
too close: VNL's per-axis test, or a Euclidean one as an option), and the loss is the mean L1
distance between the unit normals of the GT and the predicted triangles. Points are back-projected
with the true principal point (geometry.backproject). Thresholds are in metres.
"""

from __future__ import annotations

import torch

from ..geometry import backproject, invert_intrinsics, unit_vectors


def sample_triplets(valid_b1hw: torch.Tensor, num: int, generator: torch.Generator | None = None):
    """``num`` random triplets of valid pixels per image (uniform, with replacement).

    Returns ``(idx_bt3, ok_bt)``: flat pixel indices (row-major) and whether the image had at least
    3 valid pixels (otherwise its triplets are dummies and ``ok`` is False).
    """
    b = valid_b1hw.shape[0]
    flat = valid_b1hw.reshape(b, -1)
    dev = flat.device
    gen_dev = generator.device if generator is not None else dev
    idx = torch.zeros(b, num, 3, dtype=torch.long, device=dev)
    ok = torch.zeros(b, num, dtype=torch.bool, device=dev)
    for i in range(b):
        vidx = torch.nonzero(flat[i], as_tuple=False).squeeze(1)
        if vidx.numel() < 3:
            continue
        r = torch.randint(vidx.numel(), (num, 3), generator=generator, device=gen_dev).to(dev)
        idx[i] = vidx[r]
        ok[i] = True
    return idx, ok


def gather_points(points_b3hw: torch.Tensor, idx_bt3: torch.Tensor) -> torch.Tensor:
    """Points of the triplets: (B, 3, H, W) and (B, T, 3) indices -> (B, T, 3 points, 3 coords)."""
    b, t, _ = idx_bt3.shape
    flat = points_b3hw.reshape(b, 3, -1).transpose(1, 2)  # (B, HW, 3)
    g = torch.gather(flat, 1, idx_bt3.reshape(b, t * 3, 1).expand(-1, -1, 3))
    return g.reshape(b, t, 3, 3)


def _edges(pts_bt33: torch.Tensor) -> torch.Tensor:
    """Edges e12 = P2 - P1, e13 = P3 - P1, e23 = P3 - P2 stacked as (B, T, 3 edges, 3)."""
    p1, p2, p3 = pts_bt33[..., 0, :], pts_bt33[..., 1, :], pts_bt33[..., 2, :]
    return torch.stack([p2 - p1, p3 - p1, p3 - p2], -2)


def non_degenerate(gt_pts_bt33: torch.Tensor, cos_threshold: float = 0.867, distance_threshold: float = 0.005,
                   proximity: str = "vnl", min_depth: float | None = 1e-4) -> torch.Tensor:
    """Which triplets of GT points are usable (docs/method.md §4.4, Eq. 12), (B, T) bool.

    (a) no pair of edges with ``|cos| > cos_threshold`` (all angles in about [30, 150] degrees);
    (b) ``proximity="vnl"``: rejected when some edge has ``|dx| < thr`` and some edge ``|dy| < thr`` and
    some edge ``|dz| < thr`` (VNL's code); ``"euclidean"``: rejected when an edge is shorter than thr;
    (c) all three depths (z in the camera) above ``min_depth`` (skipped when None).
    """
    e = _edges(gt_pts_bt33)
    length = torch.sqrt((e * e).sum(-1))  # (B, T, 3)
    unit = e / (length.unsqueeze(-1) + 1e-12)
    cos = (unit.unsqueeze(-2) * unit.unsqueeze(-3)).sum(-1).abs()  # (B, T, 3, 3)
    off = ~torch.eye(3, dtype=torch.bool, device=e.device)
    collinear = ((cos > cos_threshold) & off).any(-1).any(-1)
    if proximity == "vnl":
        small = e.abs() < distance_threshold  # (B, T, edge, axis)
        close = small.any(-2).all(-1)
    elif proximity == "euclidean":
        close = (length < distance_threshold).any(-1)
    else:
        raise ValueError(f"proximity must be 'vnl' or 'euclidean', got {proximity!r}")
    keep = ~collinear & ~close
    if min_depth is not None:
        keep = keep & (gt_pts_bt33[..., 2] > min_depth).all(-1)
    return keep


def virtual_normals(pts_bt33: torch.Tensor) -> torch.Tensor:
    """Unit normals (B, T, 3) of the triangles, ``e12 x e13 / |.|`` (vectors on the last dim)."""
    e = _edges(pts_bt33)
    a, c = e[..., 0, :], e[..., 1, :]
    n = torch.stack([a[..., 1] * c[..., 2] - a[..., 2] * c[..., 1],
                     a[..., 2] * c[..., 0] - a[..., 0] * c[..., 2],
                     a[..., 0] * c[..., 1] - a[..., 1] * c[..., 0]], -1)
    return unit_vectors(n, dim=-1)


def virtual_plane_loss_from_points(gt_pts_bt33: torch.Tensor, pred_pts_bt33: torch.Tensor,
                                   ok_bt: torch.Tensor | None = None, cos_threshold: float = 0.867,
                                   distance_threshold: float = 0.005, proximity: str = "vnl", trim: bool = False,
                                   trim_fraction: float = 0.25, min_depth: float | None = None,
                                   ) -> tuple[torch.Tensor, int]:
    """Eq. 14 on given triplets: mean over non-degenerate triplets of ``||n_pred - n_gt||_1``.

    With ``trim`` the ``trim_fraction`` smallest per-triplet losses are dropped first (VNL's
    ``select``). ``min_depth`` adds test (c) on the GT z (camera-frame points only; the depth-map
    wrapper passes 1e-4). Returns ``(loss, number of triplets used)``.
    """
    keep = non_degenerate(gt_pts_bt33, cos_threshold, distance_threshold, proximity, min_depth)
    if ok_bt is not None:
        keep = keep & ok_bt
    n_gt = virtual_normals(gt_pts_bt33)
    n_pred = virtual_normals(pred_pts_bt33)
    per = (n_pred - n_gt).abs().sum(-1)[keep]
    if trim and per.numel() > 0:
        per = torch.sort(per).values[int(trim_fraction * per.numel()):]
    if per.numel() == 0:
        return pred_pts_bt33.sum() * 0.0, 0
    return per.mean(), int(per.numel())


def virtual_plane_loss(pred_b1hw: torch.Tensor, gt_b1hw: torch.Tensor, valid_b1hw: torch.Tensor, K_b44: torch.Tensor,
                       sample_ratio: float = 0.15, cos_threshold: float = 0.867, distance_threshold: float = 0.005,
                       proximity: str = "vnl", trim: bool = False, trim_fraction: float = 0.25,
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """MPF's virtual-plane loss on depth maps (``K_b44`` at their resolution): ``floor(sample_ratio H W)``
    triplets per image among valid GT pixels; predicted depth is clamped at 1e-4 as in VNL."""
    h, w = pred_b1hw.shape[-2:]
    num = max(1, int(sample_ratio * h * w))
    idx, ok = sample_triplets(valid_b1hw, num, generator)
    invK = invert_intrinsics(K_b44)
    one = torch.ones((), dtype=gt_b1hw.dtype, device=gt_b1hw.device)
    gt_pts = gather_points(backproject(torch.where(valid_b1hw, gt_b1hw, one), invK), idx)
    pred_pts = gather_points(backproject(pred_b1hw.clamp(min=1e-4), invK), idx)
    loss, _ = virtual_plane_loss_from_points(gt_pts, pred_pts, ok, cos_threshold, distance_threshold, proximity,
                                             trim, trim_fraction, min_depth=1e-4)
    return loss
