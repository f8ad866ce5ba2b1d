"""The training-only dense auxiliary head of a `startrack train --aux-weight > 0` checkpoint, alone in a small
startrack.aux-head/1 file (a few hundred KB): kept beside a shipped model, it lets a later run continue the
backbone with its head (`startrack train --init MODEL.pt --init-aux-head HEAD.pt`) instead of a fresh one:

    python scripts/aux_head.py RUN.pt HEAD.pt [--note TEXT]
"""

from __future__ import annotations

from pathlib import Path

import click

from runtime.cli.options import PATH, user_errors
from runtime.core.atomic_io import check_output


@click.command()
@click.argument("src", type=PATH)
@click.argument("dst", type=PATH)
@click.option("--note", default="", help="A line on what the head belongs to, kept in the file's meta.")
@user_errors
def main(src: str, dst: str, note: str):
    check_output(dst, "DST", inputs=[("SRC", src)])
    from startrack_model.aux_head import read_aux_head, save_aux_head

    state, cfg, meta = read_aux_head(src)
    save_aux_head(dst, state, cfg, meta={"created_by": "scripts/aux_head.py", "from": Path(src).name,
                                         "step": meta.get("step"), "note": note})
    click.echo(f"wrote {dst}: the auxiliary head of {src} (step {meta.get('step')})", err=True)


if __name__ == "__main__":
    main()
