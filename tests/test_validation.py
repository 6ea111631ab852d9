"""One evaluation path (monoprior.pipeline.validation): the campaign's tables are `monoprior run` on
each validation sequence scored by the run's protocol, so they give the figures of `monoprior run` +
`monoprior evaluate`; the validation sets are the split's temporal tails on the native sequences."""

from __future__ import annotations

import dataclasses
import json
import sys

import pytest

from conftest import DATA, REPO

sys.path.insert(0, str(REPO / "scripts"))

from monoprior.cli.main import main  # noqa: E402
from monoprior.io.datasplit import DataSplit, EvaluationSplit, PriorSplit, load_split, resolve  # noqa: E402
from monoprior.pipeline.validation import validation_sets  # noqa: E402

SPLIT = REPO / "configs" / "data_split.json"


def _split_of(root, sets: dict) -> DataSplit:
    return DataSplit(image_size=(256, 192), train=[], val=[], prior=PriorSplit("learned", "", ""),
                     evaluation=EvaluationSplit(sets=sets), root=str(root))


def test_validation_sets_are_the_native_tails():
    split = load_split(SPLIT)
    want = {"tum_val": (DATA / "tum" / "rgbd_dataset_freiburg1_xyz", 279), "icl_val": (DATA / "icl_nuim" / "living_room_traj2", 660)}
    if not all(p.is_dir() for p, _ in want.values()):
        pytest.skip(f"real data not available: {DATA}")
    vs = validation_sets(split, REPO, data_root=REPO / "no-such-data", only=list(want))
    for name, (path, start) in want.items():
        (s,) = vs.sets[name]
        assert s.sequence == path.resolve() and s.start == start and s.format is None
    # the data folder's validation copy holds exactly those frames
    for name, section in split.temporal.items():
        n = start = None
        for set_name, (path, st) in want.items():
            if path.resolve() == resolve(REPO, section.source).resolve():
                n, start = st + vs.sets[set_name][0].frames, st
        assert section.parts(n)[section.val_dir] == range(start, n)
    # a set whose folders are absent is left out, with a note
    vs = validation_sets(split, REPO, data_root=REPO / "no-such-data", only=["synthetic_val"])
    assert not vs.sets and "synthetic_val" in vs.notes[0]


def test_the_table_path_gives_the_figures_of_run_and_evaluate(sample_dir, tmp_path, capsys, monkeypatch):
    """campaign.evaluate (the tables' path, cached by weights and protocol) on the built-in sample, the
    geometric estimator with the shipped learned prior, against `monoprior run` + `monoprior evaluate`."""
    import campaign

    split = _split_of(tmp_path, {"sample": [str(sample_dir)]})
    tests = tmp_path / "test_sets.json"
    tests.write_text(json.dumps({"sets": {"held": [str(sample_dir)]}}))
    cache = tmp_path / "geometric_learned.eval.json"
    val = campaign.evaluate(None, "learned", split, tmp_path, cache, model="geometric", test_file=tests)
    assert set(val) == {"sample"}  # what selection and export read: never a test set
    assert set(campaign.evaluate(None, "learned", split, tmp_path, cache, model="geometric", test=True,
                                 test_file=tests)) == {"sample", "held"}
    res = val["sample"]
    out = tmp_path / "run"
    assert main(["run", str(sample_dir), "--out", str(out), "--model", "geometric", "--prior", "learned",
                 "--prior-weights", "learned-prior-lite", "--no-fuse", "--threads", "1", "--no-progress",
                 "--view-window", "0"]) == 0  # the campaign's tables score each keyframe's own map
    capsys.readouterr()
    assert main(["evaluate", str(sample_dir), "--pred", str(out), "--json", "--no-write"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert res["prediction"] == got["depth"]["prediction"] and res["prior"] == got["depth"]["prior"]
    assert res["frames"] == got["num_frames"] > 3 and res["keyframes"] == res["frames"]
    assert res["coverage"]["prediction"] == pytest.approx(100 * got["prediction_coverage"])
    assert res["coverage"]["prior"] == pytest.approx(100 * got["prior_coverage"])
    assert res["seconds_per_keyframe"] > 0 and "cost_volume" not in res
    # cached by the weights' digest and the protocol: no second run
    monkeypatch.setattr("monoprior.pipeline.validation.run_sequence", lambda *a, **k: pytest.fail("not cached"))
    assert campaign.evaluate(None, "learned", split, tmp_path, cache, model="geometric")["sample"] == json.loads(
        json.dumps(res))


def test_a_test_set_never_ranks_candidates():
    """The campaign's score (selection, export gating) reads the validation sets only: a test set's
    figures, however good, change nothing."""
    import campaign

    val = {s: {"prediction": {"abs_rel": 0.2}} for s in campaign.SCORE_SETS}
    assert "sun3d_test" not in campaign.SCORE_SETS
    assert campaign.score({**val, "sun3d_test": {"prediction": {"abs_rel": 0.01}}}) == pytest.approx(0.2)
    assert campaign.score({"sun3d_test": {"prediction": {"abs_rel": 0.01}}}) is None


def test_a_perturbed_set_is_its_base_read_with_pose_noise():
    """evaluation.perturbed: the base set's sequences with --pose-noise added (same frames, same start),
    left out with a note when the base is absent; selection's path (perturbed=False) never has them."""
    split = load_split(SPLIT)
    assert {p.base for p in split.evaluation.perturbed.values()} <= set(split.evaluation.sets)
    name, p = next(iter(split.evaluation.perturbed.items()))
    vs = validation_sets(split, REPO, only=[name])
    if not vs.sets:
        assert p.base in vs.notes[0]
        pytest.skip(f"the base set {p.base} is not here")
    base = validation_sets(split, REPO, only=[p.base]).sets[p.base]
    assert [(v.sequence, v.start, v.frames) for v in vs.sets[name]] == [(v.sequence, v.start, v.frames) for v in base]
    assert all(dict(v.options)["pose_noise"] == p.pose_noise and f"--pose-noise {p.pose_noise}" in v.command() for v in vs.sets[name])
    assert name not in validation_sets(split, REPO, only=[name, p.base], perturbed=False).sets


def test_a_native_set_is_a_held_out_real_sequence_read_whole(tmp_path):
    """evaluation.native: a real sequence read whole (no start, no format: its own reader), left out with a
    note when absent, never among the campaign's selection sets (native=False); and a held-out source: no
    training list, temporal split or single-view source of the split names its folder, nor is it a test set."""
    from monoprior.io.datasplit import EvaluationSplit, test_set_folders

    split = load_split(SPLIT)
    assert "record3d_door" in split.evaluation.native
    native = {resolve(REPO, f).resolve() for fs in split.evaluation.native.values() for f in fs}
    trained = [json.dumps(x) for x in (split.train, split.val, split.experiment_lists)]
    trained += [t.source for t in split.temporal.values()]
    trained += [s.source or "" for s in (split.single_view.sources if split.single_view else [])]
    assert not any(f.name in t for f in native for t in trained)
    assert not native & {t for ts in test_set_folders(REPO).values() for t in ts}
    vs = validation_sets(split, REPO, only=["record3d_door"])
    if vs.sets:
        (seq,) = vs.sets["record3d_door"]
        assert (seq.start, seq.format, seq.options) == (0, None, ()) and seq.command() == str(seq.sequence)
    assert "record3d_door" not in validation_sets(split, REPO, perturbed=False, native=False).sets
    missing = dataclasses.replace(split, evaluation=EvaluationSplit(sets={}, native={"gone": [str(tmp_path / "no-such")]}))
    got = validation_sets(missing, REPO)
    assert "gone" not in got.sets and "no-such" in got.notes[0]


def test_a_validation_set_never_names_a_test_folder(tmp_path):
    """validation_sets refuses, naming the folder, a split whose validation sets (here a native one) read a
    test set's folder (configs/test_sets.json): what selection reads can never be the test set."""
    from monoprior.io.datasplit import EvaluationSplit, test_set_folders
    from monoprior.io.errors import InputError

    tests = [t for ts in test_set_folders(REPO).values() for t in ts]
    if not tests or not tests[0].is_dir():
        pytest.skip("the test set is not here")
    split = dataclasses.replace(load_split(SPLIT), evaluation=EvaluationSplit(sets={}, native={"leak": [str(tests[0])]}))
    with pytest.raises(InputError, match="test set 'sun3d_test'"):
        validation_sets(split, REPO)
    assert "leak" not in validation_sets(split, REPO, native=False).sets


def test_a_sequences_own_frame_cap_is_kept_unless_the_caller_caps_it(sample_dir, tmp_path):
    """A clip of a validation sequence (its reader option ``max_frames``, as scripts/short_clips.py cuts
    them) runs only its frames: the same keyframes as the caller's cap, fewer than the whole sequence."""
    from monoprior.pipeline.validation import Estimator, ValSequence, run_sequence

    est = Estimator(model="geometric", prior="learned", prior_weights="learned-prior-lite")
    whole, _ = run_sequence(est, ValSequence(sample_dir), tmp_path / "whole")
    clip = ValSequence(sample_dir, options=(("max_frames", 6),))
    own, _ = run_sequence(est, clip, tmp_path / "own")
    capped, _ = run_sequence(est, ValSequence(sample_dir), tmp_path / "capped", max_frames=6)
    assert "--max-frames 6" in clip.command()
    assert own.frames_predicted == capped.frames_predicted < whole.frames_predicted


def test_a_test_sets_runs_print_into_their_log_not_the_console(sample_dir, tmp_path, capsys):
    """evaluate_test_sets: the same cells as evaluate, and what the runs print (keyframes, adaptation,
    warnings) goes to the log file: a test sequence reaches its measurer as table cells alone."""
    from monoprior.cli.cmd_run import adapt_or_skip
    from monoprior.pipeline.validation import Estimator, ValSequence, evaluate, evaluate_test_sets

    # run's adaptation rule says why it does not adapt (the plane sweep has no weights), on stderr
    est = Estimator(model="geometric", prior="learned", prior_weights="learned-prior-lite", adapt=True)
    sets = {"held": [ValSequence(sample_dir)]}
    seen = evaluate(est, sets, out_root=tmp_path / "open", log=print, configure=adapt_or_skip)
    out = capsys.readouterr()
    assert "keyframes" in out.out and "no test-time adaptation" in out.err
    log = tmp_path / "quiet" / "test_runs.log"
    quiet = evaluate_test_sets(est, sets, log, out_root=tmp_path / "quiet", log=print, configure=adapt_or_skip)
    out = capsys.readouterr()
    assert out.out == "" and out.err == ""
    assert "no test-time adaptation" in log.read_text()
    assert quiet["held"]["prediction"] == seen["held"]["prediction"]


def test_posed_frames_counts_what_run_reads_of_a_validation_sequence(tmp_path):
    """A sequence's ``frames`` when set, else its posed frames from ``start`` (what scripts/short_clips.py
    cuts clips from: a clip never starts past the last posed frame)."""
    from test_readers_helpers import write_dvmvs

    from monoprior.pipeline.validation import ValSequence, posed_frames

    write_dvmvs(tmp_path / "s", n=12)
    assert posed_frames(ValSequence(tmp_path / "s")) == 12
    assert posed_frames(ValSequence(tmp_path / "s", start=5)) == 7
    assert posed_frames(ValSequence(tmp_path / "s", start=5, frames=3)) == 3
    assert posed_frames(ValSequence(tmp_path / "s", start=20)) == 0


def test_camera_effects_drift_in_exposure_within_their_bounds_and_are_seeded():
    """scripts/camera_effects_check.py's frames: the same seed gives the same frames, the exposure drifts
    from frame to frame (a flat grey scene's brightness changes) but stays within +-0.7 stops of the
    input (in linear light, the centre pixels, where vignetting is nearly nothing), shape and type kept."""
    import numpy as np

    from camera_effects_check import GAMMA, camera_effects

    frames = [np.full((48, 64, 3), 128, np.uint8)] * 30
    a, b, c = camera_effects(frames, 1), camera_effects(frames, 1), camera_effects(frames, 2)
    assert all(x.shape == (48, 64, 3) and x.dtype == np.uint8 for x in a)
    assert all(np.array_equal(x, y) for x, y in zip(a, b)) and not all(np.array_equal(x, y) for x, y in zip(a, c))
    lin = lambda im: float(np.mean((im[20:28, 28:36].astype(float) / 255) ** GAMMA))  # noqa: E731
    stops = np.log2([lin(x) / lin(frames[0]) for x in a])
    assert np.all(np.abs(stops) < 0.8) and np.abs(np.diff(stops)).mean() > 0.03 and np.ptp(stops) > 0.2
