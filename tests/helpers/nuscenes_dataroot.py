"""A small valid nuScenes dataroot for the importer's refusal tests: one scene of three keyframes, two cameras,
a moving car and a pedestrian seen twice, written by our own table builder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from runtime.core.geometry import make_transform, yaw_to_quat
from runtime.evaluation.nuscenes_tables import VERSION, build_tables
from runtime.scenes.reader import read_scene
from runtime.scenes.scene import Box, Camera, Frame
from runtime.scenes.writer import SceneWriter

SCENE = "scene-rf"
CAMS = ("CAM_FRONT", "CAM_BACK")
W, H = 8, 6
N_FRAMES = 3
K = [[5.0, 0.0, 4.0], [0.0, 5.0, 3.0], [0.0, 0.0, 1.0]]
OPTICAL = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # camera axes in a forward-looking ego frame


def write_scene(out: Path) -> None:
    rng = np.random.default_rng(0)
    cameras = {c: Camera(c, W, H, np.array(K), make_transform(OPTICAL, [1.0, 0.1 * i, 1.5]))
               for i, c in enumerate(CAMS)}
    frames, annotations = [], {}
    with SceneWriter(out) as w:
        for f in range(N_FRAMES):
            images = {c: w.write_image(f"img/{c}/{f}.{'jpg' if i else 'png'}",
                                       rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
                      for i, c in enumerate(CAMS)}
            frames.append(Frame(f"sample-{f}", 1_533_000_000_000_000 + 500_000 * f,
                                make_transform(np.eye(3), [500.0 + f, -300.0, 0.3]), images))
            boxes = [Box("car-1", "car", np.array([510.0 + 2.0 * f, -300.0, 0.8]), np.array([1.8, 4.2, 1.5]),
                         yaw_to_quat(0.3), np.array([4.0, 0.0]), 30)]
            if f < 2:
                boxes.append(Box("ped-1", "pedestrian", np.array([505.0, -295.0 + 0.6 * f, 0.9]),
                                 np.array([0.6, 0.6, 1.7]), yaw_to_quat(1.0), np.array([0.0, 1.2]), 5))
            annotations[frames[-1].token] = boxes
        w.set_scene(SCENE, cameras, frames, make_transform(np.eye(3), [0.9, 0.0, 1.8]))
        w.set_annotations(annotations)


def build_dataroot(root: Path) -> Path:
    """root/scene (the scene) and root/nuscenes (its tables, images linked to the scene's) -> the dataroot."""
    write_scene(root / "scene")
    return build_tables([read_scene(root / "scene")], root / "nuscenes")


def table_path(dataroot: Path, table: str) -> Path:
    return Path(dataroot) / VERSION / f"{table}.json"


def load_table(dataroot: Path, table: str):
    return json.loads(table_path(dataroot, table).read_text())


def save_table(dataroot: Path, table: str, value) -> None:
    table_path(dataroot, table).write_text(json.dumps(value))


def record_index(dataroot: Path, table: str, role: str = "first") -> int:
    """The position of the record a case edits: "first", or for role a channel (CAM_FRONT, LIDAR_TOP) the
    calibrated_sensor of that channel, its first keyframe sample_data, or the ego pose of that keyframe."""
    records = load_table(dataroot, table)
    if role == "first":
        return 0
    sensors = {s["token"]: s["channel"] for s in load_table(dataroot, "sensor")}
    channel = {c["token"]: sensors[c["sensor_token"]] for c in load_table(dataroot, "calibrated_sensor")}
    if table == "calibrated_sensor":
        return next(i for i, r in enumerate(records) if channel[r["token"]] == role)
    data = load_table(dataroot, "sample_data")
    j = next(i for i, r in enumerate(data) if r["is_key_frame"] and channel[r["calibrated_sensor_token"]] == role)
    if table == "sample_data":
        return j
    assert table == "ego_pose", table
    return next(i for i, r in enumerate(records) if r["token"] == data[j]["ego_pose_token"])


def edit_record(dataroot: Path, table: str, role: str, change) -> str:
    """change(record) on the record record_index picks, saved -> that record's token."""
    records = load_table(dataroot, table)
    rec = records[record_index(dataroot, table, role)]
    change(rec)
    save_table(dataroot, table, records)
    return rec.get("token")
