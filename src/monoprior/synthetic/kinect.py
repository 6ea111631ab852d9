"""A two-camera RGB-D sensor rendered like the real Kinect of 7-Scenes: colour from the RGB camera
(f 525), depth (uint16 mm) and poses from the depth camera (f 585) 2.6 cm beside it, related by the
published depth-to-RGB calibration; for checks of depth registration (docs/formats.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_7scenes_two_camera(seq_dir: str | Path, n: int = 6, step: int = 6, seed: int = 3):
    """Write ``n`` frames (every ``step``-th of a seeded hand-held room sequence) in the 7-Scenes layout;
    returns ``(world_T_color poses, the colour camera's exact depth maps)`` frame by frame."""
    from monoprior.io.images import write_color, write_depth_png
    from monoprior.io.readers.sevenscenes import COLOR_K, DEPTH_K, KINECT_COLOR_T_DEPTH

    from .generate import SynthConfig, make_sequence
    from .render import RenderConfig

    syn = make_sequence(seed, 0, SynthConfig(width=640, height=480, frames=n * step, render=RenderConfig(noise_std=0.0)))
    seq_dir = Path(seq_dir)
    seq_dir.mkdir(parents=True, exist_ok=True)
    color_poses, color_depths = [], []
    for i in range(n):
        world_T_depth = syn.poses[i * step]
        world_T_color = world_T_depth @ np.linalg.inv(KINECT_COLOR_T_DEPTH)
        col = syn.renderer.render(COLOR_K, world_T_color, 640, 480)
        dep = syn.renderer.render(DEPTH_K, world_T_depth, 640, 480)
        write_color(seq_dir / f"frame-{i:06d}.color.png", col.image)
        write_depth_png(seq_dir / f"frame-{i:06d}.depth.png", dep.depth)
        np.savetxt(seq_dir / f"frame-{i:06d}.pose.txt", world_T_depth)
        color_poses.append(world_T_color)
        color_depths.append(col.depth)
    return color_poses, color_depths


__all__ = ["write_7scenes_two_camera"]
