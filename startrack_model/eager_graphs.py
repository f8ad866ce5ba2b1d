"""The eager torch implementation of runtime.tracking.graphs.Graphs: numpy float32 in, eval-mode torch, numpy out."""

from __future__ import annotations

import numpy as np
import torch

from runtime.tracking.graphs import DecoderOutput
from startrack_model.model import StarTrack


class EagerGraphs:
    """Runs the same four graph modules that export/ exports, so the tracker loop can prove parity.
    Puts `model` in eval mode."""

    def __init__(self, model: StarTrack, device: str = "cpu"):
        assert model.config is not None, "build the model with startrack_model.builder.build_model"
        self.config = model.config.to_dict()
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self._graphs = model.graph_modules()

    def _tensor(self, x: np.ndarray, dtype=np.float32) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(x, dtype=dtype)).to(self.device)

    @staticmethod
    def _numpy(x: torch.Tensor) -> np.ndarray:
        return x.detach().to("cpu", torch.float32).numpy()

    @torch.no_grad()
    def backbone(self, images: np.ndarray) -> list[np.ndarray]:
        """images uint8 [V, H, W, 3] RGB -> L features float32 [V, C, H_l, W_l]."""
        assert images.dtype == np.uint8, images.dtype
        feats = self._graphs["backbone"](self._tensor(images, np.uint8))
        return [self._numpy(f) for f in feats]

    @torch.no_grad()
    def decoder(self, feats: list[np.ndarray], ego_to_img: np.ndarray, track_query: np.ndarray,
                track_ref: np.ndarray) -> DecoderOutput:
        """feats L x [V, C, H_l, W_l], ego_to_img [V, 4, 4], track_query [T, C], track_ref [T, 3]."""
        inputs = [self._tensor(f) for f in feats] + [self._tensor(ego_to_img), self._tensor(track_query),
                                                     self._tensor(track_ref)]
        query, ref, logits, boxes = (self._numpy(x) for x in self._graphs["decoder"](*inputs))
        return DecoderOutput(query=query, ref=ref, logits=logits, boxes=boxes)

    @torch.no_grad()
    def lmm(self, query: np.ndarray, transform: np.ndarray) -> np.ndarray:
        """query [T, C], transform [T, 9] -> moved query [T, C]."""
        return self._numpy(self._graphs["lmm"](self._tensor(query), self._tensor(transform)))

    @torch.no_grad()
    def track_embedding(self, query: np.ndarray) -> np.ndarray:
        """query [T, C] -> embedded query [T, C]."""
        return self._numpy(self._graphs["track_embedding"](self._tensor(query)))
