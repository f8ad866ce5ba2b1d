"""`startrack import-nuscenes`: one nuScenes scene (keyframes, six cameras, ground truth) as a scene directory."""

from __future__ import annotations

from pathlib import Path

import click

from runtime.commands import user_errors
from runtime.errors import InputError
from runtime.nuscenes_import import import_scene, load_nuscenes


@click.command("import-nuscenes")
@click.option("--dataroot", required=True, help="nuScenes root: holds samples/ and the <version>/ tables.")
@click.option("--version", "version", required=True, help="Table version, e.g. v1.0-mini or v1.0-trainval.")
@click.option("--scene", "scene_name", required=True, help="Scene name, e.g. scene-0061.")
@click.option("--out", required=True, help="Output scene directory (written atomically, replaced if present).")
@user_errors
def import_nuscenes(dataroot: str, version: str, scene_name: str, out: str):
    """Convert a nuScenes scene; ego poses are the LIDAR_TOP keyframes', images are copied unchanged."""
    target = Path(out)
    if target.exists() and not (target / "scene.json").is_file() and (not target.is_dir() or any(target.iterdir())):
        raise InputError(target, "out", "exists and is not a scene directory; refusing to replace it")
    nusc = load_nuscenes(dataroot, version)
    import_scene(nusc, scene_name, out)
    click.echo(f"wrote scene {scene_name} to {out}", err=True)
