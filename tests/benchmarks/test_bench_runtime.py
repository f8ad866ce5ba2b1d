"""The benchmark's own pieces, without timing anything: the FLOP counter on hand-built ONNX graphs, the busy
check, and the table on hand-made numbers."""

import sys
from pathlib import Path

import numpy as np
import pytest
from onnx import TensorProto, helper, numpy_helper

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from bench_runtime import GOAL_FPS, format_report, machine_busy, report_rows  # noqa: E402
from flops import graph_flops, matmul_model  # noqa: E402


def model(nodes, inputs, outputs, initializers=()):
    graph = helper.make_graph(nodes, "g", inputs, outputs, initializer=list(initializers))
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def value(name, shape):
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)


def weight(name, shape):
    return numpy_helper.from_array(np.zeros(shape, np.float32), name)


def test_one_conv_counts_two_flops_per_multiply_add():
    # [2, 3, 8, 8] -> 4 channels, 3x3, stride 2, pad 1: output [2, 4, 4, 4]; each output sums 3 x 3 x 3 products
    conv = helper.make_node("Conv", ["x", "w"], ["y"], kernel_shape=[3, 3], strides=[2, 2], pads=[1, 1, 1, 1])
    m = model([conv], [value("x", [2, 3, 8, 8])], [value("y", None)], [weight("w", [4, 3, 3, 3])])
    assert graph_flops(m) == 2 * (2 * 4 * 4 * 4) * (3 * 3 * 3)


def test_a_deform_conv_counts_its_convolution():
    # DeformConv(X, W, offset, B, mask), opset 19: [1, 4, 6, 6] -> 5 channels, 3x3, pad 1: output [1, 5, 6, 6]
    dcn = helper.make_node("DeformConv", ["x", "w", "offset", "", "mask"], ["y"], kernel_shape=[3, 3],
                           pads=[1, 1, 1, 1])
    m = model([dcn], [value("x", [1, 4, 6, 6]), value("offset", [1, 18, 6, 6]), value("mask", [1, 9, 6, 6])],
              [value("y", None)], [weight("w", [5, 4, 3, 3])])
    m.opset_import[0].version = 19
    assert graph_flops(m) == 2 * (5 * 6 * 6) * (4 * 3 * 3)


def test_a_grouped_conv_counts_only_its_group_s_inputs():
    conv = helper.make_node("Conv", ["x", "w"], ["y"], kernel_shape=[1, 1], group=2)
    m = model([conv], [value("x", [1, 6, 5, 5])], [value("y", None)], [weight("w", [8, 3, 1, 1])])
    assert graph_flops(m) == 2 * (8 * 5 * 5) * 3


def test_matmul_and_gemm_flops():
    # batched [2, 5, 7] x [7, 3] -> [2, 5, 3]: 30 outputs of 7 products
    mm = helper.make_node("MatMul", ["a", "b"], ["c"])
    m = model([mm], [value("a", [2, 5, 7])], [value("c", None)], [weight("b", [7, 3])])
    assert graph_flops(m) == 2 * 30 * 7
    gemm = helper.make_node("Gemm", ["a", "b"], ["c"], transA=1)  # a is [K, M] = [4, 6], b [4, 9]
    m = model([gemm], [value("a", [4, 6])], [value("c", None)], [weight("b", [4, 9])])
    assert graph_flops(m) == 2 * 6 * 9 * 4
    assert graph_flops(matmul_model(16)) == 2 * 16 ** 3


def test_a_dynamic_shape_is_refused_not_guessed():
    mm = helper.make_node("MatMul", ["a", "b"], ["c"])
    m = model([mm], [value("a", ["T", 7])], [value("c", None)], [weight("b", [7, 3])])
    with pytest.raises(ValueError, match="no static shape"):
        graph_flops(m)


@pytest.mark.parametrize("load, busy", [(0.0, False), (0.5, False), (0.51, True), (3.2, True)])
def test_the_busy_check(load, busy):
    line = machine_busy(load)
    assert (line is not None) == busy
    if busy:
        assert line.startswith(f"machine busy: load average {load:.2f} > 0.5")


def hand_made() -> dict:
    step = {"step_ms": 50.0, "emit_ms": 0.5, "tracks": [3, 9], "backbone_ms": 30.0, "decoder_ms": 10.0,
            "lmm_ms": 2.0, "track_embedding_ms": 1.0, "graphs_ms": 43.0}
    e2e = {"wall_ms": 40.0, "graphs_ms": 38.0, "host_share": 0.05, "cpu_ms": 70.0, "fps": 25.0,
           "fps_overall": 24.0, "json_ms_per_frame": 0.2}
    return {"preset": "tiny", "threads": 2, "model": "shipped", "input": "192x352", "scene": "450x800, 5 frames",
            "preprocessing": {"parallel_ms": 10.0, "serial_ms": 20.0,
                              "reduced": {"full_ms": 20.0, "reduced2_ms": 8.0, "ratio": 0.4,
                                          "mean_abs_pixel_diff": 0.5}},
            "step": {1: dict(step, step_ms=80.0), 2: step}, "eager": dict(step, step_ms=100.0),
            "decoder_at_t": {0: 4.0, 50: 6.0, 200: 11.0, 500: 22.0},
            "io_binding": {"numpy_ms": 40.0, "iobinding_ms": 41.0, "ratio": 1.025, "same_outputs": True},
            "int8": "skipped: no --int8 DIR", "gflops": {"backbone_gflop_per_frame": 10.4, "achieved_gflops": 100.0,
                                                       "peak_gflops": 200.0, "of_peak": 0.5,
                                                       "peak_torch_gflops": 200.0, "peak_onnxruntime_gflops": 150.0},
            "end_to_end": {"prefetch_on": e2e, "prefetch_off": dict(e2e, wall_ms=50.0, fps=20.0, host_share=0.24)}}


def test_the_table_on_hand_made_numbers():
    rows = dict(report_rows(hand_made()))
    assert rows["preprocessing parallel / serial decode"] == "10.0 ms / 20.0 ms (0.50x)"
    assert rows["  backbone"] == "30.0 ms (60 %)"
    assert rows["  lmm (x2)"] == "2.0 ms (4 %)"
    assert rows["  host in step (lifecycle, emit)"] == "7.0 ms (14 %)"
    assert rows["decoder at T = 0 / 50 / 200 / 500"] == "4.0 / 6.0 / 11.0 / 22.0 ms"
    assert rows["Tracker.step eager / onnxruntime"] == "100.0 ms / 50.0 ms (onnxruntime at 0.50 of eager)"
    assert rows["Tracker.step fp32 / int8"] == "skipped: no --int8 DIR"
    assert rows["Tracker.step 1 / 2 threads"] == "80.0 ms / 50.0 ms (1.60x)"
    assert rows["backbone GFLOP/s (achieved / fp32 MatMul peak)"] == \
        "100.0 / 200.0 = 0.50 of peak (10.4 GFLOP a frame; MatMul peak of torch 200, of onnxruntime 150)"
    assert rows["end to end, prefetch on, 2 threads"].startswith(f"25.0 fps (meets the goal of {GOAL_FPS:.0f}; ")
    assert rows["end to end, prefetch off, 2 threads"].startswith("20.0 fps (below the goal")
    assert rows["  preprocessing share, prefetch off"] == "20 %"
    assert rows["  JSON writing"] == "0.20 ms a frame (0.40 %)"


def test_the_table_reads_numbers_back_from_json_keys():
    """--json turns the integer keys (threads, T) into strings; the table reads either."""
    import json

    r = json.loads(json.dumps(hand_made()))
    assert format_report([r]) == format_report([hand_made()])
    assert format_report([r]).splitlines()[0] == "== tiny =="


def test_the_table_of_an_openvino_run_names_it_and_its_precision():
    skipped = "skipped: onnxruntime's, not measured with --provider openvino"
    r = dict(hand_made(), provider="openvino", io_binding=skipped, int8=skipped,
             precision={"backbone": "bf16", "decoder": "f32", "lmm": "f32", "track_embedding": "f32"},
             onnxruntime_step=dict(hand_made()["step"][2], step_ms=100.0, backbone_ms=60.0))
    rows = dict(report_rows(r))
    assert rows["openvino precision"] == "backbone bf16, decoder f32, lmm f32, track_embedding f32"
    assert rows["Tracker.step, openvino 2 threads"] == "50.0 ms (T 3-9)"
    assert rows["Tracker.step eager / openvino"] == "100.0 ms / 50.0 ms (openvino at 0.50 of eager)"
    assert rows["Tracker.step onnxruntime / openvino"] == "100.0 ms / 50.0 ms (2.00x; backbone 60.0 / 30.0 ms)"
    assert rows["backbone+decoder IO binding / numpy"] == rows["Tracker.step fp32 / int8"] == skipped


def test_the_backend_columns_show_both_decodes_against_the_graphs_floor_and_an_absent_column_says_why():
    e2e = {"wall_ms": 40.0, "graphs_ms": 30.0, "fps": 25.0}
    r = dict(hand_made(), backends={
        "onnxruntime fp32": {"floor_ms": 30.0, "exact": dict(e2e, fps=20.0, wall_ms=50.0), "reduced": e2e},
        "OpenVINO bf16": "absent: this CPU has no native bf16 (AMX or AVX512-BF16)"})
    rows = dict(report_rows(r))
    assert rows["end to end, onnxruntime fp32"] == ("graphs alone 33.3 fps; exact 20.0 fps (0.60 of the floor); "
                                                   "reduced 25.0 fps (0.75 of the floor)")
    assert rows["end to end, OpenVINO bf16"] == "absent: this CPU has no native bf16 (AMX or AVX512-BF16)"


def test_every_backend_column_runs_end_to_end_on_the_shipped_model_with_both_decodes(tmp_path):
    import openvino
    from bench_runtime import time_backends

    from runtime.artifacts.ort_graphs import OrtGraphs
    from runtime.artifacts.ov_graphs import cpu_has_bf16
    from runtime.tracking.preprocess import model_to_world, preprocess_frame
    from runtime.scenes.reader import read_scene
    from runtime.scenes.synth import write_scene
    from runtime.tracking.thresholds import TrackerThresholds

    shipped = Path(__file__).resolve().parents[2] / "artifacts" / "tiny"
    scene = read_scene(write_scene(tmp_path / "scenes", 0, 0, 4, 800, 450))
    config = OrtGraphs(shipped).config
    frames = [(f, *preprocess_frame(scene, f, config), model_to_world(scene, f, config)) for f in scene.frames]
    out = time_backends(shipped, None, 1, scene, frames, TrackerThresholds(), tmp_path / "bench")
    assert list(out) == ["onnxruntime fp32", "onnxruntime int8", "OpenVINO f32", "OpenVINO bf16"]
    assert out["onnxruntime int8"] == "absent: no --int8 DIR"
    measured = ["onnxruntime fp32", "OpenVINO f32"] + (["OpenVINO bf16"] if cpu_has_bf16(openvino.Core()) else [])
    for column in measured:
        for decode in ("exact", "reduced"):
            e = out[column][decode]
            assert e["decode"] == decode and e["fps"] > 0 and e["wall_ms"] > 0
        assert out[column]["floor_ms"] > 0
    if "OpenVINO bf16" in measured:
        assert out["OpenVINO bf16"]["precision"]["backbone"] == "bf16"
        assert out["OpenVINO f32"]["precision"]["backbone"] == "f32"
    else:
        assert out["OpenVINO bf16"].startswith("absent: this CPU has no native bf16")
