"""Mesh metrics of the TransformerFusion protocol (method.md §6, Part B 1.10).

* Prediction points: ``num_samples`` (200k) points sampled uniformly on the predicted mesh (seed 0).
* GT points: the GT mesh's **vertices** (TF's choice; ``gt_points="sample"`` samples it instead),
  or a given (N, 3) point array (e.g. exact samples of analytic geometry).
* Accuracy: mean NN distance pred -> GT over the *visible* predicted points (all of them without a
  visibility mask), each clamped at ``max_dist`` (1 m). A mask under which no predicted point is
  visible is an error (ValueError): accuracy and precision would be undefined, and falling back to
  all points would score a different protocol.
* Completeness: mean NN distance GT -> pred over all GT points, clamped at ``max_dist``.
* Chamfer = (acc + comp) / 2; precision / recall = fraction of those distances <= ``threshold``
  (5 cm); F = 2PR / (P + R). Distances are in metres here (tables print cm).
* An empty prediction scores acc = comp = chamfer = ``max_dist``, P = 1, R = F = 0 (TF's missing scene).

Visibility: any callable ``points_n3 -> bool mask``, or :class:`VisibilityVolume` (a voxel grid
sampled trilinearly; TF's occlusion volume is ``VisibilityVolume(1 - occlusion, world_to_grid,
threshold=1 - 1e-5)``, DoubleTake's masks use ``threshold=0.5`` with a strict ``>``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MESH_METRIC_KEYS = ("acc", "comp", "chamfer", "precision", "recall", "fscore")


@dataclass
class VisibilityVolume:
    """Visibility grid ``grid[i, j, k]`` in [0, 1] (``axis_order="xyz"``; ``"zyx"`` for grids stored
    z-first), with ``world_to_grid`` (4x4) mapping world metres to continuous grid indices."""

    grid: np.ndarray
    world_to_grid: np.ndarray
    threshold: float = 0.5
    inclusive: bool = False  # True: visible = value >= threshold (TF); False: value > threshold (DT)
    axis_order: str = "xyz"

    def __call__(self, points_n3: np.ndarray) -> np.ndarray:
        from scipy.ndimage import map_coordinates

        p = np.asarray(points_n3, dtype=np.float64)
        T = np.asarray(self.world_to_grid, dtype=np.float64)
        g = p @ T[:3, :3].T + T[:3, 3]
        if self.axis_order == "zyx":
            g = g[:, ::-1]
        elif self.axis_order != "xyz":
            raise ValueError(f"axis_order must be 'xyz' or 'zyx', got {self.axis_order!r}")
        vals = map_coordinates(np.asarray(self.grid, dtype=np.float32), g.T, order=1, mode="constant", cval=0.0)
        return vals >= self.threshold if self.inclusive else vals > self.threshold


def _points(obj, n: int, seed: int, mode: str) -> np.ndarray:
    if isinstance(obj, np.ndarray) or (isinstance(obj, (list, tuple)) and not hasattr(obj, "faces")):
        pts = np.asarray(obj, dtype=np.float64).reshape(-1, 3)
        return pts
    if mode == "vertices":
        return np.asarray(obj.vertices, dtype=np.float64)
    return sample_mesh(obj, n, seed)


def sample_mesh(mesh, n: int = 200_000, seed: int = 0) -> np.ndarray:
    """``n`` points uniformly (by area) on a trimesh mesh; empty array for an empty mesh."""
    import trimesh

    if mesh is None or len(mesh.faces) == 0 or mesh.area <= 0:
        return np.zeros((0, 3))
    pts, _ = trimesh.sample.sample_surface(mesh, int(n), seed=seed)
    return np.asarray(pts, dtype=np.float64)


class DepthVisibility:
    """DoubleTake's visibility rule (method.md Part B 1.10: visible up to the GT depth + 0.3 m, over all
    frames) from the GT depth maps themselves, for data whose GT is depth rather than a mesh.

    ``add`` one view's GT depth (metres, 0 / NaN = none), intrinsics and pose; a point is *visible*
    when in some view it projects (:mod:`monoprior.geometry`: OpenCV, integer pixel centres, nearest
    pixel) onto valid GT depth ``d`` (``min_depth < d < max_depth``, the depth protocol's range) at a
    camera depth ``0 < z <= d + margin``. Predicted surface in the free space in front of the GT is
    visible (and scored); surface hidden behind every view's GT by more than ``margin``, in a GT
    hole, or outside every view is not (the GT says nothing there). Views are kept at the resolution
    given."""

    def __init__(self, margin: float = 0.3, min_depth: float = 0.5, max_depth: float = 10.0):
        self.margin, self.min_depth, self.max_depth = float(margin), float(min_depth), float(max_depth)
        self.views: list[tuple] = []  # (depth (1, 1, H, W) float32, K (1, 4, 4), cam_T_world (1, 4, 4)) float64

    def __len__(self) -> int:
        return len(self.views)

    def add(self, depth_hw, K_33, world_T_cam_44) -> None:
        import torch

        from monoprior.geometry import K_33_to_44, invert_pose

        d = torch.as_tensor(np.nan_to_num(np.asarray(depth_hw, dtype=np.float32), nan=0.0))
        d[(d <= self.min_depth) | (d >= self.max_depth)] = 0.0
        K = K_33_to_44(torch.as_tensor(np.asarray(K_33, dtype=np.float64)[:3, :3])[None])
        self.views.append((d[None, None], K, invert_pose(torch.as_tensor(np.asarray(world_T_cam_44, dtype=np.float64))[None])))

    def __call__(self, points_n3: np.ndarray) -> np.ndarray:
        import torch

        from monoprior.geometry import project, sample_at_pixels, transform_points

        p = torch.as_tensor(np.asarray(points_n3, dtype=np.float64).reshape(-1, 3))
        vis = torch.zeros(len(p), dtype=torch.bool)
        for depth, K, cam_T_world in self.views:
            todo = (~vis).nonzero().squeeze(1)
            if not len(todo):
                break
            pix_12n, z_11n = project(transform_points(cam_T_world, p[todo].T[None]), K)
            d, inside = sample_at_pixels(depth, pix_12n.float()[:, :, None], mode="nearest")
            d, z = d.reshape(-1).double(), z_11n.reshape(-1)
            vis[todo[inside.reshape(-1) & (z > 0) & (d > 0) & (z <= d + self.margin)]] = True
        return vis.numpy()


def _scores(d_acc: np.ndarray, d_comp: np.ndarray, threshold: float) -> dict:
    acc, comp = float(d_acc.mean()), float(d_comp.mean())
    prec = float((d_acc <= threshold).mean())
    rec = float((d_comp <= threshold).mean())
    f = 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
    return {"acc": acc, "comp": comp, "chamfer": (acc + comp) / 2, "precision": prec, "recall": rec, "fscore": f}


def point_metrics(pred_pts, gt_pts, threshold: float = 0.05, max_dist: float = 1.0, visibility=None,
                  visible_also: bool = False) -> dict:
    """The protocol's metrics between two point sets (see the module docstring). With
    ``visible_also`` the ``visibility`` does not restrict the metrics: every predicted point is
    scored, and ``"visible"`` holds the same metrics over the visible ones (from the same distances;
    absent when none is visible)."""
    from scipy.spatial import cKDTree

    pred_pts = np.asarray(pred_pts, dtype=np.float64).reshape(-1, 3)
    gt_pts = np.asarray(gt_pts, dtype=np.float64).reshape(-1, 3)
    if len(gt_pts) == 0:
        raise ValueError("no GT points")
    if len(pred_pts) == 0:
        return {"acc": max_dist, "comp": max_dist, "chamfer": max_dist, "precision": 1.0, "recall": 0.0,
                "fscore": 0.0, "num_pred_points": 0, "num_gt_points": len(gt_pts), "num_visible_pred_points": 0}
    vis = None
    if visibility is not None:
        vis = np.asarray(visibility(pred_pts), dtype=bool).reshape(-1)
        if vis.shape != (len(pred_pts),):
            raise ValueError(f"visibility gave {vis.shape[0]} flags for {len(pred_pts)} predicted points")
        if not vis.any() and not visible_also:
            raise ValueError(f"no predicted point is visible under the visibility mask ({len(pred_pts)} points): "
                             "accuracy and precision are undefined (wrong mask or world_to_grid?)")
    acc_pts = pred_pts if (vis is None or visible_also) else pred_pts[vis]
    d_acc = np.minimum(cKDTree(gt_pts).query(acc_pts, workers=1)[0], max_dist)
    d_comp = np.minimum(cKDTree(pred_pts).query(gt_pts, workers=1)[0], max_dist)
    out = {**_scores(d_acc, d_comp, threshold), "num_pred_points": len(pred_pts), "num_gt_points": len(gt_pts),
           "num_visible_pred_points": len(d_acc)}
    if visible_also and vis is not None and vis.any():
        out["visible"] = {**_scores(d_acc[vis], d_comp, threshold), "num_points": int(vis.sum())}
    return out


def mesh_metrics(
    pred_mesh,
    gt_mesh,
    threshold: float = 0.05,
    num_samples: int = 200_000,
    seed: int = 0,
    max_dist: float = 1.0,
    gt_points: str = "vertices",
    visibility=None,
    visible_also: bool = False,
) -> dict:
    """TransformerFusion mesh metrics of ``pred_mesh`` (trimesh or (N, 3) points) against
    ``gt_mesh`` (trimesh: its vertices, or ``gt_points="sample"``; or (N, 3) points); with
    ``visible_also`` every point scored and the ``visibility``'s metrics beside (:func:`point_metrics`)."""
    if gt_points not in ("vertices", "sample"):
        raise ValueError(f"gt_points must be 'vertices' or 'sample', got {gt_points!r}")
    pred_pts = _points(pred_mesh, num_samples, seed, "sample")
    gt_pts = _points(gt_mesh, num_samples, seed + 1, gt_points)
    out = point_metrics(pred_pts, gt_pts, threshold, max_dist, visibility, visible_also)
    out["threshold"] = threshold
    return out


def reference_mesh_from_depth(frames, backend: str = "torch", weight_threshold: float | None = None, **fuser_kwargs):
    """The "GT" mesh fused from GT depth with the same fuser settings as the prediction.

    ``frames``: iterable of (depth_hw, K_33, world_T_cam_44[, colour]).
    """
    from ..fusion import fuse_frames

    fuser = fuse_frames(frames, backend=backend, **fuser_kwargs)
    if weight_threshold is None:
        return fuser.extract_mesh()
    return fuser.extract_mesh(weight_threshold=weight_threshold)
