#!/usr/bin/env python
"""The view averaging's settings (``monoprior run --view-window / --view-rel``) on the validation sets:
results/view_average.json, the table of docs/filtering.md ("Averaging over views").

    OMP_NUM_THREADS=1 python scripts/view_average_sweep.py [--runs runs/estimators] [--rows hybrid-frame,network,...]

Reads the run folders that ``scripts/estimators.py`` keeps (``RUNS/<row>/<set>/<sequence>/``): each
keyframe's own depth (``depth_single/``, or ``depth/`` of a ``--view-window 0`` run), averages it over
its neighbours with :func:`monoprior.fusion.consistency.view_average_config` for every window and
threshold (the ``--grid`` row; the other rows off and at the default 8 / 0.3), at the model's output grid as the run does, and scores the maps with the run's protocol
(:func:`monoprior.evaluation.protocol.evaluate_outputs`). Validation sets only: the folders of the test
sets (``configs/test_sets.json``) are never read, so the choice cannot see them.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def single_maps(run: Path) -> tuple[str, list[str]]:
    """``(folder of each keyframe's own maps, frame ids in order)`` of one run folder."""
    ids = [e["frame_id"] for e in json.loads((run / "frames.json").read_text())["frames"]]
    folder = "depth_single" if (run / "depth_single").is_dir() else "depth"
    if folder == "depth":
        fp = json.loads((run / "run.json").read_text())["fingerprint"]
        if "view_average_config" in fp:
            raise SystemExit(f"{run}: an averaged run without depth_single/")
    return folder, ids


def run_views(run: Path) -> dict:
    """What one run folder's view averaging was given, read back: ``seq`` (the sequence as the run read
    it: its resolved reader options, so ``--smooth-poses auto`` as resolved), ``reader`` (its
    ReaderConfig), ``recs`` (frame id -> record), ``ids`` (the keyframes in order), ``maps`` (each
    keyframe's own mm map), ``hw`` (the run's fusion grid, the model's s0) and ``frames`` (the
    ``(frame_id, depth_m, K_33, world_T_cam)`` that the run's ViewAverageStage was pushed)."""
    from monoprior.evaluation.protocol import scale_K
    from monoprior.io.images import read_mm_png
    from monoprior.io.readers import read_sequence
    from monoprior.io.readers.options import ReaderConfig
    from monoprior.pipeline.sinks import mm_at

    run_json = json.loads((run / "run.json").read_text())
    cfg, fp = run_json["config"], run_json["fingerprint"]
    rc = ReaderConfig(**cfg.get("reader", {}))
    # the poses the run used: its resolved reader options (--smooth-poses auto resolved), else the given ones
    opts = fp["reader_options"] if isinstance(fp.get("reader_options"), dict) else rc.read_options()
    seq = read_sequence(cfg["sequence"], format=rc.format, **opts)
    recs = {r.frame_id: r for r in seq.records}
    folder, ids = single_maps(run)
    maps = [read_mm_png(run / folder / f"{i}.png") for i in ids]
    mc = fp["model_config"]
    hw = (int(mc["image_height"]) // 2, int(mc["image_width"]) // 2)  # the run's fusion grid (the model's s0)
    H, W = maps[0].shape
    frames = [(i, mm_at(m, hw), scale_K(recs[i].K_color, (W, H), (hw[1], hw[0])), recs[i].world_T_cam)
              for i, m in zip(ids, maps)]
    return {"seq": seq, "reader": rc, "config": cfg, "recs": recs, "ids": ids, "maps": maps, "hw": hw, "frames": frames}


def score(run: Path, window: int, rel: float, space: str = "depth") -> dict:
    """The run's depth metrics of ``run``'s own maps averaged with ``window`` / ``rel`` in ``space``
    (window 0: as they are)."""
    from monoprior.evaluation.protocol import evaluate_outputs
    from monoprior.fusion.consistency import filter_depth_sequence, view_average_config
    from monoprior.geometry import resize_nearest
    from monoprior.io.images import depth_to_uint16_mm, write_mm_png

    v = run_views(run)
    cfg, rc, ids, maps = v["config"], v["reader"], v["ids"], v["maps"]
    if window:
        H, W = maps[0].shape
        maps = [resize_nearest(depth_to_uint16_mm(np.nan_to_num(d, nan=0.0)), (H, W))
                for _, d in filter_depth_sequence(v["frames"], view_average_config(window, rel, space))]
    with tempfile.TemporaryDirectory() as td:
        td = Path(td)
        (td / "depth").mkdir()
        shutil.copy(run / "run.json", td / "run.json")
        for i, m in zip(ids, maps):
            write_mm_png(td / "depth" / f"{i}.png", m)
        r = evaluate_outputs(cfg["sequence"], str(td), format=rc.format, reader_options=rc.read_options())
    p = r["depth"]["prediction"]
    return {"abs_rel": p["abs_rel"], "delta_125": p["delta_125"], "frames": r["num_frames"]}


def main(argv=None) -> int:
    import torch

    from monoprior.evaluation.results import save_result
    from monoprior.pipeline.validation import test_set_names

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default=str(REPO / "runs" / "estimators"))
    ap.add_argument("--rows", default="hybrid-frame,network,geometric,hybrid-frame-adapt",
                    help="estimators.py rows whose runs to read (their own maps)")
    ap.add_argument("--grid", default="hybrid-frame", help="the row that gets every window and threshold")
    ap.add_argument("--windows", default="0,2,3,5,8,12,16")
    ap.add_argument("--rels", default="0.05,0.1,0.2,0.3,0.5,1.0")
    ap.add_argument("--spaces", default="depth",
                    help="comma-separated spaces of the mean (depth, log, inverse: ConsistencyConfig.average_space)")
    ap.add_argument("--out", default=str(REPO / "results"))
    ap.add_argument("--name", default="view_average", help="the result's name (results/NAME.json)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    test_sets = test_set_names(REPO)
    out = []
    for row in args.rows.split(","):
        row_dir = Path(args.runs) / row
        for set_dir in sorted(p for p in (row_dir.iterdir() if row_dir.is_dir() else ()) if p.is_dir()):
            if set_dir.name in test_sets:
                continue  # the test set chooses nothing
            for run in sorted(p for p in set_dir.iterdir() if (p / "run.json").is_file()):
                settings = [(int(w), float(rel)) for w in args.windows.split(",") for rel in
                            (args.rels.split(",") if int(w) else ["0"])] if row == args.grid else [(0, 0.0), (8, 0.3)]
                spaces = args.spaces.split(",")
                for w, rel, space in [(w, rel, sp) for w, rel in settings for sp in (spaces if w else spaces[:1])]:
                    out.append({"row": row, "set": set_dir.name, "sequence": run.name, "window": w, "rel": rel,
                                **({"space": space} if w else {}), **score(run, w, rel, space)})
                    print(json.dumps(out[-1]), flush=True)
    given = [f"--{k} {getattr(args, k)}" for k in ("rows", "grid", "windows", "rels", "spaces", "name")
             if getattr(args, k) != ap.get_default(k)]  # the options that chose what was measured (not where it read and wrote)
    # a (row, set) whose run folders are not under --runs keeps its stored entries (e.g. only one set's runs
    # were measured again); the ones read here replace theirs
    prev = Path(args.out) / f"{args.name}.json"
    read = {(e["row"], e["set"]) for e in out}
    kept = [e for e in (json.loads(prev.read_text())["data"]["rows"] if prev.is_file() else [])
            if (e["row"], e["set"]) not in read and e["row"] in args.rows.split(",")]
    if kept:
        print(f"kept the stored entries of {sorted({(e['row'], e['set']) for e in kept})} (no run folders here)", flush=True)
    save_result(Path(args.out), args.name, {"rows": kept + out}, command=" ".join(["python scripts/view_average_sweep.py", *given]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
