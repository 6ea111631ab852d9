"""`monoprior evaluate`: the run's metrics recomputed from its files; GT given as prediction scores perfectly."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np

from monoprior.cli.main import main
from monoprior.evaluation.protocol import MESH_PROTOCOL, REFERENCE_VOXEL_M, make_run_fuser
from monoprior.pipeline import RunConfig, UntrainedWarning, run_job


def test_evaluate_reproduces_run_metrics(sample_dir, tmp_path, capsys):
    from test_run import TINY

    out = tmp_path / "run"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UntrainedWarning)
        run_job(RunConfig.from_options(str(sample_dir), str(out), model="mpf", weights="untrained", network=TINY, frames="all", max_frames=8, mesh_samples=5000,
                          progress=False, cost_volume_metrics=True))
    rc = main(["evaluate", str(sample_dir), "--pred", str(out), "--json", "--mesh-samples", "5000"])
    assert rc == 0
    got = json.loads(capsys.readouterr().out)
    ref = json.loads((out / "metrics.json").read_text())
    assert got["depth"] == ref["depth"] and got["num_frames"] == ref["num_frames"] == 7
    assert got["mesh"] == ref["mesh"] and got["cost_volume"] == ref["cost_volume"]
    assert (out / "evaluation.json").is_file() and "AbsRel" in (out / "evaluation.md").read_text()
    m = ref["mesh"]["prediction"]  # the published protocol: accuracy over the points the GT depth sees
    every = m["all_points"]  # the same mesh with every predicted point scored
    assert every["comp"] == m["comp"] and 0 < m["num_visible_pred_points"] <= every["num_points"] == m["num_pred_points"]
    assert m["reference"]["voxel_size"] == REFERENCE_VOXEL_M and m["protocol"] == MESH_PROTOCOL
    md = (out / "evaluation.md").read_text()
    assert "prediction, every predicted point" in md and f"Mesh protocol: {MESH_PROTOCOL}." in md


def test_gt_as_prediction_scores_perfectly(sample_dir, tmp_path, capsys):
    """GT depth PNGs as the prediction, fused at the run's 4 cm. The default reference of `evaluate` is
    fused from the same frames' GT depth (at 2 cm), so its mesh score here checks that the files are
    paired (same frames) and that the protocol scores a right surface as right; that the fused mesh
    lies on the true surfaces is checked against the scene's exact geometry below (and on the
    analytic box room in test_fusion.py)."""
    from monoprior.io.readers import read_sequence
    from monoprior.synthetic.generate import sample_sequence

    pred = tmp_path / "pred"
    shutil.copytree(sample_dir / "depth", pred / "depth")  # the GT PNGs as "predictions"
    for p in sorted((pred / "depth").glob("*.png"))[::2]:
        p.unlink()  # evaluate only the frames that have a prediction
    seq = read_sequence(sample_dir)
    fuser = make_run_fuser(0.04, 3.0, "cpu")
    for rec in seq.records:
        if (pred / "depth" / f"{rec.frame_id}.png").is_file():
            fuser.integrate(np.nan_to_num(seq.load_depth(rec), nan=0.0), rec.K_color, rec.world_T_cam)
    mesh = fuser.extract_mesh()
    exact = np.abs(sample_sequence().scene.distance_to_surfaces(mesh.vertices))  # analytic primitives
    assert len(exact) > 1000 and np.median(exact) < 0.002 and (exact < 0.02).mean() > 0.98
    mesh.export(str(pred / "mesh.ply"))
    rc = main(["evaluate", str(sample_dir), "--pred", str(pred), "--mesh-samples", "100000"])
    assert rc == 0
    md = capsys.readouterr().out
    assert "| Method |" in md and "AbsRel" in md and "Chamfer" in md
    res = json.loads((pred / "evaluation.json").read_text())
    d = res["depth"]["prediction"]
    assert res["num_frames"] == len(seq) // 2
    assert d["abs_diff"] < 1e-3 and d["delta_105"] == 100.0  # GT PNGs are the same mm values
    m = res["mesh"]["prediction"]
    assert m["chamfer"] < 0.01 and m["fscore"] > 0.99
    # the GT's own surface is all seen by the GT depth (up to the voxel-rounded rims)
    assert m["num_visible_pred_points"] > 0.97 * m["num_pred_points"] and m["all_points"]["fscore"] > 0.99


def test_evaluate_bad_input_exit_2(sample_dir, tmp_path, capsys):
    rc = main(["evaluate", str(sample_dir), "--pred", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("error:") and "depth/" in err and len(err.splitlines()) == 1
    (tmp_path / "depth").mkdir()
    rc = main(["evaluate", str(sample_dir), "--pred", str(tmp_path)])
    assert rc == 2 and "no predicted depth PNG" in capsys.readouterr().err


def test_published_rows_only_for_a_matching_dataset(tmp_path):
    from monoprior.evaluation.protocol import guess_dataset
    from monoprior.evaluation.tables import results_markdown
    from monoprior.io.sequence import PosedSequence

    def seq(fmt, root):
        return PosedSequence(name="x", root=tmp_path / root, format=fmt, records=[])

    assert guess_dataset(seq("scannet", "scene0707_00")) == "scannet"
    assert guess_dataset(seq("7scenes", "7-Scenes/chess/seq-01")) == "7scenes"
    assert guess_dataset(seq("7scenes", "3dmatch/seq-01")) is None  # same layout, other data
    assert guess_dataset(seq("dvmvs", "synthetic")) is None
    ours = {"prediction": {"abs_diff": 0.1, "abs_rel": 0.05, "sq_rel": 0.01, "delta_105": 50.0, "delta_125": 95.0}}
    assert "SimpleRecon" in results_markdown({"dataset": "scannet", "depth": ours})
    assert "SimpleRecon" not in results_markdown({"dataset": None, "depth": ours})
