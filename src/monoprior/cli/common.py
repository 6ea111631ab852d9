"""Argument helpers shared by the sub-commands (one definition of the reader options)."""

from __future__ import annotations

import argparse


def positive_int(text: str) -> int:
    """argparse type: a whole number >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1 (got {v})")
    return v


def add_sequence_arguments(p: argparse.ArgumentParser, help_text: str = "sequence folder or manifest / transforms.json file") -> None:
    """The SEQUENCE positional and every reader option (--format, --K, --scale, ...)."""
    from monoprior.io.readers import FORMATS

    p.add_argument("sequence", metavar="SEQUENCE", help=help_text)
    g = p.add_argument_group("reading the sequence")
    g.add_argument("--format", choices=FORMATS, default=None, help="input layout (default: auto-detect)")
    g.add_argument("--sequence", dest="subsequence", default=None, help="sequence/scan to read from a multi-sequence root")
    g.add_argument("--K", default=None, help="colour intrinsics 'fx,fy,cx,cy' (integer pixel centres), overriding the layout's")
    g.add_argument("--camera", default=None, help="TUM camera: fr1, fr2 or fr3")
    g.add_argument("--scale", type=float, default=None, help="multiply translations by this (COLMAP / nerfstudio units -> metres)")
    g.add_argument("--depth-scale", type=float, default=None, help="raw depth value / this = metres")
    g.add_argument("--tolerance", type=float, default=None, help="TUM timestamp association tolerance in seconds")
    g.add_argument("--stride", type=positive_int, default=None, help="keep every k-th frame")
    g.add_argument("--start", type=int, default=None, metavar="N", help="skip the first N valid frames (before --stride)")
    g.add_argument("--max-frames", type=positive_int, default=None, help="keep at most this many frames")
    g.add_argument("--trajectory", default=None, help="Redwood .log / GMU .mat pose file")
    g.add_argument("--images", default=None, help="COLMAP image folder")
    g.add_argument("--no-undistort", action="store_true",
                   help="keep the images' lens distortion (TUM fr1/fr2, COLMAP RADIAL/OPENCV...; undistorted by default)")
    g.add_argument("--no-register-depth", action="store_true",
                   help="keep depth in its own camera where it differs from the colour camera (7-Scenes; registered by default)")
    g.add_argument("--min-confidence", type=int, choices=(0, 1, 2), default=None,
                   help="Record3D / Stray Scanner: drop LiDAR depth whose ARKit confidence is below this (default 2; 0 keeps all)")
    g.add_argument("--allow-outside", action="store_true",
                   help="let file lists (manifest, TUM, COLMAP, nerfstudio...) point outside the sequence folder")


def reader_options(args) -> dict:
    """``read_sequence`` keyword options from :func:`add_sequence_arguments`'s arguments."""
    from monoprior.io.errors import InputError

    opts = {"sequence": args.subsequence, "camera": args.camera, "scale": args.scale, "depth_scale": args.depth_scale,
            "tolerance": args.tolerance, "stride": args.stride, "start": args.start, "max_frames": args.max_frames,
            "trajectory": args.trajectory, "images": args.images, "allow_outside": args.allow_outside or None,
            "undistort": False if getattr(args, "no_undistort", False) else None,
            "register_depth": False if getattr(args, "no_register_depth", False) else None,
            "min_confidence": getattr(args, "min_confidence", None)}
    if args.K:
        try:
            fx, fy, cx, cy = (float(v) for v in args.K.replace(" ", ",").strip(",").split(","))
        except ValueError:
            raise InputError(None, f"--K must be 'fx,fy,cx,cy', got {args.K!r}") from None
        opts.update(fx=fx, fy=fy, cx=cx, cy=cy)
    return {k: v for k, v in opts.items() if v is not None}


def print_result(obj, as_json: bool, render) -> None:
    """Print ``obj`` as one JSON object (NaN -> null) or as ``render(obj)`` text, then flush."""
    import json
    import sys

    from monoprior.io.atomic import finite_json

    print(json.dumps(finite_json(obj), allow_nan=False) if as_json else render(obj))
    sys.stdout.flush()
