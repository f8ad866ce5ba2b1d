"""Track embedding (paper Sec. III-D): one learned vector e marks track queries, t' = t + FFN([t, e])."""

from __future__ import annotations

import torch
from torch import nn


class TrackEmbedding(nn.Module):
    """The FFN's last layer starts at zero, so at initialisation t' == t: a tracker without the embedding
    is not disrupted, and training grows the term from there."""

    def __init__(self, *, embed_dims: int, ffn_dims: int):
        super().__init__()
        self.embedding = nn.Parameter(torch.randn(embed_dims))
        self.ffn = nn.Sequential(nn.Linear(2 * embed_dims, ffn_dims), nn.ReLU(inplace=True),
                                 nn.Linear(ffn_dims, embed_dims))
        nn.init.zeros_(self.ffn[-1].weight)
        nn.init.zeros_(self.ffn[-1].bias)

    def forward(self, query: torch.Tensor) -> torch.Tensor:
        """query [T, C] -> embedded query [T, C]."""
        e = self.embedding.unsqueeze(0).expand(query.shape[0], self.embedding.shape[0])  # [T, C]
        return query + self.ffn(torch.cat([query, e], dim=1))
