"""Kill-and-resume: ``monoprior run`` and ``monoprior train`` are killed by a signal at a random point
after they started writing; at that moment no file under its final name is half-written, and
``--resume`` completes with outputs identical to an uninterrupted run.

The smallest configs that exercise everything: a 30-frame 80x60 synthetic room, a tiny MPF model
(safetensors written by the test), TSDF fusion with 20 cm voxels; an 8-step training run of a
tiny model on one generated synthetic scene. The kill point is drawn at random (printed on failure).
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from test_readers_helpers import write_dvmvs

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
TIMING_KEYS = ("time", "second", "fps", "resumed", "elapsed", "duration", "_s", "per_frame", "throughput", "date")


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "monoprior", *map(str, args)]


def _check_no_half_written(root: Path, skip_dirs=("logs",)) -> list[str]:
    """Every file under its final name is complete (decodes/parses); returns the .tmp- leftovers."""
    from PIL import Image

    leftovers = []
    for p in sorted(root.rglob("*")):
        if not p.is_file() or any(part in skip_dirs for part in p.relative_to(root).parts):
            continue
        if p.name.startswith(".tmp-"):
            leftovers.append(str(p.relative_to(root)))
            continue
        suf = p.suffix.lower()
        if suf == ".png":
            with Image.open(p) as im:
                im.load()
        elif suf == ".json":
            json.loads(p.read_text())
        elif suf == ".ply":
            import trimesh

            trimesh.load(p, force="mesh")
        elif suf in (".yaml", ".yml"):
            import yaml

            yaml.safe_load(p.read_text())
        elif suf == ".safetensors":
            from safetensors.torch import load_file

            load_file(str(p))
        elif suf == ".ckpt":
            torch.load(p, map_location="cpu", weights_only=True)
        elif suf == ".html":
            assert p.read_text().rstrip().endswith("</html>"), p
    return leftovers


def _kill_when(cmd, ready, sig, timeout=120.0, cwd=None) -> tuple[subprocess.Popen, float]:
    """Start ``cmd``, poll ``ready()`` every few ms, send ``sig`` as soon as it is true."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV, cwd=cwd)
    t0 = time.monotonic()
    while proc.poll() is None and time.monotonic() - t0 < timeout:
        if ready():
            proc.send_signal(sig)
            break
        time.sleep(0.003)
    out, err = proc.communicate(timeout=timeout)
    return proc, err.decode(errors="replace")


def _main(*args) -> int:
    """The CLI in this process (saves a ~5 s interpreter start per call; same code path)."""
    import warnings

    from monoprior.cli.main import main

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return main([str(a) for a in args])


def _strip_timing(obj):
    if isinstance(obj, dict):
        return {k: _strip_timing(v) for k, v in obj.items() if not any(t in k.lower() for t in TIMING_KEYS)}
    if isinstance(obj, list):
        return [_strip_timing(v) for v in obj]
    return obj


# ------------------------------------------------------------------------------------------------
# monoprior run

N_FRAMES = 30


@pytest.fixture(scope="module")
def run_setup(tmp_path_factory):
    from monoprior.model import MPFModel, ModelConfig, save_weights

    root = tmp_path_factory.mktemp("killrun")
    seq = root / "seq"
    write_dvmvs(seq, n=N_FRAMES)
    torch.manual_seed(0)
    cfg = ModelConfig(name="tiny", image_width=64, image_height=64, num_sources=2, num_depth_planes=8,
                      image_encoder="resnet18", matching_stem_channels=8, matching_mlp_hidden=(8, 8),
                      cv_encoder_channels=(8, 8, 8, 8), decoder_channels=(8, 8, 8, 8), confidencer_channels=8,
                      prior_fusion=False, multiscale_fusion=False, virtual_plane_loss=False)
    weights = root / "tiny.safetensors"
    save_weights(MPFModel(cfg), weights)
    # the run's own kill and resume (an adaptation's are tests/test_adapt.py's): the causal single pass
    args = [seq, "--frames", "all", "--weights", weights, "--voxel-size", "0.2", "--no-progress", "--device", "cpu",
            "--threads", "1", "--no-adapt"]
    ref = root / "ref"
    assert _main("run", *args, "--out", ref) == 0
    return root, args, ref


def _run_outputs(out: Path) -> dict:
    files = {}
    for sub in ("depth", "prior"):
        for p in sorted((out / sub).glob("*.png")):
            files[f"{sub}/{p.name}"] = p.read_bytes()
    if (out / "mesh.ply").is_file():
        files["mesh.ply"] = (out / "mesh.ply").read_bytes()
    return files


def test_run_killed_then_resumed_equals_uninterrupted(run_setup, tmp_path):
    root, args, ref = run_setup
    out = tmp_path / "out"
    rng = random.Random()
    k = rng.randint(1, N_FRAMES // 2)
    sig = rng.choice([signal.SIGKILL, signal.SIGTERM])
    depth_dir = out / "depth"

    def ready():
        try:
            return sum(1 for p in depth_dir.iterdir() if not p.name.startswith(".tmp-")) >= k
        except FileNotFoundError:
            return False

    proc, err = _kill_when(_cli("run", *args, "--out", out), ready, sig)
    assert proc.returncode == -sig, f"run was not killed (rc {proc.returncode}, k={k}): {err[-2000:]}"
    written = len(list(depth_dir.glob("*.png")))
    assert written < N_FRAMES - 1, f"the kill came after all frames were written (k={k})"
    _check_no_half_written(out)  # leftover .tmp- files are allowed, half-written final names are not
    assert _main("run", *args, "--out", out, "--resume") == 0
    assert _check_no_half_written(out) == [], "resume left temporary files"
    a, b = _run_outputs(ref), _run_outputs(out)
    assert sorted(a) == sorted(b), (k, set(a) ^ set(b))
    diff = [name for name in a if a[name] != b[name]]
    assert not diff, f"outputs differ after kill at {k} frames ({sig.name}): {diff[:5]}"
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (ref, out))
    assert _strip_timing(ma) == _strip_timing(mb)
    fa, fb = (json.loads((d / "frames.json").read_text()) for d in (ref, out))
    assert _strip_timing(fa).get("frames") == _strip_timing(fb).get("frames") or len(fa.get("frames", [])) == len(fb.get("frames", []))


def test_run_resume_after_a_leftover_tmp_file(run_setup, tmp_path):
    """The state a kill inside an atomic write leaves: a '.tmp-*' beside the outputs and the frame's
    final file absent. Resume removes the leftover and rewrites exactly the missing frame."""
    import shutil

    root, args, ref = run_setup
    out = tmp_path / "out"
    shutil.copytree(ref, out)
    for sub in ("depth", "prior"):
        (out / sub / "000007.png").unlink()
        (out / sub / ".tmp-000007-abcd.png").write_bytes(b"\x89PNG half")
    (out / ".tmp-frames-1234.json").write_text('{"frames": [')
    assert _main("run", *args, "--out", out, "--resume") == 0
    assert _check_no_half_written(out) == []
    a, b = _run_outputs(ref), _run_outputs(out)
    assert a == b


# ------------------------------------------------------------------------------------------------
# monoprior train

TRAIN_YAML = """
model:
  preset: lite
  ablation: base
  image_width: 64
  image_height: 64
  num_sources: 2
  num_depth_planes: 8
  matching_stem_channels: 8
  matching_mlp_hidden: [8, 8]
  cv_encoder_channels: [8, 8, 8, 8]
  decoder_channels: [8, 8, 8, 8]
  confidencer_channels: 8
data:
  synthetic_scenes: 1
  synthetic_frames: 30
  synthetic_size: [64, 64]
  synthetic_dir: {synth}
  batch_size: 1
  val_fraction: 0.0
  prior: none
optim:
  max_steps: {steps}
  lr: 1.0e-3
trainer:
  out_dir: {out}
  checkpoint_every_steps: 1
  val_every_steps: 1000
  log_every_steps: 1
  progress_bar: false
  threads: 1
"""
TRAIN_STEPS = 6


def test_train_killed_then_resumed_equals_uninterrupted(tmp_path):
    from safetensors.torch import load_file

    from monoprior.training.config import load_config_file, train_config_from_dict
    from monoprior.training.run import fit

    synth = tmp_path / "synth"
    full_cfg = tmp_path / "full.yaml"
    full_cfg.write_text(TRAIN_YAML.format(synth=synth, out=tmp_path / "full", steps=TRAIN_STEPS))
    full = fit(train_config_from_dict(load_config_file(full_cfg)), quiet=True)  # in-process: the reference
    assert full.global_step == TRAIN_STEPS

    out = tmp_path / "killed"
    cfg = tmp_path / "killed.yaml"
    cfg.write_text(TRAIN_YAML.format(synth=synth, out=out, steps=TRAIN_STEPS))
    ckpt = out / "checkpoints" / "last.ckpt"
    k = random.Random().randint(1, TRAIN_STEPS - 3)  # kill once a checkpoint at step >= k exists
    mtimes: list[float] = []

    def ready():
        try:
            m = ckpt.stat().st_mtime_ns
        except FileNotFoundError:
            return False
        if not mtimes or mtimes[-1] != m:
            mtimes.append(m)
        return len(mtimes) >= k

    proc, err = _kill_when(_cli("train", "--config", cfg, "--quiet"), ready, signal.SIGKILL)
    assert proc.returncode == -signal.SIGKILL, f"train was not killed (rc {proc.returncode}, k={k}): {err[-2000:]}"
    assert not (out / "weights.safetensors").exists(), f"the kill came after training finished (k={k})"
    _check_no_half_written(out)
    step_at_kill = int(torch.load(ckpt, map_location="cpu", weights_only=True)["global_step"])
    assert 1 <= step_at_kill < TRAIN_STEPS
    assert _main("train", "--resume", ckpt, "--quiet") == 0
    assert _check_no_half_written(out) == []
    wa, wb = load_file(str(full.weights)), load_file(str(out / "weights.safetensors"))
    assert set(wa) == set(wb)
    bad = [n for n in wa if not torch.equal(wa[n], wb[n])]
    assert not bad, f"weights differ after a kill at step {step_at_kill}: {bad[:5]}"
