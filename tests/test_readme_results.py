"""README's measured figures come from result files: every generated block equals what its results
give (a figure edited by hand fails here), and no measured-looking figure is typed outside a block."""

from __future__ import annotations

import re

import pytest

from conftest import REPO
from monoprior.evaluation.result_tables import RENDERERS, block_names, loose_figures, render_blocks
from monoprior.evaluation.results import load_results

README = REPO / "README.md"


@pytest.fixture(scope="module")
def results():
    return load_results(REPO / "results")


def test_readme_blocks_are_generated_from_results(results):
    text = README.read_text(encoding="utf-8")
    names = block_names(text)
    assert names and len(names) == len(set(names)), names
    assert set(names) <= set(RENDERERS), set(names) - set(RENDERERS)
    closers = re.findall(r"<!-- /results:([\w-]+) -->", text)
    assert sorted(closers) == sorted(names), "a block's closing marker without its opening one (or twice)"
    assert render_blocks(text, results) == text, "README.md differs from results/: run python scripts/update_readme.py"


def test_a_hand_edited_figure_is_caught(results):
    text = README.read_text(encoding="utf-8")
    m = re.search(r"<!-- results:weights -->\n.*?(\d)", text, re.S)
    assert m, "no figure in the weights block"
    i = m.start(1)
    edited = text[:i] + str((int(text[i]) + 1) % 10) + text[i + 1:]
    assert render_blocks(edited, results) == text != edited


def test_no_measured_figure_outside_the_generated_blocks():
    assert loose_figures(README.read_text(encoding="utf-8")) == []
    assert loose_figures("AbsRel 0.069 here") and not loose_figures("torch 2.13.0, Python 3.10+, `0.069`, 0.5-10 m")


def test_the_view_tables_keep_the_averaging_spaces_apart():
    """scripts/view_average_sweep.py --spaces writes one row per space: the window x threshold table reads
    the depth-space ones (and those off), the spaces' table each space on its own row, frame-weighted."""
    from monoprior.evaluation.result_tables import VIEW_SPACE_SETS, view_average_table, view_spaces_table

    rows = []
    for s, _ in VIEW_SPACE_SETS:
        rows.append({"row": "hybrid-frame", "set": s, "sequence": "a", "window": 0, "rel": 0.0, "abs_rel": 0.1, "frames": 1})
        for sp, v in (("depth", 0.08), ("inverse", 0.02)):
            rows += [{"row": "hybrid-frame", "set": s, "sequence": q, "window": 8, "rel": 0.3, "space": sp,
                      "abs_rel": v + dv, "frames": f} for q, dv, f in (("a", -0.015, 1), ("b", 0.005, 3))]
    res = {"data": {"rows": rows}, "command": "c", "date": "d"}
    avg = view_average_table({"view_average": res})
    assert "0.080" in avg and "0.020" not in avg
    spaces = view_spaces_table({"view_spaces": res}).splitlines()
    assert any("off" in ln and ln.count("0.1000") == len(VIEW_SPACE_SETS) + 1 for ln in spaces)
    assert any("inverse" in ln and ln.count("0.0200") == len(VIEW_SPACE_SETS) + 1 for ln in spaces)
    assert any("depth" in ln and ln.count("0.0800") == len(VIEW_SPACE_SETS) + 1 for ln in spaces)


def test_the_estimators_table_marks_the_rows_that_reused_the_defaults_adaptation():
    """A row whose every adapted sequence ran on the default row's adapted weights gets ‡ and the note;
    one that adapted by itself on any sequence does not (its difference carries the run-to-run spread)."""
    from monoprior.evaluation.result_tables import DEFAULT_ROW, estimators_table

    def row(frm):
        return {"sets": {"tum_val": {"prediction": {"abs_rel": 0.05}, "adaptation": [{"ran": True, "steps": 9, "seconds": 1}],
                                     "adaptation_from": [frm]}}}

    res = {"estimators": {"data": {"rows": {DEFAULT_ROW: row(DEFAULT_ROW), "paired": row(DEFAULT_ROW), "own": row("own")}},
                          "command": "c", "date": "d"}}
    lines = estimators_table(res).splitlines()
    marked = [ln.split("|")[1].strip() for ln in lines if ln.startswith("|") and "‡" in ln]
    assert len(marked) == 1 and "paired" in marked[0]
    assert "‡: the adaptation of the row `monoprior run SEQ`, reused" in estimators_table(res)  # the donor named
    # rows reusing another donor's adaptation get their own mark, so each names its donor
    res["estimators"]["data"]["rows"].update(other=row("own"))
    lines = estimators_table(res).splitlines()
    assert [ln.split("|")[1].strip()[-1] for ln in lines if ln.startswith("|") and ("‡" in ln or "§" in ln)] == ["‡", "§"]
    assert "§: the adaptation of the row own, reused" in lines[-3]


def test_the_adaptation_spread_table_gives_each_seed_and_the_range():
    """One column per set of the default rule (the iPhone capture among them) and the mean over them."""
    from monoprior.evaluation.result_tables import RULE_SETS, adapt_spread_table

    def row(v):
        return {"sets": {s: {"prediction": {"abs_rel": v + i / 100}, "adaptation": [{"ran": True, "steps": 20, "chosen_step": 0}]}
                         for i, s in enumerate(RULE_SETS)}}

    res = {"adapt_spread": {"data": {"rows": {"seed0": row(0.05), "seed1": row(0.06), "seed2": row(0.052)}}, "command": "c", "date": "d"}}
    lines = adapt_spread_table(res).splitlines()
    assert "iPhone" in lines[0] and f"mean of the {len(RULE_SETS)}" in lines[0]
    rng = next(ln for ln in lines if ln.startswith("| range"))
    assert rng.count("0.0100") == len(RULE_SETS) + 1  # per set and for the mean: 0.06 - 0.05
    assert any(ln.startswith("| 1 |") and "0.0600" in ln and "20 kept" in ln for ln in lines)


def test_the_prior_sensitivity_table_checks_both_targets_on_every_set():
    """A row meets the targets only when on every set the ambiguous ratio is 1.2 +- 0.05 and the
    decisive one within 5 % of 1; the shipped file's rows come before the experiments'."""
    from monoprior.evaluation.result_tables import prior_sensitivity_table

    def res(rows):
        return {"data": {"rows": [{"set": s, "estimator": e, "ambiguous_x1.2": a, "decisive_x1.5": d} for s, e, a, d in rows]},
                "command": "c", "date": "d"}

    table = prior_sensitivity_table({
        "prior_anchor_sensitivity": res([("icl_val", "mpf", 1.19, 1.01), ("tum_val", "mpf", 1.21, 1.04)]),
        "prior_sensitivity": res([("icl_val", "mpf", 1.01, 1.0), ("tum_val", "mpf", 1.2, 1.0),
                                  ("icl_val", "hybrid", 1.2, 1.06), ("tum_val", "hybrid", 1.2, 1.0)]),
    }).splitlines()
    body = [ln for ln in table if ln.startswith("| ") and "estimator |" not in ln]
    assert [ln.endswith("| yes |") for ln in body] == [False, False, True]  # ambiguous 1.01; decisive 1.06; both met
    assert "shipped" in body[0] and "anchor" in body[2] and "x1.210 / x1.040" in body[2]
    assert table[0].index("TUM") < table[0].index("ICL")  # the estimators table's set order


def test_the_closeup_jitter_table_adds_a_set_where_the_triggers_disagree_as_a_guard():
    """scripts/closeup_jitter_check.py measures any set where the scaled and the unscaled trigger disagree as
    a guard: its table gets that column, counts the runs that adapted, and the trigger line gives each set's
    jitter, scale and both decisions."""
    from monoprior.evaluation.result_tables import closeup_jitter_check_table

    cell = {"prediction": {"abs_rel": 0.1, "delta_125": 90.0, "scale_ratio_mad": 0.01}}
    sets = ("record3d_door_jitter", "fresh_rooms_m_closeup_jitter", "record3d_door")
    rows = {n: {"sets": {s: {**cell, "adaptation": [{"ran": n != "default"}]} for s in sets}}
            for n in ("default", "default-scaled-trigger")}
    trig = {"record3d_door": [{"jitter_m": 0.0004, "scale": 6.4, "fires": False, "fires_scaled": True}],
            "tum_val": [{"jitter_m": 0.0007, "scale": 1.0, "fires": False, "fires_scaled": False}]}
    res = {"closeup_jitter_check": {"data": {"rows": rows, "guards": ["record3d_door"], "trigger": trig,
                                             "pick": "default"}, "command": "c", "date": "d"}}
    text = closeup_jitter_check_table(res)
    header = text.splitlines()[0]
    assert "iPhone LiDAR door (guard)" in header and header.count("AbsRel") == 3
    assert "iPhone LiDAR door 0.40 mm at scale 6.4 (fires as read 0 of 1, scaled 1)" in text
    assert "TUM fr1_xyz val 0.70 mm at scale 1 (fires as read 0 of 1, scaled 0)" in text
    assert "--no-scaled-jitter-trigger` 0 of 3" in text and "`monoprior run SEQ` 3 of 3" in text
    assert "`--scaled-jitter-trigger` stays an option." in text


def test_the_refine_auto_table_adds_a_set_where_the_trigger_fired_as_a_guard():
    """scripts/refine_auto_check.py measures any set of the default rule where the trigger fired as a guard:
    its table gets that column, and the trigger line counts the sequences that fired."""
    from monoprior.evaluation.result_tables import refine_auto_check_table

    cell = {"prediction": {"abs_rel": 0.1, "delta_125": 90.0, "scale_ratio_mad": 0.01}}
    sets = ("fresh_rooms_l_posenoise", "fresh_rooms_l_mild", "tum_val_posenoise", "icl_val")
    rows = {n: {"sets": {s: cell for s in sets}} for n in ("default", "default-refine-auto")}
    trig = {"icl_val": [{"jitter_m": 0.0031, "fires": True}], "tum_val": [{"jitter_m": 0.0007, "fires": False},
                                                                       {"jitter_m": 0.0009, "fires": False}]}
    res = {"refine_auto_check": {"data": {"rows": rows, "guards": ["tum_val_posenoise", "icl_val"], "trigger": trig,
                                          "pick": "default"}, "command": "c", "date": "d"}}
    text = refine_auto_check_table(res)
    header = text.splitlines()[0]
    assert "ICL-NUIM kt2 val (guard)" in header and header.count("AbsRel") == 4
    assert "ICL-NUIM kt2 val 3.10 (1 of 1 fire)" in text and "TUM fr1_xyz val 0.70-0.90 (0 of 2 fire)" in text
    assert "`--refine-poses-auto` stays an option." in text


def test_the_focal_refine_table_gives_the_focal_lengths_found_against_the_truth_and_the_rule():
    """scripts/focal_refine_check.py: a column per set, the focal lengths found times the error each set was
    given (1 is the truth or the calibration), and the rule's verdict; a script's rule and the table agree."""
    import sys

    from monoprior.evaluation.result_tables import FOCAL_REFINE_SETS, focal_refine_check_table

    sys.path.insert(0, str(REPO / "scripts"))
    import focal_refine_check

    def cell(a):
        return {"prediction": {"abs_rel": a, "delta_125": 90.0, "scale_ratio_mad": 0.01}}

    sets = [s for s, _, _ in FOCAL_REFINE_SETS]
    assert sets == [*focal_refine_check.ROOM_SETS, *focal_refine_check.REAL_SETS]
    absrel = {"default": (0.12, 0.13, 0.06), "default-refined": (0.11, 0.12, 0.058), "default-refined-focal": (0.07, 0.064, 0.06)}
    rows = {n: {"sets": {s: cell(a[min(k, 2)]) for k, s in enumerate(sets)}} for n, a in absrel.items()}
    verdict, figures = focal_refine_check.rule(rows)
    assert verdict == "recommended" and figures["cost"] == 0.065 and figures["recovered"] == 0.058
    rows["default-refined-focal"]["sets"]["fresh_rooms_n"] = cell(0.062)  # beyond the guard's 0.003 of --refine-poses
    assert focal_refine_check.rule(rows)[0] == "not recovering"
    rec = {"fresh_rooms_n_focal1.05": [{"refined": True, "focal_factor": [0.9524], "focal_std": [0.0071]}],
           "record3d_door": [{"refined": True, "focal_factor": [1.027], "focal_std": [0.0007]}]}
    res = {"focal_refine_check": {"data": {"rows": rows, "refinement": {"default-refined-focal": rec}, **figures,
                                           "verdict": verdict, "guard_tolerance": 0.003}, "command": "c", "date": "d"}}
    text = focal_refine_check_table(res)
    assert text.splitlines()[0].count("AbsRel") == len(sets)
    assert "fresh rooms N, focal lengths x 1.05 1.000 (± 0.007)" in text and "iPhone LiDAR door, as calibrated 1.027 (± 0.001)" in text
    assert "recovers 0.058 of it" in text and "recommended for nominal focal lengths" in text
    res["focal_refine_check"]["data"].update(verdict="not recovering", guard_kept=False)
    assert "but on the rooms as rendered it is beyond 0.003 of `--refine-poses`: the rule does not recommend it." in focal_refine_check_table(res)
