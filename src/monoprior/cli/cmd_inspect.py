"""``monoprior inspect SEQUENCE``: what a posed sequence holds, and (``--check``) whether its poses fit its depth."""

from __future__ import annotations


NAME = "inspect"
HELP = "describe a posed sequence (format, frames, intrinsics, depth, trajectory); --check tests the poses"
DESCRIPTION = (
    "Print the detected format, frame count, resolutions, intrinsics, depth units and valid fraction, "
    "trajectory length and extent. --check reprojects ground-truth depth between nearby frame pairs and "
    "reports the median disagreement for the poses as given, inverted, in OpenGL axes and left-handed, "
    "and says when the poses look inverted, mis-scaled or in the wrong axis convention."
)


def add_arguments(p) -> None:
    from monoprior.cli.common import add_sequence_arguments

    add_sequence_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the report")
    p.add_argument("--check", action="store_true", help="reproject GT depth between frame pairs to test the poses")
    p.add_argument("--pairs", type=int, default=10, help="frame pairs for --check (default 10)")


def run(args) -> int:
    from monoprior.io.inspect import check_poses, format_report, summarize
    from monoprior.cli.common import print_result, reader_options
    from monoprior.io.readers import read_sequence

    seq = read_sequence(args.sequence, format=args.format, **reader_options(args))
    info = summarize(seq)
    if args.check:
        res = check_poses(seq, n_pairs=max(1, args.pairs))
        info["check"] = None if res is None else res.to_dict()
        if res is not None:
            info["reprojection_median_m"] = res.medians_m["as_given"]
            info["reprojection_median_inverted_m"] = res.medians_m["inverted"]
            info["check_verdict"] = res.verdict
            info["check_ok"] = res.ok
    print_result(info, args.json, format_report)
    return 0
