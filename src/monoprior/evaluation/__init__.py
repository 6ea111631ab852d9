"""monoprior.evaluation: depth, cost-volume and mesh metrics, and result tables.

``evaluation.report`` (HTML report) is written separately.
"""

from __future__ import annotations

from .cost_volume import CV_METRIC_KEYS, cost_volume_metrics, downsample_gt, multiscale_cost_volume_metrics
from .depth import (
    DEPTH_METRIC_KEYS,
    DepthMetricsAccumulator,
    MetricsAccumulator,
    depth_metrics,
)
from .mesh import (
    MESH_METRIC_KEYS,
    DepthVisibility,
    VisibilityVolume,
    mesh_metrics,
    point_metrics,
    reference_mesh_from_depth,
    sample_mesh,
)
from .tables import (
    PUBLISHED_DEPTH,
    PUBLISHED_MESH,
    ablation_table,
    cost_volume_table,
    depth_table,
    mesh_table,
    results_markdown,
    write_results,
)

__all__ = [name for name in dir() if not name.startswith("_")]
