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

The tables are checked (nuscenes_tables_reader) before the devkit is handed them, and what only a scene's chain
shows (a loop, timestamps out of order, an image of another size, an absurd velocity) before its output appears:
bad input is an InputError naming the table file, the record and the field, and nothing is written.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np

from runtime.core.errors import InputError
from runtime.core.fields import MAX_ABS, Fields, printable
from runtime.core.geometry import make_transform, quat_to_matrix
from runtime.core.image_header import ImageHeaderError, image_header
from runtime.core.progress import progressbar
from runtime.core.regular_files import open_regular_file
from runtime.scenes.nuscenes_names import CAMERA_NAMES, LIDAR_NAME
from runtime.scenes.nuscenes_tables_reader import read_tables, record_field, table_file
from runtime.scenes.scene import Box, Camera, Frame
from runtime.scenes.writer import SceneWriter

LIDAR = LIDAR_NAME


def load_nuscenes(dataroot: str | Path, version: str):
    """The devkit's NuScenes database of the tables read_tables has checked; the devkit is handed them rather than
    parsing the files again."""
    table_root = Path(dataroot) / version
    if not (table_root / "scene.json").is_file():
        raise InputError(table_root, "version", f"no nuScenes tables here (expected {table_root / 'scene.json'})")
    tables = read_tables(dataroot, version)
    from nuscenes.nuscenes import NuScenes

    class CheckedNuScenes(NuScenes):
        def __load_table__(self, table_name):
            return tables[table_name] if table_name in tables else super().__load_table__(table_name)

    with contextlib.redirect_stdout(io.StringIO()):
        return CheckedNuScenes(version=version, dataroot=str(dataroot), verbose=False)


def import_scene(nusc, scene_name: str, out_dir: str | Path, progress: bool = True) -> Path:
    """Write the nuScenes scene named `scene_name` as a scene directory at out_dir (atomically). Refused with an
    InputError naming the table file, the record and the field, nothing written, where the scene's samples do
    not make a scene the scene reader accepts (see _samples, _keyframe, _copy_image, _velocity)."""
    from nuscenes.eval.tracking.utils import category_to_tracking_name

    scene = _find_scene(nusc, scene_name)
    samples = _samples(nusc, scene)
    cam_names = [c for c in CAMERA_NAMES if c in samples[0]["data"]]
    if not cam_names:
        _fail(nusc, "sample", f"sample[token={samples[0]['token']}]",
              f"the first sample of scene {scene_name!r:.60} has a keyframe of none of the cameras "
              f"{list(CAMERA_NAMES)}")
    cameras = {c: _camera(nusc, samples[0]["data"][c]) for c in cam_names}
    first_calib = {c: nusc.get("sample_data", samples[0]["data"][c])["calibrated_sensor_token"] for c in cam_names}
    if LIDAR not in samples[0]["data"]:
        _fail(nusc, "sample", f"sample[token={samples[0]['token']}]", f"no {LIDAR} keyframe for the ego pose")
    first_calib[LIDAR] = nusc.get("sample_data", samples[0]["data"][LIDAR])["calibrated_sensor_token"]
    lidar_cs = nusc.get("calibrated_sensor", first_calib[LIDAR])
    lidar_to_ego = _transform(lidar_cs["rotation"], lidar_cs["translation"])
    frames, annotations, copied = [], {}, {}
    bar = (progressbar(samples, label=f"importing {scene_name}") if progress
           else contextlib.nullcontext(samples))
    with SceneWriter(out_dir) as writer, bar as items:
        for sample in items:
            images = {}
            for cam in cam_names:
                sd = _keyframe(nusc, sample, cam, first_calib[cam], "", "one per camera")
                images[cam] = _import_image(nusc, writer, sd, cameras[cam], copied)
            lidar = _keyframe(nusc, sample, LIDAR, first_calib[LIDAR], " for the ego pose", "one for the lidar")
            pose = nusc.get("ego_pose", lidar["ego_pose_token"])
            frames.append(Frame(sample["token"], int(sample["timestamp"]),
                                _transform(pose["rotation"], pose["translation"]), images))
            annotations[sample["token"]] = _boxes(nusc, sample, category_to_tracking_name)
        writer.set_scene(scene["name"], cameras, frames, lidar_to_ego)
        writer.set_annotations(annotations)
    return Path(out_dir)


def _keyframe(nusc, sample: dict, channel: str, calibration: str, purpose: str, held: str) -> dict:
    """The sample's keyframe sample_data of `channel`, refused where it is missing or calibrated otherwise than
    the scene's first sample (the scene format holds `held` calibration)."""
    if channel not in sample["data"]:
        _fail(nusc, "sample", f"sample[token={sample['token']}]", f"no {channel} keyframe{purpose}")
    sd = nusc.get("sample_data", sample["data"][channel])
    if sd["calibrated_sensor_token"] != calibration:
        _fail(nusc, "sample_data", record_field("sample_data", sd["token"], "calibrated_sensor_token"),
              f"{channel} calibration changes within the scene (the first sample's is {calibration!r:.60}); "
              f"the scene format has {held}")
    return sd


def _import_image(nusc, writer: SceneWriter, sd: dict, camera: Camera, copied: dict) -> str:
    """Copy a camera keyframe's image to images/<camera>/<its base name> -> that path. Refused where another image
    of the scene's camera has that base name (copied: the path -> its source so far)."""
    rel = f"images/{camera.name}/{Path(sd['filename']).name}"
    src = Path(nusc.get_sample_data_path(sd["token"]))
    if copied.setdefault(rel, src) != src:
        _fail(nusc, "sample_data", record_field("sample_data", sd["token"], "filename"),
              f"its base name is also that of {printable(str(copied[rel]))}, another {camera.name} image of the "
              f"scene: {rel} would hold only one of them")
    _copy_image(writer, rel, src, camera)
    return rel


def _boxes(nusc, sample: dict, tracking_name) -> list[Box]:
    """The sample's annotations of the tracking classes (tracking_name: the devkit's category_to_tracking_name)."""
    boxes = []
    for ann_token in sample["anns"]:
        ann = nusc.get("sample_annotation", ann_token)
        name = tracking_name(ann["category_name"])
        if name is None:
            continue
        boxes.append(Box(ann["instance_token"], name, np.asarray(ann["translation"], dtype=np.float64),
                         np.asarray(ann["size"], dtype=np.float64), np.asarray(ann["rotation"], dtype=np.float64),
                         _velocity(nusc, ann_token), int(ann["num_lidar_pts"]) + int(ann["num_radar_pts"])))
    return boxes


def _fail(nusc, table: str, field: str, problem: str):
    """Refuse with InputError naming the table's file and the field."""
    Fields(table_file(nusc.dataroot, nusc.version, table)).fail(field, problem)


def _find_scene(nusc, name: str) -> dict:
    for scene in nusc.scene:
        if scene["name"] == name:
            return scene
    names = sorted(s["name"] for s in nusc.scene)
    shown = ", ".join(names[:5]) + (", ..." if len(names) > 5 else "")
    raise InputError(Path(nusc.dataroot) / nusc.version / "scene.json", "scene",
                     f"no scene named {name!r} ({len(names)} scenes: {shown})")


def _samples(nusc, scene: dict) -> list[dict]:
    """The scene's keyframes in time order, following the sample chain; refused where the chain comes back to one
    of its samples or a timestamp is not after the one before it (the scene format's frames increase strictly)."""
    f = Fields(table_file(nusc.dataroot, nusc.version, "sample"))
    out, seen, tok = [], set(), scene["first_sample_token"]
    while tok:
        if tok in seen:
            f.fail(record_field("sample", out[-1]["token"], "next"),
                   f"leads back to sample {tok!r:.60}: the scene's sample chain is a loop")
        seen.add(tok)
        sample = nusc.get("sample", tok)
        if out and sample["timestamp"] <= out[-1]["timestamp"]:
            f.fail(record_field("sample", tok, "timestamp"),
                   f"{sample['timestamp']} is not after {out[-1]['timestamp']}, the previous sample's")
        out.append(sample)
        tok = sample["next"]
    return out


def _camera(nusc, sample_data_token: str) -> Camera:
    sd = nusc.get("sample_data", sample_data_token)
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    return Camera(sd["channel"], int(sd["width"]), int(sd["height"]),
                  np.asarray(cs["camera_intrinsic"], dtype=np.float64), _transform(cs["rotation"], cs["translation"]))


def _velocity(nusc, ann_token: str) -> np.ndarray:
    """nusc.box_velocity in x and y, 0 where the devkit has no estimate (NaN, or neighbours at the same time);
    refused beyond MAX_ABS m/s, which only neighbours implausibly close in time give."""
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.asarray(nusc.box_velocity(ann_token)[:2], dtype=np.float64)
    v = np.where(np.isfinite(v), v, 0.0)
    if np.any(np.abs(v) > MAX_ABS):
        _fail(nusc, "sample_annotation", record_field("sample_annotation", ann_token, "translation"),
              f"gives a velocity of {float(np.max(np.abs(v))):g} m/s against its prev/next annotations, "
              f"beyond +-{MAX_ABS:g}")
    return v


def _transform(rotation, translation) -> np.ndarray:
    return make_transform(quat_to_matrix(np.asarray(rotation, dtype=np.float64)),
                          np.asarray(translation, dtype=np.float64))


def _copy_image(writer: SceneWriter, rel: str, src: Path, camera: Camera) -> None:
    """Copy the file's bytes unchanged (write_image would re-encode, lossy for JPEG), after checking its header:
    a JPEG or PNG of the camera's size, as the scene reader will require of the copy."""
    with open_regular_file(src, "image") as fh:
        def read(offset: int, n: int) -> bytes:
            fh.seek(offset)
            return fh.read(n)
        try:
            _, width, height = image_header(read)
        except ImageHeaderError as e:
            raise InputError(src, "image", str(e)) from None
        except OSError as e:
            raise InputError(src, "image", f"cannot read image: {e.strerror}") from None
    if (width, height) != (camera.width, camera.height):
        raise InputError(src, "image", f"image is {width}x{height}, {camera.name} is {camera.width}x{camera.height} "
                                       "in the scene's first sample_data")
    writer.copy_image(rel, src)
