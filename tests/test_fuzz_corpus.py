"""Replay the bad-input corpus (tests/fuzz_corpus/cases.json): one case per bad-input class, each
with its expected outcome, plus a sample through the CLI (``monoprior inspect``: exit 2, one
``error:`` line, no traceback)."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import pytest

from test_fuzz_helpers import CORPUS, FORMATS, apply_mutation, build_fixture, check_clean, fresh_copy

CASES = json.loads((CORPUS / "cases.json").read_text())["cases"]
pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def bases(tmp_path_factory):
    out = {}
    for fmt in sorted({c["format"] for c in CASES}):
        root = tmp_path_factory.mktemp(f"corpus_{fmt}")
        build_fixture(fmt, root)
        out[fmt] = root
    return out


def _prepare(bases, case, dst: Path) -> Path:
    fmt = case["format"]
    work = fresh_copy(bases[fmt], dst)
    for m in case["mutations"]:
        apply_mutation(work, m)
    return work / FORMATS[fmt][1]


def test_corpus_is_well_formed():
    assert len({c["class"] for c in CASES}) == len(CASES) >= 60
    for c in CASES:
        assert c["format"] in FORMATS and c["expect"] in ("error", "skip", "ok", "ok_or_skip", "error_or_skip")
        for m in c["mutations"]:
            if m["op"] == "copy_corpus":
                assert (CORPUS / "files" / m["src"]).is_file()
    assert all((CORPUS / "files").iterdir())


@pytest.mark.parametrize("case", CASES, ids=[c["id"] for c in CASES])
def test_corpus_case(bases, tmp_path, case):
    path = _prepare(bases, case, tmp_path / "seq")
    fmt = case["format"]
    out = check_clean(path, fmt, **FORMATS[fmt][2])
    kind = {"error": "error"}.get(out.kind, "skip" if out.skipped else "ok")
    assert kind in case["expect"].split("_or_"), (case["id"], out)
    if case.get("match"):
        text = out.message if kind == "error" else ""
        if kind == "skip":
            from monoprior.io.readers import read_sequence

            with warnings.catch_warnings(record=True) as w:
                warnings.simplefilter("always")
                seq = read_sequence(path, format=fmt, **FORMATS[fmt][2])
                list(seq.iter_frames())
            text = " ".join(str(x.message) for x in w) + " ".join(r for _, r in seq.skipped)
        assert case["match"] in text, (case["id"], text[:500])


def _inspect_args(case, path):
    fmt = case["format"]
    args = ["inspect", str(path), "--format", fmt]
    o = FORMATS[fmt][2]
    if "fx" in o:
        args += ["--K", f"{o['fx']},{o['fy']},{o['cx']},{o['cy']}"]
    if "scale" in o:
        args += ["--scale", str(o["scale"])]
    return args


@pytest.mark.parametrize("case", [c for c in CASES if c["expect"] == "error"], ids=lambda c: c["id"])
def test_corpus_errors_through_cli(bases, tmp_path, capsys, case):
    """In-process CLI: every 'error' case exits 2 with one 'error: ...' line."""
    from monoprior.cli.main import main

    path = _prepare(bases, case, tmp_path / "seq")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(_inspect_args(case, path))
    err = capsys.readouterr().err
    assert rc == 2, (case["id"], err)
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err


SUBPROCESS_SAMPLE = ["png-huge-header-first", "manifest-deep-json", "redwood-nan-header", "pose-text", "overlong-file-name"]


def test_corpus_sample_through_cli_subprocess(bases):
    """A real process per sampled case: rc 2 (or 0 for a skipped frame), never a traceback."""
    by_id = {c["id"]: c for c in CASES}
    script = ("import sys, warnings; from monoprior.cli.main import main\n"
              "rcs = []\n"
              "for a in sys.argv[1:]:\n"
              "    rcs.append(main(a.split('\\x1f')))\n"
              "print('RCS', *rcs)\n")
    with tempfile.TemporaryDirectory() as td:
        argv = []
        for k, cid in enumerate(SUBPROCESS_SAMPLE):
            path = _prepare(bases, by_id[cid], Path(td) / f"s{k}")
            argv.append("\x1f".join(_inspect_args(by_id[cid], path)))
        r = subprocess.run([sys.executable, "-c", script, *argv], capture_output=True, text=True, timeout=60)
        assert "Traceback" not in r.stderr, r.stderr[-3000:]
        rcs = r.stdout.split("RCS")[-1].split()
        expect = ["2" if by_id[c]["expect"] == "error" else None for c in SUBPROCESS_SAMPLE]
        assert all(e is None or e == got for e, got in zip(expect, rcs)) and len(rcs) == len(expect), (rcs, r.stderr)
        errs = [l for l in r.stderr.splitlines() if l.startswith("error: ")]
        assert len(errs) == rcs.count("2")
    # and one genuine `monoprior inspect` process (console entry point)
    with tempfile.TemporaryDirectory() as td:
        case = by_id["png-huge-header-first"]
        path = _prepare(bases, case, Path(td) / "seq")
        r = subprocess.run([sys.executable, "-m", "monoprior", *_inspect_args(case, path)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.startswith("error: ") and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_run_survives_bad_frames(tmp_path):
    """``monoprior run`` over a sequence with a truncated colour PNG, an 8-bit depth PNG and a
    100000x100000-header PNG: exit 0, the bad colour frames skipped and recorded in frames.json, the
    frame with unreadable GT depth still predicted (not evaluated), every other frame written."""
    import torch

    from monoprior.cli.main import main
    from monoprior.model import MPFModel, ModelConfig, save_weights
    from test_fuzz_helpers import _crafted, png_with_header
    from test_readers_helpers import write_dvmvs

    seq = tmp_path / "seq"
    write_dvmvs(seq, n=10)
    b = (seq / "images" / "000004.png").read_bytes()
    (seq / "images" / "000004.png").write_bytes(b[: len(b) // 2])
    (seq / "depth" / "000006.png").write_bytes(_crafted("png_gray8"))
    (seq / "images" / "000008.png").write_bytes(png_with_header(100_000, 100_000))
    torch.manual_seed(0)
    cfg = ModelConfig(name="tiny", image_width=64, image_height=64, num_sources=2, num_depth_planes=8,
                      image_encoder="resnet18", matching_stem_channels=8, matching_mlp_hidden=(8, 8),
                      cv_encoder_channels=(8, 8, 8, 8), decoder_channels=(8, 8, 8, 8), confidencer_channels=8,
                      prior_fusion=False, multiscale_fusion=False, virtual_plane_loss=False)
    save_weights(MPFModel(cfg), tmp_path / "w.safetensors")
    out = tmp_path / "out"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(["run", str(seq), "--out", str(out), "--weights", str(tmp_path / "w.safetensors"), "--frames", "all",
                   "--voxel-size", "0.2", "--no-progress", "--device", "cpu"])
    assert rc == 0
    written = sorted(p.stem for p in (out / "depth").glob("*.png"))
    assert written == ["000001", "000002", "000003", "000005", "000006", "000007", "000009"]
    doc = json.loads((out / "frames.json").read_text())
    assert doc["complete"] and sorted(s["frame_id"] for s in doc["skipped"]) == ["000004", "000008"]
