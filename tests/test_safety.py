"""Safe loading: no code runs when loading weights, checkpoints, arrays or configs, and manifest
paths stay inside the data folder.

The hostile files are real: a pickle whose ``__reduce__`` calls ``open(marker, "w")`` (creating a
marker file when unpickled), a ``.npy`` holding a pickled object array, and YAML with a
``!!python/object/apply`` tag doing the same. Every loader must refuse them with InputError (or
an exception before any unpickling) and the marker must never exist.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from monoprior.io.errors import InputError
from test_readers_helpers import write_manifest, write_tum

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "src" / "monoprior"

pytestmark = pytest.mark.timeout(120)


class _Evil:
    """Unpickling this calls ``open(marker, "w")``: a stand-in for arbitrary code."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def evil_checkpoint(path: Path, marker: Path, wrap_state_dict: bool = True) -> Path:
    """A torch.save file (zip + pickle) that runs code when loaded with weights_only=False."""
    payload = {"state_dict": {"w": torch.zeros(2)}, "monoprior_config": {}, "evil": _Evil(marker)}
    torch.save(payload if wrap_state_dict else _Evil(marker), path)
    return path


@pytest.fixture
def marker(tmp_path):
    m = tmp_path / "PWNED"
    yield m
    assert not m.exists(), "loading a hostile file executed code (marker file created)"


def test_the_evil_checkpoint_really_runs_code_when_loaded_unsafely(tmp_path):
    """The probe works: an unsafe load of it does create the marker (so its absence means something)."""
    m = tmp_path / "PWNED"
    p = evil_checkpoint(tmp_path / "evil.ckpt", m)
    torch.load(p, weights_only=False)
    assert m.exists()


# ------------------------------------------------------------------------------------------------
# static audit of the source tree

UNSAFE = [
    (r"\bimport\s+pickle\b|\bfrom\s+pickle\b|\bpickle\.loads?\(|\bcPickle\b|\bdill\b|\bjoblib\.load\b", "pickle"),
    (r"\byaml\.(load|unsafe_load|full_load|load_all|unsafe_load_all)\s*\(", "non-safe YAML load"),
    (r"(?<![\.\w])eval\s*\(", "eval()"),
    (r"(?<![\.\w])exec\s*\(", "exec()"),
    (r"shell\s*=\s*True", "subprocess with shell=True"),
    (r"\bos\.(system|popen)\s*\(", "os.system/popen"),
    (r"allow_pickle\s*=\s*True", "numpy allow_pickle=True"),
    (r"\b(load\w*|fit|validate|test|predict)\(.*weights_only\s*=\s*False", "a load with weights_only=False"),
]


def _sources():
    return sorted(SRC.rglob("*.py"))


def _audit() -> list[str]:
    found = []
    for p in _sources():
        text = p.read_text(encoding="utf-8")
        for lineno, line in enumerate(text.splitlines(), 1):
            code = line.split("#", 1)[0]
            for pat, what in UNSAFE:
                if re.search(pat, code):
                    found.append(f"{p.relative_to(REPO)}:{lineno}: {what}: {line.strip()}")
        # every torch.load call names weights_only=True
        for m in re.finditer(r"torch\.load\(", text):
            depth, end = 0, m.end() - 1
            for end in range(m.end() - 1, len(text)):  # the call up to its balanced closing parenthesis
                depth += {"(": 1, ")": -1}.get(text[end], 0)
                if depth == 0:
                    break
            call = text[m.start(): end + 1]
            if "weights_only=True" not in call:
                found.append(f"{p.relative_to(REPO)}: torch.load without weights_only=True: {call}")
    return found


def test_source_has_no_unsafe_deserialisation_or_shell():
    assert _audit() == []


def test_audit_patterns_catch_what_they_should():
    bad = ["import pickle", "yaml.load(f)", "x = eval(s)", "exec(code)", "subprocess.run(c, shell=True)",
           "os.system('ls')", "np.load(p, allow_pickle=True)", "torch.load(p, weights_only=False)",
           "trainer.fit(m, ckpt_path=p, weights_only=False)"]
    good = ["model.eval()", "yaml.safe_load(t)", "np.load(p, allow_pickle=False)", "self.net.eval()",
            "trainer.save_checkpoint(p, weights_only=False)", "torch.load(p, weights_only=True)"]
    for s in bad:
        assert any(re.search(p, s) for p, _ in UNSAFE), s
    for s in good:
        assert not any(re.search(p, s) for p, _ in UNSAFE), s


# ------------------------------------------------------------------------------------------------
# every loader that accepts weights or checkpoints refuses the hostile pickle


@pytest.mark.parametrize("suffix", [".safetensors", ".ckpt", ".pt"])
def test_model_weights_loader_refuses_pickles(tmp_path, marker, suffix):
    from monoprior.model import load_weights
    from monoprior.model.weights import load_state_into, read_config

    p = evil_checkpoint(tmp_path / f"evil{suffix}", marker)
    for fn in (read_config, load_weights):
        with pytest.raises(InputError) as e:
            fn(p)
        assert "\n" not in str(e.value)
    from monoprior.model import MPFModel, ModelConfig

    tiny = ModelConfig(image_width=64, image_height=64, num_sources=2, num_depth_planes=8, image_encoder="resnet18",
                       matching_stem_channels=8, matching_mlp_hidden=(8, 8), cv_encoder_channels=(8, 8, 8, 8),
                       decoder_channels=(8, 8, 8, 8), confidencer_channels=8)
    with pytest.raises(InputError):
        load_state_into(MPFModel(tiny), p)


def test_weights_resolver_refuses_pickled_checkpoints(tmp_path, marker):
    from monoprior.evaluation.weights_registry import resolve_weights

    p = evil_checkpoint(tmp_path / "evil.pt", marker)
    with pytest.raises(InputError, match="safetensors"):
        resolve_weights(str(p))


@pytest.mark.parametrize("suffix", [".pt", ".pth", ".safetensors"])
def test_encoder_weights_loader_refuses_pickles(tmp_path, marker, suffix):
    from monoprior.model.encoders import build_encoder

    p = evil_checkpoint(tmp_path / f"evil{suffix}", marker)
    with pytest.raises(InputError) as e:
        build_encoder("resnet18", p)
    assert "\n" not in str(e.value)


def test_learned_prior_refuses_pickles(tmp_path, marker):
    from monoprior.priors import get_prior

    p = evil_checkpoint(tmp_path / "evil.safetensors", marker)
    with pytest.raises(InputError):
        get_prior("learned", weights=p)


def test_metric3d_checkpoint_loaded_weights_only(tmp_path, marker, monkeypatch):
    """load_metric3d's checkpoint read refuses the pickle (the hub repo itself is the user's clone)."""
    from monoprior.priors import metric3d

    repo = tmp_path / "Metric3D"
    repo.mkdir()
    (repo / "hubconf.py").write_text("")
    monkeypatch.setattr(torch.hub, "load", lambda *a, **k: torch.nn.Linear(2, 2))
    p = evil_checkpoint(tmp_path / "evil.pth", marker)
    with pytest.raises(InputError, match="cannot read the checkpoint"):
        metric3d.load_metric3d(repo, p)


def test_prior_cache_ignores_pickles(tmp_path, marker):
    from monoprior.priors import PriorCache

    cache = PriorCache(tmp_path / "cache")
    p = cache.path("seq", "000000", "fastdepth", (4, 4))
    p.parent.mkdir(parents=True)
    evil_checkpoint(p, marker)
    with pytest.warns(UserWarning, match="unreadable"):
        assert cache.get("seq", "000000", "fastdepth", (4, 4)) is None


def test_npy_with_pickled_objects_is_refused(tmp_path, marker):
    """Depth (.npy) and precomputed prior arrays are read with allow_pickle=False."""
    from monoprior.io.images import read_depth
    from monoprior.priors.precomputed import _load_map

    p = tmp_path / "d.npy"
    arr = np.empty(1, dtype=object)
    arr[0] = _Evil(marker)
    np.save(p, arr, allow_pickle=True)
    with pytest.raises(InputError):
        read_depth(p, 1000.0)
    with pytest.raises(InputError):
        _load_map(p, 1)


def test_training_checkpoint_config_refuses_pickles(tmp_path):
    from monoprior.training.run import checkpoint_config

    m = tmp_path / "PWNED"
    p = evil_checkpoint(tmp_path / "last.ckpt", m)
    try:
        with pytest.raises(InputError):
            checkpoint_config(p)
    finally:
        created = m.exists()
    assert not created, "monoprior train --resume executed code from the checkpoint"


def test_train_resume_cli_refuses_hostile_checkpoint(tmp_path):
    m = tmp_path / "PWNED"
    p = evil_checkpoint(tmp_path / "last.ckpt", m)
    r = subprocess.run([sys.executable, "-m", "monoprior", "train", "--resume", str(p), "--print-config"],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert not m.exists(), "monoprior train --resume executed code from the checkpoint"
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]


def test_lightning_resume_path_is_weights_only(tmp_path, marker):
    """trainer.fit(ckpt_path=...) reads through lightning's loader, which must not unpickle code."""
    from lightning.fabric.utilities.cloud_io import _load as pl_load

    p = evil_checkpoint(tmp_path / "last.ckpt", marker)
    with pytest.raises(Exception) as e:
        pl_load(str(p), map_location="cpu")
    assert "weights_only" in str(e.value).lower() or "unsupported global" in str(e.value).lower()


# ------------------------------------------------------------------------------------------------
# configs: YAML object tags are refused


def test_yaml_object_tags_are_refused(tmp_path, marker):
    from monoprior.config import parse_value
    from monoprior.training.config import load_config_file

    for tag in (f"!!python/object/apply:builtins.open [{json.dumps(str(marker))}, w]",
                f"!!python/object/new:builtins.open [{json.dumps(str(marker))}, w]"):
        cfg = tmp_path / "evil.yaml"
        cfg.write_text(f"model:\n  preset: {tag}\n")
        with pytest.raises(InputError) as e:
            load_config_file(cfg)
        assert "\n" not in str(e.value)
        parse_value(tag, list)  # command-line values are YAML too: safe_load, never constructed


def test_train_cli_refuses_yaml_object_tag(tmp_path, marker):
    cfg = tmp_path / "evil.yaml"
    cfg.write_text(f"optim: !!python/object/apply:builtins.open [{json.dumps(str(marker))}, w]\n")
    r = subprocess.run([sys.executable, "-m", "monoprior", "train", "--config", str(cfg), "--print-config"],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.startswith("error: "), r.stderr[-2000:]


def test_non_utf8_config_is_input_error(tmp_path):
    from monoprior.training.config import load_config_file

    cfg = tmp_path / "bad.yaml"
    cfg.write_bytes(b"optim:\n  lr: \xff\xfe\n")
    with pytest.raises(InputError):
        load_config_file(cfg)


# ------------------------------------------------------------------------------------------------
# manifest paths are confined to the manifest's folder


def _manifest_with(tmp_path, **frame1):
    p, _ = write_manifest(tmp_path / "data", n=3)
    meta = json.loads(p.read_text())
    meta["frames"][1].update(frame1)
    p.write_text(json.dumps(meta))
    return p


@pytest.mark.parametrize("path", ["../../etc/passwd", "/etc/passwd", "rgb/../../outside.png", "rgb/../../../../../../etc/hostname"])
def test_manifest_path_traversal_refused(tmp_path, path):
    from monoprior.io.readers import read_sequence

    p = _manifest_with(tmp_path, color=path)
    with pytest.raises(InputError, match="leaves the manifest's folder"):
        read_sequence(p)
    p = _manifest_with(tmp_path, color="rgb/0000.color.png", depth=path)
    with pytest.raises(InputError, match="leaves the manifest's folder"):
        read_sequence(p)


def test_manifest_symlink_out_of_root_refused_unless_allowed(tmp_path):
    from monoprior.io.readers import read_sequence

    outside = tmp_path / "outside"
    outside.mkdir()
    p = _manifest_with(tmp_path)
    src = p.parent / "rgb" / "0001.color.png"
    (outside / "img.png").write_bytes(src.read_bytes())
    src.unlink()
    src.symlink_to(outside / "img.png")  # a link inside the folder pointing out of it
    with pytest.raises(InputError, match="leaves the manifest's folder"):
        read_sequence(p)
    (p.parent / "linkdir").symlink_to(outside, target_is_directory=True)
    p2 = _manifest_with(tmp_path, color="linkdir/img.png")
    with pytest.raises(InputError, match="leaves the manifest's folder"):
        read_sequence(p2)
    seq = read_sequence(p2, allow_outside=True)  # the user may allow it explicitly
    assert len(seq) == 3 and seq[1].image.shape == (60, 80, 3)


def test_manifest_symlink_inside_root_is_fine(tmp_path):
    from monoprior.io.readers import read_sequence

    p = _manifest_with(tmp_path)
    (p.parent / "alias").symlink_to(p.parent / "rgb", target_is_directory=True)
    p = _manifest_with(tmp_path, color="alias/0001.color.png")
    assert read_sequence(p).records[1].color_path.name == "0001.color.png"


def test_tum_list_file_paths_cannot_leave_the_sequence(tmp_path):
    """rgb.txt / depth.txt are manifests too: a '../' or absolute entry must not be read."""
    from monoprior.io.readers import read_sequence

    root = tmp_path / "rgbd_dataset_freiburg1_xyz"
    write_tum(root, n=4)
    lines = (root / "rgb.txt").read_text().splitlines()
    t = lines[2].split()[0]
    secret = tmp_path / "secret.png"
    secret.write_bytes((root / lines[3].split()[1]).read_bytes())
    for bad in ("../secret.png", str(secret)):
        lines[2] = f"{t} {bad}"
        (root / "rgb.txt").write_text("\n".join(lines) + "\n")
        with pytest.warns(Warning, match="leaves the sequence folder"):
            seq = read_sequence(root, fx=64.0, fy=62.0, cx=39.5, cy=29.5)
        assert all(secret.name not in str(r.color_path) for r in seq.records)
