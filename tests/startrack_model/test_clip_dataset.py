"""Clip targets: a hand-built scene whose one visible car lands at a known ego-frame code; hidden and
out-of-range objects are left out; clips are the windows of consecutive frames."""

import numpy as np
import pytest
from small_model_setup import EGO_TO_CAM_FORWARD, SMALL

from runtime.core.errors import InputError
from runtime.core.geometry import make_transform, yaw_to_matrix, yaw_to_quat
from runtime.scenes.reader import read_scene
from runtime.scenes.scene import Box, Camera, Frame
from runtime.scenes.writer import SceneWriter
from runtime.tracking.preprocess import preprocess_frame
from startrack_model.clip_dataset import ClipDataset, find_scenes, frame_targets, load_training_scenes

# Ego at world (10, 5, 0) facing +y (yaw 90 degrees): ego x = world y, ego y = -world x.
EGO_TO_WORLD = make_transform(yaw_to_matrix(np.pi / 2), [10.0, 5.0, 0.0])


def box(instance, category, xyz, yaw=np.pi / 2, velocity=(0.0, 5.0), num_pts=10):
    return Box(instance, category, np.array(xyz, float), np.array([2.0, 4.5, 1.5]), yaw_to_quat(yaw),
               np.array(velocity, float), num_pts)


BOXES = [
    box("car", "car", [10.0, 25.0, 1.0]),  # 20 m ahead, heading the same way as the ego, 5 m/s forward
    box("hidden", "pedestrian", [12.0, 15.0, 0.5], num_pts=0),  # no points: not visible
    box("far", "truck", [10.0, 65.0, 1.0]),  # 60 m ahead: outside pc_range x
    box("high", "bus", [10.0, 15.0, 3.5]),  # z 3.5 m: outside pc_range z (max 3)
    box("bike", "bicycle", [0.0, 5.0, 0.5], yaw=0.0, velocity=(0.0, 0.0)),  # 10 m to the ego's left
]


def write_scene(root, frames=3, annotations=True):
    k = np.array([[48.0, 0, 48.0], [0, 48.0, 32.0], [0, 0, 1]])
    cam_to_ego = np.linalg.inv(EGO_TO_CAM_FORWARD)
    back = make_transform(yaw_to_matrix(np.pi), [0, 0, 0]) @ cam_to_ego
    cameras = {"CAM_FRONT": Camera("CAM_FRONT", 96, 64, k, cam_to_ego), "CAM_BACK": Camera("CAM_BACK", 96, 64, k, back)}
    rng = np.random.default_rng(0)
    with SceneWriter(root) as w:
        frame_list = []
        for i in range(frames):
            images = {c: w.write_image(f"{c}/{i}.png", rng.integers(0, 256, (64, 96, 3), dtype=np.uint8))
                      for c in cameras}
            frame_list.append(Frame(f"t{i}", 1_000_000 + 500_000 * i, EGO_TO_WORLD, images))
        w.set_scene("hand", cameras, frame_list)
        if annotations:
            w.set_annotations({f.token: BOXES for f in frame_list})
    return root


def test_targets_are_ego_frame_codes_of_visible_in_range_boxes():
    t = frame_targets(BOXES, EGO_TO_WORLD, SMALL.pc_range)
    assert t.instances == ("car", "bike")
    np.testing.assert_array_equal(t.labels, [0, 5])
    logs = np.log([2.0, 4.5, 1.5])
    expected = np.array([[20.0, 0.0, 1.0, *logs, 0.0, 1.0, 5.0, 0.0],  # yaw 0 in the ego frame, velocity forward
                         [0.0, 10.0, 0.5, *logs, -1.0, 0.0, 0.0, 0.0]], np.float32)  # yaw -90 degrees
    assert t.boxes.dtype == np.float32
    np.testing.assert_allclose(t.boxes, expected, atol=1e-5)


def test_a_frame_without_visible_objects_has_empty_targets():
    t = frame_targets([BOXES[1]], EGO_TO_WORLD, SMALL.pc_range)
    assert len(t) == 0 and t.boxes.shape == (0, 10) and t.labels.shape == (0,)


def test_clips_are_windows_of_consecutive_frames_with_graph_inputs(tmp_path):
    scenes = load_training_scenes(write_scene(tmp_path / "hand", frames=4))
    ds = ClipDataset(scenes, SMALL, clip_len=3)
    assert len(ds) == 2
    clip = ds[1]
    assert [f.timestamp_us for f in clip] == [1_500_000, 2_000_000, 2_500_000]
    images, ego_to_img = preprocess_frame(scenes[0], scenes[0].frames[1], SMALL.to_dict())
    np.testing.assert_array_equal(clip[0].images, images)
    np.testing.assert_array_equal(clip[0].ego_to_img, ego_to_img)
    np.testing.assert_array_equal(clip[0].ego_to_world, EGO_TO_WORLD)
    assert clip[2].targets.instances == ("car", "bike")


def test_data_folder_of_scenes_and_its_errors(tmp_path):
    write_scene(tmp_path / "data" / "b")
    write_scene(tmp_path / "data" / "a")
    assert [p.name for p in find_scenes(tmp_path / "data")] == ["a", "b"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no scene directories"):
        find_scenes(tmp_path / "empty")
    with pytest.raises(InputError, match="not a directory"):
        find_scenes(tmp_path / "missing")
    with pytest.raises(InputError, match="training needs ground truth"):
        load_training_scenes(write_scene(tmp_path / "bare", annotations=False))
    with pytest.raises(InputError, match="no scene has 4 frames"):
        ClipDataset([read_scene(tmp_path / "data" / "a")], SMALL, clip_len=4)
