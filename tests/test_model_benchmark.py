"""``monoprior benchmark`` at a tiny config: one JSON object with the documented keys; bad input exits 2."""

from __future__ import annotations

import json

from monoprior.cli.main import main
from monoprior.model import config_to_dict

from test_model import TINY


def test_benchmark_json_tiny(tmp_path, capsys):
    cfg_path = tmp_path / "tiny.json"
    cfg_path.write_text(json.dumps(config_to_dict(TINY)))
    rc = main(["benchmark", "--config", str(cfg_path), "--ablation", "FM", "--repeats", "2", "--json"])
    assert rc == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    res = json.loads(out[0])
    lat = res["latency_s"]
    assert set(lat) >= {"prior", "cost_volume_fusion", "rest", "total"}
    assert all(v >= 0 for v in lat.values()) and lat["total"] > 0
    assert lat["total"] >= lat["prior"] + lat["cost_volume_fusion"] - 1e-6
    # an RSS increase: 0 is possible in a long-lived test process that already holds the memory
    assert res["ablation"] == "FM" and res["peak_memory_mb"] >= 0
    assert "stand-in" in res["prior"]


def test_benchmark_bad_input_exits_2(tmp_path, capsys):
    assert main(["benchmark", "--config", str(tmp_path / "nope.json")]) == 2
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"num_planes": 3}))
    assert main(["benchmark", "--config", str(bad)]) == 2
    assert "model.num_planes: unknown key" in capsys.readouterr().err
