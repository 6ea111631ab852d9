"""Training: config system, LR schedule, NaN guard, exact resume, --max-time, overfitting, CLI."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil

import pytest
import torch

from monoprior.io.errors import InputError
from monoprior.training.config import (
    TrainConfig,
    apply_overrides,
    config_differences,
    load_config_file,
    save_config,
    train_config_from_dict,
    train_config_to_dict,
)
from monoprior.training.module import StepDecay

TINY_MODEL = dict(image_width=64, image_height=64, num_sources=2, num_depth_planes=8, image_encoder="resnet18",
                  matching_stem_channels=16, matching_mlp_hidden=[8, 8], cv_encoder_channels=[8, 16, 16, 16],
                  decoder_channels=[8, 8, 8, 8], confidencer_channels=8, fusion_mlp_hidden=[4, 4, 4])


@pytest.fixture(scope="module")
def synth_seq():
    from monoprior.synthetic import SynthConfig, make_sequence, to_posed_sequence

    return to_posed_sequence(make_sequence(0, 0, SynthConfig(width=96, height=96, frames=40)))


# ------------------------------------------------------------------------------------ config


def test_step_schedule_matches_simplerecon_and_scales():
    f = StepDecay(110_000, (70 / 110, 80 / 110), 0.1)
    assert f(0) == 1.0 and f(69_999) == 1.0
    assert f(70_000) == pytest.approx(0.1) and f(79_999) == pytest.approx(0.1)
    assert f(80_000) == pytest.approx(0.01) and f(109_999) == pytest.approx(0.01)
    g = StepDecay(1100, (70 / 110, 80 / 110), 0.1)  # the same shape for a shorter run
    assert g(699) == 1.0 and g(700) == pytest.approx(0.1) and g(800) == pytest.approx(0.01)


def test_overrides_are_typed_and_checked():
    cfg = train_config_from_dict({"model": {"preset": "lite"}})
    assert cfg.model.name == "lite" and cfg.model.ablation == "FMV"
    c2 = apply_overrides(cfg, [("model.num_depth_planes", "16"), ("optim.lr", "2e-4"), ("data.augment", "false"),
                               ("data.sequences", "[a, b]"), ("optim.betas", "[0.8, 0.9]"), ("data.prior_weights", "none"),
                               ("trainer.devices", "2"), ("model.ablation", "base")])
    assert c2.model.num_depth_planes == 16 and c2.optim.lr == 2e-4 and c2.data.augment is False
    assert c2.data.sequences == ["a", "b"] and c2.optim.betas == (0.8, 0.9) and c2.data.prior_weights is None
    assert c2.trainer.devices == 2 and c2.model.ablation == "base"
    assert c2.loss.virtual_plane is False  # the V switch of the ablation drives the loss
    diffs = config_differences(cfg, c2)
    assert set(diffs) >= {"model.num_depth_planes", "optim.lr", "data.augment", "model.prior_fusion"}
    for bad in ([("optim.lrr", "1")], [("model.num_depth_planes", "many")], [("data.augment", "3")],
                [("model.preset", "huge")], [("model.ablation", "XYZ")], [("loss.virtual_plane", "false")]):
        with pytest.raises(InputError):
            apply_overrides(cfg, bad)
    with pytest.raises(InputError):
        train_config_from_dict({"optim": {"learning_rate": 1.0}})


def test_config_files_round_trip_with_safe_loaders(tmp_path):
    cfg = apply_overrides(TrainConfig(), [("model.num_depth_planes", "24"), ("data.synthetic_scenes", "3")])
    for name in ("c.yaml", "c.json"):
        save_config(cfg, tmp_path / name)
        back = train_config_from_dict(load_config_file(tmp_path / name))
        assert config_differences(cfg, back) == {}
    (tmp_path / "evil.yaml").write_text("data: !!python/object/apply:os.system ['echo hi']\n")
    with pytest.raises(InputError):
        load_config_file(tmp_path / "evil.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(InputError):
        load_config_file(tmp_path / "list.yaml")


def test_shipped_configs_load():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "configs"
    files = sorted(root.glob("train_*.yaml"))
    assert len(files) >= 2
    for f in files:
        cfg = train_config_from_dict(load_config_file(f))
        assert cfg.optim.max_steps > 0
    paper = train_config_from_dict(load_config_file(root / "train_paper_scannet.yaml"))
    assert paper.model.name == "paper" and paper.trainer.devices == 2 and paper.data.batch_size == 16
    assert paper.trainer.strategy.startswith("ddp") and paper.optim.max_steps == 110_000


# ------------------------------------------------------------------------------------ runs


def _tiny_cfg(out_dir, **sections) -> TrainConfig:
    d = {"model": dict(TINY_MODEL, ablation=sections.pop("ablation", "base")),
         "data": {"batch_size": 2, "val_fraction": 0.1},
         "optim": {"max_steps": 6, "lr": 1e-3, "milestones": [0.5]},
         "trainer": {"out_dir": str(out_dir), "val_every_steps": 3, "val_batches": 1, "checkpoint_every_steps": 2, "log_every_steps": 1,
                     "progress_bar": False}}
    for k, v in sections.items():
        d.setdefault(k, {}).update(v)
    return train_config_from_dict(d)


def _weights(path):
    from safetensors.torch import load_file

    return load_file(str(path))


@pytest.fixture(scope="module")
def resume_runs(tmp_path_factory, synth_seq):
    """An uninterrupted 4-step run and the same run stopped by --max-time after step 1, resumed and
    stopped at step 2 (where a validation runs), resumed to the end. Full model (prior fusion, virtual-plane loss with its
    random triplets), augmentation on, one DataLoader worker in the uninterrupted run."""
    from monoprior.training.run import fit

    root = tmp_path_factory.mktemp("resume")
    extra = dict(ablation="FMV", data={"prior": "learned", "prior_cache": str(root / "prior_cache")},
                 optim={"max_steps": 4}, trainer={"checkpoint_every_steps": 0, "val_every_steps": 2})
    # the uninterrupted run loads its data in a worker process: the result must not depend on it
    full = fit(apply_overrides(_tiny_cfg(root / "full", **extra), [("data.num_workers", "1")]), sequences=[synth_seq], quiet=True)
    cfg = _tiny_cfg(root / "staged", **extra)
    a = fit(apply_overrides(cfg, [("trainer.max_time_s", "1e-6")]), sequences=[synth_seq], quiet=True)
    shutil.copy(a.weights, root / "after_step1.safetensors")
    b = fit(apply_overrides(cfg, [("trainer.stop_at_step", "2")]), resume=a.last_checkpoint, sequences=[synth_seq], quiet=True)
    c = fit(cfg, resume=b.last_checkpoint, sequences=[synth_seq], quiet=True)
    return full, a, b, c, root / "after_step1.safetensors"


def test_resume_gives_the_weights_of_an_uninterrupted_run(resume_runs):
    full, a, b, c, step1 = resume_runs
    assert a.stopped_early and a.batches_seen == 1 and a.last_checkpoint.is_file()
    assert b.stopped_early and b.batches_seen == 2
    assert not c.stopped_early and c.batches_seen == 4 and full.batches_seen == 4 and c.global_step == 4
    wf, wc = _weights(full.weights), _weights(c.weights)
    assert set(wf) == set(wc)
    for k in wf:
        assert torch.equal(wf[k], wc[k]), k
    # and training did change the weights (the comparison is not between two initial models)
    wa = _weights(step1)
    assert any(not torch.equal(wa[k], wf[k]) for k in wf if wf[k].is_floating_point())


def test_run_outputs_config_beside_checkpoint_and_logs(resume_runs):
    full = resume_runs[0]
    d = full.out_dir
    for name in ("config.yaml", "checkpoints/config.yaml", "checkpoints/last.ckpt", "weights.safetensors",
                 "weights.config.yaml", "checkpoints/best.safetensors", "tuples_train.txt", "logs/metrics.csv"):
        assert (d / name).is_file(), name
    back = train_config_from_dict(load_config_file(d / "checkpoints" / "config.yaml"))
    assert back.model.ablation == "FMV" and back.data.prior == "learned"
    from monoprior.model import load_weights, read_config

    assert read_config(d / "weights.safetensors").num_depth_planes == 8
    model = load_weights(d / "weights.safetensors")
    assert model.cfg.ablation == "FMV"
    header = (d / "logs" / "metrics.csv").read_text().splitlines()[0]
    assert "train/loss" in header and "val/loss" in header and "val/abs_rel" in header


def test_cli_resume_refuses_silent_config_changes(resume_runs, capsys):
    from monoprior.cli.main import main

    ckpt = resume_runs[1].last_checkpoint
    assert main(["train", "--resume", str(ckpt), "--optim.lr", "5e-3", "--print-config"]) == 2
    assert "optim.lr" in capsys.readouterr().err
    assert main(["train", "--resume", str(ckpt), "--model.num_depth_planes", "16", "--print-config",
                 "--override-checkpoint-config"]) == 2
    assert main(["train", "--resume", str(ckpt), "--optim.lr", "5e-3", "--override-checkpoint-config",
                 "--max-time", "00:01:30", "--print-config"]) == 0
    cap = capsys.readouterr()
    assert "overriding optim.lr" in cap.err and "max_time_s: 90.0" in cap.out and "lr: 0.005" in cap.out


def test_cli_parses_overrides_and_durations(tmp_path, capsys):
    from monoprior.cli.cmd_train import parse_duration
    from monoprior.cli.main import main

    assert parse_duration("90") == 90 and parse_duration("01:02:03") == 3723 and parse_duration("1:00:00:00") == 86400
    with pytest.raises(InputError):
        parse_duration("ten minutes")
    cfgfile = tmp_path / "c.json"
    cfgfile.write_text(json.dumps({"model": {"preset": "lite", "ablation": "F"}, "optim": {"max_steps": 10}}))
    assert main(["train", "--config", str(cfgfile), "--model.num_depth_planes", "32", "--optim.lr=3e-4", "--print-config"]) == 0
    out = capsys.readouterr().out
    import yaml

    d = yaml.safe_load(out)
    assert d["model"]["num_depth_planes"] == 32 and d["optim"]["lr"] == 3e-4 and d["optim"]["max_steps"] == 10
    assert d["model"]["prior_fusion"] is True and d["model"]["multiscale_fusion"] is False
    assert main(["train", "--config", str(tmp_path / "missing.yaml")]) == 2


def test_nonfinite_steps_are_skipped_and_counted(tmp_path, synth_seq):
    """A loss that turns NaN on some steps: those steps leave the weights untouched and are counted."""
    from monoprior.losses import compute_losses
    from monoprior.training.run import fit

    calls = {"n": 0}

    def flaky(outputs, batch, cfg):
        out = compute_losses(outputs, batch, cfg)
        if torch.is_grad_enabled():
            calls["n"] += 1
            if calls["n"] in (2, 3):
                out = dict(out, loss=out["loss"] * float("nan"))
        return out

    cfg = _tiny_cfg(tmp_path / "nan", data={"val_fraction": 0.0}, optim={"max_steps": 4})
    res = fit(cfg, sequences=[synth_seq], val_sequences=[], loss_fn=flaky, quiet=True)
    assert res.nonfinite_steps == 2 and res.global_step == 2 and res.batches_seen == 4
    w = _weights(res.weights)
    assert all(torch.isfinite(v).all() for v in w.values() if v.is_floating_point())


def test_overfits_a_few_synthetic_tuples(tmp_path, synth_seq):
    """A tiny model on 4 synthetic tuples drives the depth loss down by at least 5x (CI, < 2 min)."""
    from monoprior.losses import compute_losses
    from monoprior.model import MPFModel
    from monoprior.training.run import build_datasets, fit, write_tuples

    cfg = _tiny_cfg(tmp_path / "overfit", data={"batch_size": 4, "augment": False, "val_fraction": 0.0},
                    optim={"max_steps": 30, "lr": 1e-3, "milestones": [0.8]},
                    loss={"mv_weight": 0.0, "grad_weight": 0.0, "normal_weight": 0.0, "depth_num_scales": 1},
                    trainer={"checkpoint_every_steps": 0, "val_every_steps": 10**6})
    train, _ = build_datasets(cfg, [synth_seq], [])
    train.tuples = train.tuples[:4]
    write_tuples(train, tmp_path / "tuples.txt")
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, train_tuples_file=str(tmp_path / "tuples.txt")))
    batch = torch.utils.data.default_collate([train[i] for i in range(len(train))])
    torch.manual_seed(0)
    model = MPFModel(cfg.model)

    def depth_loss():
        with torch.no_grad():
            return float(compute_losses(model(batch), batch, cfg.loss)["depth"])

    before = depth_loss()
    res = fit(cfg, sequences=[synth_seq], val_sequences=[], model=model, quiet=True)
    after = depth_loss()
    assert res.train_tuples == 4 and res.global_step == 30
    assert math.isfinite(after) and after * 5 <= before, (before, after)


def test_config_to_dict_is_plain():
    d = train_config_to_dict(TrainConfig())
    json.dumps(d)  # JSON-able: no tuples of dataclasses, no objects
    assert d["model"]["name"] == "lite"


def test_cli_trains_on_generated_synthetic_data(tmp_path, capsys):
    """``monoprior train`` end to end: synthetic sequences generated into data.synthetic_dir (dvmvs
    layout, read back by the reader), a staged run, then a resume that finishes."""
    import yaml

    from monoprior.cli.main import main

    cfg = {"model": dict(TINY_MODEL, ablation="base"),
           "data": {"synthetic_scenes": 1, "synthetic_frames": 40, "synthetic_size": [96, 96], "synthetic_seed": 0,
                    "synthetic_dir": str(tmp_path / "synth"), "batch_size": 2},
           "optim": {"max_steps": 3},
           "trainer": {"out_dir": str(tmp_path / "run"), "val_every_steps": 3, "val_batches": 1,
                       "checkpoint_every_steps": 0, "progress_bar": False}}
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(cfg))
    assert main(["train", "--config", str(tmp_path / "cfg.yaml"), "--trainer.stop_at_step", "1"]) == 0
    out = capsys.readouterr().out
    assert "continue with: monoprior train --resume" in out
    assert list((tmp_path / "synth").rglob("poses.txt"))
    ckpt = tmp_path / "run" / "checkpoints" / "last.ckpt"
    assert main(["train", "--resume", str(ckpt), "--trainer.stop_at_step", "0"]) == 0
    out = capsys.readouterr().out
    assert "finished at step 3" in out


def test_init_weights_starts_a_row_from_another_rows_weights(tmp_path, synth_seq):
    """trainer.init_weights: base weights into a +F run. With lr 0 the trained parameters are the
    file's (shared tensors) and the seeded initialisation (the +F additions); another architecture
    is a one-line InputError naming the file."""
    from monoprior.model import MPFModel, save_weights
    from monoprior.training.run import fit, init_from_weights

    base_cfg = _tiny_cfg(tmp_path / "base", ablation="base").model  # the architecture a run of it builds
    torch.manual_seed(123)
    base = MPFModel(base_cfg)
    save_weights(base, tmp_path / "base.safetensors")
    cfg = _tiny_cfg(tmp_path / "F", ablation="F", data={"prior": "learned", "prior_cache": str(tmp_path / "pc"), "val_fraction": 0.0},
                    optim={"max_steps": 1, "lr": 0.0}, trainer={"init_weights": str(tmp_path / "base.safetensors")})
    res = fit(cfg, sequences=[synth_seq], quiet=True)
    out = _weights(res.weights)
    params = dict(base.named_parameters())
    assert all(torch.equal(out[k], v.detach()) for k, v in params.items())
    fresh = MPFModel(cfg.model)  # what the seeded initialisation of the +F-only tensors is
    scratch = fit(apply_overrides(cfg, [("trainer.init_weights", ""), ("trainer.out_dir", str(tmp_path / "F0"))]),
                  sequences=[synth_seq], quiet=True)
    ref = _weights(scratch.weights)
    added = [k for k, _ in fresh.named_parameters() if k not in params]
    assert added and all(torch.equal(out[k], ref[k]) for k in added)
    # and the check can fail: without init_weights the shared tensors differ from the file's
    assert not all(torch.equal(ref[k], v.detach()) for k, v in params.items())
    other = MPFModel(dataclasses.replace(base_cfg, matching_mlp_hidden=(4, 4)))
    with pytest.raises(InputError, match="base.safetensors.*do not fit"):
        init_from_weights(other, tmp_path / "base.safetensors", quiet=True)


def test_a_runs_config_yaml_repeats_the_training(tmp_path):
    """``monoprior train --config OUT/config.yaml`` (the resolved tree a run writes) trains the same
    weights, tensor for tensor, with only the output folder overridden."""
    import yaml
    from safetensors.torch import load_file

    from monoprior.cli.main import main

    cfg = {"model": dict(TINY_MODEL, ablation="base"),
           "data": {"synthetic_scenes": 1, "synthetic_frames": 24, "synthetic_size": [96, 96], "synthetic_seed": 0,
                    "synthetic_dir": str(tmp_path / "synth"), "batch_size": 2, "prior": "none"},
           "optim": {"max_steps": 2},
           "trainer": {"out_dir": str(tmp_path / "a"), "val_every_steps": 100, "checkpoint_every_steps": 0,
                       "progress_bar": False, "threads": 1, "deterministic": True, "seed": 5}}
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(cfg))
    assert main(["train", "--config", str(tmp_path / "cfg.yaml"), "--quiet"]) == 0
    assert main(["train", "--config", str(tmp_path / "a" / "config.yaml"), "--trainer.out_dir", str(tmp_path / "b"),
                 "--quiet"]) == 0
    a, b = (load_file(str(tmp_path / d / "weights.safetensors")) for d in ("a", "b"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    init = load_file(str(tmp_path / "a" / "weights.safetensors"))
    assert any(init[k].abs().sum() > 0 for k in init)
