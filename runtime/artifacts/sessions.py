"""onnxruntime sessions for the graphs: the provider, the thread settings, and the check of each
session's names, dtypes and shapes against the manifest."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import onnxruntime as ort
from onnxruntime.capi import onnxruntime_pybind11_state as _ort_state

from runtime.artifacts.contract import GraphSpec
from runtime.artifacts.graph_io import check_io
from runtime.core.errors import InputError

PROVIDERS = {"cpu": "CPUExecutionProvider", "cuda": "CUDAExecutionProvider"}
_ORT_DTYPES = {"tensor(float)": "float32", "tensor(uint8)": "uint8", "tensor(int64)": "int64",
               "tensor(double)": "float64", "tensor(float16)": "float16", "tensor(int32)": "int32",
               "tensor(bool)": "bool"}
# onnxruntime's own error types (pybind classes with no common base beside Exception)
ORT_ERRORS = tuple(v for v in vars(_ort_state).values() if isinstance(v, type) and issubclass(v, Exception))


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


def open_session(path: Path, data: bytes, providers: list, threads: int | None) -> ort.InferenceSession:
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


def check_session(path: Path, spec: GraphSpec, sess: ort.InferenceSession, provider: str) -> None:
    if provider not in sess.get_providers():
        raise InputError(path, "provider", f"onnxruntime fell back to {sess.get_providers()} instead of {provider}")
    for kind, actual in (("inputs", sess.get_inputs()), ("outputs", sess.get_outputs())):
        check_io(path, spec, kind, [(a.name, _ORT_DTYPES.get(a.type, a.type), tuple(a.shape)) for a in actual])


def ort_opener(provider: str, threads: int | None) -> Callable[[Path, GraphSpec, bytes], ort.InferenceSession]:
    """What read_manifest makes of each graph's verified bytes by default: an onnxruntime session on provider
    ('cpu' | 'cuda', refused at once when this build lacks it) with `threads` intra-op threads, checked against
    the manifest's names, dtypes and shapes."""
    providers = provider_list(provider)

    def open_graph(path: Path, spec: GraphSpec, data: bytes) -> ort.InferenceSession:
        sess = open_session(path, data, providers, threads)
        check_session(path, spec, sess, providers[0])
        return sess

    return open_graph
