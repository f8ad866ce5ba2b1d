"""Reading an artifacts manifest and verifying every claim it makes (graph files, hashes, config,
thresholds, precision, calibration, and each session's names, dtypes and shapes: onnxruntime's by default).

Everything here is numpy + onnxruntime + json so a deployment can verify artifacts without torch or onnx."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from runtime.artifacts.contract import (
    MAX_FPN_LEVELS,
    MIN_OPSET,
    GraphSpec,
    TensorSpec,
    expected_shapes,
    graph_names_io,
    shape_text,
)
from runtime.artifacts.formats import (
    CALIBRATION_KEYS,
    CALIBRATION_METHODS,
    FORMAT_6,
    GRAPH_KEYS,
    GRAPH_KEYS_3,
    GRAPH_KEYS_6,
    MANIFEST_FILE,
    MANIFEST_FORMATS,
    MAX_CALIBRATION_SCENES,
    PRECISIONS,
    PROJECTION_INPUT,
    THRESHOLD_FIELDS,
    TOP_KEYS,
    TOP_KEYS_3,
    WITH_PRECISION,
)
from runtime.artifacts.graph_file import read_graph_file
from runtime.artifacts.sessions import ort_opener
from runtime.core.errors import InputError
from runtime.core.fields import Fields, printable
from runtime.core.strict_json import load_json
from runtime.tracking.graphs import GRAPH_NAMES
from runtime.tracking.model_config import PUBLISHED_FIELDS, ModelConfig
from runtime.tracking.thresholds import TrackerThresholds

MAX_FP32_OPS = 64  # far beyond the op types of any graph


@dataclass(frozen=True)
class Manifest:
    """A verified manifest; `sessions` holds the session of each graph (an onnxruntime InferenceSession, or what
    read_manifest's open_graph made), created once here."""

    root: Path
    format: str  # one of MANIFEST_FORMATS
    graphs: dict  # name -> GraphSpec, in GRAPH_NAMES order
    config: dict  # ModelConfig.to_dict()
    model_config: ModelConfig
    thresholds: TrackerThresholds
    opset: int
    ir_version: int
    versions: dict  # torch, onnx, onnxruntime (the one used for the export check)
    checkpoint_sha256: str
    provider: str  # "cpu" | "cuda" (onnxruntime) | "openvino"
    sessions: dict = field(default_factory=dict, repr=False)  # name -> the session open_graph made
    # what the int8 graphs were calibrated on: {scenes, frames, method, sha256}; None when every graph is fp32
    calibration: dict | None = None

    @property
    def precision(self) -> dict:
        """graph name -> "fp32" | "int8"."""
        return {g: spec.precision for g, spec in self.graphs.items()}

    @property
    def projection_input(self) -> str:
        """The decoder's input name for the projections: model_to_img, or ego_to_img before /6."""
        return PROJECTION_INPUT[self.format]

    @property
    def variant(self) -> str:
        """"int8" when any graph is int8 (parity then compares against fp32 ONNX graphs), else "fp32"."""
        return "int8" if "int8" in self.precision.values() else "fp32"


def read_manifest(artifacts_dir: str | Path, provider: str = "cpu", threads: int | None = None,
                  open_graph: Callable[[Path, GraphSpec, bytes], object] | None = None) -> Manifest:
    """Read DIR/manifest.json and verify it: everything that needs no graph file first (format, fields, config,
    thresholds, shapes against the config), then each graph: its file (a regular file, not a link), its hash,
    no external data, and the session made from exactly the bytes that were hashed.

    open_graph(path, spec, verified bytes) -> that session, checked against spec (names, dtypes, shapes),
    raising InputError; by default an onnxruntime session on `provider` with `threads` (sessions.ort_opener).
    With open_graph given, `provider` only names the backend in the Manifest and `threads` is unused."""
    root = Path(artifacts_dir)
    open_graph = ort_opener(provider, threads) if open_graph is None else open_graph
    if not root.is_dir():
        raise InputError(root, "directory", "not an artifacts directory")
    path = root / MANIFEST_FILE
    data = load_json(path)
    m = Fields(path)
    m.mapping(data, "<root>")
    fmt = m.get(data, "format")
    if fmt not in MANIFEST_FORMATS:
        m.fail("format", f"unknown format {fmt!r:.60}, expected one of {list(MANIFEST_FORMATS)}")
    top_keys = TOP_KEYS_3 if fmt in WITH_PRECISION else TOP_KEYS
    m.no_extra(data, set(top_keys), "")
    for key in top_keys:
        m.get(data, key)
    cfg = _read_config(m, data["config"], fmt)
    thresholds = _read_thresholds(m, data["thresholds"], fmt)
    opset = m.integer(data["opset"], "opset")
    if opset < MIN_OPSET:
        m.fail("opset", f"{opset} is below {MIN_OPSET}; re-export with --opset {MIN_OPSET} or higher")
    ir_version = m.integer(data["ir_version"], "ir_version")
    versions = m.mapping(data["versions"], "versions")
    for key in ("torch", "onnx", "onnxruntime"):
        m.string(m.get(versions, key, "versions"), f"versions.{key}")
    checkpoint_sha256 = m.sha(data["checkpoint_sha256"], "checkpoint_sha256")
    m.mapping(data["axes"], "axes")

    graphs_raw = m.mapping(data["graphs"], "graphs")
    missing = [g for g in GRAPH_NAMES if g not in graphs_raw]
    if missing:
        m.fail(f"graphs.{missing[0]}", "missing")
    m.no_extra(graphs_raw, set(GRAPH_NAMES), "graphs")
    graphs = {g: _read_graph(m, g, graphs_raw[g], cfg, fmt) for g in GRAPH_NAMES}
    _check_feature_shapes(m, graphs, cfg.fpn_levels)
    calibration = _read_calibration(m, data["calibration"], graphs) if fmt in WITH_PRECISION else None

    sessions = {}
    for g in GRAPH_NAMES:
        file = root / graphs[g].file
        sessions[g] = open_graph(file, graphs[g], read_graph_file(file, graphs[g]))
    return Manifest(root, fmt, graphs, cfg.to_dict(), cfg, thresholds, opset, ir_version, dict(versions),
                    checkpoint_sha256, provider, sessions, calibration)


def _read_config(m: Fields, raw, fmt: str) -> ModelConfig:
    """The model config, each value checked before ModelConfig computes with it: a name, integers >= 1 (num_heads
    0 would divide by zero), and a pc_range of finite numbers with each minimum below its maximum (a NaN one
    would normalise every reference point to NaN and cut the boxes); from_dict checks the rest."""
    m.mapping(raw, "config")
    if fmt != FORMAT_6:  # before /6 every model was the same kind: no published-architecture field
        for name in PUBLISHED_FIELDS:
            if name in raw:
                m.fail(f"config.{name}", f"unknown field in {fmt} (added in {FORMAT_6})")
    for f in dataclasses.fields(ModelConfig):
        if f.name not in raw:
            continue  # a missing field without a default is named by from_dict
        v, where = raw[f.name], f"config.{f.name}"
        if f.name == "name":
            m.string(v, where)
        elif f.name == "pc_range":
            _check_pc_range(m, v)
        elif f.type == "int" and f.name != "frozen_stages":  # the choices, flags and stage lists: from_dict
            m.integer(v, where, minimum=1)
            if f.name == "fpn_levels" and v > MAX_FPN_LEVELS:
                m.fail(where, f"expected at most {MAX_FPN_LEVELS} levels, got {v}")
    return ModelConfig.from_dict(raw, source=str(m.file))  # names an unknown or a missing field


def _check_pc_range(m: Fields, v) -> None:
    where = "config.pc_range"
    if not (isinstance(v, list) and len(v) == 6 and all(type(x) in (int, float) for x in v)):
        m.fail(where, "expected 6 numbers [x0, y0, z0, x1, y1, z1] (metres)")
    if not all(math.isfinite(x) for x in v):
        m.fail(where, f"expected finite numbers, got {v}")
    for axis, lo, hi in zip("xyz", v[:3], v[3:]):
        if not (lo < hi and math.isfinite(float(hi) - float(lo))):
            m.fail(where, f"the {axis} range [{lo:g}, {hi:g}] is empty or too large; expected minimum < maximum")


def _read_thresholds(m: Fields, raw, fmt: str) -> TrackerThresholds:
    """The lifecycle as the manifest states it: every field of its format present (TrackerThresholds' defaults
    are for the command line, not for a manifest that leaves a field out)."""
    m.mapping(raw, "thresholds")
    names = THRESHOLD_FIELDS[fmt]
    m.no_extra(raw, set(names), "thresholds")
    for name in names:
        m.get(raw, name, "thresholds")
    return TrackerThresholds.from_dict(raw, source=str(m.file))


def _read_tensors(m: Fields, raw, where: str, names: tuple) -> tuple:
    if not isinstance(raw, list):
        m.fail(where, "expected a list of tensors")
    got = [t.get("name") if isinstance(t, dict) else None for t in raw]
    if got != list(names):
        m.fail(where, f"tensor names {got} differ from the graph contract {list(names)}")
    out = []
    for i, t in enumerate(raw):
        w = f"{where}[{i}]"
        m.no_extra(t, {"name", "dtype", "shape"}, w)
        dtype = m.string(m.get(t, "dtype", w), f"{w}.dtype")
        shape = m.get(t, "shape", w)
        if not isinstance(shape, list) or not all(
                (isinstance(d, int) and not isinstance(d, bool) and d >= 0) or (isinstance(d, str) and d)
                for d in shape):
            m.fail(f"{w}.shape", "expected a list of sizes (integers) and axis names (strings)")
        out.append(TensorSpec(t["name"], dtype, tuple(shape)))
    return tuple(out)


def _read_graph(m: Fields, g: str, raw, cfg: ModelConfig, fmt: str) -> GraphSpec:
    where = f"graphs.{g}"
    m.mapping(raw, where)
    keys = GRAPH_KEYS_6 if fmt == FORMAT_6 else GRAPH_KEYS_3 if fmt in WITH_PRECISION else GRAPH_KEYS
    m.no_extra(raw, set(keys), where)
    precision = "fp32"
    if fmt in WITH_PRECISION:
        precision = m.string(m.get(raw, "precision", where), f"{where}.precision")
        if precision not in PRECISIONS:
            m.fail(f"{where}.precision", f"unknown precision {precision!r:.40}, expected one of {list(PRECISIONS)}")
    file = m.string(m.get(raw, "file", where), f"{where}.file")
    if Path(file).name != file or file in (".", ".."):
        m.fail(f"{where}.file", f"{file!r} must be a plain file name inside the artifacts directory")
    sha = m.sha(m.get(raw, "sha256", where), f"{where}.sha256")
    fp32_ops = _read_fp32_ops(m, m.get(raw, "fp32_ops", where), where, precision) if fmt == FORMAT_6 else ()
    in_names, out_names = graph_names_io(cfg.fpn_levels, PROJECTION_INPUT[fmt])[g]
    spec = GraphSpec(g, file, sha, _read_tensors(m, m.get(raw, "inputs", where), f"{where}.inputs", in_names),
                     _read_tensors(m, m.get(raw, "outputs", where), f"{where}.outputs", out_names), precision,
                     fp32_ops)
    expected = expected_shapes(cfg)
    for kind, tensors in (("inputs", spec.inputs), ("outputs", spec.outputs)):
        for i, t in enumerate(tensors):
            dtype, shape = expected[(g, t.name)]
            w = f"{where}.{kind}[{i}]"
            if t.dtype != dtype:
                m.fail(f"{w}.dtype", f"{t.dtype!r}, the graph contract says {dtype!r}")
            if len(t.shape) != len(shape) or any(e is not None and d != e for d, e in zip(t.shape, shape)):
                m.fail(f"{w}.shape", f"{shape_text(t.shape)} does not fit the config, expected {shape_text(shape)}")
            if any(e is None and not isinstance(d, int) for d, e in zip(t.shape, shape)):
                m.fail(f"{w}.shape", f"{shape_text(t.shape)}: feature map sizes must be fixed numbers")
    return spec


def _read_fp32_ops(m: Fields, raw, where: str, precision: str) -> tuple:
    """/6's `fp32_ops`: the op types an int8 graph leaves in fp32 (onnxruntime cannot quantise DeformConv);
    an fp32 graph lists none."""
    field = f"{where}.fp32_ops"
    if not isinstance(raw, list) or len(raw) > MAX_FP32_OPS:
        m.fail(field, f"expected a list of at most {MAX_FP32_OPS} op types")
    for i, op in enumerate(raw):
        m.string(op, f"{field}[{i}]")
        if op in raw[:i]:
            m.fail(f"{field}[{i}]", f"{printable(op)[:40]} is listed twice")
    if raw and precision != "int8":
        m.fail(field, f"lists {printable(raw[0])[:40]}, but the graph is {precision}: only an int8 graph keeps "
                      "ops in fp32")
    return tuple(raw)


def _read_calibration(m: Fields, raw, graphs: dict) -> dict | None:
    """/3's `calibration`: null when every graph is fp32; what the int8 graphs were calibrated on otherwise
    (scene names, frame count, method, and the sha256 of the calibration data)."""
    quantized = [g for g, spec in graphs.items() if spec.precision == "int8"]
    if raw is None:
        if quantized:
            m.fail("calibration", f"null, but graphs.{quantized[0]}.precision is int8: an int8 graph states "
                                  "what it was calibrated on")
        return None
    m.mapping(raw, "calibration")
    if not quantized:
        m.fail("calibration", "given, but every graph is fp32: expected null")
    m.no_extra(raw, set(CALIBRATION_KEYS), "calibration")
    for key in CALIBRATION_KEYS:
        m.get(raw, key, "calibration")
    scenes = raw["scenes"]
    if not (isinstance(scenes, list) and 1 <= len(scenes) <= MAX_CALIBRATION_SCENES):
        m.fail("calibration.scenes", f"expected a list of 1 to {MAX_CALIBRATION_SCENES} scene names")
    for i, name in enumerate(scenes):
        m.string(name, f"calibration.scenes[{i}]")
        if name in scenes[:i]:
            m.fail(f"calibration.scenes[{i}]", f"scene {printable(name)[:60]} is listed twice")
    # every recorded scene gave at least one calibration frame
    frames = m.integer(raw["frames"], "calibration.frames", minimum=len(scenes))
    method = m.string(raw["method"], "calibration.method")
    if method not in CALIBRATION_METHODS:
        m.fail("calibration.method", f"unknown method {method!r:.40}, expected one of {list(CALIBRATION_METHODS)}")
    return {"scenes": list(scenes), "frames": frames, "method": method,
            "sha256": m.sha(raw["sha256"], "calibration.sha256")}


def _check_feature_shapes(m: Fields, graphs: dict, levels: int) -> None:
    produced = {t.name: t.shape for t in graphs["backbone"].outputs}
    for i, t in enumerate(graphs["decoder"].inputs[:levels]):
        if t.shape != produced[t.name]:
            m.fail(f"graphs.decoder.inputs[{i}].shape",
                   f"{shape_text(t.shape)} differs from the backbone's output {t.name} {shape_text(produced[t.name])}")
