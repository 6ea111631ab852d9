"""The test-time flip average's cost (``monoprior run --flip``): seconds per keyframe of the estimator
with and without it, interleaved on one sequence.

Usage: ``python benchmarks/bench_flip.py [--sequence PATH] [--max-frames 60] [--model hybrid] [--threads 1]
[--repeats 3] [--save [DIR]]``. Default sequence: the built-in synthetic sample (rendered to a temporary
folder, not counted). Each repeat runs ``monoprior run`` (the shipped default weights, no adaptation, no
view averaging, no mesh) once without and once with ``--flip``, alternating, so that both see the same
load; the table gives the median per keyframe of the estimator's own time (``frames.json`` timings:
``model``, and ``model.flip``, the mirrored pass within it) and of the whole run's wall time, and the
ratio with / without.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from _save import add_save_option, add_sequence_options, save_benchmark, sequence_or_sample


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_sequence_options(ap)
    ap.add_argument("--model", default="hybrid", choices=("hybrid", "mpf"))
    ap.add_argument("--repeats", type=int, default=3)
    add_save_option(ap, "bench_flip")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import json
    import statistics
    import warnings

    import torch

    torch.set_num_threads(args.threads)
    from monoprior.pipeline import RunConfig, run_job

    tmp = tempfile.TemporaryDirectory(prefix="bench-flip-")
    seq = sequence_or_sample(args.sequence, tmp.name)
    runs = {False: [], True: []}
    for r in range(args.repeats):
        for flip in (False, True):
            out = Path(tmp.name) / f"r{r}-{flip}"
            t = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                s = run_job(RunConfig.from_options(seq, str(out), model=args.model, flip=flip, view_window=0, fuse=False,
                                                   max_frames=args.max_frames, threads=args.threads, progress=False))
            wall = time.perf_counter() - t
            ents = json.loads((out / "frames.json").read_text())["frames"]
            n = max(1, s.frames_predicted)
            runs[flip].append({"model": statistics.median(e["timings"]["model"] for e in ents),
                               "mirrored": statistics.median(e["timings"].get("model.flip", 0.0) for e in ents),
                               "wall": wall / n, "keyframes": n})
    med = {f: {k: statistics.median(x[k] for x in v) for k in v[0]} for f, v in runs.items()}
    print(f"| `--model {args.model}` | keyframes | estimator s/keyframe | of which the mirrored pass | run wall s/keyframe |")
    print("|---|---|---|---|---|")
    for f in (False, True):
        m = med[f]
        print(f"| {'--flip' if f else 'without'} | {m['keyframes']:.0f} | {m['model']:.3f} | {m['mirrored']:.3f} | {m['wall']:.3f} |")
    ratio = med[True]["model"] / med[False]["model"]
    print(f"\nwith / without: estimator {ratio:.2f}x, run {med[True]['wall'] / med[False]['wall']:.2f}x "
          f"({args.repeats} interleaved repeats, {args.threads} thread(s))")
    save_benchmark(args, {"rows": {("flip" if f else "without"): med[f] for f in med}, "estimator_ratio": ratio})
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
