"""Result files (monoprior.evaluation.results) and the benchmarks' ``--save`` that writes them."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from monoprior.evaluation.results import load_results, plain, save_result

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = ["bench_model", "bench_geometric", "bench_pipeline", "bench_run_memory", "bench_fusion", "bench_synth", "bench_flip",
              "bench_train", "bench_pose_refine", "bench_adapt", "bench_allocator"]


def test_save_and_load_round_trip(tmp_path):
    data = {"rows": [{"config": "lite", "total_s": 0.184, "ratio": 1.25}], "settings": {"threads": 2, "frames": (1, 2)},
            "missing": float("nan"), "path": tmp_path}
    p = save_result(tmp_path / "res", "bench_x", data, command="python benchmarks/bench_x.py --save")
    assert p == tmp_path / "res" / "bench_x.json"
    q = save_result(tmp_path / "res" / "other.json", "bench_y", {"fps": 54.0})  # a file name: kept as given
    assert q.name == "other.json"
    got = load_results(tmp_path / "res")
    assert set(got) == {"bench_x", "bench_y"}
    r = got["bench_x"]
    assert r["command"] == "python benchmarks/bench_x.py --save" and r["date"] and r["machine"]["cores"] == os.cpu_count()
    assert r["data"]["rows"] == data["rows"]
    assert r["data"]["settings"] == {"threads": 2, "frames": [1, 2]} and r["data"]["missing"] is None
    assert r["data"]["path"] == str(tmp_path)
    assert got["bench_y"]["command"]  # defaults to the running command line
    assert json.loads(p.read_text()) == r


def test_plain_and_load_errors(tmp_path):
    np = pytest.importorskip("numpy")
    assert plain({"a": np.float32(0.5), "b": np.arange(2), 3: math.inf}) == {"a": 0.5, "b": [0, 1], "3": None}
    (tmp_path / "bad.json").write_text('{"name": "x"}')
    with pytest.raises(ValueError, match="no 'data'"):
        load_results(tmp_path)


@pytest.mark.parametrize("name", BENCHMARKS)
def test_benchmark_help_lists_save(name):
    """Parse only: ``--help`` exits before any benchmark runs."""
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT / "src"), os.environ.get("PYTHONPATH")]))}
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / f"{name}.py"), "--help"], capture_output=True,
                         text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "--save [DIR]" in out.stdout and f"{name}.json" in " ".join(out.stdout.split())
