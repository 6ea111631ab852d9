"""Multi-view training tuples synthesised from one real RGB-D frame (the idea of Watson et al.,
"Learning Stereo from Single Images", ECCV 2020, here for multi-view stereo).

A frame (image, depth, K, at the training size) is lifted to a textured triangle mesh: one vertex per
pixel with valid depth (back-projected with integer pixel centres), two triangles per 2x2 pixel quad
(split along the diagonal with the smaller depth jump), and a triangle is **dropped across depth
discontinuities** (its depth span over its nearest vertex is above ``max_depth_jump``), so nothing
stretches over occlusion boundaries. The mesh is then rendered from ``views`` cameras along a short
hand-held path (a few cm to ~20 cm, small smooth rotations, hand shake) with exact depth:

* **depth**: the mesh's depth, NaN where a ray hits nothing (disoccluded or outside the source's
  view), so the training losses ignore those pixels;
* **image**: the vertex colours (the source image) interpolated over the hit triangle; unseen pixels
  are filled from the nearest seen colour and blurred, never left as garbage;
* the **keyframe** is, with probability ``keyframe_original_prob``, the source view itself (its real
  image; depth masked to the pixels the mesh holds), else a new view on the path.

Every view of a tuple is a render of the same mesh, so the tuple is multi-view consistent to the
mesh's accuracy (tests/test_from_rgbd.py reprojects depth between views). Rendering uses Open3D's
``RaycastingScene`` when importable (:class:`~monoprior.synthetic.mesh_render.MeshRenderer`), else a
numpy z-buffer over supersampled points of the triangles (:class:`SplatRenderer`; depth within about
half a pixel's depth gradient of the exact one). ``benchmarks/bench_synth.py --from-rgbd`` times both.

All randomness comes from the ``numpy.random.Generator`` passed in: the same seed gives the same tuple.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .render import camera_ray_grid


@dataclass
class SingleViewConfig:
    views: int = 8  # 1 keyframe + 7 sources
    baseline: tuple[float, float] = (0.03, 0.20)  # length of the camera path, metres (uniform)
    max_rotation_deg: float = 4.0  # smooth rotation drift over the whole path (random axis)
    fixation: tuple[float, float] = (0.0, 1.0)  # share of the turn towards the scene centre (0: pure translation)
    shake_translation: float = 0.002  # per-view hand shake, metres (std)
    shake_rotation_deg: float = 0.2  # per-view hand shake, degrees (std)
    keyframe_original_prob: float = 0.5  # the keyframe is the source view itself
    max_depth_jump: float = 0.05  # drop triangles whose depth span exceeds this share of their nearest depth
    min_valid_ratio: float = 0.7  # every view sees >= this share of the source's valid pixels, else a shorter path
    min_source_valid: float = 0.3  # skip source frames with less valid depth than this share
    fill_sigma: float = 1.5  # Gaussian blur (pixels) of the filled unseen image regions
    renderer: str = "auto"  # "open3d" (RaycastingScene), "splat" (numpy z-buffer), "auto": open3d if importable
    splat_supersample: int = 3  # points per triangle edge of the splat renderer
    retries: int = 4  # path halvings before a source frame is given up


@dataclass
class SingleViewTuple:
    """``views`` renders of one source frame's mesh, in path order."""

    images: np.ndarray  # (N, H, W, 3) uint8
    depths: np.ndarray  # (N, H, W) float32 metres, NaN where the mesh is not seen
    src_T_cams: np.ndarray  # (N, 4, 4) camera-to-source-camera poses (OpenCV axes)
    K: np.ndarray  # (3, 3)
    keyframe: int  # index of the keyframe in the path
    original: int | None  # index of the view that is the source view itself (None: all views are new)
    meta: dict = field(default_factory=dict)

    def sources(self) -> list[int]:
        return [i for i in range(len(self.images)) if i != self.keyframe]


# ------------------------------------------------------------------------------------------------ mesh


def depth_grid_mesh(depth_hw: np.ndarray, K_33: np.ndarray, max_depth_jump: float = 0.05):
    """Triangle mesh of a depth map in its camera's frame.

    Returns ``vertices`` (V, 3) float64, ``faces`` (F, 3) int64, ``vertex_index`` (H, W) int64 (-1 for
    pixels without valid depth) and ``used`` (H, W) bool: pixels that are a vertex of a kept triangle.
    """
    d = np.asarray(depth_hw, dtype=np.float64)
    H, W = d.shape
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0)
    vid = np.full((H, W), -1, dtype=np.int64)
    vid[valid] = np.arange(int(valid.sum()))
    verts = camera_ray_grid(K_33, W, H)[valid] * d[valid][:, None]
    z = np.where(valid, d, np.inf)
    a, b, c, e = vid[:-1, :-1], vid[:-1, 1:], vid[1:, :-1], vid[1:, 1:]  # quad corners: tl, tr, bl, br
    za, zb, zc, ze = z[:-1, :-1], z[:-1, 1:], z[1:, :-1], z[1:, 1:]
    with np.errstate(invalid="ignore"):
        jump_bc, jump_ae = np.abs(zb - zc), np.abs(za - ze)
    # split along the diagonal with the smaller depth jump (a missing corner: along the other diagonal,
    # which keeps the triangle of the three valid corners)
    use_bc = np.where(np.isfinite(jump_bc), jump_bc, np.inf) <= np.where(np.isfinite(jump_ae), jump_ae, np.inf)
    t1 = np.where(use_bc[..., None], np.stack([a, b, c], -1), np.stack([a, b, e], -1))
    t2 = np.where(use_bc[..., None], np.stack([b, e, c], -1), np.stack([a, e, c], -1))
    faces = np.concatenate([t1.reshape(-1, 3), t2.reshape(-1, 3)])
    faces = faces[(faces >= 0).all(1)]
    fz = verts[faces, 2]
    zmin, zmax = fz.min(1), fz.max(1)
    faces = faces[zmax - zmin <= max_depth_jump * zmin]
    used_v = np.zeros(len(verts), dtype=bool)
    used_v[faces.reshape(-1)] = True
    used = np.zeros((H, W), dtype=bool)
    used[valid] = used_v
    return verts, faces, vid, used


class SplatRenderer:
    """Numpy fallback of :class:`~monoprior.synthetic.mesh_render.MeshRenderer` for small,
    pixel-sized triangles: every triangle is sampled on a barycentric grid (``supersample`` steps per
    edge), the points are projected to the nearest pixel centre, and a z-buffer keeps the nearest.
    Depth is the sample's, within about half a pixel of the ray's hit."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray, supersample: int = 3):
        s = max(1, int(supersample))
        w = np.array([(1 - (i + j) / s, i / s, j / s) for i in range(s + 1) for j in range(s + 1 - i)])
        V = np.asarray(vertices, dtype=np.float64)[faces]
        C = np.asarray(colors, dtype=np.float32)[:, :3][faces]
        self.points = np.einsum("pk,fkc->fpc", w, V).reshape(-1, 3)
        self.colors = np.einsum("pk,fkc->fpc", w, C).reshape(-1, 3).astype(np.float32)

    def render(self, K_33: np.ndarray, world_T_cam: np.ndarray, width: int, height: int):
        from .mesh_render import MeshRenderOutput

        T = np.linalg.inv(np.asarray(world_T_cam, dtype=np.float64))
        pc = self.points @ T[:3, :3].T + T[:3, 3]
        z = pc[:, 2]
        K = np.asarray(K_33, dtype=np.float64)
        front = z > 1e-3
        zf = z[front]
        u = np.rint(K[0, 0] * pc[front, 0] / zf + K[0, 2]).astype(np.int64)
        v = np.rint(K[1, 1] * pc[front, 1] / zf + K[1, 2]).astype(np.int64)
        inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        pix = (v * width + u)[inside]
        zi = zf[inside]
        col = self.colors[front][inside]
        order = np.lexsort((zi, pix))
        first = np.unique(pix[order], return_index=True)[1]
        sel = order[first]
        depth = np.full(height * width, np.nan, dtype=np.float32)
        depth[pix[sel]] = zi[sel]
        image = np.zeros((height * width, 3), dtype=np.uint8)
        image[pix[sel]] = np.clip(np.round(col[sel]), 0, 255).astype(np.uint8)
        hit = np.isfinite(depth)
        return MeshRenderOutput(depth=depth.reshape(height, width), normals=np.zeros((height, width, 3), np.float32),
                                triangle_ids=np.where(hit, 0, -1).reshape(height, width), image=image.reshape(height, width, 3))


def open3d_available() -> bool:
    try:
        import open3d  # noqa: F401, PLC0415
    except Exception:  # ImportError, or OSError for a missing libusb
        return False
    return True


def make_renderer(vertices, faces, colors, cfg: SingleViewConfig):
    """The mesh renderer ``cfg.renderer`` asks for (``auto``: Open3D when importable, else splats)."""
    kind = cfg.renderer
    if kind == "auto":
        kind = "open3d" if open3d_available() else "splat"
    if kind == "open3d":
        from .mesh_render import MeshRenderer

        return MeshRenderer(vertices, faces, colors)
    if kind == "splat":
        return SplatRenderer(vertices, faces, colors, cfg.splat_supersample)
    raise ValueError(f"unknown renderer {cfg.renderer!r}; expected auto, open3d or splat")


def fill_unseen(image_hw3: np.ndarray, seen_hw: np.ndarray, sigma: float = 1.5) -> np.ndarray:
    """``image`` with the pixels outside ``seen`` replaced by the nearest seen colour, blurred by
    ``sigma`` (no texture is invented there; depth is NaN at those pixels anyway)."""
    from scipy.ndimage import distance_transform_edt, gaussian_filter

    seen = np.asarray(seen_hw, dtype=bool)
    if seen.all():
        return image_hw3
    if not seen.any():
        return np.full_like(image_hw3, 128)
    idx = distance_transform_edt(~seen, return_distances=False, return_indices=True)
    filled = image_hw3[idx[0], idx[1]].astype(np.float32)
    if sigma > 0:
        filled = gaussian_filter(filled, sigma=(sigma, sigma, 0), mode="nearest")
    out = np.where(seen[..., None], image_hw3, np.clip(np.round(filled), 0, 255).astype(np.uint8))
    return out.astype(np.uint8)


# ------------------------------------------------------------------------------------------------ path


def _rotation_z_to(forward: np.ndarray) -> np.ndarray:
    """Rotation vector of the smallest rotation taking the optical axis (+z) to ``forward``."""
    f = forward / np.linalg.norm(forward)
    axis = np.cross([0.0, 0.0, 1.0], f)
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return np.zeros(3)
    return axis / s * np.arctan2(s, f[2])


def handheld_path(rng: np.random.Generator, n: int, fixation_depth: float, length: float, cfg: SingleViewConfig):
    """``n`` camera-to-source poses along a short hand-held path, and (keyframe, original) indices.

    The path is a gently bent line of ``length`` metres in a random direction (mostly sideways, some
    vertical and forward motion) that passes through the source camera; the cameras turn by a random
    share of the way towards the fixation point (``fixation_depth`` along the source's optical axis),
    drift in rotation by up to ``max_rotation_deg`` over the path, and shake a little per view. The
    view at the source camera's place (when the keyframe is the original) is exactly the identity."""
    from scipy.spatial.transform import Rotation

    d = rng.standard_normal(3) * np.array([1.0, 0.6, 0.5])
    d /= np.linalg.norm(d)
    e = np.cross(d, rng.standard_normal(3))
    e /= np.linalg.norm(e)
    bend = float(rng.uniform(-0.25, 0.25)) * length
    s = np.linspace(0.0, 1.0, n)
    k = int(rng.integers(n))
    original = k if rng.uniform() < cfg.keyframe_original_prob else None
    sigma = s[k] if original is not None else float(rng.uniform(0.0, 1.0))
    lam = float(rng.uniform(*cfg.fixation))
    w = rng.standard_normal(3)
    w *= np.deg2rad(rng.uniform(0.0, cfg.max_rotation_deg)) / np.linalg.norm(w)
    F = np.array([0.0, 0.0, float(fixation_depth)])
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        p = length * (s[i] - sigma) * d + bend * (np.sin(np.pi * s[i]) - np.sin(np.pi * sigma)) * e
        rot = Rotation.from_rotvec((s[i] - sigma) * w) * Rotation.from_rotvec(lam * _rotation_z_to(F - p))
        if i != original:
            p = p + rng.normal(0.0, cfg.shake_translation, 3)
            rot = rot * Rotation.from_rotvec(rng.normal(0.0, np.deg2rad(cfg.shake_rotation_deg), 3))
        poses[i, :3, :3] = rot.as_matrix()
        poses[i, :3, 3] = p
    if original is not None:
        poses[original] = np.eye(4)
    return poses, k, original


# ------------------------------------------------------------------------------------------------ tuples


def make_single_view_tuple(image_hw3: np.ndarray, depth_hw: np.ndarray, K_33: np.ndarray,
                           rng: np.random.Generator, cfg: SingleViewConfig | None = None) -> SingleViewTuple | None:
    """A multi-view tuple rendered from one RGB-D frame, or None when the frame has too little valid
    depth or no path keeps enough of it in view."""
    cfg = cfg or SingleViewConfig()
    image = np.asarray(image_hw3, dtype=np.uint8)
    H, W = image.shape[:2]
    if np.asarray(depth_hw).shape != (H, W):
        raise ValueError(f"depth {np.asarray(depth_hw).shape} and image {(H, W)} differ in size")
    verts, faces, vid, used = depth_grid_mesh(depth_hw, K_33, cfg.max_depth_jump)
    share = float(used.mean())
    if share < cfg.min_source_valid or len(faces) == 0:
        return None
    renderer = make_renderer(verts, faces, image[vid >= 0], cfg)
    fix = float(np.median(np.asarray(depth_hw)[used]))
    length = float(rng.uniform(*cfg.baseline))
    for attempt in range(cfg.retries + 1):
        poses, k, original = handheld_path(rng, cfg.views, fix, length, cfg)
        images, depths, fracs = [], [], []
        for i, T in enumerate(poses):
            if i == original:
                im, dp = image.copy(), np.where(used, np.asarray(depth_hw, dtype=np.float32), np.float32(np.nan))
                seen = used
            else:
                o = renderer.render(K_33, T, W, H)
                dp, seen = o.depth.astype(np.float32), np.isfinite(o.depth)
                im = fill_unseen(o.image, seen, cfg.fill_sigma)
            fracs.append(float(seen.mean()))
            images.append(im)
            depths.append(dp)
        if min(fracs) >= cfg.min_valid_ratio * share:
            break
        length *= 0.5
    else:
        return None
    base = float(np.linalg.norm(poses[:, :3, 3].max(0) - poses[:, :3, 3].min(0)))
    meta = {"path_length_m": round(length, 4), "extent_m": round(base, 4), "fixation_depth_m": round(fix, 4),
            "source_valid": round(share, 4), "view_valid": [round(f, 4) for f in fracs], "attempts": attempt + 1,
            "triangles": int(len(faces)), "renderer": type(renderer).__name__}
    return SingleViewTuple(np.stack(images), np.stack(depths), poses, np.asarray(K_33, dtype=np.float64), k, original, meta)


def frame_name(i: int) -> str:
    return f"{i:06d}"


def write_single_view_tuple(t: SingleViewTuple, out_dir: str | Path, world_T_source: np.ndarray | None = None,
                            source: dict | None = None, compress_level: int = 1):
    """Write a tuple as a small dvmvs-layout sequence (views in path order, ids 000000...) plus
    ``single_view.json``; poses are ``world_T_source @ source_T_cam``. Returns the SimpleRecon tuple
    record (scan id = the folder name) that names its keyframe and sources."""
    from monoprior.io.atomic import write_json_atomic
    from monoprior.io.frame_selection import TupleRecord
    from monoprior.io.writers import write_dvmvs_frame, write_dvmvs_poses

    out = Path(out_dir)
    W = np.eye(4) if world_T_source is None else np.asarray(world_T_source, dtype=np.float64)
    ids = [frame_name(i) for i in range(len(t.images))]
    for fid, im, dp in zip(ids, t.images, t.depths):
        write_dvmvs_frame(out, fid, im, dp, None, compress_level=compress_level)
    write_dvmvs_poses(out, ids, [W @ T for T in t.src_T_cams], t.K)
    rec = TupleRecord(out.name, ids[t.keyframe], tuple(ids[i] for i in t.sources()))
    write_json_atomic(out / "single_view.json", {
        "generator": "monoprior.synthetic.from_rgbd", "keyframe": rec.kf_id, "sources": list(rec.src_ids),
        "original_view": None if t.original is None else ids[t.original], "source": source or {}, **t.meta,
        "depth_png": "uint16 millimetres, 0 = not seen (disoccluded or outside the source view)"})
    return rec


def single_view_complete(folder: str | Path, views: int) -> bool:
    """Whether ``folder`` holds a written tuple of ``views`` views."""
    folder = Path(folder)
    return (folder / "single_view.json").is_file() and (folder / "poses.txt").is_file() and \
        len(list((folder / "images").glob("*.png"))) == views


def read_single_view_record(folder: str | Path):
    """The tuple record of a written tuple folder (from its ``single_view.json``)."""
    from monoprior.io.frame_selection import TupleRecord

    folder = Path(folder)
    m = json.loads((folder / "single_view.json").read_text(encoding="utf-8"))
    return TupleRecord(folder.name, str(m["keyframe"]), tuple(str(s) for s in m["sources"]))


def tuple_rng(seed: int, name: str, variant: int) -> np.random.Generator:
    """The generator of one tuple: (seed, source frame name, variant), independent of the others."""
    import zlib

    return np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(name.encode()), int(variant)]))


def write_tuples_from_frames(frames, out_root: str | Path, cfg: SingleViewConfig | None = None, seed: int = 0,
                             variants: int = 1, prefix: str = "", progress=None) -> tuple[list, dict]:
    """Write ``variants`` tuples of every frame of ``frames`` to ``out_root/<prefix><name>_v<k>``.

    ``frames``: an iterable of ``(name, image_hw3 uint8, depth_hw metres NaN invalid, K_33,
    world_T_cam, source_info dict)`` at the training size. A tuple already written is kept (resume).
    Returns (tuple records in write order, counts ``{"frames", "tuples", "skipped"}``)."""
    cfg = cfg or SingleViewConfig()
    out_root = Path(out_root)
    records, n_frames, skipped = [], 0, []
    for name, image, depth, K, world_T_cam, info in frames:
        n_frames += 1
        for v in range(int(variants)):
            folder = out_root / f"{prefix}{name}_v{v}"
            if single_view_complete(folder, cfg.views):
                records.append(read_single_view_record(folder))
                continue
            t = make_single_view_tuple(image, depth, K, tuple_rng(seed, f"{prefix}{name}", v), cfg)
            if t is None:
                skipped.append(f"{prefix}{name}_v{v}")
                continue
            records.append(write_single_view_tuple(t, folder, world_T_cam, {**(info or {}), "variant": v, "seed": int(seed)}))
        if progress:
            progress(1)
    return records, {"frames": n_frames, "tuples": len(records), "skipped": skipped}


def config_dict(cfg: SingleViewConfig) -> dict:
    return asdict(cfg)


__all__ = ["SingleViewConfig", "SingleViewTuple", "SplatRenderer", "depth_grid_mesh", "fill_unseen", "handheld_path",
           "make_renderer", "make_single_view_tuple", "open3d_available", "read_single_view_record",
           "single_view_complete", "tuple_rng", "write_single_view_tuple", "write_tuples_from_frames"]
