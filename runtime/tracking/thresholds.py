"""The tracker's settings: MUTR3D's lifecycle constants, the table size, duplicate suppression
and the range decay of the written score."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from runtime.core.errors import InputError
from runtime.core.fields import key_field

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
        state them all (runtime.artifacts.manifest checks that)."""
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
