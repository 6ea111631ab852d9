"""``monoprior synth``: write synthetic posed RGB-D sequences (dvmvs layout + normals + mesh)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

from tyro import conf
from tyro.conf import arg

from monoprior.config import ConfigError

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


TREE = True  # the command line is generated from SynthCommand


@dataclass
class MeshRenderOptions:
    """Render a given mesh instead of procedural rooms."""

    mesh: Path | None = None
    """triangle mesh (PLY/OBJ/GLB, vertex colours or UV texture)"""
    poses: Path | None = None
    """camera-to-world poses, one row-major 4x4 per line"""
    K: Annotated[tuple[float, float, float, float] | None, arg(name="K", metavar="FX FY CX CY")] = None
    """intrinsics at --size, integer pixel centres (default: 60 deg horizontal FOV, centred)"""
    stride: int = 1
    """use every N-th pose"""

    def validate(self) -> None:
        if (self.mesh is None) != (self.poses is None):
            raise ConfigError("mesh", "--mesh and --poses go together")
        if self.K is not None and (self.K[0] <= 0 or self.K[1] <= 0):
            raise ConfigError("K", f"focal lengths must be positive, got {self.K[0]:g}, {self.K[1]:g}")
        _at_least_one(self, "stride")


@dataclass
class FromRGBDOptions:
    """Multi-view tuples from single real RGB-D frames (Watson et al., ECCV 2020)."""

    from_rgbd: Annotated[Path | None, arg(metavar="SEQ")] = None
    """posed RGB-D sequence (any layout the readers know): each used frame is lifted to a mesh (no triangles
    across depth edges) and rendered along a short hand-held path; writes OUT/<seq>_<frame>_v<k>/ (dvmvs layout,
    unseen pixels have no depth) and OUT/tuples.txt"""
    every: int = 10
    """use every N-th frame of SEQ"""
    variants: int = 1
    """tuples (paths) per frame"""
    views: int = 8
    """views per tuple, keyframe included"""
    baseline: Annotated[tuple[float, float], arg(metavar="MIN MAX")] = (0.03, 0.20)
    """camera path length range in metres"""
    renderer: Literal["auto", "open3d", "splat"] = "auto"
    """open3d (RaycastingScene, exact), splat (numpy z-buffer), auto: open3d when importable"""

    def validate(self) -> None:
        for key in ("every", "variants"):
            _at_least_one(self, key)
        if self.views < 2:
            raise ConfigError("views", f"must be at least 2, got {self.views}")
        if not 0 < self.baseline[0] <= self.baseline[1]:
            raise ConfigError("baseline", f"needs 0 < MIN <= MAX, got {self.baseline[0]:g} {self.baseline[1]:g}")


@dataclass
class SynthCommand:
    """``monoprior synth``'s options."""

    out: Annotated[Path, arg(metavar="DIR")]
    """output folder (one sub-folder per sequence)"""
    scenes: int = 1
    """number of sequences"""
    frames: int = 300
    """frames per sequence (10 s at 30 fps)"""
    seed: int = 0
    """random seed"""
    size: Annotated[tuple[int, int], arg(metavar="W H")] = (256, 192)
    """image size (also as WxH)"""
    start_index: int = 0
    """index of the first sequence (to extend a set)"""
    fps: float = 30.0
    """video frame rate the poses are spaced for"""
    speed: Annotated[tuple[float, float], arg(metavar="MIN MAX")] = (0.3, 0.5)
    """camera speed range in m/s"""
    room_size: Annotated[tuple[float, float], arg(metavar="MIN MAX")] = (3.0, 7.0)
    """range of the rooms' width and depth in metres (e.g. 9 14: halls whose far walls lie beyond 5 m)"""
    room_height: Annotated[tuple[float, float], arg(metavar="MIN MAX")] = (2.4, 3.1)
    """range of the rooms' height in metres"""
    noise: float = 1.0
    """image noise std in grey levels"""
    blur: float = 0.0
    """Gaussian image blur sigma in pixels"""
    textures: Path | None = None
    """folder of photos (your own, or e.g. DTD texture photos) mixed with the procedural textures"""
    photo_share: Annotated[float, arg(metavar="P")] = 0.3
    """with --textures: share of the textured surfaces (floors, accent walls, doors, furniture) that get a photo,
    drawn per surface from the seed; wall pictures always do"""
    normals: bool = True
    """write normals/"""
    write_mesh: bool = True
    """write mesh.ply (--no-mesh: do not)"""
    mesh_render: conf.OmitArgPrefixes[MeshRenderOptions] = field(default_factory=MeshRenderOptions)
    rgbd: conf.OmitArgPrefixes[FromRGBDOptions] = field(default_factory=FromRGBDOptions)
    threads: int | None = None
    """CPU threads (torch/BLAS); rendering is single-threaded"""
    workers: int = 1
    """sequences rendered in parallel processes"""
    quiet: bool = False
    """no progress bar"""

    def validate(self) -> None:
        for key in ("scenes", "frames", "workers"):
            _at_least_one(self, key)
        w, h = self.size
        if not (8 <= w <= 8192 and 8 <= h <= 8192):
            raise ConfigError("size", f"{w}x{h} out of range (8..8192 per side)")
        if self.fps <= 0:
            raise ConfigError("fps", f"must be positive, got {self.fps:g}")
        for key, low in (("speed", 0.0), ("room_size", 2.0), ("room_height", 2.0)):
            lo, hi = getattr(self, key)
            if not low < lo <= hi:
                raise ConfigError(key, f"needs {low:g} < MIN <= MAX, got {lo:g} {hi:g}")
        for key in ("noise", "blur"):
            if getattr(self, key) < 0:
                raise ConfigError(key, f"must be non-negative, got {getattr(self, key):g}")
        if not 0.0 <= self.photo_share <= 1.0:
            raise ConfigError("photo_share", f"must be in [0, 1], got {self.photo_share:g}")


def _at_least_one(node, key: str) -> None:
    if getattr(node, key) < 1:
        raise ConfigError(key, f"must be at least 1, got {getattr(node, key)}")


RENAMES = {"--no-mesh": ("--no-write-mesh",)}


def _legacy_size(argv: list[str]) -> list[str]:
    """``--size 256x192`` (the older form) -> ``--size 256 192``."""
    out = []
    for i, a in enumerate(argv):
        if i and argv[i - 1] == "--size" and "x" in a.lower():
            out += a.lower().split("x", 1)
        else:
            out.append(a)
    return out


def parse_argv(argv: list[str]) -> SynthCommand:
    from monoprior.cli.tree import check_tree, parse, rewrite

    return parse(SynthCommand, _legacy_size(rewrite(argv, RENAMES, {})), prog="monoprior synth", description=DESCRIPTION,
                 check=check_tree)


def main(argv: list[str]) -> int:
    from tqdm import tqdm

    from monoprior.cli.main import set_threads
    from monoprior.io.errors import InputError
    from monoprior.synthetic import RenderConfig, SceneConfig, SynthConfig, TrajectoryConfig, generate_dataset

    cfg = parse_argv(argv)
    set_threads(cfg.threads)
    w, h = cfg.size
    if cfg.textures is not None:
        from monoprior.synthetic.textures import list_photo_files

        list_photo_files(cfg.textures)  # fail early with a one-line error
    if cfg.out.exists() and not cfg.out.is_dir():
        raise InputError(cfg.out, "output exists and is not a folder")
    if cfg.rgbd.from_rgbd is not None:
        return _run_from_rgbd(cfg, w, h)
    if cfg.mesh_render.mesh is not None:
        return _run_mesh(cfg, w, h)
    scfg = SynthConfig(
        width=w, height=h, frames=cfg.frames,
        scene=SceneConfig(room_size=tuple(cfg.room_size), room_height=tuple(cfg.room_height),
                          photo_dir=str(cfg.textures) if cfg.textures else None, photo_prob=cfg.photo_share),
        trajectory=TrajectoryConfig(fps=cfg.fps, speed=cfg.speed),
        render=RenderConfig(noise_std=cfg.noise, blur_sigma=cfg.blur),
        write_normals=cfg.normals, write_mesh=cfg.write_mesh,
    )
    total = cfg.scenes * cfg.frames
    t0 = time.perf_counter()
    with tqdm(total=total, unit="frame", disable=cfg.quiet, desc="synth") as bar:
        paths = generate_dataset(cfg.out, cfg.scenes, seed=cfg.seed, cfg=scfg, progress=bar.update,
                                 start_index=cfg.start_index, workers=cfg.workers)
    dt = time.perf_counter() - t0
    if not cfg.quiet:
        print(f"wrote {len(paths)} sequence(s), {total} frames at {w}x{h} to {cfg.out} "
              f"in {dt:.1f} s ({total / max(dt, 1e-9):.1f} frames/s)")
    return 0


def _run_mesh(cfg: SynthCommand, w: int, h: int) -> int:
    import math

    import numpy as np
    from tqdm import tqdm

    from monoprior.io.errors import InputError
    from monoprior.synthetic.mesh_render import read_poses_txt, write_mesh_sequence

    m = cfg.mesh_render
    if not m.mesh.is_file():
        raise InputError(m.mesh, "mesh file not found")
    poses = read_poses_txt(m.poses)[:: m.stride][: cfg.frames]
    if m.K is None:
        f = w / (2.0 * math.tan(math.radians(30.0)))
        fx, fy, cx, cy = f, f, (w - 1) / 2.0, (h - 1) / 2.0
    else:
        fx, fy, cx, cy = m.K
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    out = cfg.out / m.mesh.stem
    with tqdm(total=len(poses), unit="frame", disable=cfg.quiet, desc="render mesh") as bar:
        write_mesh_sequence(m.mesh, poses, K, w, h, out, progress=bar.update)
    if not cfg.quiet:
        print(f"wrote {len(poses)} frames of {m.mesh.name} at {w}x{h} to {out}")
    return 0


def _run_from_rgbd(cfg: SynthCommand, w: int, h: int) -> int:
    from tqdm import tqdm

    from monoprior.io.errors import InputError
    from monoprior.io.frame_selection import write_tuple_file
    from monoprior.io.readers import read_sequence
    from monoprior.synthetic.from_rgbd import SingleViewConfig, read_single_view_record, write_tuples_from_frames
    from monoprior.training.data import rgbd_frames_at_size

    r = cfg.rgbd
    seq = read_sequence(r.from_rgbd)
    if not seq.has_depth:
        raise InputError(r.from_rgbd, "the sequence has no depth maps (--from-rgbd needs RGB-D)")
    svc = SingleViewConfig(views=r.views, baseline=r.baseline, renderer=r.renderer)
    idx = range(0, len(seq), r.every)
    t0 = time.perf_counter()
    with tqdm(total=len(idx), unit="frame", disable=cfg.quiet, desc="from-rgbd") as bar:
        recs, counts = write_tuples_from_frames(rgbd_frames_at_size(seq, idx, w, h), cfg.out, svc, cfg.seed,
                                                r.variants, progress=bar.update)
    # the tuple file lists every tuple folder under OUT (earlier runs on other sequences too)
    every = [read_single_view_record(f.parent) for f in sorted(cfg.out.glob("*/single_view.json"))]
    write_tuple_file(cfg.out / "tuples.txt", every)
    if not cfg.quiet:
        print(f"wrote {counts['tuples']} tuple(s) of {r.views} views at {w}x{h} from {counts['frames']} frame(s) of "
              f"{seq.name} to {cfg.out} in {time.perf_counter() - t0:.1f} s ({len(counts['skipped'])} skipped: too "
              f"little valid depth in view); {cfg.out / 'tuples.txt'} lists {len(every)}")
    return 0
