"""Run a fresh Tracker over every frame of a scene: the one loop shared by `startrack track` and `startrack infer`.

Frame t+1 is read and preprocessed in a background thread while the graphs run frame t (prefetch)."""

from __future__ import annotations

import contextlib
from concurrent.futures import Future, ThreadPoolExecutor, wait

from runtime.core.progress import progressbar
from runtime.scenes.scene import Frame, Scene
from runtime.tracking.graphs import Graphs
from runtime.tracking.preprocess import DEFAULT_DECODE, model_to_world, preprocess_frame
from runtime.tracking.thresholds import TrackerThresholds
from runtime.tracking.tracker import Recorder, Tracker


def track_scene(graphs: Graphs, scene: Scene, thresholds: TrackerThresholds = TrackerThresholds(),
                progress: bool = True, recorder: Recorder | None = None,
                prefetch: bool = True, decode: str = DEFAULT_DECODE) -> dict[str, list[dict]]:
    """-> {frame token: [submission box dict]} for every frame of the scene, in frame order.

    With prefetch, the next frame's images are decoded while this frame is tracked. The results are the same
    either way, and a bad image still stops the loop at its own frame's turn, with the same error: the
    background thread's exception is raised when the loop takes that frame. decode: preprocess_frame's."""
    tracker = Tracker(graphs, thresholds, recorder=recorder)
    results = {}
    frames = scene.frames
    bar = (progressbar(length=len(frames), label=f"tracking {scene.name}") if progress
           else contextlib.nullcontext(None))

    def prepare(frame: Frame):
        return preprocess_frame(scene, frame, graphs.config, decode=decode)

    with bar as shown, (ThreadPoolExecutor(1, thread_name_prefix="prefetch") if prefetch
                        else contextlib.nullcontext(None)) as pool:
        upcoming: Future | None = pool.submit(prepare, frames[0]) if pool else None
        for i, frame in enumerate(frames):
            images, model_to_img = upcoming.result() if pool else prepare(frame)
            if pool and i + 1 < len(frames):
                upcoming = pool.submit(prepare, frames[i + 1])
            results[frame.token] = tracker.step(images, model_to_img, model_to_world(scene, frame, graphs.config),
                                                frame.timestamp_us, sample_token=frame.token)
            if shown is not None:
                if pool:
                    wait([upcoming])  # the bar writes to stderr, which a decoding frame holds captured
                shown.update(1)
    return results
