"""`startrack export`: four self-contained checked graphs with the track axis named, and a manifest that says
exactly what they are; bad options refused with exit 2; a failed export leaves nothing behind."""

import dataclasses
import json
import shutil

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx.external_data_helper import uses_external_data

from artifact_builders import DETR3D, TINY, cli, make_checkpoint, shared_tiny  # noqa: E402

import export.onnx_export as onnx_export  # noqa: E402
from export.artifacts import export_artifacts  # noqa: E402
from export.onnx_export import ExportCheckError  # noqa: E402
from runtime.core.regular_files import file_sha256  # noqa: E402
from runtime.tracking.thresholds import TrackerThresholds  # noqa: E402

GRAPH_FILES = ["backbone.onnx", "decoder.onnx", "lmm.onnx", "track_embedding.onnx"]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    ckpt, artifacts, _ = shared_tiny(tmp_path_factory)
    return ckpt, artifacts, json.loads((artifacts / "manifest.json").read_text())


def spec(name, dtype, shape):
    return {"name": name, "dtype": dtype, "shape": shape}


def test_manifest_describes_every_graph(exported):
    ckpt, artifacts, m = exported
    c, v = TINY.embed_dims, TINY.num_cams
    assert m["format"] == "startrack.artifacts/6"
    assert m["calibration"] is None  # fp32: nothing calibrated
    assert list(m["graphs"]) == ["backbone", "decoder", "lmm", "track_embedding"]
    feats = [spec("feat0", "float32", [v, c, 12, 22]), spec("feat1", "float32", [v, c, 6, 11]),
             spec("feat2", "float32", [v, c, 3, 6])]
    assert m["graphs"]["backbone"]["inputs"] == [spec("images", "uint8", [v, 96, 176, 3])]
    assert m["graphs"]["backbone"]["outputs"] == feats
    assert m["graphs"]["decoder"]["inputs"] == feats + [
        spec("model_to_img", "float32", [v, 4, 4]), spec("track_query", "float32", ["T", c]),
        spec("track_ref", "float32", ["T", 3])]
    assert m["graphs"]["decoder"]["outputs"] == [
        spec("query", "float32", ["N", c]), spec("ref", "float32", ["N", 3]), spec("logits", "float32", ["N", 7]),
        spec("boxes", "float32", ["N", 10])]
    assert m["graphs"]["lmm"]["inputs"] == [spec("query", "float32", ["T", c]), spec("transform", "float32", ["T", 9])]
    assert m["graphs"]["lmm"]["outputs"] == [spec("moved_query", "float32", ["T", c])]
    assert m["graphs"]["track_embedding"]["inputs"] == [spec("query", "float32", ["T", c])]
    assert m["graphs"]["track_embedding"]["outputs"] == [spec("embedded_query", "float32", ["T", c])]
    for name, g in m["graphs"].items():
        assert g["file"] == f"{name}.onnx"
        assert g["precision"] == "fp32"
        assert g["sha256"] == file_sha256(artifacts / g["file"])
    assert m["config"] == TINY.to_dict()
    assert m["thresholds"] == TrackerThresholds().to_dict()
    assert m["thresholds"] == {"birth": 0.4, "keep": 0.35, "max_misses": 5, "max_tracks": 1000, "nms_radius": 0.0,
                               "score_range_scale": 0.0}
    assert m["opset"] == 18
    assert m["ir_version"] == onnx.load(str(artifacts / "lmm.onnx")).ir_version
    assert m["versions"] == {"torch": torch.__version__, "onnx": onnx.__version__, "onnxruntime": ort.__version__}
    assert m["checkpoint_sha256"] == file_sha256(ckpt)


def test_each_graph_is_one_checked_file_with_the_track_axis_named(exported):
    _, artifacts, _ = exported
    assert sorted(p.name for p in artifacts.iterdir()) == sorted(GRAPH_FILES + ["manifest.json"])
    track_inputs = {"decoder": {"track_query", "track_ref"}, "lmm": {"query", "transform"},
                    "track_embedding": {"query"}, "backbone": set()}
    for file in GRAPH_FILES:
        onnx.checker.check_model(str(artifacts / file), full_check=True)
        model = onnx.load(str(artifacts / file), load_external_data=False)
        assert model.opset_import[0].version == 18
        assert not any(uses_external_data(t) for t in model.graph.initializer)
        for i in model.graph.input:
            first = i.type.tensor_type.shape.dim[0]
            assert (first.dim_param == "T") == (i.name in track_inputs[file[:-5]]), (file, i.name)


def test_onnxruntime_runs_every_track_count_the_tracker_uses(exported):
    _, artifacts, _ = exported
    c, q = TINY.embed_dims, TINY.num_queries
    lmm = ort.InferenceSession(str(artifacts / "lmm.onnx"), providers=["CPUExecutionProvider"])
    decoder = ort.InferenceSession(str(artifacts / "decoder.onnx"), providers=["CPUExecutionProvider"])
    feeds = {i.name: np.zeros(i.shape, np.float32) for i in decoder.get_inputs()[:TINY.fpn_levels]}
    feeds["model_to_img"] = np.tile(np.eye(4, dtype=np.float32), (TINY.num_cams, 1, 1))
    for t in (0, 1, 7):
        (moved,) = lmm.run(None, {"query": np.ones((t, c), np.float32), "transform": np.ones((t, 9), np.float32)})
        assert moved.shape == (t, c)
        outs = decoder.run(None, {**feeds, "track_query": np.ones((t, c), np.float32),
                                  "track_ref": np.full((t, 3), 0.5, np.float32)})
        assert [o.shape for o in outs] == [(q + t, c), (q + t, 3), (q + t, 7), (q + t, 10)]


def test_export_refuses_opset_17_before_writing_anything(exported, tmp_path):
    ckpt, _, _ = exported
    r = cli("export", "--ckpt", ckpt, "--out", tmp_path / "out", "--opset", "17")
    assert r.returncode == 2
    assert r.stderr.startswith("error: <command line>: --opset: 17 is not supported")
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_a_model_with_deformable_convolutions_exports_at_opset_19_and_refuses_18(tmp_path):
    """DeformConv exists from opset 19: the default follows the model, and an explicit 18 is one line naming
    --opset, before anything is written. (A small DETR3D layout: ResNet-50, 2 layers, 20 queries, C = 64.)"""
    cfg = dataclasses.replace(DETR3D, name="detr3d-opset-test", backbone_depth=50, num_layers=2, num_queries=20,
                              embed_dims=64, ffn_dims=128, image_height=36, image_width=64)
    ckpt = make_checkpoint(tmp_path / "d.pt", cfg)
    r = cli("export", "--ckpt", ckpt, "--out", tmp_path / "out", "--opset", "18")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert r.stderr.startswith("error: <command line>: --opset: 18 is too old for this model: its deformable "
                               "convolutions (config.dcn_stages [3, 4]) export as ONNX DeformConv, which needs "
                               "opset 19 or newer")
    assert not (tmp_path / "out").exists()
    r = cli("export", "--ckpt", ckpt, "--out", tmp_path / "out")
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert m["opset"] == 19 and m["config"]["frame"] == "lidar"
    ops = [n.op_type for n in onnx.load(str(tmp_path / "out" / "backbone.onnx")).graph.node]
    assert ops.count("DeformConv") == 9 and "GridSample" not in ops


def test_export_refuses_a_directory_it_would_destroy(exported, tmp_path):
    ckpt, _, _ = exported
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    r = cli("export", "--ckpt", ckpt, "--out", out)
    assert r.returncode == 2
    assert r.stderr == (f"error: {out}: --out: exists and is not a directory this command wrote (no manifest.json of "
                        "format startrack.artifacts); pass --force to replace it\n")
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_export_refuses_a_missing_checkpoint(tmp_path):
    r = cli("export", "--ckpt", tmp_path / "none.pt", "--out", tmp_path / "out")
    assert r.returncode == 2
    assert r.stderr.startswith(f"error: {tmp_path / 'none.pt'}: file: not found")
    assert not (tmp_path / "out").exists()


def test_a_failed_check_leaves_the_previous_export_untouched(exported, tmp_path, monkeypatch):
    ckpt, artifacts, _ = exported
    out = tmp_path / "out"
    shutil.copytree(artifacts, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def broken_export(name, module, args, path, cfg, opset):
        path.write_bytes(b"not an onnx model")  # what a silently broken exporter would leave

    monkeypatch.setattr(onnx_export, "export_graph", broken_export)
    with pytest.raises(ExportCheckError, match="backbone.onnx: onnxruntime .* cannot load it"):
        export_artifacts(ckpt, out)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no temp folder left beside it


def test_an_ir_version_onnxruntime_refuses_is_lowered_to_what_it_reads(exported, tmp_path):
    _, artifacts, _ = exported
    model = onnx.load(str(artifacts / "lmm.onnx"))
    model.ir_version = 99  # what a newer onnx could write
    path = tmp_path / "lmm.onnx"
    onnx.save_model(model, str(path))
    with pytest.raises(Exception, match="Unsupported model IR version: 99, max supported IR version: "):
        ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    lowered = onnx_export.fit_ir_version(path)
    assert lowered == onnx.load(str(path)).ir_version
    assert onnx.helper.find_min_ir_version_for(list(model.opset_import)) <= lowered < 99
    ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def test_the_export_refuses_external_data_by_the_runtimes_own_check(exported, tmp_path):
    _, artifacts, _ = exported
    model = onnx.load(str(artifacts / "lmm.onnx"))
    path = tmp_path / "lmm.onnx"
    onnx.save_model(model, str(path), save_as_external_data=True, location="lmm.bin", size_threshold=0)
    first = model.graph.initializer[0].name  # every initializer is saved outside; the first is named
    with pytest.raises(ExportCheckError) as e:
        onnx_export.check_graph("lmm", path, TINY, ())
    assert str(e.value) == f"lmm.onnx: tensor {first} uses external data; every graph must be one self-contained file"
