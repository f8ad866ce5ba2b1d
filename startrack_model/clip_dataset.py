"""Training clips: runs of consecutive frames of annotated scenes, each frame with its graph inputs (the same
preprocessing as inference) and its ground truth as box codes in that frame's ego frame."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.core.errors import InputError
from runtime.core.geometry import boxes_world_to_ego, quat_to_yaw
from runtime.scenes.nuscenes_names import TRACKING_CLASSES
from runtime.scenes.reader import read_scene
from runtime.scenes.scene import Box, Scene
from runtime.tracking.model_config import BOX_CODE_SIZE, ModelConfig
from runtime.tracking.preprocess import (DEFAULT_DECODE, check_camera_count, frame_projections, model_to_world,
                                         preprocess_frame)


@dataclass(frozen=True)
class FrameTargets:
    """The objects the model should find in one frame, rows in annotation order."""

    boxes: np.ndarray  # [M, 10] float32 [cx, cy, cz, log w, log l, log h, sin, cos, vx, vy], ego frame, metres
    labels: np.ndarray  # [M] int64 index into TRACKING_CLASSES
    instances: tuple[str, ...]  # [M] annotation instance tokens: what a track query keeps across frames

    def __len__(self) -> int:
        return len(self.instances)


@dataclass(frozen=True)
class ClipFrame:
    images: np.ndarray  # [V, H, W, 3] uint8 RGB at the model's input size
    ego_to_img: np.ndarray  # [V, 4, 4] float32
    ego_to_world: np.ndarray  # [4, 4] float64
    timestamp_us: int
    targets: FrameTargets
    index: int = -1  # the frame's place in ClipDataset.frame_keys (the feature cache's row)


def frame_targets(boxes: list[Box], ego_to_world: np.ndarray, pc_range) -> FrameTargets:
    """World-frame annotations -> box codes in the model frame (ego_to_world: that frame's pose). Kept: boxes with
    points (num_pts > 0, what a camera can see) whose centre lies strictly inside pc_range in x, y and z (the only
    centres the sigmoid head can reach)."""
    visible = [b for b in boxes if b.num_pts > 0]
    if not visible:
        return FrameTargets(np.zeros((0, BOX_CODE_SIZE), np.float32), np.zeros(0, np.int64), ())
    center = np.stack([b.translation for b in visible])  # [M, 3]
    yaw = quat_to_yaw(np.stack([b.rotation for b in visible]))  # [M]
    velocity = np.stack([b.velocity for b in visible])  # [M, 2]
    center, yaw, velocity = boxes_world_to_ego(ego_to_world, center, yaw, velocity)
    size = np.stack([b.size for b in visible])  # [M, 3] w, l, h
    code = np.concatenate([center, np.log(size), np.sin(yaw)[:, None], np.cos(yaw)[:, None], velocity],
                          axis=1)  # [M, 10]
    lo, hi = np.asarray(pc_range[:3]), np.asarray(pc_range[3:])
    keep = np.all((center > lo) & (center < hi), axis=1)
    labels = np.array([TRACKING_CLASSES.index(b.category) for b in visible], dtype=np.int64)
    return FrameTargets(code[keep].astype(np.float32), labels[keep],
                        tuple(b.instance for b, k in zip(visible, keep) if k))


def find_scenes(data: str | Path) -> list[Path]:
    """DIR itself when it is a scene directory, else its sub-directories holding scene.json, sorted by name."""
    data = Path(data)
    if not data.is_dir():
        raise InputError(data, "--data", "not a directory")
    if (data / "scene.json").is_file():
        return [data]
    found = sorted(p for p in data.iterdir() if (p / "scene.json").is_file())
    if not found:
        raise InputError(data, "--data", "no scene directories (<name>/scene.json) found")
    return found


def load_training_scenes(data: str | Path) -> list[Scene]:
    """Every scene under `data`, validated; each must carry annotations. Images are decoded when a clip is read."""
    scenes = [read_scene(p, check_images=False) for p in find_scenes(data)]
    for s in scenes:
        if s.annotations is None:
            raise InputError(s.root / "annotations.json", "file", "not found (training needs ground truth)")
    return scenes


class ClipDataset:
    """Every window of clip_len consecutive frames of every scene (stride 1); item i -> [ClipFrame] * clip_len."""

    def __init__(self, scenes: list[Scene], config: ModelConfig, clip_len: int = 3, decode: str = DEFAULT_DECODE):
        """skip_images (set later, e.g. by the feature cache): frame index -> True when its images need no decode.
        decode: preprocess_frame's, so that training sees the pixels inference will."""
        assert clip_len >= 1
        for scene in scenes:  # refused here, before a model is built or a line printed
            check_camera_count(scene, config.num_cams)
        self.scenes = scenes
        self.config = config
        self.config_dict = config.to_dict()
        self.clip_len = clip_len
        self.decode = decode
        self.clips = [(si, start) for si, s in enumerate(scenes) for start in range(len(s.frames) - clip_len + 1)]
        self.offsets = np.cumsum([0] + [len(s.frames) for s in scenes])[:-1].tolist()  # first frame of each scene
        self.frame_keys = [(s.name, f.token) for s in scenes for f in s.frames]  # every frame, in index order
        self.skip_images = None
        if not self.clips:
            longest = max(len(s.frames) for s in scenes)
            raise InputError(scenes[0].root, "frames",
                             f"no scene has {clip_len} frames for a clip (the longest has {longest})")

    def __len__(self) -> int:
        return len(self.clips)

    def frame(self, scene: Scene, k: int, index: int = -1) -> ClipFrame:
        fr = scene.frames[k]
        if self.skip_images is not None and index >= 0 and self.skip_images(index):
            images, ego_to_img = None, frame_projections(scene, self.config_dict)
        else:
            images, ego_to_img = preprocess_frame(scene, fr, self.config_dict, decode=self.decode)
        pose = model_to_world(scene, fr, self.config_dict)  # the model frame: the ego's or the LiDAR's
        targets = frame_targets(scene.annotations.get(fr.token, []), pose, self.config.pc_range)
        return ClipFrame(images, ego_to_img, pose, int(fr.timestamp_us), targets, index)

    def clip_classes(self) -> list[frozenset[int]]:
        """The classes (TRACKING_CLASSES indices) among the targets of each clip's frames, clip by clip: what
        class-balanced sampling groups the clips by. Reads annotations and poses only, no image."""
        frame_labels = [[frozenset(frame_targets(s.annotations.get(fr.token, []), model_to_world(s, fr, self.config_dict),
                                                 self.config.pc_range).labels.tolist()) for fr in s.frames]
                        for s in self.scenes]
        return [frozenset().union(*frame_labels[si][start:start + self.clip_len]) for si, start in self.clips]

    def __getitem__(self, i: int) -> list[ClipFrame]:
        si, start = self.clips[i]
        return [self.frame(self.scenes[si], k, self.offsets[si] + k) for k in range(start, start + self.clip_len)]

