"""Loss tests with known answers on analytic scenes (ray-cast boxes and planes, rendered here)."""

import math
import warnings

import pytest
import torch
import torch.nn.functional as F

from monoprior import losses as L
from monoprior.geometry import backproject, invert_intrinsics, invert_pose, pixel_grid, scale_intrinsics

IN_H, IN_W = 72, 96  # "input" resolution of the batch
OUT_H, OUT_W = 36, 48  # s0 = input / 2


def _K_in(scale=1):
    K = torch.eye(4, dtype=torch.float64)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = 80.0, 80.0, 47.5, 35.5
    return scale_intrinsics(K, scale, scale)


def _rot(axis, deg):
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = torch.eye(4, dtype=torch.float64)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _pose(tx=0.0, ty=0.0, tz=0.0, rx=0.0, ry=0.0, rz=0.0):
    T = _rot(0, rx) @ _rot(1, ry) @ _rot(2, rz)
    T[:3, 3] = torch.tensor([tx, ty, tz], dtype=torch.float64)
    return T


ROOM = ((-2.0, 2.0), (-1.5, 1.5), (-1.0, 5.0))  # camera inside, looking +z
BOX = ((-0.3, 0.3), (-0.3, 0.3), (1.6, 2.0))  # an occluder in front of the far wall


def _render(world_T_cam, K44, h, w, box=True, plane=None):
    """Depth (z in the camera) of the room (+ box) or of a plane ``(n_world, c)``: n . X = c."""
    pix = pixel_grid(h, w, dtype=torch.float64)
    d_cam = invert_intrinsics(K44)[:3, :3] @ pix  # z = 1
    d = world_T_cam[:3, :3] @ d_cam
    o = world_T_cam[:3, 3:4]
    if plane is not None:
        n, c = plane
        n = torch.as_tensor(n, dtype=torch.float64).view(3, 1)
        t = (c - (n * o).sum(0)) / (n * d).sum(0)
        return t.reshape(1, 1, h, w)
    with torch.no_grad():
        lo = torch.tensor([r[0] for r in ROOM], dtype=torch.float64).view(3, 1)
        hi = torch.tensor([r[1] for r in ROOM], dtype=torch.float64).view(3, 1)
        t1, t2 = (lo - o) / d, (hi - o) / d
        t = torch.maximum(t1, t2).min(0).values
        if box:
            blo = torch.tensor([r[0] for r in BOX], dtype=torch.float64).view(3, 1)
            bhi = torch.tensor([r[1] for r in BOX], dtype=torch.float64).view(3, 1)
            b1, b2 = (blo - o) / d, (bhi - o) / d
            t_in = torch.minimum(b1, b2).max(0).values
            t_out = torch.maximum(b1, b2).min(0).values
            hit = (t_in <= t_out) & (t_in > 0)
            t = torch.where(hit, torch.minimum(t, t_in), t)
    return t.reshape(1, 1, h, w)


def _scene(src_poses, box=True, plane=None, cur=None, scale=1):
    """A batch + outputs pair whose s0 prediction is the exact depth (rendered at s0 with the scaled K).

    The batch GT keyframe depth is the s0 render nearest-upsampled to the input resolution, so that the
    losses' nearest resize gives back the s0 render exactly; source GT depth is rendered at input res.
    """
    cur = _pose() if cur is None else cur
    in_h, in_w, out_h, out_w = IN_H * scale, IN_W * scale, OUT_H * scale, OUT_W * scale
    K = _K_in(scale)
    K0 = scale_intrinsics(K, out_w / in_w, out_h / in_h)
    d0 = _render(cur, K0, out_h, out_w, box, plane)
    gt_in = F.interpolate(d0, size=(in_h, in_w), mode="nearest")
    src_depth = torch.cat([_render(T, K, in_h, in_w, box, plane) for T in src_poses], 1).unsqueeze(2)
    s = len(src_poses)
    batch = {
        "image_b3hw": torch.zeros(1, 3, in_h, in_w),
        "depth_b1hw": gt_in.float(),
        "K_b44": K[None].float(),
        "src_K_bs44": K[None, None].repeat(1, s, 1, 1).float(),
        "world_T_cam_b44": cur[None].float(),
        "cam_T_world_b44": invert_pose(cur)[None].float(),
        "src_world_T_cam_bs44": torch.stack(src_poses)[None].float(),
        "src_cam_T_world_bs44": torch.stack([invert_pose(T) for T in src_poses])[None].float(),
        "src_depth_bs1hw": src_depth.float(),
    }
    outputs = {"depth_pred_s0_b1hw": d0.float()}
    return batch, outputs


SRC = [_pose(tx=0.15, ry=-3.0), _pose(tx=-0.1, ty=0.05, rz=4.0), _pose(tz=0.2, rx=2.0)]
CUR = _pose(tx=0.1, ty=-0.05, tz=0.1, rx=1.5, ry=3.0)  # keyframe pose away from the world origin


def _mv_cfg(**kw):
    return L.LossConfig(depth_weight=0, grad_weight=0, normal_weight=0, virtual_plane=False, **kw)


# ----------------------------------------------------------------------------------------- zero at GT

def test_every_term_zero_when_prediction_equals_gt():
    # fronto-parallel wall, sources translated only: source depth is constant, so even nearest
    # sampling is exact and the multi-view term is exactly zero too
    srcs = [_pose(tx=0.2), _pose(ty=-0.1, tz=0.3), _pose(tx=-0.2, tz=-0.2)]
    batch, outputs = _scene(srcs, plane=((0.0, 0.0, 1.0), 3.0), cur=_pose(tx=0.1, ty=0.2, tz=-0.3))
    cfg = L.LossConfig(sr_normal_weight=1.0, compute_all=True, vp_seed=0)
    out = L.compute_losses(outputs, batch, cfg)
    assert set(out) == {"loss", "depth", "grad", "normal", "sr_normal", "mv", "vp"}
    for k, v in out.items():
        assert abs(v.item()) < 1e-6, k
    # a wrong prediction makes every term positive
    outputs_bad = {"depth_pred_s0_b1hw": outputs["depth_pred_s0_b1hw"] * (1 + 0.2 * torch.rand(1, 1, OUT_H, OUT_W))}
    bad = L.compute_losses(outputs_bad, batch, cfg)
    assert all(v.item() > 1e-3 for v in bad.values()), bad


def test_image_terms_zero_on_room_with_edges():
    batch, outputs = _scene(SRC)
    out = L.compute_losses(outputs, batch, L.LossConfig(sr_normal_weight=1.0, mv_weight=0.0, vp_seed=1))
    for k in ("depth", "grad", "normal", "sr_normal", "vp"):
        assert abs(out[k].item()) < 1e-6, k


def test_multiscale_depth_weights_and_forms():
    # GT constant on 8x8 blocks at s0, so every coarser scale upsamples back to it exactly
    torch.manual_seed(0)
    g3 = 1.0 + 3.0 * torch.rand(1, 1, OUT_H // 8, OUT_W // 8)
    gt = F.interpolate(g3, scale_factor=8, mode="nearest")
    valid = torch.ones_like(gt, dtype=torch.bool)
    preds = [F.interpolate(g3, scale_factor=8 // 2**i, mode="nearest") for i in range(4)]
    assert L.multiscale_depth_loss(preds, gt, valid).item() < 1e-7
    a = 0.1
    scaled = [p * math.exp(a) for p in preds]
    assert L.multiscale_depth_loss(scaled, gt, valid).item() == pytest.approx(a * (1 + 1 / 2 + 1 / 4 + 1 / 8), rel=1e-5)
    # inverse-depth L1: |1/(2g) - 1/g| = 1/(2g)
    inv = L.depth_l1(2 * gt, gt, valid, form="inv_l1")
    assert inv.item() == pytest.approx((0.5 / gt).mean().item(), rel=1e-5)
    cfg = L.LossConfig(depth_loss="inv_l1", depth_num_scales=1, grad_weight=0, normal_weight=0, mv_weight=0,
                       virtual_plane=False)
    batch = {"depth_b1hw": gt, "K_b44": _K_in()[None].float()}
    assert L.compute_losses({"depth_pred_s0_b1hw": 2 * gt}, batch, cfg)["loss"].item() == pytest.approx(inv.item())
    with pytest.raises(ValueError):
        L.LossConfig(depth_loss="l2")


def test_gradient_loss_linear_in_prediction_error():
    batch, outputs = _scene(SRC)
    gt = L.resize_nearest(batch["depth_b1hw"], (OUT_H, OUT_W))
    valid = L.depth_valid_mask(gt)
    g1 = L.multiscale_gradient_loss(2 * gt, gt, valid)
    g2 = L.multiscale_gradient_loss(3 * gt, 2 * gt, valid)
    assert g1.item() > 0.01
    assert g1.item() == pytest.approx(g2.item(), rel=1e-5)
    assert L.multiscale_gradient_loss(gt, gt, valid).item() < 1e-7


# ------------------------------------------------------------------------------------------- masks

def test_masks_exclude_nan_gt_and_keep_gradients_finite():
    batch, outputs = _scene(SRC)
    gt_in = batch["depth_b1hw"].clone()
    gt_in[..., 20:40, 30:60] = float("nan")
    gt_in[..., :6, :] = 0.0  # zero depth is invalid too
    batch["depth_b1hw"] = gt_in
    hole = ~L.depth_valid_mask(L.resize_nearest(gt_in, (OUT_H, OUT_W)))
    cfg = L.LossConfig(sr_normal_weight=1.0, vp_seed=3, compute_all=True)
    base = outputs["depth_pred_s0_b1hw"] * 1.1
    garbage = torch.where(hole, torch.rand_like(base) * 50 + 0.001, base)
    p1 = base.clone().requires_grad_(True)
    p2 = garbage.clone().requires_grad_(True)
    o1 = L.compute_losses({"depth_pred_s0_b1hw": p1}, batch, cfg)
    o2 = L.compute_losses({"depth_pred_s0_b1hw": p2}, batch, cfg)
    for k in o1:
        assert o1[k].item() == pytest.approx(o2[k].item(), rel=1e-5, abs=1e-7), k
        assert torch.isfinite(o1[k])
    o2["loss"].backward()
    assert torch.isfinite(p2.grad).all()
    assert p2.grad[hole].abs().max().item() == 0.0
    assert p2.grad[~hole].abs().max().item() > 0.0


# -------------------------------------------------------------------------------------- multi-view

def test_multiview_small_for_correct_poses_large_for_wrong_pose():
    # without the box (whose silhouettes no sampling gets right) the error is sampling only; SimpleRecon's
    # nearest sampling quantises the source depth, bilinear is nearly exact on the walls
    batch, outputs = _scene(SRC, cur=CUR, box=False, scale=2)
    for mode, tol, ratio in (("bilinear", 5e-4, 20), ("nearest", 4e-3, 3)):
        cfg = _mv_cfg(mv_sample_mode=mode)
        good = L.compute_losses(outputs, batch, cfg)["mv"].item()
        assert good < tol, (mode, good)
        for wrong in (_pose(ry=2.0), _pose(tz=0.1)):
            b2 = dict(batch)
            b2["src_cam_T_world_bs44"] = batch["src_cam_T_world_bs44"] @ wrong[None, None].float()
            bad = L.compute_losses(outputs, b2, cfg)["mv"].item()
            assert bad > ratio * good and bad > 5e-3, (mode, good, bad)
    # a wrong depth is caught too
    wrong_depth = {"depth_pred_s0_b1hw": outputs["depth_pred_s0_b1hw"] * 1.05}
    assert L.compute_losses(wrong_depth, batch, _mv_cfg())["mv"].item() == pytest.approx(math.log(1.05), rel=0.2)


def test_multiview_occlusion_test():
    # the source moved sideways sees the far wall where the keyframe sees the box and vice versa
    srcs = [CUR @ _pose(tx=0.6)]
    batch, outputs = _scene(srcs, cur=CUR, scale=2)  # finer pixels: the box's silhouettes weigh less
    for mode, tol in (("bilinear", 2e-3), ("nearest", 6e-3)):
        with_test = L.compute_losses(outputs, batch, _mv_cfg(mv_sample_mode=mode))["mv"].item()
        without = L.compute_losses(outputs, batch, _mv_cfg(mv_sample_mode=mode, mv_occlusion_ratio=1e9))["mv"].item()
        assert with_test < tol, (mode, with_test)
        assert without > 0.05 and without > 10 * with_test, (mode, without)


def test_multiview_needs_source_depth():
    batch, outputs = _scene(SRC)
    del batch["src_depth_bs1hw"]
    with pytest.raises(ValueError, match="src_depth_bs1hw"):
        L.compute_losses(outputs, batch, L.LossConfig())
    assert "mv" not in L.compute_losses(outputs, batch, L.LossConfig(mv_weight=0.0))


# ---------------------------------------------------------------------------------------- normals

@pytest.mark.parametrize("exact", [False, True])
def test_sobel_normal_loss_tilted_plane(exact):
    K = _K_in()
    K0 = scale_intrinsics(K, 0.5, 0.5)
    cur = _pose()
    gt = _render(cur, K0, OUT_H, OUT_W, plane=((0.0, 0.0, 1.0), 2.5)).float()
    valid = torch.ones_like(gt, dtype=torch.bool)
    prev = 0.0
    for deg in (3.0, 8.0, 15.0):
        th = math.radians(deg)
        pred = _render(cur, K0, OUT_H, OUT_W, plane=((math.sin(th), 0.0, math.cos(th)), 2.5 * math.cos(th))).float()
        val = L.sobel_normal_loss(pred, gt, valid, K0[None].float(), exact=exact).item()
        if exact:  # the exact form recovers the planes' normals: 0.5 (1 - cos theta)
            assert val == pytest.approx(0.5 * (1 - math.cos(th)), rel=0.02)
        assert val > prev
        prev = val
    # SimpleRecon's blur reflects at the border (flattening the tilt there): compare the interior
    interior = torch.zeros_like(valid)
    interior[..., 3:-3, 3:-3] = True
    sr = L.sr_normal_loss(pred, gt, interior, K0[None].float()).item()
    assert sr == pytest.approx(0.5 * (1 - math.cos(th)), rel=0.02)


# ---------------------------------------------------------------------------------- virtual plane

def _tri(*pts):
    return torch.tensor(pts, dtype=torch.float32).view(1, 1, 3, 3)


def test_degeneracy_filters_by_hand():
    good = _tri((0, 0, 2), (0.5, 0.02, 2.1), (0.1, 0.6, 2.3))
    collinear = _tri((0, 0, 1), (0.1, 0.1, 1.1), (0.2, 0.2, 1.2))
    # interior angle of 20 degrees at P1 (< 30): near-collinear
    a = math.radians(20)
    sliver = _tri((0, 0, 2), (0.5, 0.0, 2.0), (0.3 * math.cos(a), 0.3 * math.sin(a), 2.0))
    ok40 = _tri((0, 0, 2), (0.5, 0.0, 2.0), (0.4 * math.cos(0.7), 0.4 * math.sin(0.7), 2.0))  # angles ~40/..
    too_close = _tri((0, 0, 2), (0.003, 0.001, 2.002), (0.001, 0.004, 2.001))
    # a large triangle that VNL's per-axis test rejects: one edge with small dx, one with small dy,
    # one with small dz (the Euclidean test accepts it)
    per_axis = _tri((0, 0, 2), (0.002, 0.5, 2.5), (0.5, 0.003, 2.5))
    behind = _tri((0, 0, 0.0), (0.5, 0.02, 2.1), (0.1, 0.6, 2.3))
    pts = torch.cat([good, collinear, sliver, ok40, too_close, per_axis, behind], 1)
    assert L.non_degenerate(pts).tolist() == [[True, False, False, True, False, False, False]]
    assert L.non_degenerate(pts, proximity="euclidean").tolist() == [[True, False, False, True, False, True, False]]


def _cube_rotations():
    return [_rot(0, 90)[:3, :3], _rot(2, 90)[:3, :3] @ _rot(0, 180)[:3, :3], _rot(1, -90)[:3, :3] @ _rot(2, 90)[:3, :3]]


def test_virtual_plane_invariant_to_rigid_motion():
    batch, outputs = _scene(SRC)
    gt = L.resize_nearest(batch["depth_b1hw"], (OUT_H, OUT_W))
    valid = L.depth_valid_mask(gt)
    idx, ok = L.sample_triplets(valid, 800, torch.Generator().manual_seed(0))
    assert valid.reshape(-1)[idx.reshape(-1)].all()  # only valid pixels sampled
    K0inv = invert_intrinsics(scale_intrinsics(batch["K_b44"], 0.5, 0.5)).double()
    torch.manual_seed(0)
    pred = gt.double() * (1 + 0.05 * torch.randn_like(gt.double()))
    P_gt = L.gather_points(backproject(gt.double(), K0inv), idx)
    P_pr = L.gather_points(backproject(pred, K0inv), idx)
    base, n_used = L.virtual_plane_loss_from_points(P_gt, P_pr, ok)
    assert base.item() > 0.01 and 100 < n_used < 800
    # the L1 norm and VNL's per-axis proximity test are tied to the axes, so the invariance is exact
    # for translations and the symmetry rotations of the cube (with any translation)
    for R in _cube_rotations():
        t = torch.tensor([0.7, -1.3, 2.1], dtype=torch.float64)
        moved = [(P @ R.T) + t for P in (P_gt, P_pr)]
        val, n2 = L.virtual_plane_loss_from_points(moved[0], moved[1], ok)
        assert n2 == n_used
        assert val.item() == pytest.approx(base.item(), rel=1e-9)


def test_virtual_plane_grows_with_tilt_known_answer():
    K0 = scale_intrinsics(_K_in(), 0.5, 0.5)
    cur = _pose()
    gt = _render(cur, K0, OUT_H, OUT_W, plane=((0.0, 0.0, 1.0), 2.0)).float()
    valid = torch.ones_like(gt, dtype=torch.bool)
    vals = []
    for deg in (0.0, 5.0, 10.0, 20.0):
        th = math.radians(deg)
        pred = _render(cur, K0, OUT_H, OUT_W, plane=((math.sin(th), 0.0, math.cos(th)), 2.0 * math.cos(th))).float()
        v = L.virtual_plane_loss(pred, gt, valid, K0[None].float(), generator=torch.Generator().manual_seed(1))
        # every triangle of the GT plane has normal +-(0,0,1), of the tilted plane +-(sin, 0, cos)
        assert v.item() == pytest.approx(math.sin(th) + 1 - math.cos(th), abs=2e-3)
        vals.append(v.item())
    assert vals == sorted(vals) and vals[0] < 1e-4


def test_virtual_plane_trim_and_seed():
    batch, outputs = _scene(SRC)
    pred = outputs["depth_pred_s0_b1hw"] * (1 + 0.05 * torch.randn(1, 1, OUT_H, OUT_W, generator=torch.Generator().manual_seed(0)))
    cfg = L.LossConfig(vp_seed=7, depth_weight=0, grad_weight=0, normal_weight=0, mv_weight=0)
    a = L.compute_losses({"depth_pred_s0_b1hw": pred}, batch, cfg)["vp"]
    b = L.compute_losses({"depth_pred_s0_b1hw": pred}, batch, cfg)["vp"]
    assert a.item() == b.item()
    c = L.compute_losses({"depth_pred_s0_b1hw": pred}, batch, L.LossConfig(vp_seed=8, depth_weight=0, grad_weight=0,
                                                                          normal_weight=0, mv_weight=0))["vp"]
    assert c.item() != a.item() and c.item() == pytest.approx(a.item(), rel=0.2)
    trimmed = L.compute_losses({"depth_pred_s0_b1hw": pred}, batch,
                               L.LossConfig(vp_seed=7, vp_trim=True, depth_weight=0, grad_weight=0, normal_weight=0,
                                            mv_weight=0))["vp"]
    assert trimmed.item() > a.item()  # the easiest 25% are dropped
    off = L.compute_losses({"depth_pred_s0_b1hw": pred}, batch, L.LossConfig(virtual_plane=False))
    assert "vp" not in off


# ------------------------------------------------------------------------------------------ total

def test_total_is_weighted_sum_with_paper_weights():
    batch, outputs = _scene(SRC)
    torch.manual_seed(0)
    outputs = {f"depth_pred_s{i}_b1hw": F.interpolate(outputs["depth_pred_s0_b1hw"], scale_factor=0.5**i,
                                                      mode="bilinear") * 1.05 for i in range(4)}
    cfg = L.LossConfig(vp_seed=0)
    assert (cfg.depth_weight, cfg.grad_weight, cfg.normal_weight, cfg.mv_weight, cfg.vp_weight) == (1, 1, 1, 0.2, 0.5)
    out = L.compute_losses(outputs, batch, cfg)
    expect = out["depth"] + out["grad"] + out["normal"] + 0.2 * out["mv"] + 0.5 * out["vp"]
    assert out["loss"].item() == pytest.approx(expect.item(), rel=1e-6)
    assert "sr_normal" not in out
    sr = L.compute_losses(outputs, batch, L.LossConfig.simplerecon())
    assert set(sr) == {"loss", "depth", "grad", "sr_normal", "mv"}
    assert sr["loss"].item() == pytest.approx((sr["depth"] + sr["grad"] + sr["sr_normal"] + 0.2 * sr["mv"]).item(),
                                              rel=1e-6)
    # four scales count with 1/2^i weights: s0 only is smaller
    s0 = L.compute_losses(outputs, batch, L.LossConfig(depth_num_scales=1, vp_seed=0))["depth"]
    assert s0.item() < out["depth"].item()


# -------------------------------------------------------------------------------------- real data

def test_multiview_on_icl_nuim_keyframe_tuple(icl_dir):
    """Real data: an online keyframe tuple of ICL-NUIM (exact synthetic GT): the GT depth as the
    prediction with the true poses scores near 0; a 3-degree pose error or a 3% depth error do not."""
    import numpy as np

    from monoprior.geometry import K_33_to_44
    from monoprior.io.frame_selection import select_online_tuples
    from monoprior.io.readers import read_sequence

    with warnings.catch_warnings():  # the reader warns that it skips frame 0 (no GT pose)
        warnings.simplefilter("ignore")
        seq = read_sequence(icl_dir)
    poses = np.stack([r.world_T_cam for r in seq.records])
    kf, srcs = select_online_tuples(poses)[20]
    fr, sf = seq[kf], [seq[s] for s in srcs[:3]]

    def t(x):
        return torch.as_tensor(np.asarray(x), dtype=torch.float32)

    K = K_33_to_44(t(fr.K_depth if fr.K_depth is not None else fr.K_color))
    batch = {"depth_b1hw": t(fr.depth)[None, None], "K_b44": K[None], "world_T_cam_b44": t(fr.world_T_cam)[None],
             "src_cam_T_world_bs44": torch.stack([invert_pose(t(f.world_T_cam)) for f in sf])[None],
             "src_K_bs44": K[None, None].repeat(1, len(sf), 1, 1),
             "src_depth_bs1hw": torch.stack([t(f.depth)[None] for f in sf])[None]}
    h, w = fr.depth.shape[0] // 2, fr.depth.shape[1] // 2
    pred = L.resize_nearest(batch["depth_b1hw"], (h, w))
    cfg = _mv_cfg()
    good = L.compute_losses({"depth_pred_s0_b1hw": pred}, batch, cfg)["mv"].item()
    assert good < 5e-3
    b2 = dict(batch)
    b2["src_cam_T_world_bs44"] = batch["src_cam_T_world_bs44"] @ _pose(ry=3.0)[None, None].float()
    assert L.compute_losses({"depth_pred_s0_b1hw": pred}, b2, cfg)["mv"].item() > 5 * good
    assert L.compute_losses({"depth_pred_s0_b1hw": pred * 1.03}, batch, cfg)["mv"].item() > 5 * good


def test_s0_terms_see_gt_where_the_prediction_pixels_are():
    """The s0 terms compare the prediction with GT at the same points: GT rendered at the input
    resolution (exact, integer pixel centres) scores lower than the same GT shifted by a quarter of
    an s0 pixel. (With GT taken by plain nearest resizing, fine pixel 2i, the shifted GT scored 0.)"""
    K = _K_in()
    K0 = scale_intrinsics(K, OUT_W / IN_W, OUT_H / IN_H)
    cur = _pose(tx=0.1, ty=-0.05, rx=6.0, ry=9.0)
    pred = _render(cur, K0, OUT_H, OUT_W).float()
    Ks = K.clone()
    Ks[0, 2] -= 0.5  # fine pixel u holds the depth seen at u + 0.5 (a quarter of an s0 pixel)
    Ks[1, 2] -= 0.5
    cfg = L.LossConfig(depth_weight=0.0, mv_weight=0.0, vp_seed=3)

    def s0_loss(gt_in):
        batch = {"image_b3hw": torch.zeros(1, 3, IN_H, IN_W), "depth_b1hw": gt_in.float(), "K_b44": K[None].float()}
        out = L.compute_losses({"depth_pred_s0_b1hw": pred}, batch, cfg)
        return out["grad"].item() + out["normal"].item() + out["vp"].item()

    aligned = s0_loss(_render(cur, K, IN_H, IN_W))
    shifted = s0_loss(_render(cur, Ks, IN_H, IN_W))
    assert aligned < 0.7 * shifted, (aligned, shifted)


def test_aligned_downsampling_is_the_block_mean_and_drops_incomplete_blocks():
    d = torch.arange(16, dtype=torch.float32).view(1, 1, 4, 4) / 4 + 1
    d[0, 0, 3, 3] = float("nan")
    out = L.common.downsample_depth_aligned(d, (2, 2))
    assert torch.allclose(out[0, 0, 0, 0], d[0, 0, :2, :2].mean())
    assert torch.isnan(out[0, 0, 1, 1]) and torch.isfinite(out[0, 0, 1, 0])
    with pytest.raises(ValueError, match="integer multiple"):
        L.common.downsample_depth_aligned(d, (3, 3))


def test_multiview_sample_at_gt_is_simplerecon_target():
    """SimpleRecon's target is the source GT where the keyframe's *GT* point projects, i.e. (unoccluded)
    that GT point's own depth in the source: on a tilted plane the loss of a scaled prediction equals
    mean |log z_gt_src - log z_pred_src| computed directly. The reprojection variant samples where the
    *predicted* point lands instead, which is another number."""
    from monoprior.geometry import backproject, invert_intrinsics, scale_intrinsics, transform_points

    srcs = [_pose(tx=0.5, ry=-6.0)]
    plane = ((0.8, -0.3, 1.0), 3.0)
    batch, outputs = _scene(srcs, box=False, plane=plane, cur=CUR, scale=2)
    s = 1.3
    pred = outputs["depth_pred_s0_b1hw"] * s
    h, w = pred.shape[-2:]
    in_h, in_w = batch["depth_b1hw"].shape[-2:]
    K0 = scale_intrinsics(batch["K_b44"].float(), w / in_w, h / in_h)
    src_T_cur = batch["src_cam_T_world_bs44"][:, 0] @ batch["world_T_cam_b44"]
    gt = outputs["depth_pred_s0_b1hw"]
    z_gt = transform_points(src_T_cur, backproject(gt, invert_intrinsics(K0)).reshape(1, 3, -1))[:, 2]
    z_pr = transform_points(src_T_cur, backproject(pred, invert_intrinsics(K0)).reshape(1, 3, -1))[:, 2]
    direct = (torch.log(z_gt) - torch.log(z_pr)).abs()
    got = {at: L.compute_losses({"depth_pred_s0_b1hw": pred}, batch,
                                _mv_cfg(mv_sample_mode="bilinear", mv_sample_at=at))["mv"].item()
           for at in ("gt", "prediction")}
    # the mask drops a few border pixels: compare with the mean over the pixels inside (most of them)
    assert got["gt"] == pytest.approx(direct.mean().item(), rel=0.03)
    assert abs(got["prediction"] - got["gt"]) > 0.1 * got["gt"]
    with pytest.raises(ValueError, match="mv_sample_at"):
        L.LossConfig(mv_sample_at="pred")
    assert L.LossConfig.simplerecon().mv_sample_at == "gt" and L.LossConfig().mv_sample_at == "gt"
