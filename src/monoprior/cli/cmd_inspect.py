"""``monoprior inspect SEQUENCE``: what a posed sequence holds, and (``--check``) whether its poses fit its depth."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated

from tyro import conf
from tyro.conf import arg

from monoprior.cli.tree import check_tree
from monoprior.config import ConfigError
from monoprior.io.readers.options import ReaderConfig

NAME = "inspect"
HELP = "describe a posed sequence (format, frames, intrinsics, depth, trajectory); --check tests the poses"
DESCRIPTION = (
    "Print the detected format, frame count, resolutions, intrinsics, depth units and valid fraction, "
    "trajectory length and extent. --check reprojects ground-truth depth between nearby frame pairs and "
    "reports the median disagreement for the poses as given, inverted, in OpenGL axes and left-handed, "
    "and says when the poses look inverted, mis-scaled or in the wrong axis convention."
)


TREE = True  # the command line is generated from InspectConfig


@dataclass
class InspectConfig:
    """``monoprior inspect``'s options."""

    sequence: conf.Positional[Annotated[str, arg(metavar="SEQUENCE")]]
    """sequence folder or manifest / transforms.json file"""
    reader: conf.OmitArgPrefixes[ReaderConfig] = field(default_factory=ReaderConfig)
    json: bool = False
    """print one JSON object instead of the report"""
    check: bool = False
    """reproject GT depth between frame pairs to test the poses"""
    pairs: int = 10
    """frame pairs for --check"""

    def validate(self) -> None:
        if self.pairs < 1:
            raise ConfigError("pairs", f"must be at least 1, got {self.pairs}")


def parse_argv(argv: list[str]) -> InspectConfig:
    from monoprior.cli.tree import parse

    return parse(InspectConfig, argv, prog="monoprior inspect", description=DESCRIPTION, check=check_tree)


def network_input(width: int, height: int) -> dict:
    """``{"network_input": [W, H], "network_trained": [W, H]}``: the size ``monoprior run`` (``--size auto``)
    runs the shipped default weights at for frames of ``width x height``; empty when they are not installed."""
    from monoprior.evaluation.weights_registry import resolve_run_defaults, resolve_weights
    from monoprior.model.weights import read_config
    from monoprior.pipeline.config import EstimatorConfig

    try:
        path = resolve_weights(resolve_run_defaults(None, None, None)[0])
        mc = read_config(path)
    except Exception:  # noqa: BLE001 -- no default weights here: nothing to say
        return {}
    trained = (int(mc.image_width), int(mc.image_height))
    return {"network_input": list(EstimatorConfig().chosen_size(trained, (int(width), int(height)), 32)),
            "network_trained": list(trained)}


def jitter_scale(seq) -> dict:
    """``{"jitter_trigger_scale": S}``: the depth-range scale at which ``monoprior run``'s default counts these
    poses' jitter (``--scaled-jitter-trigger``: above 1 for a close-up that ``--depth-range auto`` scales up);
    empty where it is 1."""
    from monoprior.pipeline.config import RunConfig
    from monoprior.pipeline.job import trigger_scale

    s = trigger_scale(RunConfig.from_options(str(seq.root), "unused"), seq)  # run's defaults; nothing is written
    return {"jitter_trigger_scale": s} if s > 1.0 else {}


def main(argv: list[str]) -> int:
    from monoprior.cli.common import print_result
    from monoprior.io.inspect import check_poses, format_report, summarize
    from monoprior.io.readers import read_sequence

    cfg = parse_argv(argv)
    seq = read_sequence(cfg.sequence, format=cfg.reader.format, **cfg.reader.read_options())
    info = summarize(seq)
    info.update(network_input(info["width"], info["height"]))
    info.update(jitter_scale(seq))
    if cfg.check:
        res = check_poses(seq, n_pairs=cfg.pairs)
        info["check"] = None if res is None else res.to_dict()
        if res is not None:
            info["reprojection_median_m"] = res.medians_m["as_given"]
            info["reprojection_median_inverted_m"] = res.medians_m["inverted"]
            info["check_verdict"] = res.verdict
            info["check_ok"] = res.ok
    print_result(info, cfg.json, format_report)
    return 0
