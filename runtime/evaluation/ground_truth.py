"""A scene's annotations as a tracking submission: the oracle that `startrack eval` must score perfectly.

The devkit drops ground-truth boxes without points and re-interpolates the gaps (nuscenes-devkit 1.2.0 weights the
two ends the wrong way round, issue #1141), so the oracle by default leaves out the boxes it cannot see
(num_pts == 0): the devkit then treats oracle and ground truth identically.
"""

from __future__ import annotations

from runtime.scenes.scene import Scene


def ground_truth_results(scenes: list[Scene], include_hidden: bool = False, score: float = 1.0) -> dict:
    """{frame token: [submission box]} with each annotation's instance as its tracking id."""
    results = {}
    for scene in scenes:
        annotations = scene.annotations or {}
        for frame in scene.frames:
            results[frame.token] = [
                {"sample_token": frame.token, "translation": b.translation.tolist(), "size": b.size.tolist(),
                 "rotation": b.rotation.tolist(), "velocity": b.velocity.tolist(),
                 "tracking_id": f"{scene.name}/{b.instance}", "tracking_name": b.category,
                 "tracking_score": score}
                for b in annotations.get(frame.token, []) if include_hidden or b.num_pts > 0]
    return results
