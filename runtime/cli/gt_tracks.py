"""`startrack gt-tracks`: write the scenes' ground truth as a tracking submission (an oracle for `eval`)."""

from __future__ import annotations

import click

from runtime.cli.options import PATH, user_errors
from runtime.core.atomic_io import check_output
from runtime.evaluation.ground_truth import ground_truth_results
from runtime.evaluation.submission import write_submission
from runtime.scenes.scene_dirs import load_scenes


@click.command("gt-tracks")
@click.option("--scenes", "scenes", required=True, multiple=True, type=PATH,
              help="A scene directory, or a folder of scene directories. Repeat for more.")
@click.option("--out", required=True, type=PATH, help="Submission JSON to write.")
@click.option("--include-hidden", is_flag=True,
              help="Also write boxes with num_pts == 0, which the devkit drops from the ground truth.")
@user_errors
def gt_tracks(scenes: tuple, out: str, include_hidden: bool):
    """Write the annotations as a nuScenes tracking submission, scored 1.0: `startrack eval` on it checks the
    evaluation path itself (AMOTA 1.0 expected)."""
    check_output(out, "--out", inputs=[("--scenes", s) for s in scenes])
    results = ground_truth_results(load_scenes(list(scenes)), include_hidden=include_hidden)
    write_submission(out, results)
    click.echo(f"wrote {sum(len(b) for b in results.values())} boxes over {len(results)} frames to {out}", err=True)
