"""``monoprior synth``: write synthetic posed RGB-D sequences (dvmvs layout + normals + mesh)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from monoprior.cli.common import positive_int as _positive

NAME = "synth"
HELP = "generate synthetic indoor sequences (exact depth, normals, poses, meshes)"
DESCRIPTION = (
    "Procedural rooms rendered by analytic ray casting along hand-held-like trajectories. Each "
    "sequence is written to OUT/scene_XXXX in the dvmvs layout (images/, depth/ in mm, poses.txt, "
    "K.txt) plus normals/<id>.npy (float16, camera frame, facing the camera), mesh.ply and synth.json. "
    "The same --seed gives the same bytes. With --mesh and --poses, a given triangle mesh (e.g. a "
    "scanned room) is ray cast along the poses instead and written the same way to OUT/<mesh name>. "
    "With --from-rgbd, real RGB-D frames become multi-view tuples (one mesh per frame, rendered along "
    "a short hand-held path) in OUT/<seq>_<frame>_v<k>, listed in OUT/tuples.txt."
)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, e.g. 256x192 (got {text!r})") from None
    if not (8 <= w <= 8192 and 8 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"size {w}x{h} out of range (8..8192 per side)")
    return w, h


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, type=Path, help="output folder (one sub-folder per sequence)")
    p.add_argument("--scenes", type=_positive, default=1, help="number of sequences (default 1)")
    p.add_argument("--frames", type=_positive, default=300, help="frames per sequence (default 300, 10 s at 30 fps)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--size", type=_size, default=(256, 192), metavar="WxH", help="image size (default 256x192)")
    p.add_argument("--start-index", type=int, default=0, help="index of the first sequence (to extend a set)")
    p.add_argument("--fps", type=float, default=30.0, help="video frame rate the poses are spaced for (default 30)")
    p.add_argument("--speed", type=float, nargs=2, default=(0.3, 0.5), metavar=("MIN", "MAX"),
                   help="camera speed range in m/s (default 0.3 0.5)")
    p.add_argument("--noise", type=float, default=1.0, help="image noise std in grey levels (default 1)")
    p.add_argument("--blur", type=float, default=0.0, help="Gaussian image blur sigma in pixels (default 0)")
    p.add_argument("--textures", type=Path, default=None,
                   help="folder of photos (your own, or e.g. DTD texture photos) mixed with the procedural textures")
    p.add_argument("--photo-share", type=float, default=0.3, metavar="P",
                   help="with --textures: share of the textured surfaces (floors, accent walls, doors, furniture) "
                        "that get a photo, drawn per surface from the seed; wall pictures always do (default 0.3)")
    p.add_argument("--no-normals", action="store_true", help="do not write normals/")
    p.add_argument("--no-mesh", action="store_true", help="do not write mesh.ply")
    g = p.add_argument_group("render a given mesh instead of procedural rooms")
    g.add_argument("--mesh", type=Path, default=None, help="triangle mesh (PLY/OBJ/GLB, vertex colours or UV texture)")
    g.add_argument("--poses", type=Path, default=None, help="camera-to-world poses, one row-major 4x4 per line")
    g.add_argument("--K", type=float, nargs=4, default=None, metavar=("FX", "FY", "CX", "CY"),
                   help="intrinsics at --size, integer pixel centres (default: 60 deg horizontal FOV, centred)")
    g.add_argument("--stride", type=_positive, default=1, help="use every N-th pose (default 1)")
    g = p.add_argument_group("multi-view tuples from single real RGB-D frames (Watson et al., ECCV 2020)")
    g.add_argument("--from-rgbd", type=Path, default=None, metavar="SEQ",
                   help="posed RGB-D sequence (any layout the readers know): each used frame is lifted to a mesh "
                        "(no triangles across depth edges) and rendered along a short hand-held path; writes "
                        "OUT/<seq>_<frame>_v<k>/ (dvmvs layout, unseen pixels have no depth) and OUT/tuples.txt")
    g.add_argument("--every", type=_positive, default=10, help="use every N-th frame of SEQ (default 10)")
    g.add_argument("--variants", type=_positive, default=1, help="tuples (paths) per frame (default 1)")
    g.add_argument("--views", type=_positive, default=8, help="views per tuple, keyframe included (default 8)")
    g.add_argument("--baseline", type=float, nargs=2, default=(0.03, 0.20), metavar=("MIN", "MAX"),
                   help="camera path length range in metres (default 0.03 0.20)")
    g.add_argument("--renderer", choices=("auto", "open3d", "splat"), default="auto",
                   help="open3d (RaycastingScene, exact), splat (numpy z-buffer), auto: open3d when importable")
    p.add_argument("--threads", type=int, default=None, help="CPU threads (torch/BLAS); rendering is single-threaded")
    p.add_argument("--workers", type=_positive, default=1, help="sequences rendered in parallel processes (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from monoprior.cli.main import set_threads
    from monoprior.io.errors import InputError
    from monoprior.synthetic import RenderConfig, SceneConfig, SynthConfig, TrajectoryConfig, generate_dataset

    set_threads(args.threads)
    w, h = args.size
    if args.fps <= 0:
        raise InputError(None, f"--fps must be positive (got {args.fps})")
    lo, hi = args.speed
    if not (0 < lo <= hi):
        raise InputError(None, f"--speed needs 0 < MIN <= MAX (got {lo} {hi})")
    if args.noise < 0 or args.blur < 0:
        raise InputError(None, "--noise and --blur must be non-negative")
    if args.textures is not None:
        from monoprior.synthetic.textures import list_photo_files

        list_photo_files(args.textures)  # fail early with a one-line error
    if not 0.0 <= args.photo_share <= 1.0:
        raise InputError(None, f"--photo-share must be in [0, 1] (got {args.photo_share})")
    if args.out.exists() and not args.out.is_dir():
        raise InputError(args.out, "output exists and is not a folder")
    if args.from_rgbd is not None:
        return _run_from_rgbd(args, w, h)
    if args.mesh is not None or args.poses is not None:
        return _run_mesh(args, w, h)
    cfg = SynthConfig(
        width=w, height=h, frames=args.frames,
        scene=SceneConfig(photo_dir=str(args.textures) if args.textures else None, photo_prob=args.photo_share),
        trajectory=TrajectoryConfig(fps=args.fps, speed=(lo, hi)),
        render=RenderConfig(noise_std=args.noise, blur_sigma=args.blur),
        write_normals=not args.no_normals, write_mesh=not args.no_mesh,
    )
    total = args.scenes * args.frames
    t0 = time.perf_counter()
    with tqdm(total=total, unit="frame", disable=args.quiet, desc="synth") as bar:
        paths = generate_dataset(args.out, args.scenes, seed=args.seed, cfg=cfg, progress=bar.update,
                                 start_index=args.start_index, workers=args.workers)
    dt = time.perf_counter() - t0
    if not args.quiet:
        print(f"wrote {len(paths)} sequence(s), {total} frames at {w}x{h} to {args.out} "
              f"in {dt:.1f} s ({total / max(dt, 1e-9):.1f} frames/s)")
    return 0


def _run_mesh(args, w: int, h: int) -> int:
    import math

    import numpy as np
    from tqdm import tqdm

    from monoprior.io.errors import InputError
    from monoprior.synthetic.mesh_render import read_poses_txt, write_mesh_sequence

    if args.mesh is None or args.poses is None:
        raise InputError(None, "--mesh and --poses go together")
    if not args.mesh.is_file():
        raise InputError(args.mesh, "mesh file not found")
    poses = read_poses_txt(args.poses)[:: args.stride][: args.frames]
    if args.K is None:
        f = w / (2.0 * math.tan(math.radians(30.0)))
        fx, fy, cx, cy = f, f, (w - 1) / 2.0, (h - 1) / 2.0
    else:
        fx, fy, cx, cy = args.K
        if fx <= 0 or fy <= 0:
            raise InputError(None, f"--K focal lengths must be positive (got {fx}, {fy})")
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    out = args.out / args.mesh.stem
    with tqdm(total=len(poses), unit="frame", disable=args.quiet, desc="render mesh") as bar:
        write_mesh_sequence(args.mesh, poses, K, w, h, out, progress=bar.update)
    if not args.quiet:
        print(f"wrote {len(poses)} frames of {args.mesh.name} at {w}x{h} to {out}")
    return 0


def _run_from_rgbd(args, w: int, h: int) -> int:
    from tqdm import tqdm

    from monoprior.io.errors import InputError
    from monoprior.io.frame_selection import write_tuple_file
    from monoprior.io.readers import read_sequence
    from monoprior.synthetic.from_rgbd import SingleViewConfig, read_single_view_record, write_tuples_from_frames
    from monoprior.training.data import rgbd_frames_at_size

    lo, hi = args.baseline
    if not (0 < lo <= hi):
        raise InputError(None, f"--baseline needs 0 < MIN <= MAX (got {lo} {hi})")
    if args.views < 2:
        raise InputError(None, f"--views must be at least 2 (got {args.views})")
    seq = read_sequence(args.from_rgbd)
    if not seq.has_depth:
        raise InputError(args.from_rgbd, "the sequence has no depth maps (--from-rgbd needs RGB-D)")
    cfg = SingleViewConfig(views=args.views, baseline=(lo, hi), renderer=args.renderer)
    idx = range(0, len(seq), args.every)
    t0 = time.perf_counter()
    with tqdm(total=len(idx), unit="frame", disable=args.quiet, desc="from-rgbd") as bar:
        recs, counts = write_tuples_from_frames(rgbd_frames_at_size(seq, idx, w, h), args.out, cfg, args.seed,
                                                args.variants, progress=bar.update)
    # the tuple file lists every tuple folder under OUT (earlier runs on other sequences too)
    every = [read_single_view_record(f.parent) for f in sorted(args.out.glob("*/single_view.json"))]
    write_tuple_file(args.out / "tuples.txt", every)
    if not args.quiet:
        print(f"wrote {counts['tuples']} tuple(s) of {args.views} views at {w}x{h} from {counts['frames']} frame(s) of "
              f"{seq.name} to {args.out} in {time.perf_counter() - t0:.1f} s ({len(counts['skipped'])} skipped: too "
              f"little valid depth in view); {args.out / 'tuples.txt'} lists {len(every)}")
    return 0
