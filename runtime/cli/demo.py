"""`startrack demo`: the shipped default end to end on a held-out synthetic scene, with onnxruntime only."""

from __future__ import annotations

import os
import stat
import sys
from pathlib import Path

import click

from runtime.artifacts.checked_graphs import CheckedGraphs
from runtime.artifacts.providers import open_graphs
from runtime.cli.options import PATH, decode_option, provider_options, user_errors
from runtime.core.atomic_io import atomic_dir, check_output
from runtime.core.errors import InputError
from runtime.core.progress import progressbar
from runtime.evaluation.metrics import evaluate, format_metrics_table
from runtime.evaluation.submission import write_submission
from runtime.render.video import render_video
from runtime.scenes.reader import read_scene
from runtime.scenes.synth.generate import write_scene
from runtime.tracking.track_scene import track_scene

SHIPPED = Path(__file__).resolve().parents[2] / "artifacts" / "tiny"
HELD_OUT_SEED = 1000  # training scenes use small seeds (scripts/train_tiny.sh: 1 and 2)
DEMO_ENTRIES = {"scenes": stat.S_ISDIR, "tracks.json": stat.S_ISREG, "metrics.json": stat.S_ISREG,
                "video.mp4": stat.S_ISREG}


def is_demo_output(path: Path) -> bool:
    """Whether `path` is a directory that holds only what a demo writes (DEMO_ENTRIES), and at least one of it."""
    try:
        entries = list(os.scandir(path))
    except OSError:
        return False
    return bool(entries) and all(e.name in DEMO_ENTRIES and DEMO_ENTRIES[e.name](e.stat(follow_symlinks=False).st_mode)
                                 for e in entries)


@click.command("demo")
@click.option("--out", default="demo", show_default=True, type=PATH,
              help="Folder for the scene, tracks.json, metrics.json and video.mp4.")
@click.option("--onnx", "onnx_dir", default=str(SHIPPED), show_default=True, type=PATH,
              help="Artifacts directory to run (the shipped tiny model by default).")
@click.option("--frames", type=click.IntRange(min=2), default=20, show_default=True,
              help="Length of the held-out scene in keyframes (0.5 s apart).")
@click.option("--seed", type=click.IntRange(min=0), default=HELD_OUT_SEED, show_default=True,
              help="Synthetic world seed; the default is held out from training.")
@click.option("--video/--no-video", default=True, show_default=True, help="Also render demo.mp4.")
@provider_options
@decode_option
@user_errors
def demo(out: str, onnx_dir: str, frames: int, seed: int, video: bool, provider: str, precision_hint: str | None,
         decode: str):
    """Synthesize a held-out scene, track it with the ONNX graphs, score it with the official nuScenes metrics,
    and render the result. Exit 1 when nothing was tracked (2 stays for bad input). The output folder is replaced
    whole: it holds one run's files, never a mix of two."""
    if not (Path(onnx_dir) / "manifest.json").is_file():
        raise InputError(onnx_dir, "--onnx", "no manifest.json: no model is shipped there yet; train one "
                                             "(scripts/train_tiny.sh) and `startrack export` it, then pass --onnx")
    earlier = is_demo_output(Path(out))
    if not earlier and Path(out).is_dir() and any(Path(out).iterdir()):
        raise InputError(out, "--out", f"holds files that a demo does not write (a demo writes only "
                                       f"{', '.join(DEMO_ENTRIES)}); choose another folder")
    out_dir = check_output(out, "--out", kind="dir", inputs=[("--onnx", onnx_dir)], force=earlier)
    graphs = open_graphs(onnx_dir, provider, precision_hint=precision_hint)
    if provider == "openvino":
        click.echo(graphs.summary(), err=True)
    with atomic_dir(out_dir, "--out", force=earlier) as tmp:
        boxes, scene_name = _run(graphs, tmp, out_dir, frames, seed, video, decode)
    written = ["tracks.json"] + (["metrics.json"] if boxes else []) + (["video.mp4"] if video else [])
    click.echo(f"wrote {', '.join(str(out_dir / name) for name in written)} (scene: {out_dir / 'scenes' / scene_name})")
    if not boxes:
        click.echo(f"error: the model tracked nothing on {scene_name}, so there is nothing to score", err=True)
        sys.exit(1)


def _run(graphs: CheckedGraphs, tmp: Path, out_dir: Path, frames: int, seed: int, video: bool,
         decode: str) -> tuple[int, str]:
    """The demo's files, written into tmp (which becomes out_dir) -> (boxes tracked, the scene's name)."""
    with progressbar(length=frames, label="synthesizing a held-out scene") as bar:
        scene_dir = write_scene(tmp / "scenes", seed, 0, frames, 800, 450, on_frame=lambda: bar.update(1))
    scene = read_scene(scene_dir)
    results = track_scene(graphs, scene, graphs.thresholds, decode=decode)
    write_submission(tmp / "tracks.json", results)
    boxes = sum(map(len, results.values()))
    click.echo(f"tracked {scene.name}: {boxes} boxes over {len(results)} frames -> {out_dir / 'tracks.json'}",
               err=True)
    if boxes:
        click.echo(format_metrics_table(evaluate(tmp / "tracks.json", [scene_dir], tmp / "metrics.json")))
    if video:
        with progressbar(length=len(scene.frames), label="rendering") as bar:
            render_video(scene, results, tmp / "video.mp4", on_frame=lambda: bar.update(1))
    return boxes, scene.name
