"""``monoprior run SEQUENCE --out DIR``: online depth, prior, TSDF mesh, metrics and an HTML report."""

from __future__ import annotations

import sys

NAME = "run"
HELP = "predict depth online for a posed sequence, fuse a TSDF mesh, write metrics and a report"
DESCRIPTION = (
    "Process a posed RGB(-D) sequence causally, one frame at a time: the DeepVideoMVS keyframe buffer "
    "selects keyframes (or every frame with --frames all) and their earlier source frames, the monocular "
    "prior and the MPF network predict depth, and the depths are fused into a TSDF mesh. Writes "
    "DIR/depth/<frame_id>.png and DIR/prior/<frame_id>.png (uint16 mm at the colour resolution, 0 = none), "
    "DIR/frames.json, DIR/mesh.ply, DIR/report.html and, with GT depth, DIR/metrics.json. "
    "--resume skips frames whose outputs exist and gives the same files as an uninterrupted run."
)


MESH_FROM = ("sweep", "estimator", "both")


def add_arguments(p) -> None:
    from monoprior.cli.common import add_sequence_arguments

    add_sequence_arguments(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--weights", default=None, metavar="W",
                   help="MPF weights: a .safetensors file, a registered name, or 'untrained' (default: the shipped default "
                        "weights for the prior when installed, else an untrained model, with a warning)")
    p.add_argument("--config", default="lite", help="model preset used when no weights are given (default lite); with "
                   "--model geometric, an optional JSON file of GeometricConfig fields")
    p.add_argument("--model", choices=("hybrid", "mpf", "geometric"), default=None,
                   help="hybrid (default, the best measured on the validation sets; README): the plane sweep's matches "
                        "give the metric scale, the MPF network's depth rescaled to them the structure (docs/geometric.md); "
                        "mpf: the MPF network alone; geometric: the training-free plane-sweep ZNCC estimator "
                        "(no weights, docs/geometric.md; its holes are filled from the prior scaled to the matches when --prior "
                        "is given, else from the nearest matches)")
    p.add_argument("--hybrid-mode", choices=("fill", "local", "frame", "blend", "network"), default=None,
                   help="with --model hybrid, how the plane sweep and the network combine (default frame; "
                        "monoprior.model.hybrid.HybridConfig)")
    p.add_argument("--prior", default=None, metavar="P",
                   help="monocular prior: fastdepth, metric3d, depth_anything_v2, learned, precomputed, sensor (the "
                        "capture's own depth maps: LiDAR, Kinect), none (default: that of the shipped default weights; "
                        "fastdepth when only --prior-weights is given; else none)")
    p.add_argument("--sensor-holdout", type=float, nargs="?", const=0.1, default=0.0, metavar="CELL",
                   help="with --prior sensor: withhold a checkerboard of cells (side CELL in normalised image units, "
                        "default 0.1) from the prior and score only those pixels, when the sensor is also the GT")
    p.add_argument("--prior-weights", default=None, metavar="PATH", help="weights file/folder of the prior, or a registered name")
    p.add_argument("--prior-cache", default=None, metavar="DIR", help="cache prior outputs in this folder")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda[:N] (default auto)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--frames", choices=("keyframes", "all"), default="keyframes",
                   help="predict DVMVS keyframes (the test protocol, default) or every frame")
    p.add_argument("--no-fuse", action="store_true", help="do not fuse a mesh")
    p.add_argument("--resume", action="store_true", help="skip frames whose outputs are already written")
    p.add_argument("--voxel-size", type=float, default=None,
                   help="TSDF voxel size in metres (default 0.04, divided by the scene scale of --depth-range)")
    p.add_argument("--max-depth", type=float, default=None,
                   help="TSDF fusion max depth in metres (default 3, divided by the scene scale of --depth-range)")
    p.add_argument("--depth-range", nargs="+", default=["auto"], metavar="R",
                   help="the depths the estimator's planes cover: auto (default: from the prior's depth; as trained, "
                        "25 cm to 5 m, for room-scale scenes), fixed (as trained), or MIN MAX in metres")
    p.add_argument("--eval-range", nargs=2, type=float, default=None, metavar=("MIN", "MAX"),
                   help="GT depths the depth metrics score (default SimpleRecon's 0.5 10, divided by the scene scale of "
                        "--depth-range; labelled in the outputs)")
    p.add_argument("--gt-mesh", default=None, help="GT mesh for the mesh metrics (default: fused from GT depth)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--serial", action="store_true",
                   help="read, and run writing, fusion and metrics, in the main thread around each frame (the reference "
                        "path: the same files; by default reading runs ahead in a thread and the rest follows in another)")
    p.add_argument("--filter", action="store_true",
                   help="depth-consistency filter: also write DIR/depth_filtered/ and fuse the filtered depth "
                        "(with --model geometric: the most accurate meshes measured here, docs/filtering.md)")
    p.add_argument("--fuse-unfiltered", action="store_true", help="with --filter: fuse the unfiltered depth")
    p.add_argument("--mesh-from", choices=MESH_FROM, default=None,
                   help="what the mesh fuses: both, the plane sweep's filtered depth and the estimator's filtered depth in "
                        "its holes (= --fuse-geometric; the hybrid's default, chosen on the validation meshes, README); "
                        "sweep, the plane sweep's filtered depth alone; estimator, the estimator's depth (filtered with "
                        "--filter; the default of --model mpf / geometric). sweep and both imply --filter and write "
                        "DIR/depth_geometric/")
    p.add_argument("--fuse-geometric", action="store_true",
                   help="also run the training-free plane sweep on each tuple (+0.5-0.8x time; the hybrid's own, at no cost), "
                        "write DIR/depth_geometric/, and fuse its filtered depth with the estimator's filling its holes "
                        "(implies --filter; docs/filtering.md)")
    f = p.add_argument_group("depth filter (docs/filtering.md; any of these implies --filter and applies to every filtered depth)")
    f.add_argument("--filter-rel", type=float, default=None, metavar="R",
                   help="relative depth difference for a neighbour to agree (default 0.05; the plane sweep's 0.1)")
    f.add_argument("--filter-views", type=int, default=None, metavar="K", help="agreeing neighbours needed (default 3; the plane sweep's 2)")
    f.add_argument("--filter-window", type=int, default=None, metavar="W", help="neighbours before and after (default 3; the plane sweep's 2)")
    f.add_argument("--filter-photometric", type=float, default=None, metavar="ZNCC",
                   help="also require the neighbour's image, warped by the depth, to match (windowed ZNCC >= this, "
                        "e.g. 0.5): drops depth that no texture confirms (off by default)")
    f.add_argument("--filter-min-texture", type=float, default=None, metavar="STD",
                   help="with --filter-photometric: least grey-level std (0-1) of a patch that can confirm (default 0.02)")
    p.add_argument("--cost-volume-metrics", action="store_true",
                   help="also score the network's cost volumes against GT depth (paper Table 7: Rank Percentile, "
                        "Depth Margin, Quadfit MAE before and after the Fusion Network)")
    from monoprior.cli.cmd_adapt import add_adapt_options

    add_adapt_options(p, with_switch=True)


def filter_config_from_args(args) -> dict | None:
    """The filter fields the --filter-* options set (replacing those of each estimator's defaults), or None."""
    given = {k: v for k, v in (("rel_threshold", args.filter_rel), ("min_views", args.filter_views),
                               ("window", args.filter_window), ("photometric_threshold", args.filter_photometric),
                               ("min_texture", args.filter_min_texture)) if v is not None}
    return given or None


def config_from_args(args):
    from monoprior.pipeline import RunConfig

    from monoprior.cli.common import reader_options

    opts = reader_options(args)
    max_frames = opts.pop("max_frames", None)
    filter_config = filter_config_from_args(args)
    model_config = args.config
    model = args.model or "hybrid"
    mesh_from = args.mesh_from or ("both" if args.fuse_geometric or (model == "hybrid" and not args.no_fuse) else "estimator")
    if args.fuse_geometric and mesh_from != "both":
        from monoprior.io.errors import InputError

        raise InputError(None, f"--fuse-geometric is --mesh-from both, not --mesh-from {mesh_from}")
    if args.hybrid_mode is not None:
        if model != "hybrid":
            from monoprior.io.errors import InputError

            raise InputError(None, "--hybrid-mode needs --model hybrid")
        from monoprior.model.hybrid import HybridConfig

        model_config = HybridConfig(mode=args.hybrid_mode)
    return RunConfig(sequence=args.sequence, out=args.out, format=args.format, reader_options=opts,
                     weights=args.weights, model_config=model_config, model=model, prior=args.prior, prior_weights=args.prior_weights,
                     prior_cache=args.prior_cache, sensor_holdout=getattr(args, "sensor_holdout", 0.0), device=args.device, threads=args.threads, frames=args.frames,
                     fuse=not args.no_fuse, resume=args.resume, max_frames=max_frames, voxel_size=args.voxel_size,
                     depth_range=" ".join(args.depth_range), eval_range=tuple(args.eval_range) if args.eval_range else None,
                     fusion_max_depth=args.max_depth, gt_mesh=args.gt_mesh, progress=not args.no_progress,
                     serial=args.serial,
                     filter=args.filter or filter_config is not None, fuse_unfiltered=args.fuse_unfiltered, filter_config=filter_config,
                     cost_volume_metrics=args.cost_volume_metrics, fuse_geometric=mesh_from in ("sweep", "both"),
                     geometric_mesh_only=mesh_from == "sweep")


ADAPT_DIR = "adapt"  # OUT/adapt/: the adapted weights and their card (run --adapt)


def adapt_then_configure(cfg, args):
    """``run --adapt``: adapt the run's weights to its sequence into OUT/adapt/ (reused or continued
    with --resume), then the run's config with the adapted weights, their prior and the figures."""
    import dataclasses
    from pathlib import Path

    from monoprior.cli.cmd_adapt import adapt_config_from_args, run_adaptation, summary_line

    acfg = adapt_config_from_args(args)
    out = Path(cfg.out) / ADAPT_DIR
    card = run_adaptation(cfg, acfg, out, resume=cfg.resume, progress=cfg.progress)
    print(f"monoprior run: adaptation: {summary_line(card)}", file=sys.stderr)
    keep = ("base", "steps", "chosen_step", "stop_reason", "seconds", "budget_s", "seconds_preparing", "seconds_per_step",
            "resumed_from_step", "keyframes", "tuples", "stride", "training_tuples", "held_out_tuples", "pseudo_labels",
            "losses_before", "losses_after", "held_out_pseudo_l1_before", "held_out_pseudo_l1_after", "sha256", "reused")
    figures = {"ran": True, "weights": str(out / card["weights_file"]), **{k: card.get(k) for k in keep}}
    return dataclasses.replace(cfg, weights=str(out / card["weights_file"]), prior=card["prior_name"],
                               prior_weights=card["prior_weights"], adaptation=figures)


def run(args) -> int:
    from monoprior.cli.main import set_threads
    from monoprior.pipeline import run_job
    from monoprior.io.errors import InputError

    set_threads(args.threads)
    try:
        cfg = config_from_args(args)
    except ValueError as e:
        raise InputError(None, str(e)) from None
    if args.adapt:
        cfg = adapt_then_configure(cfg, args)
    summary = run_job(cfg)
    if summary.note:
        print(f"monoprior run: {summary.note}")
    print(f"monoprior run: {summary.line()}")
    sys.stdout.flush()
    return 0
