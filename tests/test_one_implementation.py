"""One implementation per mechanism: parse the package and find private copies of helpers that
``monoprior.geometry`` provides (nearest resizing, unit vectors, pixel grids)."""

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "src" / "monoprior"

# F.interpolate(mode="nearest") outside geometry.resize_nearest: network ops whose semantics are not a
# depth-map resize (TFLite's RESIZE_NEAREST_NEIGHBOR, the learned prior's feature pyramid) and the
# copies whose owners are replacing them with geometry.resize_nearest (runjob.py, losses/common.py).
NEAREST_ALLOWED = {"geometry/resize.py", "priors/tflite_graph.py", "priors/learned.py"}
# torch.meshgrid: the pixel grid lives in geometry/camera.py; the TSDF's voxel lattice is 3-D
MESHGRID_ALLOWED = {"geometry/camera.py", "fusion/tsdf.py"}
# names of private copies that existed -> the shared helper
COPIES = {"_unit": "unit_vectors", "_normalize": "unit_vectors", "upsample_nearest": "resize_nearest"}


def _modules():
    for path in sorted(PKG.rglob("*.py")):
        yield path.relative_to(PKG).as_posix(), ast.parse(path.read_text(encoding="utf-8"))


def _call_name(node: ast.Call) -> str:
    f = node.func
    parts = []
    while isinstance(f, ast.Attribute):
        parts.append(f.attr)
        f = f.value
    if isinstance(f, ast.Name):
        parts.append(f.id)
    return ".".join(reversed(parts))


def _findings(modules):
    out = []
    for rel, tree in modules:
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef) and node.name in COPIES:
                out.append(f"{rel}:{node.lineno} defines {node.name} (use geometry.{COPIES[node.name]})")
            if not isinstance(node, ast.Call):
                continue
            name = _call_name(node)
            if name.endswith("interpolate") and rel not in NEAREST_ALLOWED:
                for kw in node.keywords:
                    if kw.arg == "mode" and isinstance(kw.value, ast.Constant) and kw.value.value == "nearest":
                        out.append(f"{rel}:{node.lineno} nearest interpolate (use geometry.resize_nearest)")
            if name.endswith("meshgrid") and name.startswith("torch") and rel not in MESHGRID_ALLOWED:
                out.append(f"{rel}:{node.lineno} torch.meshgrid (use geometry.pixel_grid / camera_rays)")
    return out


def test_no_private_copies_of_geometry_helpers():
    bad = _findings(_modules())
    assert not bad, "private copies of a shared mechanism:\n" + "\n".join(bad)


def test_the_check_sees_a_copy():
    src = ('import torch\nimport torch.nn.functional as F\n'
           'def _unit(v):\n    return v\n'
           'def f(x):\n    return F.interpolate(x, size=(2, 2), mode="nearest")\n'
           'def g(h, w):\n    return torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")\n')
    found = _findings([("evaluation/probe.py", ast.parse(src))])
    assert len(found) == 3, found
