"""Synthetic indoor sequences: procedural rooms, analytic ray casting, hand-held trajectories.

* :func:`generate_scene` (``scene.py``): seeded rooms (box / L-shaped, doors and openings) with
  furniture-like primitives and procedural or photo textures.
* :class:`Renderer` (``render.py``): exact depth, normals (camera frame, facing the camera),
  primitive ids, texture coordinates and a Lambertian image; integer pixel centres.
* :func:`make_trajectory` (``trajectory.py``): walks, orbits and pans at scanning speed.
* :func:`make_sequence`, :func:`write_sequence`, :func:`generate_dataset` (``generate.py``): the
  ``monoprior synth`` back end; :func:`sample` is the tiny built-in sample.
* :func:`render_mesh` (``mesh_render.py``): ray casting of any triangle mesh (Open3D, optional).
"""

from .generate import (
    SynthConfig,
    SyntheticSequence,
    generate_dataset,
    hash_tree,
    make_sequence,
    sample,
    sample_config,
    sample_sequence,
    to_posed_sequence,
    write_mesh,
    write_sequence,
)
from .mesh_render import MeshRenderer, read_poses_txt, render_mesh, write_mesh_sequence
from .render import RenderConfig, Renderer, RenderOutput, camera_ray_grid
from .scene import Material, PointLight, Scene, SceneConfig, generate_scene
from .textures import KINDS as TEXTURE_KINDS
from .textures import list_photo_files, load_photo_texture, load_photo_textures, make_texture
from .trajectory import TrajectoryConfig, look_rotation, make_trajectory

__all__ = [n for n in dir() if not n.startswith("_")]
