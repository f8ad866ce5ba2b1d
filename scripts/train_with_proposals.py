"""An experiment, not a shipped path (it lost; docs/experiments.md, "Query initialisation from heatmap proposals"):
stage 3 (3-frame clips, backbone + FPN fixed, features from the cache) with K queries a frame initialised from the
training-only auxiliary heatmap, placed after the learned detection queries and matched like them.

    python scripts/train_with_proposals.py --data runs/tiny/train --init runs/tiny/stage2_lmm.pt \
        --aux-from runs/tiny/stage1b.pt --feature-cache runs/tiny/feature_cache --out prop_s0.pt --seed 0

The proposals are startrack_model.aux_head.heatmap_proposals of the aux head saved in --aux-from's training state
(the run that trained the frozen backbone): zero content and a position from the track position encoder, the form
denoising trains. Score the result with scripts/score_checkpoints.py --proposals K/0 --aux-from (the same K and
head). The stage-3 recipe is train_tiny.sh's: 300 steps at lr 1e-4, a model-only copy at the end."""

from __future__ import annotations

import sys

import click
import torch

import startrack_model.train as training
from startrack_model.aux_head import heatmap_proposals, load_aux_head


class ProposalClipLoss(training.ClipLoss):
    """ClipLoss whose decoder rows are [Q learned, K proposals, tracks]: num_queries covers both kinds, so the
    matcher, the losses and the choice of next-frame tracks treat a proposal row as a detection row."""

    proposals = 0  # set by main()
    proposal_head = None

    def __init__(self, model, **kw):
        super().__init__(model, **kw)
        k, head, cfg = self.proposals, self.proposal_head, model.config
        self.num_queries = cfg.num_queries + k
        decode = model.decode

        def decode_with_proposals(feats, ego_to_img, track_query, track_ref, denoising_ref=None, attn_mask=None):
            with torch.no_grad(), torch.autocast(feats[0].device.type, enabled=False):
                heads = head(feats[0].float())
            ref, _ = heatmap_proposals(*heads, ego_to_img.cpu().numpy(), image_hw=(cfg.image_height, cfg.image_width),
                                       pc_range=cfg.pc_range, k=k, min_score=0.0)
            query = torch.cat([track_query.new_zeros(k, track_query.shape[1]), track_query])
            return decode(feats, ego_to_img, query, torch.cat([torch.from_numpy(ref).to(track_ref), track_ref]),
                          denoising_ref, attn_mask)

        model.decode = decode_with_proposals  # an instance attribute: the saved weights are the plain model's


@click.command()
@click.option("--data", required=True)
@click.option("--init", "init_ckpt", required=True, help="The stage-2 checkpoint (LMM pretrained).")
@click.option("--aux-from", required=True, help="Training checkpoint whose auxiliary head makes the proposals.")
@click.option("--feature-cache", required=True)
@click.option("--out", required=True)
@click.option("--proposals", default=30, show_default=True)
@click.option("--steps", default=300, show_default=True)
@click.option("--lr", default=1e-4, show_default=True)
@click.option("--seed", default=0, show_default=True)
@click.option("--threads", default=2, show_default=True)
def main(data, init_ckpt, aux_from, feature_cache, out, proposals, steps, lr, seed, threads):
    torch.set_num_threads(threads)
    head = load_aux_head(aux_from)
    for p in head.parameters():
        p.requires_grad_(False)
    ProposalClipLoss.proposals, ProposalClipLoss.proposal_head = proposals, head
    training.ClipLoss = ProposalClipLoss  # train() builds its loss module by this name
    training.train(data=data, out=out, init=init_ckpt,
                   options=training.TrainOptions(steps=steps, lr=lr, seed=seed, freeze=("backbone",),
                                                 snapshot_every=steps, save_every=100, feature_cache=feature_cache))


if __name__ == "__main__":
    sys.exit(main())
