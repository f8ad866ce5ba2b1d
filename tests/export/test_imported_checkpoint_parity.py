"""A DETR3D-layout mmcv checkpoint (random values, ResNet-50 layout at width 8 with DCNv2, 2 layers, 20 queries)
through the command line a user runs: import-checkpoint at 160x90, export, parity against the eager model on a
synthetic scene of that size, then infer (onnxruntime) and track (eager), which write the same tracks."""

from artifact_builders import cli

from runtime.evaluation.submission import read_submission
from published_checkpoints import SMALL, detr3d_state_dict, save_mmcv


def test_an_imported_detr3d_checkpoint_exports_and_passes_parity(tmp_path):
    published = save_mmcv(tmp_path / "detr3d.pth", detr3d_state_dict("random", seed=1, **SMALL))
    imported, artifacts, scenes = tmp_path / "imported.pt", tmp_path / "artifacts", tmp_path / "scenes"
    r = cli("import-checkpoint", "--from", "detr3d", published, "--out", imported, "--image-size", "160x90")
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[-1].startswith(f"wrote {imported}: config detr3d_r101 160x90, from detr3d")
    r = cli("export", "--ckpt", imported, "--out", artifacts)
    assert r.returncode == 0, r.stderr
    r = cli("synth", "--out", scenes, "--scenes", 1, "--frames", 2, "--width", 160, "--height", 90)
    assert r.returncode == 0, r.stderr
    (scene,) = scenes.iterdir()
    r = cli("parity", "--ckpt", imported, "--onnx", artifacts, "--scene", scene)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.rstrip().endswith("parity: OK") and "not called" not in r.stdout  # tracks were born too
    r = cli("infer", "--onnx", artifacts, "--scene", scene, "--out", tmp_path / "onnx.json")
    assert r.returncode == 0, r.stderr
    r = cli("track", "--ckpt", imported, "--scene", scene, "--out", tmp_path / "eager.json")
    assert r.returncode == 0, r.stderr
    onnx, eager = (read_submission(tmp_path / f"{n}.json")["results"] for n in ("onnx", "eager"))
    assert list(onnx) == list(eager) and sum(len(b) for b in onnx.values()) > 0
    assert [[b["tracking_id"] for b in boxes] for boxes in onnx.values()] == \
        [[b["tracking_id"] for b in boxes] for boxes in eager.values()]
