"""The graphs of an artifacts directory on the backend a --provider names: onnxruntime's cpu and cuda execution
providers, or OpenVINO's CPU plugin."""

from __future__ import annotations

from pathlib import Path

from runtime.artifacts.checked_graphs import CheckedGraphs
from runtime.artifacts.ort_graphs import OrtGraphs
from runtime.artifacts.ov_graphs import OvGraphs
from runtime.core.errors import InputError

PROVIDERS = ("cpu", "cuda", "openvino")


def open_graphs(artifacts_dir: str | Path, provider: str = "cpu", threads: int | None = None,
                precision_hint: str | None = None) -> CheckedGraphs:
    """The verified graphs on `provider` with `threads` threads per graph (None: the backend's default).
    precision_hint (ov_graphs.PRECISION_HINTS; None: auto) is OpenVINO's alone: with another provider it is a
    one-line InputError, as onnxruntime computes each graph at the manifest's precision."""
    if provider == "openvino":
        return OvGraphs(artifacts_dir, threads=threads, precision_hint=precision_hint or "auto")
    if precision_hint is not None:
        raise InputError("<command line>", "--precision-hint",
                         f"only with --provider openvino; onnxruntime ({provider}) computes each graph at the "
                         "precision of its manifest")
    return OrtGraphs(artifacts_dir, provider=provider, threads=threads)
