"""Which clip a training sample takes: uniform (every clip once an epoch) and class-balanced (CBGS) on hand-built
class groups, whose draws per epoch are known exactly; then clip_classes on a hand-built scene and the command."""

import re

import pytest
import torch
from artifact_builders import cli
from small_model_setup import SMALL
from test_clip_dataset import write_scene

from runtime.scenes.synth import write_scene as write_synth_scene
from startrack_model.clip_dataset import ClipDataset, load_training_scenes
from startrack_model.sampling import ClipSampler, class_groups, clip_index
from startrack_model.train import TrainOptions

# six clips: four of class 0, one of classes 0 and 1, one with no target
CLASSES = [frozenset({0}), frozenset({0}), frozenset({0}), frozenset({0}), frozenset({0, 1}), frozenset()]


def test_uniform_is_the_seeded_permutation_of_every_clip_each_epoch():
    sampler = ClipSampler("uniform", 5, seed=3)
    order = [sampler(s, rank=0, world=1) for s in range(10)]
    assert order == [clip_index(s, rank=0, world=1, num_clips=5, seed=3) for s in range(10)]
    assert sorted(order[:5]) == sorted(order[5:]) == list(range(5)) and order[:5] != order[5:]


def test_a_clip_is_in_the_group_of_every_class_it_holds():
    groups = class_groups(CLASSES)
    assert list(groups) == [0, 1]
    assert groups[0].tolist() == [0, 1, 2, 3, 4] and groups[1].tolist() == [4]


def test_cbgs_draws_each_class_equally_often_each_epoch_and_never_a_clip_without_targets():
    sampler = ClipSampler("cbgs", 6, seed=0, classes=CLASSES)
    # the groups hold 5 + 1 = 6 clips, so each of the 2 classes gets 3 draws an epoch
    assert sampler.per_class == 3 and sampler.epoch_length == 6
    for epoch in range(20):
        drawn = [sampler(epoch * 6 + i, rank=0, world=1) for i in range(6)]
        assert drawn.count(4) >= 3  # class 1's three draws are all clip 4, and class 0 may draw it too
        assert 5 not in drawn
    counts = sampler.draws(600)
    assert counts[5] == 0 and counts[4] >= 300 and counts.sum() == 600
    # uniform would give clip 4 one sixth of the draws: cbgs gives it at least half
    assert ClipSampler("uniform", 6, seed=0).draws(600).tolist() == [100] * 6


def test_cbgs_is_a_pure_function_of_the_sample_and_interleaves_processes_like_uniform():
    a = ClipSampler("cbgs", 6, seed=4, classes=CLASSES)
    b = ClipSampler("cbgs", 6, seed=4, classes=CLASSES)
    late = [a(s, rank=0, world=1) for s in range(40, 50)]
    assert late == [b(s, rank=0, world=1) for s in range(40, 50)]  # b never saw samples 0-39
    one = [a(s, rank=0, world=1) for s in range(24)]
    two = [a(s, rank=r, world=2) for s in range(12) for r in range(2)]
    assert two == one
    assert one != [ClipSampler("cbgs", 6, seed=5, classes=CLASSES)(s, rank=0, world=1) for s in range(24)]


def test_cbgs_with_no_target_anywhere_is_a_programming_error():
    with pytest.raises(ValueError, match="no clip holds a target"):
        ClipSampler("cbgs", 2, seed=0, classes=[frozenset(), frozenset()])


def test_clip_classes_are_the_classes_of_the_visible_in_range_targets_of_each_window(tmp_path):
    scenes = load_training_scenes(write_scene(tmp_path / "hand", frames=3))
    ds = ClipDataset(scenes, SMALL, clip_len=2)
    # of BOXES only the car (0) and the bicycle (5) are visible and in range; the truck, bus and pedestrian not
    assert ds.clip_classes() == [frozenset({0, 5}), frozenset({0, 5})]


def test_train_records_its_sampling_and_decode_and_refuses_cbgs_without_targets(tmp_path):
    data = write_synth_scene(tmp_path / "data", 5, 0, 2, 352, 192)
    out = tmp_path / "cbgs.pt"
    r = cli("train", "--data", data, "--config", "tiny", "--out", out, "--steps", "1", "--clip-len", "1",
                  "--sampling", "cbgs", "--decode", "exact", "--no-bf16", "--threads", "1")
    assert r.returncode == 0, r.stderr
    options = torch.load(out, weights_only=True)["train"]["options"]
    assert options["sampling"] == "cbgs" and options["decode"] == "exact"

    ann = data / "annotations.json"
    ann.write_text(re.sub(r'"num_pts": *\d+', '"num_pts": 0', ann.read_text()))  # nothing a camera sees
    r = cli("train", "--data", data, "--config", "tiny", "--out", tmp_path / "none.pt", "--steps", "1",
                  "--clip-len", "1", "--sampling", "cbgs", "--no-bf16")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert f"{data}: --data: --sampling cbgs: no clip holds a target" in r.stderr
    assert not (tmp_path / "none.pt").exists()


def test_a_run_saved_before_decode_existed_resumes_with_the_exact_decode():
    saved = TrainOptions(steps=5).to_dict()
    del saved["decode"], saved["sampling"]
    options = TrainOptions.from_dict(saved)
    assert options.decode == "exact" and options.sampling == "uniform"
    assert TrainOptions().decode == "reduced"
