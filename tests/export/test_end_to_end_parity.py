"""`startrack parity` over a 24-frame scene in which tracks are born and removed: the eager and the ONNX loops
keep identical ids on every frame. The untrained tiny model's final class bias is set to -1.5
(artifact_builders.STRADDLE_BIAS) so its scores straddle birth 0.4 and keep 0.35 on this scene.
And a scripted pair of backends whose one score crosses keep: the report names that frame, track and threshold."""

import json

import numpy as np
import pytest
from scipy.special import logit

from artifact_builders import cli, shared_tiny  # noqa: E402

from export.parity import independent, run_loop, stepwise  # noqa: E402
from runtime.scenes.reader import read_scene  # noqa: E402
from runtime.scenes.scene import Camera, Frame  # noqa: E402
from runtime.scenes.writer import SceneWriter  # noqa: E402
from runtime.tracking.graphs import DecoderOutput  # noqa: E402
from runtime.tracking.thresholds import TrackerThresholds  # noqa: E402


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    ckpt, artifacts, scene = shared_tiny(tmp_path_factory)
    path = tmp_path_factory.mktemp("parity") / "parity.json"
    r = cli("parity", "--ckpt", ckpt, "--onnx", artifacts, "--scene", scene, "--report", path)
    assert r.returncode == 0, r.stdout + r.stderr
    return r.stdout, json.loads(path.read_text())


def test_independent_loops_keep_identical_ids_while_tracks_are_born_and_removed(report):
    _, rep = report
    frames = rep["independent"]["frames"]
    assert len(frames) == rep["frames"] == 24
    for f in frames:
        assert f["eager_ids"] == f["onnx_ids"], f["frame"]
        assert f["eager_tracks"] == f["onnx_tracks"], f["frame"]
        assert f["problems"] == []
    tables = [set()] + [set(f["eager_tracks"]) for f in frames]
    births = sum(len(b - a) for a, b in zip(tables, tables[1:]))
    removals = sum(len(a - b) for a, b in zip(tables, tables[1:]))
    assert births >= 5 and removals >= 2, (births, removals)
    assert any(f["eager_ids"] for f in frames) and any(not f["eager_ids"] for f in frames[1:])
    assert rep["independent"]["first_divergence"] is None and rep["ok"] is True


def test_stepwise_graphs_and_tracks_are_within_tolerance(report):
    stdout, rep = report
    summary = {(s["graph"], s["output"]): s for s in rep["stepwise"]["graphs"]}
    assert sorted(summary) == sorted([("backbone", "feat0"), ("backbone", "feat1"), ("backbone", "feat2"),
                                      ("decoder", "query"), ("decoder", "ref"), ("decoder", "logits"),
                                      ("decoder", "boxes"), ("lmm", "moved_query"),
                                      ("track_embedding", "embedded_query")])
    assert summary[("backbone", "feat0")]["calls"] == summary[("decoder", "query")]["calls"] == 24
    assert summary[("lmm", "moved_query")]["calls"] == 2 * summary[("track_embedding", "embedded_query")]["calls"]
    assert all(s["ok"] for s in summary.values())
    assert summary[("decoder", "query")]["max_abs"] > 0  # two implementations, not one graph run twice
    assert all(f["problems"] == [] for f in rep["stepwise"]["frames"])
    assert [f["tracks_in"] for f in rep["stepwise"]["frames"]][0] == 0
    assert stdout.splitlines()[0].split() == ["graph", "output", "calls", "max", "abs", "max", "rel", "frame",
                                              "atol", "rtol", "ok"]
    assert stdout.rstrip().endswith("parity: OK")


def test_parity_refuses_bad_input_with_exit_2(tmp_path_factory):
    ckpt, artifacts, _ = shared_tiny(tmp_path_factory)
    missing = tmp_path_factory.mktemp("bad") / "none"
    r = cli("parity", "--ckpt", ckpt, "--onnx", artifacts, "--scene", missing)
    assert r.returncode == 2
    assert r.stderr == f"error: {missing}: directory: not a scene directory\n"


class ScriptedScores:
    """One detection row, every track row scored alike: scores[f] = (detection score, track score) at frame f.
    Boxes are a fixed 1 m cube at the ego origin; queries pass unchanged."""

    config = {"num_queries": 1, "embed_dims": 2, "fpn_levels": 1, "num_cams": 1, "image_height": 4,
              "image_width": 4, "num_classes": 7, "pc_range": [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]}

    def __init__(self, scores):
        self.scores, self.frame = scores, -1

    def backbone(self, images):
        self.frame += 1
        return [np.zeros((1, 2, 1, 1), np.float32)]

    def decoder(self, feats, ego_to_img, track_query, track_ref):
        det, trk = self.scores[self.frame]
        n = 1 + len(track_query)
        logits = np.full((n, 7), -10.0, np.float32)
        logits[:, 0] = logit([det] + [trk] * len(track_query))
        boxes = np.tile(np.array([0, 0, 0, 0, 0, 0, 0, 1, 0, 0], np.float32), (n, 1))
        return DecoderOutput(np.zeros((n, 2), np.float32), np.full((n, 3), 0.5, np.float32), logits, boxes)

    def lmm(self, query, transform):
        return query

    def track_embedding(self, query):
        return query


@pytest.fixture
def small_scene(tmp_path):
    camera = Camera("CAM_FRONT", 4, 4, np.array([[2.0, 0, 2], [0, 2.0, 2], [0, 0, 1]]), np.eye(4))
    with SceneWriter(tmp_path / "scene") as w:
        frames = [Frame(f"f{i}", 1000 + 500_000 * i, np.eye(4),
                        {"CAM_FRONT": w.write_image(f"{i}.png", np.zeros((4, 4, 3), np.uint8))}) for i in range(5)]
        w.set_scene("scripted", {"CAM_FRONT": camera}, frames)
    return read_scene(tmp_path / "scene")


# A track is born at frame 0 and scores 0.36 (kept) from then on; the "onnx" side scores it 0.34 at frame 2.
EAGER = [(0.5, 0.0), (0.1, 0.36), (0.1, 0.36), (0.1, 0.36), (0.1, 0.36)]
ONNX = [(0.5, 0.0), (0.1, 0.36), (0.1, 0.34), (0.1, 0.36), (0.1, 0.36)]


def test_independent_run_names_the_frame_track_and_threshold_where_the_loops_part(small_scene):
    th = TrackerThresholds()
    eager = run_loop(ScriptedScores(EAGER), small_scene, th)
    onnx = run_loop(ScriptedScores(ONNX), small_scene, th)
    result = independent(eager, onnx, num_queries=1, thresholds=th)
    assert [f["eager_ids"] for f in result["frames"]] == [["0"]] * 5
    assert [f["onnx_ids"] for f in result["frames"]] == [["0"], ["0"], [], ["0"], ["0"]]
    assert result["first_divergence"] == {
        "frame": 2, "token": "f2", "problems": ["emitted ids differ: eager only ['0'], onnx only []"],
        "why": ["track 0 score eager 0.3600 vs onnx 0.3400 across keep=0.35"], "on_a_threshold": False}
    assert result["ok"] is False


def test_stepwise_flags_the_decoder_and_the_flipped_track_on_identical_inputs(small_scene):
    result = stepwise(ScriptedScores(EAGER), ScriptedScores(ONNX), small_scene, TrackerThresholds())
    decoder_logits = next(s for s in result["graphs"] if (s["graph"], s["output"]) == ("decoder", "logits"))
    assert decoder_logits["ok"] is False and decoder_logits["worst_frame"] == 2
    assert [f["problems"] for f in result["frames"]] == [
        [], [], ["emitted ids differ: eager only ['0'], onnx only []",
                 "track 0 score eager 0.3600 vs onnx 0.3400 across keep=0.35"], [], []]
    assert result["ok"] is False


@pytest.mark.parametrize("eager_score, onnx_score, on_edge", [
    (0.3502, 0.3498, True),   # 4e-4 apart: within the emitted score tolerance (1e-3), so on the threshold
    (0.3520, 0.3480, False),  # 4e-3 apart: the decoders disagree beyond it
])
def test_a_flip_within_the_track_tolerances_is_on_a_threshold_not_a_failure(small_scene, eager_score, onnx_score,
                                                                           on_edge):
    th = TrackerThresholds()  # keep 0.35
    eager_scores = [(0.5, 0.0), (0.1, 0.36), (0.1, eager_score), (0.1, 0.36), (0.1, 0.36)]
    onnx_scores = [(0.5, 0.0), (0.1, 0.36), (0.1, onnx_score), (0.1, 0.36), (0.1, 0.36)]
    result = independent(run_loop(ScriptedScores(eager_scores), small_scene, th),
                         run_loop(ScriptedScores(onnx_scores), small_scene, th), num_queries=1, thresholds=th)
    assert result["first_divergence"]["frame"] == 2
    assert result["first_divergence"]["why"] == [
        f"track 0 score eager {eager_score:.4f} vs onnx {onnx_score:.4f} across keep=0.35"]
    assert result["first_divergence"]["on_a_threshold"] is on_edge and result["ok"] is on_edge
    step = stepwise(ScriptedScores(eager_scores), ScriptedScores(onnx_scores), small_scene, th)
    # logit(0.3502) - logit(0.3498) is 1.8e-3, inside the decoder's 5e-3; 4e-3 apart in score is 1.8e-2, outside
    assert all(s["ok"] for s in step["graphs"]) is on_edge
    assert [bool(f["problems"]) for f in step["frames"]] == [False, False, True, False, False]
    assert step["frames"][2]["on_a_threshold"] is on_edge and step["ok"] is on_edge


class ScriptedDetectionAt(ScriptedScores):
    """ScriptedScores whose detection row sits x[f] metres ahead of the ego origin, where the tracks stay."""

    def __init__(self, scores, x):
        super().__init__(scores)
        self.x = x

    def decoder(self, feats, ego_to_img, track_query, track_ref):
        out = super().decoder(feats, ego_to_img, track_query, track_ref)
        out.boxes[0, 0] = self.x[self.frame]
        return out


def test_independent_run_names_a_duplicate_decision_the_loops_take_differently(small_scene):
    # frame 0 gives track 0 at the origin; at frame 1 the detection row lies 1.99 m (eager) or 2.01 m (onnx)
    # from it: a duplicate within nms_radius 2 in eager only, so only onnx gives birth to track 1.
    th = TrackerThresholds(nms_radius=2.0)
    scores = [(0.5, 0.0), (0.5, 0.5)] + [(0.1, 0.5)] * 3
    eager = run_loop(ScriptedDetectionAt(scores, [0.0, 1.99, 0, 0, 0]), small_scene, th)
    onnx = run_loop(ScriptedDetectionAt(scores, [0.0, 2.01, 0, 0, 0]), small_scene, th)
    result = independent(eager, onnx, num_queries=1, thresholds=th)
    assert [f["eager_ids"] for f in result["frames"]] == [["0"]] * 5
    # (from frame 2 every track row decodes at the origin, so track 1 is then a hidden duplicate of track 0)
    assert [f["onnx_ids"] for f in result["frames"]] == [["0"], ["0", "1"], ["0"], ["0"], ["0"]]
    assert result["first_divergence"]["frame"] == 1
    assert result["first_divergence"]["why"] == ["query 0 is a duplicate (nms_radius=2), not born, in eager only"]
    plain = TrackerThresholds()  # without suppression both loops give birth to track 1 and keep the same ids
    result = independent(run_loop(ScriptedDetectionAt(scores, [0.0, 1.99, 0, 0, 0]), small_scene, plain),
                         run_loop(ScriptedDetectionAt(scores, [0.0, 2.01, 0, 0, 0]), small_scene, plain),
                         num_queries=1, thresholds=plain)
    assert [f["eager_ids"] for f in result["frames"]] == [f["onnx_ids"] for f in result["frames"]]
    assert [f["eager_ids"] for f in result["frames"]] == [["0"]] + [["0", "1"]] * 4


def test_a_flip_is_reported_only_where_the_trackers_float32_scores_decide_differently():
    """Two logits either side of logit(0.4) in float64 whose float32 sigmoids are the same number: both trackers
    give birth (0.4f >= 0.4), so no flip; logits further apart do flip, and the report says which side was born."""
    from export.parity import threshold_flips

    th = TrackerThresholds(birth=0.4, keep=0.35)
    edge = float(logit(0.4))
    below, above = np.float32(edge - 1e-8), np.float32(np.nextafter(np.float32(edge), np.float32(1)))
    assert below < edge < above  # float64 sigmoids: 0.3999... against 0.4000...
    same = threshold_flips(np.zeros(0), np.array([[below]], np.float32), np.array([[above]], np.float32), 1, th)
    assert same == []
    apart = threshold_flips(np.zeros(0), np.array([[edge - 1e-3]], np.float32), np.array([[above]], np.float32), 1, th)
    assert len(apart) == 1 and apart[0].startswith("query 0 score eager 0.3998") and "born in onnx only" in apart[0]
