"""runtime.tracking.graphs.Graphs on onnxruntime: the four exported graphs of a verified artifacts directory."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.artifacts.checked_graphs import CheckedGraphs
from runtime.artifacts.manifest import read_manifest
from runtime.artifacts.sessions import ORT_ERRORS, first_line


class OrtGraphs(CheckedGraphs):
    """One onnxruntime session per graph, created once, after the manifest has been verified; every run is
    checked as CheckedGraphs says."""

    backend = "onnxruntime"
    errors = ORT_ERRORS
    message = staticmethod(first_line)

    def __init__(self, artifacts_dir: str | Path, provider: str = "cpu", threads: int | None = None):
        super().__init__(read_manifest(artifacts_dir, provider=provider, threads=threads))
        self._sessions = self.manifest.sessions

    def _infer(self, graph: str, feed: dict) -> list[np.ndarray]:
        names = [t.name for t in self.manifest.graphs[graph].outputs]
        return self._sessions[graph].run(names, feed)
