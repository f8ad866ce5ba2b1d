"""EagerGraphs implements runtime.tracking.graphs.Graphs: numpy float32 in and out, the same numbers as the graph
modules."""

import numpy as np
import torch
from small_model_setup import SMALL, frame_inputs, randomize, small_model

from runtime.tracking.graphs import DecoderOutput
from startrack_model.eager_graphs import EagerGraphs


def test_four_graphs_numpy_in_numpy_out():
    model = small_model()
    randomize(model.lmm)
    randomize(model.track_embedding)
    model.train()
    graphs = EagerGraphs(model)
    assert graphs.config == SMALL.to_dict() and not model.training
    images, e2i, tq, tr = frame_inputs(num_tracks=2)
    feats = graphs.backbone(images)
    assert [f.shape for f in feats] == [(2, 32, 8, 12), (2, 32, 4, 6), (2, 32, 2, 3)]
    assert all(f.dtype == np.float32 for f in feats)
    out = graphs.decoder(feats, e2i, tq, tr)
    assert isinstance(out, DecoderOutput)
    assert (out.query.shape, out.ref.shape, out.logits.shape, out.boxes.shape) == ((12, 32), (12, 3), (12, 7), (12, 10))
    with torch.no_grad():
        expected = model.graph_modules()["decoder"](*(torch.from_numpy(f) for f in feats), torch.from_numpy(e2i),
                                                    torch.from_numpy(tq), torch.from_numpy(tr))
    assert np.array_equal(out.boxes, expected[3].numpy())
    moved = graphs.lmm(tq, np.zeros((2, 9), np.float32))
    assert moved.shape == (2, 32) and moved.dtype == np.float32 and not np.allclose(moved, tq)
    assert graphs.track_embedding(tq).shape == (2, 32)


def test_zero_tracks():
    graphs = EagerGraphs(small_model())
    images, e2i, tq, tr = frame_inputs(num_tracks=0)
    out = graphs.decoder(graphs.backbone(images), e2i, tq, tr)
    assert out.query.shape == (SMALL.num_queries, 32)
    assert graphs.lmm(tq, np.zeros((0, 9), np.float32)).shape == (0, 32)
    assert graphs.track_embedding(tq).shape == (0, 32)
