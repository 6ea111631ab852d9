"""Shipping MPF weights: the fp16 copy, the machine-readable card (``<name>.card.json``: cumulative
steps, data, stages, validation history), the registry entry and the model card (:mod:`.cards`), in
a weights folder (default the package's). An export happens only when the candidate's validation
score beats the shipped card's (or when forced)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from monoprior.evaluation.weights_registry import WEIGHTS_DIR

from .evaluation import NAMES, PRIOR_NAME, SCORE_SETS, now_iso, score


def to_fp16(src: Path, dst: Path, extra: dict | None = None) -> None:
    """Copy a safetensors file with floating tensors in float16 (metadata kept, plus ``extra``), atomically;
    ValueError when a tensor does not fit float16."""
    import torch
    from safetensors import safe_open
    from safetensors.torch import save_file

    from monoprior.io.atomic import atomic_path

    with safe_open(str(src), framework="pt") as f:
        meta = dict(f.metadata() or {})
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    for k, v in tensors.items():
        if v.is_floating_point():
            if v.abs().max() > 60000:
                raise ValueError(f"{src}: tensor {k} does not fit float16")
            tensors[k] = v.to(torch.float16).contiguous()
    meta.update({str(k): (v if isinstance(v, str) else json.dumps(v)) for k, v in (extra or {}).items()})
    meta["dtype"] = "float16"
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(dst) as tmp:
        save_file(tensors, str(tmp), metadata=meta)


def card_path(name: str, weights_dir: Path = WEIGHTS_DIR) -> Path:
    return Path(weights_dir) / f"{name}.card.json"


def read_card(name: str, weights_dir: Path = WEIGHTS_DIR) -> dict:
    p = card_path(name, weights_dir)
    return json.loads(p.read_text()) if p.is_file() else {}


def write_card(name: str, card: dict, weights_dir: Path = WEIGHTS_DIR) -> None:
    from monoprior.io.atomic import write_json_atomic

    write_json_atomic(card_path(name, weights_dir), card)


def export(candidate: Path, prior: str, row: str, results: dict, stages: list[dict], train_data: list[str],
           weights_dir: Path = WEIGHTS_DIR, committed_score: Callable[[Path], float | None] | None = None,
           force: bool = False, log: Callable[[str], None] = print) -> bool:
    """Ship ``candidate`` as ``NAMES[prior]`` if its validation score beats the shipped card's; the card
    records the attempt either way. ``committed_score(path)``: the score of a file shipped before cards
    kept scores (measured the same way). The caller writes the registry entry and model card
    (:func:`recard`) after an export."""
    from monoprior.evaluation.weights_registry import file_sha256

    name = NAMES[prior]
    card = read_card(name, weights_dir)
    new = score(results)
    old = card.get("best_score")
    committed = Path(weights_dir) / f"{name}.safetensors"
    if old is None and committed.is_file() and committed_score is not None:
        old = committed_score(committed)
        card.setdefault("validation", []).append({"date": now_iso(), "note": "the file shipped before this campaign",
                                                  "score": old, "exported": True, "cumulative_steps": None})
    history = list(card.get("validation", []))
    cum = sum(int(st.get("steps", 0)) for st in stages)
    entry = {"date": now_iso(), "cumulative_steps": cum, "row": row, "score": new,
             "metrics": {s: {k: results[s]["prediction"].get(k) for k in ("abs_rel", "abs_diff", "delta_125")}
                         for s in results if results[s].get("prediction")}}
    better = new is not None and (old is None or new < old)
    entry["exported"] = bool(better or force)
    history.append(entry)
    if not (better or force):
        log(f"{name}: candidate {candidate} scores {new:.4f}, not better than the shipped {old:.4f}: kept the shipped file")
        card["validation"] = history
        write_card(name, card, weights_dir)
        return False
    to_fp16(candidate, committed, {"shipped_name": name, "prior": prior, "cumulative_steps": cum})
    card.update({"name": name, "row": row, "prior": prior, "cumulative_steps": cum, "stages": stages,
                 "best_score": new, "score_sets": list(SCORE_SETS), "validation": history,
                 "data": list(train_data), "sha256": file_sha256(committed), "exported": now_iso(),
                 "metrics": results})
    write_card(name, card, weights_dir)
    log(f"{name}: exported {candidate} (score {new:.4f}, was {old}); {cum} cumulative steps")
    return True


def recard(name: str, weights_dir: Path = WEIGHTS_DIR, demo_metrics: Callable[[], dict] | None = None) -> None:
    """Registry entry and markdown card of a shipped file from its ``<name>.card.json``. For the learned
    prior's file (the demo's default) ``demo_metrics()`` re-measures ``monoprior demo``'s figures, which
    the registry records (tests/test_demo.py checks a fresh demo against them); without it the
    recorded ones are kept."""
    from monoprior.evaluation.weights_registry import file_sha256
    from monoprior.io.atomic import write_json_atomic

    from .cards import write_model_card

    weights_dir = Path(weights_dir)
    card = read_card(name, weights_dir)
    prior, row = card["prior"], card.get("row", "F")
    dst = weights_dir / f"{name}.safetensors"
    reg_path = weights_dir / "registry.json"
    reg = json.loads(reg_path.read_text()) if reg_path.is_file() else {}
    entry = {"file": dst.name, "sha256": file_sha256(dst), "kind": "mpf", "prior": prior,
             "default_for_prior": prior, "card": f"{name}.md", "training_steps": int(card["cumulative_steps"]),
             "description": f"MPF lite {row} for the {'FastDepth' if prior == 'fastdepth' else 'learned'} prior"
                            + (" (supply fast_depth_224.tflite)" if prior == "fastdepth" else
                               f" ({PRIOR_NAME}); the self-contained default")}
    if prior == "learned":
        entry["prior_weights"] = PRIOR_NAME
        if demo_metrics is not None:
            reg[name] = entry  # the demo resolves the default through the registry
            write_json_atomic(reg_path, reg)
            entry["demo_metrics"] = demo_metrics()
        elif "demo_metrics" in reg.get(name, {}):
            entry["demo_metrics"] = reg[name]["demo_metrics"]
    reg[name] = entry
    write_json_atomic(reg_path, reg)
    write_model_card(name, weights_dir)


__all__ = ["card_path", "export", "read_card", "recard", "to_fp16", "write_card"]
