"""Mesh metrics of the TransformerFusion / DoubleTake protocols (docs/method.md §6.4).

Two ways to score a predicted mesh, both at ``threshold`` (5 cm):

* :func:`sampled_mesh_metrics` (the published protocol against a reference fused from GT depth):
  points sampled uniformly on **both** meshes' triangles (``num_samples`` = 200k on the prediction,
  seed 0; :data:`REFERENCE_POINTS_PER_M2` per m² of the reference's area, seed 1, at most
  :data:`REFERENCE_MAX_POINTS`); accuracy and precision over the predicted points the GT depth
  sees (:class:`DepthVisibility`, DoubleTake's rule), completeness and recall over every reference
  point. The same figures over every predicted point sit beside them (``"all_points"``).
* :func:`mesh_metrics` (TransformerFusion's rule against a given GT mesh): its **vertices** (e.g.
  ScanNet's dense ``vh_clean`` mesh; ``gt_points="sample"`` samples it instead) or a given (N, 3)
  point array (e.g. exact samples of analytic geometry).

The metrics of :func:`point_metrics`:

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
# points sampled on a reference mesh per m² of its area (mean spacing about 3 mm, so the sampling
# itself adds under 2 mm to a perfect surface's accuracy), and at most this many
REFERENCE_POINTS_PER_M2 = 100_000
REFERENCE_MAX_POINTS = 4_000_000
REFERENCE_MIN_POINTS = 10_000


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


SAMPLE_CHUNK = 250_000  # points :func:`sample_mesh` places at a time (its memory is bounded by this, not by n)


def sample_mesh(mesh, n: int = 200_000, seed: int = 0, chunk: int = SAMPLE_CHUNK) -> np.ndarray:
    """``n`` points uniformly (by area) on a trimesh mesh; empty array for an empty mesh.

    The points of ``trimesh.sample.sample_surface(mesh, n, seed=seed)`` (the same generator draws
    in the same order: the faces for all ``n`` points, then two barycentric lengths per point), placed
    ``chunk`` points at a time: besides the (n, 3) result and the (n,) face indices, memory holds
    one chunk's triangles instead of every point's (hundreds of MiB for a reference's 4M points)."""
    if mesh is None or len(mesh.faces) == 0 or mesh.area <= 0:
        return np.zeros((0, 3))
    n = int(n)
    weight_cum = np.cumsum(mesh.area_faces)
    rng = np.random.default_rng(seed)
    face_n = np.searchsorted(weight_cum, rng.random(n) * weight_cum[-1])
    verts_v3 = np.asarray(mesh.vertices, dtype=np.float64)
    faces_f3 = np.asarray(mesh.faces)
    origin_f3 = verts_v3[faces_f3[:, 0]]
    edges_f23 = verts_v3[faces_f3[:, 1:]] - origin_f3[:, None, :]
    out_n3 = np.empty((n, 3))
    for a in range(0, n, max(1, int(chunk))):
        f_c = face_n[a:a + chunk]
        lengths_c21 = rng.random((len(f_c), 2, 1))
        lengths_c21[lengths_c21.sum(axis=1).reshape(-1) > 1.0] -= 1.0  # fold the parallelogram onto the triangle
        lengths_c21 = np.abs(lengths_c21)
        out_n3[a:a + len(f_c)] = (edges_f23[f_c] * lengths_c21).sum(axis=1) + origin_f3[f_c]
    return out_n3


class DepthVisibility:
    """DoubleTake's visibility rule (docs/method.md §6.4: visible up to the GT depth + 0.3 m, over all
    frames) from the GT depth maps themselves, for data whose GT is depth rather than a mesh.

    ``add`` one view's GT depth (metres, 0 / NaN = none), intrinsics and pose; a point is *visible*
    when in some view it projects (:mod:`monoprior.geometry`: OpenCV, integer pixel centres, nearest
    pixel) onto valid GT depth ``d`` (``min_depth < d < max_depth``, the depth protocol's range) at a
    camera depth ``0 < z <= d + margin``. Predicted surface in the free space in front of the GT is
    visible (and scored); surface hidden behind every view's GT by more than ``margin``, in a GT
    hole, or outside every view is not (the GT says nothing there). Views are kept at the resolution
    given. ``add_lazy`` adds a view by a callable returning ``(depth_hw, K_33, world_T_cam_44)``,
    called when the view is needed (once per call of the visibility): memory then holds one map
    at a time, however many views there are."""

    def __init__(self, margin: float = 0.3, min_depth: float = 0.5, max_depth: float = 10.0):
        self.margin, self.min_depth, self.max_depth = float(margin), float(min_depth), float(max_depth)
        self.views: list = []  # (depth (1, 1, H, W) float32, K (1, 4, 4), cam_T_world (1, 4, 4)) float64, or a loader

    def __len__(self) -> int:
        return len(self.views)

    def _view(self, depth_hw, K_33, world_T_cam_44) -> tuple:
        import torch

        from monoprior.geometry import K_33_to_44, invert_pose

        d = torch.as_tensor(np.nan_to_num(np.asarray(depth_hw, dtype=np.float32), nan=0.0))
        d[(d <= self.min_depth) | (d >= self.max_depth)] = 0.0
        K = K_33_to_44(torch.as_tensor(np.asarray(K_33, dtype=np.float64)[:3, :3])[None])
        return d[None, None], K, invert_pose(torch.as_tensor(np.asarray(world_T_cam_44, dtype=np.float64))[None])

    def add(self, depth_hw, K_33, world_T_cam_44) -> None:
        self.views.append(self._view(depth_hw, K_33, world_T_cam_44))

    def add_lazy(self, load) -> None:
        """A view whose ``(depth_hw, K_33, world_T_cam_44)`` ``load()`` gives when it is needed."""
        self.views.append(load)

    def __call__(self, points_n3: np.ndarray) -> np.ndarray:
        import torch

        from monoprior.geometry import project, sample_at_pixels, transform_points

        p = torch.as_tensor(np.asarray(points_n3, dtype=np.float64).reshape(-1, 3))
        vis = torch.zeros(len(p), dtype=torch.bool)
        for view in self.views:
            todo = (~vis).nonzero().squeeze(1)
            if not len(todo):
                break
            depth, K, cam_T_world = self._view(*view()) if callable(view) else view
            pix_12n, z_11n = project(transform_points(cam_T_world, p[todo].T[None]), K)
            d, inside = sample_at_pixels(depth, pix_12n.float()[:, :, None], mode="nearest")
            d, z = d.reshape(-1).double(), z_11n.reshape(-1)
            vis[todo[inside.reshape(-1) & (z > 0) & (d > 0) & (z <= d + self.margin)]] = True
        return vis.numpy()


NEAR_EXACT_M = 0.06  # distances up to this (beyond the 5 cm threshold) are exact nearest-neighbour distances
FAR_GRID_M = 0.04  # the grid that finds a near reference point for the points beyond NEAR_EXACT_M
QUERY_ORDER_M = 0.1  # query points are searched cell by cell of this grid (neighbours one after another)
FAR_CHUNK = 500_000  # query points searched (and far ones placed on the grid) at a time


def nearest_distances(tree_pts, query_pts, max_dist: float = 1.0) -> np.ndarray:
    """Distance from each query point to the nearest tree point, clamped at ``max_dist``. Exact up to
    :data:`NEAR_EXACT_M` (a k-d tree search bounded there); a query point with no tree point that
    near gets its distance to the tree point of the nearest occupied cell of a :data:`FAR_GRID_M`
    grid (Euclidean distance transform): at least the exact distance and at most about two cell
    diagonals more. A k-d tree's unbounded search from points far inside surfaces that enclose them
    (a room around a wrong prediction) visits most of a dense tree's leaves (minutes for 200k points);
    every threshold decision (5 cm) stays exact.

    The distances do not depend on how the tree is built or in which order points are searched, so
    the tree is the one built and searched fastest for millions of sampled points (sliding midpoint
    splits, no shrunk node boxes: 2-5x faster than scipy's default here) and the query points are
    searched in the order of the :data:`QUERY_ORDER_M` cells they lie in (consecutive searches then
    visit the same leaves: about 2x faster for a reference's 4M random-order samples)."""
    from scipy.spatial import cKDTree

    p = np.asarray(tree_pts, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(query_pts, dtype=np.float64).reshape(-1, 3)
    if not len(q):
        return np.zeros(0)
    near = min(NEAR_EXACT_M, max_dist)
    order = _spatial_order(q, QUERY_ORDER_M)
    tree = cKDTree(p, balanced_tree=False, compact_nodes=False)
    d = np.empty(len(q))
    for a in range(0, len(q), FAR_CHUNK):  # bounded temporaries for millions of query points
        o = order[a:a + FAR_CHUNK]
        d[o] = tree.query(q[o], distance_upper_bound=near, workers=1)[0]
    far = np.nonzero(~np.isfinite(d))[0]
    if len(far):
        d[far] = _grid_distances(p, q[far], max_dist, FAR_GRID_M)
    return np.minimum(d, max_dist)


def _spatial_order(q_n3: np.ndarray, cell: float) -> np.ndarray:
    """A permutation of the points that lists them cell by cell of a ``cell`` grid."""
    lo, hi = q_n3.min(0), q_n3.max(0)
    dims = tuple(int(x) for x in np.floor((hi - lo) / cell).astype(np.int64) + 1)
    key_n = np.empty(len(q_n3), dtype=np.int64)
    for a in range(0, len(q_n3), FAR_CHUNK):
        c_c3 = np.floor((q_n3[a:a + FAR_CHUNK] - lo) / cell).astype(np.int64)
        key_n[a:a + FAR_CHUNK] = np.ravel_multi_index(c_c3.T, dims)
    return np.argsort(key_n, kind="stable")


def _grid_distances(p_n3: np.ndarray, q_m3: np.ndarray, max_dist: float, cell: float) -> np.ndarray:
    from scipy.ndimage import distance_transform_edt

    lo = p_n3.min(0) - max_dist - cell
    shape = tuple(int(x) for x in np.ceil((p_n3.max(0) + max_dist + cell - lo) / cell) + 1)
    pc = np.floor((p_n3 - lo) / cell).astype(np.int64)
    lin = np.ravel_multi_index(pc.T, shape)
    rep = np.full(int(np.prod(shape)), -1, dtype=np.int64 if len(p_n3) >= 2**31 else np.int32)
    rep[lin] = np.arange(len(p_n3))  # one tree point per occupied cell
    empty = (rep < 0).reshape(shape)
    idx = distance_transform_edt(empty, return_distances=False, return_indices=True)
    del empty
    out = np.full(len(q_m3), float(max_dist))
    for a in range(0, len(q_m3), FAR_CHUNK):  # bounded temporaries for millions of far points
        q_c3 = q_m3[a:a + FAR_CHUNK]
        qc = np.floor((q_c3 - lo) / cell).astype(np.int64)
        inside = np.all((qc >= 0) & (qc < np.array(shape)), axis=1)  # outside: farther than max_dist
        qi = qc[inside]
        nearest = tuple(idx[k][qi[:, 0], qi[:, 1], qi[:, 2]] for k in range(3))
        r = rep[np.ravel_multi_index(nearest, shape)]
        out[a:a + FAR_CHUNK][inside] = np.linalg.norm(q_c3[inside] - p_n3[r], axis=1)
    return out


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
    d_acc = nearest_distances(gt_pts, acc_pts, max_dist)
    d_comp = nearest_distances(pred_pts, gt_pts, max_dist)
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


def reference_point_count(area_m2: float, points_per_m2: float = REFERENCE_POINTS_PER_M2,
                          max_points: int = REFERENCE_MAX_POINTS, min_points: int = REFERENCE_MIN_POINTS) -> int:
    """How many points :func:`sampled_mesh_metrics` samples on a reference of ``area_m2``."""
    return int(min(max(round(float(area_m2) * points_per_m2), min_points), max_points))


def sampled_mesh_metrics(pred_mesh, ref_mesh, visibility=None, threshold: float = 0.05, num_samples: int = 200_000,
                         seed: int = 0, ref_seed: int = 1, points_per_m2: float = REFERENCE_POINTS_PER_M2,
                         max_dist: float = 1.0) -> dict:
    """The published protocol (module docstring) of ``pred_mesh`` against ``ref_mesh`` (trimesh
    meshes): points sampled on both; accuracy, precision (and so chamfer and F) over the predicted
    points ``visibility`` sees (every one without it), completeness and recall over every reference
    point; ``"all_points"``: accuracy, chamfer, precision and F over every predicted point. A
    prediction none of whose points is visible scores accuracy ``max_dist`` and precision 0 (like a
    missing one). ``"reference"`` says how the reference was sampled."""
    pred_pts = sample_mesh(pred_mesh, num_samples, seed)
    area = float(ref_mesh.area) if ref_mesh is not None and len(ref_mesh.faces) else 0.0
    n_ref = reference_point_count(area, points_per_m2)
    ref_pts = sample_mesh(ref_mesh, n_ref, ref_seed)
    m = point_metrics(pred_pts, ref_pts, threshold, max_dist, visibility, visible_also=visibility is not None)
    every = {k: m[k] for k in MESH_METRIC_KEYS}
    if visibility is not None and len(pred_pts):
        vis = m.pop("visible", None)
        n_vis = vis.pop("num_points") if vis is not None else 0
        if vis is None:  # nothing visible: scored as a missing prediction under the mask
            vis = {"acc": max_dist, "comp": m["comp"], "chamfer": (max_dist + m["comp"]) / 2, "precision": 0.0,
                   "recall": m["recall"], "fscore": 0.0}
        m.update({k: vis[k] for k in MESH_METRIC_KEYS}, num_visible_pred_points=int(n_vis))
    m["all_points"] = {**every, "num_points": len(pred_pts)}
    m["threshold"] = threshold
    m["reference_sampling"] = {"points": int(len(ref_pts)), "points_per_m2": float(points_per_m2), "area_m2": area,
                               "seed": ref_seed, "max_points": REFERENCE_MAX_POINTS}
    return m


def reference_mesh_from_depth(frames, backend: str = "torch", weight_threshold: float | None = None, **fuser_kwargs):
    """The "GT" mesh fused from GT depth with the same fuser settings as the prediction.

    ``frames``: iterable of (depth_hw, K_33, world_T_cam_44[, colour]).
    """
    from ..fusion import fuse_frames

    fuser = fuse_frames(frames, backend=backend, **fuser_kwargs)
    if weight_threshold is None:
        return fuser.extract_mesh()
    return fuser.extract_mesh(weight_threshold=weight_threshold)
