"""System packages some tests need beyond pip: Debian's ``libusb-1.0-0`` (Open3D's wheels link it)
and ``chromium`` (the report's screenshot test). On a machine without them (a user's fresh clone)
those tests skip with a reason that names the package and the command that installs it; ``.ci/run``
installs both, so CI runs everything.

Other test modules call :func:`need_open3d` and :func:`need_chromium` instead of
``pytest.importorskip("open3d")``: pytest >= 9 re-raises an ``ImportError`` that is not
``ModuleNotFoundError`` (a missing ``libusb-1.0.so.0``) instead of skipping.
"""

from __future__ import annotations

import importlib.abc
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
LIBUSB_ERROR = "libusb-1.0.so.0: cannot open shared object file: No such file or directory"


def need_open3d():
    """``open3d``, or a skip that names what is missing and the command that fixes it."""
    from monoprior.io.optional import MissingDependency, import_open3d

    try:
        return import_open3d("this test")
    except MissingDependency as e:
        pytest.skip(str(e))


def need_chromium() -> str:
    """The chromium executable, or a skip naming the package and the command."""
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.skip("chromium is not installed (the report's headless screenshot test needs it): apt-get install chromium")
    return exe


class _BrokenOpen3D(importlib.abc.MetaPathFinder):
    """Makes ``import open3d`` fail as it does without Debian's libusb-1.0-0."""

    def find_spec(self, name, path=None, target=None):
        if name == "open3d" or name.startswith("open3d."):
            raise ImportError(LIBUSB_ERROR)
        return None


def _hide_open3d(monkeypatch, finder):
    for name in [m for m in sys.modules if m == "open3d" or m.startswith("open3d.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setattr(sys, "meta_path", [finder, *sys.meta_path])


def test_open3d_without_libusb_skips_naming_the_package(monkeypatch):
    _hide_open3d(monkeypatch, _BrokenOpen3D())
    with pytest.raises(pytest.skip.Exception) as e:
        need_open3d()
    msg = str(e.value)
    assert "libusb-1.0-0" in msg and msg.endswith("apt-get install libusb-1.0-0"), msg


def test_open3d_not_installed_skips_naming_pip(monkeypatch):
    class Absent(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "open3d":
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)
            return None

    _hide_open3d(monkeypatch, Absent())
    with pytest.raises(pytest.skip.Exception, match="pip install open3d-cpu"):
        need_open3d()


def test_library_error_names_the_fix(monkeypatch):
    """What a user of the library (not the tests) sees: the fusion backend and the mesh renderer say
    which package to install instead of a bare loader error."""
    from monoprior.fusion import make_fuser
    from monoprior.io.optional import MissingDependency
    from monoprior.synthetic import MeshRenderer

    _hide_open3d(monkeypatch, _BrokenOpen3D())
    with pytest.raises(MissingDependency, match="apt-get install libusb-1.0-0"):
        make_fuser("open3d", voxel_size=0.04, max_depth=3.0)
    with pytest.raises(MissingDependency, match="apt-get install libusb-1.0-0"):
        MeshRenderer([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])


def test_chromium_absent_skips_naming_the_package(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(pytest.skip.Exception, match="apt-get install chromium"):
        need_chromium()


def test_no_test_imports_open3d_or_chromium_directly():
    """Every test that needs open3d or chromium goes through the helpers above, so the skip names
    the fix (``importorskip`` does not skip a missing libusb under pytest >= 9)."""
    bad = []
    for p in sorted(TESTS.glob("test_*.py")):
        if p.name == Path(__file__).name:
            continue
        for n, line in enumerate(p.read_text().splitlines(), 1):
            if re.search(r"importorskip\(\s*[\"']open3d|^\s*import open3d|from open3d|which\(\s*[\"']chromium", line):
                bad.append(f"{p.name}:{n}: {line.strip()}")
    assert not bad, "use need_open3d() / need_chromium() from test_system_deps:\n" + "\n".join(bad)


# the tests that need open3d or chromium (node ids; a renamed test fails here instead of vanishing)
NEEDS_SYSTEM = [
    "test_fusion.py::test_open3d_backend_agrees_with_torch",
    "test_fusion.py::test_icl_nuim_fused_gt_depth_predicts_held_out_views",
    "test_synthetic.py::test_mesh_ply_matches_analytic_render",
    "test_synthetic.py::test_mesh_renderer_texture_and_cli_mesh_mode",
    "test_synthetic_replica.py::test_replica_mesh_render_matches_real_depth",
    "test_report.py::test_report_renders_in_headless_chromium",
]


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_fresh_machine_state_skips_with_the_fix(tmp_path):
    """The machine a user meets: ``import open3d`` fails for want of libusb-1.0-0 (a shadowing
    ``open3d`` package raising the loader's error) and no chromium on PATH. The tests that need
    them must skip, each reason naming the package and the install command; none may fail."""
    fake = tmp_path / "site" / "open3d"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text(f"raise ImportError({LIBUSB_ERROR!r})\n")
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(tmp_path / "site"), *(str(Path(q).resolve()) for q in
                                                                    os.environ.get("PYTHONPATH", "").split(os.pathsep) if q)]),
           "PATH": str(Path(sys.executable).parent)}  # the venv's tools only: no chromium
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", *NEEDS_SYSTEM],
                       cwd=TESTS, env=env, capture_output=True, text=True, timeout=280)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-4000:]
    skips = [line for line in out.splitlines() if line.startswith("SKIPPED")]
    # tests whose real data is absent skip for that reason instead; every other one names its fix
    reasons = [s for s in skips if "real data not available" not in s]
    assert reasons, out[-4000:]
    assert all("apt-get install libusb-1.0-0" in s or "apt-get install chromium" in s for s in reasons), "\n".join(skips)
    assert " passed" not in out.splitlines()[-1], out[-2000:]


def test_makefile_names_only_files_that_exist():
    """``make bench`` once named a script that did not exist."""
    repo = TESTS.parent
    text = (repo / "Makefile").read_text()
    named = re.findall(r"(?:benchmarks|scripts|tests)/[\w./-]+\.py", text)
    assert "benchmarks/run_all.py" in named
    missing = [n for n in named if not (repo / n).is_file()]
    assert not missing, missing
