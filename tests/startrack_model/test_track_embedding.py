"""Track embedding t' = t + FFN([t, e]): identity at initialisation, shapes, zero tracks."""

import torch

from startrack_model.track_embedding import TrackEmbedding

from small_model_setup import randomize


def test_identity_at_initialisation():
    emb = TrackEmbedding(embed_dims=16, ffn_dims=32)
    q = torch.randn(3, 16)
    assert torch.equal(emb(q), q)


def test_formula_and_shapes():
    emb = TrackEmbedding(embed_dims=16, ffn_dims=32)
    randomize(emb)
    q = torch.randn(3, 16)
    lin1, lin2 = emb.ffn[0], emb.ffn[2]
    cat = torch.cat([q, emb.embedding.expand(3, 16)], dim=1)  # [T, 2C]
    expected = q + lin2(torch.relu(lin1(cat)))
    out = emb(q)
    assert out.shape == (3, 16)
    assert torch.allclose(out, expected, atol=1e-6)
    assert not torch.allclose(out, q)
    assert emb(torch.zeros(0, 16)).shape == (0, 16)
