"""The versions of the artifacts manifest (startrack.artifacts/1 to /6): what each states, and what
export writes now. docs/formats.md describes them."""

from __future__ import annotations

FORMAT_1, FORMAT_2, FORMAT_3 = "startrack.artifacts/1", "startrack.artifacts/2", "startrack.artifacts/3"
FORMAT_4, FORMAT_5, FORMAT_6 = "startrack.artifacts/4", "startrack.artifacts/5", "startrack.artifacts/6"
# what export writes: /5 + the decoder's projection input named model_to_img (the model frame, the ego's or the
# LiDAR's, -> image) and each graph's fp32_ops (op types an int8 graph keeps in fp32); /5: /4 + the tracker's
# score_range_scale (/4: /3 + nms_radius; /3: /2 + each graph's precision
# and the calibration of the int8 ones; /2: /1 + max_tracks)
MANIFEST_FORMAT = FORMAT_6
MANIFEST_FORMATS = (FORMAT_1, FORMAT_2, FORMAT_3, FORMAT_4, FORMAT_5, FORMAT_6)  # what the runtime reads
# The lifecycle fields each format states; a field a format lacks reads as TrackerThresholds' default (/1 had no
# table size, /1 to /3 no duplicate suppression: MUTR3D's lifecycle, nms_radius 0; /1 to /4 report the plain
# score, score_range_scale 0).
THRESHOLD_FIELDS = {FORMAT_1: ("birth", "keep", "max_misses"),
                    FORMAT_2: ("birth", "keep", "max_misses", "max_tracks"),
                    FORMAT_3: ("birth", "keep", "max_misses", "max_tracks"),
                    FORMAT_4: ("birth", "keep", "max_misses", "max_tracks", "nms_radius"),
                    FORMAT_5: ("birth", "keep", "max_misses", "max_tracks", "nms_radius", "score_range_scale"),
                    FORMAT_6: ("birth", "keep", "max_misses", "max_tracks", "nms_radius", "score_range_scale")}
# formats whose graphs state a precision and whose top level a calibration
WITH_PRECISION = (FORMAT_3, FORMAT_4, FORMAT_5, FORMAT_6)
# the decoder's projection input: /1 to /5 knew only ego-frame models
PROJECTION_INPUT = {**{f: "ego_to_img" for f in (FORMAT_1, FORMAT_2, FORMAT_3, FORMAT_4, FORMAT_5)},
                    FORMAT_6: "model_to_img"}
# Numeric precision of a graph's weights and activations; /1 and /2 graphs are all fp32, uncalibrated.
PRECISIONS = ("fp32", "int8")
CALIBRATION_METHODS = ("minmax",)  # onnxruntime.quantization's CalibrationMethod.MinMax
MAX_CALIBRATION_SCENES = 10000
MANIFEST_FILE = "manifest.json"
TOP_KEYS = ("format", "graphs", "axes", "config", "thresholds", "opset", "ir_version", "versions",
            "checkpoint_sha256")
TOP_KEYS_3 = TOP_KEYS + ("calibration",)
GRAPH_KEYS = ("file", "sha256", "inputs", "outputs")
GRAPH_KEYS_3 = GRAPH_KEYS + ("precision",)
GRAPH_KEYS_6 = GRAPH_KEYS_3 + ("fp32_ops",)
CALIBRATION_KEYS = ("scenes", "frames", "method", "sha256")
