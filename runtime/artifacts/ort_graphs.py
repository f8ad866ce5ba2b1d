"""runtime.tracking.graphs.Graphs on onnxruntime: the four exported graphs of a verified artifacts directory."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.artifacts.contract import ROWS_AXIS, TRACK_AXIS
from runtime.artifacts.formats import MANIFEST_FILE
from runtime.artifacts.manifest import Manifest, read_manifest
from runtime.artifacts.sessions import ORT_ERRORS, first_line
from runtime.core.errors import InputError
from runtime.tracking.graphs import DecoderOutput, feature_names


class OrtGraphs:
    """One onnxruntime session per graph, created once, after the manifest has been verified.

    lmm and track_embedding act on each track row alone, so at T = 0 the answer is an empty [0, C] array
    and no session is run (the tracker skips them at T = 0 anyway). The decoder runs at T = 0 as exported.
    Every run is checked: an onnxruntime error, an output of another shape than the manifest says (N = Q + T
    rows with Q the config's num_queries), or a NaN or infinity is a one-line InputError naming the graph."""

    def __init__(self, artifacts_dir: str | Path, provider: str = "cpu", threads: int | None = None):
        self.manifest: Manifest = read_manifest(artifacts_dir, provider=provider, threads=threads)
        self.config = self.manifest.config
        self.thresholds = self.manifest.thresholds
        self._sessions = self.manifest.sessions
        self._feats = feature_names(int(self.config["fpn_levels"]))
        self._channels = int(self.config["embed_dims"])
        self._queries = int(self.config["num_queries"])

    def backbone(self, images: np.ndarray) -> list[np.ndarray]:
        images = np.ascontiguousarray(images, dtype=np.uint8)  # [V, H, W, 3]
        return self._run("backbone", {"images": images}, tracks=0)

    def decoder(self, feats: list[np.ndarray], model_to_img: np.ndarray, track_query: np.ndarray,
                track_ref: np.ndarray) -> DecoderOutput:
        assert len(feats) == len(self._feats), (len(feats), len(self._feats))
        feed = {name: np.ascontiguousarray(f, dtype=np.float32) for name, f in zip(self._feats, feats)}
        feed[self.manifest.projection_input] = np.ascontiguousarray(model_to_img, dtype=np.float32)  # [V, 4, 4]
        feed["track_query"] = _rows(track_query, self._channels)  # [T, C]
        feed["track_ref"] = _rows(track_ref, 3)  # [T, 3]
        return DecoderOutput(*self._run("decoder", feed, tracks=len(feed["track_query"])))

    def lmm(self, query: np.ndarray, transform: np.ndarray) -> np.ndarray:
        query, transform = _rows(query, self._channels), _rows(transform, 9)  # [T, C], [T, 9]
        assert len(query) == len(transform), (query.shape, transform.shape)
        if len(query) == 0:
            return np.zeros((0, self._channels), np.float32)
        return self._run("lmm", {"query": query, "transform": transform}, tracks=len(query))[0]

    def track_embedding(self, query: np.ndarray) -> np.ndarray:
        query = _rows(query, self._channels)  # [T, C]
        if len(query) == 0:
            return np.zeros((0, self._channels), np.float32)
        return self._run("track_embedding", {"query": query}, tracks=len(query))[0]

    def _run(self, graph: str, feed: dict, tracks: int) -> list[np.ndarray]:
        """All outputs of one graph, in the manifest's order, each checked against the manifest."""
        spec = self.manifest.graphs[graph]
        path = self.manifest.root / spec.file
        try:
            outputs = self._sessions[graph].run([t.name for t in spec.outputs], feed)
        except ORT_ERRORS as e:
            raise InputError(path, "run", f"onnxruntime failed at T={tracks}: {first_line(e)}") from None
        sizes = {TRACK_AXIS: tracks, ROWS_AXIS: self._queries + tracks}
        for t, out in zip(spec.outputs, outputs):
            expected = tuple(sizes.get(d, d) for d in t.shape)
            if out.shape != expected:
                if ROWS_AXIS in t.shape and out.shape[1:] == expected[1:] and out.ndim == len(expected):
                    raise InputError(self.manifest.root / MANIFEST_FILE, "config.num_queries",
                                     f"{self._queries}, but {spec.file} returns {out.shape[0]} rows for {tracks} "
                                     f"tracks: it has {out.shape[0] - tracks} detection queries")
                raise InputError(path, f"outputs.{t.name}.shape",
                                 f"the graph returned {list(out.shape)} at T={tracks}, {MANIFEST_FILE} says "
                                 f"{list(t.shape)}")
            # min and max carry a NaN through; together they find any NaN or infinity in two fast passes
            if out.size and not (np.isfinite(out.min()) and np.isfinite(out.max())):
                raise InputError(path, f"outputs.{t.name}", f"holds NaN or infinity (at T={tracks})")
        return outputs


def _rows(a: np.ndarray, width: int) -> np.ndarray:
    """float32 C-contiguous [T, width]; an empty input of any shape becomes [0, width]."""
    a = np.asarray(a, dtype=np.float32)
    if a.size == 0:
        return np.zeros((0, width), np.float32)
    return np.ascontiguousarray(a)
