"""`startrack synth`: write N seeded synthetic scenes (six cameras, ground truth), the same bytes for a seed."""

from __future__ import annotations

import click

from runtime.cli.options import PATH, user_errors
from runtime.core.atomic_io import check_output
from runtime.core.errors import InputError
from runtime.core.progress import progressbar
from runtime.scenes.scene import SCENE_FORMAT

MIN_WIDTH, MIN_HEIGHT = 64, 36
MAX_SIDE = 4096


@click.command("synth")
@click.option("--out", "out_dir", required=True, type=PATH,
              help="Folder to write scenes into (OUT/<name>/; an existing scene of that name needs --force).")
@click.option("--scenes", default=1, show_default=True, type=int, help="Number of scenes N.")
@click.option("--frames", default=40, show_default=True, type=int, help="Keyframes per scene (0.5 s apart).")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed; scene i is named synth-s<seed>-<i>.")
@click.option("--width", default=800, show_default=True, type=int, help="Image width in pixels.")
@click.option("--height", default=450, show_default=True, type=int, help="Image height in pixels.")
@click.option("--force", is_flag=True, help="Replace scene directories of the same names that synth wrote earlier.")
@user_errors
def synth(out_dir: str, scenes: int, frames: int, seed: int, width: int, height: int, force: bool):
    """Write N synthetic driving scenes to OUT/<name>/ (scene.json, annotations.json, JPEG images)."""
    checks = [("--scenes", scenes >= 1, f"must be >= 1, got {scenes}"),
              ("--frames", frames >= 1, f"must be >= 1, got {frames}"),
              ("--seed", seed >= 0, f"must be >= 0, got {seed}"),
              ("--width", MIN_WIDTH <= width <= MAX_SIDE, f"must be in [{MIN_WIDTH}, {MAX_SIDE}], got {width}"),
              ("--height", MIN_HEIGHT <= height <= MAX_SIDE, f"must be in [{MIN_HEIGHT}, {MAX_SIDE}], got {height}")]
    for field, ok, problem in checks:
        if not ok:
            raise InputError("<command line>", field, problem)
    out = check_output(out_dir, "--out", kind="folder")
    from runtime.scenes.synth import scene_name, write_scene

    for i in range(scenes):  # all refused before the first is rendered
        check_output(out / scene_name(seed, i), "--out", kind="dir", own=("scene.json", SCENE_FORMAT), force=force,
                     strict=True)
    written = []
    with progressbar(length=scenes * frames, label="synth") as bar:
        for i in range(scenes):
            written.append(write_scene(out, seed, i, frames, width, height, on_frame=lambda: bar.update(1)))
    noun = "scene" if len(written) == 1 else "scenes"
    click.echo(f"wrote {len(written)} {noun} to {out}: {', '.join(p.name for p in written)}")
