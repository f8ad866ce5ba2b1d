"""`--provider openvino` on infer and parity (shipped model, a 3-frame synthetic scene): the tracks of onnxruntime
at f32, the precision printed and recorded, and one line with exit code 2 for a hint without OpenVINO, bf16 on a
CPU without it, and a missing openvino package."""

import json
import subprocess
import sys
from pathlib import Path

import openvino
import pytest
from click.testing import CliRunner

from export.parity import compare_boxes
from runtime.artifacts import ov_graphs
from runtime.cli.main import main
from runtime.scenes.synth import write_scene

ROOT = Path(__file__).resolve().parents[3]
SHIPPED = ROOT / "artifacts" / "tiny"
LOW = ["--birth", "0.1", "--keep", "0.1"]  # boxes in every frame, so equal results say something
F32_LINE = "precision hint f32: backbone f32, decoder f32, lmm f32, track_embedding f32"


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], prog_name="startrack")


def one_line_error(r, starts: str):
    assert r.exit_code == 2, r.output
    assert r.stderr.startswith(f"error: {starts}") and r.stderr.count("\n") == 1, r.stderr


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return write_scene(tmp_path_factory.mktemp("synth"), 0, 0, 3, 352, 192)


@pytest.fixture(scope="module")
def ort_tracks(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("ort") / "tracks.json"
    r = run("infer", "--onnx", SHIPPED, "--scene", scene, "--out", out, *LOW)
    assert r.exit_code == 0, r.output
    return json.loads(out.read_text())["results"]


def test_infer_at_f32_gives_the_tracks_of_onnxruntime(scene, ort_tracks, tmp_path):
    r = run("infer", "--onnx", SHIPPED, "--scene", scene, "--out", tmp_path / "ov.json", *LOW,
            "--provider", "openvino", "--precision-hint", "f32")
    assert r.exit_code == 0, r.output
    assert sum(F32_LINE in line for line in r.stderr.splitlines()) == 1
    ov = json.loads((tmp_path / "ov.json").read_text())["results"]
    assert list(ov) == list(ort_tracks) and all(ort_tracks.values())
    for token, boxes in ort_tracks.items():
        assert compare_boxes(boxes, ov[token]) == [], token


def test_infer_prints_the_precision_auto_chose(scene, tmp_path):
    native = ov_graphs.cpu_has_bf16(openvino.Core())
    r = run("infer", "--onnx", SHIPPED, "--scene", scene, "--out", tmp_path / "ov.json", "--provider", "openvino")
    assert r.exit_code == 0, r.output
    assert f"precision hint auto: backbone {'bf16' if native else 'f32'}, decoder f32," in r.stderr


def test_infer_jobs_open_the_graphs_in_each_worker(tmp_path):
    for i in range(2):
        write_scene(tmp_path / "split", 7, i, 2, 352, 192)
    base = ["infer", "--onnx", SHIPPED, "--scenes", tmp_path / "split", *LOW, "--provider", "openvino",
            "--precision-hint", "f32", "--threads", "1"]
    assert run(*base, "--out", tmp_path / "one.json").exit_code == 0
    r = subprocess.run([sys.executable, "-m", "runtime", *map(str, base), "--out", tmp_path / "jobs.json", "--jobs",
                        "2"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "one.json").read_bytes() == (tmp_path / "jobs.json").read_bytes()


def test_parity_at_f32_against_the_eager_model_passes(scene, tmp_path):
    r = run("parity", "--ckpt", ROOT / "artifacts" / "tiny.pt", "--onnx", SHIPPED, "--scene", scene,
            "--provider", "openvino", "--precision-hint", "f32", "--report", tmp_path / "report.json")
    assert r.exit_code == 0, r.output
    assert r.stdout.splitlines()[-1] == "parity: OK"
    report = json.loads((tmp_path / "report.json").read_text())
    assert (report["variant"], report["reference"], report["provider"], report["precision_hint"]) == (
        "fp32", "eager torch", "openvino", "f32")
    assert set(report["compute_precision"].values()) == {"f32"}


def test_parity_auto_against_the_onnxruntime_graphs_passes_at_its_variant(scene, tmp_path):
    native = ov_graphs.cpu_has_bf16(openvino.Core())
    r = run("parity", "--reference", SHIPPED, "--onnx", SHIPPED, "--scene", scene, "--provider", "openvino",
            "--report", tmp_path / "report.json")
    assert r.exit_code == 0, r.output
    report = json.loads((tmp_path / "report.json").read_text())
    assert (report["variant"], report["reference"], report["chained_decoder"]) == (
        ("bf16", "fp32 onnx", True) if native else ("fp32", "fp32 onnx", False))
    assert report["compute_precision"]["backbone"] == ("bf16" if native else "f32")


def test_a_precision_hint_without_openvino_is_one_line(scene, tmp_path):
    r = run("infer", "--onnx", SHIPPED, "--scene", scene, "--out", tmp_path / "x.json", "--precision-hint", "f32")
    one_line_error(r, "<command line>: --precision-hint: only with --provider openvino")
    r = run("parity", "--reference", SHIPPED, "--onnx", SHIPPED, "--scene", scene)
    one_line_error(r, "<command line>: --reference: only for an int8 artifact or with --provider openvino")


def test_bf16_on_a_cpu_without_it_is_one_line(scene, tmp_path, monkeypatch):
    monkeypatch.setattr(ov_graphs, "cpu_has_bf16", lambda core: False)
    r = run("infer", "--onnx", SHIPPED, "--scene", scene, "--out", tmp_path / "x.json", "--provider", "openvino",
            "--precision-hint", "bf16")
    one_line_error(r, "<command line>: --precision-hint: bf16: this CPU does not compute bf16 natively")
    assert not (tmp_path / "x.json").exists()


def test_a_missing_openvino_names_the_extra_to_install(scene, tmp_path):
    code = "import sys; sys.modules['openvino'] = None; from runtime.cli.main import main; main()"
    r = subprocess.run([sys.executable, "-c", code, "infer", "--onnx", str(SHIPPED), "--scene", str(scene), "--out",
                        str(tmp_path / "x.json"), "--provider", "openvino"], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert r.returncode == 2
    assert r.stderr == ('error: <command line>: --provider: openvino: the openvino package is not installed; '
                        'pip install "startrack[openvino]"\n')
