"""The package's stages import only downwards (README "Layout"): parse every module's imports."""

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "src" / "monoprior"

# stage -> stages it may import (besides itself)
ALLOWED = {
    # the typed config mechanics (monoprior.config): at the bottom beside the maths, usable by all
    "config": set(),
    "geometry": set(),
    "io": {"geometry"},
    "synthetic": {"geometry", "io"},
    "priors": {"geometry", "io"},
    "model": {"geometry", "io"},
    "losses": {"geometry", "io", "model"},
    "fusion": {"geometry", "io"},
    "evaluation": {"geometry", "io", "synthetic", "priors", "model", "losses", "fusion"},
    "training": {"geometry", "io", "synthetic", "priors", "model", "losses", "fusion", "evaluation"},
    # the main job (run_job) as stages, above the metrics it reports and below the CLI
    "pipeline": {"geometry", "io", "synthetic", "priors", "model", "losses", "fusion", "evaluation"},
    # the training campaign's library (scripts/campaign.py's): it trains and evaluates through run_job
    "campaign": {"geometry", "io", "synthetic", "priors", "model", "losses", "fusion", "evaluation", "training", "pipeline"},
    "cli": {"geometry", "io", "synthetic", "priors", "model", "losses", "fusion", "evaluation", "training", "pipeline"},
}
for _stage, _allowed in ALLOWED.items():
    if _stage != "config":
        _allowed.add("config")


def _imports(path: Path, stage: str):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    rel_parts = path.relative_to(PKG).with_suffix("").parts  # e.g. ("io", "readers", "tum")
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("monoprior."):
                    yield a.name.split(".")[1], node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                if node.module and node.module.startswith("monoprior."):
                    yield node.module.split(".")[1], node.lineno
                elif node.module == "monoprior":
                    for a in node.names:
                        yield a.name, node.lineno
            else:
                base = list(rel_parts[:-1])  # the module's package
                up = node.level - 1
                if up > len(base):
                    yield "<outside>", node.lineno
                    continue
                base = base[: len(base) - up]
                target = base + (node.module.split(".") if node.module else [])
                if target:
                    yield target[0], node.lineno
                else:
                    for a in node.names:
                        yield a.name, node.lineno


def test_imports_only_point_down():
    bad = []
    for path in sorted(PKG.rglob("*.py")):
        parts = path.relative_to(PKG).parts
        if len(parts) == 1:  # monoprior/__init__.py, __main__.py
            continue
        stage = parts[0]
        assert stage in ALLOWED, f"unknown stage folder {stage} ({path}); add it to the layering table"
        for target, line in _imports(path, stage):
            if target == stage or target in ("__version__",):
                continue
            if target in ALLOWED and target not in ALLOWED[stage]:
                bad.append(f"{path.relative_to(PKG)}:{line} imports {target}")
            if target == "cli" and stage != "cli":
                bad.append(f"{path.relative_to(PKG)}:{line} imports cli")
    assert not bad, "imports that point up or sideways:\n" + "\n".join(bad)


def test_evaluation_keeps_metrics_only():
    """The main job lives in pipeline/: evaluation/ holds metrics, tables and reports, no run loop."""
    assert not (PKG / "evaluation" / "runjob.py").exists() and not (PKG / "evaluation" / "online.py").exists()
    assert (PKG / "pipeline" / "job.py").is_file()
    bad = [f"{p.relative_to(PKG)}:{line} imports {t}" for p in sorted((PKG / "evaluation").rglob("*.py"))
           for t, line in _imports(p, "evaluation") if t in ("pipeline", "training")]
    assert not bad, bad


def test_the_check_sees_a_violation(tmp_path, monkeypatch):
    # the parser must recognise absolute and relative imports, or the test above cannot fail
    fake = PKG / "geometry" / "camera.py"
    found = list(_imports(fake, "geometry"))
    assert all(t == "geometry" for t, _ in found)
    src = "from ..model import x\nimport monoprior.io.images\nfrom monoprior import priors\n"
    p = PKG / "geometry" / "_layering_probe.py"
    try:
        p.write_text(src)
        assert {t for t, _ in _imports(p, "geometry")} == {"model", "io", "priors"}
    finally:
        p.unlink()


def test_scripts_edit_no_sys_path_and_import_no_tests():
    """The maintainer's scripts reach the package as installed: no sys.path edits, nothing from tests/,
    and no two of them import each other both ways."""
    import re

    scripts = PKG.parents[1] / "scripts"
    bad, imports = [], {}
    for p in sorted(scripts.glob("*.py")):
        text = p.read_text(encoding="utf-8")
        if "sys.path" in text:
            bad.append(f"{p.name} edits sys.path")
        if re.search(r"^\s*(from|import) (test_|conftest)", text, flags=re.M):
            bad.append(f"{p.name} imports from tests/")
        imports[p.stem] = set(re.findall(r"^\s*import (_?\w+)\s*$", text, flags=re.M))
    for a, deps in imports.items():
        for b in deps:
            if a in imports.get(b, set()):
                bad.append(f"{a} and {b} import each other")
    assert not bad, bad
