"""Start-up time of the command line: ``monoprior --help``, ``monoprior run --help`` and a whole
``monoprior run`` of a 10-frame synthetic sequence, each in a fresh process (median of --repeats),
optionally beside the same commands of another checkout (``--baseline-src``, e.g. a git worktree of
an older commit), interleaved so that load changes hit both alike. Prints a table and the ratios.

    git worktree add /tmp/mp_old <commit>
    python benchmarks/bench_cli_startup.py --baseline-src /tmp/mp_old/src --repeats 5
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def timed(cmd: list[str], src: Path) -> float:
    env = {**os.environ, "PYTHONPATH": str(src), "OMP_NUM_THREADS": "1"}
    t = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline-src", type=Path, default=None, help="the src/ folder of the checkout to compare with")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    py = [sys.executable, "-m", "monoprior"]
    with tempfile.TemporaryDirectory() as tmp:
        seq = Path(tmp) / "syn"
        subprocess.run([*py, "synth", "--out", str(seq), "--frames", "10", "--size", "160", "120", "--quiet"], check=True,
                       env={**os.environ, "PYTHONPATH": str(REPO / "src")})
        seq = next(seq.iterdir())
        cases = {"monoprior --help": ["--help"], "monoprior run --help": ["run", "--help"],
                 "monoprior run (10 frames, default)": ["run", str(seq), "--out", str(Path(tmp) / "o"), "--threads", "1",
                                                         "--no-progress"]}
        srcs = {"this checkout": REPO / "src", **({"baseline": args.baseline_src} if args.baseline_src else {})}
        times = {(c, s): [] for c in cases for s in srcs}
        for _ in range(args.repeats):
            for c, words in cases.items():
                for s, src in srcs.items():
                    times[(c, s)].append(timed([*py, *words], src))
    cpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    model = next((ln.split(":", 1)[1].strip() for ln in cpu.splitlines() if ln.startswith("Model name")), "?")
    print(f"machine: {model}, {os.cpu_count()} cores; median of {args.repeats} fresh processes, 1 torch thread")
    head = f"| command | {' | '.join(f'{s} (s)' for s in srcs)} |" + (" this / baseline |" if len(srcs) > 1 else "")
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for c in cases:
        med = [statistics.median(times[(c, s)]) for s in srcs]
        row = f"| {c} | " + " | ".join(f"{m:.2f}" for m in med) + " |"
        if len(med) > 1:
            row += f" {med[0] / med[1]:.2f} |"
        print(row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
