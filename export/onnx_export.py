"""Torch graph modules -> four self-contained ONNX files (dynamo exporter), each checked before it is trusted:
onnx's full checker, no external data, the dynamic axes named in the file, onnxruntime loads and runs it at
several track counts (T = 0 included)."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

from runtime.artifacts.contract import MIN_OPSET, ROWS_AXIS, TRACK_AXIS, graph_names_io
from export.dcn_onnx import DCN_TRANSLATION, MIN_DCN_OPSET
from runtime.artifacts.external_data import external_tensor
from runtime.core.errors import InputError
from runtime.tracking.model_config import ModelConfig

DEFAULT_OPSET = 18  # without deformable convolutions; with them MIN_DCN_OPSET (ONNX DeformConv)
# torch.export may specialise a dynamic axis whose example size is 0 or 1 to that constant (the file then has a
# fixed size where T should be); an example of 3 keeps it symbolic, and check_graph verifies the name.
EXAMPLE_TRACKS = 3
CHECK_TRACKS = (0, 1, 5)  # track counts onnxruntime must run after export
# Inputs (per graph) whose first axis is the track count T; outputs whose first axis is T or N = Q + T.
_TRACK_INPUTS = {"decoder": ("track_query", "track_ref"), "lmm": ("query", "transform"),
                 "track_embedding": ("query",)}
_ROW_AXIS = {"decoder": ROWS_AXIS, "lmm": TRACK_AXIS, "track_embedding": TRACK_AXIS}


class ExportCheckError(Exception):
    """An exported graph failed a check: a bug of the exporter or the model, not of the user's input."""


def default_opset(cfg: ModelConfig) -> int:
    """The opset an export uses when none is asked for: DeformConv exists from opset 19."""
    return MIN_DCN_OPSET if cfg.dcn_stages else DEFAULT_OPSET


def check_opset(opset: int, cfg: ModelConfig | None = None) -> None:
    """Refuse an opset the exporter cannot write correctly; with cfg, also one too old for its ops."""
    if cfg is not None and cfg.dcn_stages and opset < MIN_DCN_OPSET:
        raise InputError("<command line>", "--opset",
                         f"{opset} is too old for this model: its deformable convolutions (config.dcn_stages "
                         f"{list(cfg.dcn_stages)}) export as ONNX DeformConv, which needs opset {MIN_DCN_OPSET} "
                         "or newer")
    if opset < MIN_OPSET:
        raise InputError("<command line>", "--opset",
                         f"{opset} is not supported: the dynamo exporter writes an invalid Split below opset "
                         f"{MIN_OPSET} without raising; use {MIN_OPSET} or higher")
    if opset > onnx.defs.onnx_opset_version():
        raise InputError("<command line>", "--opset",
                         f"{opset} is newer than this onnx ({onnx.__version__}) knows "
                         f"({onnx.defs.onnx_opset_version()})")


def example_inputs(graphs: dict, cfg: ModelConfig, num_tracks: int = EXAMPLE_TRACKS, seed: int = 0) -> dict:
    """graph name -> tuple of example tensors in ONNX input order; the decoder's features come from the backbone."""
    g = torch.Generator().manual_seed(seed)
    v, c = cfg.num_cams, cfg.embed_dims
    images = torch.randint(0, 256, (v, cfg.image_height, cfg.image_width, 3), dtype=torch.uint8, generator=g)
    with torch.no_grad():
        feats = tuple(f.contiguous() for f in graphs["backbone"](images))
    model_to_img = torch.eye(4).repeat(v, 1, 1) + 0.1 * torch.randn(v, 4, 4, generator=g)  # [V, 4, 4]
    track_query = torch.randn(num_tracks, c, generator=g)  # [T, C]
    track_ref = torch.rand(num_tracks, 3, generator=g) * 0.9 + 0.05  # [T, 3]
    transform = torch.cat([torch.tensor([1.0, 0, 0, 0, 1, 0]).repeat(num_tracks, 1),
                           torch.randn(num_tracks, 3, generator=g)], dim=1)  # [T, 9]
    return {"backbone": (images,),
            "decoder": feats + (model_to_img, track_query, track_ref),
            "lmm": (track_query, transform),
            "track_embedding": (track_query,)}


def _dynamic_shapes(name: str, input_names: tuple) -> tuple | None:
    if name == "backbone":
        return None
    t = torch.export.Dim(TRACK_AXIS, min=0)
    return tuple({0: t} if n in _TRACK_INPUTS[name] else None for n in input_names)


def _takes_varargs(module: torch.nn.Module) -> bool:
    params = inspect.signature(module.forward).parameters.values()
    return any(p.kind is inspect.Parameter.VAR_POSITIONAL for p in params)


def export_graph(name: str, module: torch.nn.Module, args: tuple, path: Path, cfg: ModelConfig, opset: int) -> None:
    """Export one graph into `path` (a single file) and rename the decoder's row axis to N."""
    input_names, output_names = graph_names_io(cfg.fpn_levels)[name]
    dynamic = _dynamic_shapes(name, input_names)
    if dynamic is not None and _takes_varargs(module):
        dynamic = (dynamic,)  # forward(*inputs) (the decoder): the specs of all inputs sit in one tuple
    torch.onnx.export(module.eval(), args, str(path), dynamo=True, opset_version=opset, external_data=False,
                      input_names=list(input_names), output_names=list(output_names),
                      dynamic_shapes=dynamic, verbose=False, optimize=True,
                      custom_translation_table=DCN_TRANSLATION)  # the project's DCNv2 op -> DeformConv
    model = onnx.load(str(path))
    if name in _ROW_AXIS:
        # The exporter names the decoder's row axis after its expression ("T + 100"); the manifest says N.
        for out in model.graph.output:
            dim = out.type.tensor_type.shape.dim[0]
            if dim.dim_param:
                dim.dim_param = _ROW_AXIS[name]
    onnx.save_model(model, str(path), save_as_external_data=False)


def fit_ir_version(path: Path) -> int:
    """Load with onnxruntime; if it refuses the file's IR version, lower the ir_version field to what it
    accepts (valid while that is still >= the minimum the opset needs). Returns the file's IR version."""
    try:
        ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        return onnx.load(str(path), load_external_data=False).ir_version
    except Exception as e:  # noqa: BLE001 - pybind error types; the message says what was refused
        found = re.search(r"max supported IR version: (\d+)", str(e))
        if not found:
            raise ExportCheckError(f"{path.name}: onnxruntime {ort.__version__} cannot load it: "
                                   f"{str(e)[:300]}") from None
        supported = int(found.group(1))
    model = onnx.load(str(path))
    needed = onnx.helper.find_min_ir_version_for(list(model.opset_import))
    if supported < needed:
        raise ExportCheckError(f"{path.name}: onnxruntime {ort.__version__} reads IR <= {supported}, "
                               f"opset needs IR >= {needed}")
    model.ir_version = supported
    onnx.save_model(model, str(path), save_as_external_data=False)
    ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return supported


def check_graph(name: str, path: Path, cfg: ModelConfig, args: tuple) -> None:
    """Every check a graph passes before the manifest names it; raises ExportCheckError."""
    def fail(problem: str):
        raise ExportCheckError(f"{path.name}: {problem}")

    outside = external_tensor(path.read_bytes())  # the runtime's own check, so both refuse the same files
    if outside is not None:  # (first: onnx's full check cannot infer shapes through external tensors)
        fail(f"tensor {outside} uses external data; every graph must be one self-contained file")
    try:
        onnx.checker.check_model(str(path), full_check=True)
    except onnx.checker.ValidationError as e:
        fail(f"onnx.checker: {str(e).splitlines()[0]}")
    model = onnx.load(str(path), load_external_data=False)
    input_names, output_names = graph_names_io(cfg.fpn_levels)[name]
    got_in = [i.name for i in model.graph.input]
    got_out = [o.name for o in model.graph.output]
    if got_in != list(input_names) or got_out != list(output_names):
        fail(f"names {got_in} -> {got_out}, the graph contract says {list(input_names)} -> {list(output_names)}")
    for i in model.graph.input:
        dims = [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim]
        track = name in _TRACK_INPUTS and i.name in _TRACK_INPUTS[name]
        if track and dims[0] != TRACK_AXIS:
            fail(f"input {i.name} axis 0 is {dims[0]!r}, expected the dynamic axis {TRACK_AXIS!r}")
        if any(isinstance(d, str) for d in (dims[1:] if track else dims)):
            fail(f"input {i.name} has an unexpected dynamic axis: {dims}")
    for o in model.graph.output:
        dims = [d.dim_param or d.dim_value for d in o.type.tensor_type.shape.dim]
        if name in _ROW_AXIS and dims[0] != _ROW_AXIS[name]:
            fail(f"output {o.name} axis 0 is {dims[0]!r}, expected {_ROW_AXIS[name]!r}")
    _check_runs(name, path, cfg, args, fail)


def _check_runs(name: str, path: Path, cfg: ModelConfig, args: tuple, fail) -> None:
    """onnxruntime runs the graph; at T = 0, 1, 5 the row axis follows T (the track count is really dynamic)."""
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    input_names, _ = graph_names_io(cfg.fpn_levels)[name]
    example = {n: a.numpy() for n, a in zip(input_names, args)}
    counts = CHECK_TRACKS if name in _TRACK_INPUTS else (None,)
    for t in counts:
        feed = example if t is None else {
            n: (np.resize(a, (t,) + a.shape[1:]) if n in _TRACK_INPUTS[name] else a) for n, a in example.items()}
        try:
            outs = sess.run(None, feed)
        except Exception as e:  # noqa: BLE001
            fail(f"onnxruntime fails at T={t}: {str(e).splitlines()[0][:300]}")
        if not all(np.all(np.isfinite(o)) for o in outs):
            fail(f"non-finite output at T={t}")
        if t is not None:
            rows = t + (cfg.num_queries if name == "decoder" else 0)
            if any(o.shape[0] != rows for o in outs):
                fail(f"at T={t} the outputs have {[o.shape[0] for o in outs]} rows, expected {rows}")


def export_graphs(model, cfg: ModelConfig, out_dir: Path, opset: int | None = None, progress=None) -> dict:
    """Export and check the four graphs of `model` into out_dir -> {graph name: IR version of its file}.
    opset None: default_opset(cfg)."""
    opset = default_opset(cfg) if opset is None else opset
    check_opset(opset, cfg)
    model.eval()
    graphs = model.graph_modules()
    examples = example_inputs(graphs, cfg)
    ir_versions = {}
    for name, module in graphs.items():
        path = Path(out_dir) / f"{name}.onnx"
        export_graph(name, module, examples[name], path, cfg, opset)
        ir_versions[name] = fit_ir_version(path)
        check_graph(name, path, cfg, examples[name])
        if progress is not None:
            progress(name)
    return ir_versions
