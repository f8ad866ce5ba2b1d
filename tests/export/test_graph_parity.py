"""Each ONNX graph against its eager torch graph on identical inputs, at T = 0, 1, 2, 37 and 300 tracks, for a
tiny-shaped model and the two published architectures (DETR3D and MUTR3D: ResNet-101 caffe with DCNv2 as ONNX
DeformConv, C=256, 6 layers; a 160x90 input padded to 160x96 inside the graph instead of 1600x900), through the
same OrtGraphs path the runtime takes (T = 0 included). Tolerances: export.parity's."""


import numpy as np
import pytest

from artifact_builders import DETR3D, MUTR3D, export, make_checkpoint, make_rig, shared_tiny  # noqa: E402

from export.parity import diff_stats, tolerance_for  # noqa: E402
from runtime.artifacts.ort_graphs import OrtGraphs  # noqa: E402
from runtime.tracking.preprocess import ego_to_img  # noqa: E402
from startrack_model.checkpoint import load_checkpoint  # noqa: E402
from startrack_model.eager_graphs import EagerGraphs  # noqa: E402

TRACK_COUNTS = (0, 1, 2, 37, 300)


@pytest.fixture(scope="module", params=["tiny", "detr3d", "mutr3d"])
def backends(request, tmp_path_factory):
    if request.param == "tiny":
        ckpt, artifacts, _ = shared_tiny(tmp_path_factory)
    else:
        root = tmp_path_factory.mktemp(request.param)
        ckpt = make_checkpoint(root / f"{request.param}.pt", {"detr3d": DETR3D, "mutr3d": MUTR3D}[request.param])
        artifacts = export(ckpt, root / "artifacts")
    model, _, _ = load_checkpoint(ckpt)
    return EagerGraphs(model), OrtGraphs(artifacts)


@pytest.fixture(scope="module")
def frame_inputs(backends):
    """One frame's inputs: structured uint8 images, the rig's projections, the eager features."""
    eager, _ = backends
    cfg = eager.config
    rng = np.random.default_rng(1)
    h, w = cfg["image_height"], cfg["image_width"]
    yy, xx = np.mgrid[0:h, 0:w]
    images = (rng.integers(0, 60, (cfg["num_cams"], h, w, 3))
              + 150 * ((xx // 16 + yy // 16) % 2)[None, :, :, None]).astype(np.uint8)  # [V, H, W, 3]
    projections = np.stack([ego_to_img(c, w, h) for c in make_rig(w, h).values()]).astype(np.float32)
    return images, projections, eager.backbone(images)


def assert_close(graph, name, onnx_out, eager_out):
    assert onnx_out.shape == eager_out.shape and onnx_out.dtype == np.float32, (graph, name)
    max_abs, max_rel, scale = diff_stats(onnx_out, eager_out)
    tol = tolerance_for(graph, name)
    assert tol.allows(max_abs, scale), f"{graph}.{name}: max abs {max_abs:.3g}, max rel {max_rel:.3g}, {tol}"


def tracks(cfg, t, seed):
    rng = np.random.default_rng(seed)
    query = rng.standard_normal((t, cfg["embed_dims"])).astype(np.float32)  # LayerNorm'd queries are ~N(0, 1)
    ref = rng.uniform(0.05, 0.95, (t, 3)).astype(np.float32)
    return query, ref


def test_backbone(backends, frame_inputs):
    eager, onnx = backends
    images, _, feats = frame_inputs
    theirs = onnx.backbone(images)
    assert len(theirs) == len(feats) == eager.config["fpn_levels"]
    for i, (a, b) in enumerate(zip(theirs, feats)):
        assert_close("backbone", f"feat{i}", a, b)


@pytest.mark.parametrize("t", TRACK_COUNTS)
def test_decoder(backends, frame_inputs, t):
    eager, onnx = backends
    _, projections, feats = frame_inputs
    query, ref = tracks(eager.config, t, seed=t)
    ours, theirs = eager.decoder(feats, projections, query, ref), onnx.decoder(feats, projections, query, ref)
    n = eager.config["num_queries"] + t
    assert ours.query.shape == (n, eager.config["embed_dims"])
    for name in ("query", "ref", "logits", "boxes"):
        assert_close("decoder", name, getattr(theirs, name), getattr(ours, name))


@pytest.mark.parametrize("t", TRACK_COUNTS)
def test_lmm(backends, t):
    eager, onnx = backends
    query, _ = tracks(eager.config, t, seed=100 + t)
    rng = np.random.default_rng(t)
    yaw = rng.uniform(-np.pi, np.pi, t)
    transform = np.zeros((t, 9), np.float32)  # [T, 9]: first two columns of a yaw rotation, then metres
    transform[:, [0, 1, 3, 4]] = np.stack([np.cos(yaw), np.sin(yaw), -np.sin(yaw), np.cos(yaw)], axis=1)
    transform[:, 6:9] = rng.uniform(-5, 5, (t, 3))
    assert_close("lmm", "moved_query", onnx.lmm(query, transform), eager.lmm(query, transform))


@pytest.mark.parametrize("t", TRACK_COUNTS)
def test_track_embedding(backends, t):
    eager, onnx = backends
    query, _ = tracks(eager.config, t, seed=200 + t)
    assert_close("track_embedding", "embedded_query", onnx.track_embedding(query), eager.track_embedding(query))
