"""scripts/train_gpu.sh at toy size on the CPU: the pool, a budgeted run and the float16 copy that comes back,
which expands to an ordinary checkpoint of the run's weights."""

import os
import subprocess
from pathlib import Path

import pytest
import torch

from runtime.core.errors import InputError
from startrack_model.checkpoint import expand_half_checkpoint, read_checkpoint, save_half_checkpoint

ROOT = Path(__file__).resolve().parents[2]


def test_train_gpu_script_runs_at_toy_size_on_the_cpu(tmp_path):
    env = dict(os.environ, DEVICE="cpu", PRECISION="--no-bf16", SEEDS="11", SCENES="2", FRAMES="2", WIDTH="352",
               HEIGHT="192", BATCH="2", BUDGET="0.001", JOBS="2", STEPS="3", WORK=str(tmp_path / "work"),
               OMP_NUM_THREADS="1")
    r = subprocess.run(["bash", str(ROOT / "scripts" / "train_gpu.sh"), str(tmp_path / "out")], env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == ["data.log", "gpu.half.pt", "train.log"]
    assert "seeds 11 x 2 scenes x 2 frames at 352x192" in (out / "data.log").read_text()
    log = (out / "train.log").read_text()
    assert "step 1 loss" in log and "the time budget is spent after step 1" in log
    run = read_checkpoint(tmp_path / "work" / "gpu.pt")
    assert run["train"]["step"] == 1 and run["train"]["options"]["batch"] == 2
    expand_half_checkpoint(out / "gpu.half.pt", tmp_path / "back.pt")
    back = read_checkpoint(tmp_path / "back.pt")
    assert "train" not in back and back["meta"]["step"] == 1
    for key, value in run["model"].items():
        expected = value.half().float() if value.is_floating_point() else value
        assert torch.equal(back["model"][key], expected), key


def test_expand_refuses_a_full_checkpoint_and_a_half_copy_holding_float32(tmp_path):
    shipped = ROOT / "artifacts" / "tiny.pt"
    with pytest.raises(InputError) as e:
        expand_half_checkpoint(shipped, tmp_path / "x.pt")
    assert (e.value.field, e.value.problem) == (
        "format", "expected 'startrack.checkpoint-half/1', got 'startrack.checkpoint/1'")
    save_half_checkpoint(shipped, tmp_path / "tiny.half.pt")
    obj = torch.load(tmp_path / "tiny.half.pt", weights_only=True)
    key = next(k for k, v in obj["model"].items() if v.is_floating_point())
    obj["model"][key] = obj["model"][key].float()
    torch.save(obj, tmp_path / "mixed.half.pt")
    with pytest.raises(InputError) as e:
        expand_half_checkpoint(tmp_path / "mixed.half.pt", tmp_path / "x.pt")
    assert e.value.field == f"model.{key}" and "expected dtype torch.float16" in e.value.problem
    assert not (tmp_path / "x.pt").exists()
