"""`startrack synth`: write N seeded synthetic scenes (six cameras, ground truth), the same bytes for a seed."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from runtime.commands import user_errors
from runtime.errors import InputError

MIN_WIDTH, MIN_HEIGHT = 64, 36
MAX_SIDE = 4096


@click.command("synth")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Folder to write scenes into.")
@click.option("--scenes", default=1, show_default=True, type=int, help="Number of scenes N.")
@click.option("--frames", default=40, show_default=True, type=int, help="Keyframes per scene (0.5 s apart).")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed; scene i is named synth-s<seed>-<i>.")
@click.option("--width", default=800, show_default=True, type=int, help="Image width in pixels.")
@click.option("--height", default=450, show_default=True, type=int, help="Image height in pixels.")
@user_errors
def synth(out_dir: str, scenes: int, frames: int, seed: int, width: int, height: int):
    """Write N synthetic driving scenes to OUT/<name>/ (scene.json, annotations.json, JPEG images)."""
    checks = [("--scenes", scenes >= 1, f"must be >= 1, got {scenes}"),
              ("--frames", frames >= 1, f"must be >= 1, got {frames}"),
              ("--seed", seed >= 0, f"must be >= 0, got {seed}"),
              ("--width", MIN_WIDTH <= width <= MAX_SIDE, f"must be in [{MIN_WIDTH}, {MAX_SIDE}], got {width}"),
              ("--height", MIN_HEIGHT <= height <= MAX_SIDE, f"must be in [{MIN_HEIGHT}, {MAX_SIDE}], got {height}")]
    for field, ok, problem in checks:
        if not ok:
            raise InputError("<command line>", field, problem)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(out, "--out", "exists and is not a directory")
    from runtime.synth import write_scene

    written = []
    with click.progressbar(length=scenes * frames, label="synth", file=sys.stderr) as bar:
        for i in range(scenes):
            written.append(write_scene(out, seed, i, frames, width, height, on_frame=lambda: bar.update(1)))
    click.echo(f"wrote {len(written)} scenes to {out}: {', '.join(p.name for p in written)}")
