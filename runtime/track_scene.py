"""Run a fresh Tracker over every frame of a scene: the one loop shared by `startrack track` and `startrack infer`."""

from __future__ import annotations

import contextlib


from runtime.progress import progressbar
from runtime.graphs import Graphs
from runtime.preprocess import preprocess_frame
from runtime.scene import Scene
from runtime.tracker import Recorder, Tracker, TrackerThresholds


def track_scene(graphs: Graphs, scene: Scene, thresholds: TrackerThresholds = TrackerThresholds(),
                progress: bool = True, recorder: Recorder | None = None) -> dict[str, list[dict]]:
    """-> {frame token: [submission box dict]} for every frame of the scene, in frame order."""
    tracker = Tracker(graphs, thresholds, recorder=recorder)
    results = {}
    bar = (progressbar(scene.frames, label=f"tracking {scene.name}") if progress
           else contextlib.nullcontext(scene.frames))
    with bar as frames:
        for frame in frames:
            images, ego_to_img = preprocess_frame(scene, frame, graphs.config)
            results[frame.token] = tracker.step(images, ego_to_img, frame.ego_to_world, frame.timestamp_us,
                                                sample_token=frame.token)
    return results
