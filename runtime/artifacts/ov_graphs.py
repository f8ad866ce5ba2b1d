"""runtime.tracking.graphs.Graphs on OpenVINO's CPU plugin: the four exported graphs of a verified artifacts
directory, each compiled from exactly the bytes the manifest hashed, at a precision that is always chosen here
and read back from the compiled model, never left to OpenVINO's default (bf16 on CPUs that have it).

openvino is an optional extra (pip install "startrack[openvino]"): it is imported when OvGraphs is made."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.artifacts.checked_graphs import CheckedGraphs
from runtime.artifacts.contract import GraphSpec
from runtime.artifacts.graph_io import check_io
from runtime.artifacts.manifest import read_manifest
from runtime.core.errors import InputError
from runtime.tracking.graphs import GRAPH_NAMES

PRECISION_HINTS = ("auto", "f32", "bf16")
# The graphs that auto (on a CPU with native bf16) and bf16 compute in bf16. The decoder, LMM and track embedding
# stay f32: in bf16 they moved the decoder's logits three times as far and the latent state carried across frames
# (LMM, track embedding) by up to 0.04 instead of 1e-6 (docs/formats.md, Parity of each variant).
BF16_GRAPHS = ("backbone",)
INSTALL = 'pip install "startrack[openvino]"'
# OpenVINO element type names -> the numpy dtype names of the manifest (Type.to_dtype() says float16 for bf16)
_OV_DTYPES = {"f32": "float32", "u8": "uint8", "i64": "int64", "f64": "float64", "f16": "float16", "i32": "int32",
              "boolean": "bool"}


def import_openvino():
    """The openvino module, or a one-line InputError naming the extra to install."""
    try:
        import openvino
    except ImportError:
        raise InputError("<command line>", "--provider",
                         f"openvino: the openvino package is not installed; {INSTALL}") from None
    return openvino


def cpu_has_bf16(core) -> bool:
    """Whether this CPU computes bf16 natively (AMX or AVX512-BF16): OpenVINO then lists BF16 among its CPU
    optimization capabilities."""
    return "BF16" in core.get_property("CPU", "OPTIMIZATION_CAPABILITIES")


def plan_precision(hint: str, native_bf16: bool) -> dict:
    """graph name -> "f32" | "bf16" for a --precision-hint: auto puts BF16_GRAPHS in bf16 where the CPU has it
    natively, else f32; f32 is f32 throughout; bf16 is auto that refuses (InputError) a CPU without native bf16."""
    if hint not in PRECISION_HINTS:
        raise InputError("<command line>", "--precision-hint", f"unknown hint {hint!r}, expected one of "
                                                               f"{list(PRECISION_HINTS)}")
    if hint == "bf16" and not native_bf16:
        raise InputError("<command line>", "--precision-hint",
                         "bf16: this CPU does not compute bf16 natively (OpenVINO lists no BF16 among its "
                         "OPTIMIZATION_CAPABILITIES; that takes AMX or AVX512-BF16); use auto or f32")
    low = "bf16" if hint != "f32" and native_bf16 else "f32"
    return {g: low if g in BF16_GRAPHS else "f32" for g in GRAPH_NAMES}


def compile_config(precision: str, threads: int | None) -> dict:
    """The compile_model properties of one graph. One stream with `threads` threads (OpenVINO's default, all the
    cores, when None) for the latency of one frame at a time. CPU pinning off: pinned, OpenVINO binds one thread
    of each graph to the first core of the process's mask, so `infer --jobs N --threads 1` would put every job
    on core 0, and the prefetch thread's decode could not move a pinned thread aside."""
    config = {"INFERENCE_PRECISION_HINT": precision, "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
              "ENABLE_CPU_PINNING": False}
    if threads is not None:
        config["INFERENCE_NUM_THREADS"] = int(threads)
    return config


def ov_message(e: Exception) -> str:
    """The line of an OpenVINO exception that says what went wrong (its last; the first ones name source
    files), at most 300 characters."""
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    return lines[-1][:300] if lines else type(e).__name__


def compile_graph(core, path: Path, spec: GraphSpec, data: bytes, precision: str, threads: int | None):
    """The CompiledModel of one graph's verified bytes at `precision` ("f32" | "bf16"), checked against the
    manifest (names, dtypes, shapes) and refused when OpenVINO reads back another precision than was asked.
    An int8 graph is refused: its quantisation is onnxruntime's."""
    if spec.precision != "fp32":
        raise InputError(path, "precision", f"{spec.precision}: --provider openvino runs fp32 artifacts; run this "
                                            "one with onnxruntime (--provider cpu)")
    try:
        compiled = core.compile_model(core.read_model(data), "CPU", compile_config(precision, threads))
    except RuntimeError as e:
        raise InputError(path, "onnx", f"OpenVINO cannot load it: {ov_message(e)}") from None
    check_io(path, spec, "inputs", _described(compiled.inputs, spec.inputs))
    check_io(path, spec, "outputs", _described(compiled.outputs, spec.outputs))
    got = compiled_precision(compiled)
    if got != precision:
        raise InputError(path, "INFERENCE_PRECISION_HINT", f"OpenVINO compiled the graph at {got}, {precision} "
                                                           "was asked")
    return compiled


def compiled_precision(compiled) -> str:
    """The inference precision a CompiledModel reads back: "f32" | "bf16" | ..."""
    return compiled.get_property("INFERENCE_PRECISION_HINT").get_type_name()


def _described(ports, declared: tuple) -> list[tuple[str, str, tuple]]:
    """(name, numpy dtype name, shape) of each port, as graph_io.check_io takes them: the manifest's name where
    the port carries it among its names; dynamic axes None."""
    wanted = [t.name for t in declared] + [None] * len(ports)
    out = []
    for port, name in zip(ports, wanted):
        dtype = port.get_element_type().get_type_name()
        shape = tuple(d.get_length() if d.is_static else None for d in port.get_partial_shape())
        out.append((name if name in port.get_names() else port.get_any_name(), _OV_DTYPES.get(dtype, dtype), shape))
    return out


class OvGraphs(CheckedGraphs):
    """One OpenVINO CompiledModel (and infer request) per graph on the CPU, compiled once after the manifest has
    been verified, at the precision plan_precision chose for `precision_hint`; every run is checked as
    CheckedGraphs says. `precision` is what each compiled model reads back."""

    backend = "OpenVINO"
    errors = (RuntimeError,)
    message = staticmethod(ov_message)

    def __init__(self, artifacts_dir: str | Path, threads: int | None = None, precision_hint: str = "auto"):
        ov = import_openvino()
        core = ov.Core()
        native = cpu_has_bf16(core)
        plan = plan_precision(precision_hint, native)

        def open_graph(path: Path, spec: GraphSpec, data: bytes):
            return compile_graph(core, path, spec, data, plan[spec.name], threads)

        super().__init__(read_manifest(artifacts_dir, provider="openvino", open_graph=open_graph))
        self.precision_hint, self.native_bf16 = precision_hint, native
        self.version = ov.__version__.split("-")[0]
        compiled = self.manifest.sessions
        self._precision = {g: compiled_precision(c) for g, c in compiled.items()}
        self.threads = int(compiled["backbone"].get_property("INFERENCE_NUM_THREADS"))
        self._requests = {g: c.create_infer_request() for g, c in compiled.items()}

    @property
    def precision(self) -> dict:
        """graph name -> "f32" | "bf16", as each compiled model reads it back."""
        return dict(self._precision)

    @property
    def variant(self) -> str:
        """"bf16" when any graph computes in bf16 (parity then judges it at the bf16 bounds), else "fp32"."""
        return "bf16" if "bf16" in self._precision.values() else "fp32"

    def summary(self) -> str:
        """One line: the version, threads, hint and each graph's precision."""
        each = ", ".join(f"{g} {p}" for g, p in self._precision.items())
        native = "native bf16" if self.native_bf16 else "no native bf16"
        return (f"openvino {self.version} on CPU ({native}), {self.threads} threads, precision hint "
                f"{self.precision_hint}: {each}")

    def _infer(self, graph: str, feed: dict) -> list[np.ndarray]:
        result = self._requests[graph].infer(feed)  # copies of the outputs (share_outputs=False)
        return [result[t.name] for t in self.manifest.graphs[graph].outputs]
