"""Every module of runtime/ imports with torch made unimportable: a deployment installs no torch."""

import pkgutil
import subprocess
import sys
from pathlib import Path

import runtime

ROOT = Path(__file__).resolve().parents[2]


def _runtime_modules() -> list[str]:
    names = ["runtime"]
    for info in pkgutil.walk_packages(runtime.__path__, prefix="runtime."):
        if info.name != "runtime.__main__":
            names.append(info.name)
    return names


def test_runtime_modules_exist():
    names = _runtime_modules()
    for expected in ("runtime.scenes.reader", "runtime.cli.main", "runtime.tracking.graphs",
                     "runtime.tracking.model_config", "runtime.artifacts.manifest", "runtime.artifacts.ov_graphs",
                     "runtime.artifacts.providers"):
        assert expected in names


def test_every_runtime_module_imports_without_torch():
    names = _runtime_modules()
    code = (
        "import sys, importlib\n"
        "sys.modules['torch'] = None  # any 'import torch' now raises ImportError\n"
        f"for name in {names!r}:\n"
        "    importlib.import_module(name)\n"
        "assert 'torch' not in [m for m, v in sys.modules.items() if v is not None]\n"
        "print('imported', len(sys.modules))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("imported")


def test_the_openvino_graphs_run_without_torch():
    """openvino itself (its frontends included) must not need torch either: the graphs compile and run."""
    code = (
        "import sys\n"
        "sys.modules['torch'] = None\n"
        "import numpy as np\n"
        "from runtime.artifacts.ov_graphs import OvGraphs\n"
        "g = OvGraphs('artifacts/tiny', threads=1, precision_hint='f32')\n"
        "feats = g.backbone(np.zeros((6, g.config['image_height'], g.config['image_width'], 3), np.uint8))\n"
        "assert 'torch' not in [m for m, v in sys.modules.items() if v is not None]\n"
        "print('ran', len(feats))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("ran 3")
