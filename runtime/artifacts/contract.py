"""The graph contract that export writes and the reader checks: each graph's tensor names,
dtypes and shapes for a config, the dynamic axes, the lowest opset."""

from __future__ import annotations

from dataclasses import dataclass

from runtime.core.fields import printable
from runtime.tracking.graphs import (
    BACKBONE_INPUTS,
    DECODER_EXTRA_INPUTS,
    DECODER_OUTPUTS,
    LMM_INPUTS,
    LMM_OUTPUTS,
    TRACK_EMBEDDING_INPUTS,
    TRACK_EMBEDDING_OUTPUTS,
    feature_names,
)
from runtime.tracking.model_config import BOX_CODE_SIZE, ModelConfig

TRACK_AXIS = "T"  # number of tracks, dynamic in every graph that sees tracks
ROWS_AXIS = "N"  # decoder rows, N = Q + T
AXES = {TRACK_AXIS: "number of tracks", ROWS_AXIS: "decoder rows, Q detection queries then T tracks"}
MIN_OPSET = 18  # the dynamo exporter writes an invalid Split (num_outputs) at opset 17 without raising
MAX_FPN_LEVELS = 16  # the decoder's inputs are listed per level; far beyond any FPN


@dataclass(frozen=True)
class TensorSpec:
    name: str
    dtype: str  # numpy dtype name: "float32", "uint8"
    shape: tuple  # each dim an int (fixed) or a str (named dynamic axis)

    def to_dict(self) -> dict:
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape)}


@dataclass(frozen=True)
class GraphSpec:
    name: str
    file: str  # file name inside the artifacts directory
    sha256: str
    inputs: tuple  # (TensorSpec, ...) in graph order
    outputs: tuple
    precision: str = "fp32"  # one of PRECISIONS
    fp32_ops: tuple = ()  # op types an int8 graph keeps in fp32 (DeformConv), in file order

    def to_dict(self) -> dict:
        return {"file": self.file, "sha256": self.sha256, "inputs": [t.to_dict() for t in self.inputs],
                "outputs": [t.to_dict() for t in self.outputs], "precision": self.precision,
                "fp32_ops": list(self.fp32_ops)}


def graph_names_io(levels: int, projection: str = DECODER_EXTRA_INPUTS[0]) -> dict:
    """graph name -> (input names, output names), the contract of runtime.tracking.graphs; `projection` names
    the decoder's projection input (formats.PROJECTION_INPUT: ego_to_img before startrack.artifacts/6)."""
    feats = feature_names(levels)
    return {"backbone": (BACKBONE_INPUTS, feats),
            "decoder": (feats + (projection,) + DECODER_EXTRA_INPUTS[1:], DECODER_OUTPUTS),
            "lmm": (LMM_INPUTS, LMM_OUTPUTS),
            "track_embedding": (TRACK_EMBEDDING_INPUTS, TRACK_EMBEDDING_OUTPUTS)}


def expected_shapes(cfg: ModelConfig) -> dict:
    """(graph, tensor name) -> (dtype, shape) where the config decides; None in a shape: any fixed size
    (the feature map sizes follow from the backbone's strides and are checked backbone-vs-decoder instead)."""
    v, c, t, n = cfg.num_cams, cfg.embed_dims, TRACK_AXIS, ROWS_AXIS
    out = {("backbone", "images"): ("uint8", (v, cfg.image_height, cfg.image_width, 3))}
    for name in feature_names(cfg.fpn_levels):
        out[("backbone", name)] = ("float32", (v, c, None, None))
        out[("decoder", name)] = ("float32", (v, c, None, None))
    out.update({
        ("decoder", "ego_to_img"): ("float32", (v, 4, 4)),  # /1 to /5
        ("decoder", "model_to_img"): ("float32", (v, 4, 4)),
        ("decoder", "track_query"): ("float32", (t, c)),
        ("decoder", "track_ref"): ("float32", (t, 3)),
        ("decoder", "query"): ("float32", (n, c)),
        ("decoder", "ref"): ("float32", (n, 3)),
        ("decoder", "logits"): ("float32", (n, cfg.num_classes)),
        ("decoder", "boxes"): ("float32", (n, BOX_CODE_SIZE)),
        ("lmm", "query"): ("float32", (t, c)),
        ("lmm", "transform"): ("float32", (t, 9)),
        ("lmm", "moved_query"): ("float32", (t, c)),
        ("track_embedding", "query"): ("float32", (t, c)),
        ("track_embedding", "embedded_query"): ("float32", (t, c)),
    })
    return out


def shape_text(shape) -> str:
    """A shape for a one-line message: axis names come from the file, so they are escaped."""
    return "[" + ", ".join("*" if d is None else printable(str(d)) for d in shape) + "]"
