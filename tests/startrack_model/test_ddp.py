"""DDP through torchrun: two gloo processes train 2 steps on different clips and end with identical parameters."""

import json
import os
import subprocess
import sys
import textwrap

import torch
from test_train import SIX_CAMS

from runtime.scenes.synth import write_scene
from startrack_model.builder import build_model

WORKER = textwrap.dedent("""
    import json, os, sys
    import torch
    from runtime.tracking.model_config import ModelConfig
    from startrack_model import train as train_module

    data, out_dir, config = sys.argv[1], sys.argv[2], ModelConfig.from_dict(json.loads(sys.argv[3]))
    torch.set_num_threads(1)
    seen = {}
    real_set_train_mode = train_module.set_train_mode

    def keep_model(model, freeze):  # the trained model itself, whichever rank this is
        seen["model"] = model
        real_set_train_mode(model, freeze)

    train_module.set_train_mode = keep_model
    options = train_module.TrainOptions(steps=2, lr=1e-3, seed=0, bf16=False, p_drop=0.5, p_fp=0.5, aux_weight=1.0)
    train_module.train(data=data, out=os.path.join(out_dir, "ckpt.pt"), config=config, options=options,
                       progress=False)
    rank = os.environ["RANK"]
    torch.save(dict(seen["model"].named_parameters()), os.path.join(out_dir, f"rank{rank}.pt"))
""")


def test_two_gloo_processes_hold_identical_parameters_after_two_steps(tmp_path):
    data = tmp_path / "data"
    write_scene(data, 5, 0, 4, 112, 64)  # 4 frames: 2 clips of 3, one per rank
    (tmp_path / "worker.py").write_text(WORKER)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(tmp_path / "worker.py"), str(data), str(tmp_path), json.dumps(SIX_CAMS.to_dict())]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    ranks = [torch.load(tmp_path / f"rank{i}.pt", weights_only=True) for i in range(2)]
    state = torch.load(tmp_path / "ckpt.pt", weights_only=True)["train"]
    assert state["world_size"] == 2 and state["step"] == 2
    assert ranks[0].keys() == ranks[1].keys() and len(ranks[0]) > 100
    for name, value in ranks[0].items():
        assert torch.equal(value, ranks[1][name]), name
    torch.manual_seed(0)  # the start both ranks built
    fresh = dict(build_model(SIX_CAMS).named_parameters())
    moved = [name for name, value in ranks[0].items() if not torch.equal(value, fresh[name])]
    assert any(n.startswith("backbone.") for n in moved) and any(n.startswith("decoder.") for n in moved)
