"""Procedural indoor scenes: rooms (box or L-shaped), doors and openings, furniture-like primitives.

World frame: z up, floor at z = 0, metres. :func:`generate_scene` is a pure function of its
``numpy.random.Generator`` (and the config), so a seed gives the same scene bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .primitives import Box, Cylinder, Primitive, Rect, Sphere, rot_z
from .textures import list_photo_files, load_photo_texture, make_texture


@dataclass
class Material:
    texture: np.ndarray  # (S, S, 3) float32 albedo in [0, 1], tiles seamlessly
    texel_size: float  # metres per texel
    kind: str = "plain"

    @property
    def mean_colour(self) -> np.ndarray:
        return self.texture.reshape(-1, 3).mean(0)


@dataclass
class PointLight:
    position: np.ndarray
    intensity: float = 1.0  # diffuse gain at 1 m ... see render.shade
    falloff: float = 0.1  # 1 / (1 + falloff * r^2)


@dataclass
class SceneConfig:
    """Ranges of the procedural generator."""

    room_size: tuple[float, float] = (3.0, 7.0)  # width and depth range, metres
    room_height: tuple[float, float] = (2.4, 3.1)
    l_shape_prob: float = 0.4
    door_prob: float = 0.8  # chance per room of at least one door/opening
    furniture: tuple[int, int] = (4, 9)
    texture_size: int = 256
    photo_dir: str | None = None  # folder of photos (e.g. DTD textures) mixed with the procedural textures
    # when photo_dir is given: the share of textured surfaces (floor, accent wall, doors, furniture; not
    # the plain walls and ceilings) that get a photo instead of a procedural texture, drawn per surface
    # from the scene's seed; pictures on the walls are always photos
    photo_prob: float = 0.3
    photo_max_side: int = 512  # a photo's seamless 2x2 tile is at most this many texels


@dataclass
class Scene:
    primitives: list[Primitive]
    materials: list[Material]
    light: PointLight
    ambient: float
    footprint: list[tuple[float, float, float, float]]  # free-floor rectangles (x0, y0, x1, y1)
    height: float
    walls: list[Rect] = field(default_factory=list)
    seed_info: str = ""

    def bounds(self) -> np.ndarray:
        pts = np.vstack([p.corners() for p in self.primitives])
        return np.stack([pts.min(0), pts.max(0)])

    def inside_room(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether floor points (N, 2) lie in the room's footprint at least ``margin`` from its walls."""
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        inside = np.zeros(len(xy), dtype=bool)
        for x0, y0, x1, y1 in self.footprint:
            inside |= (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
        if margin <= 0:
            return inside
        d = np.full(len(xy), np.inf)
        for w in self.walls:  # distance to each wall's floor segment (walls are vertical)
            rel = xy - w.centre[:2]
            s = np.clip(rel @ w.e1[:2], -w.half[0], w.half[0])
            d = np.minimum(d, np.linalg.norm(rel - s[:, None] * w.e1[:2], axis=1))
        return inside & (d >= margin)

    def distance_to_surfaces(self, points: np.ndarray) -> np.ndarray:
        """Exact distance (N,) from points (N, 3) to the nearest primitive surface."""
        return np.min(np.stack([p.signed_distance(points) for p in self.primitives]), 0)

    def primitive_at(self, points: np.ndarray, primitive_ids: np.ndarray) -> np.ndarray:
        """Distance of each point to the surface of its own primitive (for checking renders)."""
        out = np.full(len(points), np.nan)
        for i in np.unique(primitive_ids):
            if i < 0:
                continue
            m = primitive_ids == i
            out[m] = self.primitives[i].signed_distance(points[m])
        return out

    def solid_obstacles(self) -> list[Primitive]:
        return [p for p in self.primitives if p.kind != "rect"]

    def to_trimesh(self):
        """The scene as one triangle mesh with per-vertex colours (the material's mean colour)."""
        import trimesh

        verts, faces, cols = [], [], []
        n = 0
        for p in self.primitives:
            v, f = p.triangles()
            verts.append(v)
            faces.append(f + n)
            c = np.clip(np.round(self.materials[p.material].mean_colour * 255), 0, 255).astype(np.uint8)
            cols.append(np.tile(np.r_[c, 255], (len(v), 1)))
            n += len(v)
        return trimesh.Trimesh(np.vstack(verts), np.vstack(faces), vertex_colors=np.vstack(cols), process=False)


# ---------------------------------------------------------------------------------------------------------------
# Generation


class _Builder:
    def __init__(self, rng: np.random.Generator, cfg: SceneConfig):
        self.rng = rng
        self.cfg = cfg
        self.prims: list[Primitive] = []
        self.materials: list[Material] = []
        # photos are decoded only when a surface draws one (a folder may hold hundreds)
        self.photos = list_photo_files(cfg.photo_dir) if cfg.photo_dir else []
        self._photo_cache: dict[int, np.ndarray] = {}

    def photo(self, i: int) -> np.ndarray:
        if i not in self._photo_cache:
            self._photo_cache[i] = load_photo_texture(self.photos[i], self.cfg.photo_max_side)
        return self._photo_cache[i]

    def material(self, kind: str, texel_size: float | None = None) -> int:
        rng = self.rng
        if self.photos and kind not in ("plain", "photo") and rng.uniform() < self.cfg.photo_prob:
            kind = "photo"  # a seeded share of the textured surfaces
        if kind == "photo" and self.photos:
            tex = self.photo(int(rng.integers(len(self.photos))))
            size = texel_size or rng.uniform(0.8, 1.6) / max(tex.shape[:2])
        else:
            if kind == "photo":
                kind = str(rng.choice(["noise", "fabric", "stripes"]))
            tex = make_texture(kind, rng, self.cfg.texture_size)
            default = {"plain": 0.02, "noise": rng.uniform(0.002, 0.008), "stripes": rng.uniform(0.002, 0.006),
                       "checkers": rng.uniform(0.004, 0.01), "wood": rng.uniform(0.003, 0.008),
                       "fabric": rng.uniform(0.0015, 0.004)}[kind]
            size = texel_size or default
        self.materials.append(Material(tex, float(size), kind))
        return len(self.materials) - 1

    def furniture_material(self) -> int:
        rng = self.rng
        return self.material(str(rng.choice(["wood", "fabric", "noise", "stripes", "checkers", "plain"],
                                            p=[0.3, 0.2, 0.2, 0.1, 0.05, 0.15])))

    def add(self, prim: Primitive) -> Primitive:
        prim.uv_offset = (float(self.rng.uniform(0, 10)), float(self.rng.uniform(0, 10)))
        self.prims.append(prim)
        return prim


def _wall_rects(p0, p1, height, inward, openings, mat) -> list[Rect]:
    """Rectangles of a vertical wall from floor point p0 to p1 with door openings cut out.

    ``openings``: list of (s0, s1, top) along the wall (metres from p0). Normal = ``inward``.
    """
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    length = float(np.linalg.norm(p1 - p0))
    e1 = np.r_[(p1 - p0) / length, 0.0]
    up = np.array([0.0, 0.0, 1.0])
    # choose e1 direction so that e1 x e2 = inward with e2 = up
    if np.dot(np.cross(e1, up), inward) < 0:
        e1 = -e1
        p0, p1 = p1, p0
        openings = [(length - s1, length - s0, top) for s0, s1, top in openings]
    base = np.r_[p0, 0.0]
    pieces = []  # (s0, s1, z0, z1)
    cur = 0.0
    for s0, s1, top in sorted(openings):
        if s0 > cur:
            pieces.append((cur, s0, 0.0, height))
        pieces.append((s0, s1, top, height))
        cur = s1
    if cur < length:
        pieces.append((cur, length, 0.0, height))
    rects = []
    for s0, s1, z0, z1 in pieces:
        if s1 - s0 < 1e-6 or z1 - z0 < 1e-6:
            continue
        c = base + e1 * (s0 + s1) / 2 + up * (z0 + z1) / 2
        rects.append(Rect(material=mat, centre=c, e1=e1, e2=up, half=((s1 - s0) / 2, (z1 - z0) / 2)))
    return rects


def _floor_rect(x0, y0, x1, y1, z, mat, facing_up) -> Rect:
    e1 = np.array([1.0, 0, 0])
    e2 = np.array([0, 1.0, 0]) if facing_up else np.array([0, -1.0, 0])
    return Rect(material=mat, centre=np.array([(x0 + x1) / 2, (y0 + y1) / 2, z]), e1=e1, e2=e2,
                half=((x1 - x0) / 2, (y1 - y0) / 2))


def generate_scene(rng: np.random.Generator, cfg: SceneConfig | None = None) -> Scene:
    """A random room with furniture; deterministic given ``rng``'s state."""
    cfg = cfg or SceneConfig()
    b = _Builder(rng, cfg)
    W = float(rng.uniform(*cfg.room_size))
    D = float(rng.uniform(*cfg.room_size))
    H = float(rng.uniform(*cfg.room_height))
    l_shape = rng.uniform() < cfg.l_shape_prob and min(W, D) > 3.2
    if l_shape:
        cw = float(rng.uniform(0.3, 0.5) * W)  # the cut-out corner (x in [W-cw, W], y in [D-cd, D])
        cd = float(rng.uniform(0.3, 0.5) * D)
        outline = [(0, 0), (W, 0), (W, D - cd), (W - cw, D - cd), (W - cw, D), (0, D)]
        footprint = [(0.0, 0.0, W, D - cd), (0.0, D - cd, W - cw, D)]
    else:
        outline = [(0, 0), (W, 0), (W, D), (0, D)]
        footprint = [(0.0, 0.0, W, D)]

    # materials: mostly plain walls (large textureless areas), an optional patterned accent wall
    wall_mat = b.material("plain")
    accent_mat = b.material(str(rng.choice(["stripes", "checkers", "noise", "fabric"]))) if rng.uniform() < 0.5 else wall_mat
    floor_mat = b.material(str(rng.choice(["wood", "checkers", "fabric", "noise"])))
    ceil_mat = b.material("plain")

    # walls with openings; the outline is counter-clockwise, so the inward normal is the left normal
    n_edges = len(outline)
    door_edges = set()
    if rng.uniform() < cfg.door_prob:
        long_edges = [i for i in range(n_edges) if np.linalg.norm(np.subtract(outline[(i + 1) % n_edges], outline[i])) > 1.8]
        k = int(rng.integers(1, 3))
        door_edges = set(int(i) for i in rng.choice(long_edges, size=min(k, len(long_edges)), replace=False)) if long_edges else set()
    accent_edge = int(rng.integers(n_edges))
    walls: list[Rect] = []
    for i in range(n_edges):
        p0 = np.asarray(outline[i], float)
        p1 = np.asarray(outline[(i + 1) % n_edges], float)
        t = (p1 - p0) / np.linalg.norm(p1 - p0)
        inward = np.array([-t[1], t[0], 0.0])
        length = float(np.linalg.norm(p1 - p0))
        openings = []
        if i in door_edges:
            dw = float(rng.uniform(0.8, min(1.2, length - 0.9)))
            s0 = float(rng.uniform(0.4, length - dw - 0.4))
            top = float(min(rng.uniform(2.0, 2.2), H - 0.15))
            openings.append((s0, s0 + dw, top))
            # what is behind: an open corridor stub (boxed in) or a closed door panel
            mid = p0 + t * (s0 + dw / 2)
            if rng.uniform() < 0.6:
                depth = float(rng.uniform(1.0, 2.0))
                cm = b.material("plain")
                out = -inward[:2]
                a = p0 + t * s0
                c = p0 + t * (s0 + dw)
                a2, c2 = a + out * depth, c + out * depth
                for q0, q1, nrm in ((a, a2, t), (c2, c, -t), (a2, c2, inward[:2])):
                    for r in _wall_rects(q0, q1, top, np.r_[nrm, 0.0], [], cm):
                        b.add(r)
                lo = np.minimum.reduce([a, c, a2, c2])
                hi = np.maximum.reduce([a, c, a2, c2])
                b.add(_floor_rect(lo[0], lo[1], hi[0], hi[1], 0.0, floor_mat, True))
                b.add(_floor_rect(lo[0], lo[1], hi[0], hi[1], top, cm, False))
            else:
                dm = b.material(str(rng.choice(["wood", "plain", "noise"])))
                R = np.stack([np.r_[t, 0.0], inward, [0, 0, 1.0]], 1)
                b.add(Box(material=dm, centre=np.r_[mid - inward[:2] * 0.02, top / 2], half=np.array([dw / 2, 0.02, top / 2]), R=R))
        for r in _wall_rects(p0, p1, H, inward, openings, accent_mat if i == accent_edge else wall_mat):
            walls.append(b.add(r))
    for x0, y0, x1, y1 in footprint:
        b.add(_floor_rect(x0, y0, x1, y1, 0.0, floor_mat, True))
        b.add(_floor_rect(x0, y0, x1, y1, H, ceil_mat, False))

    scene = Scene([], b.materials, PointLight(np.zeros(3)), 0.0, footprint, H, walls=walls)
    _add_pictures(b, rng, walls, H)
    _add_furniture(b, rng, scene, cfg)
    # light under the ceiling, somewhere over the floor
    x0, y0, x1, y1 = footprint[int(rng.integers(len(footprint)))]
    light = PointLight(np.array([rng.uniform(x0 + 0.5, x1 - 0.5), rng.uniform(y0 + 0.5, y1 - 0.5), H - 0.3]),
                       intensity=float(rng.uniform(0.7, 1.1)), falloff=float(rng.uniform(0.02, 0.12)))
    scene.primitives = b.prims
    scene.light = light
    scene.ambient = float(rng.uniform(0.35, 0.55))
    return scene


def _add_pictures(b: _Builder, rng, walls, H):
    """Framed pictures / posters: thin boxes on walls (fine texture or photos on textureless walls)."""
    big = [w for w in walls if w.half[0] > 0.6 and w.half[1] > 0.9]
    for _ in range(int(rng.integers(0, 4))):
        if not big:
            break
        w = big[int(rng.integers(len(big)))]
        pw = float(rng.uniform(0.3, min(1.2, 2 * w.half[0] - 0.4)))
        ph = float(rng.uniform(0.3, 0.9))
        s = float(rng.uniform(-w.half[0] + pw / 2 + 0.1, w.half[0] - pw / 2 - 0.1))
        z = float(rng.uniform(1.1, min(H - 0.2 - ph / 2, 1.9)))
        c = np.r_[w.centre[:2] + w.e1[:2] * s, z] + w.normal * 0.012
        R = np.stack([w.e1, w.normal, [0, 0, 1.0]], 1)
        mat = b.material("photo") if b.photos else b.material(str(rng.choice(["noise", "stripes", "checkers", "fabric"])))
        b.add(Box(material=mat, centre=c, half=np.array([pw / 2, 0.01, ph / 2]), R=R))


def _free_spot(scene: Scene, rng, taken, radius, margin=0.05, tries=40):
    for _ in range(tries):
        x0, y0, x1, y1 = scene.footprint[int(rng.integers(len(scene.footprint)))]
        xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        if not scene.inside_room(xy[None], radius + margin)[0]:
            continue
        if all(np.linalg.norm(xy - c) > radius + r + 0.1 for c, r in taken):
            return xy
    return None


def _add_furniture(b: _Builder, rng, scene: Scene, cfg: SceneConfig):
    taken: list[tuple[np.ndarray, float]] = []
    n = int(rng.integers(cfg.furniture[0], cfg.furniture[1] + 1))
    kinds = rng.choice(["box", "table", "shelf", "cylinder", "sphere"], size=n, p=[0.3, 0.2, 0.2, 0.15, 0.15])
    for kind in kinds:
        if kind == "shelf":
            _add_shelf(b, rng, scene, taken)
            continue
        if kind == "table":
            w, d = rng.uniform(0.6, 1.6), rng.uniform(0.5, 0.9)
            xy = _free_spot(scene, rng, taken, 0.5 * math.hypot(w, d))
            if xy is None:
                continue
            taken.append((xy, 0.5 * math.hypot(w, d)))
            yaw = rng.uniform(0, np.pi)
            R = rot_z(yaw)
            h = rng.uniform(0.68, 0.8)
            top_t = 0.035
            mat = b.furniture_material()
            b.add(Box(material=mat, centre=np.r_[xy, h - top_t / 2], half=np.array([w / 2, d / 2, top_t / 2]), R=R))
            leg_mat = mat if rng.uniform() < 0.5 else b.material("plain")
            round_legs = rng.uniform() < 0.4
            for sx in (-1, 1):
                for sy in (-1, 1):
                    off = R[:2, :2] @ np.array([sx * (w / 2 - 0.06), sy * (d / 2 - 0.06)])
                    if round_legs:
                        b.add(Cylinder(material=leg_mat, cx=float(xy[0] + off[0]), cy=float(xy[1] + off[1]), z0=0.0, z1=h - top_t, radius=0.025))
                    else:
                        b.add(Box(material=leg_mat, centre=np.r_[xy + off, (h - top_t) / 2], half=np.array([0.025, 0.025, (h - top_t) / 2]), R=R))
            # items on the table
            for _ in range(int(rng.integers(0, 3))):
                local = np.array([rng.uniform(-w / 2 + 0.15, w / 2 - 0.15), rng.uniform(-d / 2 + 0.15, d / 2 - 0.15)])
                p = xy + R[:2, :2] @ local
                r = float(rng.uniform(0.04, 0.12))
                m = b.furniture_material()
                kind2 = rng.integers(3)
                if kind2 == 0:
                    b.add(Sphere(material=m, centre=np.r_[p, h + r], radius=r))
                elif kind2 == 1:
                    b.add(Cylinder(material=m, cx=float(p[0]), cy=float(p[1]), z0=h, z1=h + float(rng.uniform(0.08, 0.3)), radius=r))
                else:
                    hh = rng.uniform(0.04, 0.15)
                    b.add(Box(material=m, centre=np.r_[p, h + hh], half=np.array([r, r * 1.3, hh]), R=rot_z(rng.uniform(0, np.pi))))
            continue
        if kind == "box":
            hx, hy, hz = rng.uniform(0.15, 0.6), rng.uniform(0.15, 0.6), rng.uniform(0.15, 0.6)
            xy = _free_spot(scene, rng, taken, math.hypot(hx, hy))
            if xy is None:
                continue
            taken.append((xy, math.hypot(hx, hy)))
            R = rot_z(rng.uniform(0, np.pi))
            b.add(Box(material=b.furniture_material(), centre=np.r_[xy, hz], half=np.array([hx, hy, hz]), R=R))
            if rng.uniform() < 0.35:  # a smaller box stacked on top
                s = rng.uniform(0.4, 0.9)
                hz2 = rng.uniform(0.1, 0.3)
                b.add(Box(material=b.furniture_material(), centre=np.r_[xy, 2 * hz + hz2], half=np.array([hx * s, hy * s, hz2]),
                          R=rot_z(rng.uniform(0, np.pi)) if rng.uniform() < 0.3 and s < 0.6 else R))
            continue
        if kind == "cylinder":
            r = float(rng.uniform(0.1, 0.4))
            pillar = rng.uniform() < 0.2
            xy = _free_spot(scene, rng, taken, r)
            if xy is None:
                continue
            taken.append((xy, r))
            z1 = scene.height if pillar else float(rng.uniform(0.3, 1.2))
            b.add(Cylinder(material=b.furniture_material(), cx=float(xy[0]), cy=float(xy[1]), z0=0.0, z1=z1, radius=r))
            continue
        if kind == "sphere":
            r = float(rng.uniform(0.12, 0.4))
            xy = _free_spot(scene, rng, taken, r)
            if xy is None:
                continue
            taken.append((xy, r))
            b.add(Sphere(material=b.furniture_material(), centre=np.r_[xy, r], radius=r))


def _add_shelf(b: _Builder, rng, scene: Scene, taken):
    walls = [w for w in scene.walls if w.half[0] > 0.7 and w.centre[2] - w.half[1] < 1e-6 and w.half[1] > 0.9]
    if not walls:
        return
    w = walls[int(rng.integers(len(walls)))]
    width = float(rng.uniform(0.6, min(1.6, 2 * w.half[0] - 0.2)))
    depth = float(rng.uniform(0.28, 0.42))
    height = float(rng.uniform(1.0, min(2.1, scene.height - 0.2)))
    s = float(rng.uniform(-w.half[0] + width / 2 + 0.05, w.half[0] - width / 2 - 0.05))
    xy = w.centre[:2] + w.e1[:2] * s + w.normal[:2] * (depth / 2 + 0.01)
    rad = 0.5 * math.hypot(width, depth)
    if any(np.linalg.norm(xy - c) < rad + r + 0.05 for c, r in taken):
        return
    taken.append((xy, rad))
    R = np.stack([w.e1, w.normal, [0, 0, 1.0]], 1)  # local x along the wall, y into the room
    mat = b.furniture_material()
    palette = [b.furniture_material() for _ in range(3)]  # books share a few materials
    th = 0.018

    def box(local_c, half, m=mat):
        b.add(Box(material=m, centre=np.r_[xy, 0.0] + R @ np.asarray(local_c, float), half=np.asarray(half, float), R=R))

    box([-width / 2 + th / 2, 0, height / 2], [th / 2, depth / 2, height / 2])
    box([width / 2 - th / 2, 0, height / 2], [th / 2, depth / 2, height / 2])
    box([0, -depth / 2 + th / 2, height / 2], [width / 2 - th, th / 2, height / 2])
    n_boards = int(rng.integers(3, 6))
    zs = np.linspace(0.05, height - th / 2, n_boards)
    for z in zs:
        box([0, 0, z], [width / 2 - th, depth / 2 - th / 2, th / 2])
    # books and boxes on the boards
    for z0, z1 in zip(zs[:-1], zs[1:]):
        gap = z1 - z0 - th
        x = -width / 2 + th
        while x < width / 2 - th - 0.05 and rng.uniform() < 0.85:
            bw = float(rng.uniform(0.03, 0.25))
            bh = float(rng.uniform(0.4, 0.9) * gap)
            bd = float(rng.uniform(0.5, 0.9) * (depth - th))
            if x + bw > width / 2 - th:
                break
            box([x + bw / 2, -depth / 2 + th + bd / 2, z0 + th / 2 + bh / 2], [bw / 2, bd / 2, bh / 2], palette[int(rng.integers(3))] if rng.uniform() < 0.7 else mat)
            x += bw + float(rng.uniform(0.0, 0.08))
