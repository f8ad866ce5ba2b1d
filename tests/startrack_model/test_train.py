"""Training: tracks move by the inference math, keep their instance, the loss falls on a repeated clip,
checkpoints load and resume bit for bit after a crash, bad input is one line; LMM pretraining lowers its MSE."""

import dataclasses
import io
import socket

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from small_model_setup import SMALL, randomize

from runtime.cli.main import main
from runtime.cli.train import train as train_command
from runtime.core.geometry import make_transform, yaw_to_matrix
from runtime.scenes.reader import read_scene
from runtime.scenes.synth import write_scene
from runtime.tracking.model_config import PRESETS
from runtime.tracking.preprocess import preprocess_frame
from runtime.tracking.thresholds import TrackerThresholds
from runtime.tracking.track_table import TrackTable
from runtime.tracking.tracker import Tracker
from startrack_model import train as train_module
from startrack_model.aux_head import DenseAuxHead
from startrack_model.builder import build_model
from startrack_model.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from startrack_model.clip_dataset import ClipDataset, ClipFrame, FrameTargets, load_training_scenes
from startrack_model.decoder import DecoderLayers
from startrack_model.eager_graphs import EagerGraphs
from startrack_model.lmm_pretrain import GraphsWithoutLmm, collect_pairs, fit_lmm
from startrack_model.losses import LossWeights
from startrack_model.matcher import HungarianMatcher, assign_targets
from startrack_model.sampling import clip_index
from startrack_model.train import ClipLoss, TrainOptions, TrainTracks, train

SIX_CAMS = dataclasses.replace(SMALL, name="unit6", num_cams=6, image_width=112)  # the synth rig has six cameras


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """One synthetic scene of 3 frames at the model's input size: exactly one clip, ~20 visible objects."""
    root = tmp_path_factory.mktemp("synth")
    write_scene(root, 3, 0, 3, 112, 64)
    return root


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # deterministic and polite on a shared machine
    yield
    torch.set_num_threads(threads)


def clip_loss(model, p_drop=0.0, p_fp=0.0):
    return ClipLoss(model, matcher=HungarianMatcher(), weights=LossWeights(), p_drop=p_drop, p_fp=p_fp, bf16=False)


def bare_frame(ego_to_world, timestamp_us, instances=()):
    targets = FrameTargets(np.zeros((len(instances), 10), np.float32), np.zeros(len(instances), np.int64),
                           tuple(instances))
    return ClipFrame(None, None, ego_to_world, timestamp_us, targets)


def test_carried_tracks_move_exactly_as_the_inference_tracker_moves_them():
    torch.manual_seed(0)
    model = build_model(SMALL).eval()
    randomize(model)  # a non-identity LMM and track embedding
    rng = np.random.default_rng(0)
    t = 4
    query = rng.standard_normal((t, SMALL.embed_dims)).astype(np.float32)
    ref = rng.uniform(0.2, 0.8, (t, 3)).astype(np.float32)
    box = np.zeros((t, 10), np.float32)
    box[:, 8:10] = rng.uniform(-10, 10, (t, 2))
    pose0 = make_transform(yaw_to_matrix(0.3), [5.0, -2.0, 0.0])
    pose1 = make_transform(yaw_to_matrix(0.45), [9.0, -1.0, 0.1])
    tracker = Tracker(EagerGraphs(model))
    tracker.tracks = TrackTable(query, ref, box, np.ones(t, np.float32), np.zeros(t, np.int64), np.arange(t),
                                np.zeros(t, np.int64))
    tracker.prev_pose, tracker.prev_timestamp_us = pose0, 1_000_000
    tracker.predict(pose1, 1_500_000)

    carried = clip_loss(model).carry(TrainTracks(torch.from_numpy(query), ref, box[:, 8:10], list("abcd")),
                                     bare_frame(pose0, 1_000_000), bare_frame(pose1, 1_500_000))
    np.testing.assert_array_equal(carried.ref, tracker.tracks.ref)
    np.testing.assert_allclose(carried.query.detach().numpy(), tracker.tracks.query, rtol=1e-5, atol=1e-6)
    assert carried.instances == list("abcd")


def test_selected_tracks_keep_their_instance_absent_or_not_then_drop_and_false_positives():
    torch.manual_seed(0)
    model = build_model(SMALL)
    q, d, n, c = SMALL.num_queries, SMALL.num_layers, SMALL.num_queries + 4, SMALL.embed_dims
    out = DecoderLayers(torch.randn(d, n, c), torch.rand(d, n, 3), torch.zeros(d, n, 7), torch.zeros(d, n, 10))
    boxes = np.zeros((n, 10), np.float32)
    boxes[:q, 0] = np.arange(q) * 10.0  # detection i at x = 10 i metres
    boxes[q] = [21.0, 0, 0, 0, 0, 0, 0, 1, 3.0, -1.0]  # track "b", nearest to detection 2
    boxes[q + 1, 0] = 1.0  # track "c", nearest to detection 0
    target = np.full(n, -1)
    target[1], target[q], target[q + 3] = 0, 1, 2  # detection 1 -> "a", track keeps "b", fp track -> new "d"
    carried = ["b", "c", "", ""]  # "c" is absent in this frame; the two false positives: one matched, one not
    frame = bare_frame(np.eye(4), 0, instances=("a", "b", "d"))
    rng = np.random.default_rng(0)

    kept = clip_loss(model).select(out, target, boxes, frame, rng, carried)
    # real tracks first (the absent one too), then the false positive that found an object, then fresh matches
    assert kept.instances == ["b", "c", "d", "a"]
    np.testing.assert_array_equal(kept.query.detach().numpy(), out.query[-1, [q, q + 1, q + 3, 1]].numpy())
    np.testing.assert_array_equal(kept.ref, out.ref[-1, [q, q + 1, q + 3, 1]].numpy())
    np.testing.assert_array_equal(kept.velocity, [[3.0, -1.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])

    with_fp = clip_loss(model, p_fp=1.0).select(out, target, boxes, frame, rng, carried)
    assert with_fp.instances == ["b", "c", "d", "a", "", "", "", ""]  # the free detection nearest to each
    np.testing.assert_array_equal(with_fp.query.detach().numpy(),
                                  out.query[-1, [q, q + 1, q + 3, 1, 2, 0, 3, 4]].numpy())
    assert clip_loss(model, p_drop=1.0, p_fp=1.0).select(out, target, boxes, frame, rng, carried).instances == []


def test_a_false_positive_track_may_match_an_object_that_appears_a_real_one_waits_for_its_own():
    q = 3
    targets = FrameTargets(np.array([[0.0] * 10, [50.0] + [0.0] * 9], np.float32), np.zeros(2, np.int64),
                           ("old", "new"))
    logits = np.full((q + 2, 7), -5.0)
    boxes = np.full((q + 2, 10), 30.0, np.float32)  # the detections are far from both objects
    boxes[q + 1] = [50.0] + [0.0] * 9  # the false-positive track sits on the object that appeared
    target = assign_targets(HungarianMatcher(), logits, boxes, q, ["gone", ""], targets)
    assert target[q] == -1  # the real track's object is absent: no object, and no other object is given to it
    assert target[q + 1] == 1  # Hungarian picks the false-positive slot for "new"
    assert sorted(target[:q].tolist()) == [-1, -1, 0]  # "old" (no track claims it) goes to a detection


def hand_clip(data, per_frame):
    """The fixture scene's 3 frames (real images) with hand-made targets: per frame, (instance, x, y) cars."""
    def targets(objects):
        boxes = [[x, y, 0.8, np.log(1.8), np.log(4.0), np.log(1.6), 0.0, 1.0, 0.0, 0.0] for _, x, y in objects]
        return FrameTargets(np.asarray(boxes, np.float32).reshape(-1, 10), np.zeros(len(objects), np.int64),
                            tuple(inst for inst, _, _ in objects))

    frames = ClipDataset([read_scene(next(data.iterdir()))], SIX_CAMS, 3)[0]
    return [dataclasses.replace(f, targets=targets(objects)) for f, objects in zip(frames, per_frame)]


def recorded(monkeypatch, name):
    """Replace train_module.<name> by a wrapper that records every result; -> the list of results."""
    calls, real = [], getattr(train_module, name)

    def wrapper(*args, **kwargs):
        calls.append((args, real(*args, **kwargs)))
        return calls[-1][1]

    monkeypatch.setattr(train_module, name, wrapper)
    return calls


def test_an_object_hidden_in_the_middle_frame_is_matched_to_the_same_track_query_in_frame_3(data, monkeypatch):
    calls = recorded(monkeypatch, "assign_targets")
    torch.manual_seed(0)
    clip = hand_clip(data, [[("x", 10.0, 2.0)], [], [("x", 11.0, 2.0), ("y", -8.0, 3.0)]])
    clip_loss(build_model(SIX_CAMS)).forward([clip], np.random.default_rng(0))
    q, d = SIX_CAMS.num_queries, SIX_CAMS.num_layers
    assert len(calls) == 3 * d
    (_, _, _, _, tracks1, _), target1 = calls[d - 1][0], calls[d - 1][1]  # frame 1, last layer
    assert tracks1 == [] and sorted(target1.tolist()) == [-1] * (q - 1) + [0]
    (_, _, _, _, tracks2, _), target2 = calls[2 * d - 1]
    assert tracks2 == ["x"] and target2[q] == -1  # hidden: the track stays, supervised as "no object"
    (_, _, _, _, tracks3, frame3), target3 = calls[3 * d - 1]
    assert tracks3 == ["x"] and target3[q] == frame3.instances.index("x") == 0  # back: the same track query
    assert sorted(target3[:q].tolist()) == [-1] * (q - 1) + [1]  # only "y" goes to a fresh detection


def test_the_frame_3_loss_reaches_the_frame_2_decoder_output_query(data, monkeypatch):
    torch.manual_seed(0)
    model = build_model(SIX_CAMS)
    outs, real_decode = [], model.decode
    monkeypatch.setattr(model, "decode", lambda *args: outs.append(real_decode(*args)) or outs[-1])
    losses = recorded(monkeypatch, "layer_losses")
    clip = hand_clip(data, [[("x", 10.0, 2.0)], [("x", 10.5, 2.0)], [("x", 11.0, 2.0)]])
    clip_loss(model).forward([clip], np.random.default_rng(0))
    d, q = SIX_CAMS.num_layers, SIX_CAMS.num_queries
    frame3_loss = sum(cls + box for _, (cls, box) in losses[2 * d:])
    (grad,) = torch.autograd.grad(frame3_loss, outs[1].query, allow_unused=True)  # frame 2's [D, N, C]
    assert grad is not None
    reached = np.flatnonzero(grad.abs().sum(dim=2).flatten().numpy()).tolist()
    assert reached == [(d - 1) * (q + 1) + q]  # exactly the last layer's row of x's track, the one carried


def test_clip_order_is_a_seeded_permutation_per_epoch():
    order = [clip_index(s, rank=0, world=1, num_clips=5, seed=3) for s in range(10)]
    assert sorted(order[:5]) == sorted(order[5:]) == list(range(5)) and order[:5] != order[5:]
    two = [clip_index(s, rank=r, world=2, num_clips=5, seed=3) for s in range(5) for r in range(2)]
    assert two == order


def test_loss_falls_on_one_repeated_clip_and_the_checkpoint_loads(data, tmp_path):
    out = tmp_path / "ckpt.pt"
    result = train(data=data, out=out, config=SIX_CAMS, progress=False,
                   options=TrainOptions(steps=30, lr=5e-3, seed=0, bf16=False))
    assert result.step == 30 and len(result.losses) == 30 and all(np.isfinite(result.losses))
    assert np.mean(result.losses[-5:]) < 0.7 * result.losses[0], result.losses
    model, cfg, _ = load_checkpoint(out)
    assert cfg == SIX_CAMS
    meta = read_checkpoint(out)["meta"]
    assert meta["step"] == 30 and meta["created_by"] == "startrack train"


class SimulatedCrash(Exception):
    pass


def test_resume_after_a_crash_continues_bit_for_bit(data, tmp_path, monkeypatch):
    options = TrainOptions(steps=4, lr=1e-3, seed=1, bf16=False, save_every=2, p_drop=0.5, p_fp=0.5)
    straight = tmp_path / "straight.pt"
    train(data=data, out=straight, config=SIX_CAMS, options=options, progress=False)

    crashed = tmp_path / "crashed.pt"
    real_save = train_module._save

    def save_then_crash(*args):
        real_save(*args)
        raise SimulatedCrash("after the step-2 checkpoint")

    monkeypatch.setattr(train_module, "_save", save_then_crash)
    with pytest.raises(SimulatedCrash):
        train(data=data, out=crashed, config=SIX_CAMS, options=options, progress=False)
    monkeypatch.setattr(train_module, "_save", real_save)
    assert read_checkpoint(crashed)["train"]["step"] == 2
    resumed = train(data=data, out=crashed, options=dataclasses.replace(options, lr=1.0), resume=True, progress=False)
    assert resumed.step == 4 and len(resumed.losses) == 2  # the saved lr wins over the new one
    a, b = read_checkpoint(straight), read_checkpoint(crashed)
    assert a["train"]["step"] == b["train"]["step"] == 4
    for key, value in a["model"].items():
        assert torch.equal(value, b["model"][key]), key


def test_frozen_groups_keep_weights_and_batchnorm_statistics(data, tmp_path):
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "init.pt", build_model(SIX_CAMS), SIX_CAMS)
    train(data=data, out=tmp_path / "out.pt", init=str(tmp_path / "init.pt"), progress=False,
          options=TrainOptions(steps=2, lr=1e-3, bf16=False, freeze=("backbone", "lmm")))
    before, after = read_checkpoint(tmp_path / "init.pt")["model"], read_checkpoint(tmp_path / "out.pt")["model"]
    frozen = ("backbone.", "fpn.", "lmm.")  # weights and BatchNorm running statistics alike
    changed = [key for key, value in before.items() if not torch.equal(value, after[key])]
    assert not [key for key in changed if key.startswith(frozen)]
    assert any(key.startswith("decoder.") for key in changed) and any(key.startswith("queries.") for key in changed)


@pytest.mark.filterwarnings("ignore:Grad strides do not match bucket view strides")  # DDP on 1x1 conv grads
def test_a_one_process_torchrun_group_trains_exactly_as_no_group(data, tmp_path, monkeypatch):
    options = TrainOptions(steps=2, lr=1e-3, seed=2, bf16=False, p_drop=0.5, p_fp=0.5)
    train(data=data, out=tmp_path / "plain.pt", config=SIX_CAMS, options=options, progress=False)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for name, value in (("WORLD_SIZE", "1"), ("RANK", "0"), ("LOCAL_RANK", "0"), ("MASTER_ADDR", "127.0.0.1"),
                        ("MASTER_PORT", str(port))):
        monkeypatch.setenv(name, value)  # what torchrun sets
    train(data=data, out=tmp_path / "ddp.pt", config=SIX_CAMS, options=options, progress=False)
    assert not torch.distributed.is_initialized()  # the group is torn down again
    a, b = read_checkpoint(tmp_path / "plain.pt"), read_checkpoint(tmp_path / "ddp.pt")
    assert b["train"]["world_size"] == 1
    for key, value in a["model"].items():
        assert torch.equal(value, b["model"][key]), key


def test_a_resume_with_fewer_steps_is_a_cooldown_branch_on_the_schedules_tail(data, tmp_path, monkeypatch):
    """A copy of a 40-step run's state after its first step, resumed with --steps 4: each of its 3 steps, the first
    included, takes the rate of a 4-step schedule (ending at min_lr_ratio); the run itself is left near its peak."""
    options = TrainOptions(steps=40, lr=1e-3, seed=1, bf16=False, warmup_steps=0, clip_len=1)
    run = tmp_path / "run.pt"
    assert train(data=data, out=run, config=SIX_CAMS, options=options, progress=False, time_budget=1e-9).step == 1
    branch = tmp_path / "branch.pt"
    branch.write_bytes(run.read_bytes())
    seen = []
    real = torch.optim.AdamW.step

    def record(self, *args, **kwargs):
        seen.append(self.param_groups[0]["lr"])
        return real(self, *args, **kwargs)

    monkeypatch.setattr(torch.optim.AdamW, "step", record)
    assert train(data=data, out=branch, options=dataclasses.replace(options, steps=4), resume=True,
                 progress=False).step == 4
    monkeypatch.undo()
    want = [1e-3 * train_module.lr_factor(s, steps=4, warmup=0, min_ratio=options.min_lr_ratio) for s in (1, 2, 3)]
    assert seen == want
    saved = read_checkpoint(branch)["train"]
    assert saved["options"]["steps"] == 4 and saved["scheduler"]["_last_lr"] == [1e-3 * options.min_lr_ratio]
    assert read_checkpoint(run)["train"]["scheduler"]["_last_lr"] == [
        1e-3 * train_module.lr_factor(1, steps=40, warmup=0, min_ratio=options.min_lr_ratio)]


def test_command_trains_resumes_and_refuses_bad_input(data, tmp_path):
    runner = CliRunner()
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "init.pt", build_model(SIX_CAMS), SIX_CAMS)
    out = str(tmp_path / "out.pt")
    base = ["train", "--data", str(data), "--init", str(tmp_path / "init.pt"), "--out", out, "--threads", "1"]
    r = runner.invoke(main, base + ["--steps", "2", "--no-bf16", "--track-drop", "0.25"])
    assert r.exit_code == 0, r.output
    assert "step 2" in r.stdout and "train" in r.stderr  # the progress bar is on stderr
    assert read_checkpoint(out)["train"]["options"]["p_drop"] == 0.25
    r = runner.invoke(main, ["train", "--data", str(data), "--out", out, "--resume", "--steps", "3"])
    assert r.exit_code == 0, r.output
    assert read_checkpoint(out)["train"]["step"] == 3
    assert read_checkpoint(out)["train"]["options"]["p_drop"] == 0.25  # a resume keeps the run's options
    tampered = torch.load(out, weights_only=True)
    tampered["train"]["options"]["balance_classes"] = True  # an option this version does not have
    buf = io.BytesIO()
    torch.save(tampered, buf)
    (tmp_path / "tampered.pt").write_bytes(buf.getvalue())
    r = runner.invoke(main, ["train", "--data", str(data), "--out", str(tmp_path / "tampered.pt"), "--resume",
                             "--steps", "4"])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert r.stderr == f"error: {tmp_path / 'tampered.pt'}: train.options.balance_classes: unknown field\n"

    for args in (["train", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x.pt")],
                 ["train", "--data", str(tmp_path), "--out", str(tmp_path / "x.pt")],  # no scene.json below
                 base + ["--steps", "1"],  # --out exists without --resume
                 ["train", "--data", str(data), "--out", str(tmp_path / "x.pt"), "--steps", "0"],
                 ["train", "--data", str(data), "--out", str(tmp_path / "x.pt"), "--pretrain-lmm"]):
        r = runner.invoke(main, args)
        assert r.exit_code == 2, (args, r.output)
        assert r.stderr.count("\n") == 1 and "Traceback" not in r.output, r.output
    assert not (tmp_path / "x.pt").exists()
    for value in ("1", "-0.1", "nan"):
        r = runner.invoke(main, ["train", "--data", str(data), "--out", str(tmp_path / "x.pt"), "--track-drop",
                                 value])
        assert r.exit_code == 2
        assert r.stderr == f"error: <command line>: --track-drop: must be in [0, 1), got {float(value)}\n"
    assert not (tmp_path / "x.pt").exists()


def test_a_scene_with_another_camera_count_is_one_line_before_any_step(data, tmp_path):
    """The 6-camera scene against a 2-camera model: refused when the clips are built, before the precision line."""
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "two_cams.pt", build_model(SMALL), SMALL)
    r = CliRunner().invoke(main, ["train", "--data", str(data), "--init", str(tmp_path / "two_cams.pt"), "--out",
                                  str(tmp_path / "x.pt"), "--steps", "1", "--threads", "1"])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert r.stderr == (f"error: {data / 'synth-s3-000' / 'scene.json'}: cameras: the model expects 2 cameras, "
                        "the scene has 6\n")
    assert not (tmp_path / "x.pt").exists()


def test_native_bf16_needs_amx_or_avx512_bf16_on_a_cpu(monkeypatch):
    cpu = torch.device("cpu")
    for amx, avx512_bf16, expected in ((True, False, (True, "the CPU has AMX")),
                                       (False, True, (True, "the CPU has AVX512-BF16")),
                                       (False, False, (False, "the CPU has no AMX or AVX512-BF16 (AVX2), where "
                                                              "bfloat16 is emulated and several times slower"))):
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX2")
        assert train_module.native_bf16(cpu) == expected


def test_the_precision_is_the_machines_unless_a_flag_names_it_also_on_resume(data, tmp_path, monkeypatch):
    runner = CliRunner()
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "init.pt", build_model(SIX_CAMS), SIX_CAMS)
    out = str(tmp_path / "out.pt")
    native, why = train_module.native_bf16(torch.device("cpu"))
    r = runner.invoke(main, ["train", "--data", str(data), "--init", str(tmp_path / "init.pt"), "--out", out,
                             "--threads", "1", "--steps", "1"])
    assert r.exit_code == 0, r.output
    assert r.stderr.startswith(f"train: bfloat16 autocast {'on' if native else 'off'} ({why})\n"
                               "train: 1 CPU thread (--threads; a checkpoint does not keep it)\n")
    assert read_checkpoint(out)["train"]["options"]["bf16"] is native
    # Resumed on a machine of the other kind: its own precision, and a word that the run changed it.
    monkeypatch.setattr(train_module, "native_bf16", lambda device: (not native, "the other machine"))
    r = runner.invoke(main, ["train", "--data", str(data), "--out", out, "--resume", "--steps", "2"])
    assert r.exit_code == 0, r.output
    assert r.stderr.startswith(f"train: bfloat16 autocast {'off' if native else 'on'} (the other machine); the run "
                               f"was saved with it {'on' if native else 'off'}\n")
    assert read_checkpoint(out)["train"]["options"]["bf16"] is (not native)
    torch.set_num_threads(2)  # what torch's default is on a 2-core machine: a resume without --threads runs at it
    r = runner.invoke(main, ["train", "--data", str(data), "--out", out, "--resume", "--steps", "3", "--no-bf16"])
    assert r.exit_code == 0, r.output
    assert r.stderr.startswith("train: bfloat16 autocast off (--no-bf16)\n"
                               "train: 2 CPU threads (--threads; a checkpoint does not keep it)\n")
    assert read_checkpoint(out)["train"]["options"]["bf16"] is False
    assert read_checkpoint(out)["train"]["step"] == 3


def test_track_drop_default_is_the_training_default():
    """The command line (which must not import torch to parse) states the same default as TrainOptions."""
    default = next(p.default for p in train_command.params if p.name == "track_drop")
    assert default == TrainOptions().p_drop == 0.1


def test_lmm_pretraining_lowers_its_mse_and_touches_nothing_else(data):
    torch.manual_seed(0)
    model = build_model(SIX_CAMS).eval()
    randomize(model, std=0.05)
    everyone = TrackerThresholds(birth=0.0, keep=0.0)  # every query becomes a track: many pairs from 3 frames
    pairs = collect_pairs(model, [read_scene(next(data.iterdir()))], everyone)
    q = SIX_CAMS.num_queries
    assert len(pairs) == q + 2 * q  # frame 1 carries the Q tracks born in frame 0, frame 2 those and Q more
    lmm_before = {k: v.clone() for k, v in model.lmm.state_dict().items()}
    others_before = {k: v.clone() for k, v in model.state_dict().items() if not k.startswith("lmm.")}
    before, after = fit_lmm(model, pairs, steps=150, lr=3e-3, batch_size=32)
    assert after < 0.2 * before, (before, after)
    assert any(not torch.equal(v, model.lmm.state_dict()[k]) for k, v in lmm_before.items())
    for k, v in model.state_dict().items():
        if not k.startswith("lmm."):
            assert torch.equal(v, others_before[k]), k


def test_lmm_pairs_need_the_track_shown_at_t_and_at_t_plus_1(data):
    torch.manual_seed(0)
    model = build_model(SIX_CAMS).eval()
    randomize(model, std=0.05)
    scene = read_scene(next(data.iterdir()))
    # birth 0: every query is born and no track is ever removed, so keep decides only which pairs count
    tracker, scores = Tracker(GraphsWithoutLmm(model), TrackerThresholds(birth=0.0, keep=0.0)), []
    for frame in scene.frames:
        tracker.step(*preprocess_frame(scene, frame, tracker.graphs.config), frame.ego_to_world, frame.timestamp_us)
        scores.append(dict(zip(tracker.tracks.id.tolist(), tracker.tracks.score.tolist())))
    th = TrackerThresholds(birth=0.0, keep=float(np.median(list(scores[1].values()))))  # half the tracks miss
    shown = [{i: s >= th.keep for i, s in frame.items()} for frame in scores]
    both = sum(1 for t in range(len(shown) - 1) for i, ok in shown[t].items() if ok and shown[t + 1].get(i))
    at_t = sum(1 for t in range(len(shown) - 1) for i, ok in shown[t].items() if ok and i in shown[t + 1])
    assert 0 < both < at_t  # the case exists in this scene
    assert len(collect_pairs(model, [scene], th)) == both


def test_pretrain_command_refuses_a_model_that_keeps_no_tracks(data, tmp_path):
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "fresh.pt", build_model(SIX_CAMS), SIX_CAMS)  # scores ~0.01: nothing is born
    r = CliRunner().invoke(main, ["train", "--pretrain-lmm", "--init", str(tmp_path / "fresh.pt"), "--data", str(data),
                                  "--out", str(tmp_path / "lmm.pt"), "--threads", "1"])
    errors = [line for line in r.stderr.splitlines() if line.startswith("error: ")]  # after the progress bar's label
    assert r.exit_code == 2 and len(errors) == 1 and "nothing to fit the LMM to" in errors[0], r.output
    assert "Traceback" not in r.output
    assert not (tmp_path / "lmm.pt").exists()


@pytest.mark.parametrize("preset_name", ["detr3d_r101", "mutr3d_r101"])
def test_a_published_architecture_trains_at_a_small_size_with_its_stem_stage_1_and_batchnorm_fixed(
        data, tmp_path, preset_name):
    """DETR3D's and MUTR3D's layout (caffe ResNet with DCNv2, frozen BN and stage 1, LiDAR frame; MUTR3D's FPN BN,
    feature embeddings and size-accumulating head) at a ResNet-50 layout, 2 layers, 20 queries, C = 64, on a
    112x64 input that the backbone graph pads to 128x64."""
    cfg = dataclasses.replace(PRESETS[preset_name], name=f"{preset_name}-unit", backbone_depth=50, num_layers=2,
                              num_queries=20, embed_dims=64, ffn_dims=128, image_height=64, image_width=112)
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "init.pt", build_model(cfg), cfg)
    result = train(data=data, out=tmp_path / "out.pt", init=str(tmp_path / "init.pt"), progress=False,
                   options=TrainOptions(steps=3, lr=1e-3, seed=0, bf16=False, clip_len=1))
    assert result.step == 3 and all(np.isfinite(result.losses))
    before, after = read_checkpoint(tmp_path / "init.pt")["model"], read_checkpoint(tmp_path / "out.pt")["model"]
    changed = {key for key, value in before.items() if not torch.equal(value, after[key])}
    fixed = [k for k in before if k.startswith(("backbone.conv1.", "backbone.bn1.", "backbone.stages.0."))
             or (k.startswith("backbone.") and ".bn" in k) or ".downsample.1." in k]
    assert fixed and not changed & set(fixed)
    assert "backbone.stages.2.0.conv2.conv_offset.weight" in changed  # the deformable offsets learn
    assert any(k.startswith("decoder.heads.") for k in changed)


def test_a_batch_of_two_clips_is_the_mean_of_the_two_alone(tmp_path):
    """Frame k of both clips goes through the backbone as one batch; loss and gradients are the clips' means."""
    root = tmp_path / "two"
    for i in range(2):
        write_scene(root, 3, i, 2, 112, 64)
    dataset = ClipDataset([read_scene(d) for d in sorted(root.iterdir())], SIX_CAMS, 2)
    torch.manual_seed(0)
    model = build_model(SIX_CAMS).eval()  # no dropout and fixed BatchNorm statistics: the clips are independent
    params = [p for p in model.parameters() if p.requires_grad]

    def loss_and_grads(clips):
        model.zero_grad(set_to_none=True)
        loss, stats = clip_loss(model).forward(clips, np.random.default_rng(0))
        loss.backward()
        return float(loss.detach()), stats, [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in params]

    a, stats_a, grads_a = loss_and_grads([dataset[0]])
    b, stats_b, grads_b = loss_and_grads([dataset[1]])
    both, stats, grads = loss_and_grads([dataset[0], dataset[1]])
    assert a != b and both == pytest.approx((a + b) / 2, rel=1e-5)
    assert stats["objects"] == (stats_a["objects"] + stats_b["objects"]) / 2
    for g, ga, gb in zip(grads, grads_a, grads_b):
        torch.testing.assert_close(g, (ga + gb) / 2, rtol=1e-4, atol=1e-6)


def test_batch_b_trains_on_samples_step_times_b_to_step_times_b_plus_b(data, tmp_path, monkeypatch):
    seen = []
    real = train_module.ClipSampler.__call__
    monkeypatch.setattr(train_module.ClipSampler, "__call__",
                        lambda self, step, **kw: seen.append(step) or real(self, step, **kw))
    result = train(data=data, out=tmp_path / "b3.pt", config=SIX_CAMS, progress=False,
                   options=TrainOptions(steps=2, seed=0, bf16=False, batch=3))
    assert result.step == 2 and seen == [0, 1, 2, 3, 4, 5]
    assert read_checkpoint(tmp_path / "b3.pt")["train"]["options"]["batch"] == 3


@pytest.mark.parametrize("bf16", [False, True])
def test_batch_1_is_bit_equal_to_the_one_clip_recipe_it_replaced(tmp_path, bf16):
    """`train --batch 1` against the loop from before --batch, written out here: one clip a step in the seeded
    order, its frames one after another through features() and frame_loss() (the old loop body, moved), the loss
    the sum over frames / frames, AdamW, gradient clipping, the warm-up/cosine schedule. 3 steps of 3-frame clips
    with denoising, the aux head, track drop and false positives: weights, aux head and optimiser state bit for
    bit, in float32 and in bfloat16."""
    root = tmp_path / "scenes"
    for i in range(2):
        write_scene(root, 3, 10 + i, 4, 112, 64)  # 2 scenes x 2 clips: the order matters
    init = tmp_path / "init.pt"
    torch.manual_seed(3)
    model = build_model(SIX_CAMS)
    randomize(model)  # a non-identity LMM and track embedding: carried tracks reach them
    save_checkpoint(init, model, SIX_CAMS)
    r = CliRunner().invoke(main, ["train", "--data", str(root), "--init", str(init), "--out", str(tmp_path / "b1.pt"),
                                  "--steps", "3", "--batch", "1", "--seed", "5", "--aux-weight", "1",
                                  "--dn-queries", "20", "--track-drop", "0.3", "--bf16" if bf16 else "--no-bf16",
                                  "--decode", "exact", "--threads", "1"])
    assert r.exit_code == 0, r.output
    saved = read_checkpoint(tmp_path / "b1.pt")
    options = TrainOptions.from_dict(saved["train"]["options"])
    assert (options.batch, options.steps, options.p_drop, options.bf16) == (1, 3, 0.3, bf16)

    model, _, _ = load_checkpoint(init)
    torch.manual_seed(options.seed + 1)
    head = DenseAuxHead(in_channels=SIX_CAMS.embed_dims, num_classes=SIX_CAMS.num_classes)
    dataset = ClipDataset(load_training_scenes(root), SIX_CAMS, options.clip_len, decode="exact")
    assert len(dataset) == 4
    loss_fn = ClipLoss(model, matcher=HungarianMatcher(), weights=LossWeights(), p_drop=options.p_drop,
                       p_fp=options.p_fp, bf16=bf16, aux_head=head, aux_weight=1.0, dn_queries=20)
    optimizer = torch.optim.AdamW(list(model.parameters()) + list(head.parameters()), lr=options.lr,
                                  weight_decay=options.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: train_module.lr_factor(
        s, steps=3, warmup=options.warmup, min_ratio=options.min_lr_ratio))
    rng = np.random.default_rng([options.seed, 0])
    torch.manual_seed(options.seed)
    model.train()
    cpu = torch.device("cpu")
    for step in range(3):
        clip = dataset[clip_index(step, rank=0, world=1, num_clips=4, seed=options.seed)]
        optimizer.zero_grad(set_to_none=True)
        run = train_module._ClipRun(TrainTracks.empty(SIX_CAMS.embed_dims, cpu))
        for k in range(len(clip)):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                feats = loss_fn.features(clip[k], cpu)
            loss_fn.frame_loss(run, clip, k, feats, rng, cpu)
        (run.total / len(clip)).backward()
        torch.nn.utils.clip_grad_norm_(loss_fn.parameters(), options.grad_clip)
        optimizer.step()
        scheduler.step()

    trained, _, _ = load_checkpoint(tmp_path / "b1.pt")
    for name, value in model.state_dict().items():
        assert torch.equal(trained.state_dict()[name], value), name
    for name, value in head.state_dict().items():
        assert torch.equal(saved["train"]["aux_head"][name], value), name
    ours = optimizer.state_dict()["state"]
    theirs = saved["train"]["optimizer"]["state"]
    assert ours.keys() == theirs.keys() and len(ours) == len(list(model.parameters())) + len(list(head.parameters()))
    for i in ours:
        for key in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(ours[i][key], theirs[i][key]), (i, key)
    assert saved["train"]["numpy_rng"][0] == rng.bit_generator.state  # the same draws, in the same order


def test_a_time_budget_ends_after_the_step_that_passes_it_saved_and_resumable(data, tmp_path):
    out = tmp_path / "budget.pt"
    options = TrainOptions(steps=5, seed=0, bf16=False, save_every=100)
    first = train(data=data, out=out, config=SIX_CAMS, options=options, progress=False, time_budget=1e-9)
    assert first.step == 1 and len(first.losses) == 1 and read_checkpoint(out)["train"]["step"] == 1
    rest = train(data=data, out=out, options=options, resume=True, progress=False)
    assert rest.step == 5 and len(rest.losses) == 4


def test_device_cuda_without_a_gpu_is_one_line(data, tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    r = CliRunner().invoke(main, ["train", "--data", str(data), "--out", str(tmp_path / "x.pt"), "--steps", "1",
                                  "--device", "cuda"])
    assert r.exit_code == 2 and r.stderr.count("\n") == 1, r.output
    assert "--device: cuda: this torch" in r.stderr and "sees no GPU" in r.stderr
    assert not (tmp_path / "x.pt").exists()
