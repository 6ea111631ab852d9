"""The training campaign's bookkeeping (scripts/campaign.py): candidates are exported only when their
validation score improves, the card keeps the cumulative steps and the history, and a continuation
chain starts from the committed file's recorded steps. Also: a training run starts from ImageNet
encoders when asked."""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))

TFLITE = REPO / ".." / "shared" / "models" / "tf2_mobilenet_v2_1.0_224_ptq.tflite"


def _results(abs_rel: float) -> dict:
    m = {"abs_rel": abs_rel, "abs_diff": abs_rel, "delta_125": 50.0, "sq_rel": 0.1, "delta_105": 10.0}
    return {s: {"prediction": dict(m), "prior": dict(m, abs_rel=0.5), "frames": 3} for s in ("tum_val", "icl_val")}


def _split(train: list[str]):
    from monoprior.io.datasplit import DataSplit, EvaluationSplit, PriorSplit

    return DataSplit(image_size=(256, 192), train=train, val=[], prior=PriorSplit("fastdepth", "", ""),
                     evaluation=EvaluationSplit(sets={}))


@pytest.fixture
def campaign(tmp_path, monkeypatch):
    import campaign as c

    monkeypatch.setattr(c, "WEIGHTS_DIR", tmp_path / "weights")
    monkeypatch.setattr(c, "RUNS", tmp_path / "runs")
    (tmp_path / "weights").mkdir()
    return c


def _weights(tmp_path, name: str, fill: float) -> Path:
    from monoprior.model import MPFModel, ModelConfig, save_weights

    cfg = ModelConfig(name="tiny", image_width=64, image_height=64, num_sources=2, num_depth_planes=4,
                      image_encoder="resnet18", matching_stem_channels=8, matching_mlp_hidden=(4,),
                      cv_encoder_channels=(4, 4, 4, 4), decoder_channels=(4, 4, 4, 4), confidencer_channels=4)
    m = MPFModel(cfg)
    with torch.no_grad():
        m.depth_decoder.heads[0].bias.fill_(fill)  # distinct files
    p = tmp_path / f"{name}.safetensors"
    save_weights(m, p)
    return p


def test_score_is_the_mean_abs_rel_over_the_sources_present():
    import campaign as c

    r = _results(0.2)
    r["icl_val"]["prediction"]["abs_rel"] = 0.4
    assert c.score(r) == pytest.approx(0.3)
    assert c.score({}) is None


def test_export_only_when_validation_improves(campaign, tmp_path):
    c = campaign
    split = _split(["a", "b"])
    stages = [{"stage": "shared", "steps": 100}, {"stage": "F", "steps": 50}]
    a = _weights(tmp_path, "a", 0.1)
    assert c.export(a, "fastdepth", "F", _results(0.30), stages, split)
    dst = c.WEIGHTS_DIR / "mpf-lite-fastdepth.safetensors"
    card = json.loads((c.WEIGHTS_DIR / "mpf-lite-fastdepth.card.json").read_text())
    assert card["cumulative_steps"] == 150 and card["best_score"] == pytest.approx(0.30)
    assert (c.WEIGHTS_DIR / "mpf-lite-fastdepth.md").is_file()
    first = dst.read_bytes()
    # a worse candidate is recorded in the history but not shipped
    b = _weights(tmp_path, "b", 0.2)
    assert not c.export(b, "fastdepth", "F", _results(0.35), stages + [{"stage": "c1", "steps": 40}], split)
    assert dst.read_bytes() == first
    card = json.loads((c.WEIGHTS_DIR / "mpf-lite-fastdepth.card.json").read_text())
    assert card["cumulative_steps"] == 150 and [h["exported"] for h in card["validation"]] == [True, False]
    # a better one is
    assert c.export(b, "fastdepth", "F", _results(0.25), stages + [{"stage": "c1", "steps": 40}], split)
    card = json.loads((c.WEIGHTS_DIR / "mpf-lite-fastdepth.card.json").read_text())
    assert card["cumulative_steps"] == 190 and card["best_score"] == pytest.approx(0.25)
    assert dst.read_bytes() != first
    from safetensors import safe_open

    with safe_open(str(dst), framework="pt") as f:
        assert all(f.get_tensor(k).dtype == torch.float16 for k in f.keys() if f.get_tensor(k).is_floating_point())
    reg = json.loads((c.WEIGHTS_DIR / "registry.json").read_text())
    assert reg["mpf-lite-fastdepth"]["sha256"] == card["sha256"]


def test_a_chain_continues_from_the_committed_card(campaign, tmp_path):
    c = campaign
    runs = tmp_path / "runs"
    runs.mkdir()
    assert c.read_chain("fastdepth", runs) is None
    a = _weights(tmp_path, "a", 0.1)
    c.export(a, "fastdepth", "FMV", _results(0.3), [{"stage": "shared", "steps": 1200}], _split([]))
    chain = c.read_chain("fastdepth", runs)
    assert chain["cumulative_steps"] == 1200 and chain["row"] == "FMV"
    job = c.chain_job("fastdepth", runs, 400)
    cfg, out, ov = job
    assert out.name == "continue_fastdepth_001200"
    assert dict(ov)["trainer.seed"] == "1200" and dict(ov)["model.ablation"] == "FMV"


@pytest.mark.skipif(not TFLITE.is_file(), reason="needs ../shared/models/tf2_mobilenet_v2_1.0_224_ptq.tflite")
def test_a_run_starts_from_imagenet_encoders_when_asked():
    from monoprior.model import get_config
    from monoprior.model.encoders import MobileNetV2Encoder, load_mobilenet_v2_tflite
    from monoprior.training.config import TrainConfig
    from monoprior.training.run import build_initial_model

    cfg = TrainConfig(model=replace(get_config("lite"), image_width=64, image_height=64))
    cfg.trainer.encoder_weights = str(TFLITE)
    m = build_initial_model(cfg, quiet=True)
    ref = load_mobilenet_v2_tflite(MobileNetV2Encoder(fold_bn=True, tf_padding=True), TFLITE)
    assert torch.equal(m.encoder.features[5].conv[0][0].weight, ref.features[5].conv[0][0].weight)
    assert torch.equal(m.matching_encoder.mobilenet.features[2].conv[0][0].weight, ref.features[2].conv[0][0].weight)
    cfg.trainer.encoder_weights = ""
    scratch = build_initial_model(cfg, quiet=True)
    assert not torch.equal(scratch.encoder.features[5].conv[0][0].weight, ref.features[5].conv[0][0].weight)


def test_heartbeat_counts_a_killed_session(tmp_path):
    """A session killed before it writes train_summary.json still counts in the run's wall time:
    the heartbeat file keeps it, and the next session adds its own."""
    import campaign as c

    b = c.Heartbeat(tmp_path, every_s=0.05)
    import time

    time.sleep(0.3)
    # "killed": the thread stops writing without stop(); the file holds the time up to its last beat
    b._stop.set()
    b._thread.join()
    first = json.loads((tmp_path / "heartbeat.json").read_text())["sessions"]
    assert len(first) == 1 and 0.1 <= first[0]["seconds"] <= 1.0
    b2 = c.Heartbeat(tmp_path, every_s=0.05)
    time.sleep(0.1)
    total = b2.stop()
    sessions = json.loads((tmp_path / "heartbeat.json").read_text())["sessions"]
    assert len(sessions) == 2 and total == pytest.approx(sum(x["seconds"] for x in sessions))
    assert total >= first[0]["seconds"] + 0.1 - 1e-6
    assert c.spent_seconds(tmp_path) == pytest.approx(total)


def test_base_row_and_shared_stage_train_with_simplerecon_losses():
    """The Table 6 base row is SimpleRecon: it and the shared stage every row starts from train with
    SimpleRecon's objective; the +F rows with MPF's (Sobel normal loss; +V adds the virtual plane)."""
    from monoprior.losses.total import LossConfig
    from monoprior.training.config import load_config_file, train_config_from_dict

    def loss(name):
        return train_config_from_dict(load_config_file(REPO / "configs" / "campaign" / f"{name}.yaml")).loss

    assert loss("shared") == LossConfig.simplerecon() and loss("base") == LossConfig.simplerecon()
    for row, vp in (("F", False), ("FM", False), ("FMV", True)):
        lc = loss(row)
        assert lc.normal_weight == 1.0 and lc.sr_normal_weight == 0.0 and lc.virtual_plane is vp, row
        assert lc.mv_sample_at == "gt"


def test_kept_stages_restore_as_finished_runs(campaign, tmp_path, monkeypatch):
    """A finished stage kept (fp16) in weights/campaign/ comes back on a fresh machine as a finished run
    folder, so the campaign continues from it; a stage not finished is not kept."""
    from monoprior.model import load_weights

    c = campaign
    monkeypatch.setattr(c, "KEPT", tmp_path / "kept")
    runs = tmp_path / "runs"
    (runs / "shared").mkdir(parents=True)
    _weights(tmp_path, "w", 0.3).rename(runs / "shared" / "weights.safetensors")
    (runs / "shared" / "train_summary.json").write_text(json.dumps({"global_step": 710, "finished": True, "batch_size": 4}))
    (runs / "base").mkdir()
    (runs / "base" / "train_summary.json").write_text(json.dumps({"global_step": 10, "finished": False}))
    assert c.keep_stages(runs) == ["shared"]
    fresh = tmp_path / "fresh"
    assert c.restore_stages(fresh) == ["shared"] and c.finished(fresh / "shared")
    assert c.summary(fresh / "shared")["global_step"] == 710
    a = load_weights(runs / "shared" / "weights.safetensors").state_dict()
    b = load_weights(fresh / "shared" / "weights.safetensors").state_dict()
    assert all(torch.allclose(a[k].float(), b[k].float(), rtol=1e-3, atol=1e-4) for k in a)
    assert c.restore_stages(fresh) == []  # already there
