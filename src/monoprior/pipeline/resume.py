"""Resume state of a run's output folder: the options it was made with (``run.json``), the frames
already written (the estimator's maps, ``depth/`` or with view averaging ``depth_single/``, and ``prior/``
PNGs with their ``frames.json`` entries), and the
clean-up of a killed run's leftovers.

A frame counts as written when both PNGs decode at the colour image's size and, if the frame is
evaluated with ``cost_volume_metrics``, its ``frames.json`` entry kept its cost-volume metrics (those come from the network's
volumes, not from the PNGs: such a frame is recomputed, and deterministically gives the same bytes).
"""

from __future__ import annotations

import json
from pathlib import Path

from monoprior.io.atomic import write_json_atomic
from monoprior.io.errors import InputError
from monoprior.io.images import read_mm_png

OUTPUT_DIRS = ("depth", "depth_single", "prior", "depth_filtered", "depth_geometric", "confidence")
OUTPUT_FILES = ("frames.json", "metrics.json", "mesh.ply", "report.html")


class ResumeState:
    """Prepares ``out`` for a run with ``fingerprint`` and answers which frames are already written."""

    def __init__(self, out: Path, fingerprint: dict, resume: bool, evaluated, cost_volume: bool = False, aux: bool = False,
                 pred_dir: str = "depth"):
        self.out = out
        self.pred_dir = pred_dir  # where the estimator's own maps are (depth_single with view averaging)
        self.resume = resume
        self.evaluated = evaluated  # record -> whether the frame gets metrics (GT depth)
        self.cost_volume = cost_volume  # whether evaluated frames carry cost-volume metrics
        self.aux = aux  # whether frames have a depth_geometric/ map (--fuse-geometric)
        self.old_entries = self._load(fingerprint) if resume else {}
        self.fingerprint = fingerprint

    def _load(self, fingerprint: dict) -> dict:
        run_json = self.out / "run.json"
        if not run_json.is_file():
            return {}
        try:
            old = json.loads(run_json.read_text())
        except ValueError:
            raise InputError(run_json, "unreadable run.json: cannot resume; rerun without --resume") from None
        if old.get("fingerprint") != fingerprint:
            from monoprior.config import flatten

            a, b = flatten(old.get("fingerprint") or {}), flatten(fingerprint)
            diff = sorted(k.removeprefix("config.") for k in set(a) | set(b) if a.get(k) != b.get(k))
            raise InputError(self.out, f"cannot resume: the outputs there were made with other options ({', '.join(diff)}); "
                             "rerun without --resume or choose another --out")
        entries = {}
        fj = self.out / "frames.json"
        if fj.is_file():
            try:
                for e in json.loads(fj.read_text()).get("frames", []):
                    entries[e["frame_id"]] = e
            except (ValueError, KeyError, TypeError, AttributeError):
                entries = {}
        return entries

    def prepare(self, untrained: bool, subdirs=("depth", "prior"), extra: dict | None = None) -> None:
        """Remove leftovers of killed atomic writes (and, without resume, a previous run's outputs);
        write run.json (``extra``: more top-level entries, e.g. ``adaptation``); create the output folders."""
        out = self.out
        out.mkdir(parents=True, exist_ok=True)
        for sub in (out, *(out / d for d in OUTPUT_DIRS)):
            if sub.is_dir():
                for p in sub.glob(".tmp-*"):
                    p.unlink(missing_ok=True)
        if not self.resume and (out / "run.json").is_file():
            for d in OUTPUT_DIRS:
                if (out / d).is_dir():
                    for p in (out / d).glob("*.png"):
                        p.unlink()
            for name in OUTPUT_FILES:
                (out / name).unlink(missing_ok=True)
        extra = dict(extra or {})
        head = {"config": extra.pop("config")} if "config" in extra else {}  # the options first, for a reader
        write_json_atomic(out / "run.json", {**head, "fingerprint": self.fingerprint, "untrained": untrained, **extra})
        for d in subdirs:
            (out / d).mkdir(exist_ok=True)

    def lookup(self, rec, hw: tuple[int, int]):
        """``(pred_mm, prior_mm, old entry, aux_mm or None)`` of a frame already written, or None
        (thread-safe: reads only)."""
        if not self.resume:
            return None
        fid = rec.frame_id
        dpath, ppath = self.out / self.pred_dir / f"{fid}.png", self.out / "prior" / f"{fid}.png"
        if not (dpath.is_file() and ppath.is_file()):
            return None
        pred_mm, prior_mm = read_mm_png(dpath), read_mm_png(ppath)
        if pred_mm is None or prior_mm is None or pred_mm.shape != tuple(hw) or prior_mm.shape != tuple(hw):
            return None
        old = self.old_entries.get(fid, {})
        if self.cost_volume and self.evaluated(rec) and "cost_volume" not in old:
            return None  # its cost-volume metrics were lost with an unsaved frames.json: recompute
        aux_mm = None
        if self.aux:
            aux_mm = read_mm_png(self.out / "depth_geometric" / f"{fid}.png")
            if aux_mm is None or aux_mm.shape != tuple(hw):
                return None
        return pred_mm, prior_mm, old, aux_mm


__all__ = ["OUTPUT_DIRS", "OUTPUT_FILES", "ResumeState"]
