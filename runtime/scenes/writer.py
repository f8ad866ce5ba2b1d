"""The atomic writer of scene directories: the whole scene appears under its name, or nothing does."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np

from runtime.core.atomic_io import atomic_dir
from runtime.scenes.scene import ANNOTATIONS_FORMAT, IMAGE_SUFFIXES, SCENE_FORMAT, Box


def _box_json(b: Box) -> dict:
    return {"instance": b.instance, "category": b.category,
            "translation": [float(x) for x in b.translation], "size": [float(x) for x in b.size],
            "rotation": [float(x) for x in b.rotation], "velocity": [float(x) for x in b.velocity],
            "num_pts": int(b.num_pts)}


class SceneWriter:
    """Write a scene directory into a temp folder beside `out_dir`; it appears under its name only when complete."""

    def __init__(self, out_dir: str | Path):
        self.out_dir = Path(out_dir)
        self._scene = None
        self._annotations = None

    def __enter__(self) -> "SceneWriter":
        self._ctx = atomic_dir(self.out_dir)
        self._tmp = self._ctx.__enter__()
        return self

    def write_image(self, rel_path: str, image: np.ndarray, jpeg_quality: int = 90) -> str:
        suffix = Path(rel_path).suffix.lower()
        assert suffix in IMAGE_SUFFIXES, rel_path
        params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if suffix != ".png" else []
        ok, buf = cv2.imencode(suffix, image, params)
        assert ok, rel_path
        target = self._tmp / rel_path
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(buf.tobytes())
        return rel_path

    def copy_image(self, rel_path: str, src_path: str | Path) -> str:
        """Copy an already-encoded JPEG/PNG byte for byte (re-encoding a JPEG would lose quality)."""
        assert Path(rel_path).suffix.lower() in IMAGE_SUFFIXES, rel_path
        target = self._tmp / rel_path
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src_path, target)
        return rel_path

    def set_scene(self, name: str, cameras: dict, frames: list, lidar_to_ego: np.ndarray | None = None) -> None:
        """lidar_to_ego [4, 4]: the LiDAR's extrinsic; None writes the identity (a LiDAR at the ego origin)."""
        lidar = np.eye(4) if lidar_to_ego is None else np.asarray(lidar_to_ego, dtype=float)
        self._scene = {
            "format": SCENE_FORMAT, "name": name, "lidar_to_ego": lidar.tolist(),
            "cameras": {n: {"width": int(c.width), "height": int(c.height),
                            "intrinsic": np.asarray(c.intrinsic, dtype=float).tolist(),
                            "cam_to_ego": np.asarray(c.cam_to_ego, dtype=float).tolist()}
                        for n, c in cameras.items()},
            "frames": [{"token": fr.token, "timestamp_us": int(fr.timestamp_us),
                        "ego_to_world": np.asarray(fr.ego_to_world, dtype=float).tolist(),
                        "images": dict(fr.images)} for fr in frames],
        }

    def set_annotations(self, annotations: dict) -> None:
        self._annotations = {"format": ANNOTATIONS_FORMAT,
                             "frames": {tok: [_box_json(b) for b in boxes] for tok, boxes in annotations.items()}}

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            assert self._scene is not None, "SceneWriter: set_scene() was never called"
            (self._tmp / "scene.json").write_text(json.dumps(self._scene, indent=1))
            if self._annotations is not None:
                (self._tmp / "annotations.json").write_text(json.dumps(self._annotations, indent=1))
        return self._ctx.__exit__(exc_type, exc, tb)
