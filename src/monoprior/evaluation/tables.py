"""Result tables laid out like the paper's Tables 3-8, with published rows beside ours.

Published numbers are data here (docs/method.md §8.1; sources in each row's ``source``). Our results are
dicts of metric name -> value as produced by :mod:`.depth` (deltas in %), :mod:`.mesh` (metres;
printed in cm) and :mod:`.cost_volume`. :func:`write_results` writes ``results.json`` and
``results.md`` atomically.
"""

from __future__ import annotations

import json
import math

from ..io.atomic import write_json_atomic, write_text_atomic

# ------------------------------------------------------------------------------------- published
_SR_TABLE = "DoubleTake scripts/table_scripts/main_depth_scores.py (mvsanywhere git history), baselines from SR paper"


def _depth_row(method, ad, ar, sr, d105, d125, source, **extra):
    row = {"method": method, "abs_diff": ad, "abs_rel": ar, "sq_rel": sr, "delta_105": d105, "delta_125": d125,
           "source": source}
    row.update(extra)
    return row


PUBLISHED_DEPTH = {
    "scannet": [
        _depth_row("DPSNet", .1552, .0795, .0299, 49.36, 93.27, _SR_TABLE),
        _depth_row("MVDepthNet", .1648, .0848, .0343, 46.71, 92.77, _SR_TABLE),
        _depth_row("DELTAS", .1497, .0786, .0276, 48.64, 93.78, _SR_TABLE),
        _depth_row("GPMVS", .1494, .0757, .0292, 51.04, 93.96, _SR_TABLE),
        _depth_row("DeepVideoMVS (fusion)", .1186, .0583, .0190, 60.20, 96.76, _SR_TABLE),
        _depth_row("SimpleRecon (as in DT)", .0873, .0430, .0128, 74.11, 98.05, _SR_TABLE),
        _depth_row("DoubleTake (online)", .0768, .0371, .0111, 79.77, 98.36, _SR_TABLE),
        _depth_row("SimpleRecon hero (README)", .0868, .0428, .0127, 74.26, None, "SimpleRecon README, 31/12/2022 weights",
                   rmse=.1472, log_rmse=.0681, delta_110=90.88),
        _depth_row("MPF (implied by text)", None, .0383, .0083, None, None,
                   "MPF text: -11% AbsRel, ~-35% SqRel vs SR (0.0430/0.0128); derived, not printed", derived=True),
    ],
    "7scenes": [
        _depth_row("DPSNet", .1966, .1147, .0550, 38.81, 87.07, _SR_TABLE),
        _depth_row("MVDepthNet", .2009, .1161, .0623, 38.81, 87.70, _SR_TABLE),
        _depth_row("DELTAS", .1915, .1140, .0490, 36.36, 88.13, _SR_TABLE),
        _depth_row("GPMVS", .1739, .1003, .0462, 42.71, 90.32, _SR_TABLE),
        _depth_row("DeepVideoMVS (fusion)", .1448, .0828, .0335, 47.96, 93.79, _SR_TABLE),
        _depth_row("SimpleRecon (as in DT)", .1045, .0575, .0156, 60.12, 97.33, _SR_TABLE),
        _depth_row("DoubleTake (online)", .0951, .0520, .0149, 65.98, 97.34, _SR_TABLE),
    ],
}

_DT_RECON = "DoubleTake recon_scores.py legacy table (TransformerFusion masks), reproducing SR Table 2"
PUBLISHED_MESH = {
    "scannet": [
        {"method": m, "acc": a, "comp": c, "chamfer": ch, "precision": p, "recall": r, "fscore": f, "source": _DT_RECON,
         "masks": "TransformerFusion"}
        for m, a, c, ch, p, r, f in [
            ("RevisitingSI", 14.29, 16.19, 15.24, .346, .293, .314),
            ("MVDepthNet", 12.94, 8.34, 10.64, .443, .487, .460),
            ("GPMVS", 12.90, 8.02, 10.46, .453, .510, .477),
            ("ESTDepth", 12.71, 7.54, 10.12, .456, .542, .491),
            ("DPSNet", 11.94, 7.58, 9.77, .474, .519, .492),
            ("DELTAS", 11.95, 7.46, 9.71, .478, .533, .501),
            ("DeepVideoMVS", 10.68, 6.90, 8.79, .541, .592, .563),
            ("COLMAP", 10.22, 11.88, 11.05, .509, .474, .489),
            ("ATLAS", 7.16, 7.61, 7.38, .675, .605, .636),
            ("NeuralRecon", 5.09, 9.13, 7.11, .630, .612, .619),
            ("3DVNet", 6.73, 7.72, 7.22, .655, .596, .621),
            ("TransformerFusion", 5.52, 8.27, 6.89, .728, .600, .655),
            ("VoRTX", 4.31, 7.23, 5.77, .767, .651, .703),
            ("SimpleRecon (4 cm, DT re-eval)", 4.56, 5.91, 5.24, .729, .668, .696),
            ("FineRecon (1 cm)", 5.25, 5.06, 5.16, .779, .737, .756),
            ("DoubleTake online (4 cm)", 4.40, 5.84, 5.12, .742, .672, .704),
        ]
    ]
    + [
        {"method": "SimpleRecon hero (README)", "acc": 5.41, "comp": 5.98, "chamfer": 5.69, "precision": None,
         "recall": None, "fscore": .680, "source": "SimpleRecon README (P/R columns ambiguous there)",
         "masks": "TransformerFusion"},
    ],
}

# Paper statements that are not full rows (docs/method.md §8.2).
PUBLISHED_NOTES = {
    "table5_gmu": "MPF text: multi-frame baselines AbsDiff > 0.27 m, MPF AbsDiff ~ 0.09 m on GMU Kitchens.",
    "table6_ablation": "MPF text: base (w/o F, M, V) AbsRel 0.0630 on 7Scenes (40% ScanNet training); each step improves.",
    "table7_cost_volume": "MPF text: Rank Percentile 0.354 -> 0.051 at 128x96 before -> after the Fusion Network.",
}
PUBLISHED_ABLATION_BASE_ABS_REL = 0.0630
PUBLISHED_RANK_PERCENTILE_128x96 = {"before": 0.354, "after": 0.051}

DATASET_ALIASES = {
    "scannet": "scannet", "scannetv2": "scannet", "scannet_v2": "scannet",
    "7scenes": "7scenes", "7-scenes": "7scenes", "seven_scenes": "7scenes", "sevenscenes": "7scenes",
    "tum": "tum", "tum_rgbd": "tum", "gmu": "gmu", "gmu_kitchens": "gmu",
}

# column key -> (header, format, scale)
DEPTH_COLUMNS = {
    "abs_diff": ("AbsDiff↓", "{:.4f}", 1.0),
    "abs_rel": ("AbsRel↓", "{:.4f}", 1.0),
    "sq_rel": ("SqRel↓", "{:.4f}", 1.0),
    "rmse": ("RMSE↓", "{:.4f}", 1.0),
    "log_rmse": ("logRMSE↓", "{:.4f}", 1.0),
    "delta_105": ("δ<1.05↑", "{:.2f}", 1.0),
    "delta_110": ("δ<1.10↑", "{:.2f}", 1.0),
    "delta_125": ("δ<1.25↑", "{:.2f}", 1.0),
    "delta_125_2": ("δ<1.25²↑", "{:.2f}", 1.0),
    "delta_125_3": ("δ<1.25³↑", "{:.2f}", 1.0),
    "coverage": ("Coverage %↑", "{:.1f}", 1.0),  # valid-GT pixels where the map has its own value
}
PAPER_DEPTH_KEYS = ("abs_diff", "abs_rel", "sq_rel", "delta_105", "delta_125")
MESH_COLUMNS = {
    "acc": ("Acc↓ (cm)", "{:.2f}"),
    "comp": ("Comp↓ (cm)", "{:.2f}"),
    "chamfer": ("Chamfer↓ (cm)", "{:.2f}"),
    "precision": ("Prec↑", "{:.3f}"),
    "recall": ("Recall↑", "{:.3f}"),
    "fscore": ("F↑", "{:.3f}"),
}
CV_COLUMNS = {
    "rank_percentile": ("Rank Percentile↓", "{:.3f}"),
    "depth_margin": ("Depth Margin↑", "{:.3f}"),
    "quadfit_mae": ("Quadfit MAE↓ (m)", "{:.4f}"),
}


def canonical_dataset(name: str | None) -> str | None:
    if name is None:
        return None
    return DATASET_ALIASES.get(str(name).lower().replace(" ", "_"), str(name).lower())


def format_value(v, fmt: str = "{:.3f}") -> str:
    """A table cell: ``fmt`` of ``v``, or "–" for a missing or non-finite value."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return fmt.format(v)


def _md(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def depth_table(ours: dict, dataset: str | None = None, keys=PAPER_DEPTH_KEYS, include_published: bool = True) -> str:
    """Tables 3-5 layout: one row per method. ``ours``: {row name: depth-metric dict (frame average)}.
    Published rows for ``dataset`` (ScanNet, 7Scenes) come first, ours last, in bold."""
    ds = canonical_dataset(dataset)
    if any("coverage" in m for m in ours.values()) and "coverage" not in keys:
        keys = (*keys, "coverage")  # ours only: published rows do not report it
    header = ["Method"] + [DEPTH_COLUMNS[k][0] for k in keys]
    rows = []
    if include_published:
        for r in PUBLISHED_DEPTH.get(ds, []):
            name = r["method"] + (" †" if r.get("derived") else "")
            rows.append([name] + [format_value(r.get(k), DEPTH_COLUMNS[k][1]) for k in keys])
    for name, m in ours.items():
        rows.append([f"**{name} (ours)**"] + [format_value(m.get(k), DEPTH_COLUMNS[k][1]) for k in keys])
    out = _md(header, rows)
    if include_published and any(r.get("derived") for r in PUBLISHED_DEPTH.get(ds, [])):
        out += "\n\n† derived from the MPF text's relative claims, not a printed row."
    if include_published and ds == "gmu":
        out += "\n\n" + PUBLISHED_NOTES["table5_gmu"]
    if include_published and ds not in PUBLISHED_DEPTH:
        out += "\n\nNo published rows for this dataset under this protocol (docs/method.md §8.3)."
    return out


def mesh_table(ours: dict, dataset: str | None = None, include_published: bool = True, masks: str = "none") -> str:
    """Table 8 layout. ``ours``: {row name: mesh-metric dict in metres}; printed in cm."""
    ds = canonical_dataset(dataset)
    keys = list(MESH_COLUMNS)
    header = ["Method"] + [MESH_COLUMNS[k][0] for k in keys]
    rows = []
    if include_published:
        for r in PUBLISHED_MESH.get(ds, []):
            rows.append([r["method"]] + [format_value(r.get(k), MESH_COLUMNS[k][1]) for k in keys])
    for name, m in ours.items():
        vals = []
        for k in keys:
            v = m.get(k)
            if k in ("acc", "comp", "chamfer") and v is not None:
                v = v * 100.0
            vals.append(format_value(v, MESH_COLUMNS[k][1]))
        rows.append([f"**{name} (ours)**"] + vals)
    out = _md(header, rows)
    if include_published and PUBLISHED_MESH.get(ds):
        out += f"\n\nPublished rows use TransformerFusion visibility masks; ours: {masks}."
    return out


def cost_volume_table(results: dict, include_published: bool = True) -> str:
    """Table 7 layout: rows = resolution, columns = each metric before -> after the Fusion MLP.

    ``results``: output of :func:`multiscale_cost_volume_metrics` (possibly averaged over frames).
    """
    before, after = results.get("before", {}), results.get("after", {})
    header = ["Resolution"]
    for k, (h, _) in CV_COLUMNS.items():
        header += [f"{h} before", f"{h} after"]
    rows = []
    for res in before.keys() | after.keys():
        row = [res]
        for k, (_, fmt) in CV_COLUMNS.items():
            row += [format_value(before.get(res, {}).get(k), fmt), format_value(after.get(res, {}).get(k), fmt)]
        rows.append(row)
    rows.sort(key=lambda r: -int(r[0].split("x")[0]) if r[0].split("x")[0].isdigit() else 0)
    if include_published:
        p = PUBLISHED_RANK_PERCENTILE_128x96
        rows.append(["128x96 (MPF paper)", format_value(p["before"], "{:.3f}"), format_value(p["after"], "{:.3f}")] + ["–"] * 4)
    return _md(header, rows)


def ablation_table(ours: dict, keys=PAPER_DEPTH_KEYS, include_published: bool = True) -> str:
    """Table 6 layout (7Scenes): rows base, w/ F, w/ F,M, w/ F,M,V in the order given."""
    header = ["Variant"] + [DEPTH_COLUMNS[k][0] for k in keys]
    rows = [[f"**{n} (ours)**"] + [format_value(m.get(k), DEPTH_COLUMNS[k][1]) for k in keys] for n, m in ours.items()]
    if include_published:
        rows.insert(0, ["base (MPF paper)"] + [format_value(PUBLISHED_ABLATION_BASE_ABS_REL if k == "abs_rel" else None,
                                                    DEPTH_COLUMNS[k][1]) for k in keys])
    return _md(header, rows)


def results_markdown(results: dict) -> str:
    """Markdown of a results dict with optional sections ``depth`` ({name: metrics}), ``depth_masked``
    ({name: metrics on the map's own pixels}), ``mesh``
    ({name: metrics}), ``cost_volume`` (multiscale dict), ``ablation`` ({variant: metrics}) and
    ``dataset`` / ``mesh_masks`` strings."""
    ds = results.get("dataset")
    parts = [f"# Results{f' on {ds}' if ds else ''}"]
    if results.get("depth"):
        parts += ["## Depth (frame average)", depth_table(results["depth"], ds)]
        parts += ["### All depth metrics", depth_table(results["depth"], ds, keys=tuple(DEPTH_COLUMNS), include_published=False)]
        if results.get("protocol"):
            parts += [f"Protocol: {results['protocol']}."]
    if results.get("depth_masked"):
        parts += ["## Masked depth (scored on its own pixels only; not comparable with the rows above)",
                  depth_table(results["depth_masked"], ds, keys=tuple(DEPTH_COLUMNS), include_published=False)]
    if results.get("mesh"):
        rows, masks, protocols = {}, results.get("mesh_masks", "none"), []
        for name, m in results["mesh"].items():
            rows[name] = m
            if isinstance(m.get("all_points"), dict):  # the same mesh with every predicted point scored
                rows[f"{name}, every predicted point"] = m["all_points"]
                masks = ("accuracy and precision over the predicted points the GT depth sees (DoubleTake's rule from "
                         "the GT depth maps, 0.3 m); in the 'every predicted point' rows none")
            if m.get("protocol") and m["protocol"] not in protocols:
                protocols.append(m["protocol"])
        parts += ["## Mesh", mesh_table(rows, ds, masks=masks)]
        parts += [f"Mesh protocol: {p}." for p in protocols]
    if results.get("cost_volume"):
        parts += ["## Cost-volume discriminability", cost_volume_table(results["cost_volume"])]
    if results.get("ablation"):
        parts += ["## Ablation", ablation_table(results["ablation"])]
    return "\n\n".join(parts) + "\n"


def _clean(obj):
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if hasattr(obj, "item") and callable(obj.item):
        return _clean(obj.item())
    return obj


def write_results(out_dir, results: dict, stem: str = "results") -> None:
    """Write ``<stem>.json`` (NaN -> null) and ``<stem>.md`` under ``out_dir`` atomically."""
    from pathlib import Path

    out = Path(out_dir)
    write_json_atomic(out / f"{stem}.json", _clean(results))
    write_text_atomic(out / f"{stem}.md", results_markdown(results))


def dumps(results: dict) -> str:
    return json.dumps(_clean(results), indent=2)
