"""`startrack infer`: the tracker loop on the exported ONNX graphs with onnxruntime; torch is never imported."""

from __future__ import annotations

import click

from runtime.atomic_io import check_output
from runtime.commands import PATH, check_score_options, user_errors
from runtime.ort_graphs import OrtGraphs
from runtime.scene import read_scene
from runtime.submission import write_submission
from runtime.track_scene import track_scene
from runtime.tracker import TrackerThresholds


@click.command("infer")
@click.option("--onnx", "onnx_dir", required=True, type=PATH, help="Artifacts directory written by `startrack export`.")
@click.option("--scene", "scene_dir", required=True, type=PATH, help="Scene directory (startrack.scene/1).")
@click.option("--out", required=True, type=PATH, help="Output: nuScenes tracking submission JSON.")
@click.option("--provider", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True,
              help="onnxruntime execution provider; cuda needs onnxruntime-gpu.")
@click.option("--threads", type=click.IntRange(min=1), default=None,
              help="onnxruntime intra-op threads (default: onnxruntime's choice, one per core).")
@click.option("--birth", type=float, default=None, help="Override the manifest's birth score.")
@click.option("--keep", type=float, default=None, help="Override the manifest's keep score.")
@click.option("--max-misses", type=int, default=None, help="Override the manifest's max consecutive misses.")
@user_errors
def infer(onnx_dir: str, scene_dir: str, out: str, provider: str, threads: int | None, birth: float | None,
          keep: float | None, max_misses: int | None):
    """Track one scene with the ONNX graphs; thresholds come from the manifest unless overridden."""
    check_output(out, "--out", inputs=[("--onnx", onnx_dir), ("--scene", scene_dir)])
    check_score_options(birth=birth, keep=keep, max_misses=max_misses)
    graphs = OrtGraphs(onnx_dir, provider=provider, threads=threads)
    overrides = {k: v for k, v in (("birth", birth), ("keep", keep), ("max_misses", max_misses)) if v is not None}
    thresholds = TrackerThresholds.from_dict({**graphs.thresholds.to_dict(), **overrides}, source="<command line>")
    scene = read_scene(scene_dir)
    results = track_scene(graphs, scene, thresholds)
    write_submission(out, results)
    click.echo(f"wrote {sum(map(len, results.values()))} boxes over {len(results)} frames to {out}", err=True)
