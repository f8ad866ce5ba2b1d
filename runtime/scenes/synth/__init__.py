"""The synthetic surround-camera driving world: a seeded road, traffic and scenery, rendered by a
numpy + OpenCV z-buffer into six nuScenes-like cameras, with exact ground truth.

Modules: rig (cameras), road (road geometry and ground polygons), world (ego, actors, light),
shapes (class meshes), render (rasteriser), generate (scene assembly and writing).
"""

from runtime.scenes.synth.generate import SynthScene, build_scene, render_frame, scene_name, write_scene

__all__ = ["SynthScene", "build_scene", "render_frame", "scene_name", "write_scene"]
