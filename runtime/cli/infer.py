"""`startrack infer`: the tracker loop on the exported ONNX graphs with onnxruntime or OpenVINO; torch is never
imported.
One scene, or a whole split (--scenes) as independent jobs in a process pool, optionally one shard of it."""

from __future__ import annotations

import multiprocessing
import os
import re
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import click

from runtime.artifacts.checked_graphs import CheckedGraphs
from runtime.artifacts.providers import open_graphs
from runtime.cli.options import PATH, check_score_options, decode_option, provider_options, user_errors
from runtime.core.atomic_io import check_output
from runtime.core.errors import InputError
from runtime.core.progress import progressbar
from runtime.evaluation.submission import merge_results, write_submission
from runtime.scenes.reader import read_scene
from runtime.scenes.scene_dirs import find_scene_dirs
from runtime.tracking.thresholds import TrackerThresholds
from runtime.tracking.track_scene import track_scene

_WORKER: dict = {}  # per worker process: the graphs and thresholds, made once by _start_worker


def parse_shard(text: str | None) -> tuple[int, int]:
    """"i/N" -> (i, N) with 0 <= i < N; None -> (0, 1)."""
    if text is None:
        return 0, 1
    m = re.fullmatch(r"(\d{1,6})/(\d{1,6})", text)
    if not m or not int(m.group(1)) < int(m.group(2)):
        raise InputError("<command line>", "--shard", f"expected i/N with 0 <= i < N, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def shard_of(scenes: list[Path], shard: tuple[int, int]) -> list[Path]:
    """Shard i of N: every N-th scene from the i-th, of the scenes sorted by path, so shards never overlap and
    together cover the split whatever machine runs which."""
    i, n = shard
    return sorted(scenes)[i::n]


def _start_worker(onnx_dir: str, provider: str, threads: int | None, precision_hint: str | None,
                  thresholds: dict, decode: str) -> None:
    _WORKER["graphs"] = open_graphs(onnx_dir, provider, threads, precision_hint)
    _WORKER["thresholds"] = TrackerThresholds.from_dict(thresholds)
    _WORKER["decode"] = decode


def _track_dir(scene_dir: str) -> tuple[str, dict]:
    return scene_dir, track_scene(_WORKER["graphs"], read_scene(scene_dir), _WORKER["thresholds"], progress=False,
                                  decode=_WORKER["decode"])


@click.command("infer")
@click.option("--onnx", "onnx_dir", required=True, type=PATH, help="Artifacts directory written by `startrack export`.")
@click.option("--scene", "scene_dir", default=None, type=PATH, help="One scene directory (startrack.scene/1).")
@click.option("--scenes", "scenes", multiple=True, type=PATH,
              help="A folder of scene directories (or a scene directory; repeatable): one merged submission.")
@click.option("--out", required=True, type=PATH, help="Output: nuScenes tracking submission JSON.")
@click.option("--jobs", type=click.IntRange(min=1), default=1, show_default=True,
              help="With --scenes: scenes tracked at once, each in its own process.")
@click.option("--shard", default=None,
              help="With --scenes: only shard i of N (i/N, 0 <= i < N) of the scenes sorted by path; "
                   "`startrack merge` joins the shards' outputs into the same bytes as one run.")
@provider_options
@decode_option
@click.option("--threads", type=click.IntRange(min=1), default=None,
              help="Threads per job of each graph (onnxruntime's intra-op threads, OpenVINO's "
                   "INFERENCE_NUM_THREADS; default: the cores divided among the jobs).")
@click.option("--oversubscribe", is_flag=True, help="Allow jobs x threads above the number of cores.")
@click.option("--birth", type=float, default=None, help="Override the manifest's birth score.")
@click.option("--keep", type=float, default=None, help="Override the manifest's keep score.")
@click.option("--max-misses", type=int, default=None, help="Override the manifest's max consecutive misses.")
@click.option("--nms-radius", type=float, default=None,
              help="Override the manifest's duplicate-suppression radius in metres (0 = off).")
@click.option("--score-range-scale", type=float, default=None,
              help="Override the manifest's score decay with range, in metres (0 = off).")
@user_errors
def infer(onnx_dir: str, scene_dir: str | None, scenes: tuple[str, ...], out: str, jobs: int, shard: str | None,
          provider: str, precision_hint: str | None, decode: str, threads: int | None, oversubscribe: bool,
          birth: float | None,
          keep: float | None, max_misses: int | None, nms_radius: float | None, score_range_scale: float | None):
    """Track one scene (--scene) or many (--scenes) with the ONNX graphs; thresholds come from the manifest
    unless overridden."""
    if (scene_dir is None) == (not scenes):
        raise InputError("<command line>", "--scene", "give either --scene DIR or --scenes DIR..., not both")
    if scene_dir is not None and (jobs != 1 or shard is not None):
        raise InputError("<command line>", "--jobs" if jobs != 1 else "--shard", "needs --scenes")
    inputs = [("--onnx", onnx_dir)] + [("--scene", d) for d in ([scene_dir] if scene_dir else scenes)]
    check_output(out, "--out", inputs=inputs)
    check_score_options(birth=birth, keep=keep, max_misses=max_misses, nms_radius=nms_radius,
                        score_range_scale=score_range_scale)
    cores = os.cpu_count() or 1
    if threads is None:
        threads = max(1, cores // jobs) if scenes else None
    elif jobs * threads > cores and not oversubscribe:
        raise InputError("<command line>", "--threads",
                         f"{jobs} jobs x {threads} threads exceed the {cores} cores (pass --oversubscribe to allow)")
    graphs = open_graphs(onnx_dir, provider, threads, precision_hint)  # verifies the artifacts before any work
    if provider == "openvino":
        click.echo(graphs.summary(), err=True)  # the precision of each graph, chosen, never OpenVINO's default
    overrides = {k: v for k, v in (("birth", birth), ("keep", keep), ("max_misses", max_misses),
                                   ("nms_radius", nms_radius), ("score_range_scale", score_range_scale))
                 if v is not None}
    thresholds = TrackerThresholds.from_dict({**graphs.thresholds.to_dict(), **overrides}, source="<command line>")
    if scene_dir is not None:
        results = track_scene(graphs, read_scene(scene_dir), thresholds, decode=decode)
    else:
        found = find_scene_dirs(scenes)
        dirs = [str(d) for d in shard_of(found, parse_shard(shard))]
        if not dirs:
            raise InputError("<command line>", "--shard", f"shard {shard} holds no scene: there are {len(found)}, "
                             "so use fewer shards than scenes")
        read = [read_scene(d) for d in dirs]  # every scene is valid before the first is tracked
        results = _track_many(read, graphs, onnx_dir, (provider, threads, precision_hint), thresholds, jobs, decode)
    write_submission(out, results)
    click.echo(f"wrote {sum(map(len, results.values()))} boxes over {len(results)} frames to {out}", err=True)


def _track_many(scenes: list, graphs: CheckedGraphs, onnx_dir: str, backend: tuple, thresholds: TrackerThresholds,
                jobs: int, decode: str) -> dict:
    """Every scene as an independent job, results merged by token (the same bytes whatever the jobs). In a
    pool each worker reads its scene again: a process gets a path, not the parent's Scene; and opens the graphs
    again with backend = (provider, threads, precision hint)."""
    parts = {}
    with progressbar(length=len(scenes), label="scenes") as bar:
        if jobs == 1 or len(scenes) <= 1:
            for scene in scenes:
                parts[str(scene.root)] = track_scene(graphs, scene, thresholds, progress=False, decode=decode)
                bar.update(1)
        else:
            # spawn, not fork: the parent already runs the backend's thread pools
            with ProcessPoolExecutor(max_workers=min(jobs, len(scenes)), initializer=_start_worker,
                                     mp_context=multiprocessing.get_context("spawn"),
                                     initargs=(onnx_dir, *backend, thresholds.to_dict(), decode)) as pool:
                for d, results in pool.map(_track_dir, [str(scene.root) for scene in scenes]):
                    parts[d] = results
                    bar.update(1)
    return merge_results((Path(d) / "scene.json", results) for d, results in parts.items())


@click.command("merge")
@click.argument("results", nargs=-1, required=True, type=PATH)
@click.option("--out", required=True, type=PATH, help="Output: the merged nuScenes tracking submission JSON.")
@user_errors
def merge(results: tuple[str, ...], out: str):
    """Join submissions (e.g. the shards of `infer --scenes --shard i/N`) into one; a frame in two is refused."""
    from runtime.evaluation.submission import read_submissions

    check_output(out, "--out", inputs=[("RESULTS", r) for r in results])
    submission = read_submissions(results)
    write_submission(out, submission["results"], submission["meta"])
    click.echo(f"wrote {len(submission['results'])} frames from {len(results)} files to {out}", err=True)
