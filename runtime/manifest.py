"""The artifacts manifest (format startrack.artifacts/1): reading it and verifying every claim it makes
(graph files, hashes, config, thresholds, and the names/dtypes/shapes of each onnxruntime session).

Everything here is numpy + onnxruntime + json so a deployment can verify artifacts without torch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import onnxruntime as ort

from runtime.errors import InputError
from runtime.fields import Fields, file_sha256, load_json
from runtime.graphs import (BACKBONE_INPUTS, DECODER_EXTRA_INPUTS, DECODER_OUTPUTS, GRAPH_NAMES, LMM_INPUTS,
                            LMM_OUTPUTS, TRACK_EMBEDDING_INPUTS, TRACK_EMBEDDING_OUTPUTS, feature_names)
from runtime.model_config import BOX_CODE_SIZE, ModelConfig
from runtime.tracker import TrackerThresholds

MANIFEST_FORMAT = "startrack.artifacts/1"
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

    def to_dict(self) -> dict:
        return {"file": self.file, "sha256": self.sha256, "inputs": [t.to_dict() for t in self.inputs],
                "outputs": [t.to_dict() for t in self.outputs]}


@dataclass(frozen=True)
class Manifest:
    """A verified manifest; `sessions` holds the onnxruntime session of each graph, created once here."""

    root: Path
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
    """Read DIR/manifest.json and verify it: everything that needs no onnxruntime first (format, fields, config,
    thresholds, files, hashes, shapes against the config), then load each graph once and compare its session."""
    root = Path(artifacts_dir)
    providers = provider_list(provider)
    if not root.is_dir():
        raise InputError(root, "directory", "not an artifacts directory")
    path = root / MANIFEST_FILE
    data = load_json(path)
    m = Fields(path)
    m.mapping(data, "<root>")
    fmt = m.get(data, "format")
    if fmt != MANIFEST_FORMAT:
        m.fail("format", f"unknown format {fmt!r}, expected {MANIFEST_FORMAT!r}")
    m.no_extra(data, set(_TOP_KEYS), "")
    for key in _TOP_KEYS:
        m.get(data, key)
    try:
        cfg = ModelConfig.from_dict(data["config"], source=str(path))
    except (TypeError, ValueError) as e:  # a value of the wrong kind that from_dict does not name
        m.fail("config", f"invalid ({e})")
    thresholds = TrackerThresholds.from_dict(data["thresholds"], source=str(path))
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
    graphs = {g: _read_graph(m, root, g, graphs_raw[g], cfg) for g in GRAPH_NAMES}
    _check_feature_shapes(m, graphs, cfg.fpn_levels)

    sessions = {g: _open_session(root / graphs[g].file, providers, threads) for g in GRAPH_NAMES}
    for g in GRAPH_NAMES:
        _check_session(root / graphs[g].file, graphs[g], sessions[g], providers[0])
    return Manifest(root, graphs, cfg.to_dict(), cfg, thresholds, opset, ir_version, dict(versions),
                    checkpoint_sha256, provider, sessions)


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


def _read_graph(m: Fields, root: Path, g: str, raw, cfg: ModelConfig) -> GraphSpec:
    where = f"graphs.{g}"
    m.mapping(raw, where)
    m.no_extra(raw, {"file", "sha256", "inputs", "outputs"}, where)
    file = m.string(m.get(raw, "file", where), f"{where}.file")
    if Path(file).name != file or file in (".", ".."):
        m.fail(f"{where}.file", f"{file!r} must be a plain file name inside the artifacts directory")
    sha = m.sha(m.get(raw, "sha256", where), f"{where}.sha256")
    in_names, out_names = graph_names_io(cfg.fpn_levels)[g]
    spec = GraphSpec(g, file, sha, _read_tensors(m, m.get(raw, "inputs", where), f"{where}.inputs", in_names),
                     _read_tensors(m, m.get(raw, "outputs", where), f"{where}.outputs", out_names))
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
    path = root / file
    if not path.is_file():
        raise InputError(path, "file", f"not found (named by {MANIFEST_FILE} {where}.file)")
    actual = file_sha256(path)
    if actual != sha:
        raise InputError(path, "sha256", f"file hashes to {actual[:16]}..., {MANIFEST_FILE} {where}.sha256 says "
                                         f"{sha[:16]}... (corrupted or replaced)")
    return spec


def _check_feature_shapes(m: Fields, graphs: dict, levels: int) -> None:
    produced = {t.name: t.shape for t in graphs["backbone"].outputs}
    for i, t in enumerate(graphs["decoder"].inputs[:levels]):
        if t.shape != produced[t.name]:
            m.fail(f"graphs.decoder.inputs[{i}].shape",
                   f"{_fmt(t.shape)} differs from the backbone's output {t.name} {_fmt(produced[t.name])}")


def _open_session(path: Path, providers: list, threads: int | None) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    if threads is not None:
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
    opts.log_severity_level = 3  # errors only: the warnings are about fused-node fallbacks, not the user's input
    # Four sessions run one after another: idle workers of one spinning for work would take the cores from
    # the next (measured: the tiny backbone 3x slower in the tracker loop than alone on 2 cores).
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(str(path), sess_options=opts, providers=providers)
    except Exception as e:  # onnxruntime raises several pybind types (InvalidProtobuf, InvalidGraph, Fail)
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(path, "onnx", f"onnxruntime cannot load it: {first[:300]}") from None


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
    return "[" + ", ".join("*" if d is None else str(d) for d in shape) + "]"
