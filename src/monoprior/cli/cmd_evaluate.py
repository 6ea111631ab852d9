"""``monoprior evaluate SEQUENCE --pred DIR``: the paper's depth (and mesh) metrics of a run's outputs."""

from __future__ import annotations

import sys

NAME = "evaluate"
HELP = "depth and mesh metrics of predicted depth PNGs (a monoprior run --out folder) against the sequence's GT"
DESCRIPTION = (
    "Read DIR/depth/<frame_id>.png (uint16 mm) and, when present, DIR/prior/<frame_id>.png, and compute "
    "SimpleRecon's depth metrics (nearest upsampling to GT resolution, 0.5 < GT < 10 m, per-frame then averaged) "
    "against the sequence's GT depth; with DIR/mesh.ply also the TransformerFusion mesh metrics against --mesh "
    "or a mesh fused from GT depth with the run's fuser. Prints a Markdown table laid out like the paper's, with "
    "published rows where the dataset matches, and writes DIR/evaluation.json and DIR/evaluation.md."
)


def add_arguments(p) -> None:
    from monoprior.cli.common import add_sequence_arguments

    add_sequence_arguments(p, help_text="the sequence the predictions were made for")
    p.add_argument("--pred", required=True, metavar="DIR", help="output folder of monoprior run (with depth/)")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object instead of Markdown")
    p.add_argument("--mesh", default=None, metavar="GT_MESH", help="GT mesh (default: fused from GT depth)")
    p.add_argument("--mesh-samples", type=int, default=200_000, help="points sampled on the predicted mesh (default 200k)")
    p.add_argument("--dataset", default=None, help="benchmark whose published rows to show (scannet, 7scenes, tum, gmu); "
                   "default: guessed from the layout")
    p.add_argument("--no-write", action="store_true", help="do not write DIR/evaluation.{json,md}")


def run(args) -> int:
    from monoprior.evaluation.protocol import evaluate_outputs
    from monoprior.evaluation.tables import results_markdown, write_results

    from monoprior.cli.common import print_result, reader_options

    opts = reader_options(args)
    results = evaluate_outputs(args.sequence, args.pred, format=args.format, reader_options=opts, gt_mesh=args.mesh,
                               mesh_samples=args.mesh_samples, progress=sys.stderr.isatty(),
                               dataset=args.dataset)
    if not args.no_write:
        write_results(args.pred, results, stem="evaluation")
    print_result(results, args.json, results_markdown)
    return 0
