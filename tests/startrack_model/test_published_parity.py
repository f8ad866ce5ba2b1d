"""The imported model computes what the published DETR3D / MUTR3D computes: a small random checkpoint in each
published layout (notes/published_layouts.md 1-2), imported with import_published, run through EagerGraphs and
through the exported ONNX graphs, row by row against tests/helpers/published_reference.py (float64, written from
the published keys alone). The reference itself is checked first on hand-made cases.

Measured maxima (eager / onnxruntime, this machine): DETR3D centre 2.6e-5 / 2.5e-5 m, size 3.0e-6 / 4.8e-6 relative,
yaw 4.8e-5 / 5.7e-5 rad, score 6.2e-6 / 5.6e-6, velocity 1.2e-5 / 2.5e-5 m/s; MUTR3D 2.0e-5 / 2.3e-5 m,
9.3e-7 / 7.6e-7, 1.3e-5 / 3.0e-5 rad, 1.2e-6 / 1.5e-6, 6.8e-6 / 4.3e-6 m/s. The float64 reference itself moves
by as much when the weights are perturbed at float32 rounding (1e-7 relative): these are float32 noise."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from artifact_builders import export
from published_conditioning import HEIGHT, WIDTH, conditioned_state_dict, nuscenes_like_lidar2img, structured_images
from published_reference import (CAFFE_MEAN_BGR, bilinear_zero_outside, modulated_deform_conv, normalize_and_pad,
                                 reference_first_frame, sine_positional_encoding)

from runtime.artifacts.ort_graphs import OrtGraphs
from startrack_model.checkpoint import save_checkpoint
from startrack_model.eager_graphs import EagerGraphs
from startrack_model.import_published import import_published

BOUNDS = {"center": 0.02, "size_rel": 1e-3, "yaw": 1e-3, "score": 1e-3, "velocity": 0.02}


# ---- the reference, checked by hand --------------------------------------------------------------------------

def test_reference_normalises_bgr_caffe_and_pads_bottom_right_with_zeros():
    img = np.zeros((1, 33, 40, 3), np.uint8)
    img[0, 0, 0] = (255, 0, 0)  # red
    img[0, 32, 39] = (10, 20, 30)  # the last real pixel
    x = normalize_and_pad(img)
    assert x.dtype == torch.float64 and x.shape == (1, 3, 64, 64)
    b, g, r = CAFFE_MEAN_BGR
    assert x[0, :, 0, 0].tolist() == [-b, -g, 255 - r]  # channel 0 is blue
    assert x[0, :, 32, 39].tolist() == [30 - b, 20 - g, 10 - r]
    assert x[0, :, 1, 1].tolist() == [-b, -g, -r]
    assert not x[:, :, 33:].any() and not x[:, :, :, 40:].any()  # zeros after normalisation, bottom and right


def test_reference_dcn_at_zero_offsets_is_half_the_conv():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(2, 5, 7, 9, generator=gen, dtype=torch.float64)
    weight = torch.randn(4, 5, 3, 3, generator=gen, dtype=torch.float64)
    got = modulated_deform_conv(x, torch.zeros(2, 18, 7, 9, dtype=torch.float64),
                                torch.full((2, 9, 7, 9), 0.5, dtype=torch.float64), weight)
    assert torch.allclose(got, 0.5 * F.conv2d(x, weight, padding=1), rtol=0, atol=1e-12)


def test_reference_dcn_offsets_are_dy_dx_per_tap_with_mmcvs_borders():
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(1, 3, 6, 8, generator=gen, dtype=torch.float64)
    weight = torch.zeros(1, 3, 3, 3, dtype=torch.float64)
    weight[0, :, 1, 1] = torch.tensor([1.0, 2.0, -1.0])  # only the centre tap (t = 4: channels 8, 9)
    offset = torch.zeros(1, 18, 6, 8, dtype=torch.float64)
    offset[:, 8], offset[:, 9] = 1.0, -2.0  # dy = +1 row, dx = -2 columns
    mask = torch.full((1, 9, 6, 8), 0.25, dtype=torch.float64)
    got = modulated_deform_conv(x, offset, mask, weight)[0, 0]
    plain = torch.einsum("c,chw->hw", weight[0, :, 1, 1], x[0])
    want = torch.zeros(6, 8, dtype=torch.float64)
    want[:5, 2:] = 0.25 * plain[1:, :6]  # reads (h + 1, w - 2); outside the image it is 0
    assert torch.allclose(got, want, rtol=0, atol=1e-12)
    # bilinear, and the border rule: corners outside are 0, points at or beyond -1 / H give 0
    img = torch.arange(12, dtype=torch.float64).view(1, 1, 3, 4) + 1.0
    py = torch.tensor([[0.5, -0.5, -1.0, 2.5, 3.0, 1.0]], dtype=torch.float64)
    px = torch.tensor([[0.25, 1.0, 1.0, 3.0, 0.0, -0.75]], dtype=torch.float64)
    got = bilinear_zero_outside(img, py, px)[0, 0]
    want = torch.tensor([0.5 * 0.75 * 1 + 0.5 * 0.25 * 2 + 0.5 * 0.75 * 5 + 0.5 * 0.25 * 6,
                         0.5 * 2, 0.0, 0.5 * 12, 0.0, 0.25 * 5], dtype=torch.float64)
    assert torch.allclose(got, want, rtol=0, atol=1e-12)


def test_reference_sine_encoding_is_mmdets_formula():
    pos = sine_positional_encoding(3, 5, 8)  # [16, 3, 5]
    y, x = 2, 4  # cumsum = 3 of 3 rows, 5 of 5 columns
    ey = (3 - 0.5) / (3 + 1e-6) * 2 * math.pi
    ex = (5 - 0.5) / (5 + 1e-6) * 2 * math.pi
    for k in range(8):
        fn = math.sin if k % 2 == 0 else math.cos
        div = 10000 ** (2 * (k // 2) / 8)
        assert pos[k, y, x].item() == pytest.approx(fn(ey / div), abs=1e-12)
        assert pos[8 + k, y, x].item() == pytest.approx(fn(ex / div), abs=1e-12)


def test_reference_decodes_the_last_layer_of_every_query_and_projects_into_the_images():
    sd = conditioned_state_dict("detr3d", layers=2, queries=12)
    out = reference_first_frame("detr3d", sd, structured_images(), nuscenes_like_lidar2img())
    assert {k: v.shape for k, v in out.items()} == {
        "center": (12, 3), "center_gravity": (12, 3), "wlh": (12, 3), "yaw_mm": (12,), "yaw_nus": (12,),
        "velocity": (12, 2), "logits": (12, 7), "scores": (12,), "labels": (12,)}
    assert np.array_equal(out["center"], out["center_gravity"])
    assert np.all((out["yaw_nus"] > -math.pi) & (out["yaw_nus"] <= math.pi))
    wrapped = np.angle(np.exp(1j * (out["yaw_nus"] + out["yaw_mm"] + math.pi / 2)))
    assert np.abs(wrapped).max() < 1e-12
    assert np.all((0 < out["scores"]) & (out["scores"] < 1)) and set(out["labels"].tolist()) <= set(range(7))
    assert np.allclose(out["scores"], (1 / (1 + np.exp(-out["logits"]))).max(axis=1), rtol=1e-12, atol=0)


# ---- imported model against the reference --------------------------------------------------------------------

def _compare(kind: str, ours_logits: np.ndarray, ours_boxes: np.ndarray, ref: dict) -> dict[str, float]:
    """Row-by-row differences (our rows = the reference's query order; T = 0)."""
    q = len(ref["scores"])
    assert ours_boxes.shape == (q, 10) and ours_logits.shape == (q, 7), (ours_boxes.shape, ours_logits.shape)
    b = ours_boxes.astype(np.float64)
    scores = 1.0 / (1.0 + np.exp(-ours_logits.astype(np.float64)))
    yaw = np.arctan2(b[:, 6], b[:, 7])
    diffs = {
        "center": np.abs(b[:, :3] - ref["center_gravity"]).max(),
        "size_rel": np.abs(np.exp(b[:, 3:6]) / ref["wlh"] - 1.0).max(),
        "yaw": np.abs(np.angle(np.exp(1j * (yaw - ref["yaw_nus"])))).max(),
        "score": np.abs(scores.max(axis=1) - ref["scores"]).max(),
        "velocity": np.abs(b[:, 8:10] - ref["velocity"]).max(),
    }
    top2 = np.sort(1.0 / (1.0 + np.exp(-ref["logits"])), axis=1)[:, -2:]
    clear = top2[:, 1] - top2[:, 0] > 1e-3  # a label is decided where the best two scores differ
    diffs["label_mismatches"] = float(np.sum(scores.argmax(axis=1)[clear] != ref["labels"][clear]))
    print(f"{kind}: " + ", ".join(f"{k} {v:.3g}" for k, v in diffs.items()))
    return diffs


def _assert_within(diffs: dict[str, float]) -> None:
    assert diffs["label_mismatches"] == 0, diffs
    over = {k: (diffs[k], bound) for k, bound in BOUNDS.items() if not diffs[k] <= bound}
    assert not over, over


@pytest.fixture(scope="module", params=["detr3d", "mutr3d"])
def case(request, tmp_path_factory):
    """(kind, imported model, config, images, lidar2img, reference output, artifacts dir)."""
    kind = request.param
    sd = conditioned_state_dict(kind)
    images, lidar2img = structured_images(), nuscenes_like_lidar2img()
    ref = reference_first_frame(kind, sd, images, lidar2img)
    # The test is only as strong as its spread: scores across (0, 1), several labels.
    assert 0.1 < ref["scores"].std() and len(set(ref["labels"].tolist())) >= 3
    model, cfg, _ = import_published(kind, sd, image_size=(WIDTH, HEIGHT))  # (W, H)
    return kind, model, cfg, images, lidar2img, ref, tmp_path_factory.mktemp(kind)


def test_eager_imported_model_matches_the_published_forward(case):
    kind, model, cfg, images, lidar2img, ref, _ = case
    graphs = EagerGraphs(model)
    feats = graphs.backbone(images)
    assert all(0.05 < f.std() < 20 for f in feats), [float(f.std()) for f in feats]  # O(1) activations
    c = cfg.embed_dims
    out = graphs.decoder(feats, lidar2img, np.zeros((0, c), np.float32), np.zeros((0, 3), np.float32))
    _assert_within(_compare(f"{kind} eager", out.logits, out.boxes, ref))


def test_onnxruntime_imported_model_matches_the_published_forward(case):
    kind, model, cfg, images, lidar2img, ref, root = case
    save_checkpoint(root / "imported.pt", model, cfg, meta={"created_by": "test_published_parity"})
    graphs = OrtGraphs(export(root / "imported.pt", root / "artifacts"))
    feats = graphs.backbone(images)
    c = cfg.embed_dims
    out = graphs.decoder(feats, lidar2img, np.zeros((0, c), np.float32), np.zeros((0, 3), np.float32))
    _assert_within(_compare(f"{kind} onnxruntime", out.logits, out.boxes, ref))
