"""`monoprior demo`: the built-in sample through the main job with the shipped default weights."""

from __future__ import annotations

import json
import re
import warnings

import pytest

from monoprior.cli import cmd_demo
from monoprior.cli.main import main
from monoprior.evaluation.weights_registry import registered_weights


def _shipped() -> bool:
    reg = registered_weights()
    return cmd_demo.DEFAULT_WEIGHTS in reg and cmd_demo.DEFAULT_PRIOR_WEIGHTS in reg


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    import io
    from contextlib import redirect_stdout

    buf = io.StringIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # untrained-model warnings in a checkout without weights
        with redirect_stdout(buf):
            rc = main(["demo", "--out", str(out), "--max-frames", "14", "--no-progress", "--threads", "1"])
    return rc, out, buf.getvalue()


def test_demo_writes_outputs_and_prints_the_table(demo_run):
    rc, out, text = demo_run
    assert rc == 0
    run = out / "run"
    for name in ("report.html", "mesh.ply", "metrics.json", "frames.json", "run.json"):
        assert (run / name).is_file(), name
    assert (out / "sample" / "synth.json").is_file()
    frames = json.loads((run / "frames.json").read_text())
    predicted = [f["frame_id"] for f in frames["frames"]]
    assert predicted, "the demo predicted no frame"
    assert sorted(p.stem for p in (run / "depth").glob("*.png")) == sorted(predicted)
    # the printed table is the metrics file's numbers
    metrics = json.loads((run / "metrics.json").read_text())
    m = metrics["depth"]["prediction"]
    row = next(line for line in text.splitlines() if line.startswith("| MPF (prediction)"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert float(cells[2]) == pytest.approx(m["abs_rel"], abs=1e-4)
    assert f"report: {run / 'report.html'}" in text
    assert re.search(r"mesh: +" + re.escape(str(run / "mesh.ply")), text)


def test_demo_uses_the_shipped_default(demo_run):
    """With the default weights installed the run is trained and beats a constant-depth guess."""
    if not _shipped():
        pytest.skip("default weights not installed in this checkout")
    rc, out, text = demo_run
    run = json.loads((out / "run" / "run.json").read_text())
    assert run["untrained"] is False
    assert "learned" in run["fingerprint"]["prior"]
    m = json.loads((out / "run" / "metrics.json").read_text())["depth"]["prediction"]
    assert m["abs_rel"] < 0.5  # an untrained model scores about 0.7 on these frames
    assert "UNTRAINED" not in text


def test_demo_default_is_plausible(demo_run):
    """The bar set before training: more than 30 % of the pixels within 25 % of the GT (the shipped
    default measures 67 % on the whole 40-frame sample, where its learned prior alone gives 30 %)."""
    if not _shipped():
        pytest.skip("default weights not installed in this checkout")
    _, out, _ = demo_run
    m = json.loads((out / "run" / "metrics.json").read_text())["depth"]["prediction"]
    assert m["delta_125"] > 30.0


def test_demo_defaults_fall_back_when_not_installed(monkeypatch):
    monkeypatch.setattr("monoprior.evaluation.weights_registry.registered_weights", lambda *a, **k: {})
    with pytest.warns(UserWarning, match="not installed"):
        w, p, pw = cmd_demo.resolve_defaults(cmd_demo.DEFAULT_WEIGHTS, cmd_demo.DEFAULT_PRIOR, cmd_demo.DEFAULT_PRIOR_WEIGHTS)
    assert (w, p, pw) == (None, "learned", None)
    # an explicit path is passed through untouched
    assert cmd_demo.resolve_defaults("x.safetensors", "fastdepth", "/some/fast_depth.tflite") == (
        "x.safetensors", "fastdepth", "/some/fast_depth.tflite")
