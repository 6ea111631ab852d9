#!/usr/bin/env python
"""Rewrite README.md's generated tables (between ``<!-- results:NAME -->`` markers) from the result
files under results/ (monoprior.evaluation.result_tables). Run by a maintainer after a benchmark's
``--save``, ``scripts/campaign.py --tables`` or ``scripts/mesh_val.py`` wrote a result file;
``--check`` only says whether README.md is up to date (exit status 1 if not)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from monoprior.evaluation.result_tables import render_blocks
from monoprior.evaluation.results import load_results

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="do not write; exit 1 when README.md differs")
    ap.add_argument("--readme", default=str(REPO / "README.md"))
    ap.add_argument("--results", default=str(REPO / "results"))
    args = ap.parse_args(argv)
    readme = Path(args.readme)
    text = readme.read_text(encoding="utf-8")
    new = render_blocks(text, load_results(args.results))
    if args.check:
        print("README.md is up to date" if new == text else "README.md differs from results/: run python scripts/update_readme.py")
        return 0 if new == text else 1
    if new != text:
        from monoprior.io.atomic import write_text_atomic

        write_text_atomic(readme, new)
    print(f"{readme}: {'rewritten' if new != text else 'unchanged'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
