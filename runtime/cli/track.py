"""`startrack track`: the tracker loop on the eager torch model (the reference the ONNX runtime is compared to)."""

from __future__ import annotations

from pathlib import Path

import click

from runtime.cli.options import PATH, check_score_options, decode_option, user_errors
from runtime.core.atomic_io import check_output
from runtime.core.errors import InputError
from runtime.evaluation.submission import write_submission
from runtime.scenes.reader import read_scene
from runtime.tracking.thresholds import TrackerThresholds
from runtime.tracking.track_scene import track_scene


@click.command("track")
@click.option("--ckpt", required=True, type=PATH,
              help="Checkpoint (.pt) written by `startrack init` or `startrack train`.")
@click.option("--scene", "scene_dir", required=True, type=PATH, help="Scene directory (startrack.scene/1).")
@click.option("--out", required=True, type=PATH, help="Output: nuScenes tracking submission JSON.")
@click.option("--birth", type=float, default=TrackerThresholds.birth, show_default=True,
              help="Score at which a fresh query becomes a track.")
@click.option("--keep", type=float, default=TrackerThresholds.keep, show_default=True,
              help="Score below which a track counts a miss; tracks at or above it are written.")
@click.option("--max-misses", type=int, default=TrackerThresholds.max_misses, show_default=True,
              help="Consecutive misses after which a track is removed.")
@click.option("--nms-radius", type=float, default=TrackerThresholds.nms_radius, show_default=True,
              help="Duplicate suppression (not in MUTR3D; 0 = off): a same-class box centre closer than this many "
                   "metres to a higher-scoring one is hidden, and a fresh query there is not born.")
@click.option("--score-range-scale", type=float, default=TrackerThresholds.score_range_scale, show_default=True,
              help="Written scores decay as exp(-range / this many metres); no tracker decision uses it (0 = off).")
@decode_option
@user_errors
def track(ckpt: str, scene_dir: str, out: str, birth: float, keep: float, max_misses: int, nms_radius: float,
          score_range_scale: float, decode: str):
    """Track one scene with the eager model and write the boxes in the world frame."""
    check_output(out, "--out", inputs=[("--ckpt", ckpt), ("--scene", scene_dir)])
    check_score_options(birth=birth, keep=keep, max_misses=max_misses, nms_radius=nms_radius,
                        score_range_scale=score_range_scale)
    thresholds = TrackerThresholds.from_dict({"birth": birth, "keep": keep, "max_misses": max_misses,
                                              "nms_radius": nms_radius, "score_range_scale": score_range_scale},
                                             source="<command line>")
    scene = read_scene(scene_dir)  # validate the cheap input before torch starts
    if not Path(ckpt).is_file():
        raise InputError(ckpt, "file", "checkpoint not found")
    from startrack_model.checkpoint import load_checkpoint
    from startrack_model.eager_graphs import EagerGraphs

    model, _, _ = load_checkpoint(ckpt)
    results = track_scene(EagerGraphs(model), scene, thresholds, decode=decode)
    write_submission(out, results)
    click.echo(f"wrote {sum(map(len, results.values()))} boxes over {len(results)} frames to {out}", err=True)
