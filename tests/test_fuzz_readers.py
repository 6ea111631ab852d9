"""Property-based fuzzing of every posed-sequence reader (hypothesis, bounded).

Each example starts from a small valid sequence of one format (tests/test_fuzz_helpers.py), applies
one to three random mutations (truncation, bit flips, garbage, deleted files/folders, bad tokens in
text files, duplicated/dropped lines, crafted image headers, JSON node replacement...) and checks
the bad-input contract: InputError with one line, or frames that load or are skipped with a
FrameSkippedWarning -- never another exception. Examples per format: FUZZ_EXAMPLES (default 25);
set it higher for a longer local run (``FUZZ_EXAMPLES=2000 pytest tests/test_fuzz_readers.py``).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from test_fuzz_helpers import (BAD_TOKENS, CRAFTED, FORMATS, apply_mutation, build_fixture, check_clean, files_of,
                               fresh_copy, is_text)

EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "25"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=os.environ.get("FUZZ_RANDOM") is None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large], database=None)

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def bases(tmp_path_factory):
    """format -> (fixture root, path to read, options, list of files relative to root, dirs)."""
    out = {}
    for fmt, (_, rel, opts) in FORMATS.items():
        root = tmp_path_factory.mktemp(f"base_{fmt}")
        build_fixture(fmt, root)
        files = [str(p.relative_to(root)) for p in files_of(root)]
        dirs = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_dir())
        out[fmt] = (root, rel, opts, files, dirs)
    return out


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12) | st.sampled_from(["../../etc/passwd", "/etc/passwd", "rgb/0000.color.png", "\x00", "a" * 300]),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=6), children, max_size=4),
    max_leaves=12)


@st.composite
def mutation(draw, files: list[str], dirs: list[str]) -> dict:
    f = draw(st.sampled_from(files))
    text = is_text(Path(f))
    image = Path(f).suffix.lower() in (".png", ".jpg", ".jpeg")
    ops = ["truncate", "flip", "garbage", "empty", "delete", "insert", "replace_dir", "symlink_out"]
    if dirs:
        ops.append("delete_dir")
    if text:
        ops += ["token"] * 4 + ["drop_line", "dup_line", "add_line", "swap_lines"]
    if f.endswith(".json"):
        ops += ["json"] * 6
    if image:
        ops += ["crafted"] * 3
    op = draw(st.sampled_from(ops))
    m: dict = {"op": op, "file": f}
    if op == "truncate":
        m["at"] = draw(st.integers(0, 4096))
    elif op == "flip":
        m["bytes"] = draw(st.lists(st.tuples(st.integers(0, 1 << 16), st.integers(0, 254)), min_size=1, max_size=8))
    elif op == "garbage":
        m["data"] = draw(st.binary(max_size=300)).decode("latin-1")
    elif op == "insert":
        m["at"] = draw(st.integers(0, 1 << 16))
        m["data"] = draw(st.sampled_from(["\xff\xfe\x80\x81", "\x00\x00", "\r", "nan", "#", " 1 2 3"]) | st.binary(max_size=20).map(lambda b: b.decode("latin-1")))
    elif op == "delete_dir":
        m = {"op": op, "dir": draw(st.sampled_from(dirs))}
    elif op == "token":
        m.update(line=draw(st.integers(0, 50)), col=draw(st.integers(0, 20)), value=draw(st.sampled_from(BAD_TOKENS)))
    elif op in ("drop_line", "dup_line"):
        m["line"] = draw(st.integers(0, 50))
    elif op == "add_line":
        m["line"] = draw(st.integers(0, 50))
        m["value"] = draw(st.sampled_from(["1 2 3", "0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0", "nan " * 16, "x", "# c", "1.0 a.png",
                                           "1e9 rgb/none.png", "0 0 1"]))
    elif op == "swap_lines":
        m["line"], m["other"] = draw(st.integers(0, 50)), draw(st.integers(0, 50))
    elif op == "crafted":
        m["kind"] = draw(st.sampled_from(CRAFTED))
    elif op == "json":
        m["node"] = draw(st.integers(0, 400))
        if draw(st.booleans()):
            m["delete"] = True
        else:
            m["value"] = draw(json_values)
    return m


@contextlib.contextmanager
def _mutated(bases, fmt, muts):
    """A fresh copy of ``fmt``'s valid sequence with ``muts`` applied: ``(sequence path, reader options)``."""
    root, rel, opts, _, _ = bases[fmt]
    with tempfile.TemporaryDirectory() as td:
        work = fresh_copy(root, Path(td) / "seq")
        for m in muts:
            apply_mutation(work, m)
        yield work / rel, opts


def _run_case(bases, fmt, muts):
    with _mutated(bases, fmt, muts) as (path, opts):
        return check_clean(path, fmt, **opts)


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_fuzz_reader(bases, fmt):
    """Random mutations of a valid ``fmt`` sequence never escape the bad-input contract."""
    _, _, _, files, dirs = bases[fmt]

    @FUZZ
    @given(st.lists(mutation(files, dirs), min_size=1, max_size=3))
    def inner(muts):
        _run_case(bases, fmt, muts)

    inner()


@pytest.mark.parametrize("fmt", ["dvmvs", "tum", "manifest", "nerfstudio", "colmap"])
def test_fuzz_autodetect(bases, fmt):
    """The same with the layout auto-detected (format=None): detection must not crash either."""
    _, _, _, files, dirs = bases[fmt]

    @settings(FUZZ, max_examples=max(5, EXAMPLES // 3))
    @given(st.lists(mutation(files, dirs), min_size=1, max_size=2))
    def inner(muts):
        with _mutated(bases, fmt, muts) as (path, opts):
            check_clean(path, None, **opts)

    inner()


@pytest.mark.parametrize("fmt", ["dvmvs", "tum", "manifest", "scannet", "redwood"])
def test_fuzz_inspect_cli(bases, fmt):
    """``monoprior inspect --json --check`` on mutated sequences: exit 0 with one JSON object, or exit 2
    with one 'error:' line; never an exception."""
    import io
    import json
    import warnings

    from monoprior.cli.main import main

    _, _, _, files, dirs = bases[fmt]

    @settings(FUZZ, max_examples=max(5, EXAMPLES // 2))
    @given(st.lists(mutation(files, dirs), min_size=1, max_size=2))
    def inner(muts):
        with _mutated(bases, fmt, muts) as (path, opts):
            argv = ["inspect", str(path), "--format", fmt, "--json", "--check", "--pairs", "2"]
            if "fx" in opts:
                argv += ["--K", f"{opts['fx']},{opts['fy']},{opts['cx']},{opts['cy']}"]
            out, err = io.StringIO(), io.StringIO()
            with warnings.catch_warnings(), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                warnings.simplefilter("ignore")
                rc = main(argv)
            if rc == 0:
                info = json.loads(out.getvalue())
                assert info["format"] == fmt and info["frames"] >= 1
            else:
                assert rc == 2 and err.getvalue().startswith("error: ") and err.getvalue().count("\n") == 1, err.getvalue()

    inner()
