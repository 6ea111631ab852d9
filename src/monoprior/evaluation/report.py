"""Self-contained HTML report of a run: thumbnails (colour, prior, prediction, GT and error maps),
the metrics table, the timing breakdown, a rendered view of the mesh and an interactive 3-D view of
the (decimated) mesh with the camera path.

Images are embedded as base64 PNG and the interactive view's plotly.js is inlined once, so the
report is one file that works offline and can be copied or mailed. The interactive view needs the
``[viewer]`` extra (plotly); without it the report says so and keeps the still render.
"""

from __future__ import annotations

import base64
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from monoprior.io.atomic import write_text_atomic

# Turbo colour map (Mikhailov 2019) as a polynomial fit: accurate to ~1/255, no matplotlib needed.
_TURBO_R = (0.13572138, 4.61539260, -42.66032258, 132.13108234, -152.94239396, 59.28637943)
_TURBO_G = (0.09140261, 2.19418839, 4.84296658, -14.18503333, 4.27729857, 2.82956604)
_TURBO_B = (0.10667330, 12.64194608, -60.58204836, 110.36276771, -89.90310912, 27.34824973)


def _poly(c, x):
    return c[0] + x * (c[1] + x * (c[2] + x * (c[3] + x * (c[4] + x * c[5]))))


def turbo(x: np.ndarray) -> np.ndarray:
    """Map values in [0, 1] to RGB uint8 with the turbo colour map."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    rgb = np.stack([_poly(_TURBO_R, x), _poly(_TURBO_G, x), _poly(_TURBO_B, x)], -1)
    return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)


def colorize_depth(depth_hw: np.ndarray, vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """Depth (metres, NaN/<=0 invalid) -> turbo RGB, near = blue; invalid pixels black."""
    d = np.asarray(depth_hw, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    if not valid.any():
        return np.zeros(d.shape + (3,), np.uint8)
    lo = np.percentile(d[valid], 2) if vmin is None else vmin
    hi = np.percentile(d[valid], 98) if vmax is None else vmax
    out = turbo((np.where(valid, d, lo) - lo) / max(hi - lo, 1e-6))
    out[~valid] = 0
    return out


def colorize_error(err_hw: np.ndarray, vmax: float = 0.2) -> np.ndarray:
    """Absolute error (metres) -> turbo RGB saturating at ``vmax``; NaN black."""
    e = np.asarray(err_hw, dtype=np.float64)
    valid = np.isfinite(e)
    out = turbo(np.where(valid, e, 0.0) / vmax)
    out[~valid] = 0
    return out


def colorize_confidence(conf_hw: np.ndarray) -> np.ndarray:
    """A confidence in [0, 1] -> grey levels (white = 1); 0 (no depth) black."""
    g = np.round(255.0 * np.clip(np.nan_to_num(np.asarray(conf_hw, dtype=np.float64), nan=0.0), 0.0, 1.0)).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=2)


def up_from_trajectory(trajectory) -> np.ndarray | None:
    """The world's "up" seen by a camera path: the mean of the cameras' -y axes (OpenCV cameras have y
    down), unit length; None without poses (or when they cancel out)."""
    if not trajectory:
        return None
    u = -np.mean([np.asarray(T, dtype=np.float64)[:3, 1] for T in trajectory], axis=0)
    n = float(np.linalg.norm(u))
    return u / n if n > 1e-6 else None


def render_mesh_view(mesh, size: tuple[int, int] = (480, 360), num_points: int = 300_000, seed: int = 0,
                     up_world=None) -> np.ndarray:
    """A shaded overview render of a trimesh mesh from above and in front (point-splat z-buffer).

    ``up_world``: the world's up direction (e.g. :func:`up_from_trajectory`); default: -y (OpenCV-style
    worlds), or z for meshes much taller in y. Needs no GL stack. Returns RGB uint8 (H, W, 3); a grey
    image for an empty mesh.
    """
    w, h = size
    img = np.full((h, w, 3), 40, np.uint8)
    if mesh is None or len(getattr(mesh, "faces", [])) == 0:
        return img
    import trimesh

    pts, fidx = trimesh.sample.sample_surface(mesh, num_points, seed=seed)
    normals = mesh.face_normals[fidx]
    colors = None
    vc = getattr(mesh.visual, "vertex_colors", None)
    if vc is not None and len(vc) == len(mesh.vertices) and getattr(mesh.visual, "kind", None) == "vertex":
        colors = vc[mesh.faces[fidx]].astype(np.float64).mean(1)[:, :3] / 255.0
    # frame the bulk of the surface (robust to stray fragments far away)
    lo, hi = np.percentile(pts, 1, axis=0), np.percentile(pts, 99, axis=0)
    centre = (lo + hi) / 2
    radius = float(np.percentile(np.linalg.norm(pts - centre, axis=1), 97)) + 1e-6
    # camera: in front (-z of the scene, OpenCV world is arbitrary) and above, looking at the centre
    if up_world is not None:
        up_world = np.asarray(up_world, dtype=np.float64) / np.linalg.norm(up_world)
    else:
        up_world = np.array([0.0, -1.0, 0.0])  # OpenCV-style worlds usually have y down
        if mesh.extents[1] > 1.5 * max(mesh.extents[0], mesh.extents[2]):
            up_world = np.array([0.0, 0.0, 1.0])
    eye_dir = np.array([0.5, 0.0, -1.0]) + 0.9 * up_world
    eye = centre + eye_dir / np.linalg.norm(eye_dir) * radius * 2.05
    fwd = centre - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up_world)
    right /= np.linalg.norm(right) + 1e-12
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])  # rows: camera axes in world
    pc = (pts - eye) @ R.T
    z = pc[:, 2]
    ok = z > 1e-3
    # back-face culling ("dollhouse" view: walls whose inside faces away from the viewer vanish); the
    # fusion orients faces towards free space. Skipped when it would remove most of the mesh.
    facing = np.einsum("ij,ij->i", normals, pts - eye) < 0
    if facing[ok].mean() > 0.2:
        ok &= facing
    f = 0.5 * w / math.tan(math.radians(30))
    u = np.round(f * pc[:, 0] / np.maximum(z, 1e-6) + (w - 1) / 2).astype(np.int64)
    v = np.round(f * pc[:, 1] / np.maximum(z, 1e-6) + (h - 1) / 2).astype(np.int64)
    ok &= (u >= 0) & (u < w - 1) & (v >= 0) & (v < h - 1)
    u, v, z, normals = u[ok], v[ok], z[ok], normals[ok]
    if colors is not None:
        colors = colors[ok]
    light = -fwd + 0.5 * (-up_world)
    light /= np.linalg.norm(light)
    shade = 0.25 + 0.75 * np.abs(normals @ light)
    base = np.full((len(u), 3), 0.85) if colors is None else colors
    rgb = (np.clip(base * shade[:, None], 0, 1) * 255).astype(np.uint8)
    # 2x2 splats close the gaps between samples; sorted far to near so the nearest point wins
    offs = ((0, 0), (1, 0), (0, 1), (1, 1))
    uu = np.concatenate([u + du for du, _ in offs])
    vv = np.concatenate([v + dv for _, dv in offs])
    order = np.argsort(-np.tile(z, len(offs)), kind="stable")
    img[vv[order], uu[order]] = np.tile(rgb, (len(offs), 1))[order]
    return img


MAX_VIEW_FACES = 100_000  # faces of the interactive view's mesh (file size: see interactive_view_html)


@dataclass
class MeshView:
    """What the interactive 3-D view shows: a mesh (world metres) and the camera path.

    ``colors_n3``: uint8 RGB per vertex (or None: grey); ``trajectory``: camera-to-world 4x4 poses
    (``world_T_cam``, OpenCV camera axes) in order.
    """

    vertices_n3: np.ndarray
    faces_m3: np.ndarray
    colors_n3: np.ndarray | None = None
    trajectory: list | None = None

    @classmethod
    def from_trimesh(cls, mesh, trajectory=None) -> MeshView:
        v = np.zeros((0, 3)) if mesh is None else np.asarray(mesh.vertices, dtype=np.float64)
        f = np.zeros((0, 3), np.int64) if mesh is None else np.asarray(mesh.faces, dtype=np.int64)
        c = None
        vc = getattr(getattr(mesh, "visual", None), "vertex_colors", None)
        if vc is not None and len(vc) == len(v) and getattr(mesh.visual, "kind", None) == "vertex":
            c = np.asarray(vc)[:, :3].astype(np.uint8)
        return cls(v, f, c, None if trajectory is None else [np.asarray(T, dtype=np.float64) for T in trajectory])


def decimate_mesh(vertices_n3, faces_m3, colors_n3=None, max_faces: int = MAX_VIEW_FACES):
    """Vertex clustering (as Open3D's ``simplify_vertex_clustering``) down to at most ``max_faces``
    faces: the vertices of each grid cell merge into their mean (colours averaged too), and the faces
    that collapsed or became duplicates are dropped; the cell grows by 1.25x until few enough faces
    remain. Returns ``(vertices, faces, colors)`` (unchanged when already small enough)."""
    import trimesh

    v = np.asarray(vertices_n3, dtype=np.float64)
    f = np.asarray(faces_m3, dtype=np.int64)
    if len(f) <= max_faces:
        return v, f, colors_n3
    # start from the cell that roughly divides the area into max_faces / 2 squares
    cell = math.sqrt(2.0 * float(trimesh.Trimesh(v, f, process=False).area) / max(max_faces, 1))
    while True:
        _, inv, counts = np.unique(np.floor(v / cell).astype(np.int64), axis=0, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)

        def mean(a):
            return np.stack([np.bincount(inv, weights=a[:, k], minlength=len(counts)) for k in range(a.shape[1])], 1) / counts[:, None]

        m = trimesh.Trimesh(mean(v), inv[f], process=False)
        m.update_faces(m.nondegenerate_faces())
        m.update_faces(m.unique_faces())
        if len(m.faces) <= max_faces:
            c = None
            if colors_n3 is not None:
                c = np.round(mean(np.asarray(colors_n3, dtype=np.float64)[:, :3])).clip(0, 255).astype(np.uint8)
            keep = np.zeros(len(m.vertices), bool)
            keep[m.faces.reshape(-1)] = True
            remap = np.cumsum(keep) - 1
            return np.asarray(m.vertices)[keep], remap[m.faces], None if c is None else c[keep]
        cell *= 1.25


def _frustum_lines(trajectory, size: float):
    """Line segments (x, y, z lists with None breaks) of a small pyramid per camera (OpenCV axes)."""
    xs, ys, zs = [], [], []
    corners = np.array([[-1, -0.75, 1.5], [1, -0.75, 1.5], [1, 0.75, 1.5], [-1, 0.75, 1.5]]) * size
    for T in trajectory:
        c = T[:3, 3]
        w = corners @ T[:3, :3].T + c
        for a, b in ((c, w[0]), (c, w[1]), (c, w[2]), (c, w[3]), (w[0], w[1]), (w[1], w[2]), (w[2], w[3]), (w[3], w[0])):
            xs += [a[0], b[0], None]
            ys += [a[1], b[1], None]
            zs += [a[2], b[2], None]
    return xs, ys, zs


def interactive_view_html(view: MeshView, max_faces: int = MAX_VIEW_FACES, include_plotlyjs: bool = True,
                          div_id: str = "mesh3d", height: int = 640, max_cameras: int = 60) -> str:
    """An HTML fragment with an interactive plotly 3-D view of ``view`` (orbit, zoom, pan; hover shows
    camera indices). The mesh is decimated to ``max_faces`` faces; the arrays are embedded as base64
    typed arrays and plotly.js (about 4.6 MB) is inlined when ``include_plotlyjs`` (once per page), so
    the file works offline: about 4.6 MB + 40 bytes per face. Raises ImportError without plotly."""
    import plotly.graph_objects as go

    traces = []
    v, f, c = decimate_mesh(view.vertices_n3, view.faces_m3, view.colors_n3, max_faces)
    if len(f):
        v32 = v.astype(np.float32)
        f32 = f.astype(np.int32)
        mesh_kw = {}
        if c is not None:
            mesh_kw["vertexcolor"] = [f"rgb({r},{g},{b})" for r, g, b in np.asarray(c, dtype=np.uint8).tolist()]
        else:
            mesh_kw["color"] = "rgb(200,200,200)"
        traces.append(go.Mesh3d(x=v32[:, 0], y=v32[:, 1], z=v32[:, 2], i=f32[:, 0], j=f32[:, 1], k=f32[:, 2],
                                flatshading=False, hoverinfo="skip", name="mesh",
                                lighting=dict(ambient=0.55, diffuse=0.6, specular=0.05), **mesh_kw))
    up = dict(x=0, y=0, z=1)
    eye = dict(x=1.25, y=1.25, z=1.25)  # plotly's default
    traj = [np.asarray(T, dtype=np.float64) for T in (view.trajectory or [])]
    if traj:
        P = np.stack([T[:3, 3] for T in traj]).astype(np.float32)
        traces.append(go.Scatter3d(x=P[:, 0], y=P[:, 1], z=P[:, 2], mode="lines+markers", name="camera path",
                                   line=dict(color="rgb(230,60,40)", width=4), marker=dict(size=2, color="rgb(230,60,40)"),
                                   text=[f"camera {k}" for k in range(len(P))], hoverinfo="text"))
        step = max(1, math.ceil(len(traj) / max_cameras))
        extent = float(np.ptp(v, axis=0).max()) if len(v) else float(np.ptp(P, axis=0).max() + 1.0)
        xs, ys, zs = _frustum_lines(traj[::step], 0.03 * max(extent, 0.1))
        traces.append(go.Scatter3d(x=xs, y=ys, z=zs, mode="lines", name="cameras", hoverinfo="skip",
                                   line=dict(color="rgb(40,90,200)", width=2)))
        # "up" as the cameras see it, whatever the world's axes; the initial eye is above and behind the
        # cameras, looking down into the scene
        u = up_from_trajectory(traj)
        if u is not None:
            up = dict(x=float(u[0]), y=float(u[1]), z=float(u[2]))
            fwd = np.mean([T[:3, 2] for T in traj], axis=0)
            fwd = fwd - (fwd @ u) * u
            fwd = fwd / (np.linalg.norm(fwd) + 1e-12)
            e = 1.6 * u - 0.9 * fwd
            eye = dict(x=float(e[0]), y=float(e[1]), z=float(e[2]))
    fig = go.Figure(traces)
    fig.update_layout(height=height, margin=dict(l=0, r=0, t=0, b=0), showlegend=True,
                      legend=dict(x=0.01, y=0.99), paper_bgcolor="#fafafa",
                      scene=dict(aspectmode="data", camera=dict(up=up, eye=eye), xaxis_title="x (m)", yaxis_title="y (m)",
                                 zaxis_title="z (m)"))
    return fig.to_html(full_html=False, include_plotlyjs=bool(include_plotlyjs), div_id=div_id,
                       config={"displaylogo": False, "responsive": True})


def png_data_uri(image_hw3: np.ndarray, max_width: int = 320) -> str:
    im = Image.fromarray(np.ascontiguousarray(image_hw3.astype(np.uint8)))
    if im.width > max_width:
        im = im.resize((max_width, max(1, round(im.height * max_width / im.width))), Image.NEAREST)
    buf = io.BytesIO()
    im.save(buf, format="PNG", compress_level=3)  # 11x faster than optimize=True, 13 % larger
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


@dataclass
class ReportFrame:
    frame_id: str
    color: np.ndarray
    pred: np.ndarray | None = None
    prior: np.ndarray | None = None
    gt: np.ndarray | None = None  # at the prediction's resolution
    confidence: np.ndarray | None = None  # the view confidence in [0, 1] (OUT/confidence/), at the prediction's resolution


@dataclass
class Report:
    title: str
    frames: list[ReportFrame] = field(default_factory=list)
    metrics: dict[str, dict[str, float]] = field(default_factory=dict)  # row name -> metric -> value
    timings: dict[str, float] = field(default_factory=dict)  # stage -> seconds per frame (critical path: sums to the wall time)
    work_timings: dict[str, float] = field(default_factory=dict)  # stage -> seconds of work per frame, in any thread
    cpu_timings: dict[str, float] = field(default_factory=dict)  # stage -> CPU seconds of that work (its thread's)
    info: dict[str, str] = field(default_factory=dict)
    mesh_image: np.ndarray | None = None
    sub_timings: dict[str, float] = field(default_factory=dict)  # model section -> seconds per frame
    warnings: list[str] = field(default_factory=list)  # shown prominently at the top
    mesh_metrics: dict | None = None  # acc/comp/chamfer (m), precision/recall/fscore
    cost_volume: dict | None = None  # {"before"|"after": {"WxH": {metric: value}}} (evaluation.cost_volume)
    mesh_view: MeshView | None = None  # the interactive 3-D view (mesh + camera path), needs plotly


_CSS = """
body{font-family:system-ui,sans-serif;margin:20px;background:#fafafa;color:#222}
table{border-collapse:collapse;margin:8px 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#eee}td:first-child,th:first-child{text-align:left}
.frames td{text-align:center;vertical-align:top;padding:2px}.frames img{display:block;width:170px;image-rendering:pixelated}
.info td{text-align:left}.frames th{text-align:center}
.cap{font-size:12px;color:#555}
.warn{background:#fff3cd;border:1px solid #e0b000;padding:8px 12px;margin:8px 0;font-weight:bold}
.bar{display:inline-block;height:10px;background:#4a7fd0}
"""


def _fmt(v) -> str:
    """A table cell: floats to 4 decimals (1 from 100 up), the rest as text (the template escapes it)."""
    if isinstance(v, float):
        return "nan" if not math.isfinite(v) else (f"{v:.4f}" if abs(v) < 100 else f"{v:.1f}")
    return str(v)


def _metrics_view(metrics: dict) -> dict | None:
    if not metrics:
        return None
    from .tables import DEPTH_COLUMNS

    cols = list(dict.fromkeys(k for row in metrics.values() for k in row))
    return {"heads": [DEPTH_COLUMNS[c][0] if c in DEPTH_COLUMNS else c for c in cols],
            "rows": [(name, [_fmt(row.get(c, "")) for c in cols]) for name, row in metrics.items()]}


def _cost_volume_view(cv: dict | None) -> dict | None:
    if not cv or not (cv.get("before") or cv.get("after")):
        return None
    keys = [("rank_percentile", "Rank Percentile ↓"), ("depth_margin", "Depth Margin ↑"), ("quadfit_mae", "Quadfit MAE (m) ↓")]
    names = list(dict.fromkeys(list(cv.get("before", {})) + list(cv.get("after", {}))))
    return {"heads": [h for _, h in keys],
            "rows": [(r, [_fmt(cv.get(st, {}).get(r, {}).get(k, float("nan"))) for k, _ in keys for st in ("before", "after")])
                     for r in names]}


def _timings_view(report: Report) -> dict | None:
    if not report.timings:
        return None
    total = sum(report.timings.values())
    wt, ct = report.work_timings, report.cpu_timings
    rows = [{"stage": k, "critical": report.timings.get(k, 0.0), "share": report.timings.get(k, 0.0) / max(total, 1e-12),
             "work": f"{wt[k]:.4f}" if k in wt else "", "cpu": f"{ct[k]:.4f}" if k in ct else ""}
            for k in list(report.timings) + [k for k in wt if k not in report.timings]]
    sections = ", ".join(f"{k} {v:.4f}" for k, v in report.sub_timings.items())
    return {"rows": rows, "total": total, "work": bool(wt), "cpu": bool(ct), "sections": sections}


def _mesh_metrics_view(mm: dict | None) -> dict | None:
    if not mm:
        return None
    cols = [("acc", "Acc (cm)", 100.0), ("comp", "Comp (cm)", 100.0), ("chamfer", "Chamfer (cm)", 100.0),
            ("precision", "Prec", 1.0), ("recall", "Recall", 1.0), ("fscore", "F-score", 1.0)]
    rows = ([("visible to the GT depth (published)", mm), ("every predicted point", mm["all_points"])]
            if mm.get("all_points") else [("every predicted point", mm)])
    against = None
    if mm.get("gt"):
        against = (f"{mm['gt']}; threshold {mm.get('threshold', 0.05) * 100:.0f} cm"
                   + (f"; {mm['visibility']}" if mm.get("visibility") else ""))
    return {"heads": [c[1] for c in cols], "against": against, "protocol": mm.get("protocol"),
            "rows": [(label, [_fmt(float(r[k]) * f) if r.get(k) is not None else "" for k, _, f in cols]) for label, r in rows]}


def _frame_view(fr: ReportFrame) -> dict:
    """The row of one pictured frame: colour, prior, prediction, GT (one shared depth range), the errors."""
    valid = [x for x in (fr.gt, fr.pred, fr.prior) if x is not None]
    dv = np.concatenate([x[np.isfinite(x) & (x > 0)].ravel() for x in valid]) if valid else np.zeros(0)
    lo, hi = (np.percentile(dv, 2), np.percentile(dv, 98)) if dv.size else (None, None)
    images = [png_data_uri(fr.color)]
    images += [png_data_uri(colorize_depth(d, lo, hi)) if d is not None else None for d in (fr.prior, fr.pred, fr.gt)]
    for d in (fr.pred, fr.prior):
        if d is not None and fr.gt is not None and d.shape == fr.gt.shape:
            err = np.where(np.isfinite(fr.gt) & (fr.gt > 0) & (d > 0), np.abs(d - fr.gt), np.nan)
            images.append(png_data_uri(colorize_error(err)))
        else:
            images.append(None)
    images.append(png_data_uri(colorize_confidence(fr.confidence)) if fr.confidence is not None else None)
    return {"frame_id": fr.frame_id, "images": images}


def _mesh_view_html(view: MeshView | None) -> str | None:
    if view is None:
        return None
    try:
        return interactive_view_html(view)
    except ImportError:
        return ("<p class='cap' id='mesh3d-missing'>The interactive 3-D view needs plotly: "
                "pip install 'monoprior-fusion[viewer]'.</p>")


def render_html(report: Report) -> str:
    """The report page: ``templates/report.html.j2`` (jinja2, every value escaped) filled from ``report``."""
    import jinja2

    env = jinja2.Environment(loader=jinja2.PackageLoader("monoprior.evaluation", "templates"),
                             autoescape=True, trim_blocks=False, lstrip_blocks=False, undefined=jinja2.StrictUndefined)
    return env.get_template("report.html.j2").render(
        title=report.title, css=_CSS, warnings=report.warnings, info=[(k, str(v)) for k, v in report.info.items()],
        metrics=_metrics_view(report.metrics), cost_volume=_cost_volume_view(report.cost_volume),
        timings=_timings_view(report), mesh_metrics=_mesh_metrics_view(report.mesh_metrics),
        mesh_image=png_data_uri(report.mesh_image, 640) if report.mesh_image is not None else None,
        mesh_view=_mesh_view_html(report.mesh_view), frames=[_frame_view(fr) for fr in report.frames],
        has_confidence=any(fr.confidence is not None for fr in report.frames))


def write_report(path: str | Path, report: Report, mesh=None, trajectory=None) -> None:
    """Write ``report`` as one HTML file (atomically). ``mesh`` (trimesh) and/or ``trajectory`` (list of
    ``world_T_cam``) set its interactive 3-D view (:class:`MeshView`) when given."""
    if mesh is not None or trajectory is not None:
        from dataclasses import replace

        report = replace(report, mesh_view=MeshView.from_trimesh(mesh, trajectory))
    write_text_atomic(path, render_html(report))
