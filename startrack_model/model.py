"""StarTrack: the whole model, plus the four graph modules (plain tensors in and out) that export/ and
the eager runtime call. Graph forward() docstrings list the outputs; their names are runtime.tracking.graphs'."""

from __future__ import annotations

import torch
from torch import nn

from startrack_model.backbone import ImageNormalizer, ResNet
from startrack_model.decoder import Decoder, DecoderLayers
from startrack_model.fpn import FPN
from startrack_model.lmm import LatentMotionModel
from startrack_model.queries import QueryGenerator
from startrack_model.track_embedding import TrackEmbedding


class StarTrack(nn.Module):
    """Backbone + FPN, decoder over detection and track queries, latent motion model, track embedding.

    `config` (a runtime.tracking.model_config.ModelConfig) is attached by the builder for checkpoints and manifests."""

    def __init__(self, *, normalizer: ImageNormalizer, backbone: ResNet, fpn: FPN, fpn_start_stage: int,
                 queries: QueryGenerator, decoder: Decoder, lmm: LatentMotionModel, track_embedding: TrackEmbedding):
        super().__init__()
        self.normalizer = normalizer
        self.backbone = backbone
        self.fpn = fpn
        self.fpn_start_stage = fpn_start_stage
        self.queries = queries
        self.decoder = decoder
        self.lmm = lmm
        self.track_embedding = track_embedding
        self.config = None

    def extract_features(self, images: torch.Tensor) -> list[torch.Tensor]:
        """images uint8 [V, H, W, 3] RGB -> L features [V, C, H_l, W_l], finest first."""
        stages = self.backbone(self.normalizer(images))
        return self.fpn(stages[self.fpn_start_stage - 1:])

    def decode(self, feats: list[torch.Tensor], ego_to_img: torch.Tensor, track_query: torch.Tensor,
               track_ref: torch.Tensor, denoising_ref: torch.Tensor | None = None,
               attn_mask: torch.Tensor | None = None) -> DecoderLayers:
        """Every layer's outputs (for training); rows [0, Q) detections, [Q, Q + T) tracks in input order, then
        the training-only denoising queries at denoising_ref [G*M, 3] (startrack_model.denoising): zero content,
        positions from the track position encoder, kept apart by attn_mask."""
        content, pos, ref = self.queries(track_query, track_ref)
        if denoising_ref is not None:
            content = torch.cat([content, content.new_zeros(len(denoising_ref), content.shape[1])], dim=0)
            pos = torch.cat([pos, self.queries.track_position_encoder(denoising_ref)], dim=0)
            ref = torch.cat([ref, denoising_ref], dim=0)
        return self.decoder(content, pos, ref, feats, ego_to_img, attn_mask)

    def forward(self, images: torch.Tensor, ego_to_img: torch.Tensor, track_query: torch.Tensor,
                track_ref: torch.Tensor) -> DecoderLayers:
        """images uint8 [V, H, W, 3], ego_to_img [V, 4, 4], track_query [T, C], track_ref [T, 3] ->
        DecoderLayers: query [D, N, C], ref [D, N, 3], logits [D, N, K], boxes [D, N, 10]."""
        return self.decode(self.extract_features(images), ego_to_img, track_query, track_ref)

    def move_tracks(self, query: torch.Tensor, object_transform: torch.Tensor,
                    ego_transform: torch.Tensor) -> torch.Tensor:
        """Latent update of paper Eq. 4: the one LMM applied for object motion, then for ego motion. [T, C]."""
        return self.lmm(self.lmm(query, object_transform), ego_transform)

    def graph_modules(self) -> dict[str, nn.Module]:
        """The four graphs keyed by runtime.tracking.graphs.GRAPH_NAMES; they share this model's parameters."""
        return {"backbone": BackboneGraph(self), "decoder": DecoderGraph(self), "lmm": LmmGraph(self),
                "track_embedding": TrackEmbeddingGraph(self)}


class BackboneGraph(nn.Module):
    def __init__(self, model: StarTrack):
        super().__init__()
        self.normalizer = model.normalizer
        self.backbone = model.backbone
        self.fpn = model.fpn
        self.fpn_start_stage = model.fpn_start_stage

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """images uint8 [V, H, W, 3] RGB -> feat0 .. feat{L-1}, each float32 [V, C, H_l, W_l]."""
        stages = self.backbone(self.normalizer(images))
        return tuple(self.fpn(stages[self.fpn_start_stage - 1:]))


class DecoderGraph(nn.Module):
    def __init__(self, model: StarTrack):
        super().__init__()
        self.queries = model.queries
        self.decoder = model.decoder
        self.num_levels = len(model.fpn.fpn_convs) + len(model.fpn.extra_convs)

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """inputs: feat0 .. feat{L-1} [V, C, H_l, W_l], ego_to_img [V, 4, 4], track_query [T, C], track_ref [T, 3].

        Outputs (final layer): query [N, C], ref [N, 3], logits [N, K], boxes [N, 10], N = Q + T.
        Varargs because L depends on the config; for torch.export the specs of all inputs therefore sit in one
        tuple: dynamic_shapes=((None,) * L + (None, {0: T}, {0: T}),). T = 0 works in eager and in onnxruntime."""
        assert len(inputs) == self.num_levels + 3
        feats = list(inputs[:self.num_levels])
        ego_to_img, track_query, track_ref = inputs[self.num_levels:]
        content, pos, ref = self.queries(track_query, track_ref)
        return self.decoder.forward_final(content, pos, ref, feats, ego_to_img)


class LmmGraph(nn.Module):
    def __init__(self, model: StarTrack):
        super().__init__()
        self.lmm = model.lmm

    def forward(self, query: torch.Tensor, transform: torch.Tensor) -> torch.Tensor:
        """query [T, C], transform [T, 9] -> moved_query [T, C]."""
        return self.lmm(query, transform)


class TrackEmbeddingGraph(nn.Module):
    def __init__(self, model: StarTrack):
        super().__init__()
        self.track_embedding = model.track_embedding

    def forward(self, query: torch.Tensor) -> torch.Tensor:
        """query [T, C] -> embedded_query [T, C]."""
        return self.track_embedding(query)
