"""Shared helpers of the training-data scripts: the split config (configs/data_split.json), its
folders, and the FastDepth prior cache exactly as training reads it.

Paths in the split config are relative to the repository root (``../shared/...`` for the real data,
``data/...`` for what the scripts build)."""

from __future__ import annotations

import glob
import json
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SPLIT = REPO / "configs" / "data_split.json"


def repo_path(p: str | Path) -> Path:
    p = Path(p)
    return p if p.is_absolute() else (REPO / p)


def load_split(path: str | Path = DEFAULT_SPLIT) -> dict:
    return json.loads(Path(path).read_text(encoding="utf-8"))


def data_root(split: dict, override: str | Path | None = None) -> Path:
    return repo_path(override or split.get("root", "data"))


def expand(root: Path, entries) -> list[Path]:
    """Folders of ``entries`` (relative to ``root``; glob patterns allowed), sorted, existing only."""
    out: list[Path] = []
    for e in entries:
        pat = str(root / e)
        if any(c in e for c in "*?["):
            out.extend(Path(h) for h in sorted(glob.glob(pat)) if Path(h).is_dir())
        elif Path(pat).is_dir():
            out.append(Path(pat))
    return out


def train_folders(split: dict, root: Path) -> list[Path]:
    return expand(root, split["train"])


def val_folders(split: dict, root: Path) -> list[Path]:
    return expand(root, split["val"])


def eval_sets(split: dict, root: Path) -> dict[str, list[Path]]:
    return {name: expand(root, entries) for name, entries in split["evaluation"]["sets"].items()}


def temporal_sections(split: dict) -> dict[str, dict]:
    """The split's real sequences cut in time (``temporal_splits``: ICL-NUIM, TUM fr1_xyz): a
    training head and a validation tail (``val_tail_fraction``), never mixed."""
    names = split.get("temporal_splits", ["icl_nuim"] if "icl_nuim" in split else [])
    return {n: split[n] for n in names}


def temporal_parts(section: dict, n: int) -> dict[str, range]:
    """``{train_dir: head, val_dir: tail}`` frame-index ranges of a posed sequence of ``n`` frames.
    ``guard_frames`` (at least 2 s of the copy's frame rate) between them belong to neither, so no
    training frame is a near-duplicate of the first validation frames."""
    n_val = int(round(n * float(section["val_tail_fraction"])))
    guard = int(section.get("guard_frames", 0))
    return {section["train_dir"]: range(0, max(n - n_val - guard, 0)), section["val_dir"]: range(n - n_val, n)}


def data_frame_id(section: dict, frame_id: str, index: int) -> str:
    """The frame id a temporal split writes for source frame ``frame_id`` at posed index ``index``:
    ``frame_ids`` "number..." keeps the source's integer id (ICL), "index..." the position (TUM)."""
    return f"{int(frame_id):06d}" if str(section.get("frame_ids", "number")).startswith("number") else f"{index:06d}"


def prior_cache_root(split: dict) -> Path:
    return repo_path(split["prior"]["cache"])


def fastdepth_weights(split: dict) -> Path:
    return repo_path(split["prior"]["weights"])


def frame_tensors(seq, index: int, width: int, height: int):
    """(frame, image_3hw, K_44) as :class:`monoprior.training.data.TupleDataset` builds them (so the
    prior cache keys are the ones training looks up)."""
    from monoprior.training.data import load_frame_at_size

    fr, image, K, _ = load_frame_at_size(seq, index, width, height)
    return fr, image, K


def fill_prior_cache(store, folders, width: int, height: int, progress: bool = True) -> int:
    """Run ``store``'s prior on every frame of every folder missing from its cache (only the keyframe
    of a single-view tuple folder); frames computed."""
    from tqdm import tqdm

    from monoprior.io.readers import read_sequence
    from monoprior.training.data import sequence_cache_name

    from monoprior.training.data import single_view_tuple

    before = store.computed
    for folder in folders:
        seq = read_sequence(folder, format="dvmvs")
        name = sequence_cache_name(seq)
        single = single_view_tuple(seq)  # a single-view tuple: only its keyframe's prior is ever read
        idx = [single[0]] if single is not None else range(len(seq))
        for i in tqdm(idx, desc=f"prior {store.name} {folder.name}", unit="frame", disable=not progress or single is not None,
                      leave=False):
            fr, image, K = frame_tensors(seq, i, width, height)
            store.get(name, fr.frame_id, image, K)
    return store.computed - before


def write_list(path: Path, folders) -> None:
    """A ``.txt`` sequence list (one folder per line, relative to the list file), as data.sequences reads."""
    from monoprior.io.atomic import write_text_atomic

    lines = [str(Path(f).resolve().relative_to(path.parent.resolve())) for f in folders]
    write_text_atomic(path, "\n".join(lines) + "\n")


def weights_global_step(path: str | Path) -> int | None:
    """The ``global_step`` a training run stored in a weights file's metadata (None if absent)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
    try:
        return int(json.loads(meta.get("global_step", "null")))
    except (TypeError, ValueError):
        return None
