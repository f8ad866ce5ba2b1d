"""The latent motion model: exact identity at initialisation, block-diagonal K, one set of weights for both motions."""

import numpy as np
import torch
from small_model_setup import randomize, small_model

from runtime.core import geometry
from startrack_model.lmm import LatentMotionModel, rigid_to_9d

C, HEADS = 32, 4
D = C // HEADS


def _transforms(n: int, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    rots = geometry.quat_to_matrix(rng.standard_normal((n, 4)))
    tfs = geometry.make_transform(rots, rng.uniform(-5, 5, (n, 3)))
    return torch.from_numpy(geometry.rigid_to_9d(tfs)).float()  # [n, 9]


def test_identity_for_every_transform_at_initialisation():
    lmm = LatentMotionModel(embed_dims=C, num_heads=HEADS, hidden_dims=C)
    q = torch.randn(5, C)
    identity = torch.tensor([[1.0, 0, 0, 0, 1, 0, 0, 0, 0]]).expand(5, 9)
    assert torch.equal(lmm(q, identity), q)
    assert torch.equal(lmm(q, _transforms(5)), q)


def test_block_diagonal_before_the_output_projection():
    lmm = LatentMotionModel(embed_dims=C, num_heads=HEADS, hidden_dims=C)
    randomize(lmm, std=0.5)
    latent, tf = torch.randn(3, C), _transforms(3)
    base = lmm.latent_transform(latent, tf)
    for j in range(HEADS):
        bumped = latent.clone()
        bumped[:, j * D:(j + 1) * D] += torch.randn(3, D)
        diff = (lmm.latent_transform(bumped, tf) - base).abs().reshape(3, HEADS, D).amax(dim=(0, 2))  # [h]
        assert diff[j] > 1e-3
        assert torch.count_nonzero(diff) == 1, diff


def test_object_and_ego_motion_share_one_module():
    model = small_model()
    randomize(model.lmm, std=0.3)
    assert sum(isinstance(m, LatentMotionModel) for m in model.modules()) == 1
    calls = []
    handle = model.lmm.register_forward_hook(lambda mod, args, out: calls.append(id(mod)))
    q, obj, ego = torch.randn(4, C), _transforms(4, seed=1), _transforms(4, seed=2)
    with torch.no_grad():
        moved = model.move_tracks(q, obj, ego)
        expected = model.lmm(model.lmm(q, obj), ego)
    handle.remove()
    assert calls[:2] == [id(model.lmm)] * 2
    assert torch.equal(moved, expected)
    graph = model.graph_modules()["lmm"]
    assert {id(p) for p in graph.parameters()} == {id(p) for p in model.lmm.parameters()}


def test_zero_tracks():
    lmm = LatentMotionModel(embed_dims=C, num_heads=HEADS, hidden_dims=C)
    randomize(lmm)
    assert lmm(torch.zeros(0, C), torch.zeros(0, 9)).shape == (0, C)


def test_9d_code_matches_the_runtimes():
    tfs = geometry.make_transform(geometry.quat_to_matrix(np.array([[0.9, 0.1, -0.3, 0.2]])), np.array([[1.0, 2, 3]]))
    expected = geometry.rigid_to_9d(tfs)
    assert np.allclose(rigid_to_9d(torch.from_numpy(tfs)).numpy(), expected)
    assert np.allclose(expected[0, :3], tfs[0, :3, 0]) and np.allclose(expected[0, 3:6], tfs[0, :3, 1])
