"""``monoprior inspect SEQUENCE``: what a posed sequence holds, and (``--check``) whether its poses fit its depth."""

from __future__ import annotations

import json
import sys

NAME = "inspect"
HELP = "describe a posed sequence (format, frames, intrinsics, depth, trajectory); --check tests the poses"
DESCRIPTION = (
    "Print the detected format, frame count, resolutions, intrinsics, depth units and valid fraction, "
    "trajectory length and extent. --check reprojects ground-truth depth between nearby frame pairs and "
    "reports the median disagreement for the poses as given, inverted, in OpenGL axes and left-handed, "
    "and says when the poses look inverted, mis-scaled or in the wrong axis convention."
)


def add_arguments(p) -> None:
    from monoprior.io.readers import FORMATS

    p.add_argument("sequence", metavar="SEQUENCE", help="sequence folder or manifest / transforms.json file")
    p.add_argument("--format", choices=FORMATS, default=None, help="layout (default: auto-detect)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the report")
    p.add_argument("--check", action="store_true", help="reproject GT depth between frame pairs to test the poses")
    p.add_argument("--pairs", type=int, default=10, help="frame pairs for --check (default 10)")
    p.add_argument("--sequence", dest="subsequence", default=None, help="sequence/scan to read from a multi-sequence root")
    p.add_argument("--K", default=None, help="colour intrinsics 'fx,fy,cx,cy' (integer pixel centres), overriding the layout's")
    p.add_argument("--camera", default=None, help="TUM camera: fr1, fr2 or fr3")
    p.add_argument("--scale", type=float, default=None, help="multiply translations by this (COLMAP / nerfstudio units -> metres)")
    p.add_argument("--depth-scale", type=float, default=None, help="raw depth value / this = metres")
    p.add_argument("--tolerance", type=float, default=None, help="TUM timestamp association tolerance in seconds")
    p.add_argument("--stride", type=int, default=None, help="keep every k-th frame")
    p.add_argument("--max-frames", type=int, default=None, help="keep at most this many frames")
    p.add_argument("--trajectory", default=None, help="Redwood .log / GMU .mat pose file")
    p.add_argument("--images", default=None, help="COLMAP image folder")


def _options(args) -> dict:
    from monoprior.io.errors import InputError

    opts = {"sequence": args.subsequence, "camera": args.camera, "scale": args.scale, "depth_scale": args.depth_scale,
            "tolerance": args.tolerance, "stride": args.stride, "max_frames": args.max_frames,
            "trajectory": args.trajectory, "images": args.images}
    if args.K:
        try:
            fx, fy, cx, cy = (float(v) for v in args.K.replace(" ", ",").strip(",").split(","))
        except ValueError:
            raise InputError(None, f"--K must be 'fx,fy,cx,cy', got {args.K!r}") from None
        opts.update(fx=fx, fy=fy, cx=cx, cy=cy)
    return {k: v for k, v in opts.items() if v is not None}


def _finite(obj):
    """JSON-safe copy: NaN/inf -> None, numpy scalars -> Python numbers, tuples -> lists."""
    import math

    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def run(args) -> int:
    from monoprior.io.inspect import check_poses, format_report, summarize
    from monoprior.io.readers import read_sequence

    seq = read_sequence(args.sequence, format=args.format, **_options(args))
    info = summarize(seq)
    if args.check:
        res = check_poses(seq, n_pairs=max(1, args.pairs))
        info["check"] = None if res is None else res.to_dict()
        if res is not None:
            info["reprojection_median_m"] = res.medians_m["as_given"]
            info["reprojection_median_inverted_m"] = res.medians_m["inverted"]
            info["check_verdict"] = res.verdict
            info["check_ok"] = res.ok
    if args.json:
        print(json.dumps(_finite(info), allow_nan=False))
    else:
        print(format_report(info))
    sys.stdout.flush()
    return 0
