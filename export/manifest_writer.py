"""The manifest (format startrack.artifacts/6) of an export, built from what the written .onnx files declare, with
each graph's precision and what its int8 graphs were calibrated on."""

from __future__ import annotations

from pathlib import Path

import onnx
import onnxruntime as ort
import torch

from runtime.artifacts.contract import AXES
from runtime.artifacts.formats import MANIFEST_FILE, MANIFEST_FORMAT
from runtime.core.atomic_io import write_json_atomic
from runtime.core.regular_files import file_sha256
from runtime.tracking.graphs import GRAPH_NAMES
from runtime.tracking.model_config import ModelConfig
from runtime.tracking.thresholds import TrackerThresholds


FP32_ONLY_OPS = ("DeformConv",)  # onnxruntime.quantization has no int8 form of these; they stay fp32


def tensor_specs(values) -> list[dict]:
    """ONNX ValueInfos -> [{"name", "dtype" (numpy name), "shape" (ints and axis names)}]."""
    out = []
    for v in values:
        t = v.type.tensor_type
        out.append({"name": v.name, "dtype": onnx.helper.tensor_dtype_to_np_dtype(t.elem_type).name,
                    "shape": [d.dim_param if d.dim_param else d.dim_value for d in t.shape.dim]})
    return out


def graph_entry(path: Path, precision: str = "fp32") -> dict:
    """fp32_ops: in an int8 graph, the op types that stay fp32 because no quantised kernel exists (DeformConv)."""
    model = onnx.load(str(path), load_external_data=False)
    kept = sorted({n.op_type for n in model.graph.node if n.op_type in FP32_ONLY_OPS}) if precision == "int8" else []
    return {"file": path.name, "sha256": file_sha256(path),
            "inputs": tensor_specs(model.graph.input), "outputs": tensor_specs(model.graph.output),
            "precision": precision, "fp32_ops": kept}


def build_manifest(out_dir: Path, cfg: ModelConfig, thresholds: TrackerThresholds, opset: int, ir_version: int,
                   checkpoint_sha256: str, precision: dict | None = None, calibration: dict | None = None) -> dict:
    """precision: graph name -> "fp32" | "int8" (absent: fp32); calibration: CalibrationSet.record() of the
    int8 graphs, None when all are fp32."""
    precision = precision or {}
    return {
        "format": MANIFEST_FORMAT,
        "graphs": {name: graph_entry(Path(out_dir) / f"{name}.onnx", precision.get(name, "fp32"))
                   for name in GRAPH_NAMES},
        "axes": dict(AXES),
        "config": cfg.to_dict(),
        "thresholds": thresholds.to_dict(),
        "opset": int(opset),
        "ir_version": int(ir_version),
        "versions": {"torch": torch.__version__, "onnx": onnx.__version__, "onnxruntime": ort.__version__},
        "checkpoint_sha256": checkpoint_sha256,
        "calibration": calibration,
    }


def write_manifest(out_dir: Path, manifest: dict) -> Path:
    path = Path(out_dir) / MANIFEST_FILE
    write_json_atomic(path, manifest, indent=1)
    return path
