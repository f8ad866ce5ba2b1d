"""`startrack import-nuscenes`: one nuScenes scene (keyframes, six cameras, ground truth) as a scene directory."""

from __future__ import annotations

import contextlib

import click

from runtime.cli.options import PATH, user_errors
from runtime.core.atomic_io import check_output, replacing_allowed
from runtime.scenes.nuscenes_import import import_scene, load_nuscenes
from runtime.scenes.scene import SCENE_FORMAT


@click.command("import-nuscenes")
@click.option("--dataroot", required=True, type=PATH, help="nuScenes root: holds samples/ and the <version>/ tables.")
@click.option("--version", "version", required=True, help="Table version, e.g. v1.0-mini or v1.0-trainval.")
@click.option("--scene", "scene_name", required=True, help="Scene name, e.g. scene-0061.")
@click.option("--out", required=True, type=PATH,
              help="Output scene directory, written atomically; it may replace only a scene directory, unless --force.")
@click.option("--force", is_flag=True, help="Replace whatever directory is at --out, whatever it holds.")
@user_errors
def import_nuscenes(dataroot: str, version: str, scene_name: str, out: str, force: bool):
    """Convert a nuScenes scene; ego poses are the LIDAR_TOP keyframes', images are copied unchanged."""
    check_output(out, "--out", kind="dir", inputs=[("--dataroot", dataroot)], own=("scene.json", SCENE_FORMAT),
                 force=force)
    nusc = load_nuscenes(dataroot, version)
    with replacing_allowed(out) if force else contextlib.nullcontext():
        import_scene(nusc, scene_name, out)
    click.echo(f"wrote scene {scene_name} to {out}", err=True)
