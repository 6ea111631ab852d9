"""The product's main job as stages (docs/interfaces.md, "pipeline"): a frame source (reader,
keyframe selection, prefetching in a thread), the online estimator (prior + network), and sinks
(depth and prior writer, fuser, evaluator, report, resume record) run in a background thread.
:func:`run_job` composes them; ``evaluation`` below keeps the metrics and tables."""

from .config import RunConfig, RunSummary, UntrainedWarning, build_model, build_prior, check_disk_space, resolve_device
from .job import run_job
from .online import OnlineConfig, OnlineDepthEstimator, OnlineSelector, Prediction, Selection

__all__ = ["OnlineConfig", "OnlineDepthEstimator", "OnlineSelector", "Prediction", "RunConfig", "RunSummary", "Selection",
           "UntrainedWarning", "build_model", "build_prior", "check_disk_space", "resolve_device", "run_job"]
