"""What the training-data tools do with the data split (:class:`monoprior.io.datasplit.DataSplit`):
fill the prior cache exactly as training reads it, write sequence lists, read a weights file's step."""

from __future__ import annotations

import json
from pathlib import Path

from monoprior.io.datasplit import DataSplit, expand, load_split, resolve

SPLIT_FILE = Path("configs") / "data_split.json"  # relative to the repository root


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
    from monoprior.training.data import sequence_cache_name, single_view_tuple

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


__all__ = ["SPLIT_FILE", "DataSplit", "expand", "fill_prior_cache", "frame_tensors", "load_split", "resolve",
           "weights_global_step", "write_list"]
