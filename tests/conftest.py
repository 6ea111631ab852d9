"""Test set-up: one torch thread (see docs/method.md §9.1), paths to ../shared/data."""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]
SHARED = (REPO / ".." / "shared").resolve()
DATA = SHARED / "data"
MODELS = SHARED / "models"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real data not available: {path}")
    return path


@pytest.fixture(scope="session")
def shared_data() -> Path:
    return _need(DATA)


@pytest.fixture(scope="session")
def icl_dir() -> Path:
    return _need(DATA / "icl_nuim" / "living_room_traj2")


@pytest.fixture(scope="session")
def fastdepth_path() -> Path:
    return _need(MODELS / "fast_depth_224.tflite")


@pytest.fixture(scope="session")
def mobilenet_tflite_path() -> Path:
    return _need(MODELS / "tf2_mobilenet_v2_1.0_224_ptq.tflite")


@pytest.fixture(scope="session")
def sample_dir(tmp_path_factory) -> Path:
    """The built-in synthetic sample sequence, generated once per test session (read-only: a test that
    changes it works on a copy)."""
    from monoprior.synthetic import sample

    d = tmp_path_factory.mktemp("sample")
    sample(d)
    return d


@pytest.fixture(scope="session")
def photo_room(tmp_path_factory, shared_data) -> Path:
    """The built-in sample's room and walk at 320x240 with DTD photo textures on every surface (SIFT
    needs more pixels and more texture than the sample's 160x120 procedural walls), rendered once per
    session for the SfM and pose-refinement tests (read-only)."""
    import dataclasses

    from monoprior.synthetic.generate import make_sequence, sample_config, write_sequence

    dtd = shared_data / "textures_dtd"
    if not dtd.is_dir():
        pytest.skip(f"needs {dtd}")
    base = sample_config()
    cfg = dataclasses.replace(base, width=320, height=240, scene=dataclasses.replace(base.scene, photo_dir=str(dtd), photo_prob=1.0))
    d = tmp_path_factory.mktemp("photo_room")
    write_sequence(make_sequence(0, 0, cfg), d)
    return next(p for p in d.iterdir() if p.is_dir()) if not (d / "images").is_dir() else d
