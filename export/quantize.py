"""The int8 variant: static QDQ quantisation (per-channel int8 weights, uint8 activations) of the backbone graph
with onnxruntime.quantization, calibrated on scene frames that pass through the runtime's own preprocessing, so
calibration sees exactly the bytes the graph is fed at inference."""

from __future__ import annotations

import hashlib
import logging
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

from runtime.core.errors import InputError
from runtime.scenes.reader import read_scene
from runtime.scenes.scene import Scene
from runtime.scenes.scene_dirs import find_scene_dirs
from runtime.tracking.preprocess import camera_order, preprocess_frame

DEFAULT_CALIBRATION_FRAMES = 32
CALIBRATION_METHOD = "minmax"  # the recorded name of CalibrationMethod.MinMax
# Only the backbone is quantised. The decoder in int8 (the same QDQ recipe, calibrated on backbone features of
# the calibration scenes) measured slower than fp32 on the tiny preset, onnxruntime 1.32, 2 threads, medians of
# 20 interleaved runs: 0.95x at T = 0 and 0.87x at T = 50 (its matrices are small; the Q/DQ pairs cost more than
# the int8 matmuls save). The backbone measured 1.77x faster.
QUANTIZED_GRAPHS = ("backbone",)
# MinMax keeps every intermediate tensor of every calibration frame before it reduces them; onnxruntime's
# CalibStridedMinMax folds the ranges every `stride` frames, so memory stays that of a few frames (the
# backbone's activations of one tiny frame are tens of MB, of a paper-preset frame GBs). (Its other option,
# CalibMaxIntermediateOutputs, drops each full batch unreduced in onnxruntime 1.32.)
_MAX_STRIDE = 4


@dataclass(frozen=True)
class CalibrationSet:
    """The frames to calibrate on: (scene, frame index) picks, and what the manifest records of them."""

    scenes: tuple  # (Scene, ...) in the order of their directories' paths
    picks: tuple  # ((scene index, frame index), ...)

    def record(self) -> dict:
        """The manifest's `calibration` entry: scene names, frame count, method and the data's identity."""
        return {"scenes": [s.name for s in self.scenes], "frames": len(self.picks), "method": CALIBRATION_METHOD,
                "sha256": self.sha256()}

    def sha256(self) -> str:
        """sha256 over the calibration input as files: scene by scene, its scene.json, then the image files of
        the frames used (in camera order); the same scenes and frame count always give the same hash."""
        h = hashlib.sha256()
        for i, scene in enumerate(self.scenes):
            h.update((scene.root / "scene.json").read_bytes())
            for s, f in self.picks:
                if s == i:
                    for cam in camera_order(scene):
                        h.update(scene.image_path(scene.frames[f], cam).read_bytes())
        return h.hexdigest()


def read_calibration(calibrate: str | Path, max_frames: int = DEFAULT_CALIBRATION_FRAMES) -> CalibrationSet:
    """The calibration scenes under `calibrate` (a scene directory or a folder of them) and at most max_frames
    of their frames, taken in turn from each scene (frame 0 of every scene, then frame 1, ...)."""
    if max_frames < 1:
        raise InputError("<command line>", "--calibration-frames", f"expected an integer >= 1, got {max_frames}")
    try:
        dirs = find_scene_dirs([calibrate])
    except InputError as e:
        raise InputError(calibrate, "--calibrate", f"no calibration scenes: {e.problem}") from None
    scenes = tuple(read_scene(d) for d in dirs)
    names = [s.name for s in scenes]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InputError(calibrate, "--calibrate", f"scene name {dup!r} is used twice")
    picks = []
    for f in range(max(len(s.frames) for s in scenes)):
        picks.extend((i, f) for i, s in enumerate(scenes) if f < len(s.frames))
    picks = picks[:max_frames]
    used = sorted({i for i, _ in picks})  # a scene none of whose frames is used is not recorded
    renumber = {old: new for new, old in enumerate(used)}
    return CalibrationSet(tuple(scenes[i] for i in used), tuple((renumber[i], f) for i, f in picks))


class _FrameReader(CalibrationDataReader):
    """The backbone's feeds, preprocessed one frame at a time, over the range of picks that onnxruntime's
    strided calibration asks for (set_range)."""

    def __init__(self, calibration: CalibrationSet, config: dict, progress=None):
        self._calibration, self._config, self._progress = calibration, config, progress
        self.set_range(0, len(calibration.picks))

    def __len__(self) -> int:
        return len(self._calibration.picks)

    def set_range(self, start_index: int, end_index: int) -> None:
        self._feeds = self._frames(self._calibration.picks[start_index:end_index])

    def _frames(self, picks):
        for s, f in picks:
            scene: Scene = self._calibration.scenes[s]
            images, _ = preprocess_frame(scene, scene.frames[f], self._config)  # uint8 [V, H, W, 3]
            yield {"images": images}
            if self._progress is not None:
                self._progress()

    def get_next(self):
        return next(self._feeds, None)


def _stride(frames: int) -> int:
    """The largest divisor of `frames` up to _MAX_STRIDE (onnxruntime needs the count divisible by it)."""
    return max(d for d in range(1, _MAX_STRIDE + 1) if frames % d == 0)


def quantize_graph(fp32_path: Path, out_path: Path, calibration: CalibrationSet, config: dict,
                   progress=None) -> None:
    """fp32 backbone ONNX -> static QDQ int8 ONNX at out_path (which may be fp32_path itself)."""
    with tempfile.TemporaryDirectory(prefix="startrack-quant-") as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        # symbolic shape inference and onnxruntime's basic fusions, as onnxruntime recommends before quantising
        quant_pre_process(str(fp32_path), str(prepared))
        # A BatchNormalization that cannot fold into a DeformConv (which stays fp32) makes the quantiser warn that
        # its per-channel axis does not exist, and leave it fp32; that is the intent, not the user's concern.
        root, level = logging.getLogger(), logging.getLogger().level
        root.setLevel(logging.ERROR)
        try:
            quantize_static(str(prepared), str(Path(tmp) / "int8.onnx"),
                            _FrameReader(calibration, config, progress), quant_format=QuantFormat.QDQ,
                            per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            calibrate_method=CalibrationMethod.MinMax,
                            extra_options={"CalibStridedMinMax": _stride(len(calibration.picks))})
        finally:
            root.setLevel(level)
        shutil.move(str(Path(tmp) / "int8.onnx"), str(out_path))  # /tmp may be another file system
