"""The command lines generated from the typed config trees: every documented option, --config FILE
(a run's OUT/run.json repeats the run), errors that name the field."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest

from monoprior.cli.cmd_run import config_from_argv
from monoprior.cli.main import main
from monoprior.io.errors import InputError
from monoprior.pipeline.config import RunConfig, option_paths

REPO = Path(__file__).resolve().parents[1]


def test_old_spellings_reach_the_same_fields():
    cfg = config_from_argv(["SEQ", "--out", "O", "--weights", "W", "--prior", "learned", "--prior-weights", "PW",
                            "--prior-cache", "C", "--filter-rel", "0.07", "--filter-views", "2", "--no-fuse",
                            "--voxel-size", "0.02", "--max-depth", "4", "--eval-range", "0.1", "3", "--depth-range", "0.3", "8",
                            "--hybrid-mode", "local", "--fuse-geometric", "--no-undistort", "--K", "500,500,320,240",
                            "--stride", "2", "--max-frames", "9", "--adapt", "--adapt-time", "60", "--threads", "1",
                            "--no-progress", "--frames", "all", "--cost-volume-metrics", "--gt-mesh", "M.ply"])
    assert (cfg.sequence, cfg.out, cfg.estimator.weights, cfg.prior.name, cfg.prior.weights, cfg.prior.cache) == \
        ("SEQ", "O", "W", "learned", "PW", "C")
    assert (cfg.filter.rel, cfg.filter.views, cfg.fusion.fuse, cfg.fusion.voxel_size, cfg.fusion.max_depth) == (0.07, 2, False, 0.02, 4.0)
    assert cfg.evaluation.eval_range == (0.1, 3.0) and cfg.depth_range == ("0.3", "8")
    assert cfg.estimator.hybrid.mode == "local" and cfg.mesh_from == "both" and cfg.filtering
    assert cfg.reader.options() == {"undistort": False, "fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0, "stride": 2}
    assert cfg.reader.max_frames == 9 and cfg.adapt.enabled and cfg.adapt.time == 60.0 and cfg.threads == 1
    assert not cfg.progress and cfg.frames == "all" and cfg.evaluation.cost_volume_metrics and cfg.evaluation.gt_mesh == "M.ply"
    assert config_from_argv(["S", "--out", "O", "--prior", "sensor", "--sensor-holdout"]).prior.sensor_holdout == 0.1
    assert config_from_argv(["S", "--out", "O", "--prior", "sensor", "--sensor-holdout", "0.2"]).prior.sensor_holdout == 0.2
    assert config_from_argv(["S", "--out", "O", "--config", "paper"]).estimator.preset == "paper"
    dotted = config_from_argv(["S", "--out", "O", "--filter.rel", "0.2", "--estimator.geometric.zncc-window", "9",
                               "--model", "geometric"])
    assert dotted.filter.rel == 0.2 and dotted.estimator.geometric.zncc_window == 9


def test_the_flip_average_is_on_for_a_network_by_default_and_off_for_the_live_pass():
    """--flip is tri-state: the default (None) flips a network and not the plane sweep; --flip / --no-flip
    force it; --online (the live pass) runs the network once unless --flip follows it."""
    def flip(*a):
        e = config_from_argv(["S", "--out", "O", *a]).estimator
        return e.flip, e.flipped()

    assert flip() == (None, True) and flip("--model", "mpf") == (None, True)
    assert flip("--model", "geometric") == (None, False)
    assert flip("--flip") == (True, True) and flip("--no-flip") == (False, False) and flip("--flip", "False") == (False, False)
    assert flip("--online") == (False, False) and flip("--online", "--flip") == (True, True)


def test_an_estimator_rows_options_are_its_run_command_line():
    """The estimators table prints each row's options as `monoprior run` takes them (bools as flags)."""
    from monoprior.model.hybrid import HybridConfig
    from monoprior.pipeline.validation import Estimator

    est = Estimator(model="hybrid", model_config=HybridConfig(mode="frame", hints=False, scale_far_fraction=0.8),
                    geometric={"min_score": 0.5}, adapt=True, adapt_pseudo_far=0.8, view_window=None)
    cfg = config_from_argv(["S", "--out", "O", *shlex.split(est.run_args())])
    assert cfg.model == "hybrid" and cfg.estimator.hybrid == est.model_config and cfg.estimator.geometric.min_score == 0.5
    assert cfg.adapt.pseudo_far == 0.8
    assert not cfg.estimator.flipped() and "--no-flip" in est.run_args()  # a row without the flip average, whatever run's default
    assert "flip" not in Estimator(model="geometric").run_args()
    assert "far-weights" not in est.run_args()  # run's default has no far-range network
    auto = Estimator(model="hybrid", model_config=HybridConfig(mode="frame", far_weights="auto"))
    assert "--estimator.hybrid.far-weights auto" in auto.run_args()
    assert config_from_argv(["S", "--out", "O", *shlex.split(auto.run_args())]).estimator.hybrid == auto.model_config
    # the pose options of a row, pinned (a check's rows stay what they measured) or left to run's default
    poses = {(rp, st): config_from_argv(["S", "--out", "O", *shlex.split(Estimator(refine_poses=rp, scaled_trigger=st).run_args())]).poses
             for rp in (False, True, "auto", "off") for st in (None, True, False)}
    assert all(p.refine is (rp is True) for (rp, _), p in poses.items())
    assert all(p.auto is (rp != "off") for (rp, _), p in poses.items())  # run's default refines jittering poses
    assert all(p.scaled_trigger is (st is not False) for (_, st), p in poses.items())
    focal = config_from_argv(["S", "--out", "O", *shlex.split(Estimator(refine_poses=True, refine_focal=True).run_args())]).poses
    assert focal.refine and focal.refine_focal and not any(p.refine_focal for p in poses.values())


@pytest.mark.parametrize("argv, message", [
    (["--filter.rel", "2"], "--filter.rel: must be in (0, 1), got 2"),
    (["--eval-range", "2", "1"], "--eval-range: needs 0 <= MIN < MAX, got 2 1"),
    (["--depth-range", "0.5"], "--depth-range: depth range must be"),
    (["--format", "kitti"], "--format: must be one of"),
    (["--model", "mpf", "--hybrid-mode", "fill"], "--estimator.hybrid: settings of --model hybrid, but --model is mpf"),
    (["--model", "mpf", "--estimator.geometric.min-score", "0.5"], "--estimator.geometric: settings of the plane sweep"),
    (["--fuse-geometric", "--mesh-from", "sweep"], "--fuse-geometric is --mesh-from both, not --mesh-from sweep"),
    (["--sensor-holdout"], "--prior.sensor-holdout: withholds the sensor's depth"),
    (["--stride", "0"], "--stride: must be >= 1, got 0"),  # the readers' own check, named as the option
    (["--scale", "-2"], "--scale: must be a positive number, got -2.0"),
])
def test_bad_values_are_one_line_naming_the_field(argv, message, capsys, tmp_path):
    assert main(["run", str(tmp_path), "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "\n" not in err, err


def test_a_type_error_names_the_option(capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        main(["run", str(tmp_path), "--out", "o", "--filter-rel", "abc"])
    assert e.value.code == 2 and "--filter-rel" in capsys.readouterr().err


TREE_COMMANDS = ("run", "adapt", "inspect", "evaluate", "synth", "benchmark", "demo", "train")
NEEDS_SEQUENCE = ("run", "adapt", "inspect", "evaluate")


def _documented_lines():
    lines = set()
    for doc in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        body = doc.read_text(encoding="utf-8")
        shell_vars = dict(re.findall(r'^(\w+)="([^"]*)"$', body, flags=re.M))  # FD="--prior fastdepth ..."
        for m in re.finditer(rf"monoprior ({'|'.join(TREE_COMMANDS)})\b([^`|\n]*)", body):
            text = m.group(2).strip().rstrip(".,;:)")
            for name, value in shell_vars.items():
                text = re.sub(rf"\${name}\b", value, text)
            if "..." in text or "[" in text or "<" in text:
                continue
            try:
                words = shlex.split(text, comments=True)
            except ValueError:
                continue
            lines.add((m.group(1), doc.name, tuple(words)))
    return sorted(lines)


def test_every_documented_command_line_parses():
    """Each `monoprior <command> ...` line of the README and docs goes through its generated parser."""
    import importlib

    lines = _documented_lines()
    assert len({cmd for cmd, _, _ in lines}) >= 6 and len(lines) >= 40
    bad = []
    for cmd, doc, words in lines:
        if cmd == "synth" and words == ("--from-rgbd",):
            continue  # prose naming the option (docs/formats.md), not a command line
        words = ["1" if re.fullmatch(r"[A-Z]", w) else w for w in words]  # a placeholder for a number (--max-frames L)
        if cmd in NEEDS_SEQUENCE and (not words or words[0].startswith("-")):
            words = ["SEQ", *words]
        if cmd in ("run", "adapt", "synth") and "--out" not in words and not any(w.startswith("--out=") for w in words):
            words += ["--out", "OUT"]
        if cmd == "evaluate" and "--pred" not in words:
            words += ["--pred", "OUT"]
        try:
            importlib.import_module(f"monoprior.cli.cmd_{cmd}").parse_argv(list(words))
        except SystemExit as e:
            if e.code == 0 and "--help" in words:
                continue
            bad.append(f"{doc}: monoprior {cmd} {' '.join(words)} (exit {e.code})")
        except InputError:
            pass  # parsed; a value this check cannot know (a missing file, --sensor-holdout without --prior sensor)
    assert not bad, "\n".join(bad)


def test_option_paths_cover_every_leaf_and_the_aliases():
    paths = option_paths()
    assert paths["prior_weights"] == "prior.weights" and paths["weights"] == "estimator.weights"
    assert paths["voxel_size"] == "fusion.voxel_size" and paths["stride"] == "reader.stride"
    assert paths["filter"] == "filter.enabled" and paths["adapt_time"] == "adapt.time"
    cfg = RunConfig.from_options("S", "O", prior_weights="P", stride=3, filter=True, mode="local")
    assert (cfg.prior.weights, cfg.reader.stride, cfg.filter.enabled, cfg.estimator.hybrid.mode) == ("P", 3, True, "local")


def _outputs(out: Path) -> dict:
    files = {}
    for p in sorted(out.rglob("*")):
        if p.is_file() and p.suffix in (".png", ".ply"):
            files[str(p.relative_to(out))] = p.read_bytes()
    frames = json.loads((out / "frames.json").read_text())["frames"]
    files["frames"] = [{k: v for k, v in e.items() if k != "timings"} for e in frames]
    return files


def test_run_json_repeats_the_run_byte_for_byte(sample_dir, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    args = ["--model", "geometric", "--max-frames", "8", "--frames", "all", "--no-progress", "--threads", "1",
            "--filter", "--filter-rel", "0.08", "--voxel-size", "0.05"]
    assert main(["run", str(sample_dir), "--out", str(a), *args]) == 0
    run = json.loads((a / "run.json").read_text())
    assert run["config"]["filter"]["rel"] == 0.08 and run["config"]["fusion"]["voxel_size"] == 0.05
    assert main(["run", "--config", str(a / "run.json"), "--out", str(b)]) == 0
    ra, rb = _outputs(a), _outputs(b)
    assert ra.keys() == rb.keys() and any(k.endswith(".ply") for k in ra) and len(ra) > 10
    assert all(ra[k] == rb[k] for k in ra), [k for k in ra if ra[k] != rb[k]]
    again = json.loads((b / "run.json").read_text())
    assert {**again["config"], "out": None} == {**run["config"], "out": None}
    assert again["fingerprint"] == run["fingerprint"]  # out is a runtime field: the same outputs
    # a changed option through the file: resume refuses it by name
    (tmp_path / "c.json").write_text(json.dumps({**run["config"], "fusion": {**run["config"]["fusion"], "voxel_size": 0.02}}))
    with pytest.raises(InputError, match="fusion.voxel_size"):
        from monoprior.pipeline import run_job

        run_job(config_from_argv(["--config", str(tmp_path / "c.json"), "--out", str(b), "--resume"]))


def test_the_run_trees_adapt_defaults_are_the_adaptations():
    """pipeline cannot import training: the run tree's adapt section repeats AdaptConfig's defaults."""
    from monoprior.cli.cmd_adapt import adapt_config
    from monoprior.pipeline.config import AdaptOptions
    from monoprior.training.adapt import DEFAULT_TIME_S, AdaptConfig

    a = adapt_config(AdaptOptions())
    assert AdaptOptions().time == DEFAULT_TIME_S and a == AdaptConfig(time_s=DEFAULT_TIME_S)
    assert adapt_config(AdaptOptions(fp32=True, lr=1e-4)).dtype == "float32"
    assert AdaptOptions().seed == AdaptConfig().seed
    seeded = config_from_argv(["seq", "--out", "o", "--adapt-seed", "3"])
    assert seeded.adapt.seed == 3 and adapt_config(seeded.adapt).seed == 3


def test_option_flags_follow_the_trees_prefixes():
    from monoprior.cli.cmd_synth import SynthCommand
    from monoprior.config import option_flag

    assert [option_flag(RunConfig, k) for k in ("filter.rel", "reader.stride", "reader.subsequence", "fusion.voxel_size",
                                                "estimator.hybrid.mode", "depth_range")] == \
        ["--filter.rel", "--stride", "--sequence", "--voxel-size", "--estimator.hybrid.mode", "--depth-range"]
    assert option_flag(SynthCommand, "rgbd.views") == "--views" and option_flag(SynthCommand, "photo_share") == "--photo-share"
