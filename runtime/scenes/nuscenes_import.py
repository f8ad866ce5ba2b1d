"""One nuScenes scene -> a startrack scene directory, read through the devkit's NuScenes API: the keyframes
(samples), their CAM_* images copied byte for byte, calibrations, ego poses and tracking-class annotations.

Conventions where nuScenes has more than our format holds:
- ego_to_world is the ego pose of the sample's LIDAR_TOP keyframe. The sample timestamp is that sweep's, the
  boxes are annotated at it, and the devkit's 40/50 m range filter measures from it. The six cameras fire up to
  ~40 ms apart and each has its own ego pose, which our one-pose-a-frame format cannot hold; at 10 m/s that
  is up to ~0.4 m of ego motion not compensated in the projections.
- velocity is nusc.box_velocity (centred finite difference of the annotations); where it is undefined (an
  instance annotated in one sample only, or neighbours more than 1.5 s away) it is written as 0, keeping the box.
- lidar_to_ego is LIDAR_TOP's calibration (DETR3D and MUTR3D predict in its frame, turned about 90 degrees from
  the ego frame); like the cameras', it must stay the same within the scene.
- num_pts = num_lidar_pts + num_radar_pts, what the devkit filters ground truth on.
- categories outside the 7 tracking classes (devkit's category_to_tracking_name gives None) are left out.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np

from runtime.core.errors import InputError
from runtime.core.geometry import make_transform, quat_to_matrix
from runtime.core.progress import progressbar
from runtime.scenes.nuscenes_names import CAMERA_NAMES
from runtime.scenes.scene import Box, Camera, Frame
from runtime.scenes.writer import SceneWriter

LIDAR = "LIDAR_TOP"


def load_nuscenes(dataroot: str | Path, version: str):
    """The devkit's NuScenes database, after checking the tables are where it will look for them."""
    table_root = Path(dataroot) / version
    if not (table_root / "scene.json").is_file():
        raise InputError(table_root, "version", f"no nuScenes tables here (expected {table_root / 'scene.json'})")
    from nuscenes.nuscenes import NuScenes

    with contextlib.redirect_stdout(io.StringIO()):
        return NuScenes(version=version, dataroot=str(dataroot), verbose=False)


def import_scene(nusc, scene_name: str, out_dir: str | Path, progress: bool = True) -> Path:
    """Write the nuScenes scene named `scene_name` as a scene directory at out_dir (atomically)."""
    from nuscenes.eval.tracking.utils import category_to_tracking_name

    scene = _find_scene(nusc, scene_name)
    samples = _samples(nusc, scene)
    cam_names = [c for c in CAMERA_NAMES if c in samples[0]["data"]]
    if not cam_names:
        raise InputError(nusc.dataroot, f"scene {scene_name}", f"first sample has none of the cameras {CAMERA_NAMES}")
    cameras = {c: _camera(nusc, samples[0]["data"][c]) for c in cam_names}
    first_calib = {c: nusc.get("sample_data", samples[0]["data"][c])["calibrated_sensor_token"] for c in cam_names}
    if LIDAR not in samples[0]["data"]:
        raise InputError(nusc.dataroot, f"sample {samples[0]['token']}", f"no {LIDAR} keyframe for the ego pose")
    first_calib[LIDAR] = nusc.get("sample_data", samples[0]["data"][LIDAR])["calibrated_sensor_token"]
    lidar_cs = nusc.get("calibrated_sensor", first_calib[LIDAR])
    lidar_to_ego = _transform(lidar_cs["rotation"], lidar_cs["translation"])
    frames, annotations = [], {}
    bar = (progressbar(samples, label=f"importing {scene_name}") if progress
           else contextlib.nullcontext(samples))
    with SceneWriter(out_dir) as writer, bar as items:
        for sample in items:
            images = {}
            for cam in cam_names:
                sd = _keyframe(nusc, sample, cam, first_calib[cam], "", "one per camera")
                rel = f"images/{cam}/{Path(sd['filename']).name}"
                _copy_image(writer, rel, Path(nusc.get_sample_data_path(sd["token"])))
                images[cam] = rel
            lidar = _keyframe(nusc, sample, LIDAR, first_calib[LIDAR], " for the ego pose", "one for the lidar")
            pose = nusc.get("ego_pose", lidar["ego_pose_token"])
            frames.append(Frame(sample["token"], int(sample["timestamp"]),
                                _transform(pose["rotation"], pose["translation"]), images))
            boxes = []
            for ann_token in sample["anns"]:
                ann = nusc.get("sample_annotation", ann_token)
                name = category_to_tracking_name(ann["category_name"])
                if name is None:
                    continue
                velocity = np.asarray(nusc.box_velocity(ann_token)[:2], dtype=np.float64)
                boxes.append(Box(ann["instance_token"], name, np.asarray(ann["translation"], dtype=np.float64),
                                 np.asarray(ann["size"], dtype=np.float64),
                                 np.asarray(ann["rotation"], dtype=np.float64),
                                 np.where(np.isfinite(velocity), velocity, 0.0),
                                 int(ann["num_lidar_pts"]) + int(ann["num_radar_pts"])))
            annotations[sample["token"]] = boxes
        writer.set_scene(scene["name"], cameras, frames, lidar_to_ego)
        writer.set_annotations(annotations)
    return Path(out_dir)


def _keyframe(nusc, sample: dict, channel: str, calibration: str, purpose: str, held: str) -> dict:
    """The sample's keyframe sample_data of `channel`, refused where it is missing or calibrated otherwise than
    the scene's first sample (the scene format holds `held` calibration)."""
    if channel not in sample["data"]:
        raise InputError(nusc.dataroot, f"sample {sample['token']}", f"no {channel} keyframe{purpose}")
    sd = nusc.get("sample_data", sample["data"][channel])
    if sd["calibrated_sensor_token"] != calibration:
        raise InputError(nusc.dataroot, f"sample {sample['token']}.{channel}",
                         f"calibration changes within the scene; the scene format has {held}")
    return sd


def _find_scene(nusc, name: str) -> dict:
    for scene in nusc.scene:
        if scene["name"] == name:
            return scene
    names = sorted(s["name"] for s in nusc.scene)
    shown = ", ".join(names[:5]) + (", ..." if len(names) > 5 else "")
    raise InputError(Path(nusc.dataroot) / nusc.version / "scene.json", "scene",
                     f"no scene named {name!r} ({len(names)} scenes: {shown})")


def _samples(nusc, scene: dict) -> list[dict]:
    """The scene's keyframes in time order, following the sample chain."""
    out, tok = [], scene["first_sample_token"]
    while tok:
        out.append(nusc.get("sample", tok))
        tok = out[-1]["next"]
    return out


def _camera(nusc, sample_data_token: str) -> Camera:
    sd = nusc.get("sample_data", sample_data_token)
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    return Camera(sd["channel"], int(sd["width"]), int(sd["height"]),
                  np.asarray(cs["camera_intrinsic"], dtype=np.float64), _transform(cs["rotation"], cs["translation"]))


def _transform(rotation, translation) -> np.ndarray:
    return make_transform(quat_to_matrix(np.asarray(rotation, dtype=np.float64)),
                          np.asarray(translation, dtype=np.float64))


def _copy_image(writer: SceneWriter, rel: str, src: Path) -> None:
    """Copy the file's bytes unchanged: write_image would re-encode (lossy for JPEG)."""
    if not src.is_file():
        raise InputError(src, "image", "not found")
    writer.copy_image(rel, src)
