"""`startrack eval`: the official nuScenes tracking metrics (nuscenes-devkit) of a submission over our scenes."""

from __future__ import annotations

import time

import click

from runtime.cli.options import PATH, user_errors
from runtime.core.atomic_io import check_output
from runtime.evaluation.metrics import evaluate, format_metrics_table


@click.command("eval")
@click.option("--results", "results", required=True, multiple=True, type=PATH,
              help="nuScenes tracking submission JSON. Repeat it to score several (e.g. one per scene) together.")
@click.option("--scenes", "scenes", required=True, multiple=True, type=PATH,
              help="A scene directory, or a folder whose sub-directories are scenes (as `startrack synth` "
                   "writes them). Takes several values: --scenes A B C, or repeat the option.")
# A click option takes one value; the further directories of `--scenes A B C` arrive as arguments.
@click.argument("more_scenes", nargs=-1, metavar="", type=PATH)
@click.option("--out", default=None, type=PATH, help="Write the devkit's full metrics summary JSON here.")
@click.option("-v", "--verbose", is_flag=True, help="Show the devkit's own output.")
@user_errors
def eval_command(results: tuple, scenes: tuple, more_scenes: tuple, out: str | None, verbose: bool):
    """Score tracks against the scenes' annotations (AMOTA, AMOTP, MOTA, RECALL, IDS, FRAG, MT, ML).

    Every frame of the scenes must be in the results (an empty list where nothing is tracked)."""
    if out is not None:
        check_output(out, "--out", inputs=[*(("--results", r) for r in results),
                                           *(("--scenes", s) for s in scenes + more_scenes)])
    start = time.perf_counter()
    summary = evaluate(list(results), list(scenes) + list(more_scenes), out_path=out, verbose=verbose)
    click.echo(format_metrics_table(summary))
    click.echo(f"evaluated in {time.perf_counter() - start:.1f} s" + (f", metrics written to {out}" if out else ""),
               err=True)
