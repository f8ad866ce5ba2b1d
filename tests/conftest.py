"""The shared test helpers (tests/helpers/) are importable from every test file, under any import mode."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent / "helpers"))
