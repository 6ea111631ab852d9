"""Mesh metrics of a ``monoprior run`` output with and without multi-view consistency filtering.

    python scripts/filter_mesh_eval.py RUN_DIR [RUN_DIR ...] [--rel 0.05 --views 2 --window 3]
        [--average] [--photo ZNCC] [--pictures DIR] [--sweep | --sweep-photo]
    python scripts/filter_mesh_eval.py --hybrid NET_RUN GEO_RUN [NET_RUN GEO_RUN ...]

For each run folder (its ``run.json`` names the sequence, reader options such as ``start`` and the
fusion settings) the predicted depth PNGs of the run's frames are read in the run's order, resized
to the fusion resolution exactly as the run fuses them, and fused three ways with the run's fuser:
(a) unfiltered (the run's own behaviour), (b) filtered by :class:`monoprior.fusion.consistency.
ConsistencyFilter` in streaming order, and the reference mesh from the GT depth of the same frames.
Prints Accuracy / Completeness / Chamfer (cm), precision, recall and F-score at 5 cm of (a) and (b)
against the reference, plus the share of predicted pixels kept. ``--pictures DIR`` writes a render of
each mesh (``<run>_unfiltered.png``, ``<run>_filtered.png``, ``<run>_gt.png``). ``--sweep`` prints
the table for a small grid of filter settings instead (for tuning on training data only).
``--hybrid`` takes pairs of runs of the same part (the network, then ``--model geometric``) and
fuses both filtered depth streams together (both integrated, or one with the other filling its holes).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np



def load_run(run_dir: Path):
    """(sequence, fuse_hw, voxel, max_depth, frame entries in run order) of a run folder."""
    from monoprior.io.readers import read_sequence

    run = json.loads((run_dir / "run.json").read_text())
    fp = run["fingerprint"]
    seq = read_sequence(fp["sequence"], format=fp.get("format"), **(fp.get("reader_options") or {}))
    mc = fp["model_config"]
    fuse_hw = (int(mc["image_height"]) // 2, int(mc["image_width"]) // 2)
    entries = json.loads((run_dir / "frames.json").read_text())["frames"]
    return seq, fuse_hw, float(run["voxel_size"]), float(run["fusion_max_depth"]), entries


def prepare_frames(run_dir: Path):
    """Per predicted frame: (frame_id, depth at fusion res (NaN none), K there, world_T_cam, colour
    there, record, GT depth (as read, None without))."""
    from monoprior.evaluation.protocol import scale_K
    from monoprior.geometry import resize_nearest
    from monoprior.io.images import mm_to_m, read_mm_png
    from monoprior.pipeline.sinks import resize_area_rgb

    seq, fuse_hw, voxel, max_depth, entries = load_run(run_dir)
    by_id = {r.frame_id: r for r in seq.records}
    frames = []
    for e in entries:
        rec = by_id[e["frame_id"]]
        mm = read_mm_png(run_dir / "depth" / f"{rec.frame_id}.png")
        if mm is None:
            continue
        H, W = mm.shape
        K_f = scale_K(rec.K_color, (W, H), (fuse_hw[1], fuse_hw[0]))
        gt = seq.load_depth(rec) if rec.depth_path is not None else None
        frames.append((rec.frame_id, mm_to_m(resize_nearest(mm, fuse_hw)), K_f, rec.world_T_cam,
                       resize_area_rgb(seq.load_color(rec), fuse_hw), rec, gt))
    return frames, voxel, max_depth


def fuse(frames, depths, voxel, max_depth, with_color=True):
    from monoprior.evaluation.protocol import make_run_fuser

    fuser = make_run_fuser(voxel, max_depth, "cpu", with_color=with_color)
    for fr, d in zip(frames, depths):
        fuser.integrate(np.nan_to_num(d, nan=0.0), fr[2], fr[3], fr[4] if with_color else None)
    return fuser.extract_mesh()


def filtered_depths(frames, cfg):
    """Streaming filter over the frames in run order; returns the filtered maps in the same order."""
    from monoprior.fusion.consistency import ConsistencyFilter

    filt = ConsistencyFilter(cfg)
    out = {}
    for fr in frames:
        out.update(dict(filt.push(fr[0], fr[1], fr[2], fr[3], image=fr[4])))
    out.update(dict(filt.flush()))
    return [out[fr[0]] for fr in frames]


def reference(frames, voxel, max_depth):
    """What `run` scores its mesh against: ``(the mesh of the frames' full-resolution GT depth at the
    reference voxel size, their visibility)`` (``voxel``, the run's, is not used for it)."""
    from monoprior.evaluation.protocol import GTReference

    ref = GTReference(max_depth, "cpu")
    for fr in frames:
        if fr[6] is not None:
            ref.integrate(fr[5], fr[6])
    return ref.extract_mesh(), ref.visibility


def metrics_row(mesh, ref, kept=None):
    """Mesh metrics as `run` computes them (``protocol.mesh_result``: accuracy, precision and F over the
    predicted points the GT depth sees) against ``ref`` (:func:`reference`), and (``all_*``) accuracy /
    precision / F over every predicted point (metrics.json "all_points")."""
    from monoprior.evaluation.mesh import sampled_mesh_metrics

    gt, vis = ref
    a = sampled_mesh_metrics(mesh, gt, vis)
    v = a["all_points"]
    return {"acc_cm": 100 * a["acc"], "comp_cm": 100 * a["comp"], "chamfer_cm": 100 * a["chamfer"],
            "precision": a["precision"], "recall": a["recall"], "fscore": a["fscore"], "kept": kept,
            "all_acc_cm": 100 * v["acc"], "all_precision": v["precision"], "all_fscore": v["fscore"]}


def print_table(rows: list[tuple[str, dict]]) -> None:
    print("| run | depth | kept px | Acc cm | Comp cm | Chamfer cm | Prec | Recall | F@5cm | every point: Acc cm | Prec | F |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, r in rows:
        kept = "" if r.get("kept") is None else f"{100 * r['kept']:.1f}%"
        print(f"| {name} | {r['label']} | {kept} | {r['acc_cm']:.1f} | {r['comp_cm']:.1f} | {r['chamfer_cm']:.1f} | "
              f"{r['precision']:.3f} | {r['recall']:.3f} | {r['fscore']:.3f} | {r['all_acc_cm']:.1f} | "
              f"{r['all_precision']:.3f} | {r['all_fscore']:.3f} |")
    sys.stdout.flush()


def hybrid_rows(net_dir: Path, geo_dir: Path, cfg) -> list[tuple[str, dict]]:
    """Both estimators' filtered depth of the same keyframes fused together: each alone, both
    integrated, and one per pixel with the other filling its holes (``--hybrid``)."""
    from monoprior.evaluation.protocol import make_run_fuser

    fn, voxel, max_depth = prepare_frames(net_dir)
    fg = {f[0]: f for f in prepare_frames(geo_dir)[0]}
    fn = [f for f in fn if f[0] in fg]
    fg = [fg[f[0]] for f in fn]
    ref = reference(fn, voxel, max_depth)
    dn, dg = filtered_depths(fn, cfg), filtered_depths(fg, cfg)
    both = make_run_fuser(voxel, max_depth, "cpu")
    for f, a, b in zip(fn, dn, dg):
        both.integrate(np.nan_to_num(a), f[2], f[3], f[4])
        both.integrate(np.nan_to_num(b), f[2], f[3], f[4])
    variants = [("network filtered", fuse(fn, dn, voxel, max_depth)), ("geometric filtered", fuse(fg, dg, voxel, max_depth)),
                ("both integrated", both.extract_mesh()),
                ("geometric, holes from the network", fuse(fn, [np.where(np.isfinite(b), b, a) for a, b in zip(dn, dg)], voxel, max_depth)),
                ("network, holes from geometric", fuse(fn, [np.where(np.isfinite(a), a, b) for a, b in zip(dn, dg)], voxel, max_depth))]
    return [(f"{net_dir.name} + {geo_dir.name}", {**metrics_row(m, ref), "label": k}) for k, m in variants]


def main(argv=None) -> int:
    from monoprior.fusion.consistency import ConsistencyConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="output folders of monoprior run (with GT depth)")
    d = ConsistencyConfig()
    ap.add_argument("--rel", type=float, default=d.rel_threshold, help="relative depth threshold")
    ap.add_argument("--views", type=int, default=d.min_views, help="agreeing neighbours needed (k)")
    ap.add_argument("--window", type=int, default=d.window, help="neighbours before and after")
    ap.add_argument("--average", action=argparse.BooleanOptionalAction, default=d.average, help="average agreeing depths")
    ap.add_argument("--photo", type=float, default=d.photometric_threshold,
                    help="photometric check: ZNCC threshold (default: off)")
    ap.add_argument("--min-texture", type=float, default=d.min_texture, help="photometric check: least grey-level std")
    ap.add_argument("--pictures", type=Path, default=None, help="write mesh renders (PNG) here")
    ap.add_argument("--sweep", action="store_true", help="a grid of settings (tune on training data only)")
    ap.add_argument("--hybrid", action="store_true",
                    help="runs come in pairs: NETWORK_RUN GEOMETRIC_RUN (monoprior run --model geometric) of the same "
                         "sequence part; fuse both filtered depth streams together")
    ap.add_argument("--sweep-photo", action="store_true",
                    help="a grid of photometric settings on the given geometric ones (tune on training data only)")
    args = ap.parse_args(argv)

    if args.sweep:
        grid = [ConsistencyConfig(rel_threshold=r, min_views=k, window=w, average=a)
                for r, k, w, a in itertools.product((0.02, 0.05, 0.1), (1, 2, 3), (2, 3, 4), (False, True)) if k <= 2 * w]
    elif args.sweep_photo:
        grid = [ConsistencyConfig(rel_threshold=args.rel, min_views=k, window=args.window, average=args.average,
                                  photometric_threshold=p, min_texture=t)
                for p, t, k in itertools.product((None, 0.3, 0.5, 0.7), (0.01, 0.03), (2, 3)) if p is not None or t == 0.01]
    else:
        grid = [ConsistencyConfig(rel_threshold=args.rel, min_views=args.views, window=args.window, average=args.average,
                                  photometric_threshold=args.photo, min_texture=args.min_texture)]
    if args.hybrid:
        if len(args.runs) % 2:
            ap.error("--hybrid takes the run folders in pairs: NETWORK_RUN GEOMETRIC_RUN ...")
        rows = [r for a, b in zip(args.runs[::2], args.runs[1::2]) for r in hybrid_rows(a, b, grid[0])]
        print_table(rows)
        return 0
    rows = []
    for run in args.runs:
        frames, voxel, max_depth = prepare_frames(run)
        if not frames or frames[0][6] is None:
            print(f"{run}: no predicted frames with GT depth", file=sys.stderr)
            continue
        ref = reference(frames, voxel, max_depth)
        raw = [fr[1] for fr in frames]
        n_raw = sum(int(np.isfinite(x).sum()) for x in raw)
        base = fuse(frames, raw, voxel, max_depth)
        rows.append((run.name, {**metrics_row(base, ref, 1.0), "label": "unfiltered"}))
        meshes = {"unfiltered": base, "gt": ref[0]}
        for cfg in grid:
            filt = filtered_depths(frames, cfg)
            mesh = fuse(frames, filt, voxel, max_depth)
            kept = sum(int(np.isfinite(x).sum()) for x in filt) / max(n_raw, 1)
            label = (f"filtered (rel {cfg.rel_threshold}, k {cfg.min_views}, window {cfg.window}{', avg' if cfg.average else ''}"
                     + (f", ZNCC {cfg.photometric_threshold} tex {cfg.min_texture}" if cfg.photometric_threshold is not None else "") + ")")
            rows.append((run.name, {**metrics_row(mesh, ref, kept), "label": label}))
            meshes["filtered"] = mesh
        if args.pictures is not None and len(grid) == 1:  # a sweep's meshes would overwrite each other
            from PIL import Image

            from monoprior.evaluation.report import render_mesh_view, up_from_trajectory

            args.pictures.mkdir(parents=True, exist_ok=True)
            up = up_from_trajectory([fr[3] for fr in frames])
            for k, m in meshes.items():
                Image.fromarray(render_mesh_view(m, size=(640, 480), up_world=up)).save(args.pictures / f"{run.name}_{k}.png")
    print_table(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
