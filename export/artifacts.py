"""Checkpoint -> artifacts directory (four graphs + manifest.json), fp32 or the int8 variant (the backbone
quantised), written as a whole directory or not at all; the runtime's own verifier
(runtime.artifacts.manifest.read_manifest) must accept it before it appears under its name."""

from __future__ import annotations

from pathlib import Path

from export.manifest_writer import build_manifest, write_manifest
from export.onnx_export import (
    default_opset,
    ExportCheckError,
    check_graph,
    check_opset,
    example_inputs,
    export_graphs,
    fit_ir_version,
)
from export.quantize import QUANTIZED_GRAPHS, CalibrationSet, quantize_graph
from runtime.artifacts.formats import MANIFEST_FILE
from runtime.artifacts.manifest import read_manifest
from runtime.core.atomic_io import atomic_dir
from runtime.core.errors import InputError
from runtime.tracking.graphs import GRAPH_NAMES
from runtime.tracking.thresholds import TrackerThresholds

# The int8 variant writes the same files (an int8 graph keeps its name; the manifest says its precision).
EXPORT_FILES = frozenset({MANIFEST_FILE} | {f"{name}.onnx" for name in GRAPH_NAMES})


def check_out_dir(out_dir: str | Path) -> None:
    """The whole directory is replaced, so only an empty one or an earlier export may be there."""
    out = Path(out_dir)
    if not out.exists():
        return
    if not out.is_dir():
        raise InputError(out, "--out", "exists and is not a directory")
    others = sorted(p.name for p in out.iterdir() if p.name not in EXPORT_FILES)
    if others:
        raise InputError(out, "--out", f"holds files an export does not write ({', '.join(others[:3])}); it would "
                                       "be replaced whole: choose an empty or new directory")


def export_artifacts(ckpt: str | Path, out_dir: str | Path, opset: int | None = None,
                     thresholds: TrackerThresholds = TrackerThresholds(), progress=None,
                     calibration: CalibrationSet | None = None) -> dict:
    """Export the checkpoint's model into out_dir and return the manifest written there."""
    if opset is not None:
        check_opset(opset)  # refuse a bad option before the model is even loaded
    check_out_dir(out_dir)
    from startrack_model.checkpoint import load_checkpoint

    model, cfg, ckpt_sha = load_checkpoint(ckpt)
    return export_model(model, cfg, ckpt_sha, out_dir, opset, thresholds, progress, calibration)


def export_model(model, cfg, checkpoint_sha256: str, out_dir: str | Path, opset: int | None = None,
                 thresholds: TrackerThresholds = TrackerThresholds(), progress=None,
                 calibration: CalibrationSet | None = None, calibration_progress=None) -> dict:
    """fp32 graphs, or with `calibration` the int8 variant: QUANTIZED_GRAPHS in static QDQ int8 calibrated on
    it, each checked like an fp32 graph. calibration_progress() is called once per calibration frame. opset
    None: default_opset(cfg)."""
    opset = default_opset(cfg) if opset is None else opset
    check_opset(opset, cfg)
    with atomic_dir(out_dir) as tmp:
        ir_versions = export_graphs(model, cfg, tmp, opset, progress)
        precision = {}
        if calibration is not None:
            examples = example_inputs(model.graph_modules(), cfg)
            for name in QUANTIZED_GRAPHS:
                path = Path(tmp) / f"{name}.onnx"
                quantize_graph(path, path, calibration, cfg.to_dict(), calibration_progress)
                ir_versions[name] = fit_ir_version(path)
                check_graph(name, path, cfg, examples[name])
                precision[name] = "int8"
        if len(set(ir_versions.values())) != 1:
            raise ExportCheckError(f"the graphs have different IR versions {ir_versions}")
        manifest = build_manifest(tmp, cfg, thresholds, opset, next(iter(ir_versions.values())), checkpoint_sha256,
                                  precision, None if calibration is None else calibration.record())
        write_manifest(tmp, manifest)
        read_manifest(tmp)  # the runtime must accept what we ship
    return manifest
