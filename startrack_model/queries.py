"""Decoder queries: Q learned detection queries followed by the T track queries carried from the last frame."""

from __future__ import annotations

import torch
from torch import nn

from startrack_model.positional import RefPositionEncoder


class QueryGenerator(nn.Module):
    """Detection queries: nn.Embedding(Q, 2C) split into positional and content halves (DETR3D order),
    reference = sigmoid(Linear(pos)). Track queries bring content and ref; their pos is MLP(inverse_sigmoid(ref))."""

    def __init__(self, *, num_queries: int, embed_dims: int):
        super().__init__()
        self.embed_dims = embed_dims
        self.query_embedding = nn.Embedding(num_queries, 2 * embed_dims)
        self.reference_points = nn.Linear(embed_dims, 3)
        self.track_position_encoder = RefPositionEncoder(embed_dims=embed_dims)
        nn.init.xavier_uniform_(self.reference_points.weight)
        nn.init.zeros_(self.reference_points.bias)

    def forward(self, track_query: torch.Tensor, track_ref: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """track_query [T, C], track_ref [T, 3] -> content [N, C], pos [N, C], ref [N, 3]; detections first."""
        det = self.query_embedding.weight  # [Q, 2C]
        det_pos, det_content = det[:, :self.embed_dims], det[:, self.embed_dims:]
        det_ref = torch.sigmoid(self.reference_points(det_pos))  # [Q, 3]
        content = torch.cat([det_content, track_query], dim=0)  # [N, C]
        pos = torch.cat([det_pos, self.track_position_encoder(track_ref)], dim=0)  # [N, C]
        ref = torch.cat([det_ref, track_ref], dim=0)  # [N, 3]
        return content, pos, ref
