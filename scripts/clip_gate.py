#!/usr/bin/env python
"""Clip gate: should ``monoprior run`` skip an unchecked clip adaptation whose pseudo-labels are scarce?

Run adapts a clip of 2-5 keyframe tuples on every tuple, with nothing held out to stop it early or
check it (``scripts/short_clips.py``). On the short-clips table's 27 validation clips that lost where
the plane sweep's consistent matches cover almost nothing (1-2 % of the pixels: ICL-NUIM under drift,
the last door clip), so that the adaptation fits the photometric loss alone, which carries any pose
error. The gate ``adapt-labelled`` (``run_adaptation``'s ``min_unchecked_labelled``) does not adapt such
a clip: pseudo-labels on less than 5 % of the pixels (:data:`short_clips.GATE_SHARE`; the clips of
that table have either at most 2 % or at least 7 %). The threshold and the hypothesis come from those
clips, so their table (its fourth row) cannot judge them; this script measures the gate on clips no
choice has seen, cut the same way (:func:`short_clips.clips`) from:

- ``synthetic_far_val``: the two validation halls (far range; in no rule so far);
- ``fresh_rooms``: six procedural rooms of the validation rooms' generator that nothing has read
  (scene indices 7000-7005, seed 0, 100 frames, the DTD photos mixed in as for every room; made on
  first use, about three minutes: :func:`synth_args`);
- ``fresh_rooms_posedrift``: the same rooms read with ``icl_val_posedrift``'s correlated pose error
  (5 mm, 0.2 degrees over about 3 frames).

Rows: ``none`` (``--no-adapt``), ``adapt`` (run's default on clips now), ``adapt-labelled``. The decision,
written down before any of these clips was measured: the row with the lowest mean AbsRel over the three
sets, compared at three decimals, becomes run's default on clips (a tie keeps ``adapt``): that is
:func:`~monoprior.evaluation.result_tables.default_rule_pick` with the three sets as both its sets and
its held-out sources. ``adapt-labelled`` picked: run's default gets the gate; ``none`` picked: run adapts
from 6 tuples again (``RUN_MIN_TUPLES``). No test set is read. It picked ``adapt`` (mean 0.160 against
0.175 gated and 0.197 not adapted; docs/adapt.md): run's default is unchanged.

    OMP_NUM_THREADS=1 python scripts/clip_gate.py

Writes results/clip_gate.json (per row and set the protocol's AbsRel, δ<1.25, scale MAD, and per clip
its tuples, labelled share and whether it adapted) and prints the pick. Resumes: a measured cell is kept.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FRESH = REPO / "data" / "synth_fresh"  # the fresh rooms (made by synth_args on first use; data/ is not committed)
FRESH_FIRST, FRESH_COUNT = 7000, 6  # the fresh rooms' scene indices (7000-7005): batch A of fresh_batch


def fresh_batch(letter: str) -> tuple[int, int]:
    """``(first scene index, count)`` of fresh-room batch ``letter``: A 7000-7005 (this script's rooms),
    B 7006-7011, C 7012-7017, ...; each batch answers one question (the held-out checks' sets name it:
    ``fresh_rooms_<letter>``, monoprior.evaluation.result_tables.held_out_check_sets)."""
    return FRESH_FIRST + FRESH_COUNT * (ord(letter.upper()) - ord("A")), FRESH_COUNT


def synth_args(split, first: int = FRESH_FIRST, count: int = FRESH_COUNT) -> list[str]:
    """``monoprior synth`` arguments of fresh rooms ``first`` .. ``first + count - 1``: the validation
    rooms' seed, size and photos (configs/data_split.json ``synthetic``), one room per scene index."""
    from monoprior.io.datasplit import resolve

    c = split.synthetic
    w, h = split.image_size
    photos = ["--textures", str(resolve(REPO, c.textures).resolve()), "--photo-share", str(c.photo_share)] if c.textures else []
    return ["synth", "--out", str(FRESH), "--scenes", str(count), "--start-index", str(first),
            "--frames", "100", "--seed", str(c.seed), "--size", f"{w}x{h}", "--threads", "1", "--quiet", *photos]


ROWS = ("none", "adapt", "adapt-labelled")


def room_sets(split, repo: Path, first: int = FRESH_FIRST, count: int = FRESH_COUNT) -> tuple[list, list]:
    """Fresh rooms ``first`` .. (made when missing) as ``monoprior run`` reads a validation room: exact,
    and with ``icl_val_posedrift``'s pose error."""
    from monoprior.cli.main import main as cli
    from monoprior.io.errors import InputError
    from monoprior.pipeline.validation import validation_sets, with_reader_option

    scenes = [FRESH / f"scene_{i}" for i in range(first, first + count)]
    if any(not (d / "poses.txt").is_file() for d in scenes) and cli(synth_args(split, first, count)) != 0:
        raise InputError(FRESH, f"could not make the fresh rooms: monoprior {' '.join(synth_args(split, first, count))}")
    v = validation_sets(split, repo, only=["synthetic_val", "icl_val_posedrift"]).sets
    rooms = [dataclasses.replace(v["synthetic_val"][0], sequence=d.resolve()) for d in scenes]
    return rooms, with_reader_option(rooms, "pose_noise", dict(v["icl_val_posedrift"][0].options)["pose_noise"])


def fresh_sets(split, repo: Path) -> dict:
    """The three sets of the module docstring, as ``monoprior run`` reads them."""
    from monoprior.pipeline.validation import validation_sets

    rooms, drift = room_sets(split, repo)
    return {"synthetic_far_val": validation_sets(split, repo, only=["synthetic_far_val"]).sets["synthetic_far_val"],
            "fresh_rooms": rooms, "fresh_rooms_posedrift": drift}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default=str(REPO / "runs" / "clip_gate"))
    ap.add_argument("--out", default=str(REPO / "results"))
    ap.add_argument("--rows", default=",".join(ROWS), help="rows to measure (comma-separated; processes measuring "
                    "different rows may share --out); the pick is printed once every row is measured")
    args = ap.parse_args(argv)

    from estimators import estimators  # scripts/estimators.py, beside this script
    from short_clips import clips, measure  # scripts/short_clips.py
    from monoprior.evaluation.result_tables import CLIP_GATE_SETS, DEFAULT_ROW, SHORT_CLIPS_DEFAULT, default_rule_pick
    from monoprior.evaluation.results import save_result
    from monoprior.io.datasplit import load_split

    est = estimators()[DEFAULT_ROW]
    sets_ = tuple(s for s, _ in CLIP_GATE_SETS)  # the three sets of the module docstring
    sets = {s: clips(est, seqs) for s, seqs in fresh_sets(load_split(REPO / "configs" / "data_split.json"), REPO).items()}
    command = "python scripts/clip_gate.py"
    rows = measure(est, sets, [r for r in args.rows.split(",") if r], Path(args.runs), Path(args.out), "clip_gate", command)
    if any(s not in (rows.get(r) or {}).get("sets", {}) for r in ROWS for s in sets_):
        print("not every row measured yet: no pick", flush=True)
        return 0
    pick = default_rule_pick(rows, incumbent=SHORT_CLIPS_DEFAULT, sets=sets_, held_out=sets_)
    print(f"the rule over the fresh clips picks: {pick}", flush=True)
    save_result(Path(args.out), "clip_gate", {"rows": rows, "pick": pick, "sets": list(sets_)}, command=command)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
