"""Synthetic generator: exact geometry, determinism, trajectories, the dvmvs output and the sample."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from monoprior.geometry import K_33_to_44, backproject, invert_intrinsics, normals_from_points
from monoprior.synthetic import (
    RenderConfig,
    Renderer,
    SceneConfig,
    SynthConfig,
    generate_scene,
    hash_tree,
    make_sequence,
    make_texture,
    sample,
    sample_sequence,
    write_sequence,
)
from monoprior.synthetic.generate import SAMPLE_SEED
from monoprior.synthetic.primitives import Box, Cylinder, Rect, Sphere
from monoprior.synthetic.textures import KINDS, load_photo_textures
from monoprior.synthetic.trajectory import look_rotation
from test_system_deps import need_open3d

SMALL = dict(width=64, height=48)


def _world_points(depth_hw, K, T):
    """Back-project with the geometry module (float64) and move to the world frame."""
    d = torch.from_numpy(np.nan_to_num(depth_hw).astype(np.float64))[None, None]
    invK = invert_intrinsics(K_33_to_44(torch.from_numpy(K)[None]))
    P = backproject(d, invK)[0].reshape(3, -1).numpy()
    return (T[:3, :3] @ P + T[:3, 3:4]).T


@pytest.fixture(scope="module")
def sample_seq():
    return sample_sequence()


@pytest.fixture(scope="module")
def sample_frames(sample_seq):
    return [sample_seq.render(k) for k in range(0, len(sample_seq), 4)], list(range(0, len(sample_seq), 4))


def test_depth_backprojects_onto_analytic_surfaces(sample_seq, sample_frames):
    frames, idx = sample_frames
    errs = []
    for r, k in zip(frames, idx):
        assert np.isfinite(r.depth).all()  # closed room: every ray hits something
        pts = _world_points(r.depth, sample_seq.K, sample_seq.poses[k])
        errs.append(sample_seq.scene.primitive_at(pts, r.primitive_ids.reshape(-1)))
    e = np.concatenate(errs)
    assert np.nanmax(e) < 1e-3, f"max distance to the hit surface {np.nanmax(e) * 1000:.3f} mm"
    assert np.nanmedian(e) < 1e-4


def test_nearest_surface_is_the_hit_one_for_random_scenes():
    # independent of primitive ids: back-projected points lie on *some* surface of the scene
    for seed in (11, 12):
        seq = make_sequence(seed, 0, SynthConfig(frames=4, **SMALL))
        r = seq.render(2)
        pts = _world_points(r.depth, seq.K, seq.poses[2])
        assert seq.scene.distance_to_surfaces(pts).max() < 1e-3


def test_normals_match_analytic_and_face_camera(sample_seq, sample_frames):
    frames, idx = sample_frames
    scene = sample_seq.scene
    checked = {"rect": 0, "sphere": 0, "box": 0, "cylinder": 0}
    for r, k in zip(frames, idx):
        T = sample_seq.poses[k]
        R = T[:3, :3]
        n = r.normals.reshape(-1, 3).astype(np.float64)
        ids = r.primitive_ids.reshape(-1)
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-4)
        uu, vv = np.meshgrid(np.arange(SAMPLE_W), np.arange(SAMPLE_H))
        rays = np.linalg.inv(sample_seq.K) @ np.stack([uu, vv, np.ones_like(uu)]).reshape(3, -1)
        assert ((n * rays.T).sum(1) <= 1e-6).all()  # facing the camera
        pts = _world_points(r.depth, sample_seq.K, T)
        for i in np.unique(ids):
            p = scene.primitives[i]
            m = ids == i
            if isinstance(p, Rect):
                expect = np.broadcast_to(p.normal, (m.sum(), 3))
            elif isinstance(p, Sphere):
                expect = (pts[m] - p.centre) / p.radius
            elif isinstance(p, Cylinder):
                q = pts[m] - [p.cx, p.cy, 0]
                on_side = np.abs(np.hypot(q[:, 0], q[:, 1]) - p.radius) < 1e-4
                expect = np.where(on_side[:, None], np.c_[q[:, :2] / p.radius, np.zeros(len(q))], [0, 0, 1.0])
            elif isinstance(p, Box):
                loc = (pts[m] - p.centre) @ p.R
                ax = np.argmax(np.abs(loc) / p.half, 1)
                expect = p.R[:, ax].T * np.sign(loc[np.arange(len(ax)), ax])[:, None]
            else:  # pragma: no cover
                continue
            expect = expect / np.linalg.norm(expect, axis=1, keepdims=True)
            expect_cam = expect @ R  # R^T n
            cos = np.abs((expect_cam * n[m]).sum(1))  # sign is the facing convention, checked above
            assert cos.min() > 1 - 1e-5, f"{p.kind} normals off by {math.degrees(math.acos(cos.min())):.3f} deg"
            checked[p.kind] += int(m.sum())
    assert checked["rect"] > 0 and checked["box"] > 0


def test_normals_agree_with_depth_gradients(sample_seq, sample_frames):
    """Rendered normals vs normals derived from the rendered depth by the geometry module."""
    frames, idx = sample_frames
    invK = invert_intrinsics(K_33_to_44(torch.from_numpy(sample_seq.K)[None]))
    angles = []
    for r, k in zip(frames, idx):
        d = torch.from_numpy(r.depth.astype(np.float64))[None, None]
        nd = normals_from_points(d, invK)[0].permute(1, 2, 0).numpy()
        ids = r.primitive_ids
        same = np.ones_like(ids, dtype=bool)  # 3x3 neighbourhood on one primitive
        for dv in (-1, 0, 1):
            for du in (-1, 0, 1):
                same &= np.roll(np.roll(ids, dv, 0), du, 1) == ids
        same[[0, -1], :] = False
        same[:, [0, -1]] = False
        cos = (nd[same] * r.normals[same]).sum(-1)
        angles.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    a = np.concatenate(angles)
    assert np.median(a) < 0.5, np.median(a)


SAMPLE_W, SAMPLE_H = 160, 120


def test_same_seed_same_bytes_different_seed_different_scene(tmp_path):
    cfg = SynthConfig(frames=6, **SMALL)
    paths = []
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        paths.append(write_sequence(make_sequence(seed, 0, cfg), tmp_path / name))
    ha, hb, hc = (hash_tree(p) for p in paths)
    assert ha == hb
    assert ha != hc
    s5, s6 = generate_scene(np.random.default_rng(5)), generate_scene(np.random.default_rng(6))
    assert len(s5.primitives) != len(s6.primitives) or not np.allclose(s5.bounds(), s6.bounds())
    # sequence index changes the scene too, and one sequence does not depend on the others
    a0, a1 = make_sequence(5, 0, cfg), make_sequence(5, 1, cfg)
    assert not np.allclose(a0.poses, a1.poses)
    assert np.array_equal(make_sequence(5, 1, cfg).poses, a1.poses)


def test_scene_variety_and_room_shapes():
    kinds, shapes, tex = set(), set(), set()
    for seed in range(12):
        s = generate_scene(np.random.default_rng(seed))
        kinds |= {p.kind for p in s.primitives}
        shapes.add(len(s.footprint))
        tex |= {m.kind for m in s.materials}
    assert kinds == {"rect", "box", "cylinder", "sphere"}
    assert shapes == {1, 2}  # box rooms and L-shapes
    assert {"plain", "checkers", "wood", "fabric", "noise", "stripes"} <= tex


@pytest.mark.parametrize("kind", KINDS)
def test_textures_tile_seamlessly_and_are_seeded(kind):
    t = make_texture(kind, np.random.default_rng(3), 64)
    assert t.shape == (64, 64, 3) and t.dtype == np.float32 and 0 <= t.min() and t.max() <= 1
    assert np.array_equal(t, make_texture(kind, np.random.default_rng(3), 64))
    # the step across the wrap-around is no larger than the largest step inside the tile
    for a in (t, t.transpose(1, 0, 2)):
        seam = np.abs(a[:, 0] - a[:, -1]).mean()
        inner = np.abs(np.diff(a, axis=1)).mean(axis=(0, 2))
        assert seam <= 1.05 * inner.max() + 1e-6
    if kind == "plain":
        assert t.std(axis=(0, 1)).max() < 0.02  # textureless
    else:
        assert t.std(axis=(0, 1)).max() > 0.02


def test_photo_textures(tmp_path):
    from PIL import Image

    from monoprior.io.errors import InputError

    with pytest.raises(InputError):
        load_photo_textures(tmp_path)
    rng = np.random.default_rng(0)
    for i in range(2):
        Image.fromarray(rng.integers(0, 255, (30, 40, 3), dtype=np.uint8)).save(tmp_path / f"p{i}.png")
    tex = load_photo_textures(tmp_path)
    assert len(tex) == 2 and tex[0].shape == (60, 80, 3)
    s = generate_scene(np.random.default_rng(1), SceneConfig(photo_dir=str(tmp_path), photo_prob=1.0))
    assert any(m.kind == "photo" for m in s.materials)
    # share 1: every textured surface is a photo, only the plain walls / ceilings stay procedural
    assert {m.kind for m in s.materials} <= {"photo", "plain"}


def test_photo_share_mixes_real_photos_with_procedural_textures(shared_data, monkeypatch):
    """The DTD photos: a seeded share of the textured surfaces, decoded lazily (300 photos in the folder)."""
    import monoprior.synthetic.scene as scene_mod

    folder = shared_data / "textures_dtd"
    if not folder.is_dir():
        pytest.skip(f"real data not available: {folder}")
    kinds = {}
    for share in (0.0, 0.5):
        ks = []
        for seed in range(6):
            s = generate_scene(np.random.default_rng(seed), SceneConfig(photo_dir=str(folder), photo_prob=share))
            ks += [m.kind for m in s.materials if m.kind != "plain"]
        kinds[share] = ks
    n_pictures = kinds[0.0].count("photo")  # share 0: photos only as pictures on walls
    frac = kinds[0.5].count("photo") / len(kinds[0.5])
    assert n_pictures < len(kinds[0.0]) and 0.35 < frac < 0.85, (n_pictures, frac)
    assert set(kinds[0.5]) - {"photo"}  # procedural textures are still there
    a = generate_scene(np.random.default_rng(3), SceneConfig(photo_dir=str(folder), photo_prob=0.5))
    b = generate_scene(np.random.default_rng(3), SceneConfig(photo_dir=str(folder), photo_prob=0.5))
    assert all(np.array_equal(x.texture, y.texture) for x, y in zip(a.materials, b.materials))  # seeded
    calls = []
    orig = scene_mod.load_photo_texture
    monkeypatch.setattr(scene_mod, "load_photo_texture", lambda *a, **k: calls.append(a) or orig(*a, **k))
    generate_scene(np.random.default_rng(3), SceneConfig(photo_dir=str(folder), photo_prob=0.5))
    assert 0 < len(calls) < 40  # only the drawn photos are decoded


def test_trajectory_speed_clearance_and_keyframes():
    from monoprior.io.frame_selection import select_online_tuples

    cfg = SynthConfig(frames=300, **SMALL)
    ratios, modes = [], set()
    for idx in range(5):
        seq = make_sequence(21, idx, cfg)
        modes.add(seq.mode)
        c = seq.poses[:, :3, 3]
        speed = np.linalg.norm(np.diff(c, axis=0), axis=1) * cfg.trajectory.fps
        if seq.mode != "pan":
            assert 0.25 < speed.mean() < 0.55, speed.mean()
        assert speed.max() < 1.0
        # rigid, OpenCV axes with world z up: the camera's y axis (down) points mostly downwards
        R = seq.poses[:, :3, :3]
        assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)
        assert (R[:, 2, 1] < -0.5).all()
        # stays in the room, away from every surface
        assert seq.scene.inside_room(c[:, :2], 0.4).all()
        assert seq.scene.distance_to_surfaces(c).min() > 0.3
        ratios.append(len(seq) / len(select_online_tuples(seq.poses, num_sources=7)))
    assert len(modes) >= 2
    # DVMVS keyframes every ~5-10 frames, as on 30 fps indoor video (ICL-NUIM kt2: 8.8)
    assert 4 < np.mean(ratios) < 15, ratios


def test_pixel_centre_convention():
    # a camera facing a wall 2 m away: the pixel at the principal point sees the wall straight on
    wall = Rect(centre=np.array([0.0, 2.0, 1.5]), e1=np.array([-1.0, 0, 0]), e2=np.array([0, 0, 1.0]), half=(5.0, 5.0))
    from monoprior.synthetic.scene import Material, PointLight, Scene

    scene = Scene([wall], [Material(np.full((4, 4, 3), 0.5, np.float32), 0.1)], PointLight(np.array([0, 0, 1.5])), 0.3,
                  [(-5, -5, 5, 5)], 3.0)
    T = np.eye(4)
    T[:3, :3] = look_rotation(np.array([0.0, 1.0, 0.0]))
    T[:3, 3] = [0, 0, 1.5]
    K = np.array([[50.0, 0, 3.0], [0, 50.0, 2.0], [0, 0, 1]])
    r = Renderer(scene, RenderConfig()).render(K, T, 7, 5)
    assert r.depth[2, 3] == pytest.approx(2.0, abs=1e-6)
    assert np.allclose(r.depth, 2.0, atol=1e-5)  # planar depth is constant (z, not ray length)
    assert np.allclose(r.normals[2, 3], [0, 0, -1], atol=1e-6)
    # u axis = camera x = world +x (right), ray through pixel (u, v) is K^-1 [u, v, 1]
    P = _world_points(r.depth, K, T).reshape(5, 7, 3)
    assert P[2, 3, 0] == pytest.approx(0.0, abs=1e-6) and P[2, 6, 0] == pytest.approx(3 * 2.0 / 50.0, abs=1e-6)


def test_sample_in_memory_and_written(tmp_path):
    mem = sample()
    assert len(mem) == 40
    f = mem[5]
    assert f.image.shape == (120, 160, 3) and f.depth.dtype == np.float32
    assert np.isfinite(f.depth).all()
    disk = sample(tmp_path / "sample")
    assert disk.format == "dvmvs" and len(disk) == 40 and disk.frame_ids == mem.frame_ids
    g = disk[5]
    assert np.array_equal(g.image, f.image)
    assert np.nanmax(np.abs(g.depth - f.depth)) <= 0.0005 + 1e-6  # millimetre PNG
    assert np.allclose(disk.poses(), mem.poses(), atol=1e-8)
    assert np.allclose(g.K_color, f.K_color)
    nrm = np.load(tmp_path / "sample" / "normals" / "000005.npy")
    assert nrm.dtype == np.float16 and nrm.shape == (120, 160, 3)
    assert np.abs(nrm.astype(np.float32) - mem.records[5].extra["normals"]).max() < 2e-3
    meta = json.loads((tmp_path / "sample" / "synth.json").read_text())
    assert meta["frames"] == 40 and meta["seed"] == SAMPLE_SEED

    # inspect --check: reprojection between frames of the written (mm-quantised) sequence
    from monoprior.io.inspect import check_poses

    res = check_poses(disk)
    assert res.ok and res.best == "as_given"
    assert res.medians_m["as_given"] < 1e-3, res.medians_m
    # the in-memory (exact) depth agrees far better
    res_mem = check_poses(mem, n_pairs=5)
    assert res_mem.medians_m["as_given"] < 1e-4


def test_mesh_ply_matches_analytic_render(tmp_path):
    need_open3d()
    import trimesh

    from monoprior.synthetic import MeshRenderer

    seq = make_sequence(3, 0, SynthConfig(frames=8, width=96, height=72))
    out = write_sequence(seq, tmp_path / "s")
    mesh = trimesh.load(out / "mesh.ply", process=False)
    assert len(mesh.faces) > 12 and mesh.visual.vertex_colors.shape[0] == len(mesh.vertices)
    mr = MeshRenderer(np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(mesh.visual.vertex_colors))
    diffs = []
    for k in (0, 7):
        a = seq.render(k)
        b = mr.render(seq.K, seq.poses[k], 96, 72)
        m = np.isfinite(a.depth) & np.isfinite(b.depth)
        assert m.mean() > 0.99
        diffs.append(np.abs(a.depth - b.depth)[m])
    d = np.concatenate(diffs)
    assert np.median(d) < 1e-4 and np.mean(d < 0.01) > 0.97  # tessellated curves and silhouettes only


def test_cli_synth_writes_readable_sequences(tmp_path, capsys):
    from monoprior.cli.main import main
    from monoprior.io.readers import read_sequence

    out = tmp_path / "out"
    rc = main(["synth", "--out", str(out), "--scenes", "2", "--frames", "5", "--size", "64x48", "--seed", "3", "--quiet"])
    assert rc == 0
    dirs = sorted(p.name for p in out.iterdir())
    assert dirs == ["scene_0000", "scene_0001"]
    seq = read_sequence(out / "scene_0001")
    assert len(seq) == 5 and seq[0].image.shape == (48, 64, 3) and np.isfinite(seq[0].depth).all()
    for sub in ("images", "depth", "normals"):
        assert len(list((out / "scene_0001" / sub).iterdir())) == 5
    assert (out / "scene_0001" / "mesh.ply").stat().st_size > 0
    # the CLI writes exactly what the library writes for the same seed and index
    lib = write_sequence(make_sequence(3, 1, SynthConfig(frames=5, **SMALL)), tmp_path / "lib")
    assert hash_tree(lib) == hash_tree(out / "scene_0001")
    # bad input: one-line errors, exit code 2
    assert main(["synth", "--out", str(tmp_path / "x"), "--textures", str(tmp_path / "missing"), "--quiet"]) == 2
    assert "error:" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["synth", "--out", str(tmp_path / "x"), "--size", "64by48"])
    assert e.value.code == 2


def test_cli_synth_room_size_makes_halls(tmp_path, capsys):
    """--room-size / --room-height: the rooms' floor spans and height lie in the given ranges (the data
    split's far-range halls, 9-14 m across); an empty or inverted range is a one-line error."""
    import json

    from monoprior.cli.main import main

    out = tmp_path / "halls"
    assert main(["synth", "--out", str(out), "--scenes", "2", "--frames", "3", "--size", "64x48", "--quiet",
                 "--room-size", "9", "14", "--room-height", "2.8", "3.6", "--no-normals", "--no-write-mesh"]) == 0
    scenes = sorted(out.glob("scene_*"))
    assert len(scenes) == 2
    for sc in scenes:
        meta = json.loads((sc / "synth.json").read_text())
        fp = np.array(meta["footprint"])  # free-floor rectangles (x0, y0, x1, y1): the room's outline
        width, depth = fp[:, 2].max() - fp[:, 0].min(), fp[:, 3].max() - fp[:, 1].min()
        assert 9.0 <= width <= 14.0 and 9.0 <= depth <= 14.0 and 2.8 <= meta["room_height"] <= 3.6, meta
    assert main(["synth", "--out", str(tmp_path / "x"), "--room-size", "9", "4", "--quiet"]) == 2
    assert "--room-size: needs" in capsys.readouterr().err


def test_mesh_renderer_texture_and_cli_mesh_mode(tmp_path):
    need_open3d()
    import trimesh
    from PIL import Image

    from monoprior.cli.main import main
    from monoprior.io.readers import read_sequence
    from monoprior.synthetic import MeshRenderer

    # a textured quad 2 m in front of the camera: left half of the texture red, right half blue
    v = np.array([[-1, -1, 2.0], [1, -1, 2.0], [1, 1, 2.0], [-1, 1, 2.0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 1.0], [1, 1], [1, 0], [0, 0]])  # image y down = world y down, v up
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:, :4, 0] = 255
    tex[:, 4:, 2] = 255
    r = MeshRenderer(v, f, uvs=uv, texture=tex)
    K = np.array([[20.0, 0, 9.5], [0, 20.0, 9.5], [0, 0, 1]])
    o = r.render(K, np.eye(4), 20, 20)
    assert np.allclose(o.depth, 2.0, atol=1e-5)
    assert np.allclose(o.normals[..., 2], -1.0)
    assert (o.image[:, :8, 0] > 200).all() and (o.image[:, 12:, 2] > 200).all()
    # a textured OBJ through the CLI: dvmvs layout readable by the readers
    mesh = trimesh.Trimesh(v, f, visual=trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(tex)), process=False)
    mesh.export(tmp_path / "quad.obj")
    poses = np.stack([np.eye(4)] * 3)
    poses[:, 0, 3] = [0.0, 0.05, 0.1]
    np.savetxt(tmp_path / "traj.txt", poses.reshape(3, 16))
    rc = main(["synth", "--out", str(tmp_path / "o"), "--mesh", str(tmp_path / "quad.obj"), "--poses", str(tmp_path / "traj.txt"),
               "--size", "20x20", "--K", "20", "20", "9.5", "9.5", "--quiet"])
    assert rc == 0
    seq = read_sequence(tmp_path / "o" / "quad")
    assert len(seq) == 3 and np.allclose(seq.poses(), poses)
    fr = seq[0]
    assert np.nanmax(np.abs(fr.depth - 2.0)) < 1e-3 and (fr.image[:, :8, 0] > 200).all()


def test_parallel_workers_write_the_same_bytes(tmp_path):
    from monoprior.synthetic import generate_dataset

    cfg = SynthConfig(frames=3, width=32, height=24, write_mesh=False)
    a = generate_dataset(tmp_path / "a", 2, seed=9, cfg=cfg)
    b = generate_dataset(tmp_path / "b", 2, seed=9, cfg=cfg, workers=2)
    assert [p.name for p in a] == [p.name for p in b] == ["scene_0000", "scene_0001"]
    assert hash_tree(tmp_path / "a") == hash_tree(tmp_path / "b")
