"""Checkpoint -> artifacts directory (four graphs + manifest.json), written as a whole directory or not at all;
the runtime's own verifier (runtime.manifest.read_manifest) must accept it before it appears under its name."""

from __future__ import annotations

from pathlib import Path

from export.manifest_writer import build_manifest, write_manifest
from export.onnx_export import DEFAULT_OPSET, ExportCheckError, check_opset, export_graphs
from runtime.atomic_io import atomic_dir
from runtime.errors import InputError
from runtime.graphs import GRAPH_NAMES
from runtime.manifest import MANIFEST_FILE, read_manifest
from runtime.tracker import TrackerThresholds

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


def export_artifacts(ckpt: str | Path, out_dir: str | Path, opset: int = DEFAULT_OPSET,
                     thresholds: TrackerThresholds = TrackerThresholds(), progress=None) -> dict:
    """Export the checkpoint's model into out_dir and return the manifest written there."""
    check_opset(opset)  # refuse a bad option before the model is even loaded
    check_out_dir(out_dir)
    from startrack_model.checkpoint import load_checkpoint

    model, cfg, ckpt_sha = load_checkpoint(ckpt)
    return export_model(model, cfg, ckpt_sha, out_dir, opset, thresholds, progress)


def export_model(model, cfg, checkpoint_sha256: str, out_dir: str | Path, opset: int = DEFAULT_OPSET,
                 thresholds: TrackerThresholds = TrackerThresholds(), progress=None) -> dict:
    with atomic_dir(out_dir) as tmp:
        ir_versions = export_graphs(model, cfg, tmp, opset, progress)
        if len(set(ir_versions.values())) != 1:
            raise ExportCheckError(f"the graphs have different IR versions {ir_versions}")
        manifest = build_manifest(tmp, cfg, thresholds, opset, next(iter(ir_versions.values())), checkpoint_sha256)
        write_manifest(tmp, manifest)
        read_manifest(tmp)  # the runtime must accept what we ship
    return manifest
