"""runtime.tracking.graphs.Graphs over the verified graphs of a manifest, whatever backend runs them: the feeds,
and the checks of every run's outputs (shape, NaN and infinity) that every backend shares."""

from __future__ import annotations

import numpy as np

from runtime.artifacts.contract import ROWS_AXIS, TRACK_AXIS
from runtime.artifacts.formats import MANIFEST_FILE
from runtime.artifacts.manifest import Manifest
from runtime.core.errors import InputError
from runtime.tracking.graphs import DecoderOutput, feature_names


class CheckedGraphs:
    """The four graphs of a verified manifest, whose `sessions` a backend made; subclasses say how one graph
    runs (`_infer`), which exceptions a failed run raises (`errors`) and how to put one in a line (`message`).

    lmm and track_embedding act on each track row alone, so at T = 0 the answer is an empty [0, C] array
    and no graph is run (the tracker skips them at T = 0 anyway). The decoder runs at T = 0 as exported.
    Every run is checked: a backend error, an output of another shape than the manifest says (N = Q + T
    rows with Q the config's num_queries), or a NaN or infinity is a one-line InputError naming the graph."""

    backend = ""  # named in the message of a failed run
    errors: tuple = ()

    def __init__(self, manifest: Manifest):
        self.manifest = manifest
        self.config = manifest.config
        self.thresholds = manifest.thresholds
        self._feats = feature_names(int(self.config["fpn_levels"]))
        self._channels = int(self.config["embed_dims"])
        self._queries = int(self.config["num_queries"])

    @property
    def precision(self) -> dict:
        """graph name -> the precision it computes in; here the manifest's ("fp32" | "int8")."""
        return self.manifest.precision

    @property
    def variant(self) -> str:
        """What parity compares these graphs as (export.parity.VARIANTS); here the manifest's variant."""
        return self.manifest.variant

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

    def _infer(self, graph: str, feed: dict) -> list[np.ndarray]:
        """The graph's outputs for feed (input name -> array), in the manifest's order."""
        raise NotImplementedError

    @staticmethod
    def message(e: Exception) -> str:
        """One line of at most 300 characters saying what went wrong in a failed run."""
        raise NotImplementedError

    def _run(self, graph: str, feed: dict, tracks: int) -> list[np.ndarray]:
        """All outputs of one graph, in the manifest's order, each checked against the manifest."""
        path = self.manifest.root / self.manifest.graphs[graph].file
        try:
            outputs = self._infer(graph, feed)
        except self.errors as e:
            raise InputError(path, "run", f"{self.backend} failed at T={tracks}: {self.message(e)}") from None
        self._check_outputs(graph, outputs, tracks)
        return outputs

    def _check_outputs(self, graph: str, outputs: list[np.ndarray], tracks: int) -> None:
        """Each output's shape is the manifest's with T = tracks and N = Q + T, and it holds no NaN or infinity."""
        spec = self.manifest.graphs[graph]
        path = self.manifest.root / spec.file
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


def _rows(a: np.ndarray, width: int) -> np.ndarray:
    """float32 C-contiguous [T, width]; an empty input of any shape becomes [0, width]."""
    a = np.asarray(a, dtype=np.float32)
    if a.size == 0:
        return np.zeros((0, width), np.float32)
    return np.ascontiguousarray(a)
