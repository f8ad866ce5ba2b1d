"""Dependencies point one way, read from the import graph of the source: export -> startrack_model -> runtime, and
inside runtime cli -> artifacts, render -> tracking -> evaluation -> scenes -> core. Only the command line may
reach the torch side, and only inside a command's body, so that runtime imports without torch."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("runtime", "startrack_model", "export")
# runtime's sub-packages, lowest first: a module may import its own sub-package and those below it
RUNTIME_RANK = {"core": 0, "scenes": 1, "evaluation": 2, "tracking": 3, "artifacts": 4, "render": 4, "cli": 5}
PACKAGE_RANK = {"runtime": 0, "startrack_model": 1, "export": 2}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(source: str) -> list[tuple[str, bool]]:
    """(imported module, at module level) for each absolute import of the source."""
    tree = ast.parse(source)
    top = set(map(id, tree.body))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, id(node) in top) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.module, id(node) in top))
    return out


def violations(module: str, source: str) -> list[str]:
    """Each import of `module` that points the wrong way."""
    bad = []
    pkg = module.split(".")[0]
    sub = module.split(".")[1] if pkg == "runtime" and module.count(".") >= 1 else None
    for target, at_top in imports(source):
        tpkg = target.split(".")[0]
        if pkg == "runtime" and tpkg in ("torch", "startrack_model", "export", "onnx"):
            if sub != "cli" or at_top:
                bad.append(f"{module} imports {target}" + (" at module level" if sub == "cli" else ""))
        elif tpkg in PACKAGE_RANK and PACKAGE_RANK[tpkg] > PACKAGE_RANK.get(pkg, 3):
            bad.append(f"{module} imports {target} (upward)")
        elif pkg == "runtime" and tpkg == "runtime" and sub in RUNTIME_RANK and target.count(".") >= 1:
            tsub = target.split(".")[1]
            if tsub in RUNTIME_RANK and tsub != sub and RUNTIME_RANK[tsub] >= RUNTIME_RANK[sub]:
                bad.append(f"{module} imports {target} (runtime.{sub} may not depend on runtime.{tsub})")
    return bad


def test_every_runtime_module_lives_in_a_named_sub_package():
    loose = [module_name(p) for p in (ROOT / "runtime").glob("*.py") if p.name not in ("__init__.py", "__main__.py")]
    assert loose == []
    subs = sorted(p.name for p in (ROOT / "runtime").iterdir() if (p / "__init__.py").is_file())
    assert subs == sorted(RUNTIME_RANK)


def test_the_import_graph_points_one_way():
    found = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            found += violations(module_name(path), path.read_text())
    assert found == []


@pytest.mark.parametrize("module, source, expected", [
    ("runtime.core.fields", "from runtime.scenes.scene import Scene\n",
     ["runtime.core.fields imports runtime.scenes.scene (runtime.core may not depend on runtime.scenes)"]),
    ("runtime.tracking.tracker", "from runtime.artifacts.manifest import read_manifest\n",
     ["runtime.tracking.tracker imports runtime.artifacts.manifest "
      "(runtime.tracking may not depend on runtime.artifacts)"]),
    ("runtime.render.video", "from runtime.artifacts import sessions\n",
     ["runtime.render.video imports runtime.artifacts (runtime.render may not depend on runtime.artifacts)"]),
    ("runtime.scenes.reader", "def f():\n    import torch\n", ["runtime.scenes.reader imports torch"]),
    ("runtime.cli.export", "import torch\n", ["runtime.cli.export imports torch at module level"]),
    ("runtime.cli.export", "def f():\n    from export.onnx_export import export_onnx\n", []),
    ("startrack_model.model", "from export.parity import run_parity\n",
     ["startrack_model.model imports export.parity (upward)"]),
    ("export.parity", "from startrack_model.model import StarTrack\nfrom runtime.cli.main import main\n", []),
    ("runtime.tracking.tracker", "from runtime.scenes.scene import Scene\nfrom runtime.core.errors import E\n", []),
])
def test_the_checker_finds_an_upward_import(module, source, expected):
    assert violations(module, source) == expected
