"""The artifacts manifest (format startrack.artifacts/5, and /1 to /4 still read): reading it and verifying every
claim it makes (graph files, hashes, config, thresholds, each graph's precision and the int8 calibration, and the
names/dtypes/shapes of each onnxruntime session).

Everything here is numpy + onnxruntime + json so a deployment can verify artifacts without torch or onnx.
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import math
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path

import onnxruntime as ort
from onnxruntime.capi import onnxruntime_pybind11_state as _ort_state

from runtime.errors import InputError
from runtime.fields import Fields, load_json, printable
from runtime.graphs import (BACKBONE_INPUTS, DECODER_EXTRA_INPUTS, DECODER_OUTPUTS, GRAPH_NAMES, LMM_INPUTS,
                            LMM_OUTPUTS, TRACK_EMBEDDING_INPUTS, TRACK_EMBEDDING_OUTPUTS, feature_names)
from runtime.model_config import BOX_CODE_SIZE, ModelConfig
from runtime.tracker import TrackerThresholds

FORMAT_1, FORMAT_2, FORMAT_3 = "startrack.artifacts/1", "startrack.artifacts/2", "startrack.artifacts/3"
FORMAT_4, FORMAT_5 = "startrack.artifacts/4", "startrack.artifacts/5"
# what export writes: /4 + the tracker's score_range_scale (/4: /3 + nms_radius; /3: /2 + each graph's precision
# and the calibration of the int8 ones; /2: /1 + max_tracks)
MANIFEST_FORMAT = FORMAT_5
MANIFEST_FORMATS = (FORMAT_1, FORMAT_2, FORMAT_3, FORMAT_4, FORMAT_5)  # what the runtime reads
# The lifecycle fields each format states; a field a format lacks reads as TrackerThresholds' default (/1 had no
# table size, /1 to /3 no duplicate suppression: MUTR3D's lifecycle, nms_radius 0; /1 to /4 report the plain
# score, score_range_scale 0).
THRESHOLD_FIELDS = {FORMAT_1: ("birth", "keep", "max_misses"),
                    FORMAT_2: ("birth", "keep", "max_misses", "max_tracks"),
                    FORMAT_3: ("birth", "keep", "max_misses", "max_tracks"),
                    FORMAT_4: ("birth", "keep", "max_misses", "max_tracks", "nms_radius"),
                    FORMAT_5: ("birth", "keep", "max_misses", "max_tracks", "nms_radius", "score_range_scale")}
# formats whose graphs state a precision and whose top level a calibration
WITH_PRECISION = (FORMAT_3, FORMAT_4, FORMAT_5)
# Numeric precision of a graph's weights and activations; /1 and /2 graphs are all fp32, uncalibrated.
PRECISIONS = ("fp32", "int8")
CALIBRATION_METHODS = ("minmax",)  # onnxruntime.quantization's CalibrationMethod.MinMax
MAX_CALIBRATION_SCENES = 10000
MANIFEST_FILE = "manifest.json"
TRACK_AXIS = "T"  # number of tracks, dynamic in every graph that sees tracks
ROWS_AXIS = "N"  # decoder rows, N = Q + T
AXES = {TRACK_AXIS: "number of tracks", ROWS_AXIS: "decoder rows, Q detection queries then T tracks"}
MIN_OPSET = 18  # the dynamo exporter writes an invalid Split (num_outputs) at opset 17 without raising

PROVIDERS = {"cpu": "CPUExecutionProvider", "cuda": "CUDAExecutionProvider"}
_ORT_DTYPES = {"tensor(float)": "float32", "tensor(uint8)": "uint8", "tensor(int64)": "int64",
               "tensor(double)": "float64", "tensor(float16)": "float16", "tensor(int32)": "int32",
               "tensor(bool)": "bool"}
_TOP_KEYS = ("format", "graphs", "axes", "config", "thresholds", "opset", "ir_version", "versions",
             "checkpoint_sha256")
_TOP_KEYS_3 = _TOP_KEYS + ("calibration",)
_GRAPH_KEYS = ("file", "sha256", "inputs", "outputs")
_GRAPH_KEYS_3 = _GRAPH_KEYS + ("precision",)
_CALIBRATION_KEYS = ("scenes", "frames", "method", "sha256")
MAX_FPN_LEVELS = 16  # the decoder's inputs are listed per level; far beyond any FPN
GRAPH_MAX_BYTES = (1 << 31) - 1  # protobuf's limit: a larger graph would need external data, which is refused
# onnxruntime's own error types (pybind classes with no common base beside Exception)
ORT_ERRORS = tuple(v for v in vars(_ort_state).values() if isinstance(v, type) and issubclass(v, Exception))


@dataclass(frozen=True)
class TensorSpec:
    name: str
    dtype: str  # numpy dtype name: "float32", "uint8"
    shape: tuple  # each dim an int (fixed) or a str (named dynamic axis)

    def to_dict(self) -> dict:
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape)}


@dataclass(frozen=True)
class GraphSpec:
    name: str
    file: str  # file name inside the artifacts directory
    sha256: str
    inputs: tuple  # (TensorSpec, ...) in graph order
    outputs: tuple
    precision: str = "fp32"  # one of PRECISIONS

    def to_dict(self) -> dict:
        return {"file": self.file, "sha256": self.sha256, "inputs": [t.to_dict() for t in self.inputs],
                "outputs": [t.to_dict() for t in self.outputs], "precision": self.precision}


@dataclass(frozen=True)
class Manifest:
    """A verified manifest; `sessions` holds the onnxruntime session of each graph, created once here."""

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
    provider: str
    sessions: dict = field(default_factory=dict, repr=False)  # name -> ort.InferenceSession
    # what the int8 graphs were calibrated on: {scenes, frames, method, sha256}; None when every graph is fp32
    calibration: dict | None = None

    @property
    def precision(self) -> dict:
        """graph name -> "fp32" | "int8"."""
        return {g: spec.precision for g, spec in self.graphs.items()}

    @property
    def variant(self) -> str:
        """"int8" when any graph is int8 (parity then compares against fp32 ONNX graphs), else "fp32"."""
        return "int8" if "int8" in self.precision.values() else "fp32"


def graph_names_io(levels: int) -> dict:
    """graph name -> (input names, output names), the contract of runtime.graphs."""
    feats = feature_names(levels)
    return {"backbone": (BACKBONE_INPUTS, feats),
            "decoder": (feats + DECODER_EXTRA_INPUTS, DECODER_OUTPUTS),
            "lmm": (LMM_INPUTS, LMM_OUTPUTS),
            "track_embedding": (TRACK_EMBEDDING_INPUTS, TRACK_EMBEDDING_OUTPUTS)}


def expected_shapes(cfg: ModelConfig) -> dict:
    """(graph, tensor name) -> (dtype, shape) where the config decides; None in a shape: any fixed size
    (the feature map sizes follow from the backbone's strides and are checked backbone-vs-decoder instead)."""
    v, c, t, n = cfg.num_cams, cfg.embed_dims, TRACK_AXIS, ROWS_AXIS
    out = {("backbone", "images"): ("uint8", (v, cfg.image_height, cfg.image_width, 3))}
    for name in feature_names(cfg.fpn_levels):
        out[("backbone", name)] = ("float32", (v, c, None, None))
        out[("decoder", name)] = ("float32", (v, c, None, None))
    out.update({
        ("decoder", "ego_to_img"): ("float32", (v, 4, 4)),
        ("decoder", "track_query"): ("float32", (t, c)),
        ("decoder", "track_ref"): ("float32", (t, 3)),
        ("decoder", "query"): ("float32", (n, c)),
        ("decoder", "ref"): ("float32", (n, 3)),
        ("decoder", "logits"): ("float32", (n, cfg.num_classes)),
        ("decoder", "boxes"): ("float32", (n, BOX_CODE_SIZE)),
        ("lmm", "query"): ("float32", (t, c)),
        ("lmm", "transform"): ("float32", (t, 9)),
        ("lmm", "moved_query"): ("float32", (t, c)),
        ("track_embedding", "query"): ("float32", (t, c)),
        ("track_embedding", "embedded_query"): ("float32", (t, c)),
    })
    return out


def provider_list(provider: str) -> list[str]:
    """'cpu' | 'cuda' -> onnxruntime providers, refusing one this onnxruntime build does not have."""
    if provider not in PROVIDERS:
        raise InputError("<command line>", "--provider",
                         f"unknown provider {provider!r}, expected one of {sorted(PROVIDERS)}")
    name = PROVIDERS[provider]
    available = ort.get_available_providers()
    if name not in available:
        raise InputError("<command line>", "--provider",
                         f"{provider}: this onnxruntime ({ort.__version__}) has no {name} (available: "
                         f"{', '.join(available)}); install onnxruntime-gpu with a matching CUDA, "
                         "or use --provider cpu")
    return [name] if name == PROVIDERS["cpu"] else [name, PROVIDERS["cpu"]]


def read_manifest(artifacts_dir: str | Path, provider: str = "cpu", threads: int | None = None) -> Manifest:
    """Read DIR/manifest.json and verify it: everything that needs no graph file first (format, fields, config,
    thresholds, shapes against the config), then each graph: its file (a regular file, not a link), its hash,
    no external data, and the onnxruntime session made from exactly the bytes that were hashed."""
    root = Path(artifacts_dir)
    providers = provider_list(provider)
    if not root.is_dir():
        raise InputError(root, "directory", "not an artifacts directory")
    path = root / MANIFEST_FILE
    data = load_json(path)
    m = Fields(path)
    m.mapping(data, "<root>")
    fmt = m.get(data, "format")
    if fmt not in MANIFEST_FORMATS:
        m.fail("format", f"unknown format {fmt!r:.60}, expected one of {list(MANIFEST_FORMATS)}")
    top_keys = _TOP_KEYS_3 if fmt in WITH_PRECISION else _TOP_KEYS
    m.no_extra(data, set(top_keys), "")
    for key in top_keys:
        m.get(data, key)
    cfg = _read_config(m, data["config"])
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
        sessions[g] = _open_session(file, _read_graph_file(file, graphs[g]), providers, threads)
        _check_session(file, graphs[g], sessions[g], providers[0])
    return Manifest(root, fmt, graphs, cfg.to_dict(), cfg, thresholds, opset, ir_version, dict(versions),
                    checkpoint_sha256, provider, sessions, calibration)


def _read_config(m: Fields, raw) -> ModelConfig:
    """The model config, each value checked before ModelConfig computes with it: a name, integers >= 1 (num_heads
    0 would divide by zero), and a pc_range of finite numbers with each minimum below its maximum (a NaN one
    would normalise every reference point to NaN and cut the boxes)."""
    m.mapping(raw, "config")
    for f in dataclasses.fields(ModelConfig):
        if f.name not in raw:
            continue  # a missing field without a default is named by from_dict
        v, where = raw[f.name], f"config.{f.name}"
        if f.name == "name":
            m.string(v, where)
        elif f.name == "pc_range":
            _check_pc_range(m, v)
        else:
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
    m.no_extra(raw, set(_GRAPH_KEYS_3 if fmt in WITH_PRECISION else _GRAPH_KEYS), where)
    precision = "fp32"
    if fmt in WITH_PRECISION:
        precision = m.string(m.get(raw, "precision", where), f"{where}.precision")
        if precision not in PRECISIONS:
            m.fail(f"{where}.precision", f"unknown precision {precision!r:.40}, expected one of {list(PRECISIONS)}")
    file = m.string(m.get(raw, "file", where), f"{where}.file")
    if Path(file).name != file or file in (".", ".."):
        m.fail(f"{where}.file", f"{file!r} must be a plain file name inside the artifacts directory")
    sha = m.sha(m.get(raw, "sha256", where), f"{where}.sha256")
    in_names, out_names = graph_names_io(cfg.fpn_levels)[g]
    spec = GraphSpec(g, file, sha, _read_tensors(m, m.get(raw, "inputs", where), f"{where}.inputs", in_names),
                     _read_tensors(m, m.get(raw, "outputs", where), f"{where}.outputs", out_names), precision)
    expected = expected_shapes(cfg)
    for kind, tensors in (("inputs", spec.inputs), ("outputs", spec.outputs)):
        for i, t in enumerate(tensors):
            dtype, shape = expected[(g, t.name)]
            w = f"{where}.{kind}[{i}]"
            if t.dtype != dtype:
                m.fail(f"{w}.dtype", f"{t.dtype!r}, the graph contract says {dtype!r}")
            if len(t.shape) != len(shape) or any(e is not None and d != e for d, e in zip(t.shape, shape)):
                m.fail(f"{w}.shape", f"{_fmt(t.shape)} does not fit the config, expected {_fmt(shape)}")
            if any(e is None and not isinstance(d, int) for d, e in zip(t.shape, shape)):
                m.fail(f"{w}.shape", f"{_fmt(t.shape)}: feature map sizes must be fixed numbers")
    return spec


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
    m.no_extra(raw, set(_CALIBRATION_KEYS), "calibration")
    for key in _CALIBRATION_KEYS:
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


def _read_graph_file(path: Path, spec: GraphSpec) -> bytes:
    """The graph's bytes, once: a regular file in the artifacts directory itself (never a symbolic link, which
    could lead anywhere), hashing to what the manifest says, all its tensors inside it. The session is made from
    these same bytes, so nothing can be swapped in after the checks."""
    where = f"{MANIFEST_FILE} graphs.{spec.name}.file"
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)  # a FIFO must not block us
    except FileNotFoundError:
        raise InputError(path, "file", f"not found (named by {where})") from None
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise InputError(path, "file", f"is a symbolic link (named by {where}); a graph must be a regular "
                                           "file inside the artifacts directory") from None
        raise InputError(path, "file", f"cannot open: {e.strerror}") from None
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise InputError(path, "file", f"not a regular file (named by {where})")
        if st.st_size > GRAPH_MAX_BYTES:
            raise InputError(path, "file", f"{st.st_size} bytes: larger than protobuf's 2 GiB limit")
        data = f.read(GRAPH_MAX_BYTES + 1)
    actual = hashlib.sha256(data).hexdigest()
    if actual != spec.sha256:
        raise InputError(path, "sha256", f"file hashes to {actual[:16]}..., {MANIFEST_FILE} graphs.{spec.name}.sha256 "
                                         f"says {spec.sha256[:16]}... (corrupted or replaced)")
    try:
        outside = external_tensor(data)
    except ValueError as e:
        raise InputError(path, "onnx", f"not an ONNX model: {e}") from None
    if outside is not None:
        raise InputError(path, "external_data", f"tensor {outside} keeps its values in another file (ONNX external "
                                                "data); every graph must be one self-contained file")
    return data


def _check_feature_shapes(m: Fields, graphs: dict, levels: int) -> None:
    produced = {t.name: t.shape for t in graphs["backbone"].outputs}
    for i, t in enumerate(graphs["decoder"].inputs[:levels]):
        if t.shape != produced[t.name]:
            m.fail(f"graphs.decoder.inputs[{i}].shape",
                   f"{_fmt(t.shape)} differs from the backbone's output {t.name} {_fmt(produced[t.name])}")


def _open_session(path: Path, data: bytes, providers: list, threads: int | None) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    if threads is not None:
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
    # fatal only: onnxruntime would log its warnings (fused-node fallbacks) and each error it also raises
    # (which the caller reports as one line) on stderr
    opts.log_severity_level = 4
    # Four sessions run one after another: idle workers of one spinning for work would take the cores from
    # the next (measured: the tiny backbone 3x slower in the tracker loop than alone on 2 cores).
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(data, sess_options=opts, providers=providers)
    except ORT_ERRORS as e:
        raise InputError(path, "onnx", f"onnxruntime cannot load it: {first_line(e)}") from None


def first_line(e: Exception) -> str:
    """The first line of an exception's message, at most 300 characters (onnxruntime's span several)."""
    text = str(e).strip()
    return text.splitlines()[0][:300] if text else type(e).__name__


def _check_session(path: Path, spec: GraphSpec, sess: ort.InferenceSession, provider: str) -> None:
    if provider not in sess.get_providers():
        raise InputError(path, "provider", f"onnxruntime fell back to {sess.get_providers()} instead of {provider}")
    for kind, declared, actual in (("inputs", spec.inputs, sess.get_inputs()),
                                   ("outputs", spec.outputs, sess.get_outputs())):
        names = [a.name for a in actual]
        if names != [t.name for t in declared]:
            raise InputError(path, kind, f"the graph's {kind} are {names}, {MANIFEST_FILE} graphs.{spec.name} "
                                         f"names {[t.name for t in declared]}")
        for t, a in zip(declared, actual):
            dtype = _ORT_DTYPES.get(a.type, a.type)
            if dtype != t.dtype:
                raise InputError(path, f"{kind}.{t.name}.dtype",
                                 f"the graph has {dtype}, {MANIFEST_FILE} says {t.dtype}")
            shape = tuple(d if isinstance(d, int) else (d or "?") for d in a.shape)
            if len(shape) != len(t.shape) or any(
                    (isinstance(e, int) and d != e) or (isinstance(e, str) and isinstance(d, int))
                    for d, e in zip(shape, t.shape)):
                raise InputError(path, f"{kind}.{t.name}.shape",
                                 f"the graph has {_fmt(shape)}, {MANIFEST_FILE} graphs.{spec.name} "
                                 f"says {_fmt(t.shape)}")


def _fmt(shape) -> str:
    """A shape for a one-line message: axis names come from the file, so they are escaped."""
    return "[" + ", ".join("*" if d is None else printable(str(d)) for d in shape) + "]"


# ---- external data, found without the onnx package -------------------------------------------------------------
# Where the ONNX schema (onnx/onnx.proto) holds a TensorProto: message -> {field number: message of that field}.
# A tensor elsewhere would be a field these messages do not define, which onnxruntime ignores.
_PROTO_CHILDREN = {
    "ModelProto": {7: "GraphProto", 20: "TrainingInfoProto", 25: "FunctionProto"},
    "GraphProto": {1: "NodeProto", 5: "TensorProto", 15: "SparseTensorProto"},
    "NodeProto": {5: "AttributeProto"},
    "AttributeProto": {5: "TensorProto", 6: "GraphProto", 10: "TensorProto", 11: "GraphProto",
                       22: "SparseTensorProto", 23: "SparseTensorProto"},
    "TrainingInfoProto": {1: "GraphProto", 3: "GraphProto"},
    "FunctionProto": {7: "NodeProto", 11: "AttributeProto"},
    "SparseTensorProto": {1: "TensorProto", 2: "TensorProto"},
    "TensorProto": {},
}
_TENSOR_NAME, _TENSOR_EXTERNAL_DATA, _TENSOR_DATA_LOCATION, _LOCATION_EXTERNAL = 8, 13, 14, 1


def external_tensor(data: bytes) -> str | None:
    """The name of the first tensor of a serialised ONNX model that keeps its values outside it (an
    `external_data` entry, or `data_location` EXTERNAL), or None if there is none.

    It reads the protobuf wire format along every path on which the schema holds a tensor (initializers, sparse
    initializers, node attributes, subgraphs of If/Loop/Scan, functions, training graphs): onnx is not a runtime
    dependency, and the check must not rest on what one onnxruntime version happens to refuse (1.32 loads
    external data that lies beside the model, which the manifest's hash does not cover). Raises ValueError for
    bytes that are not protobuf."""
    view = memoryview(data)
    stack = [("ModelProto", 0, len(view))]
    while stack:  # depth first in file order; not recursive, as subgraphs may nest as deep as the file is long
        message, start, end = stack.pop()
        children = _PROTO_CHILDREN[message]
        name, external, inner = "", False, []
        for number, wire, value in _proto_fields(view, start, end):
            if number in children and wire == 2:
                inner.append((children[number], *value))
            elif message == "TensorProto":
                if number == _TENSOR_EXTERNAL_DATA or (number == _TENSOR_DATA_LOCATION and wire == 0
                                                       and value == _LOCATION_EXTERNAL):
                    external = True
                elif number == _TENSOR_NAME and wire == 2:
                    name = bytes(view[value[0]:value[1]]).decode("utf-8", "replace")
        if external:
            return ascii(name)[1:-1][:80] or "(unnamed)"
        stack.extend(reversed(inner))
    return None


def _proto_fields(view: memoryview, start: int, end: int):
    """(field number, wire type, value) of each field of the message in view[start:end]; the value of a
    varint is the integer, of a length-delimited field its (start, end), of a fixed-size one None."""
    pos = start
    while pos < end:
        key, pos = _varint(view, pos, end)
        number, wire = key >> 3, key & 7
        if number == 0:
            raise ValueError(f"field number 0 at byte {pos}")
        if wire == 0:
            value, pos = _varint(view, pos, end)
        elif wire == 2:
            size, pos = _varint(view, pos, end)
            value = (pos, pos + size)
            pos += size
        elif wire in (1, 5):
            value = None
            pos += 8 if wire == 1 else 4
        else:  # 3 and 4 are the deprecated groups, which ONNX never writes; 6 and 7 do not exist
            raise ValueError(f"wire type {wire} at byte {pos}")
        if pos > end:
            raise ValueError(f"a field runs past the end of its message (byte {end})")
        yield number, wire, value


def _varint(view: memoryview, pos: int, end: int) -> tuple[int, int]:
    result = shift = 0
    while pos < end and shift < 70:
        byte = view[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if byte < 0x80:
            return result, pos
        shift += 7
    raise ValueError(f"a varint is truncated or longer than 10 bytes at byte {pos}")
