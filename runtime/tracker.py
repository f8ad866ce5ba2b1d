"""The tracker loop over the four graphs (runtime.graphs): predict -> decode -> update -> emit.

The track table is numpy state owned by one Tracker; the lifecycle is MUTR3D's (docs/formats.md, "The tracker lifecycle").
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import click
import numpy as np
from scipy.special import expit

from runtime.errors import InputError
from runtime.fields import key_field
from runtime.geometry import (atan2, boxes_ego_to_world, ego_motion, move_reference_points, object_motion,
                              rigid_to_9d, yaw_to_quat)
from runtime.graphs import DecoderOutput, Graphs, feature_names
from runtime.model_config import TRACKING_CLASSES
from runtime.submission import MAX_BOXES_PER_FRAME

# recorder(graph name, inputs by ONNX input name, outputs by ONNX output name), called after every graph call
Recorder = Callable[[str, dict, dict], None]
MAX_TRACKS_LIMIT = 100_000  # the largest table a manifest or caller may ask for (the decoder attends over all)
MAX_NMS_RADIUS = 100.0  # metres: beyond pc_range's extent every same-class pair would be a duplicate
MAX_SCORE_RANGE_SCALE = 10000.0  # metres: far beyond any range a box is decoded at (the decay is then nil)


@dataclass(frozen=True)
class TrackerThresholds:
    """MUTR3D's lifecycle constants and the size of the track table; copied into the ONNX manifest."""

    birth: float = 0.4  # a fresh query at or above this score becomes a track; a track at or above it resets misses
    keep: float = 0.35  # a track below this counts a miss; tracks at or above it are emitted
    max_misses: int = 5  # a track is removed when it has missed this many frames in a row
    max_tracks: int = 1000  # at most this many tracks are kept, the highest scores (`keep` 0 removes none)
    # Duplicate suppression (not in MUTR3D; 0 turns it off): a track or fresh query whose box centre lies closer
    # than this many metres (bird's-eye view) to a higher-scoring shown track or birth of the same class is a
    # duplicate: a track counts a miss and is not shown, a fresh query is not born.
    nms_radius: float = 0.0
    # Range-aware confidence (not in MUTR3D; 0 turns it off): a box is written with tracking_score = its score x
    # exp(-range / score_range_scale), range its bird's-eye distance in metres from the ego origin. No tracker
    # decision uses it. It only ranks far boxes, which are less often right, below near ones of the same score.
    score_range_scale: float = 0.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict, source: str = "<thresholds>") -> "TrackerThresholds":
        """Fields that d leaves out take their defaults (the command line gives some); a manifest must
        state them all (runtime.manifest checks that)."""
        if not isinstance(d, dict):
            raise InputError(source, "thresholds", "expected a mapping")
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise InputError(source, f"thresholds.{key_field(unknown[0])}", "unknown field")

        def get(name):
            return d.get(name, getattr(cls, name))

        for name in ("birth", "keep"):
            v = get(name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
                raise InputError(source, f"thresholds.{name}", f"expected a score in [0, 1], got {v!r:.40}")
        v = get("max_misses")
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise InputError(source, "thresholds.max_misses", f"expected an integer >= 1, got {v!r:.40}")
        v = get("max_tracks")
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= MAX_TRACKS_LIMIT:
            raise InputError(source, "thresholds.max_tracks",
                             f"expected an integer from 1 to {MAX_TRACKS_LIMIT}, got {v!r:.40}")
        def metres(name, limit):
            v = get(name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= limit:
                raise InputError(source, f"thresholds.{name}", f"expected metres from 0 to {limit:g}, got {v!r:.40}")
            return float(v)

        return cls(birth=float(get("birth")), keep=float(get("keep")), max_misses=int(get("max_misses")),
                   max_tracks=int(get("max_tracks")), nms_radius=metres("nms_radius", MAX_NMS_RADIUS),
                   score_range_scale=metres("score_range_scale", MAX_SCORE_RANGE_SCALE))


@dataclass(frozen=True)
class TrackTable:
    """One row per track, all arrays of length T; boxes and reference points are in the current ego frame."""

    query: np.ndarray  # [T, C] float32, latent track query
    ref: np.ndarray  # [T, 3] float32, reference point normalised over pc_range
    box: np.ndarray  # [T, 10] float32, decoded box code (runtime.graphs.DecoderOutput.boxes)
    score: np.ndarray  # [T] float32, max sigmoid over classes
    label: np.ndarray  # [T] int64, argmax class
    id: np.ndarray  # [T] int64, tracking id
    misses: np.ndarray  # [T] int64, consecutive frames below `keep`

    @classmethod
    def empty(cls, channels: int) -> "TrackTable":
        return cls(np.zeros((0, channels), np.float32), np.zeros((0, 3), np.float32), np.zeros((0, 10), np.float32),
                   np.zeros(0, np.float32), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64))

    def __len__(self) -> int:
        return len(self.id)

    def select(self, mask: np.ndarray) -> "TrackTable":
        return TrackTable(*(getattr(self, f.name)[mask] for f in dataclasses.fields(self)))

    def concat(self, other: "TrackTable") -> "TrackTable":
        return TrackTable(*(np.concatenate([getattr(self, f.name), getattr(other, f.name)])
                            for f in dataclasses.fields(self)))


def decoded_to_world(box: np.ndarray, ego_to_world: np.ndarray):
    """Box codes [N, 10] in the ego frame -> world (centre [N, 3], size [N, 3] w l h, yaw [N], velocity [N, 2])."""
    box = np.asarray(box, dtype=np.float64)
    yaw = atan2(box[:, 6], box[:, 7])  # not np.arctan2: its last bit depends on the heap (runtime.geometry.atan2)
    center, yaw, velocity = boxes_ego_to_world(ego_to_world, box[:, :3], yaw, box[:, 8:10])
    # np.exp has two loops as well, but a contiguous input always gets the same one
    return center, np.exp(np.ascontiguousarray(box[:, 3:6])), yaw, velocity


def reported_scores(tracks: TrackTable, score_range_scale: float = 0.0) -> np.ndarray:
    """The tracking_score written for each track row [T] float64: its score, times exp(-range / scale) when
    score_range_scale > 0 (range: the box centre's bird's-eye distance from the ego origin, metres)."""
    score = tracks.score.astype(np.float64)
    if score_range_scale > 0:
        x, y = (np.ascontiguousarray(tracks.box[:, i], dtype=np.float64) for i in (0, 1))
        # sqrt, * and + round exactly; exp gets a contiguous input (decoded_to_world): the same bytes every run
        score = score * np.exp(-np.sqrt(x * x + y * y) / score_range_scale)
    return score


def submission_boxes(tracks: TrackTable, ego_to_world: np.ndarray, sample_token: str,
                     score_range_scale: float = 0.0) -> list[dict]:
    """Track rows -> nuScenes tracking submission boxes in the world frame (scores as reported_scores)."""
    center, size, yaw, velocity = decoded_to_world(tracks.box, ego_to_world)
    score = reported_scores(tracks, score_range_scale)
    quat = yaw_to_quat(yaw)  # [N, 4]
    return [{"sample_token": sample_token,
             "translation": [float(x) for x in center[i]],
             "size": [float(x) for x in size[i]],
             "rotation": [float(x) for x in quat[i]],
             "velocity": [float(x) for x in velocity[i]],
             "tracking_id": str(int(tracks.id[i])),
             "tracking_name": TRACKING_CLASSES[int(tracks.label[i])],
             "tracking_score": float(score[i])}
            for i in range(len(tracks))]


def row_scores(logits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Decoder logits [N, K] -> (score [N] float32, the highest class sigmoid; label [N] int64, its class)."""
    logits = np.asarray(logits)
    return expit(logits.max(axis=1)).astype(np.float32), logits.argmax(axis=1).astype(np.int64)  # sigmoid is monotonic


def duplicates(center: np.ndarray, score: np.ndarray, label: np.ndarray, born: np.ndarray, num_queries: int,
               thresholds: TrackerThresholds) -> tuple[np.ndarray, np.ndarray]:
    """Greedy bird's-eye-view NMS, per class, over one frame's decoder rows (Q detection rows, then the tracks;
    center [N, 2] in the ego frame, metres): first the tracks that score at least `keep`, highest first (an
    older track wins a tie), then the detection rows in `born`, highest first. A row closer than nms_radius to a
    kept row of its class is a duplicate. -> (duplicate mask over the tracks [T], the births that are not)."""
    q, r2 = num_queries, thresholds.nms_radius ** 2
    tracks = q + np.flatnonzero(score[q:] >= thresholds.keep)
    order = np.concatenate([tracks[np.argsort(-score[tracks], kind="stable")],
                            born[np.argsort(-score[born], kind="stable")]])
    c = np.asarray(center, np.float64)[order]
    close = (((c[:, None] - c[None]) ** 2).sum(axis=-1) < r2) & (label[order][:, None] == label[order][None])
    close = np.triu(close, k=1)  # a row can only suppress the rows visited after it
    suppressed = np.zeros(len(order), bool)  # in visiting order
    for k in np.flatnonzero(close.any(axis=1)):  # rows without a later neighbour suppress nothing
        if not suppressed[k]:  # kept: it suppresses the later rows near it
            suppressed |= close[k]
    duplicate = np.zeros(len(score), bool)
    duplicate[order] = suppressed
    return duplicate[q:], born[~duplicate[born]]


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
        self.prev_ego_to_world: np.ndarray | None = None
        self.prev_timestamp_us: int | None = None
        self.capped = False  # the table went over max_tracks at least once (said once on stderr)

    def step(self, images: np.ndarray, ego_to_img: np.ndarray, ego_to_world: np.ndarray, timestamp_us: int,
             sample_token: str = "") -> list[dict]:
        """images uint8 [V, H, W, 3] RGB, ego_to_img [V, 4, 4], ego_to_world [4, 4] -> emitted world boxes."""
        self.predict(ego_to_world, timestamp_us)
        out = self.decode(images, ego_to_img)
        self.update(out)
        return self.emit(ego_to_world, sample_token)

    def predict(self, ego_to_world: np.ndarray, timestamp_us: int) -> None:
        """Carry the tracks into this frame: geometric motion of the reference points (paper Eq. 3), the LMM
        with the object transform then the ego transform (Eq. 4), then the track embedding."""
        ego_to_world = np.asarray(ego_to_world, dtype=np.float64)
        prev_pose, prev_time = self.prev_ego_to_world, self.prev_timestamp_us
        self.prev_ego_to_world, self.prev_timestamp_us = ego_to_world, int(timestamp_us)
        tracks = self.tracks
        if len(tracks) == 0:
            return  # some ONNX graphs fail at size 0, and there is nothing to move
        dt = (int(timestamp_us) - prev_time) * 1e-6
        object_tf = object_motion(tracks.box[:, 8:10], dt)  # [T, 4, 4], T_{e'_t <- e_t}
        ego_tf = ego_motion(prev_pose, ego_to_world)  # [4, 4], T_{e_{t+1} <- e'_t}
        ref = move_reference_points(tracks.ref, object_tf, ego_tf, self.pc_range)
        query = self._lmm(tracks.query, rigid_to_9d(object_tf))
        query = self._lmm(query, np.broadcast_to(rigid_to_9d(ego_tf), (len(tracks), 9)))  # [T, 9]
        query = self._track_embedding(query)
        self.tracks = dataclasses.replace(tracks, query=query, ref=ref.astype(np.float32))

    def decode(self, images: np.ndarray, ego_to_img: np.ndarray) -> DecoderOutput:
        """Backbone then decoder over the Q detection queries and the T carried tracks."""
        images = np.ascontiguousarray(images, dtype=np.uint8)
        feats = self.graphs.backbone(images)
        names = feature_names(len(feats))
        self._record("backbone", {"images": images}, dict(zip(names, feats)))
        inputs = {"ego_to_img": np.ascontiguousarray(ego_to_img, dtype=np.float32),
                  "track_query": np.ascontiguousarray(self.tracks.query, dtype=np.float32),
                  "track_ref": np.ascontiguousarray(self.tracks.ref, dtype=np.float32)}
        out = self.graphs.decoder(feats, inputs["ego_to_img"], inputs["track_query"], inputs["track_ref"])
        self._record("decoder", {**dict(zip(names, feats)), **inputs},
                     {f.name: getattr(out, f.name) for f in dataclasses.fields(out)})
        assert len(out.query) == self.num_queries + len(self.tracks), (len(out.query), len(self.tracks))
        return out

    def update(self, out: DecoderOutput) -> None:
        """MUTR3D lifecycle: misses below `keep`, reset at `birth`, removal at `max_misses`, births at `birth`,
        then at most `max_tracks` tracks stay, the highest scores. Every surviving track takes the decoder's new
        query, reference point and box for its row. With nms_radius, duplicates count as misses and are not born
        (`duplicates`)."""
        th, q = self.thresholds, self.num_queries
        score, label = row_scores(out.logits)  # [N], [N]

        def rows(sel, ids, misses):
            return TrackTable(out.query[sel], out.ref[sel], out.boxes[sel], score[sel], label[sel], ids, misses)

        born = np.flatnonzero(score[:q] >= th.birth)
        track_score = score[q:]
        dup = np.zeros(len(track_score), bool)
        if th.nms_radius > 0:
            dup, born = duplicates(np.asarray(out.boxes)[:, :2], score, label, born, q, th)
        misses = np.where((track_score >= th.birth) & ~dup, 0,
                          self.tracks.misses + ((track_score < th.keep) | dup))
        carried = rows(slice(q, None), self.tracks.id, misses.astype(np.int64))
        alive = carried.misses < th.max_misses
        carried, dup = carried.select(alive), dup[alive]

        kept_tracks, kept_births = self._cap(carried.score, score[born])
        carried, dup, born = carried.select(kept_tracks), dup[kept_tracks], born[kept_births]
        ids = np.arange(self.next_id, self.next_id + len(born), dtype=np.int64)
        self.next_id += len(born)
        self.tracks = carried.concat(rows(born, ids, np.zeros(len(born), np.int64)))
        self.hidden = np.concatenate([dup, np.zeros(len(born), bool)])

    def _cap(self, track_score: np.ndarray, birth_score: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Boolean masks over the carried tracks and the births that keep the max_tracks highest scores; among
        equal scores an older track stays, and a birth that does not make it takes no id."""
        cap, total = self.thresholds.max_tracks, len(track_score) + len(birth_score)
        kept = np.ones(total, bool)
        if total > cap:
            if not self.capped:
                self.capped = True
                click.echo(f"warning: more than {cap} tracks (thresholds.max_tracks); the lowest-scoring ones "
                           "are dropped", err=True)
            kept[np.argsort(-np.concatenate([track_score, birth_score]), kind="stable")[cap:]] = False
        return kept[:len(track_score)], kept[len(track_score):]

    def emit(self, ego_to_world: np.ndarray, sample_token: str = "") -> list[dict]:
        """Tracks scoring at least `keep` (less this frame's duplicates), highest score first, at most 500, as
        world-frame submission boxes (their tracking_score with the range decay, if any)."""
        shown = np.flatnonzero((self.tracks.score >= self.thresholds.keep) & ~self.hidden)
        shown = shown[np.argsort(-self.tracks.score[shown], kind="stable")][:MAX_BOXES_PER_FRAME]
        return submission_boxes(self.tracks.select(shown), ego_to_world, sample_token,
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
