"""The tracker loop over the four graphs (runtime.tracking.graphs): predict -> decode -> update -> emit.

The track table is numpy state owned by one Tracker; the lifecycle (births, misses, removal) is in lifecycle.py.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import click
import numpy as np

from runtime.core.geometry import ego_motion, move_reference_points, object_motion, rigid_to_9d
from runtime.evaluation.submission import MAX_BOXES_PER_FRAME
from runtime.tracking.graphs import DecoderOutput, Graphs, feature_names
from runtime.tracking.lifecycle import update_tracks
from runtime.tracking.thresholds import TrackerThresholds
from runtime.tracking.track_table import TrackTable
from runtime.tracking.world_boxes import submission_boxes

# recorder(graph name, inputs by ONNX input name, outputs by ONNX output name), called after every graph call
Recorder = Callable[[str, dict, dict], None]


class Tracker:
    """Owns the track table, the id counter and the previous pose; `step` runs one frame."""

    def __init__(self, graphs: Graphs, thresholds: TrackerThresholds = TrackerThresholds(),
                 recorder: Recorder | None = None):
        self.graphs = graphs
        self.thresholds = thresholds
        self.recorder = recorder
        self.num_queries = int(graphs.config["num_queries"])
        self.pc_range = tuple(graphs.config["pc_range"])
        self.tracks = TrackTable.empty(int(graphs.config["embed_dims"]))
        self.hidden = np.zeros(0, bool)  # [T] duplicates of this frame (thresholds.nms_radius): not shown
        self.next_id = 0
        self.prev_pose: np.ndarray | None = None
        self.prev_timestamp_us: int | None = None
        self.capped = False  # the table went over max_tracks at least once (said once on stderr)

    def step(self, images: np.ndarray, model_to_img: np.ndarray, model_to_world: np.ndarray, timestamp_us: int,
             sample_token: str = "") -> list[dict]:
        """images uint8 [V, H, W, 3] RGB, model_to_img [V, 4, 4], model_to_world [4, 4] (the pose of the frame the
        model predicts in: the ego's, or the LiDAR's; runtime.tracking.preprocess) -> emitted world boxes."""
        self.predict(model_to_world, timestamp_us)
        out = self.decode(images, model_to_img)
        self.update(out)
        return self.emit(model_to_world, sample_token)

    def predict(self, model_to_world: np.ndarray, timestamp_us: int) -> None:
        """Carry the tracks into this frame: geometric motion of the reference points (paper Eq. 3), the LMM
        with the object transform then the ego transform (Eq. 4), then the track embedding. The "ego" motion is
        that of the model frame (the ego's, or the LiDAR's, which moves rigidly with it)."""
        pose = np.asarray(model_to_world, dtype=np.float64)
        prev_pose, prev_time = self.prev_pose, self.prev_timestamp_us
        self.prev_pose, self.prev_timestamp_us = pose, int(timestamp_us)
        tracks = self.tracks
        if len(tracks) == 0:
            return  # some ONNX graphs fail at size 0, and there is nothing to move
        dt = (int(timestamp_us) - prev_time) * 1e-6
        object_tf = object_motion(tracks.box[:, 8:10], dt)  # [T, 4, 4], T_{e'_t <- e_t}
        ego_tf = ego_motion(prev_pose, pose)  # [4, 4], T_{e_{t+1} <- e'_t}
        ref = move_reference_points(tracks.ref, object_tf, ego_tf, self.pc_range)
        query = self._lmm(tracks.query, rigid_to_9d(object_tf))
        query = self._lmm(query, np.broadcast_to(rigid_to_9d(ego_tf), (len(tracks), 9)))  # [T, 9]
        query = self._track_embedding(query)
        self.tracks = dataclasses.replace(tracks, query=query, ref=ref.astype(np.float32))

    def decode(self, images: np.ndarray, model_to_img: np.ndarray) -> DecoderOutput:
        """Backbone then decoder over the Q detection queries and the T carried tracks."""
        images = np.ascontiguousarray(images, dtype=np.uint8)
        feats = self.graphs.backbone(images)
        names = feature_names(len(feats))
        self._record("backbone", {"images": images}, dict(zip(names, feats)))
        inputs = {"model_to_img": np.ascontiguousarray(model_to_img, dtype=np.float32),
                  "track_query": np.ascontiguousarray(self.tracks.query, dtype=np.float32),
                  "track_ref": np.ascontiguousarray(self.tracks.ref, dtype=np.float32)}
        out = self.graphs.decoder(feats, inputs["model_to_img"], inputs["track_query"], inputs["track_ref"])
        self._record("decoder", {**dict(zip(names, feats)), **inputs},
                     {f.name: getattr(out, f.name) for f in dataclasses.fields(out)})
        assert len(out.query) == self.num_queries + len(self.tracks), (len(out.query), len(self.tracks))
        return out

    def update(self, out: DecoderOutput) -> None:
        """The lifecycle (runtime.tracking.lifecycle) on this frame's decoder output."""
        step = update_tracks(self.tracks, out, self.thresholds, self.num_queries, self.next_id)
        if step.capped and not self.capped:
            self.capped = True
            click.echo(f"warning: more than {self.thresholds.max_tracks} tracks (thresholds.max_tracks); the "
                       "lowest-scoring ones are dropped", err=True)
        self.tracks, self.hidden, self.next_id = step.tracks, step.hidden, step.next_id

    def emit(self, model_to_world: np.ndarray, sample_token: str = "") -> list[dict]:
        """Tracks scoring at least `keep` (less this frame's duplicates), highest score first, at most 500, as
        world-frame submission boxes (their tracking_score with the range decay, if any; the range is measured
        from the model frame's origin)."""
        shown = np.flatnonzero((self.tracks.score >= self.thresholds.keep) & ~self.hidden)
        shown = shown[np.argsort(-self.tracks.score[shown], kind="stable")][:MAX_BOXES_PER_FRAME]
        return submission_boxes(self.tracks.select(shown), model_to_world, sample_token,
                                self.thresholds.score_range_scale)

    def _lmm(self, query: np.ndarray, transform: np.ndarray) -> np.ndarray:
        inputs = {"query": np.ascontiguousarray(query, dtype=np.float32),
                  "transform": np.ascontiguousarray(transform, dtype=np.float32)}
        moved = self.graphs.lmm(inputs["query"], inputs["transform"])
        self._record("lmm", inputs, {"moved_query": moved})
        return moved

    def _track_embedding(self, query: np.ndarray) -> np.ndarray:
        inputs = {"query": np.ascontiguousarray(query, dtype=np.float32)}
        embedded = self.graphs.track_embedding(inputs["query"])
        self._record("track_embedding", inputs, {"embedded_query": embedded})
        return embedded

    def _record(self, graph: str, inputs: dict, outputs: dict) -> None:
        if self.recorder is not None:
            self.recorder(graph, inputs, outputs)
