"""`startrack export`: checkpoint -> four ONNX graphs + manifest.json (torch and onnx are imported inside)."""

from __future__ import annotations

import logging
import sys
import warnings

import click

from runtime.commands import user_errors

DEFAULT_OPSET = 18  # export.onnx_export.DEFAULT_OPSET, repeated so `--help` needs no torch


@click.command("export")
@click.option("--ckpt", required=True, help="Checkpoint (.pt) written by `startrack init` or `startrack train`.")
@click.option("--out", required=True, help="Artifacts directory to write; replaced whole, so it must be new, "
                                           "empty, or an earlier export.")
@click.option("--opset", type=int, default=DEFAULT_OPSET, show_default=True,
              help="ONNX opset, 18 or newer (the dynamo exporter writes an invalid Split at 17).")
@user_errors
def export(ckpt: str, out: str, opset: int):
    """Export the four graphs (backbone, decoder, lmm, track_embedding), check each, write the manifest."""
    from export.artifacts import check_out_dir, export_model
    from export.onnx_export import ExportCheckError, check_opset
    from startrack_model.checkpoint import load_checkpoint

    check_opset(opset)
    check_out_dir(out)
    model, cfg, ckpt_sha = load_checkpoint(ckpt)
    logging.getLogger("torch.onnx").setLevel(logging.ERROR)  # "torchvision is not installed" and the like
    names = ("backbone", "decoder", "lmm", "track_embedding")
    with click.progressbar(length=len(names), label="exporting", file=sys.stderr,
                           item_show_func=lambda n: n) as bar, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter's deprecation chatter, not the user's concern
        try:
            manifest = export_model(model, cfg, ckpt_sha, out, opset, progress=lambda name: bar.update(1, name))
        except ExportCheckError as e:
            click.echo(f"error: export check failed: {e}", err=True)
            sys.exit(1)
    graphs = manifest["graphs"]
    click.echo(f"wrote {out}: {', '.join(g['file'] for g in graphs.values())}, manifest.json "
               f"(opset {manifest['opset']}, IR {manifest['ir_version']}, config {manifest['config']['name']})")
