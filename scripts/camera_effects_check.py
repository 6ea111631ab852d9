#!/usr/bin/env python
"""Camera effects check: does run's default keep what its adaptation gains when the frames carry a real
camera's effects?

Run's default adapts the network to the sequence with a photometric reprojection loss (SSIM + L1 between
the keyframe and its warped sources) beside the sweep's pseudo-labels. A camera's auto-exposure and
white balance change the frames' brightness and colour from one frame to the next, which such a loss
reads as a mismatch; the renders of the validation rooms have none of it, and on the one real video of
the default rule whose adaptation is not refused by its gate (the iPhone capture) the exposure is
unknown. The question, written down before any cell was measured:

- ``fresh_rooms_g``: the six procedural rooms of fresh batch G (scene indices 7036-7041, made on first use
  as ``scripts/clip_gate.py`` makes its rooms), exact poses, as rendered;
- ``fresh_rooms_g_effects``: the same rooms with per-frame camera effects (:func:`camera_effects`, seeded
  per room): auto-exposure drifting as an AR(1) walk of about a tenth of a stop per frame within
  +-0.7 stops, white balance drifting by a few per cent, vignetting, shot and read noise, JPEG at
  quality 80; applied in linear light (gamma 2.2), written under ``data/synth_fresh_effects/``; depth,
  poses and intrinsics as rendered.

Rows: run's default (``DEFAULT_ROW``, adapted), ``--no-adapt`` (``FALLBACK_ROW``: the same without its
adaptation) and the plane sweep. The rule: the adaptation's gain (``--no-adapt``'s AbsRel minus the
default's) on the rooms with effects is at least half its gain on the rooms as rendered, and positive, at
three decimals; then nothing changes. Otherwise the photometric term is flagged: a change to it (e.g. a
per-source brightness and colour fit before the loss) is to be decided on another batch. It chooses
nothing else, and no test set is read.

It kept the adaptation: its gain 0.021 on the rooms as rendered, 0.027 with the effects (the default 0.139
and 0.127, ``--no-adapt`` 0.160 and 0.154; every row is a little better with the effects, the sweep
included: the noise textures the rooms' flat walls). Nothing changes.

    OMP_NUM_THREADS=1 python scripts/camera_effects_check.py [--rows a,b] [--sets fresh_rooms_g,fresh_rooms_g_effects]

Writes results/camera_effects_check.json (per row and set the protocol's AbsRel, δ<1.25, scale MAD, and
the adaptation's record per room) and prints the rule's outcome. Resumes: a measured cell is kept;
processes measuring other rows or sets into it keep each other's cells.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
EFFECTS = REPO / "data" / "synth_fresh_effects"  # the rooms with effects (data/ is not committed)
SETS = ("fresh_rooms_g", "fresh_rooms_g_effects")
GAMMA = 2.2


def camera_effects(images: list[np.ndarray], seed: int) -> list[np.ndarray]:
    """The frames (uint8 RGB, in order) as a consumer camera would deliver them (module docstring): a
    temporally correlated exposure and white balance, a fixed vignetting, per-pixel noise and JPEG."""
    from io import BytesIO

    from PIL import Image

    rng = np.random.default_rng(int(seed))
    h, w = images[0].shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    vignette = (1.0 - 0.25 * r2)[..., None]
    stops, wb = rng.uniform(-0.3, 0.3), rng.uniform(-0.03, 0.03, size=2)
    out = []
    for img in images:
        stops = float(np.clip(0.85 * stops + rng.normal(0.0, 0.1), -0.7, 0.7))
        wb = np.clip(0.9 * wb + rng.normal(0.0, 0.01, size=2), -0.08, 0.08)
        gain = (2.0 ** stops) * np.exp(np.array([wb[0], 0.0, wb[1]]))
        x = (img.astype(np.float64) / 255.0) ** GAMMA * gain * vignette
        x = x + rng.normal(size=x.shape) * np.sqrt(2e-3 * np.clip(x, 0, 1) + 0.01 ** 2)
        u8 = (np.clip(x, 0.0, 1.0) ** (1.0 / GAMMA) * 255.0 + 0.5).astype(np.uint8)
        b = BytesIO()
        Image.fromarray(u8).save(b, format="JPEG", quality=80)
        b.seek(0)
        with Image.open(b) as im:
            out.append(np.asarray(im.convert("RGB")))
    return out


def with_effects(scene: Path, seed: int) -> Path:
    """``EFFECTS/<scene name>``: the room's images with :func:`camera_effects`, its depth, poses and K as
    rendered (copied). Made once: an existing copy with every image is kept."""
    from PIL import Image

    from monoprior.io.atomic import write_text_atomic

    dst = EFFECTS / scene.name
    names = sorted(p.name for p in (scene / "images").iterdir())
    if (dst / "poses.txt").is_file() and all((dst / "images" / n).is_file() for n in names):
        return dst
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "images").mkdir(parents=True)
    shutil.copytree(scene / "depth", tmp / "depth")
    for f in ("K.txt", "poses.txt"):
        shutil.copy2(scene / f, tmp / f)
    frames = [np.asarray(Image.open(scene / "images" / n).convert("RGB")) for n in names]
    for n, img in zip(names, camera_effects(frames, seed)):
        Image.fromarray(img).save(tmp / "images" / n)
    write_text_atomic(tmp / "effects.txt", f"camera_effects seed {seed} (scripts/camera_effects_check.py)\n")
    shutil.rmtree(dst, ignore_errors=True)
    tmp.rename(dst)
    return dst


def main(argv=None) -> int:
    from monoprior.evaluation.result_tables import DEFAULT_ROW, FALLBACK_ROW

    rows_all = (DEFAULT_ROW, FALLBACK_ROW, "geometric")
    from fresh_rooms import check_arguments  # scripts/fresh_rooms.py

    args = check_arguments(__doc__, "camera_effects_check", rows_all, ",".join(SETS), argv=argv)

    from clip_gate import fresh_batch, room_sets  # scripts/clip_gate.py, beside this script
    from estimators import estimators  # scripts/estimators.py
    from fresh_rooms import measure_rows  # scripts/fresh_rooms.py
    from monoprior.evaluation.results import save_result
    from monoprior.io.datasplit import load_split

    split = load_split(REPO / "configs" / "data_split.json")
    first, count = fresh_batch("G")
    rooms, _ = room_sets(split, REPO, first, count)
    effects = [dataclasses.replace(v, sequence=with_effects(Path(v.sequence), first + k).resolve()) for k, v in enumerate(rooms)]
    sets = {"fresh_rooms_g": rooms, "fresh_rooms_g_effects": effects}
    sets = {s: sets[s] for s in args.sets.split(",") if s}
    ests = estimators()
    out, command = Path(args.out), "python scripts/camera_effects_check.py"
    rows = measure_rows({n: ests[n] for n in args.rows.split(",") if n}, sets, Path(args.runs), out,
                        "camera_effects_check", {"sets": list(SETS)}, command)
    a = {n: {s: round(((rows.get(n) or {}).get("sets", {}).get(s) or {}).get("prediction", {}).get("abs_rel", float("nan")), 3)
             for s in SETS} for n in (DEFAULT_ROW, FALLBACK_ROW)}
    if any(v != v for x in a.values() for v in x.values()):
        print("not every cell of the rule measured yet", flush=True)
        return 0
    gain = {s: round(a[FALLBACK_ROW][s] - a[DEFAULT_ROW][s], 3) for s in SETS}
    kept = gain["fresh_rooms_g_effects"] > 0 and gain["fresh_rooms_g_effects"] >= 0.5 * gain["fresh_rooms_g"]
    outcome = "kept: nothing changes" if kept else "the photometric term is flagged (a change to it is decided on another batch)"
    print(f"AbsRel {a}; the adaptation's gain {gain}: {outcome}", flush=True)
    save_result(out, "camera_effects_check", {"rows": rows, "sets": list(SETS), "gain": gain, "outcome": outcome}, command=command)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
