"""The HTML run report: colour maps, mesh render, self-contained HTML, and a real headless browser."""

from __future__ import annotations

import re
import subprocess

import numpy as np
import pytest
from PIL import Image

from monoprior.evaluation.report import (MeshView, Report, ReportFrame, colorize_confidence, colorize_depth, decimate_mesh,
                                         interactive_view_html, render_html, render_mesh_view, turbo, write_report)
from test_system_deps import need_chromium


def test_turbo_endpoints_and_depth_colours():
    lo, mid, hi = turbo(np.array([0.1, 0.5, 0.9])).astype(int)
    assert lo[2] > lo[0] + 100 and hi[0] > hi[2] + 100  # near blue, far red
    assert mid[1] > 200  # turbo's middle is green-yellow
    d = np.array([[1.0, 2.0], [np.nan, 0.0]], np.float32)
    c = colorize_depth(d, 1.0, 2.0)
    assert (c[1] == 0).all() and not (c[0, 0] == c[0, 1]).all()


def test_mesh_render_shows_the_mesh():
    import trimesh

    img = render_mesh_view(trimesh.creation.box(extents=(2.0, 1.0, 1.5)), size=(160, 120), num_points=20000)
    assert img.shape == (120, 160, 3)
    fg = (img != 40).any(-1)
    assert 0.05 < fg.mean() < 0.95  # the box covers part of the view
    assert len(np.unique(img[fg].reshape(-1, 3), axis=0)) >= 2  # differently lit faces
    assert (render_mesh_view(None, size=(32, 24)) == 40).all()


def _report(n=4):
    rng = np.random.default_rng(0)
    h, w = 96, 128
    yy, xx = np.mgrid[0:h, 0:w]
    frames = []
    for k in range(n):
        color = np.stack([(xx * 2 + k * 20) % 256, (yy * 2) % 256, (xx + yy) % 256], -1).astype(np.uint8)
        gt = (1.0 + 2.0 * xx / w + 0.3 * k).astype(np.float32)
        gt[:10, :10] = np.nan
        frames.append(ReportFrame(f"frame<{k}>", color, pred=gt * (1 + 0.05 * rng.standard_normal(gt.shape)).astype(np.float32),
                                  prior=gt * 1.2, gt=gt))
    import trimesh

    return Report(title="test <report>", frames=frames,
                  metrics={"prediction": {"abs_rel": 0.05, "delta_125": 97.0}, "prior": {"abs_rel": 0.2, "delta_125": 60.0}},
                  timings={"model": 0.5, "prior": 0.1}, sub_timings={"cost_volume": 0.2}, info={"frames": "4"},
                  warnings=["untrained weights"], mesh_metrics={"acc": 0.02, "comp": 0.03, "chamfer": 0.025, "precision": 0.9,
                                                                "recall": 0.8, "fscore": 0.85, "threshold": 0.05},
                  mesh_image=render_mesh_view(trimesh.creation.icosphere(3), size=(240, 180), num_points=30000))


def test_html_is_self_contained_and_escaped():
    html = render_html(_report())
    assert "test &lt;report&gt;" in html and "frame&lt;0&gt;" in html and "<report>" not in html
    srcs = re.findall(r"src='([^']*)'", html)
    assert srcs and all(s.startswith("data:image/png;base64,") for s in srcs)  # nothing external
    assert len(srcs) == 1 + 4 * 6  # mesh + per frame colour, prior, pred, GT, two error maps
    assert "AbsRel" in html and "Chamfer" in html and "untrained weights" in html
    assert "view confidence" not in html  # no frame has one (a run without view averaging)
    rep = _report()
    conf = np.linspace(0.0, 1.0, 96 * 128, dtype=np.float32).reshape(96, 128)
    rep.frames[1].confidence = conf
    html = render_html(rep)
    assert "<th>view confidence</th>" in html and len(re.findall(r"src='([^']*)'", html)) == 1 + 4 * 6 + 1
    grey = colorize_confidence(conf)
    assert grey.shape == (96, 128, 3) and grey[0, 0].tolist() == [0, 0, 0] and grey[-1, -1].tolist() == [255, 255, 255]



def _room_and_path():
    """An open-topped box room (faces towards the inside, colours without red) and a half-circle camera
    path looking outwards."""
    import trimesh

    room = trimesh.creation.box(extents=(4.0, 2.5, 3.0))
    room.invert()
    room = room.subdivide().subdivide().subdivide()
    room.update_faces(room.vertices[room.faces][:, :, 1].max(1) > -1.2)  # no ceiling (world y down): seen from above
    room.remove_unreferenced_vertices()
    g = ((room.vertices + 2.0) / 4.0 * 200).clip(0, 255)
    room.visual.vertex_colors = np.c_[np.full(len(g), 40), g[:, 0], g[:, 2], np.full(len(g), 255)].astype(np.uint8)  # no red
    traj = []
    for a in np.linspace(0, np.pi, 30):
        T = np.eye(4)
        fwd = np.array([np.cos(a), 0.0, np.sin(a)])
        down = np.array([0.0, 1.0, 0.0])  # world y down, as OpenCV-style worlds
        T[:3, :3] = np.stack([np.cross(down, fwd), down, fwd], 1)
        T[:3, 3] = 0.8 * np.array([np.cos(a), 0.0, np.sin(a)]) + [0.0, 0.2, 0.0]
        traj.append(T)
    return room, traj


def test_decimation_keeps_the_shape():
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=5)  # 20480 faces
    colors = np.tile([[10, 200, 30]], (len(sphere.vertices), 1)).astype(np.uint8)
    v, f, c = decimate_mesh(sphere.vertices, sphere.faces, colors, max_faces=4000)
    assert 1000 < len(f) <= 4000 and len(c) == len(v) and (c == [10, 200, 30]).all()
    r = np.linalg.norm(v, axis=1)
    assert np.abs(r - 1).max() < 0.08  # snapped to a grid of a few cm on a unit sphere
    assert abs(trimesh.Trimesh(v, f).area / sphere.area - 1) < 0.1
    v2, f2, _ = decimate_mesh(sphere.vertices, sphere.faces, None, max_faces=30000)
    assert len(f2) == len(sphere.faces)  # small enough: unchanged


def test_interactive_view_is_inlined_once_and_offline():
    pytest.importorskip("plotly", reason="plotly not installed (pip install 'monoprior-fusion[viewer]')")
    room, traj = _room_and_path()
    rep = _report(1)
    rep.mesh_view = MeshView.from_trimesh(room, traj)
    page = render_html(rep)
    assert page.count("id=\"mesh3d\"") == 1 and "Mesh and camera path" in page
    assert page.count("plotly.js v") == 1  # the library is inlined, once
    assert not re.search(r"<(script|link|iframe)[^>]*\s(src|href)=", page)  # nothing loaded from elsewhere
    # a second view on a page can reuse the inlined library
    frag = interactive_view_html(MeshView.from_trimesh(room), include_plotlyjs=False, div_id="other")
    assert "plotly.js v" not in frag and len(frag) < 200_000


def test_interactive_view_renders_offline_in_headless_chromium(tmp_path):
    CHROMIUM = need_chromium()
    pytest.importorskip("plotly", reason="plotly not installed (pip install 'monoprior-fusion[viewer]')")
    room, traj = _room_and_path()
    page = tmp_path / "report.html"
    write_report(page, Report(title="3-D view"), mesh=room, trajectory=traj)
    base = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--hide-scrollbars",
            f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=15000", "--window-size=1000,900"]
    r = subprocess.run(base + ["--dump-dom", page.as_uri()], capture_output=True, timeout=120)
    dom = r.stdout.decode(errors="replace")
    assert "js-plotly-plot" in dom, r.stderr.decode(errors="replace")[-2000:]  # plotly drew its graph div
    assert "<canvas" in dom and "gl-container" in dom  # with its WebGL scene
    shot = tmp_path / "shot.png"
    subprocess.run(base + [f"--screenshot={shot}", page.as_uri()], capture_output=True, timeout=120)
    img = np.asarray(Image.open(shot).convert("RGB")).astype(np.int64)
    plot = img[150:850]  # below the title: the 640 px plot
    assert len(np.unique(plot.reshape(-1, 3), axis=0)) > 500  # a shaded, coloured mesh, not a blank div
    inner = img[220:850, 200:]  # the scene, without the legend's red sample line
    red = (inner[..., 0] > 180) & (inner[..., 1] < 110) & (inner[..., 2] < 90)
    assert red.sum() > 50  # the camera path (red line and markers) is drawn, seen from above


def test_report_renders_in_headless_chromium(tmp_path):
    CHROMIUM = need_chromium()
    page = tmp_path / "report.html"
    write_report(page, _report())
    shot = tmp_path / "shot.png"
    r = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                        f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1400,2000",
                        page.as_uri()], capture_output=True, timeout=90)
    assert shot.is_file(), r.stderr.decode(errors="replace")[-2000:]
    img = np.asarray(Image.open(shot).convert("RGB"))
    assert img.shape[:2] == (2000, 1400)
    colours = np.unique(img.reshape(-1, 3), axis=0)
    assert len(colours) > 2000, len(colours)  # thumbnails and the mesh render, not a blank page
    # the frames table (lower part) holds the thumbnails: strongly non-uniform and colourful
    lower = img[1100:].reshape(-1, 3).astype(np.float64)
    assert lower.std(0).min() > 20
    sat = lower.max(1) - lower.min(1)
    assert (sat > 100).mean() > 0.05  # turbo-coloured depth maps are visible
