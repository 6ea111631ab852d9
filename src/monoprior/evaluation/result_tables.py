"""The README's measured tables, generated from the result files under ``results/``
(:mod:`.results`) and the shipped weights' registry.

A generated block is::

    <!-- results:NAME -->
    ... (the renderer NAME's Markdown) ...
    <!-- /results:NAME -->

:func:`render_blocks` rewrites every block from the results; ``python scripts/update_readme.py``
writes it into README.md, and the tests fail when a block differs from what the results give (a
figure edited by hand) or when a measured figure (a number with two or more decimals) stands
outside a block (:func:`loose_figures`).
"""

from __future__ import annotations

import re
from typing import Callable

from .tables import format_value as fmt

BLOCK_RE = re.compile(r"(?P<open><!-- results:(?P<name>[\w-]+) -->\n)(?P<body>.*?)(?P<close>\n?<!-- /results:(?P=name) -->)",
                      re.S)
RENDERERS: dict[str, Callable[[dict], str]] = {}


def renderer(name: str):
    def register(fn):
        RENDERERS[name] = fn
        return fn

    return register


class MissingResult(KeyError):
    """A block needs a result file that is not there."""


def need(results: dict, name: str) -> dict:
    if name not in results:
        raise MissingResult(f"results/{name}.json is missing (its command is in the README next to the table)")
    return results[name]


def source_line(*res: dict) -> str:
    """Where the figures come from: each result file's command, machine and date."""
    parts = []
    for r in res:
        m = r.get("machine") or {}
        where = ", ".join(str(x) for x in (m.get("cpu"), f"{m.get('cores')} cores" if m.get("cores") else None,
                                           f"load {m['load_1min']}" if "load_1min" in m else None) if x)
        parts.append(f"`{r.get('command')}` ({where}; {r.get('date')})")
    return "Measured by " + "; ".join(parts) + "."


ABLATION_LABELS = {"base": "base (SimpleRecon)", "F": "+F", "FM": "+F,M", "FMV": "+F,M,V (full)"}


@renderer("latency")
def latency_table(results: dict) -> str:
    """Per-keyframe latency per config and Table 6 row (``bench_model``), with the speed targets."""
    r = need(results, "bench_model")
    rows = r["data"]["rows"]
    lines = ["| config | ablation | prior s | cost volume + fusion s | rest s | total s | total / base |",
             "|---|---|---|---|---|---|---|"]
    for x in rows:
        cfg = x["config"]
        if x.get("image_size"):
            cfg += f" {x['image_size'][0]}x{x['image_size'][1]}, {x.get('depth_planes')} planes"
        lines.append(f"| {cfg} | {ABLATION_LABELS.get(x['ablation'], x['ablation'])} | {fmt(x['prior_s'])} | "
                     f"{fmt(x['cost_volume_fusion_s'])} | {fmt(x['rest_s'])} | {fmt(x['total_s'])} | "
                     f"{fmt(x.get('total_over_base_ratio'), '{:.2f}')} |")
    full = next((x for x in rows if x["config"] == "lite" and x["ablation"] == "FMV"), None)
    notes = []
    if full is not None:
        t, q = full["total_s"], full.get("total_over_base_ratio")
        notes.append(f"Targets: lite full model <= 0.35 s per keyframe, prior included: "
                     f"{'met' if t <= 0.35 else 'missed'} ({fmt(t, '{:.2f}')} s)")
        base = next((x for x in rows if x["config"] == "lite" and x["ablation"] == "base"), None)
        if q is not None and base is not None:
            extra = t - base["total_s"]
            share = f"; the prior is {100 * full['prior_s'] / extra:.0f} % of the difference" if extra > 0 else ""
            notes.append(f"full / base <= 1.25: {'met' if q <= 1.25 else 'missed'} ({fmt(q, '{:.2f}')}{share})")
    d = r["data"]
    settings = ", ".join(f"{k} {d[k]}" for k in ("mode", "threads", "repeats") if k in d)
    return "\n".join(lines) + "\n\n" + "; ".join(notes) + ".\n\n" + (f"Settings: {settings}. " if settings else "") \
        + source_line(r)


VALIDATION_SETS = (("tum_val", "TUM fr1_xyz val (real Kinect)"), ("icl_val", "ICL-NUIM kt2 val"),
                   ("synthetic_val", "synthetic rooms (unseen)"), ("sun3d_test", "SUN3D study room (test only)"))
METRIC_KEYS = ("abs_diff", "abs_rel", "sq_rel", "delta_105", "delta_125", "coverage")


def validation_row(label: str, prior: str, key: str, res: dict) -> dict:
    """One table row for ``results/validation.json`` from :func:`monoprior.pipeline.validation.evaluate`'s
    per-set results (``key``: the ``prediction`` or the ``prior`` row of those runs)."""
    sets = {}
    for s, r in (res or {}).items():
        m = (r or {}).get(key) or {}
        if not m:
            continue
        cell = {k: m.get(k) for k in METRIC_KEYS}
        cell.update(keyframes=r.get("keyframes", r.get("frames")), seconds_per_keyframe=r.get("seconds_per_keyframe"))
        cv = ((r.get("cost_volume") or {}).get("after") or {}) if key == "prediction" else {}
        if cv:
            finest = max(cv, key=lambda x: int(x.split("x")[0]))
            cell["rank_percentile"] = cv[finest].get("rank_percentile")
            cell["rank_percentile_scale"] = finest
        sets[s] = cell
    return {"label": label, "prior": prior, "row": key, "sets": sets}


def depth_table(rows: list[dict], sets=VALIDATION_SETS) -> str:
    """The Table 6 depth table (AbsRel / δ<1.25 / measured coverage per set, the fused cost volume's
    Rank Percentile on TUM val) from :func:`validation_row` rows."""
    lines = ["| method | prior | " + " | ".join(f"{t} AbsRel / δ<1.25 % / coverage %" for _, t in sets)
             + " | TUM val Rank Percentile, 1/4, after fusion (as a cost) |", "|" + "---|" * (len(sets) + 3)]
    for r in rows:
        cells = []
        for s, _ in sets:
            c = r["sets"].get(s)
            cells.append("–" if not c else f"{fmt(c.get('abs_rel'))} / {fmt(c.get('delta_125'), '{:.1f}')} / "
                                           f"{fmt(c.get('coverage'), '{:.1f}')}")
        rp = (r["sets"].get("tum_val") or {}).get("rank_percentile")
        # with ties counted half, RP of the negated volume is exactly 1 - RP: the bracketed figure reads
        # the volume as a cost (lowest = best), the orientation a trained matching MLP may settle on
        rank = "–" if rp is None else f"{fmt(rp)} ({fmt(1.0 - rp)})"
        lines.append(f"| {r['label']} | {r['prior']} | " + " | ".join(cells) + f" | {rank} |")
    n = {s: next((r["sets"][s].get("keyframes") for r in rows if r["sets"].get(s)), None) for s, _ in sets}
    return "\n".join(lines) + "\n\nKeyframes: " + ", ".join(f"{t} {n[s]}" for s, t in sets if n[s]) + "."


@renderer("validation")
def validation_table(results: dict) -> str:
    r = need(results, "validation")
    d = r["data"]
    out = depth_table(d["rows"])
    if d.get("missing"):
        out += "\n\n" + " ".join(d["missing"])
    return out + "\n\n" + source_line(r)


def _load(r: dict) -> str:
    m = r.get("machine") or {}
    return f"load {m['load_1min']}" if "load_1min" in m else ""


def _bench_rows(results: dict) -> list[tuple[str, str, str]]:
    """(what, figure, command) rows of the benchmark summary, one per result file."""
    out = []
    r = need(results, "bench_geometric")
    cells = [f"{fmt(x['model_ratio'], '{:.2f}')}x at {x['threads']} thread{'s' if x['threads'] > 1 else ''}"
             + (f" (hybrid / network {fmt(x['hybrid_model_ratio'], '{:.2f}')}x" if x.get("hybrid_model_ratio") else "")
             + (f", with the far-range network {fmt(x['hybrid_far_model_ratio'], '{:.2f}')}x" if x.get("hybrid_far_model_ratio") else "")
             + (")" if x.get("hybrid_model_ratio") else "")
             for x in r["data"]["rows"]]
    out.append(("geometric (and hybrid) / lite +F network time per keyframe, interleaved in one run (FastDepth prior)",
                ", ".join(cells) + f" (target <= 2x: {'met' if all(x['model_ratio'] <= 2 for x in r['data']['rows']) else 'missed'})",
                r["command"]))
    r = need(results, "bench_pipeline")
    cells = []
    for x in r["data"]["rows"]:
        name = x["sequence"].rstrip("/").split("/")[-1]
        cells.append(f"{name} ({x['frames_read']} frames, {x['frames_predicted']} predicted) {fmt(x['median_ratio'], '{:.2f}')}x "
                     f"(whole wall time {fmt(x['whole_wall_ratio'], '{:.2f}')}x)")
    out.append(("`monoprior run`'s median seconds per predicted frame over `monoprior benchmark`'s network + prior "
                "(the mean of runs before and after), lite +F,M,V, FastDepth, 2 threads (target <= 1.3x)",
                "; ".join(cells), r["command"]))
    r = need(results, "bench_run_memory")
    cells = [f"{x['max_frames']} frames ({x['frames_predicted']} predicted): {x['peak_rss_mib']:.0f} MiB" for x in r["data"]["rows"]]
    out.append(("peak RSS of `monoprior run` (synthetic sequence, keyframes, lite, 1 thread)", ", ".join(cells), r["command"]))
    r = need(results, "bench_fusion")
    cells = [f"{x['backend']} {x['voxel_cm']:g} cm: {x['fps']:.0f} fps ({x['fps_cpu_time']:.0f} per CPU second)"
             for x in r["data"]["rows"]]
    st = r["data"].get("settings", {})
    out.append((f"TSDF fusion, {st.get('width')}x{st.get('height')} depth, {st.get('threads')} thread", "; ".join(cells),
                r["command"]))
    r = need(results, "bench_synth")
    a = r["data"]["all"]
    out.append(("synthetic generator, 256x192, 1 thread",
                f"{a['render_fps']:.0f} fps rendered, {a['written_fps']:.0f} written to disk "
                f"({a['render_fps_cpu_time']:.0f} / {a['written_fps_cpu_time']:.0f} per CPU second)", r["command"]))
    r = need(results, "bench_flip")
    d = r["data"]
    w, f = d["rows"]["without"], d["rows"]["flip"]
    st = d.get("settings", {})
    out.append((f"`--flip` (test-time flip average): the estimator's seconds per keyframe without / with it, "
                f"`--model {st.get('model', 'hybrid')}`, shipped default weights, {st.get('threads', 1)} thread",
                f"{fmt(w['model'])} / {fmt(f['model'])} s ({fmt(d['estimator_ratio'], '{:.2f}')}x; the mirrored pass "
                f"{fmt(f['mirrored'])} s)", r["command"]))
    r = need(results, "bench_train")
    d = r["data"]
    out.append((f"training step, {d['config']} {d['ablation']} {d['input']} batch {d['batch_size']}, {d['threads']} thread",
                f"{fmt(d['step_tuples_per_s'], '{:.2f}')} tuples/s ({fmt(d['step_s'], '{:.1f}')} s per step); data loading "
                f"alone {fmt(d['data_tuples_per_s'], '{:.1f}')} tuples/s", r["command"]))
    r = need(results, "bench_pose_refine")
    d = r["data"]
    st = d.get("settings", {})
    t, _, r_deg = str(st.get("noise", "")).partition(",")
    out.append((f"`--refine-poses`: seconds to refine a rendered walk's jittered poses ({1000 * float(t or 0):g} mm and {r_deg}° per axis), "
                f"{st.get('threads', 1)} thread; real captures as given", "; ".join(
                    f"{REAL_CAPTURES.get(x['size'], x['size'])}, {x['frames']} frames: {x['total_s']:.0f} s ({x['s_per_frame']:.2f} s "
                    f"per frame; features {x['features_s']:.0f} s, matching {x['matching_s']:.0f} s, adjustment {x['adjustment_s']:.0f} s), "
                    + (f"relative rotation error {x['rot_err_before_deg']:.3f}° -> {x['rot_err_after_deg']:.3f}°" if "rot_err_before_deg" in x
                       else "median reprojection error {:.2f} -> {:.2f} px".format(*x["reprojection_px"])) for x in d["rows"]), r["command"]))
    r = need(results, "bench_adapt")
    d = r["data"]
    s, p = d["step"], d["per_tuple"]
    out.append((f"test-time adaptation (`run`'s default), shipped default weights, {d.get('settings', {}).get('threads', 1)} thread: "
                "seconds per training step and per keyframe tuple prepared",
                f"one step {fmt(s['total'])} s (forward {fmt(s['forward'])}, losses {fmt(s['losses'])}, backward {fmt(s['backward'])}, "
                f"Adam {fmt(s['optimiser'])}); preparation per tuple: pseudo-labels {fmt(p['pseudo_labels'])} s, frozen features "
                f"{fmt(p['features'])} s", r["command"]))
    r = need(results, "bench_allocator")
    d = r["data"]
    sy, tu, q = d["rows"]["system"], d["rows"]["tuned"], d["ratios"]
    out.append((f"glibc's allocator as `run` tunes it (`mallopt`) / as the system leaves it (`MONOPRIOR_ALLOCATOR=system`): "
                f"`monoprior run` without adaptation, {sy['keyframes']:.0f} keyframes, {d.get('settings', {}).get('threads', 1)} thread",
                f"estimator {fmt(tu['model'])} / {fmt(sy['model'])} s per keyframe ({fmt(q['model'], '{:.2f}')}x), run wall "
                f"{tu['wall']:.1f} / {sy['wall']:.1f} s ({fmt(q['wall'], '{:.2f}')}x), peak RSS {tu['peak_mib']:.0f} / {sy['peak_mib']:.0f} MiB "
                f"({fmt(q['peak_mib'], '{:.2f}')}x)", r["command"]))
    return out


@renderer("benchmarks")
def benchmarks_table(results: dict) -> str:
    lines = ["| what | figure | command | machine |", "|---|---|---|---|"]
    names = ("bench_geometric", "bench_pipeline", "bench_run_memory", "bench_fusion", "bench_synth", "bench_flip", "bench_train",
             "bench_pose_refine", "bench_adapt", "bench_allocator")
    for (what, fig, cmd), name in zip(_bench_rows(results), names):
        r = results[name]
        m = r.get("machine") or {}
        lines.append(f"| {what} | {fig} | `{cmd}` | {m.get('cpu')}, {m.get('cores')} cores, {_load(r)}, {r.get('date')} |")
    return "\n".join(lines)


MESH_SETS = {"tum_val": "TUM fr1_xyz val", "icl_val": "ICL-NUIM kt2 val"}
REAL_CAPTURES = {**MESH_SETS, "record3d_door": "iPhone LiDAR door"}
MESH_RUNS = {"gt_depth": "GT depth as the prediction (the protocol's floor)",
             "plane_sweep": "`--model geometric --filter`, FastDepth fills its holes", "network": "`mpf-lite-fastdepth --filter`",
             "hybrid": "hybrid (`--hybrid-mode frame`, no adaptation), `--filter --mesh-from estimator` (its own depth)",
             "hybrid_fuse": "hybrid (`--hybrid-mode frame`, no adaptation), `--mesh-from both`",
             "hybrid_sweep": "hybrid, `--mesh-from sweep`",
             "online": "`--online`: hybrid combined as blend, `--mesh-from matches`, no adaptation, one network pass",
             "default": "`monoprior run SEQ` (the default: adaptation, hybrid with the flip average, `--mesh-from matches`)"}


@renderer("mesh")
def mesh_table(results: dict) -> str:
    """Mesh metrics of the validation runs (``scripts/mesh_val.py``) under the published protocol."""
    r = need(results, "mesh_val")
    rows = r["data"]["rows"]
    lines = ["| set | run | Acc cm | Comp cm | Prec | Recall | F@5cm | every predicted point: Acc cm / Prec / F |",
             "|---|---|---|---|---|---|---|---|"]
    order = {k: i for i, k in enumerate(MESH_RUNS)}
    for x in sorted(rows, key=lambda x: (list(MESH_SETS).index(x["set"]) if x["set"] in MESH_SETS else 9,
                                         order.get(x["run"], 9))):
        a = x.get("all_points") or {}
        lines.append(f"| {MESH_SETS.get(x['set'], x['set'])} | {MESH_RUNS.get(x['run'], x['run'])} | "
                     f"{fmt(x['acc_cm'], '{:.2f}')} | {fmt(x['comp_cm'], '{:.2f}')} | {fmt(x['precision'])} | "
                     f"{fmt(x['recall'])} | {fmt(x['fscore'])} | {fmt(a.get('acc_cm'), '{:.2f}')} / "
                     f"{fmt(a.get('precision'))} / {fmt(a.get('fscore'))} |")
    ref = next((x.get("reference") for x in rows if x.get("reference")), {}) or {}
    out = "\n".join(lines)
    if ref:
        out += (f"\n\nReference: {ref.get('source')}, {100 * ref.get('voxel_size', 0):g} cm voxels up to "
                f"{ref.get('max_depth')} m, {ref.get('sampled_points_per_m2', 0) / 1000:g}k points per m² sampled on it.")
    return out + "\n\n" + source_line(r)


def _weights_dir():
    from pathlib import Path

    return Path(__file__).resolve().parents[1] / "weights"


@renderer("weights")
def weights_table(results: dict) -> str:
    """The shipped MPF weights from their cards (steps, stages) and the registry (the demo's metrics)."""
    import json

    wd = _weights_dir()
    reg = json.loads((wd / "registry.json").read_text())
    lines = ["| weights | cumulative steps | stages (steps at batch and input size) | tuples seen |", "|---|---|---|---|"]
    for name, e in reg.items():
        card = wd / f"{name}.card.json"
        if e.get("kind") != "mpf" or not card.is_file():
            continue
        c = json.loads(card.read_text())
        st = c.get("stages") or []
        stages = ", ".join(f"{x['stage']} {x['steps']} at {x['batch_size']} x {x['image_size'][0]}x{x['image_size'][1]}"
                           for x in st)
        seen = sum(int(x["steps"]) * int(x["batch_size"]) for x in st)
        lines.append(f"| `{name}` | {c.get('cumulative_steps')} | {stages} | {seen:,} |")
    demo = [(n, e["demo_metrics"]) for n, e in reg.items() if e.get("demo_metrics")]
    for n, d in demo:
        lines.append("")
        lines.append(f"`{d.get('command')}` with `{n}` on the built-in sample ({d.get('num_frames')} keyframes): AbsRel "
                     f"{fmt(d.get('prediction_abs_rel'))}, δ<1.25 {fmt(d.get('prediction_delta_125'), '{:.1f}')} % (its prior "
                     f"alone {fmt(d.get('prior_abs_rel'))}, {fmt(d.get('prior_delta_125'), '{:.1f}')} %), as "
                     "`src/monoprior/weights/registry.json` records.")
    return "\n".join(lines)


ESTIMATOR_SETS = (("tum_val", "TUM fr1_xyz val"), ("icl_val", "ICL-NUIM kt2 val"), ("synthetic_val", "synthetic rooms"),
                  ("tum_val_posenoise", "TUM val, pose jitter"), ("icl_val_posedrift", "ICL val, pose drift"),
                  ("synthetic_far_val", "synthetic halls (far range; not in the rule)"),
                  ("record3d_door", "iPhone LiDAR door (real, held-out source)"),
                  ("sun3d_test", "SUN3D study room (test only)"))
ESTIMATOR_LABELS = {"geometric": "`--model geometric` (plane sweep)", "network": "`--model mpf --no-flip` (the network alone, one pass)",
                    "hybrid-fill": "`--hybrid-mode fill`", "hybrid-local": "`--hybrid-mode local`",
                    "hybrid-frame": "`--hybrid-mode frame --no-flip` (the default's combination, no adaptation, no flip average)",
                    "hybrid-blend": "`--hybrid-mode blend`",
                    "hybrid-local-wide": "`--hybrid-mode local`, 63-pixel scale window",
                    "hybrid-frame-online": "`--online --hybrid-mode frame` (the causal single pass: no adaptation, no view averaging, poses as read, one network pass; combined as frame)",
                    "hybrid-frame-adapt-single": "`--no-flip`, no view averaging (`--view-window 0`): test-time adaptation, then `--hybrid-mode frame`",
                    "hybrid-frame-adapt": "`--no-flip` (the default without the flip average: test-time adaptation, `--hybrid-mode frame`, view averaging, poses refined and smoothed when they jitter above 2 mm)",
                    "hybrid-frame-adapt-far": "`--no-flip` with the far-range network beyond 4 m (`--estimator.hybrid.far-weights auto`: `mpf-lite-far`)",
                    "hybrid-frame-far": "`--hybrid-mode frame --no-flip` with the far-range network beyond 4 m (`--estimator.hybrid.far-weights auto`, no adaptation)",
                    "hybrid-frame-adapt-as-read": "`--no-flip` with the poses as read (`--smooth-poses 0`)",
                    "hybrid-frame-flip": "`--hybrid-mode frame --flip` (test-time flip average, no adaptation)",
                    "hybrid-frame-adapt-flip": "`monoprior run SEQ` (the default: test-time adaptation, half its steps on mirrored tuples, `--hybrid-mode frame`, the test-time flip average, view averaging, poses refined and smoothed when they jitter above 2 mm)",
                    "hybrid-frame-adapt-smooth": "`--no-flip --smooth-poses 3` (poses always smoothed over 7 frames)",
                    "hybrid-frame-trust": "`--hybrid-mode frame --no-flip`, the sweep's scale weighed by its sources' agreement (`--estimator.hybrid.network-scale-sigma 0.1`, no adaptation)",
                    "hybrid-frame-adapt-trust": "`--no-flip` with the sweep's scale weighed by its sources' agreement (`--estimator.hybrid.network-scale-sigma 0.1`)",
                    "hybrid-frame-adapt-harmonic": "`--no-flip` with the views averaged in inverse depth (`--view-space inverse`)",
                    "hybrid-frame-inside": "`--hybrid-mode frame --no-flip`, the frame's scale from the matches the network puts inside 80 % of the sweep's planes (`--estimator.hybrid.scale-far-fraction 0.8`, no adaptation)",
                    "hybrid-frame-adapt-inside": "`--no-flip` with the frame's scale from the matches the network puts inside 80 % of the sweep's planes (`--estimator.hybrid.scale-far-fraction 0.8`)",
                    "hybrid-frame-adapt-flip-trust": "the default with the sweep's scale weighed by its sources' agreement (`--estimator.hybrid.network-scale-sigma 0.1`)",
                    "hybrid-frame-adapt-flip-harmonic": "the default with the views averaged in inverse depth (`--view-space inverse`)",
                    "hybrid-fill-flip": "`--hybrid-mode fill --flip` (test-time flip average, no adaptation)",
                    "hybrid-blend-flip": "`--hybrid-mode blend --flip` (test-time flip average, no adaptation)",
                    "hybrid-fill-online": "`--online --hybrid-mode fill` (the causal single pass, combined as fill)",
                    "hybrid-blend-online": "`--online` (the causal single pass: no adaptation, no view averaging, poses as read, one network pass; combined as blend)",
                    "hybrid-blend-online-causal3": "`--online --smooth-poses 3 --smooth-causal` (its poses fitted over the 7 frames up to each)",
                    "hybrid-blend-online-causal7": "`--online --smooth-poses 7 --smooth-causal` (its poses fitted over the 15 frames up to each)",
                    "hybrid-blend-online-causal-auto": "`--online --smooth-poses auto --smooth-causal` (the 7-frame trailing fit where its poses jitter above 2 mm)",
                    "hybrid-fill-adapt-flip": "the default with `--hybrid-mode fill`",
                    "hybrid-local-adapt-flip": "the default with `--hybrid-mode local`",
                    "hybrid-blend-adapt-flip": "the default with `--hybrid-mode blend`",
                    "hybrid-frame-adapt-flip-inside": "the default with the frame's scale from the matches the network puts inside 80 % of the sweep's planes (`--estimator.hybrid.scale-far-fraction 0.8`)"}


def adaptation_cell(a) -> str:
    """One sequence's test-time adaptation in a table cell."""
    if not a:
        return "–"
    if not a.get("ran"):
        return "none (too few tuples)" if "too few" in str(a.get("why")) else "none"
    cell = f"{a.get('seconds') or 0:.0f} s, {a.get('steps')} steps"
    return cell + (", initial weights kept" if a.get("chosen_step") == 0 else "")


# the default rule's sets: validation only, never a test set; the two tails also read with pose error (jitter, drift),
# and the real iPhone capture of a source no training reads (record3d_door). The halls (synthetic_far_val, the far
# range) came after the rule was fixed: a column of the table, not of the rule
RULE_SETS = ("tum_val", "icl_val", "tum_val_posenoise", "icl_val_posedrift", "synthetic_val", "record3d_door")
HELD_OUT_SETS = ("synthetic_val", "record3d_door")  # the rule's sets whose source no training read: its tie-break


DEFAULT_ROW = "hybrid-frame-adapt-flip"  # the estimators table's row that is run's default (what a tie keeps)
# run's default where the sequence cannot adapt (a single keyframe tuple, poses that jitter, no trained
# weights): the default row without its adaptation, combined as blend (scripts/fallback_check.py: the
# lowest mean over held-out data, :func:`fallback_rule_pick`)
FALLBACK_ROW = "hybrid-blend-flip"


def held_out_check_sets(batch: str, jitter: bool = True) -> tuple:
    """``(set, title)`` of a check decided on held-out data alone: the rule's held-out sources
    (:data:`HELD_OUT_SETS`) and the fresh procedural rooms of ``batch`` (a letter: ``fresh_rooms_<b>``,
    exact and under drift, and with ``jitter`` under TUM-style jitter; made by ``scripts/fresh_rooms.py``)."""
    name, title = f"fresh_rooms_{batch.lower()}", f"fresh rooms {batch.upper()}"
    return (("synthetic_val", "synthetic rooms"), ("record3d_door", "iPhone LiDAR door"), (name, title),
            (f"{name}_posedrift", f"{title}, pose drift")) + (((f"{name}_posenoise", f"{title}, pose jitter"),) if jitter else ())


# the checks' sets (each script's rule reads these; the fallback's jitter set is its guard, apart)
FALLBACK_CHECK_SETS = held_out_check_sets("B", jitter=False)  # scripts/fallback_check.py
# --online's combination (scripts/online_check.py: the lowest mean over held-out data, as the fallback's): blend
ONLINE_ROW = "hybrid-blend-online"
ONLINE_CHECK_SETS = held_out_check_sets("C")
# what --online does with its poses (scripts/online_smooth_check.py, then scripts/online_jitter_check.py: as read)
ONLINE_SMOOTH_CHECK_SETS = held_out_check_sets("D")
ONLINE_JITTER_CHECK_SETS = held_out_check_sets("E")


def default_rule_pick(rows: dict, incumbent: str | None = DEFAULT_ROW, sets: tuple = RULE_SETS,
                      held_out: tuple = HELD_OUT_SETS) -> str | None:
    """The row the default rule picks (README "Estimators"): among the rows with every set of
    :data:`RULE_SETS`, those whose mean AbsRel is within 5 % of the best mean, then the best mean AbsRel
    over the held-out sources (:data:`HELD_OUT_SETS`: the unseen procedural rooms and the real iPhone
    capture), compared at the table's precision (three decimals: a smaller difference is not a
    measurement, e.g. two rows whose adaptation ran a different number of steps in its time budget); a
    tie keeps ``incumbent`` (run's current default) when it is among the tied, else goes to the lower
    mean. It reads the validation sets alone: a test column cannot move it. Another question's rule
    names its own ``sets`` and ``held_out`` (both the same: the best mean at three decimals)."""
    means = {}
    for name, x in rows.items():
        v = dict(zip(sets, (((x.get("sets") or {}).get(s) or {}).get("prediction", {}).get("abs_rel") for s in sets)))
        if all(a is not None for a in v.values()):
            means[name] = (sum(v.values()) / len(v), round(sum(v[s] for s in held_out) / len(held_out), 3))
    if not means:
        return None
    best = min(m for m, _ in means.values())
    band = {n: mr for n, mr in means.items() if mr[0] <= 1.05 * best}
    held = min(r for _, r in band.values())
    tied = [n for n, (_, r) in band.items() if r == held]
    return incumbent if incumbent in tied else min(tied, key=lambda n: band[n][0])


def fallback_rule_pick(rows: dict, incumbent: str | None = FALLBACK_ROW, cols: tuple = FALLBACK_CHECK_SETS) -> str | None:
    """What ``run`` should do where its adaptation is skipped: over the rows that do not adapt, the lowest
    mean AbsRel over held-out data alone (``cols``, by default :data:`FALLBACK_CHECK_SETS`: the default
    rule's held-out sources and fresh procedural rooms, ``scripts/fallback_check.py``; --online's:
    :data:`ONLINE_CHECK_SETS`), at three decimals, a tie keeping ``incumbent``. Run takes
    :data:`FALLBACK_ROW` (and :data:`ONLINE_ROW`); a table that picks another row asks for another choice.
    Rows without every one of those sets (the estimators table's): None."""
    sets = tuple(s for s, _ in cols)
    return default_rule_pick({n: x for n, x in rows.items() if not (x.get("key") or {}).get("adapt")}, incumbent,
                             sets=sets, held_out=sets)


def depth_cell(p: dict) -> str:
    """A run-protocol row's cell: AbsRel / δ<1.25 % / scale MAD ("–" when not measured)."""
    return "–" if not p else f"{fmt(p.get('abs_rel'))} / {fmt(p.get('delta_125'), '{:.1f}')} / {fmt(p.get('scale_ratio_mad'))}"


SHARED_MARKS = ("‡", "§", "¶")  # the estimators table's marks of the rows run on another row's adapted weights


@renderer("estimators")
def estimators_table(results: dict) -> str:
    """``run``'s estimators (``scripts/estimators.py``): per set AbsRel / δ<1.25 % / per-frame scale
    spread (MAD of GT / prediction), and the test-time adaptation's seconds (its budget is time: what it
    did depends on the load). No per-keyframe timings: the runs are sequential on a shared machine, so their
    seconds measure the load (the benchmarks time estimators interleaved)."""
    r = need(results, "estimators")
    rows = r["data"]["rows"]
    sets = [(s, t) for s, t in ESTIMATOR_SETS if any(s in (x.get("sets") or {}) for x in rows.values())]
    lines = ["| estimator | " + " | ".join(f"{t}: AbsRel / δ<1.25 % / scale MAD" for _, t in sets)
             + " | adaptation per sequence, by set |", "|" + "---|" * (len(sets) + 2)]
    marks: dict = {}  # donor row -> its mark: one per donor, so a row says whose adaptation it reused
    for name, x in rows.items():
        cells, adapt, shared = [], [], []
        for s, _ in sets:
            row = (x.get("sets") or {}).get(s) or {}
            p = row.get("prediction") or {}
            cells.append(depth_cell(p))
            if row.get("adaptation"):
                adapt.append(", ".join(adaptation_cell(a) for a in row["adaptation"]))
                shared += [f for f, a in zip(row.get("adaptation_from") or [], row["adaptation"]) if (a or {}).get("ran")]
        label = ESTIMATOR_LABELS.get(name, f"`{x.get('run_args', name)}`")
        if shared and len(set(shared)) == 1 and shared[0] != name:  # every adaptation it ran on is one other row's
            label += " " + marks.setdefault(shared[0], SHARED_MARKS[len(marks) % len(SHARED_MARKS)])
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {' / '.join(adapt) if adapt else '–'} |")
    note = ("Every row but `--online` and `--view-window 0` averages each keyframe's depth with its agreeing neighbours "
            "(the run's default view averaging, docs/filtering.md).")
    for donor, mark in marks.items():
        note += (f" {mark}: the adaptation of the row {ESTIMATOR_LABELS.get(donor, donor).partition(' (')[0]}, reused (the same "
                 "adapted weights on every sequence): the row differs from it only after the adaptation, so their "
                 "difference is paired and the adaptation's run-to-run spread (docs/adapt.md) is not in it.")
    pick = default_rule_pick(rows)
    if pick is not None:
        note += f" The default rule, on the validation sets alone, picks: {ESTIMATOR_LABELS.get(pick, pick)}."
    note += (" Where run cannot adapt (e.g. poses that jitter) it takes "
             f"{ESTIMATOR_LABELS.get(FALLBACK_ROW, FALLBACK_ROW)}, decided on held-out data (README, \"The fallback on held-out data\").")
    return "\n".join(lines) + "\n\n" + note + "\n\n" + source_line(r)



VIEW_SETS = tuple((s, t) for s, t in ESTIMATOR_SETS if s in ("tum_val", "icl_val", "synthetic_val"))  # the settings' choice: exact-pose validation sets only


def _view_set_means(rows: list[dict], space: str | None = "depth") -> dict:
    """``{(row, window, rel): {set: frame-weighted AbsRel}}`` of ``scripts/view_average_sweep.py``'s rows
    averaged in ``space`` (and those left as they are, window 0); ``space=None``: keyed
    ``(row, window, rel, space)`` over every space."""
    acc: dict = {}
    for x in rows:
        sp = x.get("space", "depth") if x["window"] else None
        if space is not None and sp not in (None, space):
            continue
        k = (x["row"], x["window"], x["rel"]) + ((sp,) if space is None else ())
        a = acc.setdefault(k, {}).setdefault(x["set"], [0.0, 0])
        a[0] += x["abs_rel"] * x["frames"]
        a[1] += x["frames"]
    return {k: {s: v[0] / v[1] for s, v in d.items() if v[1]} for k, d in acc.items()}


@renderer("view_average")
def view_average_table(results: dict) -> str:
    """The view averaging's window x threshold on the validation sets (``scripts/view_average_sweep.py``):
    the mean over the sets of AbsRel for the frame mode's own maps (``--online``'s), then each estimator off / at the default."""
    r = need(results, "view_average")
    means = _view_set_means(r["data"]["rows"])
    base = "hybrid-frame"
    windows = sorted({w for (row, w, _) in means if row == base and w})
    rels = sorted({rel for (row, w, rel) in means if row == base and w})
    off = means.get((base, 0, 0.0), {})

    def mean(d):
        v = [d[s] for s, _ in VIEW_SETS if s in d]
        return sum(v) / len(v) if len(v) == len(VIEW_SETS) else None

    lines = ["| `--view-window` \\ `--view-rel` | " + " | ".join(f"{x:g}" for x in rels) + " |", "|" + "---|" * (len(rels) + 1),
             f"| 0 (off) | {fmt(mean(off))} |" + " |" * (len(rels) - 1)]
    for w in windows:
        lines.append(f"| {w} | " + " | ".join(fmt(mean(means.get((base, w, x), {}))) for x in rels) + " |")
    lines += ["", "| estimator's own maps | " + " | ".join(f"{t}: off -> 8 / 0.3" for _, t in VIEW_SETS) + " |",
              "|" + "---|" * (len(VIEW_SETS) + 1)]
    for row in dict.fromkeys(k[0] for k in means):
        a, b = means.get((row, 0, 0.0), {}), means.get((row, 8, 0.3), {})
        lines.append(f"| {ESTIMATOR_LABELS.get(row, row)} | " + " | ".join(
            f"{fmt(a.get(s))} -> {fmt(b.get(s))}" for s, _ in VIEW_SETS) + " |")
    return "\n".join(lines) + "\n\n" + source_line(r)

# the five validation columns the view averaging's space was measured on (the rule's before the door joined it)
VIEW_SPACE_SETS = tuple((s, t) for s, t in ESTIMATOR_SETS if s in RULE_SETS and s != "record3d_door")
# whose own maps a row's runs hold, where its estimators-table label names its averaging instead
VIEW_SPACE_LABELS = {"hybrid-frame-adapt-harmonic": "the `--no-flip` default's adapted maps (`monoprior run SEQ --no-flip`'s "
                                                    "`OUT/depth_single/`: the `--view-space inverse` row's runs)"}


@renderer("view_spaces")
def view_spaces_table(results: dict) -> str:
    """The view averaging's mean taken in depth, log or inverse depth (``scripts/view_average_sweep.py
    --spaces depth,log,inverse --name view_spaces``): each estimator's own maps, AbsRel per validation set
    and the mean over the five, off and at the default window and threshold in each space (four decimals:
    the spaces differ in the fourth)."""
    r = need(results, "view_spaces")
    means = _view_set_means(r["data"]["rows"], space=None)
    names = {"depth": "depth (arithmetic, the default)", "log": "log (geometric)", "inverse": "inverse (harmonic)"}
    lines = ["| estimator's own maps | averaged | " + " | ".join(t for _, t in VIEW_SPACE_SETS) + " | mean of the five |",
             "|" + "---|" * (len(VIEW_SPACE_SETS) + 3)]
    for row in dict.fromkeys(k[0] for k in means):
        for k in sorted((k for k in means if k[0] == row), key=lambda k: (k[1], ("depth", "log", "inverse").index(k[3]) if k[3] else -1)):
            d = means[k]
            v = [d.get(s) for s, _ in VIEW_SPACE_SETS]
            m = sum(v) / len(v) if all(x is not None for x in v) else None
            how = "off" if not k[1] else f"{k[1]} / {k[2]:g}, {names.get(k[3], k[3])}"
            label = VIEW_SPACE_LABELS.get(row) or ESTIMATOR_LABELS.get(row, row)
            lines.append(f"| {label} | {how} | " + " | ".join(fmt(x, "{:.4f}") for x in v)
                         + f" | {fmt(m, '{:.4f}')} |")
    return "\n".join(lines) + "\n\n" + source_line(r)


def _steps_cell(a) -> str:
    """One sequence's adaptation steps ("kept": it wrote the initial weights, docs/adapt.md)."""
    a = a or {}
    return "none" if not a.get("ran") else f"{a.get('steps')}" + (" kept" if a.get("chosen_step") == 0 else "")


@renderer("adapt_spread")
def adapt_spread_table(results: dict) -> str:
    """The default estimator with each adaptation seed (``scripts/estimators.py --seeds``): AbsRel per
    set of the default rule and seed (four decimals), the seeds' range, and the mean over those sets; each seed's
    adaptation steps per sequence in the last column. The range is the adaptation's run-to-run spread on
    one machine: a difference between adapted rows of the estimators table smaller than it is not one."""
    r = need(results, "adapt_spread")
    rows = r["data"]["rows"]
    cols = tuple((s, t) for s, t in ESTIMATOR_SETS if s in RULE_SETS)
    lines = ["| adaptation seed | " + " | ".join(t for _, t in cols) + f" | mean of the {len(cols)} | steps per sequence, by set |",
             "|" + "---|" * (len(cols) + 3)]
    per = {}
    for name, x in sorted(rows.items(), key=lambda kv: int(kv[0].removeprefix("seed"))):  # rows "seed<K>"
        sets = x.get("sets") or {}
        v = [((sets.get(s) or {}).get("prediction") or {}).get("abs_rel") for s, _ in cols]
        for (s, _), a in zip(cols, v):
            if a is not None:
                per.setdefault(s, []).append(a)
        m = sum(v) / len(v) if all(a is not None for a in v) else None
        if m is not None:
            per.setdefault("mean", []).append(m)
        steps = " / ".join(", ".join(_steps_cell(a) for a in (sets.get(s) or {}).get("adaptation") or [])
                           for s, _ in cols if s in sets)
        lines.append(f"| {name.removeprefix('seed')} | " + " | ".join(fmt(a, "{:.4f}") for a in v) + f" | {fmt(m, '{:.4f}')} | {steps} |")
    rng = [max(per[s]) - min(per[s]) if len(per.get(s, [])) > 1 else None for s, _ in cols]
    mr = max(per["mean"]) - min(per["mean"]) if len(per.get("mean", [])) > 1 else None
    lines.append("| range (max - min) | " + " | ".join(fmt(a, "{:.4f}") for a in rng) + f" | {fmt(mr, '{:.4f}')} | |")
    return "\n".join(lines) + "\n\n" + source_line(r)


SHORT_CLIPS_DEFAULT = "adapt"  # the short-clips table's row that is run's default on clips (what a tie keeps)
SHORT_CLIPS_RULE_ROWS = ("none", "adapt", "adapt-check1")  # the rows its rule picks between (scripts/short_clips.py)
SHORT_CLIP_LABELS = {"none": "`monoprior run CLIP --no-adapt --hybrid-mode frame` (not adapted)",
                     "adapt": "`monoprior run CLIP --adapt` (adapted on every tuple, none held out)",
                     "adapt-check1": "`monoprior run CLIP --adapt-holdout 1` (one tuple held out: early stopping and the gate)",
                     "adapt-labelled": "adapted unless the pseudo-labels cover < 5 % of the pixels (none held out: "
                                       "`min_unchecked_labelled`, scripts/clip_gate.py)"}
# scripts/clip_gate.py's clips: no choice had seen them (the halls, six fresh procedural rooms exact and under drift)
CLIP_GATE_SETS = (("synthetic_far_val", "synthetic halls (far range)"), ("fresh_rooms", "fresh procedural rooms"),
                  ("fresh_rooms_posedrift", "fresh rooms, pose drift"))


def _clips_table(r: dict, cols: tuple, held_out: tuple, rule_rows: tuple, incumbent: str) -> str:
    """Rows of clip runs (per set AbsRel / δ<1.25 % / scale MAD over its clips, the means, the clips each
    row adapted) and the pick of :func:`default_rule_pick` over ``rule_rows`` on ``cols``."""
    rows = r["data"]["rows"]
    sets = tuple(s for s, _ in cols)
    both = f"mean of the {len(cols)} / held-out sources" if set(held_out) != set(sets) else f"mean of the {len(cols)}"
    lines = ["| clips | " + " | ".join(f"{t}: AbsRel / δ<1.25 % / scale MAD" for _, t in cols) + f" | {both} | clips adapted |",
             "|" + "---|" * (len(cols) + 3)]
    order = {n: i for i, n in enumerate(SHORT_CLIP_LABELS)}
    for name, x in sorted(rows.items(), key=lambda kv: order.get(kv[0], len(order))):
        cells, v, ran, n, kept = [], {}, 0, 0, 0
        for s in sets:
            cell = (x.get("sets") or {}).get(s) or {}
            v[s] = (cell.get("prediction") or {}).get("abs_rel")
            cells.append(depth_cell(cell.get("prediction") or {}))
            clips = cell.get("clips") or []
            ran, n = ran + sum(bool(c.get("ran")) for c in clips), n + len(clips)
            kept += sum(bool(c.get("ran")) and c.get("chosen_step") == 0 for c in clips)
        mean = "–"
        if all(a is not None for a in v.values()):
            mean = f"{sum(v.values()) / len(v):.4f}"
            if set(held_out) != set(sets):
                mean += f" / {sum(v[s] for s in held_out) / len(held_out):.4f}"
        adapted = f"{ran} of {n}" + (f" ({kept} kept the initial weights)" if kept else "")
        label = (SHORT_CLIP_LABELS.get(name, name) + (": run's default on clips" if name == SHORT_CLIPS_DEFAULT else "")
                 + ("" if name in rule_rows else " (not decided here)"))
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {mean} | {adapted} |")
    pick = default_rule_pick({n: rows[n] for n in rule_rows if n in rows}, incumbent=incumbent, sets=sets, held_out=held_out)
    note = f"The rule over {', '.join(f'`{n}`' for n in rule_rows)} picks: {SHORT_CLIP_LABELS.get(pick, pick)}." if pick else ""
    return "\n".join(lines) + "\n\n" + note + "\n\n" + source_line(r)


@renderer("short_clips")
def short_clips_table(results: dict) -> str:
    """Clips too short for the adaptation's held-out check (``scripts/short_clips.py``): per set of the
    default rule AbsRel / δ<1.25 % / scale MAD over its clips, the mean over the sets and over the held-out
    sources, the clips each row adapted, and the default rule's pick between its rows."""
    cols = tuple((s, t) for s, t in ESTIMATOR_SETS if s in RULE_SETS)
    return _clips_table(need(results, "short_clips"), cols, HELD_OUT_SETS, SHORT_CLIPS_RULE_ROWS, SHORT_CLIPS_DEFAULT)


@renderer("clip_gate")
def clip_gate_table(results: dict) -> str:
    """The clip gate on clips no choice had seen (``scripts/clip_gate.py``): the same cells over its three
    sets, and its rule's pick (the lowest mean at three decimals)."""
    r = need(results, "clip_gate")
    sets = tuple(s for s, _ in CLIP_GATE_SETS)
    return _clips_table(r, CLIP_GATE_SETS, sets, tuple(n for n in SHORT_CLIP_LABELS if n in r["data"]["rows"]), SHORT_CLIPS_DEFAULT)


@renderer("fresh_rooms")
def fresh_rooms_table(results: dict) -> str:
    """Estimators-table rows on the fresh rooms read whole (``scripts/fresh_rooms.py``): per set AbsRel /
    δ<1.25 % / scale MAD, the mean, the rooms adapted, and which row has the lowest mean (it chooses nothing)."""
    r = need(results, "fresh_rooms")
    rows = r["data"]["rows"]
    cols = CLIP_GATE_SETS[1:]
    lines = ["| estimator | " + " | ".join(f"{t}: AbsRel / δ<1.25 % / scale MAD" for _, t in cols) + " | mean | rooms adapted |",
             "|" + "---|" * (len(cols) + 3)]
    means = {}
    order = {e: i for i, e in enumerate(ESTIMATOR_LABELS)}
    for name, x in sorted(rows.items(), key=lambda kv: order.get(kv[0], len(order))):
        cells = [(x["sets"].get(s) or {}).get("prediction") or {} for s, _ in cols]
        v = [c.get("abs_rel") for c in cells]
        if all(a is not None for a in v):
            means[name] = sum(v) / len(v)
        runs = [a for s, _ in cols for a in ((x["sets"].get(s) or {}).get("adaptation") or [])]
        kept = sum(bool(a.get("ran")) and a.get("chosen_step") == 0 for a in runs)
        adapted = (f"{sum(bool(a.get('ran')) for a in runs)} of {len(runs)}" + (f" ({kept} kept the initial weights)" if kept else "")
                   if runs else "–")
        lines.append(f"| {ESTIMATOR_LABELS.get(name, name)} | "
                     + " | ".join(depth_cell(c) for c in cells) + f" | {fmt(means.get(name), '{:.4f}')} | {adapted} |")
    best = min(means, key=means.get) if means else None
    note = f"Lowest mean: {ESTIMATOR_LABELS.get(best, best)}." if best else ""
    return "\n".join(lines) + "\n\n" + note + "\n\n" + source_line(r)


def _held_out_check_table(r: dict, cols: tuple, incumbent: str, guard: tuple | None = None) -> str:
    """Rows without adaptation decided on held-out data alone (:func:`fallback_rule_pick`'s rule over
    ``cols``): per set AbsRel / δ<1.25 % / scale MAD, their mean (the rule's), a ``guard`` column
    ((set, title), or None), the default rule's six-set mean beside it (deciding nothing), the pick."""
    rows = r["data"]["rows"]
    sets = tuple(s for s, _ in cols)
    extra = [guard[0]] if guard else []
    lines = ["| estimator (no adaptation) | " + " | ".join(f"{t}: AbsRel / δ<1.25 % / scale MAD" for _, t in cols)
             + f" | mean of the {len(sets)} held-out | " + (f"{guard[1]} | " if guard else "")
             + "mean of the default rule's 6 |", "|" + "---|" * (len(sets) + 3 + len(extra))]
    mean = lambda v: fmt(sum(v) / len(v), "{:.4f}") if all(a is not None for a in v) else "–"
    for name, x in rows.items():
        p = {s: (x["sets"].get(s) or {}).get("prediction") or {} for s in set(sets) | set(RULE_SETS) | set(extra)}
        lines.append(f"| {ESTIMATOR_LABELS.get(name, name)} | " + " | ".join(depth_cell(p[s]) for s in sets)
                     + f" | {mean([p[s].get('abs_rel') for s in sets])} | " + "".join(f"{depth_cell(p[s])} | " for s in extra)
                     + f"{mean([p[s].get('abs_rel') for s in RULE_SETS])} |")
    pick = fallback_rule_pick(rows, incumbent, cols=cols)
    note = (f"The lowest held-out mean (three decimals, a tie keeping {ESTIMATOR_LABELS.get(incumbent, incumbent).partition(' (')[0]}): "
            f"{ESTIMATOR_LABELS.get(pick, pick)}.") if pick else ""
    return "\n".join(lines) + "\n\n" + note + "\n\n" + source_line(r)


@renderer("fallback_check")
def fallback_check_table(results: dict) -> str:
    """Run's combination without adaptation decided on held-out data (``scripts/fallback_check.py``), with
    its jitter guard; the incumbent is the fallback when the check was written down."""
    return _held_out_check_table(need(results, "fallback_check"), FALLBACK_CHECK_SETS, "hybrid-frame-flip",
                                 guard=("fresh_rooms_b_posenoise", "fresh rooms B, pose jitter (the guard)"))


@renderer("online_check")
def online_check_table(results: dict) -> str:
    """``--online``'s combination decided on held-out data (``scripts/online_check.py``)."""
    return _held_out_check_table(need(results, "online_check"), ONLINE_CHECK_SETS, "hybrid-frame-online")


@renderer("online_smooth_check")
def online_smooth_check_table(results: dict) -> str:
    """``--online``'s poses as read or smoothed by trailing fits, decided on held-out data (``scripts/online_smooth_check.py``)."""
    return _held_out_check_table(need(results, "online_smooth_check"), ONLINE_SMOOTH_CHECK_SETS, "hybrid-blend-online")


@renderer("online_jitter_check")
def online_jitter_check_table(results: dict) -> str:
    """``--online``'s poses as read or smoothed by the trailing fit where they jitter (``scripts/online_jitter_check.py``)."""
    return _held_out_check_table(need(results, "online_jitter_check"), ONLINE_JITTER_CHECK_SETS, "hybrid-blend-online")


ROTATION_CHECK_LABELS = {"default-as-read": "`monoprior run SEQ --smooth-poses 0` (the default, poses as read: what it does on these sets)",
                         "default-smoothed": "`monoprior run SEQ --smooth-poses 3` (the default, poses smoothed: what a rotation trigger would do)",
                         "no-adapt-as-read": "`monoprior run SEQ --no-adapt --smooth-poses 0` (without adaptation, poses as read; after the pick)",
                         "no-adapt-smoothed": "`monoprior run SEQ --no-adapt --smooth-poses 3` (without adaptation, poses smoothed; after the pick)"}
ROTATION_CHECK_SETS = (("fresh_rooms_f_rotjitter", "fresh rooms F, 0.2° rotation jitter"), ("tum_val", "TUM fr1_xyz val"))


@renderer("rotation_jitter_check")
def rotation_jitter_check_table(results: dict) -> str:
    """Run's default with its poses as read or smoothed where only the rotations jitter
    (``scripts/rotation_jitter_check.py``): per set AbsRel / δ<1.25 % / scale MAD, the steps each room's
    adaptation kept, the sets' median rotation residual as read, and the script's pick."""
    r = need(results, "rotation_jitter_check")
    d = r["data"]
    rows = d["rows"]
    lines = ["| run | " + " | ".join(f"{t}: AbsRel / δ<1.25 % / scale MAD" for _, t in ROTATION_CHECK_SETS) + " | adaptation's chosen step, by fresh room |",
             "|" + "---|" * (len(ROTATION_CHECK_SETS) + 2)]
    for name, label in ROTATION_CHECK_LABELS.items():
        x = rows.get(name)
        if x is None:
            continue
        cells = [(x["sets"].get(s) or {}) for s, _ in ROTATION_CHECK_SETS]
        steps = ", ".join(str(a.get("chosen_step")) for a in cells[0].get("adaptation") or [])
        lines.append(f"| {label} | " + " | ".join(depth_cell(c.get("prediction") or {}) for c in cells) + f" | {steps or '–'} |")
    res = d.get("residuals") or {}
    rot = {s: [v["jitter_rotation_deg"] for v in res.get(s, [])] for s, _ in ROTATION_CHECK_SETS}
    note = ("Median rotation residual as read (the 7-frame fit): " + "; ".join(
        f"{t} {fmt(min(rot[s]), '{:.3f}')}-{fmt(max(rot[s]), '{:.3f}')}°" if len(rot[s]) > 1 else f"{t} {fmt(rot[s][0], '{:.3f}')}°"
        for s, t in ROTATION_CHECK_SETS if rot[s]) + ".")
    pick = d.get("pick")
    if pick:
        note += f" The rule picks {ROTATION_CHECK_LABELS[pick].partition(' (')[0]}: " + (
            "the rotation trigger joins `--smooth-poses auto`." if pick == "default-smoothed" else "`--smooth-poses auto` stays as it is.")
    return "\n".join(lines) + "\n\n" + note + "\n\n" + source_line(r)


POSE_REFINE_LABELS = {"default": "`monoprior run SEQ --no-refine-poses-auto` (the default of the time: jittering poses smoothed, "
                                  "not refined)",
                      "default-refined": "`monoprior run SEQ --refine-poses` (the same, its poses bundle-adjusted first)"}
POSE_REFINE_SETS = (("fresh_rooms_j_posenoise", "fresh rooms J, 5 mm / 0.2° jitter"),
                    ("fresh_rooms_j_rotjitter", "fresh rooms J, 0.2° rotation jitter"),
                    ("fresh_rooms_j", "fresh rooms J, exact (guard)"), ("tum_val", "TUM fr1_xyz val (guard)"),
                    ("record3d_door", "iPhone LiDAR door (guard)"))


def refinement_check_table(r: dict, labels: dict, sets: tuple, perturbed: int, refined: str, option: str) -> str:
    """A check of run's default with and without a pose refinement (``scripts/pose_refine_check.py``,
    ``refine_auto_check.py``; ``r`` its result, ``labels`` row -> label, ``sets`` (name, title), the first
    ``perturbed`` of them the rule's mean, ``refined`` the refining row, ``option`` its command-line option):
    per set AbsRel / δ<1.25 % / scale MAD, the mean over the perturbed sets, what the refinement did (the
    median correction and reprojection error over each set's refined sequences) and the pick."""
    d = r["data"]
    rows = d["rows"]
    lines = ["| run | " + " | ".join(f"{t}: AbsRel / δ<1.25 % / scale MAD" for _, t in sets)
             + f" | mean of the {perturbed} perturbed |", "|" + "---|" * (len(sets) + 2)]
    for name, label in labels.items():
        x = rows.get(name)
        if x is None:
            continue
        p = [((x["sets"].get(s) or {}).get("prediction")) or {} for s, _ in sets]
        vals = [c.get("abs_rel") for c in p[:perturbed]]
        mean = fmt(sum(vals) / len(vals), "{:.4f}") if all(v is not None for v in vals) else "–"
        lines.append(f"| {label} | " + " | ".join(depth_cell(c) for c in p) + f" | {mean} |")
    rec = d.get("refinement") or {}
    parts = []
    for s, t in sets:
        rs = [x for x in rec.get(s, []) if x.get("refined")]
        if rs:
            rot = sorted(x["rotation_deg"] for x in rs)
            before = sorted(x["reprojection_px"][0] for x in rs)
            after = sorted(x["reprojection_px"][1] for x in rs)
            secs = sorted(x["seconds"].get("total", 0.0) for x in rs)
            mid = lambda v: v[len(v) // 2]  # noqa: E731
            parts.append(f"{t} {mid(rot):.2f}° ({mid(before):.2f} -> {mid(after):.2f} px, {mid(secs):.0f} s)")
    note = ("What the refinement did (median over each set's sequences: the median rotation correction, the median "
            "reprojection error before and after, seconds): " + "; ".join(parts) + ".") if parts else ""
    pick = d.get("pick")
    if pick:
        note += f" The rule picks {labels[pick].partition(' (')[0]}: " + (
            f"{option} becomes run's default." if pick == refined else f"{option} stays an option.")
    return "\n".join(lines) + "\n\n" + note.strip() + "\n\n" + source_line(r)


@renderer("pose_refine_check")
def pose_refine_check_table(results: dict) -> str:
    """Run's default with and without ``--refine-poses`` (``scripts/pose_refine_check.py``):
    :func:`refinement_check_table`."""
    return refinement_check_table(need(results, "pose_refine_check"), POSE_REFINE_LABELS, POSE_REFINE_SETS, 2,
                                  "default-refined", "`--refine-poses`")


REFINE_AUTO_LABELS = {"default": "`monoprior run SEQ --no-refine-poses-auto` (the default as it was: jittering poses smoothed, "
                                 "not refined)",
                      "default-refine-auto": "`monoprior run SEQ` (the default since: its poses bundle-adjusted first where "
                                             "their centres jitter above 2 mm, `--refine-poses-auto`)"}
REFINE_AUTO_SETS = (("fresh_rooms_l_posenoise", "fresh rooms L, 5 mm / 0.2° jitter"),
                    ("fresh_rooms_l_mild", "fresh rooms L, 3 mm / 0.1° jitter"),
                    ("tum_val_posenoise", "TUM val, pose jitter (guard)"))
REFINE_AUTO_QUIET = {"fresh_rooms_l": "fresh rooms L, exact", "tum_val": "TUM fr1_xyz val", "icl_val": "ICL-NUIM kt2 val",
                     "synthetic_val": "synthetic rooms", "icl_val_posedrift": "ICL val, pose drift",
                     "record3d_door": "iPhone LiDAR door"}


@renderer("refine_auto_check")
def refine_auto_check_table(results: dict) -> str:
    """Run's default with and without ``--refine-poses-auto`` (``scripts/refine_auto_check.py``):
    :func:`refinement_check_table`, any other set where the trigger fired among its guards, and the
    trigger's jitter on every set."""
    r = need(results, "refine_auto_check")
    d = r["data"]
    sets = (*REFINE_AUTO_SETS, *((s, f"{REFINE_AUTO_QUIET.get(s, s)} (guard)") for s in d.get("guards", [])
                                 if s not in dict(REFINE_AUTO_SETS)))
    table = refinement_check_table(r, REFINE_AUTO_LABELS, sets, 2, "default-refine-auto", "`--refine-poses-auto`")
    trig = d.get("trigger") or {}
    titles = {**dict(REFINE_AUTO_SETS), **REFINE_AUTO_QUIET}

    def span(rs):
        mm = sorted(1000 * x["jitter_m"] for x in rs if x.get("jitter_m") is not None)
        lo, hi = (f"{v:.2f}" for v in (mm[0], mm[-1])) if mm else ("–", "–")
        return lo if lo == hi else f"{lo}-{hi}"

    line = ("The trigger (camera-centre jitter per axis as read, mm; fires above 2): " + "; ".join(
        f"{titles.get(s, s)} {span(rs)} ({sum(x['fires'] for x in rs)} of {len(rs)} fire)" for s, rs in trig.items()) + ".") if trig else ""
    head, _, tail = table.rpartition("\n\n")
    return head + ("\n\n" + line if line else "") + "\n\n" + tail


CLOSEUP_JITTER_SETS = (("record3d_door_jitter", "iPhone LiDAR door, 1 mm / 0.05° jitter"),
                       ("fresh_rooms_m_closeup_jitter", "fresh rooms M at an eighth of their size, 1 mm / 0.05° jitter"))
CLOSEUP_JITTER_QUIET = {"tum_val": "TUM fr1_xyz val", "icl_val": "ICL-NUIM kt2 val", "synthetic_val": "synthetic rooms",
                        "tum_val_posenoise": "TUM val, pose jitter", "icl_val_posedrift": "ICL val, pose drift",
                        "record3d_door": "iPhone LiDAR door", "synthetic_far_val": "synthetic halls",
                        "fresh_rooms_m_closeup": "fresh rooms M at an eighth, exact"}
CLOSEUP_JITTER_LABELS = {"default": "`monoprior run SEQ --no-scaled-jitter-trigger` (the default before the check: the trigger in metres as read)",
                         "default-scaled-trigger": "`monoprior run SEQ` (`--scaled-jitter-trigger`, the default now: the trigger at the depth range's scale)"}


@renderer("closeup_jitter_check")
def closeup_jitter_check_table(results: dict) -> str:
    """Run's default with and without ``--scaled-jitter-trigger`` (``scripts/closeup_jitter_check.py``):
    :func:`refinement_check_table` on the jittered close-ups and any guard, whether each run adapted, and the
    trigger on every set (jitter as read, the depth-range scale, whether it fires as read and scaled)."""
    r = need(results, "closeup_jitter_check")
    d = r["data"]
    titles = {**dict(CLOSEUP_JITTER_SETS), **CLOSEUP_JITTER_QUIET}
    sets = (*CLOSEUP_JITTER_SETS, *((s, f"{titles.get(s, s)} (guard)") for s in d.get("guards", [])))
    table = refinement_check_table(r, CLOSEUP_JITTER_LABELS, sets, 2, "default-scaled-trigger", "`--scaled-jitter-trigger`")
    adapted = []
    for name, label in CLOSEUP_JITTER_LABELS.items():
        cells = (d["rows"].get(name) or {}).get("sets", {})
        ran = [a.get("ran") for s, _ in sets for a in (cells.get(s) or {}).get("adaptation", [])]
        if ran:
            adapted.append(f"{label.partition(' (')[0]} {sum(bool(x) for x in ran)} of {len(ran)}")
    trig = d.get("trigger") or {}

    def cell(s, rs):
        mm = sorted(1000 * x["jitter_m"] for x in rs if x.get("jitter_m") is not None)
        sc = sorted(x["scale"] for x in rs)
        span = (lambda v, f: f.format(v[0]) if f.format(v[0]) == f.format(v[-1]) else f"{f.format(v[0])}-{f.format(v[-1])}")  # noqa: E731
        return (f"{titles.get(s, s)} {span(mm, '{:.2f}')} mm at scale {span(sc, '{:.3g}')} "
                f"(fires as read {sum(x['fires'] for x in rs)} of {len(rs)}, scaled {sum(x['fires_scaled'] for x in rs)})")

    line = ("The trigger (camera-centre jitter per axis as read; it fires above 2 mm, as read or times the scale): "
            + "; ".join(cell(s, rs) for s, rs in trig.items() if rs) + ".") if trig else ""
    extra = "\n\n".join(x for x in (("Runs adapted: " + "; ".join(adapted) + ".") if adapted else "", line) if x)
    head, _, tail = table.rpartition("\n\n")
    return head + ("\n\n" + extra if extra else "") + "\n\n" + tail


FOCAL_REFINE_SETS = (("fresh_rooms_n_focal0.95", "fresh rooms N, focal lengths x 0.95", 0.95),
                     ("fresh_rooms_n_focal1.05", "fresh rooms N, focal lengths x 1.05", 1.05),
                     ("fresh_rooms_n", "fresh rooms N, focal lengths as rendered", 1.0),
                     ("tum_val_focal1.05", "TUM fr1_xyz val, focal lengths x 1.05", 1.05),
                     ("record3d_door_focal1.05", "iPhone LiDAR door, focal lengths x 1.05", 1.05),
                     ("tum_val", "TUM fr1_xyz val, as calibrated", 1.0),
                     ("record3d_door", "iPhone LiDAR door, as calibrated", 1.0))
FOCAL_REFINE_LABELS = {"default": "`monoprior run SEQ --no-refine-poses-auto` (the default; poses and focal lengths as given)",
                       "default-refined": "`monoprior run SEQ --refine-poses` (poses refined, focal lengths as given)",
                       "default-refined-focal": "`monoprior run SEQ --refine-poses --refine-focal` (poses and focal lengths refined)"}


@renderer("focal_refine_check")
def focal_refine_check_table(results: dict) -> str:
    """Run's default with the focal lengths as given, its poses refined, and its poses and focal lengths
    refined (``scripts/focal_refine_check.py``): per set AbsRel / δ<1.25 % / scale MAD, the focal lengths
    found (each set's median factor times the error it was given: 1 is the truth, or the calibration), and
    the rule's figures and verdict."""
    r = need(results, "focal_refine_check")
    d = r["data"]
    rows = d["rows"]
    lines = ["| run | " + " | ".join(f"{t}: AbsRel / δ<1.25 % / scale MAD" for _, t, _ in FOCAL_REFINE_SETS) + " |",
             "|" + "---|" * (len(FOCAL_REFINE_SETS) + 1)]
    for name, label in FOCAL_REFINE_LABELS.items():
        x = rows.get(name)
        if x is not None:
            lines.append(f"| {label} | " + " | ".join(depth_cell(((x["sets"].get(s) or {}).get("prediction")) or {})
                                                       for s, _, _ in FOCAL_REFINE_SETS) + " |")
    rec = (d.get("refinement") or {}).get("default-refined-focal") or {}
    found = []
    for s, t, given in FOCAL_REFINE_SETS:
        rs = [x for x in rec.get(s, []) if x.get("refined") and x.get("focal_factor")]
        if rs:
            f = sorted(given * x["focal_factor"][0] for x in rs)
            sd = sorted(given * x["focal_std"][0] for x in rs)
            span = f"{f[0]:.3f}" if f"{f[0]:.3f}" == f"{f[-1]:.3f}" else f"{f[0]:.3f}-{f[-1]:.3f}"
            found.append(f"{t} {span} (± {sd[len(sd) // 2]:.3f})")
    note = ("Focal lengths found by `--refine-focal`, times the rendered or calibrated ones (each sequence's factor times "
            "the error given; ± its standard deviation with a pixel's noise): " + "; ".join(found) + ".") if found else ""
    if "verdict" in d:
        note += (f" The rule (fresh rooms N): the focal errors cost the default {d['cost']:.3f} AbsRel on the mean, "
                 f"`--refine-poses --refine-focal` recovers {d['recovered']:.3f} of it (at least half asked), "
                 f"{'and' if d['guard_kept'] else 'but'} on the rooms as rendered it is "
                 f"{'within' if d['guard_kept'] else 'beyond'} {d['guard_tolerance']:g} of `--refine-poses`: "
                 + ("recommended for nominal focal lengths." if d["verdict"] == "recommended"
                    else "the rule does not recommend it."))
    else:
        note += " Not every cell of the rule is measured yet."
    return "\n".join(lines) + "\n\n" + note.strip() + "\n\n" + source_line(r)

POSE_ACCURACY_SETS = (("fresh_rooms_k_posenoise", "fresh rooms K, 5 mm / 0.2° jitter"),
                      ("fresh_rooms_k_rotjitter", "fresh rooms K, 0.2° rotation jitter"),
                      ("fresh_rooms_k_posedrift", "fresh rooms K, drift"))
POSE_ACCURACY_LABELS = {"given": "the poses as given", "schur": "refined (the solver run uses: Levenberg-Marquardt, Schur complement)",
                        "scipy": "refined with scipy's `least_squares` (the solver before)"}


@renderer("pose_refine_accuracy")
def pose_refine_accuracy_table(results: dict) -> str:
    """How close ``--refine-poses`` brings perturbed poses to the truth (``scripts/pose_refine_accuracy.py``):
    per set the mean over its rooms of the median relative rotation / centre error between frames
    three apart, and the adjustment's mean seconds; a row per solver and the poses as given."""
    r = need(results, "pose_refine_accuracy")
    d = r["data"]
    rows = d["rows"]
    lines = ["| poses | " + " | ".join(f"{t}: rotation ° / centre mm / adjustment s" for _, t in POSE_ACCURACY_SETS) + " |",
             "|" + "---|" * (len(POSE_ACCURACY_SETS) + 1)]
    first = next((rows[n] for n in ("schur", "scipy") if n in rows), None)
    if first is not None:
        lines.append(f"| {POSE_ACCURACY_LABELS['given']} | " + " | ".join(
            f"{fmt(first[s]['summary']['rot_before_deg'], '{:.3f}')} / {fmt(first[s]['summary']['centre_before_mm'], '{:.2f}')} / –"
            if s in first else "–" for s, _ in POSE_ACCURACY_SETS) + " |")
    for name in ("schur", "scipy"):
        x = rows.get(name)
        if x is None:
            continue
        lines.append(f"| {POSE_ACCURACY_LABELS[name]} | " + " | ".join(
            f"{fmt(x[s]['summary']['rot_after_deg'], '{:.3f}')} / {fmt(x[s]['summary']['centre_after_mm'], '{:.2f}')} / "
            f"{fmt(x[s]['summary']['adjustment_s'], '{:.1f}')}" if s in x else "–" for s, _ in POSE_ACCURACY_SETS) + " |")
    pick = d.get("pick")
    note = ({"schur": "The rule keeps the Levenberg-Marquardt solver.", "scipy": "The rule brings scipy's solver back."}.get(pick)
            or "Not every cell is measured yet.")
    return "\n".join(lines) + "\n\n" + note + "\n\n" + source_line(r)


CAMERA_EFFECTS_SETS = (("fresh_rooms_g", "fresh rooms G, as rendered"), ("fresh_rooms_g_effects", "fresh rooms G, camera effects"))


@renderer("camera_effects_check")
def camera_effects_check_table(results: dict) -> str:
    """Run's default, ``--no-adapt`` and the sweep on fresh rooms as rendered and with a camera's effects
    (``scripts/camera_effects_check.py``): per set AbsRel / δ<1.25 % / scale MAD, the adaptation's gain per
    set (``--no-adapt`` minus the default, three decimals) and the rule's outcome."""
    r = need(results, "camera_effects_check")
    d = r["data"]
    lines = ["| estimator | " + " | ".join(f"{t}: AbsRel / δ<1.25 % / scale MAD" for _, t in CAMERA_EFFECTS_SETS) + " |",
             "|" + "---|" * (len(CAMERA_EFFECTS_SETS) + 1)]
    order = {e: i for i, e in enumerate(ESTIMATOR_LABELS)}
    for name, x in sorted(d["rows"].items(), key=lambda kv: order.get(kv[0], len(order))):
        cells = [((x["sets"].get(s) or {}).get("prediction")) or {} for s, _ in CAMERA_EFFECTS_SETS]
        lines.append(f"| {ESTIMATOR_LABELS.get(name, name)} | " + " | ".join(depth_cell(c) for c in cells) + " |")
    note = ""
    if d.get("gain"):
        note = ("The adaptation's gain (`--no-adapt` minus the default): " + "; ".join(
            f"{t} {fmt(d['gain'].get(s))}" for s, t in CAMERA_EFFECTS_SETS) + f". The rule: {d.get('outcome')}.")
    return "\n".join(lines) + "\n\n" + note + "\n\n" + source_line(r)


MESH_STREAM_LABELS = {"matches": "`--mesh-from matches` (run's default: the sweep's kept matches, the network's depth rescaled to them in their holes)",
                      "estimator": "`--mesh-from estimator --filter` (the default's own depth, view-averaged, filtered)",
                      "both": "`--mesh-from both` (the sweep's filtered depth, the default's filtered depth in its holes)"}
MESH_STREAM_SETS = (("synthetic_val", "synthetic rooms"), ("fresh_rooms_h", "fresh rooms H"), ("tum_val", "TUM fr1_xyz val"),
                    ("icl_val", "ICL-NUIM kt2 val"))


def _mesh_check_table(r: dict, labels: dict, sets: tuple) -> str:
    """A mesh check's table (``scripts/mesh_stream_check.py`` and its kin): per row and set the mean F@5cm
    (accuracy / completeness in cm), the held-out sets' mean, the guard's plane-sweep figures and the pick."""
    d = r["data"]
    held = d["held_out"]
    lines = ["| mesh of `monoprior run SEQ` | " + " | ".join(f"{t}: F@5cm (Acc / Comp cm)" for _, t in sets)
             + " | mean F of the held-out sets |", "|" + "---|" * (len(sets) + 2)]
    for name, label in labels.items():
        cells_of = (d["rows"].get(name) or {}).get("sets", {})
        cells, f = [], {}
        for s, _ in sets:
            c = cells_of.get(s)
            if not c:
                cells.append("–")
                continue
            f[s] = sum(x["fscore"] for x in c) / len(c)
            acc, comp = (100 * sum(x[k] for x in c) / len(c) for k in ("acc", "comp"))
            cells.append(f"{fmt(f[s])} ({fmt(acc, '{:.1f}')} / {fmt(comp, '{:.1f}')})")
        mean = fmt(sum(f[s] for s in held) / len(held)) if all(s in f for s in held) else "–"
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {mean} |")
    ps = d.get("plane_sweep_fscore") or {}
    note = ("`--model geometric --filter` on the tails (README mesh table, the guard): "
            + ", ".join(f"{t} {fmt(ps[s])}" for s, t in sets if s in ps) + ".")
    if d.get("pick"):
        note += f" The rule picks {labels[d['pick']].partition(' (')[0]}" + (
            ": run's mesh stays as it is." if d["pick"] == "matches" else ": run's default mesh takes it.")
    return "\n".join(lines) + "\n\n" + note + "\n\n" + source_line(r)


@renderer("mesh_stream_check")
def mesh_stream_check_table(results: dict) -> str:
    """Run's default with each mesh stream on the same adapted weights (``scripts/mesh_stream_check.py``)."""
    return _mesh_check_table(need(results, "mesh_stream_check"), MESH_STREAM_LABELS, MESH_STREAM_SETS)


MESH_CONFIDENCE_LABELS = {"matches": MESH_STREAM_LABELS["matches"],
                          "matches-conf": "`--filter-min-confidence 0.2` (the same stream, its pixels of view confidence below 0.2 dropped)",
                          "estimator-conf": "`--mesh-from estimator --filter --filter-min-confidence 0.2` (the default's own depth, "
                                            "filtered, its pixels below 0.2 dropped)"}
MESH_CONFIDENCE_SETS = (("synthetic_val", "synthetic rooms"), ("fresh_rooms_i", "fresh rooms I"), ("tum_val", "TUM fr1_xyz val"),
                        ("icl_val", "ICL-NUIM kt2 val"))


@renderer("mesh_confidence_check")
def mesh_confidence_check_table(results: dict) -> str:
    """Run's default mesh with its stream gated by the view confidence (``scripts/mesh_confidence_check.py``)."""
    return _mesh_check_table(need(results, "mesh_confidence_check"), MESH_CONFIDENCE_LABELS, MESH_CONFIDENCE_SETS)


CONFIDENCE_SETS = (*((s, t) for s, t in ESTIMATOR_SETS if s in RULE_SETS),
                   ("fresh_rooms", "fresh rooms A (held out)"), ("fresh_rooms_posedrift", "fresh rooms A, pose drift (held out)"))


@renderer("confidence_check")
def confidence_check_table(results: dict) -> str:
    """The default's depth on each frame's most confident pixels by ``OUT/confidence/``
    (``scripts/confidence_check.py``): per set the AbsRel of every pixel, of the most confident 75 / 50 /
    25 % with the picked spread scale, of a random half and of the half with most agreeing views alone;
    then each scale's mean sparsification area over the validation sets and the rule's outcome."""
    r = need(results, "confidence_check")
    d = r["data"]
    pick = d["pick"]
    lines = ["| set | every pixel | most confident 75 % | 50 % | 25 % | a random 50 % | 50 % with most agreeing views (no spread term) |",
             "|---|---|---|---|---|---|---|"]
    for s, t in CONFIDENCE_SETS:
        c = d["sets"].get(s)
        if c is None:
            continue
        rows = c["rows"]
        lines.append(f"| {t} | {fmt(c['all']['abs_rel'])} | " + " | ".join(fmt(rows[pick][f'abs_rel@{q}']) for q in (0.75, 0.5, 0.25))
                     + f" | {fmt(rows['random']['abs_rel@0.5'])} | {fmt(rows['count']['abs_rel@0.5'])} |")
    areas = ", ".join(f"{'agreeing views alone' if k == 'count' else 'sigma ' + k} {fmt(v)}" for k, v in d["mean_area"].items())
    acts = d.get("acts") or {}
    titles = dict(CONFIDENCE_SETS)
    note = (f"AbsRel of each frame's pixels ranked by the view confidence with sigma {pick}, scored on those pixels alone. "
            f"Mean sparsification area (the mean of the three shares' AbsRel) over the six validation sets: {areas}; the rule picks "
            f"sigma {pick}. On the held-out sets its most confident half is "
            + "; ".join(f"{'below' if ok else 'not below'} a random half on {titles[s]}" for s, ok in acts.items()) + ".")
    return "\n".join(lines) + "\n\n" + note + "\n\n" + source_line(r)


@renderer("aspect")
def aspect_table(results: dict) -> str:
    """``--size trained`` vs ``auto`` on frames of other shapes (``scripts/aspect_val.py``): AbsRel per set,
    the 4:3 sets once (the two sizes are the same there), and the mean over the cropped and portrait sets."""
    r = need(results, "aspect")
    rows = r["data"]["rows"]
    sets = list(dict.fromkeys(s for v in rows.values() for s in v))
    shaped = [s for s in sets if not s.endswith("4:3") or "door" in s]
    lines = ["| run | " + " | ".join(sets) + " | mean of the other shapes |", "|" + "---|" * (len(sets) + 2)]
    order = {e: i for i, e in enumerate(ESTIMATOR_LABELS)}
    for key, v in sorted(rows.items(), key=lambda kv: (order.get(kv[0].partition(" --size ")[0], 99), kv[0].endswith("auto"))):
        est, _, size = key.partition(" --size ")
        label = f"{ESTIMATOR_LABELS.get(est, est)}, `--size {size}`"
        vals = [v.get(s, rows.get(f"{est} --size trained", {}).get(s) if s not in shaped else None) for s in sets]
        cells = [fmt(x["abs_rel"]) if x else "" for x in vals]
        m = [v[s]["abs_rel"] for s in shaped if s in v]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {fmt(sum(m) / len(m)) if len(m) == len(shaped) else ''} |")
    return "\n".join(lines) + "\n\n" + source_line(r)


@renderer("pose_noise")
def pose_noise_table(results: dict) -> str:
    """Each estimator under seeded pose noise (``scripts/pose_noise_val.py``): AbsRel and the median per-frame
    GT / prediction ratio per validation set and noise level."""
    r = need(results, "pose_noise")
    rows = r["data"]["rows"]
    as_read = ", poses as read (`--smooth-poses 0`)"
    labels = {"frame": ESTIMATOR_LABELS["hybrid-frame"] + as_read, "frame-smooth": "`--hybrid-mode frame`, poses read with `--smooth-poses 3`",
              "frame-trust": ESTIMATOR_LABELS["hybrid-frame-trust"] + as_read, "network": ESTIMATOR_LABELS["network"] + as_read,
              "geometric": ESTIMATOR_LABELS["geometric"] + as_read}
    levels = list(dict.fromkeys(lv for v in rows.values() for lv in v))
    sets = [s for s, _ in ESTIMATOR_SETS if any(s in x for v in rows.values() for x in v.values())]

    from monoprior.io.sequence import parse_pose_noise

    def head(lv):
        t, a, c = parse_pose_noise(lv)
        return ("exact poses" if t == 0 and a == 0 else f"{1000 * t:g} mm, {a:g}°") + (f", over {c:g} frames" if c else "")

    lines = ["| estimator | set | " + " | ".join(head(lv) for lv in levels) + " |", "|" + "---|" * (len(levels) + 2)]
    names = dict(ESTIMATOR_SETS)
    order = {k: i for i, k in enumerate(labels)}
    for est, v in sorted(rows.items(), key=lambda kv: order.get(kv[0], 99)):
        for s in sets:
            cells = [(f"{fmt(v[lv][s]['abs_rel'])} (ratio {fmt(v[lv][s]['scale_ratio_median'])})" if s in v.get(lv, {}) else "")
                     for lv in levels]
            lines.append(f"| {labels.get(est, est)} | {names.get(s, s)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\n" + source_line(r)


@renderer("focal_error")
def focal_error_table(results: dict) -> str:
    """Estimators-table rows given wrong focal lengths (``scripts/focal_error_val.py``): per row and set the
    AbsRel and median per-frame GT / prediction ratio at each factor, the exact column the estimators
    table's cell."""
    r = need(results, "focal_error")
    d = r["data"]
    rows = d["rows"]
    factors = sorted({*d.get("factors", ()), 1.0})

    def key(s, f):
        return s if f == 1.0 else f"{s}_focal{f:g}"

    def cell(x, s, f):
        p = ((x["sets"].get(key(s, f)) or {}).get("prediction")) or {}
        return f"{fmt(p['abs_rel'])} (ratio {fmt(p.get('scale_ratio_median'))})" if p.get("abs_rel") is not None else "–"

    lines = ["| estimator | set | " + " | ".join("focal lengths as calibrated" if f == 1.0 else f"focal lengths x {f:g}" for f in factors) + " |",
             "|" + "---|" * (len(factors) + 2)]
    names = dict(ESTIMATOR_SETS)
    order = {e: i for i, e in enumerate(ESTIMATOR_LABELS)}
    for est, x in sorted(rows.items(), key=lambda kv: order.get(kv[0], len(order))):
        for s in d["sets"]:
            lines.append(f"| {ESTIMATOR_LABELS.get(est, est)} | {names.get(s, s)} | " + " | ".join(cell(x, s, f) for f in factors) + " |")
    return "\n".join(lines) + "\n\n" + source_line(r)


def render_blocks(text: str, results: dict) -> str:
    """``text`` with every generated block rewritten from ``results`` (an unknown block name is an error)."""
    def sub(m: re.Match) -> str:
        name = m.group("name")
        if name not in RENDERERS:
            raise KeyError(f"no renderer for README block {name!r}; known: {', '.join(sorted(RENDERERS))}")
        body = RENDERERS[name](results).strip("\n")
        return f"{m.group('open')}{body}\n<!-- /results:{name} -->"

    return BLOCK_RE.sub(sub, text)


def block_names(text: str) -> list[str]:
    return [m.group("name") for m in BLOCK_RE.finditer(text)]

# scripts/prior_sensitivity.py's result files, in the table's order: the shipped weights, then the experiments'
PRIOR_SENSITIVITY_FILES = {
    "prior_sensitivity": "shipped `mpf-lite-learned`",
    "prior_gain_sensitivity": "prior run 3: the prior pathway at 30x (configs/experiments/prior_gain.yaml)",
    "prior_decisive_sensitivity": "prior run 4: a decisiveness cue (prior_decisive.yaml)",
    "prior_anchor_sensitivity": "prior run 5: the prior anchor (prior_anchor.yaml, `model.prior_anchor`)",
}
PRIOR_SENSITIVITY_ESTIMATORS = {"mpf": "`--model mpf` (the network alone)", "hybrid": "`--model hybrid` (`run`'s estimator)"}
# the acceptance: x1.2 +- 0.05 where the views cannot decide, within 5 % where they can
AMBIGUOUS_TARGET, AMBIGUOUS_TOL, DECISIVE_TOL = 1.2, 0.05, 0.05


@renderer("prior_sensitivity")
def prior_sensitivity_table(results: dict) -> str:
    """How far the depth follows a scaled prior on real keyframes (``scripts/prior_sensitivity.py``): per
    weights, estimator and validation set the median ratio of the outputs with the prior x1.2 on ambiguous
    views (every source the keyframe itself) and x1.5 on the tuple's own views, and whether both meet
    the targets (x1.2 +- 0.05; within 5 %) on every set."""
    found = [(name, label) for name, label in PRIOR_SENSITIVITY_FILES.items() if name in results]
    if not found:
        need(results, "prior_sensitivity")
    names = dict(ESTIMATOR_SETS)
    measured = set(row["set"] for name, _ in found for row in results[name]["data"]["rows"])
    sets = [s for s, _ in ESTIMATOR_SETS if s in measured] + sorted(measured - set(names))
    lines = ["| weights | estimator | " + " | ".join(f"{names.get(s, s)}: ambiguous x1.2 / decisive x1.5" for s in sets)
             + " | both targets on every set |", "|" + "---|" * (len(sets) + 3)]
    for name, label in found:
        rows = results[name]["data"]["rows"]
        for est in dict.fromkeys(row["estimator"] for row in rows):
            by_set = {row["set"]: row for row in rows if row["estimator"] == est}
            cells, ok = [], len(by_set) == len(sets)
            for s in sets:
                row = by_set.get(s)
                if row is None:
                    cells.append("")
                    continue
                a, d = row["ambiguous_x1.2"], row["decisive_x1.5"]
                ok &= abs(a - AMBIGUOUS_TARGET) <= AMBIGUOUS_TOL and abs(d - 1.0) < DECISIVE_TOL
                cells.append(f"x{a:.3f} / x{d:.3f}")
            lines.append(f"| {label} | {PRIOR_SENSITIVITY_ESTIMATORS.get(est, est)} | " + " | ".join(cells)
                         + f" | {'yes' if ok else 'no'} |")
    return "\n".join(lines) + "\n\n" + source_line(*(results[name] for name, _ in found))


_FIGURE = re.compile(r"(?<![\w.])\d+\.\d{2,}(?![\d.+]*[\d+])")  # 0.069, 1.25, 12.50 (not 2.13.0, not 3.10+)
_VERSION = re.compile(r"\d+\.\d+\.\d+")


def loose_figures(text: str) -> list[str]:
    """Measured-looking numbers (two or more decimals) outside generated blocks, code fences and
    inline code: a figure typed by hand. Returns the offending lines."""
    text = BLOCK_RE.sub("", text)
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    out = []
    for line in text.splitlines():
        bare = re.sub(r"`[^`]*`", "", line)
        bare = _VERSION.sub("", re.sub(r"δ\s*<\s*[\d.]+", "δ", bare))  # metric names (δ<1.25), versions
        if _FIGURE.search(bare):
            out.append(line.strip())
    return out


__all__ = ["BLOCK_RE", "MissingResult", "RENDERERS", "adaptation_cell", "block_names", "fmt", "loose_figures", "need", "render_blocks",
           "renderer", "source_line"]

