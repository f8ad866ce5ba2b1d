"""MUTR3D's head semantics: the feature sine encoding, log sizes accumulated across layers, bottom-centre z, and
the DETR3D default path left exactly as it was; the MUTR3D decoder exports and matches onnxruntime."""

import math
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from torch import nn

from startrack_model.checkpoint import load_checkpoint
from startrack_model.decoder import Decoder, DecoderLayer
from startrack_model.feature_embedding import FeaturePositionEmbedding, sine_position_encoding
from startrack_model.feature_sampling import Detr3DCrossAttention
from startrack_model.heads import Mutr3DPredictionHeads
from startrack_model.positional import denormalize_ref, inverse_sigmoid

from small_model_setup import SMALL, frame_inputs, randomize, rig, small_model

ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts"
ORT_IR_VERSION = 10  # onnxruntime 1.32 may refuse onnx 1.23's newest IR; opset 18 needs IR >= 8
C, V, K = SMALL.embed_dims, SMALL.num_cams, SMALL.num_classes
LEVEL_SIZES = [(8, 12), (4, 6), (2, 3)]  # SMALL's 64 x 96 image at strides 8, 16, 32


def numpy_sine_encoding(h, w, num_feats):
    """mmdet SinePositionalEncoding(normalize=True, offset=-0.5) of an all-valid [1, h, w] mask, in float64 numpy,
    written from mmdet's definition (cumsum of the not-mask), not from the module under test: [2 F, h, w]."""
    not_mask = np.ones((1, h, w))
    y = not_mask.cumsum(1)
    x = not_mask.cumsum(2)
    y = (y - 0.5) / (y[:, -1:, :] + 1e-6) * 2 * np.pi
    x = (x - 0.5) / (x[:, :, -1:] + 1e-6) * 2 * np.pi
    dim_t = 10000.0 ** (2 * (np.arange(num_feats) // 2) / num_feats)
    pos_y, pos_x = y[..., None] / dim_t, x[..., None] / dim_t  # [1, h, w, F]
    out = []
    for p in (pos_y, pos_x):
        enc = np.empty_like(p)
        enc[..., 0::2], enc[..., 1::2] = np.sin(p[..., 0::2]), np.cos(p[..., 1::2])
        out.append(enc)
    return np.concatenate(out, axis=3)[0].transpose(2, 0, 1)  # [2F, h, w]


def test_sine_encoding_matches_numpy_and_hand_values():
    for h, w, f in [(4, 2, 8), (5, 7, 16), (15, 25, 128)]:
        got = sine_position_encoding(height=h, width=w, num_feats=f).numpy()
        assert got.shape == (2 * f, h, w) and got.dtype == np.float32
        np.testing.assert_allclose(got, numpy_sine_encoding(h, w, f), rtol=0, atol=2e-6)
    # By hand, H = 4, W = 2: row 0 sits at (1 - 0.5) / 4 * 2 pi = pi / 4, row 1 at 3 pi / 4, column 0 at pi / 2.
    # Channels 0 and 1 share dim_t = 1 (sin, cos); channel 2 divides by 10000^(2/8) = 10.
    pos = sine_position_encoding(height=4, width=2, num_feats=8)
    r = math.sqrt(0.5)
    hand = {(0, 0, 1): r, (1, 0, 1): r, (0, 1, 0): r, (1, 1, 0): -r, (2, 1, 1): math.sin(3 * math.pi / 40),
            (8, 0, 0): 1.0, (9, 0, 0): 0.0, (8, 2, 1): -1.0, (9, 3, 1): 0.0, (11, 0, 0): math.cos(math.pi / 20)}
    for (c, y, x), value in hand.items():
        assert abs(float(pos[c, y, x]) - value) < 1e-5, (c, y, x)
    # y channels do not vary along x and x channels not along y.
    assert torch.equal(pos[:8], pos[:8, :, :1].expand(8, 4, 2))
    assert torch.equal(pos[8:], pos[8:, :1, :].expand(8, 4, 2))


def test_feature_embedding_adds_sine_level_and_camera_embeddings():
    emb = FeaturePositionEmbedding(embed_dims=C, num_levels=len(LEVEL_SIZES), num_cams=V)
    assert {k: tuple(v.shape) for k, v in emb.state_dict().items()} == {"level_embeds": (3, C), "cam_embeds": (V, C)}
    feats = [torch.randn(V, C, h, w) for h, w in LEVEL_SIZES]
    out = emb(feats)
    for level, (feat, got) in enumerate(zip(feats, out)):
        h, w = feat.shape[-2:]
        expected = (feat.numpy() + numpy_sine_encoding(h, w, C // 2)[None]
                    + emb.level_embeds[level].detach().numpy()[None, :, None, None]
                    + emb.cam_embeds.detach().numpy()[:, :, None, None])
        np.testing.assert_allclose(got.detach().numpy(), expected, rtol=0, atol=1e-5)


def mutr3d_decoder(*, num_layers, z_origin="gravity", feature_embedding=True):
    layers = [DecoderLayer(embed_dims=C, num_heads=SMALL.num_heads, ffn_dims=SMALL.ffn_dims,
                           cross_attn=Detr3DCrossAttention(embed_dims=C, num_cams=V, num_levels=len(LEVEL_SIZES),
                                                           pc_range=SMALL.pc_range, image_width=SMALL.image_width,
                                                           image_height=SMALL.image_height))
              for _ in range(num_layers)]
    heads = [Mutr3DPredictionHeads(embed_dims=C, num_classes=K, pc_range=SMALL.pc_range, z_origin=z_origin)
             for _ in range(num_layers)]
    embedding = FeaturePositionEmbedding(embed_dims=C, num_levels=len(LEVEL_SIZES), num_cams=V)
    return Decoder(layers=layers, heads=heads, bbox_size_fc=nn.Linear(C, 3),
                   feature_embedding=embedding if feature_embedding else None).eval()


def decoder_inputs(n=5, seed=0):
    gen = torch.Generator().manual_seed(seed)
    query, pos = torch.randn(n, C, generator=gen), torch.randn(n, C, generator=gen)
    ref = torch.rand(n, 3, generator=gen) * 0.8 + 0.1
    feats = [torch.randn(V, C, h, w, generator=gen) for h, w in LEVEL_SIZES]
    return query, pos, ref, feats, torch.from_numpy(rig())


def test_head_keys_are_mutr3ds_branches():
    head = Mutr3DPredictionHeads(embed_dims=C, num_classes=K, pc_range=SMALL.pc_range)
    shapes = {k: tuple(v.shape) for k, v in head.state_dict().items()}
    assert sorted(shapes) == sorted(
        [f"cls_branch.{i}.{p}" for i in (0, 1, 3, 4, 6) for p in ("weight", "bias")]
        + [f"{b}_branch.{i}.{p}" for b in ("reg", "direction", "velo") for i in (0, 2, 4) for p in ("weight", "bias")])
    assert (shapes["cls_branch.6.weight"], shapes["reg_branch.4.weight"], shapes["direction_branch.4.weight"],
            shapes["velo_branch.4.weight"]) == ((K, C), (6, C), (2, C), (2, C))
    decoder = mutr3d_decoder(num_layers=2)
    own = sorted(k for k in decoder.state_dict() if not k.startswith(("layers.", "heads.")))
    assert own == ["bbox_size_fc.bias", "bbox_size_fc.weight", "feature_embedding.cam_embeds",
                   "feature_embedding.level_embeds"]


def test_log_sizes_accumulate_over_three_layers():
    decoder = mutr3d_decoder(num_layers=3)
    # Layer l's size delta is a constant (zero weight, bias in MUTR3D's slots 2, 3, 5 = w, l, h);
    # bbox_size_fc reads pos[:, 0] and pos[:, 1]. Dyadic values, so every sum below is exact.
    deltas = torch.tensor([[0.5, -0.25, 0.125], [0.25, 0.5, -0.5], [-0.125, 0.0625, 1.0]])
    with torch.no_grad():
        for heads, d in zip(decoder.heads, deltas):
            last = heads.reg_branch[-1]
            last.weight.zero_()
            last.bias.copy_(torch.tensor([0.0, 0.0, d[0], d[1], 0.0, d[2]]))
        decoder.bbox_size_fc.weight.zero_()
        decoder.bbox_size_fc.weight[0, 0] = 1.0
        decoder.bbox_size_fc.weight[2, 1] = 2.0
        decoder.bbox_size_fc.bias.copy_(torch.tensor([0.0, 0.75, -1.5]))
    query, _, ref, feats, e2i = decoder_inputs()
    pos = torch.zeros(5, C)
    pos[:, 0] = torch.tensor([0.5, -1.0, 2.0, 0.25, 0.0])
    pos[:, 1] = torch.tensor([1.0, 0.5, -0.25, 0.0, 0.125])
    init = torch.stack([pos[:, 0], torch.full((5,), 0.75), 2.0 * pos[:, 1] - 1.5], dim=1)  # [N, 3]
    every = decoder(query, pos, ref, feats, e2i)
    for layer in range(3):
        expected = init + deltas[:layer + 1].sum(dim=0)
        assert torch.equal(every.boxes[layer, :, 3:6], expected), layer
    assert torch.equal(decoder.forward_final(query, pos, ref, feats, e2i)[3], every.boxes[-1])
    # MUTR3D detaches the carried size after layer 0 only: layer 1's size still reaches bbox_size_fc, layer 2's not.
    bias = decoder.bbox_size_fc.bias
    assert torch.equal(torch.autograd.grad(every.boxes[0, :, 3:6].sum(), bias, retain_graph=True)[0],
                       torch.full((3,), 5.0))
    assert torch.equal(torch.autograd.grad(every.boxes[1, :, 3:6].sum(), bias, retain_graph=True)[0],
                       torch.full((3,), 5.0))
    assert torch.equal(torch.autograd.grad(every.boxes[2, :, 3:6].sum(), bias)[0], torch.zeros(3))


def test_head_refines_the_centre_as_detr3d_from_mutr3ds_slots():
    head = Mutr3DPredictionHeads(embed_dims=C, num_classes=K, pc_range=SMALL.pc_range)
    randomize(head)
    x, ref, size = torch.randn(4, C), torch.rand(4, 3) * 0.8 + 0.1, torch.randn(4, 3)
    new_ref, boxes = head.regress(x, ref, size)
    t = head.reg_branch(x)
    expected_ref = torch.sigmoid(t[:, [0, 1, 4]] + inverse_sigmoid(ref))
    assert torch.allclose(new_ref, expected_ref, atol=1e-6)
    assert torch.allclose(boxes[:, 0:3], denormalize_ref(expected_ref, SMALL.pc_range), atol=1e-5)
    assert torch.allclose(boxes[:, 3:6], size + t[:, [2, 3, 5]], atol=1e-6)
    assert torch.equal(boxes[:, 6:8], head.direction_branch(x)) and torch.equal(boxes[:, 8:10], head.velo_branch(x))


def test_bottom_z_origin_shifts_cz_by_half_the_height_and_leaves_ref_unchanged():
    torch.manual_seed(0)
    gravity = mutr3d_decoder(num_layers=2, z_origin="gravity")
    randomize(gravity)
    bottom = mutr3d_decoder(num_layers=2, z_origin="bottom")
    bottom.load_state_dict(gravity.state_dict())
    inputs = decoder_inputs()
    with torch.no_grad():
        g, b = gravity(*inputs), bottom(*inputs)
    for name in ("query", "ref", "logits"):
        assert torch.equal(getattr(g, name), getattr(b, name)), name
    assert torch.equal(g.boxes[..., [0, 1, 3, 4, 5, 6, 7, 8, 9]], b.boxes[..., [0, 1, 3, 4, 5, 6, 7, 8, 9]])
    torch.testing.assert_close(b.boxes[..., 2] - g.boxes[..., 2], torch.exp(g.boxes[..., 5]) / 2, rtol=0, atol=1e-5)
    assert float((b.boxes[..., 2] - g.boxes[..., 2]).abs().min()) > 0.01  # the shift is really there
    # Exactly h / 2: with log h = 0 the height is 1 and cz moves by exactly 0.5.
    heads = [Mutr3DPredictionHeads(embed_dims=C, num_classes=K, pc_range=SMALL.pc_range, z_origin=z)
             for z in ("gravity", "bottom")]
    x, ref = torch.randn(4, C), torch.rand(4, 3) * 0.8 + 0.1
    with torch.no_grad():
        heads[0].reg_branch[-1].weight[5].zero_()
        heads[0].reg_branch[-1].bias[5] = 0.0
        heads[1].load_state_dict(heads[0].state_dict())
    with torch.no_grad():
        (ref_g, box_g), (ref_b, box_b) = (h.regress(x, ref, torch.zeros(4, 3)) for h in heads)
    assert torch.equal(ref_g, ref_b) and torch.equal(box_g[:, 5], torch.zeros(4))
    assert torch.equal(box_b[:, 2], box_g[:, 2] + 0.5)


def frozen_detr3d_forward(decoder, query, pos, ref, feats, e2i):
    """The DETR3D decoder and PredictionHeads.regress as they were before the MUTR3D options, verbatim in effect."""
    def regress(heads, x, ref):
        delta = heads.reg_branch(x)
        new_ref = torch.sigmoid(delta[:, 0:3] + inverse_sigmoid(ref))
        return new_ref, torch.cat([denormalize_ref(new_ref, heads.pc_range), delta[:, 3:]], dim=1)

    outs = []
    for layer, heads in zip(decoder.layers, decoder.heads):
        query = layer(query, pos, ref, feats, e2i, None)
        new_ref, boxes = regress(heads, query, ref)
        outs.append((query, new_ref, heads.cls_branch(query), boxes))
        ref = new_ref.detach()
    return tuple(torch.stack(x, dim=0) for x in zip(*outs))


def check_default_path_is_frozen(model, num_tracks):
    images, e2i, tq, tr = frame_inputs(cfg=model.config, num_tracks=num_tracks)
    with torch.no_grad():
        feats = model.extract_features(torch.from_numpy(images))
        e2i, tq, tr = torch.from_numpy(e2i), torch.from_numpy(tq), torch.from_numpy(tr)
        content, pos, ref = model.queries(tq, tr)
        frozen = frozen_detr3d_forward(model.decoder, content, pos, ref, feats, e2i)
        every = model.decoder(content, pos, ref, feats, e2i)
        final = model.graph_modules()["decoder"](*feats, e2i, tq, tr)
    for name, a, b in zip(every._fields, frozen, every):
        assert torch.equal(a, b), name
    for name, a, b in zip(every._fields, final, frozen):
        assert torch.equal(a, b[-1]), name


def test_default_decoder_is_the_frozen_detr3d_path():
    model = small_model()
    randomize(model.decoder)
    assert not [k for k in model.state_dict() if "bbox_size_fc" in k or "feature_embedding" in k]
    check_default_path_is_frozen(model, num_tracks=3)


@pytest.mark.skipif(not (ARTIFACTS / "tiny.pt").is_file(), reason="the shipped checkpoint is not checked out")
def test_shipped_checkpoint_loads_strictly_and_runs_the_frozen_path():
    model, _, _ = load_checkpoint(ARTIFACTS / "tiny.pt")  # strict: the same state_dict keys as when it was saved
    check_default_path_is_frozen(model, num_tracks=2)


class MutrDecoderGraph(nn.Module):
    """DecoderGraph's interface (feats, ego_to_img, track_query, track_ref) around the MUTR3D decoder."""

    def __init__(self, queries, decoder, num_levels):
        super().__init__()
        self.queries, self.decoder, self.num_levels = queries, decoder, num_levels

    def forward(self, *inputs):
        feats = list(inputs[:self.num_levels])
        e2i, track_query, track_ref = inputs[self.num_levels:]
        content, pos, ref = self.queries(track_query, track_ref)
        return self.decoder.forward_final(content, pos, ref, feats, e2i)


def test_mutr3d_decoder_exports_and_matches_onnxruntime(tmp_path):
    model = small_model()
    torch.manual_seed(1)
    decoder = mutr3d_decoder(num_layers=2, z_origin="bottom")
    randomize(decoder, std=0.05)
    graph = MutrDecoderGraph(model.queries, decoder, len(LEVEL_SIZES)).eval()
    images, e2i, tq, tr = frame_inputs(num_tracks=2)
    with torch.no_grad():
        feats = model.extract_features(torch.from_numpy(images))
    assert [tuple(f.shape[-2:]) for f in feats] == LEVEL_SIZES
    args = (*feats, torch.from_numpy(e2i), torch.from_numpy(tq), torch.from_numpy(tr))
    names = [f"feat{i}" for i in range(len(LEVEL_SIZES))] + ["ego_to_img", "track_query", "track_ref"]
    t = torch.export.Dim("T", min=0)
    path = tmp_path / "decoder.onnx"
    torch.onnx.export(graph, args, str(path), dynamo=True, opset_version=18, external_data=False,
                      input_names=names, output_names=["query", "ref", "logits", "boxes"],
                      dynamic_shapes=((None,) * (len(LEVEL_SIZES) + 1) + ({0: t}, {0: t}),), verbose=False)
    onnx_model = onnx.load(str(path))
    onnx_model.ir_version = min(onnx_model.ir_version, ORT_IR_VERSION)
    onnx.save_model(onnx_model, str(path), save_as_external_data=False)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    for num_tracks in (2, 0):
        _, _, tq, tr = frame_inputs(num_tracks=num_tracks, seed=3)
        inputs = (*args[:-2], torch.from_numpy(tq), torch.from_numpy(tr))
        with torch.no_grad():
            eager = graph(*inputs)
        got = session.run(None, {n: x.numpy() for n, x in zip(names, inputs)})
        for name, e, o in zip(("query", "ref", "logits", "boxes"), eager, got):
            assert o.shape == tuple(e.shape), name
            np.testing.assert_allclose(o, e.numpy(), rtol=0, atol=1e-4, err_msg=name)
