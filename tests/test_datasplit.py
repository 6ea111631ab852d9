"""The training-data split (configs/data_split.json, monoprior.io.datasplit): temporal splits of the
real sequences never mix training and validation frames, the file is read as a typed tree, and the
builder's TUM part agrees with the real sequence."""

from __future__ import annotations

import json
import sys
import warnings

import numpy as np
import pytest

from conftest import REPO

from monoprior.config import ConfigError
from monoprior.io.datasplit import load_split, resolve
from monoprior.training.datasplit import SPLIT_FILE

SPLIT = REPO / SPLIT_FILE


def test_temporal_parts_are_a_head_and_a_disjoint_tail():
    split = load_split(SPLIT)
    secs = split.temporal
    assert set(secs) == {"icl_nuim", "tum_fr1_xyz"}
    tum = secs["tum_fr1_xyz"]
    parts = tum.parts(398)
    train, val = parts[tum.train_dir], parts[tum.val_dir]
    assert len(val) == 119 and list(val) == list(range(279, 398)) and tum.val_start(398) == 279  # 30 % tail
    assert list(train) == list(range(279 - 30))  # a 2 s guard band (30 frames at 15 Hz) in neither
    icl = secs["icl_nuim"].parts(880)
    assert len(icl["icl_kt2_val"]) == 220 and max(icl["icl_kt2_train"]) + 60 < min(icl["icl_kt2_val"])
    # every validation folder is listed for validation only, every training folder for training only
    assert tum.train_dir in split.train and tum.val_dir in split.val
    assert not set(split.train) & set(split.val)


def test_training_refuses_the_test_sets_folders(tmp_path):
    """A test set's folder (or one inside it) is refused as training or validation data, by name; the
    shipped repo's test set is SUN3D's."""
    from types import SimpleNamespace

    from monoprior.io.datasplit import REPO_ROOT, refuse_test_folders, test_set_folders
    from monoprior.io.errors import InputError
    from monoprior.training.config import TrainConfig
    from monoprior.training.run import build_datasets

    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "test_sets.json").write_text(json.dumps({"sets": {"t": ["data/room"]}}))
    refuse_test_folders([tmp_path / "data" / "other", tmp_path / "data" / "roomy"], "trained on", tmp_path)
    with pytest.raises(InputError, match="is in the test set 't'.*never trained on"):
        refuse_test_folders([tmp_path / "data" / "room" / "seq-01"], "trained on", tmp_path)
    assert REPO_ROOT == REPO.resolve() and set(test_set_folders()) == {"sun3d_test"}
    sun3d = test_set_folders()["sun3d_test"][0]
    for kw in ({"sequences": [SimpleNamespace(root=sun3d, name="s")], "val_sequences": []},
               {"sequences": [SimpleNamespace(root=tmp_path, name="a")], "val_sequences": [SimpleNamespace(root=sun3d, name="s")]}):
        with pytest.raises(InputError, match="sun3d_test"):
            build_datasets(TrainConfig(), **kw)


def test_experiment_lists_add_to_the_shipped_training_list_and_never_take_validation_scenes():
    """The far-planes experiment trains on the shipped list plus halls of other scene indices than the
    validation halls; its list is not the shipped one."""
    split = load_split(SPLIT)
    c = split.synthetic
    far = split.experiment_lists["train_sequences_far"]
    assert far[: len(split.train)] == split.train and f"{c.far_train_dir}/*" in far and f"{c.far_train_dir}/*" not in split.train
    train_ix = set(range(c.far_train_start_index, c.far_train_start_index + c.far_train_scenes))
    for part in ("far_val", "val", "train"):
        start, n = getattr(c, f"{part}_start_index"), getattr(c, f"{part}_scenes")
        assert not train_ix & set(range(start, start + n)), part
    assert not set(far) & set(split.val)


def test_the_split_file_is_checked_by_field(tmp_path):
    data = json.loads(SPLIT.read_text())
    bad = {**data, "temporal": {**data["temporal"], "icl_nuim": {**data["temporal"]["icl_nuim"], "val_tail_fraction": 1.5}}}
    (tmp_path / "s.json").write_text(json.dumps(bad))
    with pytest.raises(ConfigError, match=r"s\.json: temporal\.icl_nuim\.val_tail_fraction: must be in \(0, 1\), got 1\.5"):
        load_split(tmp_path / "s.json")
    (tmp_path / "t.json").write_text(json.dumps({**data, "trian": []}))
    with pytest.raises(ConfigError, match="trian: unknown key"):
        load_split(tmp_path / "t.json")


def test_test_only_room_is_not_a_training_source():
    """sun3d_studyroom is test only; 3dmatch shows the same room, so neither is a single-view source."""
    sources = load_split(SPLIT).single_view.sources
    names = {s.name for s in sources}
    paths = " ".join(str(s.source or "") for s in sources)
    assert "3dmatch" not in names and "3dmatch" not in paths and "sun3d" not in paths
    # the test set lives in its own file: the split that training, selection and export read never names it
    split_text = SPLIT.read_text()
    assert "sun3d" not in split_text and "studyroom" not in split_text
    from monoprior.pipeline.validation import load_test_sets

    assert "sun3d_test" in json.loads((REPO / "configs" / "test_sets.json").read_text())["sets"]
    assert set(load_test_sets(REPO, REPO / "configs" / "test_sets.json").sets) <= {"sun3d_test"}


def test_data_frame_ids():
    secs = load_split(SPLIT).temporal
    assert secs["icl_nuim"].data_frame_id("17", 16) == "000017"
    assert secs["tum_fr1_xyz"].data_frame_id("1305031102.175304", 3) == "000003"


def test_tum_split_written_like_the_source(tmp_path, shared_data):
    """A few frames of the TUM head and tail through the builder: the same poses as the reader's, K
    scaled to 256x192, depth the nearest resampling of the source's."""
    sys.path.insert(0, str(REPO / "scripts"))
    import build_training_data as b

    from monoprior.io.readers import read_sequence

    src = resolve(REPO, load_split(SPLIT).temporal["tum_fr1_xyz"].source)
    if not src.is_dir():
        pytest.skip(f"real data not available: {src}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        seq = read_sequence(src)
    idx = [0, 1, len(seq) - 1]
    ids, skipped = b.write_real_frames(seq, idx, tmp_path / "t", 256, 192, lambda i, fid: f"{i:06d}")
    assert not skipped and ids == ["000000", "000001", f"{len(seq) - 1:06d}"]
    out = read_sequence(tmp_path / "t", format="dvmvs")
    assert (tmp_path / "t" / "source_frames.txt").read_text().split()[1] == seq.records[0].frame_id
    for k, i in enumerate(idx):
        np.testing.assert_allclose(out.records[k].world_T_cam, seq.records[i].world_T_cam, atol=1e-6)
    K = out.records[0].K_color
    np.testing.assert_allclose([K[0, 0], K[1, 1]], [seq.records[0].K_color[0, 0] * 0.4, seq.records[0].K_color[1, 1] * 0.4], rtol=1e-6)
    d_out, d_src = out[0].depth, seq[0].depth
    # pixel (u, v) at 256x192 sits at (2.5 u + 0.75, 2.5 v + 0.75) in the 640x480 source
    v, u = 100, 128
    assert d_out[v, u] == pytest.approx(d_src[int(round(2.5 * v + 0.75)), int(round(2.5 * u + 0.75))], abs=1e-3)


def test_experiments_never_read_the_test_set(monkeypatch, tmp_path):
    """scripts/estimators.py --experiments (development rows) runs on the validation sets only; only the
    shipped estimators' table (without --experiments) gets the test set's column."""
    import monoprior.pipeline.validation as validation

    sys.path.insert(0, str(REPO / "scripts"))
    import estimators

    calls = []
    monkeypatch.setattr(validation, "load_test_sets", lambda *a, **k: calls.append(a) or validation.ValidationSets())
    monkeypatch.setattr(estimators, "experiment_rows", lambda: {})
    monkeypatch.setattr(estimators, "estimators", lambda: {})
    assert estimators.main(["--experiments", "--out", str(tmp_path), "--runs", str(tmp_path / "r")]) == 0
    assert not calls
    assert estimators.main(["--out", str(tmp_path), "--runs", str(tmp_path / "r")]) == 0
    assert len(calls) == 1
    # and the stored experiment rows hold no test set's cell or folder
    tests = set(json.loads((REPO / "configs" / "test_sets.json").read_text())["sets"])
    stored = (REPO / "results" / "hint_experiments.json").read_text()
    assert not any(t in stored for t in (*tests, "sun3d_studyroom"))


def test_the_estimators_table_fills_every_validation_cell_before_any_test_cell(monkeypatch, tmp_path, capsys):
    """scripts/estimators.py: all rows' validation cells, then the rule's pick, then the test cells; the
    table is on disk after each cell (a killed run keeps what it measured)."""
    import monoprior.pipeline.validation as validation
    from monoprior.pipeline.validation import Estimator, ValidationSets, ValSequence

    sys.path.insert(0, str(REPO / "scripts"))
    import estimators

    seq = [ValSequence(tmp_path)]
    monkeypatch.setattr(validation, "validation_sets", lambda *a, **k: ValidationSets(sets={"tum_val": seq, "icl_val": seq}))
    monkeypatch.setattr(validation, "load_test_sets", lambda *a, **k: ValidationSets(sets={"sun3d_test": seq}))
    monkeypatch.setattr(estimators, "estimators", lambda: {"a": Estimator(model="geometric"), "b": Estimator(model="geometric", view_window=None)})
    order = []

    def fake(est, sets, **k):
        (s,) = sets
        order.append((s, (tmp_path / "o" / "estimators.json").is_file()))
        return {s: {"prediction": {"abs_rel": 0.1}}}

    monkeypatch.setattr(validation, "evaluate", fake)
    assert estimators.main(["--out", str(tmp_path / "o"), "--runs", str(tmp_path / "r")]) == 0
    assert [s for s, _ in order] == ["tum_val", "icl_val", "tum_val", "icl_val", "sun3d_test", "sun3d_test"]
    assert [saved for _, saved in order] == [False] + [True] * 5
    out = capsys.readouterr().out
    assert out.index("the default rule") < out.index("sun3d_test")
    rows = json.loads((tmp_path / "o" / "estimators.json").read_text())["data"]["rows"]
    assert set(rows["a"]["sets"]) == set(rows["b"]["sets"]) == {"tum_val", "icl_val", "sun3d_test"}


def test_the_seeds_table_runs_the_default_row_per_adaptation_seed_on_the_validation_sets_only(monkeypatch, tmp_path):
    """scripts/estimators.py --seeds: the default row once per adaptation seed, into adapt_spread.json, never
    the test set, and the estimators table untouched."""
    import monoprior.pipeline.validation as validation
    from monoprior.evaluation.result_tables import DEFAULT_ROW
    from monoprior.pipeline.validation import Estimator, ValidationSets, ValSequence

    sys.path.insert(0, str(REPO / "scripts"))
    import estimators

    seq = [ValSequence(tmp_path)]
    tests = []
    monkeypatch.setattr(validation, "validation_sets", lambda *a, **k: ValidationSets(sets={"tum_val": seq}))
    monkeypatch.setattr(validation, "load_test_sets", lambda *a, **k: tests.append(1) or ValidationSets(sets={"sun3d_test": seq}))
    monkeypatch.setattr(estimators, "estimators", lambda: {DEFAULT_ROW: Estimator(model="hybrid", adapt=True), "x": Estimator()})
    seen = []

    def fake(est, sets, **k):
        seen.append((est.adapt_seed, *sets))
        return {s: {"prediction": {"abs_rel": 0.25 * (1 + est.adapt_seed)}} for s in sets}

    monkeypatch.setattr(validation, "evaluate", fake)
    assert estimators.main(["--seeds", "0,2", "--out", str(tmp_path / "o"), "--runs", str(tmp_path / "r")]) == 0
    assert seen == [(0, "tum_val"), (2, "tum_val")] and not tests
    assert not (tmp_path / "o" / "estimators.json").exists()
    res = json.loads((tmp_path / "o" / "adapt_spread.json").read_text())
    assert res["command"].endswith("--seeds 0,2")
    assert {k: v["sets"]["tum_val"]["prediction"]["abs_rel"] for k, v in res["data"]["rows"].items()} == {"seed0": 0.25, "seed2": 0.75}
    assert "--adapt-seed 2" in res["data"]["rows"]["seed2"]["run_args"] and "--adapt-seed" not in res["data"]["rows"]["seed0"]["run_args"]


def test_redo_measures_again_only_the_cells_of_the_sets_asked_for(monkeypatch, tmp_path):
    """scripts/estimators.py --redo ROWS --sets S: those rows' cells of S again, their other cells and the
    other rows kept."""
    import monoprior.pipeline.validation as validation
    from monoprior.pipeline.validation import Estimator, ValidationSets, ValSequence

    sys.path.insert(0, str(REPO / "scripts"))
    import estimators

    seq = [ValSequence(tmp_path)]
    monkeypatch.setattr(validation, "validation_sets", lambda *a, **k: ValidationSets(sets={"tum_val": seq, "icl_val": seq}))
    monkeypatch.setattr(validation, "load_test_sets", lambda *a, **k: ValidationSets())
    monkeypatch.setattr(estimators, "estimators", lambda: {"a": Estimator(model="geometric"), "b": Estimator()})
    value = {"v": 0.25}
    calls = []

    def fake(est, sets, **k):
        calls.append((est.model, *sets))
        return {s: {"prediction": {"abs_rel": value["v"]}} for s in sets}

    monkeypatch.setattr(validation, "evaluate", fake)
    args = ["--out", str(tmp_path / "o"), "--runs", str(tmp_path / "r")]
    assert estimators.main(args) == 0 and len(calls) == 4
    value["v"], calls[:] = 0.5, []
    assert estimators.main([*args, "--redo", "a", "--sets", "tum_val"]) == 0
    assert calls == [("geometric", "tum_val")]
    rows = json.loads((tmp_path / "o" / "estimators.json").read_text())["data"]["rows"]
    got = {(n, s): c["prediction"]["abs_rel"] for n, r in rows.items() for s, c in r["sets"].items()}
    assert got == {("a", "tum_val"): 0.5, ("a", "icl_val"): 0.25, ("b", "tum_val"): 0.25, ("b", "icl_val"): 0.25}


def test_an_adapted_rows_cells_are_stale_when_runs_adaptation_gate_changes(monkeypatch, tmp_path):
    """scripts/estimators.py keys an adapted row by run's gate too (RUN_MIN_TUPLES: which sequences adapt at
    all): another gate measures the adapted rows again, the single passes are kept."""
    import monoprior.pipeline.validation as validation
    import monoprior.training.adapt as adapt
    from monoprior.pipeline.validation import Estimator, ValidationSets, ValSequence

    sys.path.insert(0, str(REPO / "scripts"))
    import estimators

    seq = [ValSequence(tmp_path)]
    monkeypatch.setattr(validation, "validation_sets", lambda *a, **k: ValidationSets(sets={"tum_val": seq}))
    monkeypatch.setattr(validation, "load_test_sets", lambda *a, **k: ValidationSets())
    monkeypatch.setattr(estimators, "estimators", lambda: {"adapted": Estimator(model="hybrid", adapt=True), "single": Estimator()})
    calls = []
    monkeypatch.setattr(validation, "evaluate", lambda est, sets, **k: calls.append(est.adapt) or
                        {s: {"prediction": {"abs_rel": 0.25}} for s in sets})
    args = ["--out", str(tmp_path / "o"), "--runs", str(tmp_path / "r")]
    assert estimators.main(args) == 0 and calls == [True, False]
    calls.clear()
    assert estimators.main(args) == 0 and calls == []  # the same gate: nothing to measure
    monkeypatch.setattr(adapt, "RUN_MIN_TUPLES", adapt.RUN_MIN_TUPLES + 4)
    assert estimators.main(args) == 0 and calls == [True]


def test_adapted_rows_of_one_group_share_the_first_rows_adaptation(monkeypatch, tmp_path):
    """scripts/estimators.py: rows whose adaptation is the same (they differ after it) reuse the default
    row's adapted weights for the same set and sequence, and record it; a row that adapts otherwise
    (--flip mirrors steps), a leader without a complete adaptation, or a reuse the adaptation's own
    fingerprint check refuses, adapt by themselves."""
    import dataclasses
    from pathlib import Path

    import monoprior.cli.cmd_run as cmd_run
    from monoprior.evaluation.result_tables import DEFAULT_ROW
    from monoprior.model.hybrid import HybridConfig
    from monoprior.pipeline.validation import Estimator
    from monoprior.training.adapt import CARD_FILE, WEIGHTS_FILE

    sys.path.insert(0, str(REPO / "scripts"))
    import estimators

    @dataclasses.dataclass
    class Cfg:
        out: str
        resume: bool = False
        adaptation: dict | None = None

    fingerprint_ok = {"value": True}

    def fake_adapt(cfg):  # run_adaptation's reuse: with resume, a complete adaptation whose fingerprint matches
        card = Path(cfg.out) / "adapt" / CARD_FILE
        reused = cfg.resume and card.is_file() and fingerprint_ok["value"]
        return dataclasses.replace(cfg, adaptation={"reused": bool(reused)})

    monkeypatch.setattr(cmd_run, "adapt_or_skip", fake_adapt)
    rows = {"other": Estimator(model="hybrid", adapt=True, model_config=HybridConfig(mode="frame", network_scale_sigma=0.1)),
            DEFAULT_ROW: Estimator(model="hybrid", adapt=True, model_config=HybridConfig(mode="frame")),
            "flip": Estimator(model="hybrid", adapt=True, flip=True), "plain": Estimator(model="hybrid")}
    assert estimators.adaptation_group(rows["other"]) == estimators.adaptation_group(rows[DEFAULT_ROW])
    assert estimators.adaptation_group(rows["flip"]) != estimators.adaptation_group(rows[DEFAULT_ROW])
    assert estimators.adaptation_group(rows["plain"]) is None
    runs, used = tmp_path / "runs", []
    rel = Path("tum_val") / "0_seq"

    def run(name):
        out = runs / name / rel
        out.mkdir(parents=True, exist_ok=True)
        n = len(used)
        cfg = estimators.shared_adaptation(rows, name, runs, used)(Cfg(str(out)))
        assert len(used) == n + 1  # one record per run, in order
        return cfg, used[-1]

    cfg, who = run("other")  # the default row has not adapted yet: its own adaptation
    assert who == "other" and not cfg.adaptation["reused"]
    cfg, who = run(DEFAULT_ROW)
    assert who == DEFAULT_ROW and not cfg.resume
    lead = runs / DEFAULT_ROW / rel / "adapt"
    lead.mkdir(parents=True)
    (lead / WEIGHTS_FILE).write_bytes(b"weights")
    (lead / CARD_FILE).write_text(json.dumps({"complete": True, "weights_file": WEIGHTS_FILE}))
    (runs / "other" / rel / "adapt").mkdir(parents=True)
    (runs / "other" / rel / "adapt" / "state.pt").write_bytes(b"a killed adaptation's checkpoint")
    cfg, who = run("other")
    assert who == DEFAULT_ROW and cfg.adaptation["reused"] and not cfg.resume  # the run itself does not resume
    got = runs / "other" / rel / "adapt"
    assert sorted(p.name for p in got.iterdir()) == sorted([WEIGHTS_FILE, CARD_FILE])
    assert (got / WEIGHTS_FILE).read_bytes() == b"weights"
    assert run("flip")[1] == "flip"
    # the default row measured again (its folder emptied): the group's adaptation from another member's folder
    import shutil

    shutil.rmtree(lead)
    cfg, who = run(DEFAULT_ROW)
    assert who == "other" and cfg.adaptation["reused"] and (lead / WEIGHTS_FILE).read_bytes() == b"weights"
    fingerprint_ok["value"] = False
    assert run("other")[1] == "other"  # refused by the fingerprint: adapted afresh, and said so
    (lead / CARD_FILE).write_text(json.dumps({"complete": False}))
    assert run("other")[1] == "other"


def test_the_view_averaging_sweep_never_reads_the_test_set(tmp_path):
    """scripts/view_average_sweep.py chooses the averaging's settings: a test set's run folders
    (configs/test_sets.json) are skipped unread (here, one that would fail to parse)."""
    from monoprior.pipeline.validation import test_set_names

    sys.path.insert(0, str(REPO / "scripts"))
    import view_average_sweep

    test_set = sorted(test_set_names(REPO))[0]
    bad = tmp_path / "runs" / "hybrid-frame" / test_set / "0_seq"
    bad.mkdir(parents=True)
    (bad / "run.json").write_text("not json")
    assert view_average_sweep.main(["--runs", str(tmp_path / "runs"), "--rows", "hybrid-frame", "--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "view_average.json").read_text())["data"]["rows"] == []


def test_the_default_rule_reads_no_test_column():
    """The default estimator's rule (README "Estimators") picks from the validation sets alone: the shipped
    table's pick is run's default, and no figure of a test column can change it."""
    import copy

    from monoprior.evaluation.result_tables import DEFAULT_ROW, RULE_SETS, default_rule_pick
    from monoprior.pipeline.config import EstimatorConfig
    from monoprior.pipeline.validation import test_set_names

    rows = json.loads((REPO / "results" / "estimators.json").read_text())["data"]["rows"]
    assert default_rule_pick(rows) == DEFAULT_ROW == "hybrid-frame-adapt-flip"
    assert EstimatorConfig().flipped() and rows[DEFAULT_ROW]["key"]["flip"]  # run's default is the row it picks
    assert not set(RULE_SETS) & test_set_names(REPO)
    doctored = copy.deepcopy(rows)
    for name, x in doctored.items():
        for s in test_set_names(REPO):
            if s in x["sets"]:
                x["sets"][s]["prediction"]["abs_rel"] = 0.0 if name == "geometric" else 9.9
    assert default_rule_pick(doctored) == DEFAULT_ROW


def test_where_run_cannot_adapt_it_takes_the_fallback_picked_on_held_out_data(monkeypatch, tmp_path):
    """The fallback (a sequence run's default cannot adapt): scripts/fallback_check.py's rule (the lowest
    held-out mean over the rows without adaptation) picks FALLBACK_ROW, which is the default row without
    its adaptation, combined as FALLBACK_MODE, and passes the jitter guard; adapt_or_skip takes that mode
    where the run could not adapt and the combination is the default one not asked for, and keeps any
    other (and the default one where the command line names it)."""
    import dataclasses

    from monoprior.cli import cmd_adapt, cmd_run
    from monoprior.evaluation.result_tables import DEFAULT_ROW, FALLBACK_ROW, fallback_rule_pick
    from monoprior.model.hybrid import HybridConfig
    from monoprior.pipeline import RunConfig

    check = json.loads((REPO / "results" / "fallback_check.json").read_text())["data"]["rows"]
    assert fallback_rule_pick(check, incumbent="hybrid-frame-flip") == FALLBACK_ROW
    guard = {n: round(check[n]["sets"]["fresh_rooms_b_posenoise"]["prediction"]["abs_rel"], 3) for n in check}
    assert guard[FALLBACK_ROW] <= guard["hybrid-frame-flip"]
    rows = json.loads((REPO / "results" / "estimators.json").read_text())["data"]["rows"]
    assert fallback_rule_pick(rows) is None  # the estimators table has no fresh rooms: it cannot decide the fallback
    fallback, default = (dict(rows[n]["key"]) for n in (FALLBACK_ROW, DEFAULT_ROW))
    assert not fallback.pop("adapt") and default.pop("adapt")
    fb_cfg, def_cfg = HybridConfig(**fallback.pop("model_config")), HybridConfig(**default.pop("model_config"))
    assert fb_cfg.mode == cmd_run.FALLBACK_MODE and def_cfg.mode == HybridConfig().mode
    assert dataclasses.replace(fb_cfg, mode=def_cfg.mode) == def_cfg
    assert default.pop("adapt_fallback_mode") == cmd_run.FALLBACK_MODE
    for k in ("adapt_seed", "adapt_config", "adapt_pseudo_far", "adapt_min_tuples"):  # the adaptation's own options
        fallback.pop(k, None), default.pop(k, None)
    unset = lambda key: {k: v for k, v in key.items() if v is not None}  # fields newer than a key: unset
    assert unset(fallback) == unset(default)

    def cannot(*a, **kw):
        raise cmd_adapt.NothingToAdapt(None, "one tuple")

    monkeypatch.setattr(cmd_adapt, "run_adaptation", cannot)
    cfg = RunConfig.from_options("seq", str(tmp_path), progress=False)
    out = cmd_run.adapt_or_skip(cfg)
    assert out.estimator.hybrid.mode == cmd_run.FALLBACK_MODE and out.adaptation["ran"] is False
    assert out.adaptation["why"].startswith("one tuple; without adaptation the hybrid combines as blend")
    local = dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator, hybrid=HybridConfig(mode="local")))
    assert cmd_run.adapt_or_skip(local).estimator.hybrid.mode == "local"  # a combination asked for is kept
    # ... the default one too, when the command line (or its --config file) names it
    assert cmd_run.adapt_or_skip(cfg, keep_mode=True).estimator.hybrid.mode == HybridConfig().mode
    (tmp_path / "c.json").write_text(json.dumps({"estimator": {"hybrid": {"mode": "frame"}}}))
    (tmp_path / "d.json").write_text(json.dumps({"estimator": {"hybrid": {"far_weights": "auto"}}}))
    assert cmd_run.hybrid_mode_given(["SEQ", "--hybrid-mode", "frame"])
    assert cmd_run.hybrid_mode_given(["SEQ", "--estimator.hybrid.mode=frame"])
    assert cmd_run.hybrid_mode_given(["SEQ", "--config", str(tmp_path / "c.json")])
    assert not cmd_run.hybrid_mode_given(["SEQ", "--config", str(tmp_path / "d.json"), "--no-flip"])
    assert not cmd_run.hybrid_mode_given(["SEQ", "--config", "lite", "--estimator.hybrid.far-weights", "auto"])
    net = dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator, model="mpf"))
    assert cmd_run.adapt_or_skip(net).estimator == net.estimator


def test_without_adaptation_run_combines_as_the_held_out_checks_picked(monkeypatch, tmp_path):
    """--no-adapt runs the fallback check's rows and --online the online check's: scripts/online_check.py's
    rule (the lowest held-out mean) picks ONLINE_ROW, which is --online's row of the estimators table combined
    as FALLBACK_MODE; run's --no-adapt and --online then combine so, unless the command line names a mode."""
    from monoprior.cli import cmd_adapt, cmd_run
    from monoprior.evaluation.result_tables import (ONLINE_CHECK_SETS, ONLINE_JITTER_CHECK_SETS, ONLINE_ROW,
                                                    ONLINE_SMOOTH_CHECK_SETS, fallback_rule_pick)
    from monoprior.model.hybrid import HybridConfig

    check = json.loads((REPO / "results" / "online_check.json").read_text())["data"]["rows"]
    assert fallback_rule_pick(check, incumbent="hybrid-frame-online", cols=ONLINE_CHECK_SETS) == ONLINE_ROW
    smooth = json.loads((REPO / "results" / "online_smooth_check.json").read_text())["data"]["rows"]
    assert fallback_rule_pick(smooth, incumbent=ONLINE_ROW, cols=ONLINE_SMOOTH_CHECK_SETS) == ONLINE_ROW  # poses as read
    jitter = json.loads((REPO / "results" / "online_jitter_check.json").read_text())["data"]["rows"]
    assert fallback_rule_pick(jitter, incumbent=ONLINE_ROW, cols=ONLINE_JITTER_CHECK_SETS) == ONLINE_ROW  # ... as well
    online_cfg = cmd_run.config_from_argv(["SEQ", "--out", str(tmp_path), "--online"]).reader
    assert online_cfg.smooth_poses == 0 and not online_cfg.smooth_causal
    rows = json.loads((REPO / "results" / "estimators.json").read_text())["data"]["rows"]
    online, frame = (dict(rows[n]["key"]) for n in (ONLINE_ROW, "hybrid-frame-online"))
    assert HybridConfig(**online.pop("model_config")).mode == cmd_run.FALLBACK_MODE
    unset = lambda key: {k: v for k, v in key.items() if v is not None}  # fields newer than a key: unset
    assert HybridConfig(**frame.pop("model_config")).mode == "frame" and unset(online) == unset(frame)

    def never(*a, **kw):
        raise AssertionError("adapted")

    monkeypatch.setattr(cmd_adapt, "run_adaptation", never)
    for flags, mode in ((["--online"], cmd_run.FALLBACK_MODE), (["--no-adapt"], cmd_run.FALLBACK_MODE),
                        (["--online", "--hybrid-mode", "frame"], "frame"), (["--hybrid-mode", "frame", "--no-adapt"], "frame"),
                        (["--no-adapt", "--hybrid-mode", "local"], "local"), (["--online", "--model", "mpf"], "frame")):
        argv = ["SEQ", "--out", str(tmp_path), *flags]
        cfg = cmd_run.configure_adaptation(cmd_run.config_from_argv(argv), argv)
        assert cfg.estimator.hybrid.mode == mode and not cfg.adapt.enabled, flags
        assert not cfg.adaptation["ran"] and cfg.adaptation["why"].startswith("--online" if "--online" in flags else "--no-adapt")
        assert ("combines as blend" in cfg.adaptation["why"]) == (mode == "blend"), flags  # the report says why


def test_on_clips_run_does_what_the_two_clip_tables_picked(monkeypatch, tmp_path):
    """scripts/short_clips.py (its decided rows) and scripts/clip_gate.py both pick adapting every clip
    (``SHORT_CLIPS_DEFAULT``), so run's default adapts from RUN_MIN_TUPLES (below the held-out check's
    HOLDOUT_MIN_TUPLES) and passes no pseudo-label gate; a table that picks otherwise fails here."""
    from monoprior.cli import cmd_adapt, cmd_run
    from monoprior.evaluation.result_tables import (CLIP_GATE_SETS, SHORT_CLIPS_DEFAULT, SHORT_CLIPS_RULE_ROWS,
                                                    default_rule_pick)
    from monoprior.pipeline import RunConfig
    from monoprior.training.adapt import HOLDOUT_MIN_TUPLES, RUN_MIN_TUPLES

    short = json.loads((REPO / "results" / "short_clips.json").read_text())["data"]["rows"]
    assert default_rule_pick({n: short[n] for n in SHORT_CLIPS_RULE_ROWS}, incumbent=None) == SHORT_CLIPS_DEFAULT == "adapt"
    gate = json.loads((REPO / "results" / "clip_gate.json").read_text())["data"]["rows"]
    sets = tuple(s for s, _ in CLIP_GATE_SETS)
    assert set(gate) == {"none", "adapt", "adapt-labelled"}
    assert default_rule_pick(gate, incumbent=None, sets=sets, held_out=sets) == SHORT_CLIPS_DEFAULT
    seen = {}

    def spy(cfg, acfg, out, **kw):
        seen.update(kw)
        raise cmd_adapt.NothingToAdapt(None, "spied")

    monkeypatch.setattr(cmd_adapt, "run_adaptation", spy)
    cfg = RunConfig.from_options("seq", str(tmp_path), progress=False)
    assert cmd_run.adapt_or_skip(cfg).adaptation["why"].startswith("spied")
    assert 2 <= seen["min_tuples"] == RUN_MIN_TUPLES < HOLDOUT_MIN_TUPLES
    assert seen.get("min_unchecked_labelled") is None


def test_the_default_rule_compares_the_held_out_sources_at_the_tables_precision():
    """Within 5 % of the best mean, the best mean over the held-out sources (the procedural rooms and the
    real iPhone capture) wins; held-out means equal to three decimals tie, and a tie keeps the incumbent
    (run's default) if it is tied, else goes to the lower mean; a row without every rule set is no
    candidate."""
    from monoprior.evaluation.result_tables import HELD_OUT_SETS, RULE_SETS, default_rule_pick

    assert set(HELD_OUT_SETS) < set(RULE_SETS) and {"synthetic_val", "record3d_door"} == set(HELD_OUT_SETS)

    def row(mean, held, door_minus_rooms=0.02):
        # the held-out sets average to ``held`` (the door above the rooms), the others make up the mean
        h = {"synthetic_val": held - door_minus_rooms / 2, "record3d_door": held + door_minus_rooms / 2}
        rest = (mean * len(RULE_SETS) - 2 * held) / (len(RULE_SETS) - 2)
        return {"sets": {s: {"prediction": {"abs_rel": h.get(s, rest)}} for s in RULE_SETS}}

    rows = {"old": row(0.0640, 0.05861087), "new": row(0.0620, 0.05861080), "far": row(0.0700, 0.0400),
            "clear": row(0.0650, 0.0600)}
    assert default_rule_pick(rows, incumbent="old") == "old"  # a 7e-8 tie on the held-out sources keeps the default
    assert default_rule_pick(rows, incumbent="clear") == "new"  # a tie without the incumbent: the lower mean
    rows["better"] = row(0.0645, 0.0571, door_minus_rooms=-0.01)
    assert default_rule_pick(rows, incumbent="old") == "better"  # a visible gain on the held-out sources wins
    del rows["better"]["sets"]["record3d_door"]
    assert default_rule_pick(rows, incumbent="old") == "old"


def test_a_rule_over_its_own_sets_with_every_set_held_out_is_the_best_mean_at_three_decimals():
    """``default_rule_pick(sets=S, held_out=S)`` (scripts/clip_gate.py's rule): the lowest mean over S,
    means equal to three decimals tie and keep the incumbent; the rule's own sets are not read."""
    from monoprior.evaluation.result_tables import default_rule_pick

    sets = ("a", "b", "c")

    def row(*v, **other):
        return {"sets": {s: {"prediction": {"abs_rel": x}} for s, x in [*zip(sets, v), *other.items()]}}

    rows = {"inc": row(0.10, 0.20, 0.30), "new": row(0.10, 0.20, 0.2990), "none": row(0.30, 0.30, 0.30, tum_val=0.0)}
    assert default_rule_pick(rows, incumbent="inc", sets=sets, held_out=sets) == "inc"  # 0.2000 vs 0.1997: a tie
    rows["new"] = row(0.10, 0.20, 0.2950)
    assert default_rule_pick(rows, incumbent="inc", sets=sets, held_out=sets) == "new"
    rows["none"] = row(0.05, 0.10, 0.20)
    assert default_rule_pick(rows, incumbent="inc", sets=sets, held_out=sets) == "none"
    assert default_rule_pick(rows, incumbent="inc") is None  # none has the default rule's sets


def test_the_far_range_check_reads_validation_video_and_the_sample_never_the_test_set(monkeypatch, tmp_path, shared_data):
    """scripts/far_tails.py (which, with the built-in sample, decided that the far-range network is an
    option and not the default) runs `monoprior run` on the TUM and ICL-NUIM validation tails and the
    sample alone: no command names a test set's folder."""
    import shlex
    import subprocess
    from pathlib import Path

    from monoprior.io.datasplit import test_set_folders

    sys.path.insert(0, str(REPO / "scripts"))
    import far_tails

    cmds, real_run = [], subprocess.run

    def fake_run(cmd, **kw):  # a run's outputs: metrics, and the first run's adapted weights
        if not isinstance(cmd, str):  # not the script's `monoprior run` (e.g. the result file's machine facts)
            return real_run(cmd, **kw)
        cmds.append(cmd)
        out = Path(shlex.split(cmd)[shlex.split(cmd).index("--out") + 1])
        (out / "adapt").mkdir(parents=True, exist_ok=True)
        (out / "adapt" / "adapted.safetensors").write_bytes(b"w")
        (out / "metrics.json").write_text(json.dumps({"num_frames": 3, "depth": {"prediction": {
            "abs_rel": 0.1, "delta_125": 90.0, "scale_ratio_mad": 0.01}}}))
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(far_tails.subprocess, "run", fake_run)
    assert far_tails.main(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "far_tails.json").read_text())["data"]["rows"]
    assert set(rows) == {"far", "no-far"} and all(set(r) == {"tum_val", "icl_val", "sample"} for r in rows.values())
    tests = [str(f) for fs in test_set_folders().values() for f in fs]
    assert len(cmds) == 6 and tests and not any(t in c or "sun3d" in c for c in cmds for t in tests)


def test_the_clip_fresh_room_and_fallback_checks_never_read_a_test_set():
    """scripts/short_clips.py, clip_gate.py, fresh_rooms.py, fallback_check.py, online_check.py,
    online_smooth_check.py, online_jitter_check.py, rotation_jitter_check.py, camera_effects_check.py,
    confidence_check.py, mesh_stream_check.py, mesh_confidence_check.py, pose_refine_check.py,
    refine_auto_check.py, closeup_jitter_check.py, focal_refine_check.py and pose_refine_accuracy.py choose run's behaviour (or
    confirm it), focal_error_val.py measures its robustness,
    and frame_blend_split.py informed two choices not to build: none of them loads a test set or names one,
    and none of the stored results of the others holds a test set's name or folder (configs/test_sets.json:
    the SUN3D study room is test only)."""
    from monoprior.io.datasplit import test_set_folders

    tests = set(json.loads((REPO / "configs" / "test_sets.json").read_text())["sets"])
    folders = [f.parent.name for fs in test_set_folders().values() for f in fs]  # sun3d_studyroom
    checks = {s: s for s in ("short_clips", "clip_gate", "fresh_rooms", "fallback_check", "online_check", "online_smooth_check",
                             "online_jitter_check", "rotation_jitter_check", "camera_effects_check", "confidence_check",
                             "mesh_stream_check", "mesh_confidence_check", "pose_refine_check",
                             "refine_auto_check", "closeup_jitter_check", "focal_refine_check", "pose_refine_accuracy")}
    for script, name in {**checks, "focal_error_val": "focal_error"}.items():  # script -> its result
        text = (REPO / "scripts" / f"{script}.py").read_text()
        assert not any(t in text for t in ("load_test_sets", "evaluate_test_sets", "test_sets.json", *tests)), script
        result = (REPO / "results" / f"{name}.json").read_text()
        assert not any(t in result for t in (*tests, *folders)), script
    text = (REPO / "scripts" / "frame_blend_split.py").read_text()  # reads validation run folders, writes no result
    assert not any(t in text for t in ("load_test_sets", "evaluate_test_sets", "test_sets.json", *tests, *folders))


def test_the_confidence_and_mesh_checks_refuse_a_test_sets_folder_before_reading_it(tmp_path, monkeypatch):
    """scripts/confidence_check.py scores run folders and scripts/mesh_stream_check.py (and
    mesh_confidence_check.py through it) runs sequences: a run folder of a test set's sequence, or a test
    set's sequence, is refused in one line naming the test set, before anything of it is read."""
    from monoprior.io.datasplit import test_set_folders
    from monoprior.io.errors import InputError
    from monoprior.pipeline.validation import ValSequence

    monkeypatch.syspath_prepend(str(REPO / "scripts"))
    import confidence_check
    import mesh_stream_check
    import view_average_sweep

    test_folder = test_set_folders()["sun3d_test"][0]
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"config": {"sequence": str(test_folder)}}))
    monkeypatch.setattr(view_average_sweep, "run_views", lambda *a: pytest.fail("read a test set's run folder"))
    with pytest.raises(InputError, match="sun3d_test"):
        confidence_check.measure_run(run)
    with pytest.raises(InputError, match="sun3d_test"):
        mesh_stream_check.measure("matches", "x", 0, ValSequence(sequence=test_folder), tmp_path / "runs")
    assert not (tmp_path / "runs").exists()


def test_an_estimators_row_measured_in_another_checkout_is_the_same_row():
    """scripts/estimators.py keeps a stored row's cells when only the checkout's path differs (the default
    prior's weights are given by absolute path); another prior file, or another option, is another row."""
    sys.path.insert(0, str(REPO / "scripts"))
    import estimators

    rows = json.loads((REPO / "results" / "estimators.json").read_text())["data"]["rows"]
    name = "hybrid-frame-adapt-flip"
    stored, est = rows[name]["key"], estimators.estimators()[name]
    elsewhere = {**stored, "prior_weights": "/elsewhere/worktree/src/monoprior/weights/" + stored["prior_weights"].rsplit("/", 1)[-1]}
    assert elsewhere != stored and estimators.same_key(stored, elsewhere, est)
    assert not estimators.same_key(stored, {**elsewhere, "prior_weights": "/elsewhere/src/monoprior/weights/other.safetensors"}, est)
    assert not estimators.same_key(stored, {**elsewhere, "flip": not stored["flip"]}, est)
