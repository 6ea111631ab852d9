"""`monoprior demo`: the built-in sample through the main job with the shipped default weights."""

from __future__ import annotations

import json
import re
import warnings

import pytest

from monoprior.cli import cmd_demo
from monoprior.cli.main import main
from monoprior.evaluation.weights_registry import registered_weights, resolve_run_defaults

# A fresh demo must reproduce the numbers recorded in registry.json (which the README quotes) within
# these tolerances: the same weights and sample, but float rounding differs between CPUs and torch
# builds (AbsRel absolute, delta < 1.25 in percentage points).
ABS_REL_TOL = 0.005
DELTA_TOL = 1.0


def _default_entry():
    """The registry entry of the demo's default MPF weights, or None when none is installed."""
    name = resolve_run_defaults(None, cmd_demo.DEFAULT_PRIOR, None)[0]
    return registered_weights().get(name) if name else None


def _shipped() -> bool:
    return _default_entry() is not None


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    import io
    from contextlib import redirect_stdout

    buf = io.StringIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # untrained-model warnings in a checkout without weights
        with redirect_stdout(buf):
            rc = main(["demo", "--out", str(out), "--no-progress", "--threads", "1"])  # the whole sample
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
    """With the default weights installed the run is trained and uses the learned prior."""
    if not _shipped():
        pytest.skip("default weights not installed in this checkout")
    rc, out, text = demo_run
    run = json.loads((out / "run" / "run.json").read_text())
    assert run["untrained"] is False
    assert str(_default_entry().path) in run["fingerprint"]["weights"]
    assert "learned" in run["fingerprint"]["prior"]
    assert "UNTRAINED" not in text


def test_demo_reproduces_the_recorded_numbers_and_beats_its_prior(demo_run):
    """The demo's depth metrics are those recorded in registry.json (the README quotes them), within
    ABS_REL_TOL / DELTA_TOL, and the model beats its prior alone on both."""
    if not _shipped():
        pytest.skip("default weights not installed in this checkout")
    rec = _default_entry().meta["demo_metrics"]
    _, out, _ = demo_run
    metrics = json.loads((out / "run" / "metrics.json").read_text())
    assert metrics["num_frames"] == rec["num_frames"]
    for who in ("prediction", "prior"):
        m = metrics["depth"][who]
        assert m["abs_rel"] == pytest.approx(rec[f"{who}_abs_rel"], abs=ABS_REL_TOL), who
        assert m["delta_125"] == pytest.approx(rec[f"{who}_delta_125"], abs=DELTA_TOL), who
    pred, prior = metrics["depth"]["prediction"], metrics["depth"]["prior"]
    assert pred["abs_rel"] < prior["abs_rel"] and pred["delta_125"] > prior["delta_125"]


def test_readme_quotes_the_recorded_demo_numbers_and_step_counts():
    """The README's generated weights block (tests/test_readme_results.py keeps it equal to its
    renderer) quotes the registry's demo figures and each card's cumulative steps, and the cards'
    Markdown agrees with the registry's step counts."""
    from pathlib import Path

    from monoprior.evaluation.result_tables import weights_table

    reg = registered_weights()
    if not reg:
        pytest.skip("no weights installed in this checkout")
    block = " ".join(weights_table({}).split())
    rec = _default_entry().meta["demo_metrics"]
    quoted = (f"AbsRel {rec['prediction_abs_rel']:.3f}, δ<1.25 {rec['prediction_delta_125']:.1f} % "
              f"(its prior alone {rec['prior_abs_rel']:.3f}, {rec['prior_delta_125']:.1f} %)")
    assert quoted in block, quoted
    cards = Path(__file__).resolve().parents[1] / "src" / "monoprior" / "weights"
    for name, e in reg.items():
        steps = (e.meta or {}).get("training_steps")
        if steps is None:
            continue
        assert f"| `{name}` | {steps} |" in block, name
        card = (cards / e.meta["card"]).read_text(encoding="utf-8")
        assert f"{steps} optimiser steps in total" in card and f"Trained for {steps} optimiser steps" in card, name


def test_demo_defaults_fall_back_when_not_installed(monkeypatch):
    monkeypatch.setattr("monoprior.evaluation.weights_registry.registered_weights", lambda *a, **k: {})
    with pytest.warns(UserWarning, match="UNTRAINED"):
        w, p, pw = cmd_demo.resolve_defaults(None, cmd_demo.DEFAULT_PRIOR, None)
    assert (w, p, pw) == (None, "learned", None)
    # an explicit path is passed through untouched
    assert cmd_demo.resolve_defaults("x.safetensors", "fastdepth", "/some/fast_depth.tflite") == (
        "x.safetensors", "fastdepth", "/some/fast_depth.tflite")


def test_demo_defaults_are_the_registry_defaults(tmp_path, monkeypatch):
    """The demo resolves its weights exactly as `monoprior run` does: whichever registered MPF entry
    is the default for the learned prior, with the prior weights that entry names."""
    import monoprior.evaluation.weights_registry as wr

    for f in ("other.safetensors", "lp.safetensors"):
        (tmp_path / f).write_bytes(b"x")
    reg = tmp_path / "registry.json"
    reg.write_text(json.dumps({
        "other": {"file": "other.safetensors", "kind": "mpf", "default_for_prior": "learned", "prior_weights": "lp"},
        "lp": {"file": "lp.safetensors", "kind": "prior"}}))
    monkeypatch.setattr(wr, "REGISTRY_FILE", reg)
    assert cmd_demo.resolve_defaults(None, cmd_demo.DEFAULT_PRIOR, None) == (
        "other", "learned", str((tmp_path / "lp.safetensors").resolve()))
    assert cmd_demo.resolve_defaults(None, cmd_demo.DEFAULT_PRIOR, None) == wr.resolve_run_defaults(None, "learned", None)[:3]
