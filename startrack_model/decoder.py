"""The DETR3D/MUTR3D transformer decoder: self-attention, DETR3D cross-attention, FFN, each with add & LayerNorm,
and per-layer reference refinement through the layer's prediction heads."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn

from startrack_model.feature_embedding import FeaturePositionEmbedding
from startrack_model.feature_sampling import Detr3DCrossAttention
from startrack_model.heads import Mutr3DPredictionHeads, PredictionHeads


class MultiHeadSelfAttention(nn.Module):
    """q = k = content + pos, v = content (DETR). Explicit matmul/softmax rather than nn.MultiheadAttention,
    whose eval fast path takes a different kernel than the one the exported graph runs."""

    def __init__(self, *, embed_dims: int, num_heads: int, dropout: float = 0.1):
        super().__init__()
        assert embed_dims % num_heads == 0
        self.num_heads = num_heads
        self.head_dims = embed_dims // num_heads
        self.q_proj = nn.Linear(embed_dims, embed_dims)
        self.k_proj = nn.Linear(embed_dims, embed_dims)
        self.v_proj = nn.Linear(embed_dims, embed_dims)
        self.out_proj = nn.Linear(embed_dims, embed_dims)
        self.dropout = nn.Dropout(dropout)
        for lin in (self.q_proj, self.k_proj, self.v_proj, self.out_proj):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        return x.reshape(x.shape[0], self.num_heads, self.head_dims).transpose(0, 1)  # [h, N, d]

    def forward(self, query: torch.Tensor, pos: torch.Tensor, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        """query, pos [N, C] -> attended values [N, C] (before the residual add). attn_mask bool [N, N], True
        where row i may not attend to column j (training's denoising groups); the exported graph has none."""
        n = query.shape[0]
        qk = query + pos
        q = self._split(self.q_proj(qk)) * (1.0 / math.sqrt(self.head_dims))
        k = self._split(self.k_proj(qk))
        v = self._split(self.v_proj(query))
        scores = q @ k.transpose(1, 2)  # [h, N, N]
        if attn_mask is not None:
            scores = scores.masked_fill(attn_mask, float("-inf"))
        attn = torch.softmax(scores, dim=-1)  # [h, N, N]
        out = (attn @ v).transpose(0, 1).reshape(n, self.num_heads * self.head_dims)  # [N, C]
        return self.dropout(self.out_proj(out))


class DecoderLayers(NamedTuple):
    """Every layer's outputs, stacked on a leading D axis (training supervises all of them)."""

    query: torch.Tensor  # [D, N, C]
    ref: torch.Tensor  # [D, N, 3], refined reference points in [0, 1]
    logits: torch.Tensor  # [D, N, K]
    boxes: torch.Tensor  # [D, N, 10]


class DecoderLayer(nn.Module):
    """self_attn -> norm -> cross_attn -> norm -> ffn -> norm (post-norm, DETR3D's operation_order)."""

    def __init__(self, *, embed_dims: int, num_heads: int, ffn_dims: int, cross_attn: Detr3DCrossAttention,
                 dropout: float = 0.1):
        super().__init__()
        self.self_attn = MultiHeadSelfAttention(embed_dims=embed_dims, num_heads=num_heads, dropout=dropout)
        self.norm1 = nn.LayerNorm(embed_dims)
        self.cross_attn = cross_attn
        self.norm2 = nn.LayerNorm(embed_dims)
        self.ffn = nn.Sequential(nn.Linear(embed_dims, ffn_dims), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                 nn.Linear(ffn_dims, embed_dims), nn.Dropout(dropout))
        self.norm3 = nn.LayerNorm(embed_dims)

    def forward(self, query: torch.Tensor, pos: torch.Tensor, ref: torch.Tensor, feats: list[torch.Tensor],
                ego_to_img: torch.Tensor, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        """query, pos [N, C], ref [N, 3] -> query [N, C]."""
        query = self.norm1(query + self.self_attn(query, pos, attn_mask))
        query = self.norm2(query + self.cross_attn(query, pos, ref, feats, ego_to_img))
        return self.norm3(query + self.ffn(query))


class Decoder(nn.Module):
    """Runs the layers; after each, its heads refine the reference point, which is detached before the next
    layer (DETR3D with_box_refine: gradients reach each layer's delta, not the chain of earlier refs).

    MUTR3D options, both off by default: `feature_embedding` adds its position embedding to the features
    first; `bbox_size_fc` (Linear(C, 3), with Mutr3DPredictionHeads) gives every row its initial log size
    bbox_size_fc(pos), and each layer's size, boxes[:, 3:6], is the next layer's start: detection rows get
    MUTR3D's init exactly; track (and denoising) rows, whose last size the graph is not given, get the same
    function of their track position encoding. Like MUTR3D, only the carried size of layer 0 keeps its gradient."""

    def __init__(self, *, layers: list[DecoderLayer], heads: list[PredictionHeads | Mutr3DPredictionHeads],
                 bbox_size_fc: nn.Linear | None = None, feature_embedding: FeaturePositionEmbedding | None = None):
        super().__init__()
        assert len(layers) == len(heads) >= 1
        sized = bbox_size_fc is not None
        assert all(isinstance(h, Mutr3DPredictionHeads) == sized for h in heads), \
            "Mutr3DPredictionHeads need bbox_size_fc, PredictionHeads take none"
        self.layers = nn.ModuleList(layers)
        self.heads = nn.ModuleList(heads)
        # None stays a plain attribute, so the DETR3D decoder's state_dict keys are what they were.
        self.feature_embedding = feature_embedding
        self.bbox_size_fc = bbox_size_fc

    def _start(self, pos: torch.Tensor,
               feats: list[torch.Tensor]) -> tuple[torch.Tensor | None, list[torch.Tensor]]:
        """pos [N, C] -> the initial log size [N, 3] (None without bbox_size_fc) and the features the layers
        sample, L x [V, C, H_l, W_l]."""
        size = None if self.bbox_size_fc is None else self.bbox_size_fc(pos)
        if self.feature_embedding is not None:
            feats = self.feature_embedding(feats)
        return size, feats

    @staticmethod
    def _regress(heads: nn.Module, query: torch.Tensor, ref: torch.Tensor,
                 size: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        return heads.regress(query, ref) if size is None else heads.regress(query, ref, size)

    @staticmethod
    def _next_size(boxes: torch.Tensor, layer: int) -> torch.Tensor:
        """The log size [N, 3] the next layer starts from: this layer's, detached after layer 0 (MUTR3D's)."""
        size = boxes[:, 3:6]  # [N, 3]
        return size if layer == 0 else size.detach()

    def forward(self, query: torch.Tensor, pos: torch.Tensor, ref: torch.Tensor, feats: list[torch.Tensor],
                ego_to_img: torch.Tensor, attn_mask: torch.Tensor | None = None) -> DecoderLayers:
        """query, pos [N, C], ref [N, 3] (initial), feats L x [V, C, H_l, W_l], ego_to_img [V, 4, 4];
        attn_mask as MultiHeadSelfAttention's (training only)."""
        size, feats = self._start(pos, feats)
        outs: list[tuple[torch.Tensor, ...]] = []
        for i, (layer, heads) in enumerate(zip(self.layers, self.heads)):
            query = layer(query, pos, ref, feats, ego_to_img, attn_mask)
            new_ref, boxes = self._regress(heads, query, ref, size)
            outs.append((query, new_ref, heads.classify(query), boxes))
            ref = new_ref.detach()
            size = None if size is None else self._next_size(boxes, i)
        return DecoderLayers(*(torch.stack(x, dim=0) for x in zip(*outs)))

    def forward_final(self, query: torch.Tensor, pos: torch.Tensor, ref: torch.Tensor, feats: list[torch.Tensor],
                      ego_to_img: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """As forward, but classifies only after the last layer (the inference graph): query [N, C],
        ref [N, 3], logits [N, K], boxes [N, 10]."""
        size, feats = self._start(pos, feats)
        for i, (layer, heads) in enumerate(zip(self.layers[:-1], self.heads[:-1])):
            query = layer(query, pos, ref, feats, ego_to_img)
            ref, boxes = self._regress(heads, query, ref, size)
            size = None if size is None else self._next_size(boxes, i)
        query = self.layers[-1](query, pos, ref, feats, ego_to_img)
        ref, boxes = self._regress(self.heads[-1], query, ref, size)
        return query, ref, self.heads[-1].classify(query), boxes
