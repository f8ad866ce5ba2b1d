"""Our scenes as a nuScenes-format dataroot (the 13 tables, splits.json, images linked in), so the official
devkit can load them: NuScenes(version, dataroot) and TrackingEval with the custom split SPLIT_NAME.

Frame tokens become sample tokens and scene names scene names unchanged (the submission is keyed by them);
every other token is a hash of what the record stands for, so the same scenes always give the same tables."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from pathlib import Path

import cv2
import numpy as np

from runtime.core.atomic_io import atomic_dir
from runtime.core.errors import InputError
from runtime.core.geometry import matrix_to_quat
from runtime.scenes.nuscenes_names import TRACKING_CLASSES
from runtime.scenes.scene import Box, Scene

VERSION = "v1.0-startrack"
SPLIT_NAME = "startrack"
LIDAR = "LIDAR_TOP"
MAP_FILE = "maps/startrack_blank.png"  # the devkit asserts every map record's mask file exists

# Our class -> the nuScenes category it is written as; the devkit's category_to_tracking_name maps it back.
CATEGORY_OF_CLASS = {
    "car": "vehicle.car",
    "truck": "vehicle.truck",
    "bus": "vehicle.bus.rigid",
    "trailer": "vehicle.trailer",
    "motorcycle": "vehicle.motorcycle",
    "bicycle": "vehicle.bicycle",
    "pedestrian": "human.pedestrian.adult",
}
assert set(CATEGORY_OF_CLASS) == set(TRACKING_CLASSES)

ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.moving", "pedestrian.standing")
MOVING_SPEED = 0.5  # m/s; below it a box gets the standing/stopped attribute
# The nuScenes visibility table (tokens "1".."4" as in the release). Without camera-visibility data a box
# with points counts as fully visible and one without as the lowest bin.
VISIBILITY = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))


def token(*parts) -> str:
    """A deterministic 32-hex-digit token for the record named by `parts`."""
    return hashlib.sha1("\x1f".join(str(p) for p in parts).encode()).hexdigest()[:32]


def instance_token(scene_name: str, instance: str) -> str:
    return token("instance", scene_name, instance)


def sensor_token(channel: str) -> str:
    return token("sensor", channel)


def build_tables(scenes: list[Scene], dataroot: str | Path, version: str = VERSION,
                 split: str = SPLIT_NAME) -> Path:
    """Write `dataroot` (replaced whole, atomically) holding `version`/<13 tables>.json and splits.json.

    Camera images are symlinked (copied where links fail) under samples/<CAM>/; LIDAR_TOP sample_data
    names a file that does not exist (nothing reads point clouds here). Scenes without annotations get
    empty sample_annotation lists. Raises InputError for annotations the tables cannot hold (an instance
    twice in a frame or changing class). Returns dataroot."""
    names = [s.name for s in scenes]
    assert len(set(names)) == len(names), "scene names must be unique"  # load_scenes refuses duplicates
    dataroot = Path(dataroot)
    tables = _Tables()
    with atomic_dir(dataroot) as tmp:
        for scene in scenes:
            _add_scene(tables, scene, tmp)
        _write_blank_map(tmp / MAP_FILE)
        tables.map.append({"token": token("map"), "log_tokens": [r["token"] for r in tables.log],
                           "category": "semantic_prior", "filename": MAP_FILE})
        table_dir = tmp / version
        table_dir.mkdir(parents=True)
        for name, records in tables.as_dict().items():
            (table_dir / f"{name}.json").write_text(json.dumps(records, indent=0))
        # Read by the devkit's get_scenes_of_custom_split for any split name that is not predefined.
        (table_dir / "splits.json").write_text(json.dumps({split: names}, indent=1))
    return dataroot


class _Tables:
    TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
              "sample_annotation", "sample_data", "scene", "sensor", "visibility")

    def __init__(self):
        for name in self.TABLES:
            setattr(self, name, [])
        self.category = [{"token": token("category", c), "name": c, "description": f"startrack class {k}"}
                         for k, c in CATEGORY_OF_CLASS.items()]
        self.attribute = [{"token": token("attribute", a), "name": a, "description": a} for a in ATTRIBUTES]
        self.visibility = [{"token": t, "level": level, "description": f"visibility of whole object {level}"}
                           for t, level in VISIBILITY]
        self._sensors = set()

    def add_sensor(self, channel: str, modality: str) -> str:
        if channel not in self._sensors:
            self._sensors.add(channel)
            self.sensor.append({"token": sensor_token(channel), "channel": channel, "modality": modality})
        return sensor_token(channel)

    def as_dict(self) -> dict:
        return {name: getattr(self, name) for name in self.TABLES}


def _add_scene(t: _Tables, scene: Scene, root: Path) -> None:
    name = scene.name
    if LIDAR in scene.cameras:
        raise InputError(scene.root / "scene.json", f"cameras.{LIDAR}", "is the name of the nuScenes lidar, which "
                                                                    "evaluation adds to the rig; rename the camera")
    log_token = token("log", name)
    t.log.append({"token": log_token, "logfile": name, "vehicle": "startrack", "date_captured": "1970-01-01",
                  "location": "startrack"})
    lidar_to_ego = np.eye(4) if scene.lidar_to_ego is None else scene.lidar_to_ego  # a /1 scene: at the origin
    calib = {LIDAR: _calibrated_sensor(t, name, LIDAR, "lidar", lidar_to_ego, [])}
    for cam in scene.cameras.values():
        calib[cam.name] = _calibrated_sensor(t, name, cam.name, "camera", cam.cam_to_ego,
                                             np.asarray(cam.intrinsic, dtype=float).tolist())
    frames = scene.frames
    sample_tokens = [fr.token for fr in frames]
    channels = [LIDAR] + list(scene.cameras)
    for i, fr in enumerate(frames):
        pose_token = token("ego_pose", name, fr.token)
        t.ego_pose.append({"token": pose_token, "timestamp": int(fr.timestamp_us),
                           "rotation": matrix_to_quat(fr.ego_to_world[:3, :3]).tolist(),
                           "translation": np.asarray(fr.ego_to_world[:3, 3], dtype=float).tolist()})
        t.sample.append({"token": fr.token, "timestamp": int(fr.timestamp_us), "scene_token": token("scene", name),
                         "prev": sample_tokens[i - 1] if i else "",
                         "next": sample_tokens[i + 1] if i + 1 < len(frames) else ""})
        for ch in channels:
            # Files are named by tokens, never by the scene's own strings (scene name, frame token, camera name):
            # those may be long (a name holds 255 bytes) or hold "/" and "..", which would leave the dataroot.
            sd_token = _sample_data_token(name, ch, fr.token)
            if ch == LIDAR:
                filename, fileformat, width, height = f"samples/{LIDAR}/{sd_token}.pcd.bin", "pcd", 0, 0
            else:
                src = scene.image_path(fr, ch)
                suffix = src.suffix.lower()
                filename = f"samples/{_sample_dir(ch)}/{sd_token}{suffix}"
                _link(src, root / filename)
                fileformat = "png" if suffix == ".png" else "jpg"
                width, height = scene.cameras[ch].width, scene.cameras[ch].height
            t.sample_data.append({
                "token": sd_token, "sample_token": fr.token,
                "ego_pose_token": pose_token, "calibrated_sensor_token": calib[ch],
                "timestamp": int(fr.timestamp_us), "fileformat": fileformat, "is_key_frame": True,
                "height": height, "width": width, "filename": filename,
                "prev": _sample_data_token(name, ch, sample_tokens[i - 1]) if i else "",
                "next": _sample_data_token(name, ch, sample_tokens[i + 1]) if i + 1 < len(frames) else ""})
    t.scene.append({"token": token("scene", name), "log_token": log_token, "nbr_samples": len(frames),
                    "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
                    "name": name, "description": f"startrack scene {name}"})
    _add_annotations(t, scene)


def _calibrated_sensor(t: _Tables, scene_name: str, channel: str, modality: str, sensor_to_ego: np.ndarray,
                       intrinsic: list) -> str:
    tok = token("calibrated_sensor", scene_name, channel)
    t.calibrated_sensor.append({
        "token": tok, "sensor_token": t.add_sensor(channel, modality),
        "translation": np.asarray(sensor_to_ego[:3, 3], dtype=float).tolist(),
        "rotation": matrix_to_quat(sensor_to_ego[:3, :3]).tolist(), "camera_intrinsic": intrinsic})
    return tok


def _sample_dir(channel: str) -> str:
    """samples/<channel> as in nuScenes where the camera name is a plain identifier, else its sensor token."""
    return channel if re.fullmatch(r"[A-Za-z0-9_]{1,64}", channel) else sensor_token(channel)


def _sample_data_token(scene_name: str, channel: str, sample_token: str) -> str:
    return token("sample_data", scene_name, channel, sample_token)


def _add_annotations(t: _Tables, scene: Scene) -> None:
    """One sample_annotation per box, linked prev/next along its instance; one instance record each."""
    if scene.annotations is None:
        return
    tracks: dict[str, list[tuple[str, Box]]] = {}  # instance -> [(sample token, box)] in time order
    for fr in scene.frames:
        for j, box in enumerate(scene.annotations.get(fr.token, [])):
            track = tracks.setdefault(box.instance, [])
            # The devkit links an instance's annotations into one chain of one category.
            if track and track[-1][0] == fr.token:
                raise InputError(scene.root / "annotations.json", f"frames.{fr.token}[{j}].instance",
                                 f"instance {box.instance!r} appears twice in this frame")
            if track and track[0][1].category != box.category:
                raise InputError(scene.root / "annotations.json", f"frames.{fr.token}[{j}].category",
                                 f"instance {box.instance!r} was {track[0][1].category!r} in earlier frames")
            track.append((fr.token, box))
    for instance, track in tracks.items():
        inst_token = instance_token(scene.name, instance)
        ann_tokens = [token("sample_annotation", scene.name, instance, s) for s, _ in track]
        for j, (sample_token, box) in enumerate(track):
            t.sample_annotation.append({
                "token": ann_tokens[j], "sample_token": sample_token, "instance_token": inst_token,
                "visibility_token": VISIBILITY[-1][0] if box.num_pts > 0 else VISIBILITY[0][0],
                "attribute_tokens": [token("attribute", _attribute(box))],
                "translation": np.asarray(box.translation, dtype=float).tolist(),
                "size": np.asarray(box.size, dtype=float).tolist(),
                "rotation": np.asarray(box.rotation, dtype=float).tolist(),
                # The devkit drops ground truth with num_lidar_pts + num_radar_pts == 0, as our num_pts == 0.
                "num_lidar_pts": int(box.num_pts), "num_radar_pts": 0,
                "prev": ann_tokens[j - 1] if j else "",
                "next": ann_tokens[j + 1] if j + 1 < len(track) else ""})
        t.instance.append({"token": inst_token, "category_token": token("category", CATEGORY_OF_CLASS[box.category]),
                           "nbr_annotations": len(track), "first_annotation_token": ann_tokens[0],
                           "last_annotation_token": ann_tokens[-1]})


def _attribute(box: Box) -> str:
    moving = float(np.hypot(*box.velocity)) >= MOVING_SPEED
    if box.category == "pedestrian":
        return "pedestrian.moving" if moving else "pedestrian.standing"
    if box.category in ("bicycle", "motorcycle"):
        return "cycle.with_rider" if moving else "cycle.without_rider"
    return "vehicle.moving" if moving else "vehicle.stopped"


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.symlink(src.resolve(), dst)
    except OSError:
        shutil.copyfile(src, dst)


def _write_blank_map(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", np.zeros((1, 1), dtype=np.uint8))
    assert ok
    path.write_bytes(buf.tobytes())
