"""Decoder shapes for any number of tracks, masked feature sampling, and order/permutation behaviour."""

import numpy as np
import pytest
import torch

from startrack_model.feature_sampling import project_to_cameras, sample_multiview

from small_model_setup import SMALL, frame_inputs, randomize, rig, small_model

V, W, H = SMALL.num_cams, SMALL.image_width, SMALL.image_height


def _decoder_inputs(model, num_tracks, seed=0):
    images, ego_to_img, tq, tr = frame_inputs(num_tracks=num_tracks, seed=seed)
    with torch.no_grad():
        feats = model.extract_features(torch.from_numpy(images))
    return feats, torch.from_numpy(ego_to_img), torch.from_numpy(tq), torch.from_numpy(tr)


@pytest.mark.parametrize("num_tracks", [0, 1, 3])
def test_output_shapes_and_finite(num_tracks):
    model = small_model()
    feats, e2i, tq, tr = _decoder_inputs(model, num_tracks)
    n, c, k, layers = SMALL.num_queries + num_tracks, SMALL.embed_dims, SMALL.num_classes, SMALL.num_layers
    with torch.no_grad():
        final = model.graph_modules()["decoder"](*feats, e2i, tq, tr)
        every = model.decode(feats, e2i, tq, tr)
    assert [tuple(x.shape) for x in final] == [(n, c), (n, 3), (n, k), (n, 10)]
    assert [tuple(x.shape) for x in every] == [(layers, n, c), (layers, n, 3), (layers, n, k), (layers, n, 10)]
    assert all(bool(torch.isfinite(x).all()) for x in (*final, *every))
    # The inference graph is the training forward's last layer.
    for a, b in zip(final, every):
        assert torch.allclose(a, b[-1], atol=1e-6)


def test_boxes_centre_is_the_refined_reference_in_metres():
    model = small_model()
    feats, e2i, tq, tr = _decoder_inputs(model, 2)
    with torch.no_grad():
        _, ref, _, boxes = model.graph_modules()["decoder"](*feats, e2i, tq, tr)
    low, high = torch.tensor(SMALL.pc_range[:3]), torch.tensor(SMALL.pc_range[3:])
    assert torch.allclose(boxes[:, :3], ref * (high - low) + low, atol=1e-5)
    assert bool(((ref > 0) & (ref < 1)).all())


def test_initial_class_probability_is_the_focal_prior():
    model = small_model()
    feats, e2i, tq, tr = _decoder_inputs(model, 0)
    with torch.no_grad():
        logits = model.graph_modules()["decoder"](*feats, e2i, tq, tr)[2]
    # Head weights are random, so scores scatter around the 0.01 prior; the bias sets the centre.
    assert abs(float(torch.sigmoid(logits).median()) - 0.01) < 0.01


def test_extreme_refs_stay_finite():
    model = small_model()
    randomize(model.queries)
    feats, e2i, _, _ = _decoder_inputs(model, 0)
    tr = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.5, 0.5, 0.5]])
    with torch.no_grad():
        out = model.graph_modules()["decoder"](*feats, e2i, torch.randn(3, SMALL.embed_dims) * 10, tr)
    assert all(bool(torch.isfinite(x).all()) for x in out)


def test_points_behind_every_camera_or_outside_the_image_sample_nothing():
    e2i = torch.from_numpy(rig())
    e2i = e2i[:1].expand(V, 4, 4)  # every camera looks forward
    points = torch.tensor([[-10.0, 0.0, 0.0],  # behind
                           [0.0, 0.0, 0.0],  # at the camera centre: depth 0
                           [10.0, 30.0, 0.0],  # in front, far outside on the left
                           [10.0, 0.0, 0.0]])  # in front, at the image centre
    grid, valid = project_to_cameras(points, e2i, image_width=W, image_height=H)
    assert torch.equal(valid, torch.tensor([[0.0, 0.0, 0.0, 1.0]] * V))
    assert bool(torch.isfinite(grid).all()) and float(grid.abs().max()) <= 2.0
    assert torch.allclose(grid[:, 3, 0], torch.zeros(V, 2), atol=1e-6)
    feats = [torch.full((V, 5, H // s, W // s), 3.0) for s in (8, 16)]
    weights = torch.tensor([0.5, 0.25]).expand(4, V, 2)  # [N, V, L]
    sampled = sample_multiview(feats, grid, valid, weights)  # [N, C]
    assert torch.equal(sampled[:3], torch.zeros(3, 5))
    assert torch.allclose(sampled[3], torch.full((5,), 3.0 * (0.5 + 0.25) * V))


def test_permuting_tracks_permutes_their_rows_and_leaves_detections_unchanged():
    model = small_model()
    randomize(model.queries.track_position_encoder)
    feats, e2i, tq, tr = _decoder_inputs(model, 3)
    perm = torch.tensor([2, 0, 1])
    q = SMALL.num_queries
    graph = model.graph_modules()["decoder"]
    with torch.no_grad():
        a = graph(*feats, e2i, tq, tr)
        b = graph(*feats, e2i, tq[perm], tr[perm])
    for x, y in zip(a, b):
        assert torch.allclose(x[:q], y[:q], atol=1e-5)
        assert torch.allclose(x[q:][perm], y[q:], atol=1e-5)
    # And the tracks do reach the detections through self-attention.
    with torch.no_grad():
        alone = graph(*feats, e2i, tq[:0], tr[:0])
    assert not torch.allclose(alone[0], a[0][:q], atol=1e-5)
    assert np.isfinite(alone[0].numpy()).all()
