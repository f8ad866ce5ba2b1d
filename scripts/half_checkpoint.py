"""A startrack checkpoint to a model-only float16 copy of half the size, and back (float32), e.g. to carry a
trained model off a machine that lets only small files out (scripts/train_gpu.sh):

    python scripts/half_checkpoint.py pack RUN.pt MODEL.half.pt
    python scripts/half_checkpoint.py expand MODEL.half.pt MODEL.pt
"""

from __future__ import annotations

import click

from runtime.cli.options import PATH, user_errors
from runtime.core.atomic_io import check_output


@click.command()
@click.argument("mode", type=click.Choice(["pack", "expand"]))
@click.argument("src", type=PATH)
@click.argument("dst", type=PATH)
@user_errors
def main(mode: str, src: str, dst: str):
    check_output(dst, "DST", inputs=[("SRC", src)])
    from startrack_model.checkpoint import expand_half_checkpoint, save_half_checkpoint

    (save_half_checkpoint if mode == "pack" else expand_half_checkpoint)(src, dst)
    click.echo(f"wrote {dst}", err=True)


if __name__ == "__main__":
    main()
