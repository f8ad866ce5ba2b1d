"""`startrack render`: a tracking result as a video, the six cameras with 3D wireframes beside a bird's-eye view."""

from __future__ import annotations

import re

import click

from runtime.cli.options import PATH, user_errors
from runtime.core.atomic_io import check_output
from runtime.core.errors import InputError
from runtime.core.progress import progressbar
from runtime.evaluation.submission import read_submission
from runtime.render.video import render_video
from runtime.scenes.reader import read_scene

_RANGE = re.compile(r"^\s*(-?\d+)?\s*:\s*(-?\d+)?\s*$")


def parse_frame_range(text: str | None, count: int) -> range:
    """`A:B` as a Python slice over the scene's frame indices (either end may be left out) -> a non-empty range."""
    if text is None:
        return range(count)
    m = _RANGE.match(text)
    if m is None:
        raise InputError("<command line>", "--frames", f"expected A:B (frame indices, as a Python slice), got {text!r}")
    start, stop = (None if g is None else int(g) for g in m.groups())
    picked = range(count)[slice(start, stop)]
    if not picked:
        raise InputError("<command line>", "--frames", f"{text!r} selects no frame of the scene's {count}")
    return picked


@click.command("render")
@click.option("--scene", "scene_dir", required=True, type=PATH, help="Scene directory (startrack.scene/1).")
@click.option("--tracks", required=True, type=PATH,
              help="nuScenes tracking submission JSON holding every frame of the scene.")
@click.option("--out", required=True, type=PATH, help="Video to write (.mp4, codec mp4v).")
@click.option("--fps", type=float, default=2.0, show_default=True, help="Video frames per second (keyframes are 2 Hz).")
@click.option("--gt/--no-gt", default=True, show_default=True,
              help="Draw the scene's ground truth (annotations.json, if any) in grey in the bird's-eye view.")
@click.option("--frames", "frame_range", default=None, metavar="A:B",
              help="Render only frames A..B-1 (Python slice over frame indices, e.g. 0:10, 5:, -4:).")
@click.option("--width", type=int, default=1600, show_default=True, help="Approximate video width in pixels.")
@user_errors
def render(scene_dir: str, tracks: str, out: str, fps: float, gt: bool, frame_range: str | None, width: int):
    """Draw each frame's tracks into the six camera images and a bird's-eye view 110 m across around the ego."""
    if not 0 < fps <= 120:
        raise InputError("<command line>", "--fps", f"must be in (0, 120], got {fps:g}")
    if not 320 <= width <= 7680:
        raise InputError("<command line>", "--width", f"must be in [320, 7680], got {width}")
    out_path = check_output(out, "--out", inputs=[("--scene", scene_dir), ("--tracks", tracks)])
    if out_path.suffix.lower() != ".mp4":
        raise InputError(out, "--out", "expected a file name ending in .mp4")
    # Every image is decoded up front so a corrupt one is refused before the progress bar starts printing.
    scene = read_scene(scene_dir)
    frames = parse_frame_range(frame_range, len(scene.frames))
    results = read_submission(tracks)["results"]
    for frame in scene.frames:  # a submission covers every frame; other scenes' frames may ride along
        if frame.token not in results:
            raise InputError(tracks, f"results.{frame.token}",
                             f"frame missing: the file has no entry for frame {frame.token!r} of scene {scene.name!r}")
    try:
        with progressbar(length=len(frames), label="render") as bar:
            layout = render_video(scene, results, out_path, fps=fps, gt=gt, frames=frames, width=width,
                                  on_frame=lambda: bar.update(1))
    except OSError as e:
        raise InputError(out, "--out", f"cannot write: {e.strerror or e}") from None
    click.echo(f"wrote {len(frames)} frames ({layout.width}x{layout.height}, {fps:g} fps) to {out}", err=True)
