"""A scripted runtime.tracking.graphs.Graphs with no model: the decoder reads the world from a script, for exact
tracker tests.

A query encodes its object: query[:, 0] = object index + 1, query[:, 1] = 1. Track rows decode their own object
(high score when the script shows it, low when hidden); detection rows decode each shown object that no
track row holds (what self-attention's duplicate suppression does), and nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.core import geometry as g
from runtime.tracking.graphs import DecoderOutput
from runtime.tracking.model_config import ModelConfig

HIDDEN_SCORE = 0.1  # what a track row scores while its object is hidden
OFF_LOGIT = -8.0  # every other class logit, and every unused detection row
LMM_MARK, EMBED_MARK = 1.0, 10.0  # added to query[:, 2] by lmm and track_embedding, checked by the decoder


@dataclass(frozen=True)
class ScriptedObject:
    position: tuple  # world position [3] at time 0 s
    velocity: tuple  # world velocity [2] m/s, constant
    yaw: float = 0.0  # world heading
    size: tuple = (1.8, 4.5, 1.6)  # w, l, h
    label: int = 0

    def world_at(self, t_s: float) -> np.ndarray:
        return np.asarray(self.position, float) + np.r_[np.asarray(self.velocity, float) * t_s, 0.0]


def moving_ego(frames: int) -> tuple[list[np.ndarray], list[int]]:
    """Ego poses that drive forward and turn left, with irregular timestamps (dt must come from them)."""
    poses = [g.make_transform(g.yaw_to_matrix(0.04 * f), [2.5 * f, 0.3 * f, 0.1]) for f in range(frames)]
    times = [1_000_000 + 500_000 * f + 37_000 * (f % 3) for f in range(frames)]
    return poses, times


class ScriptedGraphs:
    """scores[f]: {object index: score} of the objects shown in frame f; an object not listed is hidden."""

    def __init__(self, objects: list[ScriptedObject], scores: list[dict], ego_poses: list[np.ndarray] | None = None,
                 timestamps_us: list[int] | None = None, num_queries: int = 16, embed_dims: int = 8):
        poses, times = moving_ego(len(scores))
        self.objects, self.scores = objects, scores
        self.ego_poses = poses if ego_poses is None else ego_poses
        self.timestamps_us = times if timestamps_us is None else timestamps_us
        self.config = ModelConfig(name="fake", backbone_depth=18, backbone_width=8, fpn_start_stage=2, fpn_levels=1,
                                  embed_dims=embed_dims, num_layers=1, num_queries=num_queries, num_heads=8,
                                  ffn_dims=8, lmm_heads=8, image_height=4, image_width=4).to_dict()
        self.track_inputs = []  # per decoder call: (frame, object index per track row [T], track_ref [T, 3])

    @property
    def frames(self) -> int:
        return len(self.scores)

    def time_s(self, f: int) -> float:
        return (self.timestamps_us[f] - self.timestamps_us[0]) * 1e-6

    def step_inputs(self, f: int) -> tuple:
        """(images, ego_to_img, ego_to_world, timestamp_us) of frame f; the images carry the frame index."""
        images = np.full((6, 4, 4, 3), f, np.uint8)
        return images, np.tile(np.eye(4, dtype=np.float32), (6, 1, 1)), self.ego_poses[f], self.timestamps_us[f]

    def object_in_ego(self, obj: int, f: int) -> tuple[np.ndarray, float, np.ndarray]:
        """Object's (centre [3], yaw, velocity [2]) in the ego frame of frame f."""
        o = self.objects[obj]
        c, y, v = g.boxes_world_to_ego(self.ego_poses[f], o.world_at(self.time_s(f))[None], np.array([o.yaw]),
                                       np.asarray(o.velocity, float)[None])
        return c[0], float(y[0]), v[0]

    def backbone(self, images):
        assert images.dtype == np.uint8 and images.shape == (6, 4, 4, 3)
        return [np.full((6, self.config["embed_dims"], 1, 1), images[0, 0, 0, 0], np.float32)]

    def decoder(self, feats, ego_to_img, track_query, track_ref):
        q, c = self.config["num_queries"], self.config["embed_dims"]
        assert ego_to_img.shape == (6, 4, 4) and track_query.shape[1] == c and track_ref.shape == (len(track_query), 3)
        assert track_query.dtype == np.float32 and track_ref.dtype == np.float32
        f = int(feats[0][0, 0, 0, 0])
        track_objs = np.rint(track_query[:, 0]).astype(int) - 1  # [T]
        assert np.all(track_query[:, 1] == 1) and np.all(track_query[:, 2] == 2 * LMM_MARK + EMBED_MARK)
        self.track_inputs.append((f, track_objs.copy(), track_ref.copy()))
        n = q + len(track_query)
        query = np.zeros((n, c), np.float32)
        ref = np.full((n, 3), 0.5, np.float32)
        logits = np.full((n, 7), OFF_LOGIT, np.float32)
        boxes = np.zeros((n, 10), np.float32)
        shown = self.scores[f]
        fresh = [o for o in sorted(shown) if o not in set(track_objs.tolist())]
        assert len(fresh) <= q
        rows = [(q + i, o, shown.get(o, HIDDEN_SCORE)) for i, o in enumerate(track_objs)]
        rows += [(i, o, shown[o]) for i, o in enumerate(fresh)]
        for row, obj, score in rows:
            center, yaw, velocity = self.object_in_ego(obj, f)
            query[row, :2] = obj + 1, 1
            ref[row] = np.clip(g.normalize_points(center, self.config["pc_range"]), 1e-5, 1 - 1e-5)
            logits[row, self.objects[obj].label] = np.log(score / (1 - score))
            boxes[row] = np.r_[center, np.log(self.objects[obj].size), np.sin(yaw), np.cos(yaw), velocity]
        return DecoderOutput(query=query, ref=ref, logits=logits, boxes=boxes)

    def lmm(self, query, transform):
        assert len(query) > 0, "size-0 inputs fail in some ONNX graphs; the tracker must not send them"
        assert query.dtype == np.float32 and transform.dtype == np.float32 and transform.shape == (len(query), 9)
        out = query.copy()
        out[:, 2] += LMM_MARK
        return out

    def track_embedding(self, query):
        assert len(query) > 0, "size-0 inputs fail in some ONNX graphs; the tracker must not send them"
        out = query.copy()
        out[:, 2] += EMBED_MARK
        return out
