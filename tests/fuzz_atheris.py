#!/usr/bin/env python
"""Coverage-guided fuzzing of the posed-sequence readers with atheris (optional, not part of CI).

The hypothesis tests (tests/test_fuzz_readers.py) run bounded in CI; this script runs open-ended,
guided by coverage of ``monoprior.io``. Each input picks one file of a small valid sequence of the
chosen format (tests/test_fuzz_helpers.py), rewrites it from the fuzzer's bytes (replace, splice,
overwrite in place, or UTF-8 text), reads the sequence and every frame, and checks the bad-input
contract: InputError (one line) or frames that load or are skipped with FrameSkippedWarning. Any
other exception is reported by atheris as a crash, with the input saved as ``crash-<sha1>``; replay
it with ``python tests/fuzz_atheris.py --format F crash-...``, minimise it and add the case to
tests/fuzz_corpus/cases.json.

Install: ``.venv/bin/pip install atheris`` (a binary wheel exists for CPython 3.11 on x86-64 Linux).

Usage::

    python tests/fuzz_atheris.py --format dvmvs -atheris_runs=20000
    python tests/fuzz_atheris.py --format manifest -max_total_time=600 corpus_dir/
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))  # run as a script: the tests folder holds its helpers
os.environ.setdefault("OMP_NUM_THREADS", "1")


def main() -> None:
    try:
        import atheris
    except ImportError:
        sys.exit("atheris is not installed: .venv/bin/pip install atheris")

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--format", default="dvmvs", help="reader format to fuzz (default dvmvs)")
    ap.add_argument("--frames", type=int, default=3, help="frames in the base sequence (default 3)")
    args, rest = ap.parse_known_args()

    with atheris.instrument_imports(include=["monoprior"]):
        import monoprior.io.images  # noqa: F401
        import monoprior.io.readers  # noqa: F401
    from test_fuzz_helpers import FORMATS, build_fixture, check_clean, files_of

    if args.format not in FORMATS:
        sys.exit(f"unknown format {args.format!r}; one of {', '.join(FORMATS)}")
    _, rel, opts = FORMATS[args.format]
    work = Path(tempfile.mkdtemp(prefix="monoprior-atheris-"))
    base, seq = work / "base", work / "seq"
    build_fixture(args.format, base, args.frames)
    shutil.copytree(base, seq)
    files = [p.relative_to(base) for p in files_of(base)]
    originals = {f: (base / f).read_bytes() for f in files}

    def one_input(data: bytes) -> None:
        fdp = atheris.FuzzedDataProvider(data)
        f = files[fdp.ConsumeIntInRange(0, len(files) - 1)]
        orig = originals[f]
        mode = fdp.ConsumeIntInRange(0, 3)
        if mode == 0:  # replace
            new = fdp.ConsumeBytes(fdp.remaining_bytes())
        elif mode == 1:  # splice: a prefix of the original, then fuzz bytes
            new = orig[: fdp.ConsumeIntInRange(0, len(orig))] + fdp.ConsumeBytes(fdp.remaining_bytes())
        elif mode == 2:  # overwrite in place
            at = fdp.ConsumeIntInRange(0, max(0, len(orig) - 1))
            patch = fdp.ConsumeBytes(min(64, fdp.remaining_bytes()))
            new = orig[:at] + patch + orig[at + len(patch):]
        else:  # text
            new = fdp.ConsumeUnicodeNoSurrogates(fdp.remaining_bytes()).encode("utf-8")
        target = seq / f
        target.write_bytes(new)
        try:
            check_clean(seq / rel, args.format, **opts)
        finally:
            target.write_bytes(orig)

    atheris.Setup([sys.argv[0], *rest], one_input)
    try:
        atheris.Fuzz()
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
