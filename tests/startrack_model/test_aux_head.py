"""The training-only dense auxiliary head: exact targets for a hand-placed box, a loss that trains it, and no
trace of it in the model-only checkpoint or the exported graphs."""

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from small_model_setup import rig
from test_train import SIX_CAMS, data, one_thread  # noqa: F401 - fixtures

from runtime.cli.main import main
from runtime.core.errors import InputError
from runtime.scenes.nuscenes_names import TRACKING_CLASSES
from startrack_model.aux_head import (
    AUX_HEAD_FORMAT,
    DenseAuxHead,
    centernet_focal_loss,
    dense_aux_loss,
    dense_targets,
    heatmap_proposals,
    load_aux_head,
    read_aux_head,
)
from startrack_model.builder import build_model
from startrack_model.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from startrack_model.train import TrainOptions, train

ROOT = Path(__file__).resolve().parents[2]
W, H = 96, 64  # small_model_setup.rig: focal W / 2 = 48 at the image centre


def car_at(x, y, z=0.0, size=(2.0, 4.0, 1.5)):
    return np.array([[x, y, z, *np.log(size), 0.0, 1.0, 0.0, 0.0]], np.float32)


def test_a_box_ahead_peaks_at_its_projected_cell_with_its_depth_and_offset():
    e2i = rig().astype(np.float64)  # camera 0 forward, camera 1 backward
    # 10 m ahead, 1 m left: u = 48 - 48 * 1 / 10 = 43.2 px, v = 32 px; cells of 8 px -> (5.4, 4.0)
    t = dense_targets(car_at(10.0, 1.0), np.array([2]), e2i, image_hw=(H, W), feat_hw=(H // 8, W // 8),
                      num_classes=len(TRACKING_CLASSES))
    assert t["heatmap"].shape == (2, 7, 8, 12)
    np.testing.assert_array_equal(t["index"], [[0, 4, 5]])  # camera 0 only: it is behind camera 1
    assert t["heatmap"][0, 2, 4, 5] == 1.0 and t["heatmap"][1].max() == 0.0
    assert t["heatmap"][0, [0, 1, 3, 4, 5, 6]].max() == 0.0  # only its class
    np.testing.assert_allclose(t["log_depth"], [math.log(10.0)], rtol=1e-6)
    np.testing.assert_allclose(t["offset"], [[0.4, 0.0]], atol=1e-5)
    nothing = dense_targets(car_at(0.2, 0.0), np.array([0]), e2i, image_hw=(H, W), feat_hw=(8, 12), num_classes=7)
    assert nothing["heatmap"].max() == 0.0 and len(nothing["index"]) == 0  # nearer than MIN_DEPTH to both


def test_the_focal_loss_is_zero_only_for_a_perfect_heatmap_and_the_head_learns_it():
    target = torch.zeros(1, 1, 4, 4)
    target[0, 0, 1, 2] = 1.0
    perfect = torch.where(target > 0, torch.tensor(20.0), torch.tensor(-20.0))
    assert float(centernet_focal_loss(perfect, target)) < 1e-6
    assert float(centernet_focal_loss(torch.zeros(1, 1, 4, 4), target)) > 0.1

    torch.manual_seed(0)
    head = DenseAuxHead(in_channels=8, num_classes=7, hidden=16)
    feat = torch.randn(2, 8, 8, 12)
    t = dense_targets(car_at(10.0, 1.0), np.array([2]), rig().astype(np.float64), image_hw=(H, W), feat_hw=(8, 12),
                      num_classes=7)
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    first = float(dense_aux_loss(head, feat, t).detach())
    for _ in range(60):
        opt.zero_grad()
        loss = dense_aux_loss(head, feat, t)
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.2 * first


@pytest.mark.usefixtures("one_thread")
def test_the_head_lives_in_the_training_state_only(data, tmp_path):  # noqa: F811
    out = tmp_path / "ckpt.pt"
    train(data=data, out=out, config=SIX_CAMS, progress=False,
          options=TrainOptions(steps=2, lr=1e-3, bf16=False, aux_weight=1.0, save_every=1, snapshot_every=1))
    obj = read_checkpoint(out)
    assert set(obj["model"]) == set(build_model(SIX_CAMS).state_dict())  # exactly the exported model's weights
    assert obj["train"]["aux_head"] and all(k.startswith(("stem.", "heatmap.", "depth.", "offset."))
                                            for k in obj["train"]["aux_head"])
    load_checkpoint(out)  # strict: would fail on an extra key
    snap = read_checkpoint(tmp_path / "ckpt.step1.pt")
    assert "train" not in snap and snap["meta"]["step"] == 1
    head = load_aux_head(out)  # what the heatmap-proposal experiments read
    assert all(torch.equal(v, obj["train"]["aux_head"][k]) for k, v in head.state_dict().items())
    with pytest.raises(InputError, match="train.aux_head"):
        load_aux_head(tmp_path / "ckpt.step1.pt")  # model-only: no head
    before = obj["train"]["aux_head"]
    train(data=data, out=out, options=TrainOptions(steps=3), resume=True, progress=False)
    after = read_checkpoint(out)["train"]["aux_head"]
    assert any(not torch.equal(before[k], after[k]) for k in before)  # resumed, and still training the head


def test_proposals_from_a_perfect_head_come_back_to_the_box_centres():
    """heatmap_proposals inverts dense_targets: a head that outputs exactly the targets gives back the centres of
    the two cars (one per camera), and the next maximum is far weaker."""
    e2i = rig().astype(np.float64)
    pc_range = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    boxes = np.concatenate([car_at(10.0, 1.0, 0.5), car_at(-20.0, -2.0, -0.5)])
    t = dense_targets(boxes, np.array([0, 2]), e2i, image_hw=(H, W), feat_hw=(8, 12), num_classes=7)
    assert len(t["index"]) == 2
    heat = torch.from_numpy(np.where(t["heatmap"] > 0, 20.0 * t["heatmap"] - 10.0, -20.0).astype(np.float32))
    depth, off = torch.zeros(2, 1, 8, 12), torch.zeros(2, 2, 8, 12)
    for (v, r, c), d, o in zip(t["index"], t["log_depth"], t["offset"]):
        depth[v, 0, r, c], off[v, :, r, c] = float(d), torch.from_numpy(o)
    ref, score = heatmap_proposals(heat, depth, off, e2i, image_hw=(H, W), pc_range=pc_range, k=3, min_score=0.5)
    lo, hi = np.asarray(pc_range[:3]), np.asarray(pc_range[3:])
    centres = ref[:2] * (hi - lo) + lo
    found = sorted(map(tuple, np.round(centres, 3)))
    assert found == [(-20.0, -2.0, -0.5), (10.0, 1.0, 0.5)]
    np.testing.assert_allclose(score[:2], 1.0 / (1.0 + math.exp(-10.0)), rtol=1e-6)  # the peaks' logit of 10
    assert score[2] < 1e-4  # the next maximum is a Gaussian tail cell, far below the min_score a caller sets


@pytest.fixture(scope="module")
def trained_run(data, tmp_path_factory):  # noqa: F811
    """A 2-step run with the auxiliary head (its training state holds the head) and its model-only weights."""
    root = tmp_path_factory.mktemp("aux_run")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    train(data=data, out=root / "run.pt", config=SIX_CAMS, progress=False,
          options=TrainOptions(steps=2, lr=1e-3, bf16=False, aux_weight=1.0, save_every=2))
    torch.set_num_threads(threads)
    model, _, _ = load_checkpoint(root / "run.pt")
    save_checkpoint(root / "model.pt", model, SIX_CAMS)
    return root


@pytest.mark.parametrize("source", ["head file", "training checkpoint"])
def test_a_run_started_with_init_aux_head_trains_that_head(data, trained_run, tmp_path, source):  # noqa: F811
    """scripts/aux_head.py keeps the run's head bit for bit; `train --init-aux-head` starts from it, not from a
    fresh one. At a learning rate of 1e-20 one AdamW step moves no float32 weight of this size, so the head the run
    saves is exactly the one it started from."""
    run = read_checkpoint(trained_run / "run.pt")["train"]["aux_head"]
    head = tmp_path / "head.pt"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "aux_head.py"), str(trained_run / "run.pt"),
                        str(head), "--note", "the unit run"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "(step 2)" in r.stderr, r.stderr
    state, cfg, meta = read_aux_head(head, SIX_CAMS)
    assert cfg == SIX_CAMS and meta == {"created_by": "scripts/aux_head.py", "from": "run.pt", "step": 2,
                                        "note": "the unit run"}
    assert state.keys() == run.keys() and all(torch.equal(state[k], run[k]) for k in run)

    start = head if source == "head file" else trained_run / "run.pt"
    r = CliRunner().invoke(main, ["train", "--data", str(data), "--init", str(trained_run / "model.pt"),
                                  "--init-aux-head", str(start), "--aux-weight", "1", "--steps", "1", "--lr", "1e-20",
                                  "--no-bf16", "--threads", "1", "--out", str(tmp_path / "next.pt")])
    assert r.exit_code == 0, r.output
    after = read_checkpoint(tmp_path / "next.pt")["train"]["aux_head"]
    assert all(torch.equal(after[k], run[k]) for k in run)
    torch.manual_seed(0 + 1)  # the fresh head such a run would have had: seeded by --seed + 1
    fresh = DenseAuxHead(in_channels=SIX_CAMS.embed_dims, num_classes=SIX_CAMS.num_classes).state_dict()
    assert not torch.equal(fresh["stem.0.weight"], run["stem.0.weight"])


def _head_file(path, mutate=None, cfg=SIX_CAMS):
    torch.manual_seed(1)
    state = DenseAuxHead(in_channels=cfg.embed_dims, num_classes=cfg.num_classes).state_dict()
    obj = {"format": AUX_HEAD_FORMAT, "config": cfg.to_dict(), "aux_head": state, "meta": {}}
    if mutate is not None:
        mutate(obj)
    torch.save(obj, path)
    return path


def _set(obj, *keys_value):
    *keys, value = keys_value
    for key in keys[:-1]:
        obj = obj[key]
    obj[keys[-1]] = value


BAD_HEADS = {
    "corrupt": (lambda p: p.write_bytes(b"not a zip archive"), "file: not a weights-only checkpoint"),
    "another format": (lambda p: _head_file(p, lambda o: _set(o, "format", "startrack.aux-head/9")),
                       "format: expected 'startrack.aux-head/1' or 'startrack.checkpoint/1'"),
    "unknown key": (lambda p: _head_file(p, lambda o: _set(o, "extra", 1)), "extra: unknown field"),
    "no meta": (lambda p: _head_file(p, lambda o: o.pop("meta")), "meta: missing"),
    "truncated weight": (lambda p: _head_file(p, lambda o: _set(o, "aux_head", "stem.0.weight",
                                                                 o["aux_head"]["stem.0.weight"][:3])),
                         "aux_head.stem.0.weight: expected shape"),
    "NaN weight": (lambda p: _head_file(p, lambda o: o["aux_head"]["depth.bias"].fill_(float("nan"))),
                   "aux_head.depth.bias: contains NaN or inf"),
    "missing weight": (lambda p: _head_file(p, lambda o: o["aux_head"].pop("offset.weight")),
                       "aux_head.offset.weight: missing"),
    "another model": (lambda p: _head_file(p, cfg=dataclasses.replace(SIX_CAMS, num_classes=3)),
                      "config.num_classes: the head was trained for 3, the model has 7"),
}


@pytest.mark.parametrize("case", sorted(BAD_HEADS))
def test_a_bad_head_file_is_one_line_before_any_output(data, trained_run, tmp_path, case):  # noqa: F811
    make, message = BAD_HEADS[case]
    head = tmp_path / "head.pt"
    make(head)
    out = tmp_path / "out.pt"
    r = CliRunner().invoke(main, ["train", "--data", str(data), "--init", str(trained_run / "model.pt"),
                                  "--init-aux-head", str(head), "--aux-weight", "1", "--steps", "1", "--no-bf16",
                                  "--out", str(out)])
    assert r.exit_code == 2 and r.stderr.count("\n") == 1, r.output
    assert f"{head}: {message}" in r.stderr
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["head.pt"]


@pytest.mark.parametrize("args, message", [
    (["--aux-weight", "0"], "<command line>: --init-aux-head: needs --aux-weight > 0"),
    (["--aux-weight", "1", "--resume"], "<command line>: --init-aux-head: cannot be combined with --resume"),
])
def test_init_aux_head_needs_a_fresh_run_with_the_head(data, trained_run, tmp_path, args, message):  # noqa: F811
    out = tmp_path / "out.pt"
    r = CliRunner().invoke(main, ["train", "--data", str(data), "--init-aux-head", str(trained_run / "run.pt"),
                                  "--out", str(out), "--steps", "1", *args])
    assert r.exit_code == 2 and r.stderr.count("\n") == 1 and message in r.stderr, r.output
    assert not out.exists()


def test_a_model_only_checkpoint_has_no_head_to_start_from(data, trained_run, tmp_path):  # noqa: F811
    r = CliRunner().invoke(main, ["train", "--data", str(data), "--init", str(trained_run / "model.pt"),
                                  "--init-aux-head", str(trained_run / "model.pt"), "--aux-weight", "1",
                                  "--out", str(tmp_path / "out.pt"), "--steps", "1"])
    assert r.exit_code == 2 and r.stderr.count("\n") == 1, r.output
    assert f"{trained_run / 'model.pt'}: train.aux_head: missing" in r.stderr
    assert not (tmp_path / "out.pt").exists()
