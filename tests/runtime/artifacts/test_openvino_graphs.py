"""OvGraphs, the OpenVINO implementation of the graph interface, on the shipped model: f32 within the fp32 parity
tolerances of onnxruntime on a real scene (the decoder at 0 and several tracks), the precision always chosen and
read back, and the manifest's checks (hash, names, outputs) the same as onnxruntime's."""

import json
import shutil
from pathlib import Path

import numpy as np
import openvino as ov
import pytest

from export.parity import DEFAULT_TOLERANCES, call_graph, diff_stats, tolerance_for
from runtime.artifacts import ov_graphs
from runtime.artifacts.ort_graphs import OrtGraphs
from runtime.artifacts.ov_graphs import OvGraphs
from runtime.core.errors import InputError
from runtime.scenes.reader import read_scene
from runtime.scenes.synth import write_scene
from runtime.tracking.graphs import GRAPH_NAMES
from runtime.tracking.preprocess import preprocess_frame
from runtime.tracking.thresholds import TrackerThresholds
from runtime.tracking.track_scene import track_scene

SHIPPED = Path(__file__).resolve().parents[3] / "artifacts" / "tiny"
LOW = TrackerThresholds(birth=0.1, keep=0.1)  # tracks from the first frame on, so every graph runs at T > 0
NATIVE_BF16 = ov_graphs.cpu_has_bf16(ov.Core())


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return read_scene(write_scene(tmp_path_factory.mktemp("synth"), 0, 0, 3, 352, 192))


@pytest.fixture(scope="module")
def ort():
    return OrtGraphs(SHIPPED)


@pytest.fixture(scope="module")
def f32():
    return OvGraphs(SHIPPED, precision_hint="f32")


@pytest.fixture(scope="module")
def calls(scene, ort):
    """Every graph call of the onnxruntime tracker over the scene: (graph, inputs, outputs)."""
    out = []
    track_scene(ort, scene, LOW, progress=False, recorder=lambda g, i, o: out.append((g, i, o)))
    return out


def within_fp32(graph: str, name: str, theirs: np.ndarray, ours: np.ndarray) -> bool:
    max_abs, _, scale = diff_stats(theirs, ours)
    return tolerance_for(graph, name, table=DEFAULT_TOLERANCES).allows(max_abs, scale)


def test_f32_gives_every_graph_output_of_onnxruntime_on_a_real_scene(f32, calls):
    seen = {g: set() for g in GRAPH_NAMES}
    for graph, inputs, outputs in calls:
        theirs = call_graph(f32, graph, inputs)
        for name, ours in outputs.items():
            assert within_fp32(graph, name, theirs[name], ours), (graph, name, diff_stats(theirs[name], ours))
        seen[graph].add(len(inputs["track_query"]) if graph == "decoder" else 0)
    assert all(seen.values()), seen  # every graph ran
    assert 0 in seen["decoder"] and max(seen["decoder"]) > 0  # T = 0 and T > 0


@pytest.mark.parametrize("tracks", [0, 1, 7, 50])
def test_the_decoder_takes_any_number_of_track_queries(f32, ort, scene, tracks):
    images, model_to_img = preprocess_frame(scene, scene.frames[0], ort.config)
    feats = ort.backbone(images)
    rng = np.random.default_rng(tracks)
    query = rng.standard_normal((tracks, int(ort.config["embed_dims"]))).astype(np.float32)
    ref = rng.random((tracks, 3)).astype(np.float32)
    ours, theirs = ort.decoder(feats, model_to_img, query, ref), f32.decoder(feats, model_to_img, query, ref)
    for name in ("query", "ref", "logits", "boxes"):
        assert getattr(theirs, name).shape[0] == int(ort.config["num_queries"]) + tracks
        assert within_fp32("decoder", name, getattr(theirs, name), getattr(ours, name)), name


def test_the_precision_is_the_one_asked_and_read_back(f32):
    auto = OvGraphs(SHIPPED)
    assert f32.precision == dict.fromkeys(GRAPH_NAMES, "f32") and f32.variant == "fp32"
    expected = {g: "bf16" if g == "backbone" and NATIVE_BF16 else "f32" for g in GRAPH_NAMES}
    assert auto.precision == expected
    assert auto.variant == ("bf16" if NATIVE_BF16 else "fp32")
    for graphs in (f32, auto):  # what the compiled models say, not what was asked
        read_back = {g: c.get_property("INFERENCE_PRECISION_HINT").get_type_name()
                     for g, c in graphs.manifest.sessions.items()}
        assert read_back == graphs.precision
    assert f"precision hint auto: backbone {expected['backbone']}, decoder f32" in auto.summary()


def test_bf16_asked_puts_the_backbone_in_bf16_where_the_cpu_has_it_and_is_refused_elsewhere():
    wanted = {"backbone": "bf16", "decoder": "f32", "lmm": "f32", "track_embedding": "f32"}
    assert ov_graphs.plan_precision("bf16", True) == wanted
    if NATIVE_BF16:
        assert OvGraphs(SHIPPED, precision_hint="bf16").precision == wanted
    else:
        with pytest.raises(InputError) as e:
            OvGraphs(SHIPPED, precision_hint="bf16")
        assert e.value.field == "--precision-hint"


def test_without_native_bf16_auto_is_f32_and_bf16_is_refused(monkeypatch):
    monkeypatch.setattr(ov_graphs, "cpu_has_bf16", lambda core: False)
    with pytest.raises(InputError) as e:
        OvGraphs(SHIPPED, precision_hint="bf16")
    assert (e.value.file, e.value.field) == ("<command line>", "--precision-hint")
    assert e.value.problem.startswith("bf16: this CPU does not compute bf16 natively")
    assert OvGraphs(SHIPPED).precision == dict.fromkeys(GRAPH_NAMES, "f32")


def test_threads_are_honoured_and_never_pinned():
    graphs = OvGraphs(SHIPPED, threads=1, precision_hint="f32")
    assert graphs.threads == 1
    for compiled in graphs.manifest.sessions.values():
        assert compiled.get_property("INFERENCE_NUM_THREADS") == 1
        assert compiled.get_property("NUM_STREAMS") == 1
        assert compiled.get_property("ENABLE_CPU_PINNING") is False


def copy_artifacts(tmp_path: Path) -> Path:
    out = tmp_path / "tiny"
    shutil.copytree(SHIPPED, out)
    return out


def test_a_tampered_graph_is_refused_by_its_hash_before_openvino_reads_it(tmp_path, monkeypatch):
    artifacts = copy_artifacts(tmp_path)
    data = bytearray((artifacts / "decoder.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (artifacts / "decoder.onnx").write_bytes(bytes(data))
    compiled = []
    real = ov_graphs.compile_graph
    monkeypatch.setattr(ov_graphs, "compile_graph", lambda core, path, spec, *rest: compiled.append(spec.name) or
                        real(core, path, spec, *rest))
    with pytest.raises(InputError) as e:
        OvGraphs(artifacts, precision_hint="f32")
    assert (e.value.file, e.value.field) == (str(artifacts / "decoder.onnx"), "sha256")
    assert compiled == ["backbone"]  # the graph before it; the tampered bytes never reached OpenVINO


def test_a_graph_other_than_the_manifest_s_is_refused_by_its_names(tmp_path):
    artifacts = copy_artifacts(tmp_path)
    shutil.copyfile(artifacts / "track_embedding.onnx", artifacts / "lmm.onnx")
    manifest = json.loads((artifacts / "manifest.json").read_text())
    manifest["graphs"]["lmm"]["sha256"] = manifest["graphs"]["track_embedding"]["sha256"]
    (artifacts / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError) as e:
        OvGraphs(artifacts, precision_hint="f32")
    assert (e.value.file, e.value.field) == (str(artifacts / "lmm.onnx"), "inputs")
    assert e.value.problem == "the graph's inputs are ['query'], manifest.json graphs.lmm names ['query', 'transform']"


def test_an_int8_graph_is_refused(tmp_path):
    artifacts = copy_artifacts(tmp_path)
    manifest = json.loads((artifacts / "manifest.json").read_text())
    manifest["graphs"]["backbone"]["precision"] = "int8"
    manifest["calibration"] = {"scenes": ["s"], "frames": 1, "method": "minmax", "sha256": "0" * 64}
    (artifacts / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError) as e:
        OvGraphs(artifacts)
    assert (e.value.file, e.value.field) == (str(artifacts / "backbone.onnx"), "precision")


def test_an_output_nan_is_caught_by_the_check_onnxruntime_has(f32, ort):
    query = np.full((2, int(ort.config["embed_dims"])), np.nan, np.float32)
    transform = np.zeros((2, 9), np.float32)
    errors = []
    for graphs in (f32, ort):
        with pytest.raises(InputError) as e:
            graphs.lmm(query, transform)
        errors.append((e.value.file, e.value.field, e.value.problem))
    assert errors[0] == errors[1] == (str(SHIPPED / "lmm.onnx"), "outputs.moved_query",
                                      "holds NaN or infinity (at T=2)")


def test_a_failed_run_is_one_line_naming_the_graph(f32):
    with pytest.raises(InputError) as e:
        f32.backbone(np.zeros((5, 192, 352, 3), np.uint8))
    assert (e.value.file, e.value.field) == (str(SHIPPED / "backbone.onnx"), "run")
    assert e.value.problem.startswith("OpenVINO failed at T=0: ") and "[5,192,352,3]" in e.value.problem
    assert "\n" not in e.value.problem
