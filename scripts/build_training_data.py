#!/usr/bin/env python
"""Build the training / validation data of this machine (configs/data_split.json) into ``data/``.

    python scripts/build_training_data.py [--split configs/data_split.json] [--out data] [--no-prior]

Writes (all in the dvmvs layout at the lite model's input size, 256x192; ``data/`` is gitignored and
nothing here is committed):

* ``icl_kt2_train`` / ``icl_kt2_val``: ICL-NUIM living room kt2 from ../shared/data, a **temporal
  split** (the last quarter of the posed trajectory is validation only). Images are resized with the
  training loader's antialiased bilinear resize, GT depth with its nearest resampling; frame ids are
  the ICL image numbers, zero-padded;
* ``tum_fr1xyz_train`` / ``tum_fr1xyz_val``: TUM RGB-D fr1_xyz (real Kinect), the same way: the
  first 70 % of its posed frames train, the last 30 % validate (read through the TUM reader, so its
  undistortion applies); frame ids are positions, ``source_frames.txt`` maps them to timestamps;
* ``synth_train/scene_*`` and ``synth_val/scene_*``: procedural rooms from ``monoprior synth``
  (validation scenes use other scene indices, so other rooms), a share of their textured surfaces
  with the real DTD photos of ../shared/data/textures_dtd (``--textures``, ``--photo-share``);
* ``replica/office0_mesh``: the Replica office0 mesh ray cast along its trajectory (``monoprior synth
  --mesh --poses``), training only;
* ``single_train/<source>_<frame>_v<k>``: multi-view tuples synthesised from single real RGB-D
  frames (Watson et al.; ``monoprior synth --from-rgbd``): the training parts of TUM and ICL (every
  k-th frame), Replica's 4, ScanNet's 3 and Redwood's 5 frames (several paths each; not 3DMatch's,
  which show the test room); each folder is one 8-view tuple (``single_view.json`` names its
  keyframe), training only;
* ``synth_far_val/scene_*`` (validation only) and ``synth_far_train/scene_*`` (the far-planes
  experiment's training only): procedural halls 9-14 m across, other scene indices each;
* ``train_sequences.txt`` / ``val_sequences.txt``: sequence list files for ``data.sequences``, and one
  ``<name>.txt`` per ``experiment_lists`` entry (an experiment's training list, e.g.
  ``train_sequences_far.txt``);
* ``tuples_train.txt`` / ``tuples_val.txt``: the DeepVideoMVS crawler's training tuples (SimpleRecon
  format) and the online (test-protocol) keyframe tuples of the validation sequences;
* ``prior_cache/``: the FastDepth prior of **every** frame (a :class:`monoprior.priors.PriorCache`,
  keyed as training looks it up), unless ``--no-prior``;
* ``manifest.json``: what was built (frames, tuples, seconds).

Each step is skipped when its output is complete, so re-running resumes.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from monoprior.training import datasplit as ds  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SPLIT = REPO / ds.SPLIT_FILE


def _complete(folder: Path, frames: int) -> bool:
    return (folder / "poses.txt").is_file() and (folder / "K.txt").is_file() and \
        len(list((folder / "images").glob("*.png"))) == frames


def write_real_frames(seq, indices, out: Path, width: int, height: int, frame_id) -> tuple[list[str], list]:
    """Frames ``indices`` of a real sequence in the dvmvs layout at ``width`` x ``height``: images with
    the training loader's antialiased bilinear resize, GT depth with its nearest resampling (through
    the reader, so its undistortion and depth registration apply). ``source_frames.txt`` maps the
    written ids to the source's. Returns (ids, skipped frame ids)."""
    import warnings

    from monoprior.io.atomic import write_text_atomic
    from monoprior.io.errors import InputError
    from monoprior.io.writers import write_dvmvs_frame, write_dvmvs_poses
    from monoprior.training.data import load_frame_at_size, tensor_to_image

    ids, poses, src_ids, skipped, K_out = [], [], [], [], None
    for i in indices:
        try:
            fr, image, K, depth = load_frame_at_size(seq, i, width, height)
        except InputError as e:  # one corrupt frame is skipped with a warning
            warnings.warn(f"{e}: frame skipped", stacklevel=2)
            skipped.append(seq.records[i].frame_id)
            continue
        img = tensor_to_image(image)
        depth = None if depth is None else depth[0].numpy()
        fid = frame_id(i, fr.frame_id)
        write_dvmvs_frame(out, fid, img, depth, None, compress_level=1)
        ids.append(fid)
        poses.append(fr.world_T_cam)
        src_ids.append(str(fr.frame_id))
        K_out = K[:3, :3].numpy()
    if ids:
        write_dvmvs_poses(out, ids, poses, K_out)
        write_text_atomic(out / "source_frames.txt", "".join(f"{a} {b}\n" for a, b in zip(ids, src_ids)))
    return ids, skipped


def build_temporal(split: ds.DataSplit, root: Path, width: int, height: int) -> dict:
    """The real sequences cut in time (ICL-NUIM kt2: last 25 % validation; TUM fr1_xyz: last 30 %)."""
    import warnings

    from monoprior.io.readers import read_sequence

    info = {}
    for key, c in split.temporal.items():
        src = ds.resolve(REPO, c.source)
        if not src.is_dir():
            print(f"{key}: {src} not found: skipped", file=sys.stderr)
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # frames without a pose, reported by the reader
            seq = read_sequence(src)
        for name, idx in c.parts(len(seq)).items():
            out = root / name
            info[name] = {"frames": len(idx), "source": key,
                          "source_frames": [seq.records[idx[0]].frame_id, seq.records[idx[-1]].frame_id]}
            if _complete(out, len(idx)):
                continue
            _, skipped = write_real_frames(seq, idx, out, width, height,
                                           lambda i, fid, c=c: c.data_frame_id(fid, i))
            if skipped:
                info[name].update(frames=len(idx) - len(skipped), skipped=skipped)
    return info


def _synth_photo_dir(folder: Path):
    """The photo folder a written room was textured with (None: procedural only; "?": not a room)."""
    import json

    try:
        return json.loads((folder / "synth.json").read_text(encoding="utf-8")).get("photo_dir")
    except (OSError, ValueError):
        return "?"


def build_synthetic(split: ds.DataSplit, root: Path, width: int, height: int, threads: int) -> dict:
    from monoprior.cli.main import main as cli

    c = split.synthetic
    if c is None:
        return {}
    info = {}
    photos = []
    if c.textures:
        tex = ds.resolve(REPO, c.textures)
        if tex.is_dir():
            photos = ["--textures", str(tex.resolve()), "--photo-share", str(c.photo_share)]
        else:
            print(f"texture photos not found at {tex}: rooms use procedural textures only", file=sys.stderr)
    halls = ["--room-size", *map(str, c.far_room_size), "--room-height", *map(str, c.far_room_height)]
    for part in ("train", "val") + tuple(p for p in ("far_val", "far_train") if getattr(c, f"{p}_dir")):
        out = root / getattr(c, f"{part}_dir")
        n, start, frames = (int(getattr(c, f"{part}_{k}")) for k in ("scenes", "start_index", "frames"))
        for i in range(start, start + n):
            folder = out / f"scene_{i:04d}"
            if not _complete(folder, frames) or _synth_photo_dir(folder) != (photos[1] if photos else None):
                rc = cli(["synth", "--out", str(out), "--scenes", "1", "--start-index", str(i), "--frames", str(frames),
                          "--seed", str(c.seed), "--size", f"{width}x{height}", "--threads", str(threads), "--quiet"]
                         + photos + (halls if part.startswith("far_") else []))
                if rc:
                    raise SystemExit(f"monoprior synth failed ({rc}) for scene {i}")
            info[f"{out.name}/{folder.name}"] = {"frames": frames}
    return info


def build_replica(split: ds.DataSplit, root: Path, width: int, height: int, threads: int) -> dict:
    from monoprior.cli.main import main as cli

    c = split.replica
    if c is None:
        return {}
    mesh, poses = ds.resolve(REPO, c.mesh), ds.resolve(REPO, c.poses)
    if not (mesh.is_file() and poses.is_file()):
        print(f"Replica mesh/poses not found ({mesh}, {poses}): skipped", file=sys.stderr)
        return {}
    out = root / c.dir
    folder = out / mesh.stem
    frames = int(c.frames)
    if not _complete(folder, frames):
        fx, fy, cx, cy = (str(v) for v in c.K_at_size)
        rc = cli(["synth", "--mesh", str(mesh), "--poses", str(poses), "--out", str(out), "--size", f"{width}x{height}",
                  "--K", fx, fy, cx, cy, "--stride", str(c.stride), "--frames", str(frames), "--threads", str(threads),
                  "--quiet"])
        if rc:
            raise SystemExit(f"monoprior synth --mesh failed ({rc})")
    return {f"{out.name}/{folder.name}": {"frames": frames}}


def build_single_view(split: ds.DataSplit, root: Path, width: int, height: int) -> dict:
    """Multi-view tuples from single real RGB-D frames (``single_view`` of the split): TUM / ICL frames
    from their written training parts (never a validation tail), the small real sets whole."""
    import warnings

    from monoprior.io.readers import read_sequence
    from monoprior.synthetic.from_rgbd import SingleViewConfig, write_tuples_from_frames
    from monoprior.training.data import rgbd_frames_at_size

    c = split.single_view
    if c is None:
        return {}
    cfg = SingleViewConfig(views=int(c.views), baseline=tuple(float(v) for v in c.baseline_m))
    out = root / c.dir
    info = {}
    for s in c.sources:
        if s.train_part_of is not None:
            src = root / split.temporal[s.train_part_of].train_dir
            fmt = "dvmvs"
        else:
            src, fmt = ds.resolve(REPO, s.source), None
        if not src.is_dir():
            print(f"single-view source {s.name}: {src} not found: skipped", file=sys.stderr)
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            seq = read_sequence(src, format=fmt)
        t = time.perf_counter()
        frames = rgbd_frames_at_size(seq, range(0, len(seq), int(s.every)), width, height, name=s.name)
        recs, counts = write_tuples_from_frames(frames, out, cfg, int(c.seed), int(s.variants))
        info[f"{out.name}/{s.name}_*"] = {"source_frames": counts["frames"], "tuples": counts["tuples"],
                                             "frames": counts["tuples"] * cfg.views, "skipped": counts["skipped"],
                                             "seconds": round(time.perf_counter() - t, 1)}
        print(f"single-view {s.name}: {counts['tuples']} tuples from {counts['frames']} frames in "
              f"{time.perf_counter() - t:.1f} s", file=sys.stderr)
    return info


def write_tuples(split: ds.DataSplit, root: Path, num_sources: int = 7) -> dict:
    """Crawler tuples of the training sequences, online keyframe tuples of the validation ones."""
    from monoprior.io.frame_selection import select_online_tuples, tuples_to_records, write_tuple_file
    from monoprior.io.readers import read_sequence
    from monoprior.training.data import crawl_sequence

    counts = {}
    recs = []
    for f in split.train_folders(root):
        seq = read_sequence(f, format="dvmvs")
        t = crawl_sequence(seq, num_sources)  # a single-view tuple folder gives its own tuple
        rel = f.relative_to(root)
        key = f"train/{rel.parent}/*" if (f / "single_view.json").is_file() else f"train/{rel}"
        counts[key] = counts.get(key, 0) + len(t)
        recs += tuples_to_records(seq.name, t, seq.frame_ids)
    write_tuple_file(root / "tuples_train.txt", recs)
    recs = []
    for f in split.val_folders(root):
        seq = read_sequence(f, format="dvmvs")
        t = [(kf, s) for kf, s in select_online_tuples(seq.poses(), num_sources=num_sources, seed=0)]
        counts[f"val/{f.relative_to(root)}"] = len(t)
        recs += tuples_to_records(seq.name, t, seq.frame_ids)
    write_tuple_file(root / "tuples_val.txt", recs)
    return counts


def kinds_summary(root: Path, tuples: dict) -> dict:
    """Per top-level folder of ``root`` (a kind of data): sequences, frames, tuples, MB on disk."""
    out = {}
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        files = [f for f in d.rglob("*") if f.is_file()]
        seqs = {f.parent.parent for f in files if f.parent.name == "images"}
        n_t = sum(v for k, v in tuples.items() if k.split("/")[1] == d.name)  # keys: train|val/<kind>[/...]
        out[d.name] = {"sequences": len(seqs), "frames": sum(1 for f in files if f.parent.name == "images"),
                       "tuples": n_t, "MB": round(sum(f.stat().st_size for f in files) / 2**20, 1)}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1].strip())
    ap.add_argument("--split", default=str(SPLIT), help="split config (default configs/data_split.json)")
    ap.add_argument("--out", default=None, help="output folder (default: the split's root, data/)")
    ap.add_argument("--no-prior", action="store_true", help="do not fill the FastDepth prior cache")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import torch

    from monoprior.io.atomic import write_json_atomic

    torch.set_num_threads(args.threads)
    split = ds.load_split(args.split)
    root = split.data_root(REPO, args.out)
    root.mkdir(parents=True, exist_ok=True)
    width, height = (int(v) for v in split.image_size)
    t0 = time.perf_counter()
    manifest = {"split": str(Path(args.split).resolve()), "image_size": [width, height], "sequences": {}}
    for step, fn in (("real (temporal splits)", lambda: build_temporal(split, root, width, height)),
                     ("synthetic", lambda: build_synthetic(split, root, width, height, args.threads)),
                     ("replica", lambda: build_replica(split, root, width, height, args.threads)),
                     ("single-view tuples", lambda: build_single_view(split, root, width, height))):
        t = time.perf_counter()
        manifest["sequences"].update(fn())
        print(f"{step}: {time.perf_counter() - t:.1f} s", file=sys.stderr)
    train, val = split.train_folders(root), split.val_folders(root)
    ds.write_list(root / "train_sequences.txt", train)
    ds.write_list(root / "val_sequences.txt", val)
    for name, entries in split.experiment_lists.items():  # an experiment's training list (never the shipped one)
        ds.write_list(root / f"{name}.txt", ds.expand(root, entries))
    manifest["train"] = [str(p.relative_to(root)) for p in train]
    manifest["val"] = [str(p.relative_to(root)) for p in val]
    manifest["tuples"] = write_tuples(split, root)
    if not args.no_prior:
        from monoprior.training.data import PriorStore

        w = ds.resolve(REPO, split.prior.weights)
        if not w.is_file():
            print(f"FastDepth weights not found at {w}: prior cache not filled", file=sys.stderr)
        else:
            t = time.perf_counter()
            store = PriorStore(split.prior.name, ds.resolve(REPO, split.prior.cache), width, height, str(w), "cpu")
            n = ds.fill_prior_cache(store, train + val, width, height)
            manifest["prior_frames_computed"] = n
            print(f"prior cache: {n} frames computed in {time.perf_counter() - t:.1f} s", file=sys.stderr)
    manifest["seconds"] = round(time.perf_counter() - t0, 1)
    manifest["kinds"] = kinds_summary(root, manifest["tuples"])
    for k, v in manifest["kinds"].items():
        print(f"{k:<18} {v['sequences']:>5} seq {v['frames']:>6} frames {v['tuples']:>5} tuples {v['MB']:>8.1f} MB")
    write_json_atomic(root / "manifest.json", manifest)
    print(f"data built under {root} in {manifest['seconds']} s: {len(train)} train and {len(val)} val sequences; "
          f"tuples {manifest['tuples']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
