"""FLOPs of an ONNX graph from its shapes, and the machine's fp32 matmul peak in onnxruntime (not a test).

A multiply-add counts 2 FLOPs; only Conv, DeformConv (its convolution; the bilinear sampling is not counted),
MatMul and Gemm are counted (they are all but a fraction of a percent of a ResNet + FPN). Shapes come from onnx
shape inference, so the graph needs static input shapes.
"""

from __future__ import annotations

import math
import time

import numpy as np
import onnx
from onnx import TensorProto, helper


def graph_flops(model: onnx.ModelProto) -> int:
    """2 x the multiply-adds of every Conv, DeformConv, MatMul and Gemm node of `model` (a QDQ graph's too: its Conv
    weights come through DequantizeLinear, whose output shape is inferred)."""
    inferred = onnx.shape_inference.infer_shapes(model)
    graph = inferred.graph
    shapes = {t.name: list(t.dims) for t in graph.initializer}
    for v in list(graph.input) + list(graph.value_info) + list(graph.output):
        dims = v.type.tensor_type.shape.dim
        shapes[v.name] = [d.dim_value if d.HasField("dim_value") else None for d in dims]

    def shape(node, name: str) -> list[int]:
        s = shapes.get(name)
        if s is None or any(d is None for d in s):
            raise ValueError(f"{node.op_type} node {node.name or node.output[0]!r}: no static shape for {name!r}")
        return s

    macs = 0
    for node in graph.node:
        if node.op_type in ("Conv", "DeformConv"):  # both take the weight as their second input
            weight = shape(node, node.input[1])  # [C_out, C_in / group, k...]
            macs += math.prod(shape(node, node.output[0])) * math.prod(weight[1:])  # [N, C_out, spatial...]
        elif node.op_type == "MatMul":
            a = shape(node, node.input[0])  # [..., M, K] (or [K])
            macs += math.prod(shape(node, node.output[0])) * a[-1]
        elif node.op_type == "Gemm":
            a = shape(node, node.input[0])  # [M, K], or [K, M] with transA
            trans_a = next((attr.i for attr in node.attribute if attr.name == "transA"), 0)
            macs += math.prod(shape(node, node.output[0])) * (a[0] if trans_a else a[1])
    return 2 * macs


def matmul_model(n: int) -> onnx.ModelProto:
    """One fp32 MatMul of two [n, n] inputs."""
    a = helper.make_tensor_value_info("a", TensorProto.FLOAT, [n, n])
    b = helper.make_tensor_value_info("b", TensorProto.FLOAT, [n, n])
    c = helper.make_tensor_value_info("c", TensorProto.FLOAT, [n, n])
    graph = helper.make_graph([helper.make_node("MatMul", ["a", "b"], ["c"])], "matmul", [a, b], [c])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def matmul_peak(threads: int, n: int = 2048, repeats: int = 5) -> float:
    """FLOP/s of onnxruntime's fp32 MatMul of [n, n] x [n, n] at `threads` intra-op threads, the best of repeats
    (a peak: what the kernel reaches when nothing gets in its way)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")  # as the runtime's sessions
    session = ort.InferenceSession(matmul_model(n).SerializeToString(), sess_options=opts,
                                   providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    feed = {"a": rng.standard_normal((n, n), dtype=np.float32), "b": rng.standard_normal((n, n), dtype=np.float32)}
    session.run(None, feed)  # warm-up
    return 2 * n ** 3 / min(repeat_seconds(lambda: session.run(None, feed), repeats))


def torch_matmul_peak(threads: int, n: int = 2048, repeats: int = 5) -> float:
    """FLOP/s of torch's fp32 matmul (MKL / oneDNN) of [n, n] x [n, n] at `threads` threads, best of repeats. On
    the 2-core Xeon here it reaches about 320 GFLOP/s where onnxruntime's MLAS MatMul reaches about 180."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        gen = torch.Generator().manual_seed(0)
        a, b = torch.randn(n, n, generator=gen), torch.randn(n, n, generator=gen)
        torch.mm(a, b)  # warm-up
        seconds = repeat_seconds(lambda: torch.mm(a, b), repeats)
    finally:
        torch.set_num_threads(before)
    return 2 * n ** 3 / min(seconds)


def repeat_seconds(call, repeats: int) -> list[float]:
    """Wall seconds of each of `repeats` calls of call()."""
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        seconds.append(time.perf_counter() - start)
    return seconds
