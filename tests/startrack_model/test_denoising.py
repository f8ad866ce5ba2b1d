"""Query denoising (training only): noised queries around each object, their targets, the attention mask that keeps
the matching rows blind to them, and the clip loss that adds their term and nothing else."""

import dataclasses

import numpy as np
import pytest
import torch
from small_model_setup import SMALL, frame_inputs, randomize, small_model

from runtime.scenes.reader import read_scene
from runtime.scenes.synth import write_scene
from startrack_model.builder import build_model
from startrack_model.checkpoint import load_checkpoint
from startrack_model.clip_dataset import ClipDataset, FrameTargets
from startrack_model.denoising import denoising_attention_mask, make_denoising_queries
from startrack_model.losses import LossWeights
from startrack_model.matcher import HungarianMatcher
from startrack_model.train import ClipLoss, TrainOptions, train

PC = SMALL.pc_range
CAR = [10.0, -4.0, 0.8, np.log(1.8), np.log(4.4), np.log(1.6), 0.0, 1.0, 0.0, 0.0]
PEDESTRIAN = [-20.0, 6.0, 1.0, np.log(0.6), np.log(0.8), np.log(1.8), 0.0, 1.0, 0.0, 0.0]


def test_queries_are_groups_of_each_object_noised_within_half_its_size_far_ones_say_no_object():
    boxes = np.array([CAR, PEDESTRIAN], np.float32)
    dn = make_denoising_queries(boxes, PC, np.random.default_rng(0), max_queries=5)
    assert dn.groups == 2 and dn.ref.shape == (4, 3)  # 5 // 2 objects
    lo, hi = np.array(PC[:3]), np.array(PC[3:])
    offset = dn.ref * (hi - lo) + lo - np.tile(boxes[:, :3], (2, 1))  # [4, 3] metres
    half = np.array([[2.2, 2.2, 0.8], [0.4, 0.4, 0.9]] * 2)  # the larger horizontal half-extent for x and y
    unit = offset / half
    assert np.all(np.abs(unit) <= 1.0 + 1e-4)
    expected = np.where(np.linalg.norm(unit, axis=1) > 0.75, -1, [0, 1, 0, 1])
    np.testing.assert_array_equal(dn.target, expected)
    assert make_denoising_queries(boxes, PC, np.random.default_rng(0), max_queries=100).groups == 10  # the cap
    assert make_denoising_queries(boxes, PC, np.random.default_rng(0), max_queries=1).groups == 0
    assert make_denoising_queries(boxes[:0], PC, np.random.default_rng(0), max_queries=50).groups == 0


def test_the_mask_hides_the_groups_from_the_matching_rows_and_from_each_other():
    got = denoising_attention_mask(num_matching=3, num_objects=2, groups=2).int().numpy()
    expected = np.array([[0, 0, 0, 1, 1, 1, 1],
                         [0, 0, 0, 1, 1, 1, 1],
                         [0, 0, 0, 1, 1, 1, 1],
                         [0, 0, 0, 0, 0, 1, 1],
                         [0, 0, 0, 0, 0, 1, 1],
                         [0, 0, 0, 1, 1, 0, 0],
                         [0, 0, 0, 1, 1, 0, 0]])
    np.testing.assert_array_equal(got, expected)


def test_detection_and_track_rows_do_not_change_when_denoising_queries_are_added():
    # float64: in float32 a matmul over more rows may round differently (3e-6), which is not what is tested here
    model = small_model().double()
    randomize(model)
    images, e2i, tq, tr = (torch.from_numpy(x) for x in frame_inputs(num_tracks=3, seed=0))
    e2i, tq, tr = e2i.double(), tq.double(), tr.double()
    dn_ref = torch.rand(8, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 0.8 + 0.1
    n_match = SMALL.num_queries + 3
    mask = denoising_attention_mask(n_match, num_objects=4, groups=2)
    with torch.no_grad():
        feats = model.extract_features(images)
        plain = model.decode(feats, e2i, tq, tr)
        masked = model.decode(feats, e2i, tq, tr, dn_ref, mask)
        unmasked = model.decode(feats, e2i, tq, tr, dn_ref, None)
    for a, b in zip(plain, masked):
        assert b.shape[1] == n_match + 8
        torch.testing.assert_close(b[:, :n_match], a, rtol=0, atol=1e-6)
    assert (unmasked.query[:, :n_match] - plain.query).abs().max() > 1e-3  # without the mask they would leak
    # a group sees the matching rows but not the other group: group 1 alone gives group 1 the same rows
    one = denoising_attention_mask(n_match, num_objects=4, groups=1)
    with torch.no_grad():
        alone = model.decode(feats, e2i, tq, tr, dn_ref[4:], one)
    torch.testing.assert_close(alone.query[:, n_match:], masked.query[:, n_match + 4:], rtol=0, atol=1e-9)


def _clip(tmp_path):
    write_scene(tmp_path, 3, 0, 3, 112, 64)
    cfg = dataclasses.replace(SMALL, name="unit6", num_cams=6, image_width=112)
    frames = ClipDataset([read_scene(next(tmp_path.iterdir()))], cfg, 3)[0]
    targets = FrameTargets(np.array([CAR, PEDESTRIAN], np.float32), np.array([0, 6]), ("a", "b"))
    return cfg, [dataclasses.replace(f, targets=targets) for f in frames]


def test_the_clip_loss_adds_the_denoising_term_and_leaves_the_matching_loss_as_it_was(tmp_path):
    cfg, clip = _clip(tmp_path)
    torch.manual_seed(0)
    model = build_model(cfg).eval()  # no dropout: both runs compute the same matching rows

    def loss(dn_queries):
        with torch.no_grad():
            return ClipLoss(model, matcher=HungarianMatcher(), weights=LossWeights(), p_drop=0.0, p_fp=0.0,
                            bf16=False, dn_queries=dn_queries).forward([clip], np.random.default_rng(0))

    plain, plain_stats = loss(0)
    with_dn, dn_stats = loss(6)
    assert plain_stats["dn"] == 0.0 and dn_stats["dn"] > 0.0
    # equal up to float32 rounding of matmuls over more rows (the mask itself is exact: see the float64 test)
    assert dn_stats["cls"] == pytest.approx(plain_stats["cls"], rel=1e-6)
    assert dn_stats["box"] == pytest.approx(plain_stats["box"], rel=1e-6)
    assert float(with_dn) == pytest.approx(float(plain) + dn_stats["dn"], rel=1e-6)


def test_a_model_trained_with_denoising_has_exactly_the_plain_model_weights_names(tmp_path):
    cfg, _ = _clip(tmp_path / "scene")
    out = tmp_path / "dn.pt"
    result = train(data=tmp_path / "scene", out=out, config=cfg, progress=False,
                   options=TrainOptions(steps=2, seed=0, bf16=False, dn_queries=20))
    assert result.step == 2 and all(np.isfinite(result.losses))
    model, _, _ = load_checkpoint(out)
    assert list(model.state_dict()) == list(build_model(cfg).state_dict())
