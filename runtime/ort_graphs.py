"""runtime.graphs.Graphs on onnxruntime: the four exported graphs of a verified artifacts directory."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.graphs import DECODER_OUTPUTS, DecoderOutput, feature_names
from runtime.manifest import Manifest, read_manifest


class OrtGraphs:
    """One onnxruntime session per graph, created once, after the manifest has been verified.

    lmm and track_embedding act on each track row alone, so at T = 0 the answer is an empty [0, C] array
    and no session is run (the tracker skips them at T = 0 anyway). The decoder runs at T = 0 as exported."""

    def __init__(self, artifacts_dir: str | Path, provider: str = "cpu", threads: int | None = None):
        self.manifest: Manifest = read_manifest(artifacts_dir, provider=provider, threads=threads)
        self.config = self.manifest.config
        self.thresholds = self.manifest.thresholds
        self._sessions = self.manifest.sessions
        self._feats = feature_names(int(self.config["fpn_levels"]))
        self._channels = int(self.config["embed_dims"])

    def backbone(self, images: np.ndarray) -> list[np.ndarray]:
        images = np.ascontiguousarray(images, dtype=np.uint8)  # [V, H, W, 3]
        return self._sessions["backbone"].run(list(self._feats), {"images": images})

    def decoder(self, feats: list[np.ndarray], ego_to_img: np.ndarray, track_query: np.ndarray,
                track_ref: np.ndarray) -> DecoderOutput:
        assert len(feats) == len(self._feats), (len(feats), len(self._feats))
        feed = {name: np.ascontiguousarray(f, dtype=np.float32) for name, f in zip(self._feats, feats)}
        feed["ego_to_img"] = np.ascontiguousarray(ego_to_img, dtype=np.float32)  # [V, 4, 4]
        feed["track_query"] = _rows(track_query, self._channels)  # [T, C]
        feed["track_ref"] = _rows(track_ref, 3)  # [T, 3]
        out = self._sessions["decoder"].run(list(DECODER_OUTPUTS), feed)
        return DecoderOutput(*out)

    def lmm(self, query: np.ndarray, transform: np.ndarray) -> np.ndarray:
        query, transform = _rows(query, self._channels), _rows(transform, 9)  # [T, C], [T, 9]
        assert len(query) == len(transform), (query.shape, transform.shape)
        if len(query) == 0:
            return np.zeros((0, self._channels), np.float32)
        return self._sessions["lmm"].run(["moved_query"], {"query": query, "transform": transform})[0]

    def track_embedding(self, query: np.ndarray) -> np.ndarray:
        query = _rows(query, self._channels)  # [T, C]
        if len(query) == 0:
            return np.zeros((0, self._channels), np.float32)
        return self._sessions["track_embedding"].run(["embedded_query"], {"query": query})[0]


def _rows(a: np.ndarray, width: int) -> np.ndarray:
    """float32 C-contiguous [T, width]; an empty input of any shape becomes [0, width]."""
    a = np.asarray(a, dtype=np.float32)
    if a.size == 0:
        return np.zeros((0, width), np.float32)
    return np.ascontiguousarray(a)
