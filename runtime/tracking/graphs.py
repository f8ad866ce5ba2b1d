"""The narrow interface through which the tracker calls the four graphs; numpy in, numpy out.

Three implementations exist: the eager torch one (startrack_model.eager_graphs.EagerGraphs), the onnxruntime
one (runtime.artifacts.ort_graphs.OrtGraphs) and the OpenVINO one (runtime.artifacts.ov_graphs.OvGraphs). The
names below are also the ONNX input/output names.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

# ONNX input and output names of each graph; feat{i} for i in range(L).
BACKBONE_INPUTS = ("images",)  # uint8 [V, H, W, 3] RGB; cast and normalisation happen inside the graph


def feature_names(levels: int) -> tuple[str, ...]:
    return tuple(f"feat{i}" for i in range(levels))  # each float32 [V, C, H_l, W_l]


DECODER_EXTRA_INPUTS = ("model_to_img", "track_query", "track_ref")  # [V, 4, 4], [T, C], [T, 3]
DECODER_OUTPUTS = ("query", "ref", "logits", "boxes")  # [N, C], [N, 3], [N, K], [N, 10], N = Q + T
LMM_INPUTS = ("query", "transform")  # [T, C], [T, 9] = 6D rotation (first two columns of R) + translation
LMM_OUTPUTS = ("moved_query",)  # [T, C]
TRACK_EMBEDDING_INPUTS = ("query",)  # [T, C]
TRACK_EMBEDDING_OUTPUTS = ("embedded_query",)  # [T, C]
GRAPH_NAMES = ("backbone", "decoder", "lmm", "track_embedding")


@dataclass(frozen=True)
class DecoderOutput:
    """Final-layer decoder outputs. Rows [0, Q) are detection queries, rows [Q, Q + T) the tracks in input order."""

    query: np.ndarray  # [N, C] float32, the latent query carried to the next frame
    ref: np.ndarray  # [N, 3] float32, refined reference point, normalised to [0, 1] over pc_range
    logits: np.ndarray  # [N, K] float32, class logits (sigmoid gives scores)
    # [N, 10] float32, [cx, cy, cz (metres), log w, log l, log h, sin, cos, vx, vy (m/s)] in the model frame
    boxes: np.ndarray


class Graphs(Protocol):
    """The four graphs. `config` is the model config as a plain dict (runtime.tracking.model_config.ModelConfig)."""

    config: dict

    def backbone(self, images: np.ndarray) -> list[np.ndarray]:
        """images uint8 [V, H, W, 3] RGB at the config's input size -> L features, each float32 [V, C, H_l, W_l]."""

    def decoder(self, feats: list[np.ndarray], model_to_img: np.ndarray, track_query: np.ndarray,
                track_ref: np.ndarray) -> DecoderOutput:
        """model_to_img float32 [V, 4, 4] (resized intrinsics @ inv(cam_to_ego) @ model_to_ego), track_query [T, C],
        track_ref [T, 3]."""

    def lmm(self, query: np.ndarray, transform: np.ndarray) -> np.ndarray:
        """query float32 [T, C], transform float32 [T, 9] -> moved query [T, C]. One rigid motion per track."""

    def track_embedding(self, query: np.ndarray) -> np.ndarray:
        """query float32 [T, C] -> t + FFN([t, e]) [T, C]."""
