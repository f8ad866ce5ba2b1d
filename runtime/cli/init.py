"""`startrack init`: write a freshly initialised checkpoint, deterministic for a seed."""

from __future__ import annotations

import click

from runtime.cli.options import PATH, user_errors
from runtime.core.atomic_io import check_output
from runtime.tracking.model_config import preset


@click.command("init")
@click.option("--config", "config_name", required=True, help="Model preset: tiny, detr3d_r101 or mutr3d_r101.")
@click.option("--out", "out_path", required=True, type=PATH, help="Checkpoint to write (.pt).")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of the initial weights.")
@user_errors
def init(config_name: str, out_path: str, seed: int):
    """Write a freshly initialised checkpoint for a model preset."""
    check_output(out_path, "--out")
    cfg = preset(config_name)  # before importing torch, so a typo fails fast
    import torch

    from runtime.core.regular_files import file_sha256
    from startrack_model.builder import build_model, count_parameters
    from startrack_model.checkpoint import save_checkpoint

    torch.manual_seed(seed)
    model = build_model(cfg)
    save_checkpoint(out_path, model, cfg, meta={"created_by": "startrack init", "seed": seed,
                                                "torch_version": str(torch.__version__)})
    click.echo(f"wrote {out_path}: config {cfg.name}, {count_parameters(model)} parameters, "
               f"sha256 {file_sha256(out_path)}")
