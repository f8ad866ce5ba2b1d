"""`startrack train`: train on 3-frame clips of annotated scenes, or (--pretrain-lmm) fit the LMM of a trained
checkpoint to the latent queries of its own tracker. Multi-GPU: `torchrun --nproc_per_node G -m runtime train ...`."""

from __future__ import annotations

import click

from runtime.cli.options import PATH, check_score_options, decode_option, user_errors
from runtime.core.atomic_io import check_output
from runtime.core.errors import InputError
from runtime.tracking.model_config import preset

FREEZE_CHOICES = ("backbone", "lmm", "track_embedding")  # startrack_model.train.FREEZE_GROUPS, without torch


@click.command("train")
@click.option("--data", required=True, type=PATH, help="A scene directory, or a folder of them (each with annotations.json).")
@click.option("--config", "config_name", default=None,
              help="Model preset (tiny, detr3d_r101 or mutr3d_r101) to train from scratch; default tiny, or that of "
                   "--init.")
@click.option("--init", "init_ckpt", default=None, type=PATH, help="Start from this checkpoint's weights, not a fresh model.")
@click.option("--init-aux-head", default=None, type=PATH,
              help="Start the dense auxiliary head from this file (a head file such as "
                   "artifacts/tiny.aux_head.pt, or a training checkpoint of a run with one), not a fresh one; "
                   "needs --aux-weight > 0.")
@click.option("--out", required=True, type=PATH, help="Checkpoint to write (.pt).")
@click.option("--resume", is_flag=True,
              help="Continue the run saved in --out (its options; --steps may grow, --bf16 may change).")
@click.option("--steps", default=1000, show_default=True, type=int, help="Total optimiser steps (one clip each).")
@click.option("--lr", default=None, type=float, help="Peak learning rate [default: 2e-4; 1e-3 with --pretrain-lmm].")
@click.option("--clip-len", default=3, show_default=True, type=int, help="Consecutive frames per training clip.")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of weights, clip order and sampling.")
@click.option("--threads", default=None, type=int, help="torch CPU threads [default: torch's choice].")
@click.option("--bf16/--no-bf16", default=None,
              help="bfloat16 autocast [default: on where it is native (a CPU with AMX or AVX512-BF16, or a GPU "
                   "with bfloat16), off elsewhere, where it is emulated and several times slower; also on --resume].")
@click.option("--freeze", multiple=True, type=click.Choice(FREEZE_CHOICES),
              help="Keep a part fixed (repeatable): backbone (+FPN), lmm, track_embedding.")
@click.option("--save-every", default=200, show_default=True, type=int, help="Write --out every this many steps.")
@click.option("--aux-weight", default=0.0, show_default=True, type=float,
              help="Weight of the training-only dense auxiliary loss (heatmap, depth, offset of projected box "
                   "centres on the first FPN level); 0 turns it off. Never part of an exported graph.")
@click.option("--snapshot-every", default=0, show_default=True, type=int,
              help="Also write a model-only OUT_STEM.stepN.pt every this many steps (learning curves); 0 = never.")
@click.option("--dn-queries", default=0, show_default=True, type=int,
              help="Denoising queries a frame (DN-DETR: noised ground-truth centres in groups of one per object, "
                   "masked from the matching queries); 0 turns them off. Training only, never in a graph.")
@click.option("--track-drop", default=0.1, show_default=True, type=float,
              help="Probability that a track is left out of the next frame of a training clip (MOTR's track query "
                   "erasing), so the detection queries also learn objects that are already tracked; in [0, 1).")
@click.option("--feature-cache", default=None, type=PATH,
              help="Directory of a backbone feature cache, made on first use (needs --freeze backbone): each frame's "
                   "FPN features are computed once and read back by later steps and runs on the same backbone.")
@click.option("--birth", default=0.4, show_default=True, type=float,
              help="With --pretrain-lmm: birth score of the tracker that collects the pairs.")
@click.option("--keep", default=0.35, show_default=True, type=float,
              help="With --pretrain-lmm: keep score; a pair needs the track at or above it at t and t+1.")
@click.option("--batch", default=1, show_default=True, type=int,
              help="Clips a step: their backbone runs as one batch, their losses are averaged.")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default=None,
              help="Where to train [default: the GPU if torch sees one, else the CPU].")
@click.option("--time-budget", default=None, type=float,
              help="Seconds: end (saved, resumable) after the first step that ends past it.")
@decode_option
@click.option("--sampling", type=click.Choice(["uniform", "cbgs"]), default="uniform", show_default=True,
              help="Which clips the steps take: uniform (each clip once an epoch), or cbgs (class-balanced grouping "
                   "and sampling, as DETR3D and MUTR3D train on nuScenes: each class's clips drawn equally often, "
                   "so clips of rare classes more often than uniform).")
@click.option("--pretrain-lmm", is_flag=True,
              help="Instead of training: fit only the LMM of --init to its tracker's next-frame queries (paper IV-A).")
@user_errors
def train(data: str, config_name: str | None, init_ckpt: str | None, init_aux_head: str | None, out: str,
          resume: bool, steps: int,
          lr: float | None, clip_len: int, seed: int, threads: int | None, bf16: bool | None,
          freeze: tuple[str, ...],
          save_every: int, aux_weight: float, snapshot_every: int, dn_queries: int, track_drop: float,
          feature_cache: str | None, birth: float, keep: float, batch: int, device: str | None,
          time_budget: float | None, decode: str, sampling: str, pretrain_lmm: bool):
    """Train a STAR-Track checkpoint (MUTR3D clip training), or pretrain its latent motion model."""
    lr = lr if lr is not None else (1e-3 if pretrain_lmm else 2e-4)
    checks = [("--steps", steps >= 1, f"must be >= 1, got {steps}"),
              ("--lr", lr > 0, f"must be > 0, got {lr}"),
              ("--clip-len", clip_len >= 1, f"must be >= 1, got {clip_len}"),
              ("--seed", seed >= 0, f"must be >= 0, got {seed}"),
              ("--threads", threads is None or threads >= 1, f"must be >= 1, got {threads}"),
              ("--save-every", save_every >= 1, f"must be >= 1, got {save_every}"),
              ("--aux-weight", aux_weight >= 0, f"must be >= 0, got {aux_weight}"),
              ("--snapshot-every", snapshot_every >= 0, f"must be >= 0, got {snapshot_every}"),
              ("--dn-queries", dn_queries >= 0, f"must be >= 0, got {dn_queries}"),
              ("--track-drop", 0 <= track_drop < 1, f"must be in [0, 1), got {track_drop}"),
              ("--batch", batch >= 1, f"must be >= 1, got {batch}"),
              ("--time-budget", time_budget is None or time_budget > 0, f"must be > 0, got {time_budget}"),
              ("--init", not (resume and init_ckpt), "cannot be combined with --resume"),
              ("--init-aux-head", not (resume and init_aux_head), "cannot be combined with --resume"),
              ("--init-aux-head", not init_aux_head or aux_weight > 0, "needs --aux-weight > 0"),
              ("--pretrain-lmm", not pretrain_lmm or (init_ckpt and not resume),
               "needs --init (a trained checkpoint) and no --resume")]
    for field, ok, problem in checks:
        if not ok:
            raise InputError("<command line>", field, problem)
    check_score_options(birth=birth, keep=keep)
    # --resume continues its own --out on purpose: the one output allowed to be an input.
    check_output(out, "--out",
                 inputs=[("--data", data), ("--init", init_ckpt), ("--init-aux-head", init_aux_head)])
    cfg = preset(config_name) if config_name is not None else None
    from startrack_model.clip_dataset import load_training_scenes

    load_training_scenes(data)  # a bad --data fails here, before torch is imported
    import torch

    if threads is not None:
        torch.set_num_threads(threads)
    if pretrain_lmm:
        from runtime.tracking.thresholds import TrackerThresholds
        from startrack_model.lmm_pretrain import pretrain_lmm as run_pretrain

        before, after, pairs = run_pretrain(data=data, init=init_ckpt, out=out, steps=steps, lr=lr, seed=seed,
                                            thresholds=TrackerThresholds(birth=birth, keep=keep), decode=decode)
        click.echo(f"wrote {out}: LMM fitted on {pairs} pairs, MSE {before:.4g} -> {after:.4g}")
        return
    from startrack_model.train import TrainOptions
    from startrack_model.train import train as run_train

    if cfg is None and init_ckpt is None and not resume:
        cfg = preset("tiny")
    options = TrainOptions(steps=steps, lr=lr, clip_len=clip_len, seed=seed, bf16=bf16, save_every=save_every,
                           freeze=tuple(freeze), aux_weight=aux_weight, snapshot_every=snapshot_every,
                           dn_queries=dn_queries, p_drop=track_drop, feature_cache=feature_cache, batch=batch,
                           decode=decode, sampling=sampling)
    result = run_train(data=data, out=out, options=options, config=cfg, init=init_ckpt, resume=resume,
                       device=device, time_budget=time_budget, init_aux_head=init_aux_head)
    if result.losses:
        click.echo(f"wrote {out}: step {result.step}, last loss {result.losses[-1]:.4f}")
    else:
        click.echo(f"{out} is already at step {result.step}")
