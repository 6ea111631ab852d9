"""``monoprior evaluate SEQUENCE --pred DIR``: the paper's depth (and mesh) metrics of a run's outputs."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Annotated

from tyro import conf
from tyro.conf import arg

from monoprior.cli.tree import check_tree
from monoprior.config import ConfigError
from monoprior.io.readers.options import ReaderConfig

NAME = "evaluate"
HELP = "depth and mesh metrics of predicted depth PNGs (a monoprior run --out folder) against the sequence's GT"
DESCRIPTION = (
    "Read DIR/depth/<frame_id>.png (uint16 mm) and, when present, DIR/prior/<frame_id>.png, and compute "
    "SimpleRecon's depth metrics (nearest upsampling to GT resolution, 0.5 < GT < 10 m, per-frame then averaged) "
    "against the sequence's GT depth; with DIR/mesh.ply also the TransformerFusion mesh metrics against --mesh "
    "or a mesh fused from GT depth with the run's fuser. Prints a Markdown table laid out like the paper's, with "
    "published rows where the dataset matches, and writes DIR/evaluation.json and DIR/evaluation.md."
)


TREE = True  # the command line is generated from EvaluateConfig


@dataclass
class EvaluateConfig:
    """``monoprior evaluate``'s options."""

    sequence: conf.Positional[Annotated[str, arg(metavar="SEQUENCE")]]
    """the sequence the predictions were made for"""
    pred: Annotated[str, arg(metavar="DIR")]
    """output folder of monoprior run (with depth/)"""
    reader: conf.OmitArgPrefixes[ReaderConfig] = field(default_factory=ReaderConfig)
    json: bool = False
    """print the results as one JSON object instead of Markdown"""
    mesh: Annotated[str | None, arg(metavar="GT_MESH")] = None
    """GT mesh (default: fused from GT depth)"""
    mesh_samples: int = 200_000
    """points sampled on the predicted mesh"""
    dataset: str | None = None
    """benchmark whose published rows to show (scannet, 7scenes, tum, gmu); default: guessed from the layout"""
    write: bool = True
    """write DIR/evaluation.{json,md} (--no-write: do not)"""

    def validate(self) -> None:
        if self.mesh_samples < 1:
            raise ConfigError("mesh_samples", f"must be at least 1, got {self.mesh_samples}")


def parse_argv(argv: list[str]) -> EvaluateConfig:
    from monoprior.cli.tree import parse

    return parse(EvaluateConfig, argv, prog="monoprior evaluate", description=DESCRIPTION, check=check_tree)


def main(argv: list[str]) -> int:
    from monoprior.cli.common import print_result
    from monoprior.evaluation.protocol import evaluate_outputs
    from monoprior.evaluation.tables import results_markdown, write_results

    cfg = parse_argv(argv)
    results = evaluate_outputs(cfg.sequence, cfg.pred, format=cfg.reader.format, reader_options=cfg.reader.read_options(),
                               gt_mesh=cfg.mesh, mesh_samples=cfg.mesh_samples, progress=sys.stderr.isatty(),
                               dataset=cfg.dataset)
    if cfg.write:
        write_results(cfg.pred, results, stem="evaluation")
    print_result(results, cfg.json, results_markdown)
    return 0
