"""Bounded resources: decompression bombs are refused before decoding, and a run checks disk space
before it writes anything."""

from __future__ import annotations

import os
import shutil
import warnings
from collections import namedtuple

import numpy as np
import psutil
import pytest
from PIL import ImageFile

from monoprior.io import images
from monoprior.io.errors import InputError
from test_fuzz_helpers import jpeg_with_header, png_with_header
from test_readers_helpers import write_dvmvs

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def no_decode(monkeypatch):
    """Fail if any pixel data is decoded."""
    calls = []

    def load(self, *a, **k):
        calls.append(self.size)
        raise AssertionError(f"pixels of a {self.size} image were decoded")

    monkeypatch.setattr(ImageFile.ImageFile, "load", load)
    return calls


@pytest.mark.parametrize("size", [(100_000, 100_000), (2**31 - 1, 1), (1, 2**31 - 1), (8001, 8000), (65535, 65535)])
def test_png_bomb_refused_before_decoding(tmp_path, no_decode, size):
    p = tmp_path / "bomb.png"
    p.write_bytes(png_with_header(*size))
    assert p.stat().st_size < 200  # tiny on disk, huge in memory
    rss0 = psutil.Process().memory_info().rss
    for fn in (images.read_color, lambda q: images.read_depth(q, 1000.0)):
        with pytest.raises(InputError) as e:
            fn(p)
        assert "\n" not in str(e.value) and ("larger than" in str(e.value) or "too large" in str(e.value))
    assert psutil.Process().memory_info().rss - rss0 < 50 * 2**20
    assert not no_decode


def test_jpeg_bomb_refused_before_decoding(tmp_path, no_decode):
    p = tmp_path / "bomb.jpg"
    p.write_bytes(jpeg_with_header(60000, 60000))
    with pytest.raises(InputError, match="too large"):
        images.read_color(p)
    assert not no_decode


def test_limit_is_max_pixels(tmp_path):
    """Just under the limit decodes (here: fails as truncated, after the size check); just over is
    refused by the size check with the limit in the message."""
    w = int(images.MAX_PIXELS ** 0.5)
    p = tmp_path / "under.png"
    p.write_bytes(png_with_header(w, w))
    with pytest.raises(InputError) as e:
        images.read_color(p)
    assert "pixel limit" not in str(e.value)
    p.write_bytes(png_with_header(w + 1, w + 1))
    with pytest.raises(InputError, match=f"{images.MAX_PIXELS} pixel limit"):
        images.read_color(p)


def test_bomb_in_a_sequence_is_a_skipped_frame(tmp_path):
    root = tmp_path / "seq"
    write_dvmvs(root, n=4)
    (root / "images" / "000002.png").write_bytes(png_with_header(100_000, 100_000))
    from monoprior.io.readers import read_sequence

    seq = read_sequence(root)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        ids = [f.frame_id for f in seq.iter_frames()]
    assert ids == ["000000", "000001", "000003"] and any("too large" in str(x.message) for x in w)


# ------------------------------------------------------------------------------------------------
# disk space


def _disk(free):
    Usage = namedtuple("Usage", "total used free")
    return lambda path: Usage(10 * 2**30, 10 * 2**30 - free, free)


def test_run_refuses_to_start_without_disk_space(tmp_path, monkeypatch):
    root = tmp_path / "seq"
    write_dvmvs(root, n=4)
    out = tmp_path / "out"
    monkeypatch.setattr(shutil, "disk_usage", _disk(5 * 2**20))
    from monoprior.cli.main import main

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(["run", str(root), "--out", str(out), "--no-fuse", "--no-progress", "--device", "cpu"])
    assert rc == 2
    assert not out.exists() or not any(out.rglob("*")), "outputs were written before the disk check"


def test_disk_space_estimate_scales_with_frames(tmp_path, monkeypatch):
    from monoprior.pipeline import check_disk_space

    monkeypatch.setattr(shutil, "disk_usage", _disk(200 * 2**20))
    check_disk_space(tmp_path / "a" / "b", 100, 640, 480, "all")  # ~ 60 MiB + 64: fits
    with pytest.raises(InputError, match="MiB free"):
        check_disk_space(tmp_path / "a" / "b", 10_000, 640, 480, "all")
    monkeypatch.setattr(shutil, "disk_usage", _disk(10 * 2**30))
    check_disk_space(tmp_path, 10_000, 640, 480, "all")


# ------------------------------------------------------------------------------------------------
# atomic writes


def test_atomic_outputs_have_normal_permissions(tmp_path):
    """mkstemp creates 0600 files; outputs must get the usual umask permissions (readable by the group
    that shares a results folder)."""
    from monoprior.io.atomic import write_text_atomic
    from monoprior.io.images import write_depth_png

    mask = os.umask(0o022)
    try:
        write_text_atomic(tmp_path / "a.json", "{}")
        write_depth_png(tmp_path / "d.png", np.ones((2, 2), np.float32))
    finally:
        os.umask(mask)
    for name in ("a.json", "d.png"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o644, name


def test_atomic_write_failure_leaves_no_file(tmp_path):
    from monoprior.io.atomic import atomic_path

    target = tmp_path / "out.png"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("killed")
    assert target.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["out.png"]
