"""Mesh ray casting against real data: the Replica office0 mesh rendered along its trajectory vs the
real Replica depth frames (../shared/data/replica; skipped when absent)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from monoprior.io.images import read_depth
from test_system_deps import need_open3d

STRIDE = 4  # render every 4th pixel of the 1200x680 grid (exact sub-grid: u = 4 u')


@pytest.fixture(scope="module")
def replica(shared_data):
    root = shared_data / "replica"
    if not (root / "office0_mesh.ply").is_file():
        pytest.skip(f"real data not available: {root}")
    need_open3d()
    return root


def test_replica_mesh_render_matches_real_depth(replica):
    from monoprior.synthetic import MeshRenderer

    cam = json.loads((replica / "cam_params.json").read_text())["camera"]
    W, H = int(cam["w"]), int(cam["h"])
    K = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1.0]])
    # sub-grid intrinsics: pixel u' of the strided grid is pixel u = STRIDE * u' of the full image
    Ks = K.copy()
    Ks[:2] /= STRIDE
    traj = np.loadtxt(replica / "office0" / "traj.txt").reshape(-1, 4, 4)
    r = MeshRenderer.from_file(replica / "office0_mesh.ply")
    frames = sorted((replica / "office0" / "results").glob("depth*.png"))
    assert len(frames) == 4
    medians, corrected = [], []
    for p in frames:
        i = int(p.stem[len("depth"):])
        gt = read_depth(p, float(cam["scale"]))[::STRIDE, ::STRIDE]
        out = r.render(Ks, traj[i], W // STRIDE, H // STRIDE)
        m = np.isfinite(gt) & np.isfinite(out.depth)
        assert m.mean() > 0.95
        assert out.image[m].mean() > 20  # vertex colours were interpolated
        medians.append(float(np.median(np.abs(out.depth - gt)[m])))
        # Replica's frames were rendered with pixel centres at +0.5 (GL): in the project's integer-centre
        # convention their principal point is (cx - 0.5, cy - 0.5) = (599.0, 339.0).
        Kh = Ks.copy()
        Kh[:2, 2] -= 0.5 / STRIDE
        o2 = r.render(Kh, traj[i], W // STRIDE, H // STRIDE)
        m2 = np.isfinite(gt) & np.isfinite(o2.depth)
        corrected.append(float(np.median(np.abs(o2.depth - gt)[m2])))
    print("replica median |diff| per frame (m), cam_params as given:", medians, "with cx, cy - 0.5:", corrected)
    assert max(medians) < 0.01, medians  # acceptance: median |diff| under 1 cm (as given: about 1.4 mm)
    assert max(corrected) < 5e-4 and max(corrected) < min(medians), corrected  # about 0.18 mm
