"""The versions of the artifacts manifest (startrack.artifacts/1 to /5): what each states, and what
export writes now. docs/formats.md describes them."""

from __future__ import annotations

FORMAT_1, FORMAT_2, FORMAT_3 = "startrack.artifacts/1", "startrack.artifacts/2", "startrack.artifacts/3"
FORMAT_4, FORMAT_5 = "startrack.artifacts/4", "startrack.artifacts/5"
# what export writes: /4 + the tracker's score_range_scale (/4: /3 + nms_radius; /3: /2 + each graph's precision
# and the calibration of the int8 ones; /2: /1 + max_tracks)
MANIFEST_FORMAT = FORMAT_5
MANIFEST_FORMATS = (FORMAT_1, FORMAT_2, FORMAT_3, FORMAT_4, FORMAT_5)  # what the runtime reads
# The lifecycle fields each format states; a field a format lacks reads as TrackerThresholds' default (/1 had no
# table size, /1 to /3 no duplicate suppression: MUTR3D's lifecycle, nms_radius 0; /1 to /4 report the plain
# score, score_range_scale 0).
THRESHOLD_FIELDS = {FORMAT_1: ("birth", "keep", "max_misses"),
                    FORMAT_2: ("birth", "keep", "max_misses", "max_tracks"),
                    FORMAT_3: ("birth", "keep", "max_misses", "max_tracks"),
                    FORMAT_4: ("birth", "keep", "max_misses", "max_tracks", "nms_radius"),
                    FORMAT_5: ("birth", "keep", "max_misses", "max_tracks", "nms_radius", "score_range_scale")}
# formats whose graphs state a precision and whose top level a calibration
WITH_PRECISION = (FORMAT_3, FORMAT_4, FORMAT_5)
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
CALIBRATION_KEYS = ("scenes", "frames", "method", "sha256")
