"""`startrack export --precision int8 --calibrate`: the backbone in static QDQ int8, calibrated on a synthetic scene
that is not the parity scene; the manifest (startrack.artifacts/6) records each graph's precision and the
calibration, the runtime verifies both, and `startrack parity` compares the int8 graphs with the fp32 ONNX ones
at the int8 bounds, while an fp32 artifact is still compared with eager at the fp32 ones."""

import dataclasses
import hashlib
import json
import shutil
from pathlib import Path

import onnx
import pytest
from artifact_builders import DETR3D, TINY, as_format, cli, make_checkpoint, make_scene, shared_tiny  # noqa: E402

from export.parity import DEFAULT_TOLERANCES, INT8_TOLERANCES, tolerance_for  # noqa: E402
from runtime.artifacts.manifest import read_manifest  # noqa: E402
from runtime.core.errors import InputError  # noqa: E402
from runtime.core.regular_files import file_sha256  # noqa: E402
from runtime.scenes.nuscenes_names import CAMERA_NAMES  # noqa: E402

CALIBRATION_SEED = 4000


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """(checkpoint, fp32 artifacts, int8 artifacts, calibration folder, a 3-frame parity scene)."""
    ckpt, fp32, _ = shared_tiny(tmp_path_factory)
    root = tmp_path_factory.mktemp("int8")
    calib = root / "calib"
    r = cli("synth", "--out", calib, "--scenes", 1, "--frames", 2, "--width", 64, "--height", 36,
            "--seed", CALIBRATION_SEED)
    assert r.returncode == 0, r.stderr
    int8 = root / "int8"
    r = cli("export", "--ckpt", ckpt, "--out", int8, "--precision", "int8", "--calibrate", calib)
    assert r.returncode == 0, r.stderr
    assert r.stdout.rstrip().endswith(", int8 backbone calibrated on 2 frames of 1 scene)"), r.stdout
    make_scene(root / "scene", TINY, frames=3, seed=1)  # not the calibration scene
    return ckpt, fp32, int8, calib, root / "scene"


@pytest.fixture
def int8_copy(built, tmp_path):
    out = tmp_path / "int8"
    shutil.copytree(built[2], out)
    return out


def edit(artifacts: Path, change) -> Path:
    path = artifacts / "manifest.json"
    m = json.loads(path.read_text())
    change(m)
    path.write_text(json.dumps(m))
    return path


def test_the_manifest_records_the_int8_backbone_and_its_calibration(built):
    ckpt, _, int8, calib, _ = built
    m = json.loads((int8 / "manifest.json").read_text())
    assert m["format"] == "startrack.artifacts/6"
    assert {g: e["precision"] for g, e in m["graphs"].items()} == {
        "backbone": "int8", "decoder": "fp32", "lmm": "fp32", "track_embedding": "fp32"}
    assert [e["fp32_ops"] for e in m["graphs"].values()] == [[], [], [], []]  # no DeformConv in the tiny model
    scene_dir = calib / f"synth-s{CALIBRATION_SEED}-000"
    scene = json.loads((scene_dir / "scene.json").read_text())
    h = hashlib.sha256((scene_dir / "scene.json").read_bytes())
    for frame in scene["frames"]:  # both frames, cameras in the model's order
        for cam in CAMERA_NAMES:
            h.update((scene_dir / frame["images"][cam]).read_bytes())
    assert m["calibration"] == {"scenes": [f"synth-s{CALIBRATION_SEED}-000"], "frames": 2, "method": "minmax",
                                "sha256": h.hexdigest()}
    assert m["checkpoint_sha256"] == file_sha256(ckpt)
    assert m["graphs"]["backbone"]["sha256"] == file_sha256(int8 / "backbone.onnx")
    verified = read_manifest(int8)
    assert verified.variant == "int8" and verified.calibration == m["calibration"]


def test_only_the_backbone_holds_quantize_and_dequantize_nodes(built):
    _, fp32, int8, _, _ = built
    ops = {name: {n.op_type for n in onnx.load(str(int8 / f"{name}.onnx")).graph.node}
           for name in ("backbone", "decoder", "lmm", "track_embedding")}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops["backbone"]
    assert "ConvInteger" not in ops["backbone"]  # QDQ format, not QOperator
    for name in ("decoder", "lmm", "track_embedding"):
        assert not {"QuantizeLinear", "DequantizeLinear"} & ops[name], name
    assert not {"QuantizeLinear", "DequantizeLinear"} & {
        n.op_type for n in onnx.load(str(fp32 / "backbone.onnx")).graph.node}


def passing_parity(tmp_path, *args) -> tuple:
    """`startrack parity ARGS --report` that must pass -> (the completed process, the report)."""
    path = tmp_path / "parity.json"
    r = cli("parity", *args, "--report", path)
    assert r.returncode == 0, r.stdout + r.stderr
    return r, json.loads(path.read_text())


def assert_stated_tolerances(rep: dict, table: dict) -> None:
    """Every graph output of the report passed at the bounds of `table`."""
    for s in rep["stepwise"]["graphs"]:
        tol = tolerance_for(s["graph"], s["output"], table=table)
        assert (s["atol"], s["rtol"], s["ok"]) == (tol.atol, tol.rtol, True), (s["graph"], s["output"])


def test_int8_parity_against_the_fp32_onnx_graphs_passes_at_the_int8_bounds(built, tmp_path):
    _, fp32, int8, _, scene = built
    r, rep = passing_parity(tmp_path, "--onnx", int8, "--reference", fp32, "--scene", scene)
    assert (rep["variant"], rep["reference"], rep["chained_decoder"], rep["tracks_judged"]) == (
        "int8", "fp32 onnx", True, False)
    assert_stated_tolerances(rep, INT8_TOLERANCES)
    rows = {(s["graph"], s["output"]): s for s in rep["stepwise"]["graphs"]}
    # the int8 error is real and measured: the backbone differs from fp32 beyond the fp32 bound
    assert rows[("backbone", "feat0")]["max_rel"] > DEFAULT_TOLERANCES[("backbone", "feat*")].rtol
    assert rep["precision"]["backbone"] == "int8"
    assert r.stdout.rstrip().endswith("parity: OK")


def test_an_fp32_artifact_is_still_compared_with_eager_at_the_fp32_tolerances(built, tmp_path):
    ckpt, fp32, _, _, scene = built
    _, rep = passing_parity(tmp_path, "--ckpt", ckpt, "--onnx", fp32, "--scene", scene)
    assert (rep["variant"], rep["reference"], rep["tracks_judged"]) == ("fp32", "eager torch", True)
    assert_stated_tolerances(rep, DEFAULT_TOLERANCES)


def test_a_reference_that_is_not_fp32_or_not_the_same_checkpoint_is_refused(built, tmp_path):
    _, fp32, int8, _, scene = built
    r = cli("parity", "--onnx", int8, "--reference", int8, "--scene", scene)
    assert r.returncode == 2 and r.stderr.startswith(f"error: {int8 / 'manifest.json'}: graphs: ")
    other = tmp_path / "fp32"
    shutil.copytree(fp32, other)
    edit(other, lambda m: m.update(checkpoint_sha256="0" * 64))
    r = cli("parity", "--onnx", int8, "--reference", other, "--scene", scene)
    assert r.returncode == 2 and r.stderr.startswith(f"error: {other / 'manifest.json'}: checkpoint_sha256: ")
    r = cli("parity", "--onnx", fp32, "--reference", fp32, "--scene", scene)
    assert (r.returncode, r.stderr.splitlines()[0].split(": ")[:2]) == (2, ["error", "<command line>"])
    assert "--reference" in r.stderr and len(r.stderr.splitlines()) == 1


def test_a_format_2_manifest_still_reads_as_fp32_without_calibration(built, tmp_path):
    out = tmp_path / "fp32"
    shutil.copytree(built[1], out)

    edit(out, lambda m: as_format(m, "startrack.artifacts/2", out))  # no precision, calibration, nms, scale
    m = read_manifest(out)
    assert (m.format, m.variant, m.calibration) == ("startrack.artifacts/2", "fp32", None)
    assert set(m.precision.values()) == {"fp32"}
    edit(out, lambda m: m["graphs"]["backbone"].update(precision="fp32"))  # not a field of /2
    with pytest.raises(InputError) as e:
        read_manifest(out)
    assert (e.value.field, e.value.problem) == ("graphs.backbone.precision", "unknown field")


@pytest.mark.parametrize("change, field, problem", [
    (lambda m: m["graphs"]["backbone"].update(precision="int4"), "graphs.backbone.precision",
     "unknown precision 'int4', expected one of ['fp32', 'int8']"),
    (lambda m: m["graphs"]["decoder"].update(precision=8), "graphs.decoder.precision", "expected a non-empty string"),
    (lambda m: m["graphs"]["lmm"].pop("precision"), "graphs.lmm.precision", "missing"),
    (lambda m: m.update(calibration=None), "calibration",
     "null, but graphs.backbone.precision is int8: an int8 graph states what it was calibrated on"),
    (lambda m: m.pop("calibration"), "calibration", "missing"),
    (lambda m: m["calibration"].update(frames="2"), "calibration.frames", "expected an integer, got '2'"),
    (lambda m: m["calibration"].update(frames=0), "calibration.frames", "expected an integer >= 1, got 0"),
    (lambda m: m["calibration"].update(scenes=[]), "calibration.scenes", "expected a list of 1 to 10000 scene names"),
    (lambda m: m["calibration"].update(scenes=["a", "a"]), "calibration.scenes[1]", "scene a is listed twice"),
    (lambda m: m["calibration"].update(method="entropy"), "calibration.method",
     "unknown method 'entropy', expected one of ['minmax']"),
    (lambda m: m["calibration"].update(sha256="abc"), "calibration.sha256", "expected 64 lowercase hex digits (sha256)"),
    (lambda m: m["calibration"].update(seed=4000), "calibration.seed", "unknown field"),
])
def test_a_tampered_precision_or_calibration_is_refused_naming_the_field(int8_copy, change, field, problem):
    path = edit(int8_copy, change)
    with pytest.raises(InputError) as e:
        read_manifest(int8_copy)
    assert (e.value.file, e.value.field, e.value.problem) == (str(path), field, problem)


def test_calibration_on_an_fp32_manifest_is_refused_and_the_cli_says_so_in_one_line(built, tmp_path):
    out = tmp_path / "int8"
    shutil.copytree(built[2], out)
    path = edit(out, lambda m: m["graphs"]["backbone"].update(precision="fp32"))
    r = cli("infer", "--onnx", out, "--scene", built[4], "--out", tmp_path / "tracks.json")
    assert r.returncode == 2
    assert r.stderr == f"error: {path}: calibration: given, but every graph is fp32: expected null\n"


def test_int8_without_calibration_scenes_is_a_one_line_usage_error(built, tmp_path):
    ckpt = built[0]
    r = cli("export", "--ckpt", ckpt, "--out", tmp_path / "a", "--precision", "int8")
    assert (r.returncode, r.stderr) == (2, "error: <command line>: --calibrate: --precision int8 needs calibration "
                                           "scenes: --calibrate SCENES_DIR\n")
    empty = tmp_path / "empty"
    empty.mkdir()
    r = cli("export", "--ckpt", ckpt, "--out", tmp_path / "b", "--precision", "int8", "--calibrate", empty)
    assert r.returncode == 2 and len(r.stderr.splitlines()) == 1
    assert r.stderr.startswith(f"error: {empty}: --calibrate: no calibration scenes: ")
    r = cli("export", "--ckpt", ckpt, "--out", tmp_path / "c", "--calibrate", built[3])
    assert (r.returncode, r.stderr) == (2, "error: <command line>: --calibrate: only with --precision int8\n")
    r = cli("export", "--ckpt", ckpt, "--out", tmp_path / "d", "--precision", "int8", "--calibrate", built[3],
            "--calibration-frames", 0)
    assert (r.returncode, r.stderr) == (2, "error: <command line>: --calibration-frames: expected an integer >= 1, "
                                           "got 0\n")
    assert not any((tmp_path / d).exists() for d in "abcd")


def test_deformable_convolutions_stay_fp32_inside_an_int8_backbone_and_the_manifest_says_so(tmp_path):
    """onnxruntime has no int8 DeformConv: the quantiser leaves it (and its BatchNorm) in fp32, and the manifest
    lists it under fp32_ops. A DETR3D-layout model, small (ResNet-50 layout, 2 layers, 20 queries, C = 64)."""
    cfg = dataclasses.replace(DETR3D, name="detr3d-int8-test", backbone_depth=50, num_layers=2, num_queries=20,
                              embed_dims=64, ffn_dims=128, image_height=36, image_width=64)
    ckpt = make_checkpoint(tmp_path / "d.pt", cfg)
    r = cli("synth", "--out", tmp_path / "calib", "--scenes", 1, "--frames", 2, "--width", 64, "--height", 36,
            "--seed", CALIBRATION_SEED)
    assert r.returncode == 0, r.stderr
    r = cli("export", "--ckpt", ckpt, "--out", tmp_path / "int8", "--precision", "int8", "--calibrate",
            tmp_path / "calib")
    assert r.returncode == 0, r.stderr
    assert "opset 19" in r.stdout and "WARNING" not in r.stderr
    m = json.loads((tmp_path / "int8" / "manifest.json").read_text())
    assert {g: (e["precision"], e["fp32_ops"]) for g, e in m["graphs"].items()} == {
        "backbone": ("int8", ["DeformConv"]), "decoder": ("fp32", []), "lmm": ("fp32", []),
        "track_embedding": ("fp32", [])}
    nodes = onnx.load(str(tmp_path / "int8" / "backbone.onnx")).graph.node
    produced_by = {o: n.op_type for n in nodes for o in n.output}
    deform = [n for n in nodes if n.op_type == "DeformConv"]
    assert len(deform) == 9  # conv2 of the 6 + 3 blocks of stages 3 and 4
    # each takes float inputs (dequantised, or straight from fp32 ops), none an int8 tensor
    assert all(produced_by.get(i) != "QuantizeLinear" for n in deform for i in n.input)
    assert read_manifest(tmp_path / "int8").graphs["backbone"].fp32_ops == ("DeformConv",)
