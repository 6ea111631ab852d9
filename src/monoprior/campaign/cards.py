"""Model cards of the shipped MPF weights, written from their machine-readable ``<name>.card.json``
(kept by scripts/campaign.py: cumulative steps, data, stages, validation history), beside them in the
weights folder (default: the package's, :data:`monoprior.evaluation.weights_registry.WEIGHTS_DIR`)."""

from __future__ import annotations

import json
from pathlib import Path

from monoprior.evaluation.tables import format_value as fmt
from monoprior.evaluation.weights_registry import WEIGHTS_DIR

SET_NAMES = {"tum_val": "TUM fr1_xyz validation (last 30 %, real Kinect)",
             "icl_val": "ICL-NUIM kt2 validation (last 25 %)",
             "synthetic_val": "synthetic rooms never trained on"}
ROW_LABELS = {"base": "base", "F": "+F", "FM": "+F,M", "FMV": "+F,M,V"}
ROW_DESC = {"base": "the SimpleRecon backbone alone", "F": "prior fusion into the cost volume (Confidencer + Fusion MLP)",
            "FM": "prior fusion and the multi-scale fusion volumes",
            "FMV": "prior fusion, the multi-scale fusion volumes and the virtual-plane loss (the paper's full model)"}
COLS = (("abs_rel", "AbsRel", "{:.4f}"), ("abs_diff", "AbsDiff (m)", "{:.4f}"), ("sq_rel", "SqRel", "{:.4f}"),
        ("delta_105", "δ<1.05 (%)", "{:.1f}"), ("delta_125", "δ<1.25 (%)", "{:.1f}"))


def metrics_rows(results: dict, label: str, key: str = "prediction") -> list[str]:
    out = []
    for s in ("tum_val", "icl_val", "synthetic_val"):
        r = results.get(s)
        if not r or not r.get(key):
            continue
        m = r[key]
        out.append(f"| {SET_NAMES.get(s, s)} | {label} | " + " | ".join(fmt(m.get(k), f) for k, _, f in COLS)
                   + f" | {r.get('frames')} |")
    return out


def write_model_card(name: str, weights_dir: Path = WEIGHTS_DIR) -> Path:
    from monoprior.io.atomic import write_text_atomic

    card = json.loads((weights_dir / f"{name}.card.json").read_text())
    prior = card["prior"]
    row = card.get("row", "F")
    f = weights_dir / f"{name}.safetensors"
    res = card.get("metrics", {})
    head = "| Source | Method | " + " | ".join(c[1] for c in COLS) + " | keyframes |\n|" + "---|" * (len(COLS) + 3)
    table = "\n".join([head] + metrics_rows(res, "this model") + metrics_rows(res, f"{prior} prior alone", "prior"))
    stages = "\n".join(
        f"| {st.get('stage')} (`{st.get('config', '–')}`) | {st.get('ablation') or ROW_LABELS.get(row, row)} | {st.get('prior')} | "
        f"{'x'.join(str(v) for v in st.get('image_size') or []) or '–'} | {st.get('batch_size')} | {st.get('steps')} | "
        f"{fmt((st.get('seconds') or 0) / 60 if st.get('seconds') else None, '{:.0f}')} | {fmt(st.get('tuples_per_s'), '{:.2f}')} |"
        for st in card.get("stages", []))
    hist = "\n".join(
        f"| {h.get('date', '')[:16]} | {h.get('cumulative_steps') if h.get('cumulative_steps') is not None else '(before)'} | "
        f"{fmt(h.get('score'), '{:.4f}')} | "
        + " | ".join(fmt((h.get("metrics", {}).get(s) or {}).get("abs_rel"), "{:.4f}") for s in ("tum_val", "icl_val", "synthetic_val"))
        + f" | {'yes' if h.get('exported') else 'no'} |" for h in card.get("validation", []))
    usage = "--prior fastdepth --prior-weights fast_depth_224.tflite" if prior == "fastdepth" else "(the default)"
    hints = ("; the plane sweep's kept matches as hints on the score volume (`sweep_hints`, docs/geometric.md), "
             "given by `--model hybrid` (run's default)" if any(st.get("sweep_hints") for st in card.get("stages", [])) else "")
    text = f"""# {name}

{"The MPF model for the FastDepth prior (the NYU-trained `fast_depth_224.tflite`, which you supply at run time; it is not shipped)." if prior == "fastdepth" else "The self-contained default: the MPF model for the project's own `learned` prior (`learned-prior-lite`, shipped beside it), so `monoprior run SEQ` and `monoprior demo` need nothing outside the repository."}

* **File**: `monoprior/weights/{f.name}` ({f.stat().st_size / 2**20:.1f} MiB, safetensors, float16; SHA-256
  `{card.get('sha256')}`), loaded with `monoprior run SEQ {usage}`.
* **Architecture**: MPF `lite` preset, Table 6 row `{ROW_LABELS.get(row, row)}` ({ROW_DESC.get(row, '')}): 256x192 input,
  32 depth planes 0.25-5 m, 7 source frames, MobileNetV2 image encoder and MobileNetV2 (blocks to
  stride 4) matching trunk{hints}. Full config in the file's metadata (`monoprior_model_config`).
* **Initialisation**: the image encoder and the matching trunk started from the ImageNet MobileNetV2
  1.0 weights of TensorFlow's model zoo (`tf2_mobilenet_v2_1.0_224_ptq.tflite`, Apache-2.0), dequantised
  by `monoprior.model.encoders`; every tensor was then trained by this project (stages below).
* **Training data** (`configs/data_split.json`, built by `scripts/build_training_data.py`):
  {", ".join(f"`{d}`" for d in card.get("data", []))}. TUM fr1_xyz and ICL-NUIM are split in time (their
  validation parts are never trained on).
* **Cumulative training**: {card.get('cumulative_steps')} optimiser steps in total (AdamW) on CPU threads by
  `scripts/campaign.py` (the configs named below); a later session continues this count from this file.

| stage | row | prior | input | batch | steps | minutes | tuples/s |
|---|---|---|---|---|---|---|---|
{stages}

## Validation (measured on this file when it was exported)

Online DeepVideoMVS keyframes of each validation sequence (what `monoprior run` predicts),
SimpleRecon protocol: the prediction nearest-upsampled to the native GT, every GT pixel with
0.5 m < d < 10 m scored, no scaling, frame average. The campaign ranks candidates by the mean AbsRel
over the sources.

{table}

## Validation history (the campaign exports a candidate only when its score improves)

| date | cumulative steps | score (mean AbsRel) | TUM val | ICL val | synthetic val | exported |
|---|---|---|---|---|---|---|
{hist}

## Limits

Trained for {card.get('cumulative_steps')} optimiser steps (batch 2-4) on a 2-core CPU, on a few sources (one real Kinect desk sequence,
renders, procedural rooms, multi-view tuples synthesised from single RGB-D frames); the paper trains
110k steps at batch 16 on ScanNetV2. TUM fr1_xyz validation is a later part of the same desk
sequence as its training part: it is not proof of generalisation to other rooms and sensors. Use it
to try the tool; train the paper recipe (`configs/train_paper_scannet.yaml`) for real use.
"""
    dst = weights_dir / f"{name}.md"
    write_text_atomic(dst, text)
    return dst
