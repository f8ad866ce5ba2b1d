"""Finding and reading the scenes of a split: a scene directory, or a folder of them."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

from runtime.core.errors import InputError
from runtime.scenes.reader import read_scene
from runtime.scenes.scene import Scene


def find_scene_dirs(paths: Iterable[str | Path]) -> list[Path]:
    """Each path is a scene directory (holds scene.json) or a folder whose sub-directories are scenes."""
    out = []
    for p in map(Path, paths):
        if (p / "scene.json").is_file():
            out.append(p)
            continue
        subs = sorted(d for d in p.iterdir() if (d / "scene.json").is_file()) if p.is_dir() else []
        if not subs:
            raise InputError(p, "scenes", "neither a scene directory (no scene.json) nor a folder of scene directories")
        out.extend(subs)
    return out


def load_scenes(paths: Iterable[str | Path]) -> list[Scene]:
    """Read the annotated scenes to score; names and frame tokens must be unique across all of them."""
    scenes, names, tokens = [], {}, {}
    for d in find_scene_dirs(paths):
        # Images are not decoded: the metrics never look at them.
        scene = read_scene(d, check_images=False)
        if scene.annotations is None:
            raise InputError(d / "annotations.json", "file", "not found: evaluation needs ground truth")
        if scene.name in names:
            raise InputError(d / "scene.json", "name", f"scene name {scene.name!r} also used by {names[scene.name]}")
        names[scene.name] = d
        for i, fr in enumerate(scene.frames):
            if fr.token in tokens:
                raise InputError(d / "scene.json", f"frames[{i}].token",
                                 f"token {fr.token!r} also used by {tokens[fr.token]}")
            tokens[fr.token] = d
        scenes.append(scene)
    if not scenes:
        raise InputError("<arguments>", "scenes", "no scene directory given")
    if not any(boxes for s in scenes for boxes in s.annotations.values()):
        raise InputError(scenes[0].root / "annotations.json", "frames",
                         "no ground-truth box in any scene: the devkit cannot score that")
    return scenes
