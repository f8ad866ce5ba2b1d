"""`startrack import-checkpoint`: a published DETR3D or MUTR3D mmcv checkpoint -> a startrack checkpoint of the
detr3d_r101 / mutr3d_r101 preset (torch is imported inside)."""

from __future__ import annotations

import re

import click

from runtime.cli.options import PATH, user_errors
from runtime.core.atomic_io import check_output
from runtime.core.errors import InputError

KINDS = ("detr3d", "mutr3d")
MIN_SIDE, MAX_SIDE = 32, 8192  # pixels; the builder needs 32, and no camera is wider than 8192
_SIZE = re.compile(r"([0-9]+)x([0-9]+)")


def parse_image_size(text: str | None) -> tuple[int, int] | None:
    """'WxH' -> (W, H) pixels; None stays None (the preset's 1600x900)."""
    if text is None:
        return None
    m = _SIZE.fullmatch(text.strip())
    if not m:
        raise InputError("<command line>", "--image-size", f"expected WIDTHxHEIGHT in pixels such as 1600x900, "
                                                           f"got {text!r}")
    size = int(m[1]), int(m[2])
    if not all(MIN_SIDE <= s <= MAX_SIDE for s in size):
        raise InputError("<command line>", "--image-size", f"expected each side from {MIN_SIDE} to {MAX_SIDE} "
                                                           f"pixels, got {text}")
    return size


@click.command("import-checkpoint")
# Not a click.Choice: its "missing option" message lists the choices on lines of their own.
@click.option("--from", "kind", required=True, metavar="detr3d|mutr3d",
              help="The published model: detr3d (detr3d_res101_gridmask) or mutr3d (MUTR3D's ResNet-101 tracker).")
@click.argument("ckpt", metavar="CKPT", type=PATH)
@click.option("--out", "out_path", required=True, type=PATH, help="startrack checkpoint to write (.pt).")
@click.option("--image-size", default=None,
              help="WIDTHxHEIGHT of the camera images the model will see [default: 1600x900, nuScenes].")
@user_errors
def import_checkpoint(kind: str, ckpt: str, out_path: str, image_size: str | None):
    """Import the mmcv checkpoint CKPT (DETR3D's or MUTR3D's, read as tensors only) into a startrack checkpoint.
    Every tensor is copied or converted exactly, or refused by name; the report says what was dropped."""
    if kind not in KINDS:
        raise InputError("<command line>", "--from", f"expected {' or '.join(KINDS)}, got {kind!r}")
    size = parse_image_size(image_size)
    check_output(out_path, "--out", inputs=[("CKPT", ckpt)])
    import torch

    from startrack_model.checkpoint import save_checkpoint
    from startrack_model.import_published import PUBLISHED_CLASSES, import_published
    from startrack_model.mmcv_checkpoint import read_mmcv_checkpoint

    state, facts = read_mmcv_checkpoint(ckpt)
    model, cfg, report = import_published(kind, state, image_size=size, source=ckpt)  # names a file of the other kind
    if "classes" in facts and tuple(facts["classes"]) != PUBLISHED_CLASSES[kind]:
        raise InputError(ckpt, "meta.CLASSES", f"{facts['classes']} is not {kind}'s class order "
                                              f"{list(PUBLISHED_CLASSES[kind])}; its class rows would be mixed up")
    meta = {"created_by": "import-checkpoint", "source_kind": kind, "source_sha256": facts["sha256"],
            "torch_version": str(torch.__version__), "import": report.to_dict()}
    meta.update({f"source_{k}": facts[k] for k in ("mmcv_version", "config") if k in facts})
    click.echo(f"writing {out_path}", err=True)
    save_checkpoint(out_path, model, cfg, meta=meta)
    for line in report.lines():
        click.echo(line)
    if facts["legacy_dcn_keys"]:
        click.echo(f"renamed {facts['legacy_dcn_keys']} legacy DCN keys ...conv2_offset.* -> ...conv2.conv_offset.*")
    if facts["ignored"]:
        click.echo(f"ignored in {ckpt}: {', '.join(facts['ignored'])}")
    source = ", ".join([f"mmcv {facts['mmcv_version']}"] * ("mmcv_version" in facts)
                       + [f"config {facts['config']!r}"] * ("config" in facts))
    click.echo(f"wrote {out_path}: config {cfg.name} {cfg.image_width}x{cfg.image_height}, from {kind} sha256 "
               f"{facts['sha256']}" + (f" ({source})" if source else ""))
