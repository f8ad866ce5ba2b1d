"""runtime.artifacts.manifest.read_manifest: a good export verifies; each bad artifact is refused with the file and
field (corrupted or swapped graph, hash mismatch, missing file, unknown format, manifest that contradicts itself, a
config that the graphs do not have, a graph that is a link or keeps data outside itself); and at run time a graph
that fails or returns NaN is one line naming it."""

import json
import math
import os
import shutil

import numpy as np
import pytest
from artifact_builders import OTHER, TINY, as_format, cli, shared_tiny  # noqa: E402

from runtime.artifacts.manifest import read_manifest  # noqa: E402
from runtime.artifacts.ort_graphs import OrtGraphs  # noqa: E402
from runtime.core.errors import InputError  # noqa: E402
from runtime.core.regular_files import file_sha256  # noqa: E402
from runtime.tracking.thresholds import TrackerThresholds  # noqa: E402
from runtime.tracking.tracker import Tracker  # noqa: E402


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    return shared_tiny(tmp_path_factory)[1]


@pytest.fixture(scope="module")
def other_lmm(tmp_path_factory):
    """lmm.onnx of another config (C = 64): the same input and output names, other shapes."""
    import torch

    from export.onnx_export import example_inputs, export_graph
    from startrack_model.builder import build_model

    torch.manual_seed(0)
    graphs = build_model(OTHER).eval().graph_modules()
    path = tmp_path_factory.mktemp("other") / "lmm.onnx"
    export_graph("lmm", graphs["lmm"], example_inputs(graphs, OTHER)["lmm"], path, OTHER, 18)
    return path


@pytest.fixture
def artifacts(good, tmp_path):
    out = tmp_path / "artifacts"
    shutil.copytree(good, out)
    return out


def edit_manifest(artifacts, change):
    path = artifacts / "manifest.json"
    m = json.loads(path.read_text())
    change(m)
    path.write_text(json.dumps(m))


def refused(artifacts) -> InputError:
    with pytest.raises(InputError) as e:
        read_manifest(artifacts)
    return e.value


def test_a_good_export_verifies_and_loads_once(good):
    m = read_manifest(good)
    assert m.config == TINY.to_dict() and m.model_config == TINY
    assert m.thresholds == TrackerThresholds()
    assert m.opset == 18 and m.provider == "cpu"
    assert list(m.sessions) == ["backbone", "decoder", "lmm", "track_embedding"]
    assert [i.name for i in m.sessions["decoder"].get_inputs()] == [
        "feat0", "feat1", "feat2", "model_to_img", "track_query", "track_ref"]
    graphs = OrtGraphs(good, threads=1)
    assert graphs.config == TINY.to_dict() and graphs.thresholds == TrackerThresholds()


def test_a_corrupted_graph_is_refused_by_its_hash(artifacts):
    path = artifacts / "decoder.onnx"
    data = bytearray(path.read_bytes())
    data[100:116] = bytes(b ^ 0xFF for b in data[100:116])
    path.write_bytes(bytes(data))
    e = refused(artifacts)
    assert (e.file, e.field) == (str(path), "sha256")


def test_a_corrupted_graph_with_a_matching_hash_is_refused_when_it_fails_to_load(artifacts):
    path = artifacts / "decoder.onnx"
    assert b"MatMul" in path.read_bytes()
    path.write_bytes(path.read_bytes().replace(b"MatMul", b"MatMuX"))  # still protobuf, but no such operator
    edit_manifest(artifacts, lambda m: m["graphs"]["decoder"].update(sha256=file_sha256(path)))
    e = refused(artifacts)
    assert (e.file, e.field) == (str(path), "onnx")
    assert e.problem.startswith("onnxruntime cannot load it: ")
    assert "MatMuX" in e.problem and "\n" not in e.problem


def test_bytes_that_are_not_protobuf_are_refused_before_onnxruntime_reads_them(artifacts):
    path = artifacts / "decoder.onnx"
    path.write_bytes(b"\xff" * 64 + path.read_bytes()[64:])
    edit_manifest(artifacts, lambda m: m["graphs"]["decoder"].update(sha256=file_sha256(path)))
    e = refused(artifacts)
    assert (e.file, e.field) == (str(path), "onnx")
    assert e.problem == "not an ONNX model: a varint is truncated or longer than 10 bytes at byte 10"


def test_a_graph_swapped_in_from_another_config_is_refused_by_its_shapes(artifacts, other_lmm):
    path = artifacts / "lmm.onnx"
    shutil.copyfile(other_lmm, path)
    edit_manifest(artifacts, lambda m: m["graphs"]["lmm"].update(sha256=file_sha256(path)))
    e = refused(artifacts)
    assert (e.file, e.field) == (str(path), "inputs.query.shape")
    assert e.problem == "the graph has [T, 64], manifest.json graphs.lmm says [T, 128]"


def test_a_manifest_hash_that_does_not_match_is_refused(artifacts):
    edit_manifest(artifacts, lambda m: m["graphs"]["lmm"].update(sha256="0" * 64))
    e = refused(artifacts)
    assert (e.file, e.field) == (str(artifacts / "lmm.onnx"), "sha256")


def test_a_missing_graph_file_is_refused(artifacts):
    (artifacts / "track_embedding.onnx").unlink()
    e = refused(artifacts)
    assert (e.file, e.field) == (str(artifacts / "track_embedding.onnx"), "file")


@pytest.mark.parametrize("section", ["config", "thresholds"])
@pytest.mark.parametrize("key, shown", [("\x1f", '"\\u001f"'), ("a\nb", "a\\nb"), (" x", '" x"')])
def test_an_unknown_key_is_named_on_one_printable_line(artifacts, section, key, shown):
    """A key the user wrote is part of the field name: a control character in it is escaped, and a key that
    starts or ends with white space (a lone control character counts) is quoted, as Fields.no_extra does. A fuzzed
    manifest found that the config's reader did neither; the thresholds' is held to the same."""
    edit_manifest(artifacts, lambda m: m[section].update({key: 1}))
    e = refused(artifacts)
    assert (e.field, e.problem) == (f"{section}.{shown}", "unknown field")
    assert str(e).isprintable()


def test_an_unknown_format_version_is_refused(artifacts):
    edit_manifest(artifacts, lambda m: m.update(format="startrack.artifacts/7"))
    e = refused(artifacts)
    assert (e.file, e.field) == (str(artifacts / "manifest.json"), "format")
    assert e.problem == ("unknown format 'startrack.artifacts/7', expected one of ['startrack.artifacts/1', "
                         "'startrack.artifacts/2', 'startrack.artifacts/3', 'startrack.artifacts/4', "
                         "'startrack.artifacts/5', 'startrack.artifacts/6']")


@pytest.mark.parametrize("fmt", ["startrack.artifacts/2", "startrack.artifacts/3", "startrack.artifacts/4",
                                 "startrack.artifacts/5", "startrack.artifacts/6"])
def test_formats_2_to_6_state_the_track_table_size(artifacts, fmt):
    edit_manifest(artifacts, lambda m: as_format(m, fmt, artifacts)["thresholds"].update(max_tracks=7))
    m = read_manifest(artifacts)
    assert m.format == fmt
    assert m.thresholds == TrackerThresholds(max_tracks=7)


@pytest.mark.parametrize("field, value, bad, limit, older", [
    ("nms_radius", 2.5, -1, 100, "startrack.artifacts/3"),  # /3 runs MUTR3D's lifecycle, radius 0
    ("score_range_scale", 80, -80, 10000, "startrack.artifacts/4"),  # /4 writes the plain score, scale 0
])
def test_a_newer_field_is_stated_checked_and_absent_from_the_format_before(artifacts, field, value, bad, limit,
                                                                          older):
    edit_manifest(artifacts, lambda m: m["thresholds"].update({field: value}))
    assert read_manifest(artifacts).thresholds == TrackerThresholds(**{field: float(value)})
    edit_manifest(artifacts, lambda m: m["thresholds"].update({field: bad}))
    e = refused(artifacts)
    assert (e.field, e.problem) == (f"thresholds.{field}", f"expected metres from 0 to {limit}, got {bad}")
    edit_manifest(artifacts, lambda m: m["thresholds"].update({field: value}))
    edit_manifest(artifacts, lambda m: as_format(m, older, artifacts))
    m = read_manifest(artifacts)
    assert m.format == older and getattr(m.thresholds, field) == 0.0 and m.thresholds == TrackerThresholds()
    edit_manifest(artifacts, lambda m: m["thresholds"].update({field: value}))  # not a field of the older format
    e = refused(artifacts)
    assert (e.field, e.problem) == (f"thresholds.{field}", "unknown field")


def test_format_6_names_the_projection_input_model_to_img_and_5_ego_to_img(artifacts):
    m = read_manifest(artifacts)
    assert m.projection_input == "model_to_img"
    assert [g.fp32_ops for g in m.graphs.values()] == [(), (), (), ()]
    edit_manifest(artifacts, lambda m: as_format(m, "startrack.artifacts/5", artifacts))
    m = read_manifest(artifacts)
    assert m.projection_input == "ego_to_img"
    assert [i.name for i in m.sessions["decoder"].get_inputs()][3] == "ego_to_img"
    graphs = OrtGraphs(artifacts, threads=1)  # feeds the projections by the manifest's name
    feats = graphs.backbone(np.zeros((6, TINY.image_height, TINY.image_width, 3), np.uint8))
    out = graphs.decoder(feats, np.tile(np.eye(4, dtype=np.float32), (6, 1, 1)),
                         np.zeros((0, TINY.embed_dims), np.float32), np.zeros((0, 3), np.float32))
    assert out.boxes.shape == (TINY.num_queries, 10)


@pytest.mark.parametrize("change, field, problem", [
    (lambda m: m["graphs"]["backbone"].update(fp32_ops=["DeformConv"]), "graphs.backbone.fp32_ops",
     "lists DeformConv, but the graph is fp32: only an int8 graph keeps ops in fp32"),
    (lambda m: m["graphs"]["lmm"].update(fp32_ops="DeformConv"), "graphs.lmm.fp32_ops",
     "expected a list of at most 64 op types"),
    (lambda m: m["graphs"]["lmm"].pop("fp32_ops"), "graphs.lmm.fp32_ops", "missing"),
    (lambda m: m["graphs"]["lmm"].update(fp32_ops=[3]), "graphs.lmm.fp32_ops[0]", "expected a non-empty string"),
])
def test_fp32_ops_are_checked(artifacts, change, field, problem):
    edit_manifest(artifacts, change)
    e = refused(artifacts)
    assert (e.field, e.problem) == (field, problem)


def test_an_int8_graph_lists_each_fp32_op_once(artifacts):
    def twice(m):
        m["graphs"]["backbone"].update(precision="int8", fp32_ops=["DeformConv", "DeformConv"])
    edit_manifest(artifacts, twice)
    e = refused(artifacts)
    assert (e.field, e.problem) == ("graphs.backbone.fp32_ops[1]", "DeformConv is listed twice")


@pytest.mark.parametrize("field, value", [("frame", "lidar"), ("dcn_stages", [3, 4]), ("fp32_ops", [])])
def test_a_format_5_manifest_holds_no_field_of_6(artifacts, field, value):
    def change(m):
        as_format(m, "startrack.artifacts/5", artifacts)
        (m["graphs"]["backbone"] if field == "fp32_ops" else m["config"])[field] = value
    edit_manifest(artifacts, change)
    e = refused(artifacts)
    if field == "fp32_ops":
        assert (e.field, e.problem) == ("graphs.backbone.fp32_ops", "unknown field")
    else:
        assert (e.field, e.problem) == (f"config.{field}", "unknown field in startrack.artifacts/5 (added in "
                                                          "startrack.artifacts/6)")


def test_a_format_1_manifest_is_still_read_with_the_default_table_size(artifacts):
    def to_format_1(m):
        as_format(m, "startrack.artifacts/1", artifacts)
        del m["thresholds"]["max_tracks"]

    edit_manifest(artifacts, to_format_1)
    m = read_manifest(artifacts)
    assert m.format == "startrack.artifacts/1"
    assert m.thresholds == TrackerThresholds() and m.thresholds.max_tracks == 1000
    edit_manifest(artifacts, lambda m: m["thresholds"].update(max_tracks=9))  # not a field of /1
    e = refused(artifacts)
    assert (e.field, e.problem) == ("thresholds.max_tracks", "unknown field")


@pytest.mark.parametrize("fmt, thresholds, field, problem", [
    ("startrack.artifacts/2", {}, "thresholds.birth", "missing"),
    ("startrack.artifacts/2", {"birth": 0.4, "keep": 0.35}, "thresholds.max_misses", "missing"),
    ("startrack.artifacts/2", {"birth": 0.4, "keep": 0.35, "max_misses": 5}, "thresholds.max_tracks", "missing"),
    ("startrack.artifacts/2", {"birth": 0.4, "keep": 0.35, "max_misses": 5, "max_tracks": 0},
     "thresholds.max_tracks", "expected an integer from 1 to 100000, got 0"),
    ("startrack.artifacts/1", {"birth": 0.4, "keep": 0.35}, "thresholds.max_misses", "missing"),
    ("startrack.artifacts/3", {"birth": 0.4, "keep": 0.35, "max_misses": 5}, "thresholds.max_tracks", "missing"),
    ("startrack.artifacts/4", {"birth": 0.4, "keep": 0.35, "max_misses": 5, "max_tracks": 9},
     "thresholds.nms_radius", "missing"),
    ("startrack.artifacts/5", {"birth": 0.4, "keep": 0.35, "max_misses": 5, "max_tracks": 9, "nms_radius": 0},
     "thresholds.score_range_scale", "missing"),
])
def test_thresholds_must_state_every_field_of_their_format(artifacts, fmt, thresholds, field, problem):
    edit_manifest(artifacts, lambda m: as_format(m, fmt, artifacts).update(thresholds=thresholds))
    e = refused(artifacts)
    assert (e.file, e.field, e.problem) == (str(artifacts / "manifest.json"), field, problem)


def test_a_missing_manifest_is_refused(artifacts):
    (artifacts / "manifest.json").unlink()
    e = refused(artifacts)
    assert (e.file, e.field) == (str(artifacts / "manifest.json"), "file")


def test_names_outside_the_graph_contract_are_refused(artifacts):
    edit_manifest(artifacts, lambda m: m["graphs"]["lmm"]["outputs"][0].update(name="out"))
    e = refused(artifacts)
    assert (e.file, e.field) == (str(artifacts / "manifest.json"), "graphs.lmm.outputs")


def test_a_config_that_contradicts_the_declared_shapes_is_refused(artifacts):
    edit_manifest(artifacts, lambda m: m["config"].update(embed_dims=64, ffn_dims=128))
    e = refused(artifacts)
    assert (e.file, e.field) == (str(artifacts / "manifest.json"), "graphs.backbone.outputs[0].shape")


def test_bad_thresholds_and_a_graph_path_outside_the_directory_are_refused(artifacts):
    edit_manifest(artifacts, lambda m: m["thresholds"].update(keep=2.0))
    e = refused(artifacts)
    assert (e.file, e.field) == (str(artifacts / "manifest.json"), "thresholds.keep")
    edit_manifest(artifacts, lambda m: m["thresholds"].update(keep=0.35))
    edit_manifest(artifacts, lambda m: m["graphs"]["lmm"].update(file="../lmm.onnx"))
    e = refused(artifacts)
    assert (e.file, e.field) == (str(artifacts / "manifest.json"), "graphs.lmm.file")


def test_an_unavailable_provider_is_refused_before_anything_loads(good):
    with pytest.raises(InputError) as e:
        read_manifest(good, provider="cuda")
    assert (e.value.file, e.value.field) == ("<command line>", "--provider")


@pytest.mark.parametrize("change, field", [
    ({"num_heads": 0}, "config.num_heads"),  # was a ZeroDivisionError
    ({"lmm_heads": 0}, "config.lmm_heads"),
    ({"num_queries": -20}, "config.num_queries"),
    ({"fpn_levels": 0}, "config.fpn_levels"),
    ({"fpn_levels": 1000}, "config.fpn_levels"),
    ({"name": 5}, "config.name"),
    ({"pc_range": [-51.2, -51.2, math.nan, 51.2, 51.2, 3.0]}, "config.pc_range"),  # silently cut every box
    ({"pc_range": [-51.2, -51.2, -5.0, 51.2, -60.0, 3.0]}, "config.pc_range"),
    ({"pc_range": [-1e308, -51.2, -5.0, 1e308, 51.2, 3.0]}, "config.pc_range"),
    ({"pc_range": [-51.2, -51.2, -5.0, 51.2, 51.2, "3"]}, "config.pc_range"),
    ({"pc_range": [-51.2, -51.2, -5.0, 51.2, 51.2, True]}, "config.pc_range"),
])
def test_config_values_are_refused_before_they_are_used(artifacts, change, field):
    edit_manifest(artifacts, lambda m: m["config"].update(change))
    e = refused(artifacts)
    assert (e.file, e.field) == (str(artifacts / "manifest.json"), field)


def test_config_problems_are_named_exactly(artifacts):
    edit_manifest(artifacts, lambda m: m["config"].update(num_heads=0))
    assert refused(artifacts).problem == "expected an integer >= 1, got 0"
    edit_manifest(artifacts, lambda m: m["config"].update(num_heads=8, pc_range=[-5, 0, 0, 5, 0, 1]))
    assert refused(artifacts).problem == "the y range [0, 0] is empty or too large; expected minimum < maximum"


def first_frame(graphs):
    v = TINY.num_cams
    return (np.zeros((v, TINY.image_height, TINY.image_width, 3), np.uint8), np.tile(np.eye(4), (v, 1, 1)),
            np.eye(4), 0)


def test_num_queries_the_decoder_does_not_have_is_refused_at_its_first_run(artifacts):
    edit_manifest(artifacts, lambda m: m["config"].update(num_queries=50))  # the graph has 20
    tracker = Tracker(OrtGraphs(artifacts, threads=1))  # nothing in the shapes shows Q: it verifies
    with pytest.raises(InputError) as e:  # was an AssertionError in the tracker
        tracker.step(*first_frame(tracker.graphs))
    assert (e.value.file, e.value.field) == (str(artifacts / "manifest.json"), "config.num_queries")
    assert e.value.problem == "50, but decoder.onnx returns 20 rows for 0 tracks: it has 20 detection queries"


def test_a_graph_file_that_is_a_symbolic_link_is_refused(artifacts, tmp_path):
    outside = tmp_path / "elsewhere.onnx"
    path = artifacts / "decoder.onnx"
    shutil.copyfile(path, outside)
    path.unlink()
    path.symlink_to(outside)  # the same bytes, so the hash alone would pass it
    e = refused(artifacts)
    assert (e.file, e.field) == (str(path), "file")
    assert e.problem == ("is a symbolic link (named by manifest.json graphs.decoder.file); a graph must be a "
                         "regular file inside the artifacts directory")
    path.unlink()
    shutil.copyfile(outside, artifacts / "decoder-real.onnx")
    path.symlink_to("decoder-real.onnx")  # a link inside the directory is refused as well
    assert (refused(artifacts).file, refused(artifacts).field) == (str(path), "file")


def test_a_graph_file_that_is_a_fifo_is_refused_without_blocking(artifacts):
    path = artifacts / "lmm.onnx"
    path.unlink()
    os.mkfifo(path)
    e = refused(artifacts)
    assert (e.file, e.field, e.problem) == (str(path), "file", "not a regular file (named by manifest.json "
                                                               "graphs.lmm.file)")


# ---- graphs built by hand with onnx, swapped in under the manifest's names and shapes -----------------------

def tensor_io(name, width):
    from onnx import TensorProto, helper

    return helper.make_tensor_value_info(name, TensorProto.FLOAT, ["T", width])


def model(nodes, inputs, outputs, initializers=()):
    from onnx import helper

    graph = helper.make_graph(nodes, "hand-built", inputs, outputs, list(initializers))
    out = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    out.ir_version = 9
    return out


def swap_in(artifacts, name, onnx_model, **save):
    import onnx

    path = artifacts / f"{name}.onnx"
    onnx.save_model(onnx_model, str(path), **save)
    edit_manifest(artifacts, lambda m: m["graphs"][name].update(sha256=file_sha256(path)))
    return path


def nan_track_embedding():
    """embedded_query = query + NaN: loads and runs, returns NaN."""
    from onnx import helper, numpy_helper

    nan = numpy_helper.from_array(np.array([np.nan], np.float32), "nan")
    c = TINY.embed_dims
    return model([helper.make_node("Add", ["query", "nan"], ["embedded_query"])], [tensor_io("query", c)],
                 [tensor_io("embedded_query", c)], [nan])


def failing_track_embedding():
    """Reshapes [T, C] to [T, 2C] at run time: loads, then onnxruntime fails at every T > 0."""
    from onnx import TensorProto, helper

    c = TINY.embed_dims
    nodes = [helper.make_node("Shape", ["query"], ["shape"]), helper.make_node("Mul", ["shape", "one_two"], ["wide"]),
             helper.make_node("Reshape", ["query", "wide"], ["embedded_query"])]
    return model(nodes, [tensor_io("query", c)], [tensor_io("embedded_query", c)],
                 [helper.make_tensor("one_two", TensorProto.INT64, [2], [1, 2])])


def test_a_graph_that_returns_nan_is_a_one_line_error_naming_it(artifacts):
    path = swap_in(artifacts, "track_embedding", nan_track_embedding())
    graphs = OrtGraphs(artifacts, threads=1)
    with pytest.raises(InputError) as e:
        graphs.track_embedding(np.ones((2, TINY.embed_dims), np.float32))
    assert (e.value.file, e.value.field, e.value.problem) == (str(path), "outputs.embedded_query",
                                                              "holds NaN or infinity (at T=2)")


def test_a_graph_that_fails_at_run_time_is_one_line_and_exit_2(artifacts, good):
    path = swap_in(artifacts, "track_embedding", failing_track_embedding())
    graphs = OrtGraphs(artifacts, threads=1)
    with pytest.raises(InputError) as e:
        graphs.track_embedding(np.ones((2, TINY.embed_dims), np.float32))
    assert (e.value.file, e.value.field) == (str(path), "run")
    assert e.value.problem.startswith("onnxruntime failed at T=2: ") and "Reshape" in e.value.problem
    scene = good.parent / "scene"
    r = cli("infer", "--onnx", artifacts, "--scene", scene, "--out", artifacts.parent / "out.json", "--birth", "0",
            "--threads", "1")
    assert r.returncode == 2
    assert r.stderr.splitlines()[-1].startswith(f"error: {path}: run: onnxruntime failed at T={TINY.num_queries}: ")
    assert [line for line in r.stderr.splitlines() if not line.startswith("tracking")] == r.stderr.splitlines()[-1:]
    assert not (artifacts.parent / "out.json").exists()


def test_a_graph_with_external_data_beside_it_is_refused_before_it_loads(artifacts):
    from onnx import helper, numpy_helper

    c = TINY.embed_dims
    weights = numpy_helper.from_array(np.ones(c, np.float32), "w")
    lmm = model([helper.make_node("Add", ["query", "w"], ["moved_query"])],
                [tensor_io("query", c), tensor_io("transform", 9)], [tensor_io("moved_query", c)], [weights])
    # onnxruntime 1.32 loads this (w.bin lies beside the graph), and the manifest's hash does not cover w.bin
    path = swap_in(artifacts, "lmm", lmm, save_as_external_data=True, location="w.bin", size_threshold=0)
    assert (artifacts / "w.bin").is_file()
    e = refused(artifacts)
    assert (e.file, e.field) == (str(path), "external_data")
    assert e.problem == ("tensor w keeps its values in another file (ONNX external data); every graph must be one "
                         "self-contained file")


def external(tensor, location="w.bin"):
    from onnx import TensorProto

    tensor.ClearField("float_data")
    tensor.data_location = TensorProto.EXTERNAL
    entry = tensor.external_data.add()
    entry.key, entry.value = "location", location
    return tensor


@pytest.mark.parametrize("where", ["initializer", "constant", "subgraph", "sparse", "function", "location only"])
def test_external_data_is_found_wherever_the_schema_holds_a_tensor(where):
    from onnx import TensorProto, helper

    from runtime.artifacts.external_data import external_tensor

    def tensor(name):
        return helper.make_tensor(name, TensorProto.FLOAT, [1], [1.0])

    x, y = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1]), helper.make_tensor_value_info(
        "y", TensorProto.FLOAT, [1])
    plain = model([helper.make_node("Identity", ["x"], ["y"])], [x], [y])
    assert external_tensor(plain.SerializeToString()) is None
    if where == "initializer":
        m = model([helper.make_node("Add", ["x", "w"], ["y"])], [x], [y], [external(tensor("w"))])
    elif where == "constant":
        m = model([helper.make_node("Constant", [], ["w"], value=external(tensor("w"))),
                   helper.make_node("Add", ["x", "w"], ["y"])], [x], [y])
    elif where == "subgraph":  # an If whose then-branch holds the tensor, two graphs deep
        inner = helper.make_graph([helper.make_node("Constant", [], ["w"], value=external(tensor("w")))], "then",
                                  [], [helper.make_tensor_value_info("w", TensorProto.FLOAT, [1])])
        other = helper.make_graph([helper.make_node("Identity", ["x"], ["z"])], "else", [],
                                  [helper.make_tensor_value_info("z", TensorProto.FLOAT, [1])])
        m = model([helper.make_node("Constant", [], ["c"], value=helper.make_tensor("c", TensorProto.BOOL, [], [1])),
                   helper.make_node("If", ["c"], ["y"], then_branch=inner, else_branch=other)], [x], [y])
    elif where == "sparse":
        values = external(tensor("w"))
        indices = helper.make_tensor("i", TensorProto.INT64, [1], [0])
        m = model([helper.make_node("Add", ["x", "w"], ["y"])], [x], [y])
        m.graph.sparse_initializer.append(helper.make_sparse_tensor(values, indices, [1]))
    elif where == "function":
        m = model([helper.make_node("F", ["x"], ["y"], domain="local")], [x], [y])
        m.functions.append(helper.make_function(
            "local", "F", ["a"], ["b"], [helper.make_node("Constant", [], ["w"], value=external(tensor("w"))),
                                         helper.make_node("Add", ["a", "w"], ["b"])], [helper.make_opsetid("", 18)]))
    else:  # an external_data entry without data_location set
        t = tensor("w")
        entry = t.external_data.add()
        entry.key, entry.value = "location", "/etc/shadow"
        m = model([helper.make_node("Add", ["x", "w"], ["y"])], [x], [y], [t])
    assert external_tensor(m.SerializeToString()) == "w"
