"""Synthetic posed RGB-D sequences: scene + trajectory + renders, in memory or in the dvmvs layout.

Seeding: sequence ``index`` of a run with ``seed`` draws its scene, camera, trajectory and sensor
noise from independent streams ``SeedSequence([seed, index, stream])``, so a sequence does not
depend on how many others are generated, and the same (seed, index, config) gives the same bytes.

Written layout (one folder per sequence, readable by ``monoprior.io.readers.read_sequence``):
``images/<id>.png``, ``depth/<id>.png`` (uint16 mm), ``normals/<id>.npy`` (float16, camera frame,
facing the camera), ``poses.txt``, ``K.txt``, ``mesh.ply`` (the exact scene as triangles, vertex
colours) and ``synth.json`` (what generated it).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from monoprior.io.atomic import atomic_path, write_json_atomic
from monoprior.io.sequence import FrameRecord, PosedSequence
from monoprior.io.writers import write_dvmvs_frame, write_dvmvs_poses

from .render import RenderConfig, RenderOutput, Renderer
from .scene import Scene, SceneConfig, generate_scene
from .trajectory import TrajectoryConfig, make_trajectory

GENERATOR_VERSION = 1
_STREAM_SCENE, _STREAM_CAMERA, _STREAM_TRAJ, _STREAM_NOISE = 0, 1, 2, 3


@dataclass
class SynthConfig:
    width: int = 256
    height: int = 192
    frames: int = 300
    focal_ratio: tuple[float, float] = (0.8, 1.0)  # fx = fy = ratio * width (about 53-64 deg horizontal FOV)
    scene: SceneConfig = field(default_factory=SceneConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    render: RenderConfig = field(default_factory=lambda: RenderConfig(noise_std=1.0))
    write_normals: bool = True
    write_mesh: bool = True
    png_compress_level: int = 1  # zlib level of written PNGs (1: ~3x faster than PIL's default 6)


def _rng(seed: int, index: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), int(stream)]))


def sequence_name(index: int) -> str:
    return f"scene_{index:04d}"


def frame_name(k: int) -> str:
    return f"{k:06d}"


@dataclass
class SyntheticSequence:
    """A generated sequence before rendering: the scene, intrinsics and poses; render frames lazily."""

    name: str
    scene: Scene
    K: np.ndarray  # (3, 3)
    poses: np.ndarray  # (N, 4, 4) world_T_cam
    mode: str
    cfg: SynthConfig
    seed: int
    index: int

    def __post_init__(self):
        self.renderer = Renderer(self.scene, self.cfg.render)

    def __len__(self) -> int:
        return len(self.poses)

    def render(self, k: int) -> RenderOutput:
        noise_rng = _rng(self.seed, self.index, _STREAM_NOISE * 1_000_003 + k)
        return self.renderer.render(self.K, self.poses[k], self.cfg.width, self.cfg.height, rng=noise_rng)

    def frames(self) -> Iterator[RenderOutput]:
        for k in range(len(self)):
            yield self.render(k)

    def meta(self) -> dict:
        return {"generator": "monoprior.synthetic", "version": GENERATOR_VERSION, "seed": int(self.seed),
                "index": int(self.index), "frames": len(self), "width": self.cfg.width, "height": self.cfg.height,
                "trajectory_mode": self.mode, "fps": self.cfg.trajectory.fps,
                "primitives": len(self.scene.primitives), "room_height": round(float(self.scene.height), 6),
                "footprint": [[round(float(v), 6) for v in r] for r in self.scene.footprint],
                "depth_png": "uint16 millimetres, 0 = no surface", "normals": "float16 camera frame, facing the camera",
                **({"photo_dir": str(self.cfg.scene.photo_dir), "photo_share": float(self.cfg.scene.photo_prob)}
                   if self.cfg.scene.photo_dir else {})}


def make_sequence(seed: int, index: int = 0, cfg: SynthConfig | None = None) -> SyntheticSequence:
    """Scene, camera and trajectory of sequence ``index`` of run ``seed`` (nothing rendered yet)."""
    cfg = cfg or SynthConfig()
    if cfg.width < 8 or cfg.height < 8:
        raise ValueError(f"image size {cfg.width}x{cfg.height} is too small")
    cam_rng = _rng(seed, index, _STREAM_CAMERA)
    f = float(cam_rng.uniform(*cfg.focal_ratio)) * cfg.width
    K = np.array([[f, 0.0, (cfg.width - 1) / 2.0], [0.0, f, (cfg.height - 1) / 2.0], [0.0, 0.0, 1.0]])
    for attempt in range(8):
        # a room too crowded for a free camera path is replaced by another (deterministically)
        extra = [] if attempt == 0 else [attempt]
        scene = generate_scene(np.random.default_rng(np.random.SeedSequence([int(seed), int(index), _STREAM_SCENE] + extra)), cfg.scene)
        try:
            poses, mode = make_trajectory(scene, cfg.frames, np.random.default_rng(
                np.random.SeedSequence([int(seed), int(index), _STREAM_TRAJ] + extra)), cfg.trajectory)
            break
        except RuntimeError:
            if attempt == 7:
                raise
    return SyntheticSequence(sequence_name(index), scene, K, poses, mode, cfg, int(seed), int(index))


def write_mesh(path: str | Path, scene: Scene) -> None:
    """The scene's triangle mesh as binary PLY with vertex colours (atomic)."""
    data = scene.to_trimesh().export(file_type="ply")
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(data)


def write_sequence(seq: SyntheticSequence, out_dir: str | Path, progress: Callable[[int], None] | None = None) -> Path:
    """Render and write ``seq`` to ``out_dir`` (dvmvs layout + normals + mesh + synth.json)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ids = [frame_name(k) for k in range(len(seq))]
    for k, fid in enumerate(ids):
        r = seq.render(k)
        write_dvmvs_frame(out, fid, r.image, r.depth, r.normals if seq.cfg.write_normals else None,
                          compress_level=seq.cfg.png_compress_level)
        if progress:
            progress(1)
    write_dvmvs_poses(out, ids, list(seq.poses), seq.K)
    if seq.cfg.write_mesh:
        write_mesh(out / "mesh.ply", seq.scene)
    write_json_atomic(out / "synth.json", seq.meta())
    return out


def _write_one(args) -> str:
    seed, i, cfg, out_dir = args
    seq = make_sequence(seed, i, cfg)
    return str(write_sequence(seq, Path(out_dir) / seq.name))


def generate_dataset(out_dir: str | Path, scenes: int, seed: int = 0, cfg: SynthConfig | None = None,
                     progress: Callable[[int], None] | None = None, start_index: int = 0, workers: int = 1) -> list[Path]:
    """Write ``scenes`` sequences ``out_dir/scene_XXXX`` (indices from ``start_index``).

    ``workers > 1`` renders whole sequences in parallel processes (one thread each); the bytes are
    the same as with one worker. ``progress`` is then called once per finished sequence.
    """
    cfg = cfg or SynthConfig()
    indices = range(start_index, start_index + scenes)
    if workers <= 1 or scenes <= 1:
        paths = []
        for i in indices:
            seq = make_sequence(seed, i, cfg)
            paths.append(write_sequence(seq, Path(out_dir) / seq.name, progress))
        return paths
    import multiprocessing as mp
    import os
    from concurrent.futures import ProcessPoolExecutor

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    jobs = [(seed, i, cfg, str(out_dir)) for i in indices]
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
        paths = []
        for p in ex.map(_write_one, jobs):
            paths.append(Path(p))
            if progress:
                progress(cfg.frames)
    return paths


# ---------------------------------------------------------------------------------------------------------------
# In-memory PosedSequence and the built-in sample

SAMPLE_SEED = 8
SAMPLE_CONFIG = dict(width=160, height=120, frames=40)


def sample_config() -> SynthConfig:
    """Configuration of the built-in sample: 40 frames at 160x120, a walk in a furnished room."""
    return SynthConfig(**SAMPLE_CONFIG, render=RenderConfig(noise_std=1.0),
                       trajectory=TrajectoryConfig(modes=("walk",), mode_probs=(1.0,)))


def to_posed_sequence(seq: SyntheticSequence) -> PosedSequence:
    """Render every frame into memory and wrap them as a :class:`PosedSequence`.

    Depth is exact float32 (not millimetre-quantised as on disk); ``record.extra`` holds the
    frame's ``normals`` (H, W, 3 float32) and ``primitive_ids``.
    """
    root = Path(f"<memory>/{seq.name}")
    images, depths, records = {}, {}, []
    for k in range(len(seq)):
        r = seq.render(k)
        fid = frame_name(k)
        images[fid] = r.image
        depths[fid] = r.depth
        records.append(FrameRecord(frame_id=fid, color_path=root / "images" / f"{fid}.png", world_T_cam=seq.poses[k].copy(),
                                   K_color=seq.K.copy(), color_size=(seq.cfg.width, seq.cfg.height),
                                   depth_path=root / "depth" / f"{fid}.png", depth_size=(seq.cfg.width, seq.cfg.height),
                                   extra={"normals": r.normals, "primitive_ids": r.primitive_ids}))
    return PosedSequence(name=seq.name, root=root, format="synthetic", records=records,
                         notes=[f"synthetic: seed {seq.seed}, index {seq.index}, {seq.mode} trajectory"],
                         load_color=lambda rec: images[rec.frame_id].copy(),
                         load_depth=lambda rec: depths[rec.frame_id].copy(),
                         probe_color=lambda rec: None)  # rendered in memory: every frame is there


def sample_sequence() -> SyntheticSequence:
    """The built-in sample's scene and poses (deterministic), not yet rendered."""
    return make_sequence(SAMPLE_SEED, 0, sample_config())


def sample(out_dir: str | Path | None = None) -> PosedSequence:
    """The tiny built-in sample sequence (40 frames, 160x120), generated in a second or two.

    ``out_dir=None``: returned in memory (exact float32 depth). Otherwise written to ``out_dir`` in
    the dvmvs layout (plus normals, mesh.ply, synth.json) and read back from there.
    """
    seq = sample_sequence()
    if out_dir is None:
        return to_posed_sequence(seq)
    write_sequence(seq, out_dir)
    from monoprior.io.readers import read_sequence

    return read_sequence(out_dir, format="dvmvs")


def hash_tree(root: str | Path) -> str:
    """SHA-256 over the relative paths and bytes of every file under ``root`` (sorted)."""
    h = hashlib.sha256()
    root = Path(root)
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        h.update(str(p.relative_to(root)).encode())
        h.update(b"\0")
        h.update(p.read_bytes())
    return h.hexdigest()


__all__ = ["SynthConfig", "SyntheticSequence", "make_sequence", "write_sequence", "generate_dataset", "sample",
           "sample_sequence", "sample_config", "to_posed_sequence", "write_mesh", "hash_tree"]
