"""runtime.manifest.read_manifest: a good export verifies; each bad artifact is refused with the file and field
(corrupted or swapped graph, hash mismatch, missing file, unknown format, manifest that contradicts itself)."""

import json
import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "export"))  # the shared export helper
from artifact_builders import OTHER, TINY, shared_tiny  # noqa: E402

from runtime.errors import InputError  # noqa: E402
from runtime.fields import file_sha256  # noqa: E402
from runtime.manifest import read_manifest  # noqa: E402
from runtime.ort_graphs import OrtGraphs  # noqa: E402
from runtime.tracker import TrackerThresholds  # noqa: E402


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
        "feat0", "feat1", "feat2", "ego_to_img", "track_query", "track_ref"]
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
    path.write_bytes(b"\xff" * 64 + path.read_bytes()[64:])
    edit_manifest(artifacts, lambda m: m["graphs"]["decoder"].update(sha256=file_sha256(path)))
    e = refused(artifacts)
    assert (e.file, e.field) == (str(path), "onnx")
    assert e.problem.startswith("onnxruntime cannot load it: ")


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


def test_an_unknown_format_version_is_refused(artifacts):
    edit_manifest(artifacts, lambda m: m.update(format="startrack.artifacts/2"))
    e = refused(artifacts)
    assert (e.file, e.field) == (str(artifacts / "manifest.json"), "format")
    assert e.problem == "unknown format 'startrack.artifacts/2', expected 'startrack.artifacts/1'"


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
