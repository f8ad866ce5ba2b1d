"""The track table: a struct of equal-length numpy arrays, one row a track."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TrackTable:
    """One row per track, all arrays of length T; boxes and reference points are in the current ego frame."""

    query: np.ndarray  # [T, C] float32, latent track query
    ref: np.ndarray  # [T, 3] float32, reference point normalised over pc_range
    box: np.ndarray  # [T, 10] float32, decoded box code (runtime.tracking.graphs.DecoderOutput.boxes)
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
