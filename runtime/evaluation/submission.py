"""The nuScenes tracking submission: writing it, reading it, and refusing anything the official evaluator
would reject or silently mis-score (a `num_pts` field, a missing frame, more than 500 boxes a frame)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from runtime.core.atomic_io import write_json_atomic
from runtime.core.errors import InputError
from runtime.core.fields import ROOT_FIELD, is_number, key_name, number_problem, printable
from runtime.core.strict_json import load_json
from runtime.scenes.nuscenes_names import TRACKING_CLASSES

BOX_KEYS = ("sample_token", "translation", "size", "rotation", "velocity",
            "tracking_id", "tracking_name", "tracking_score")
META_KEYS = ("use_camera", "use_lidar", "use_radar", "use_map", "use_external")
DEFAULT_META = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": False}
MAX_BOXES_PER_FRAME = 500  # tracking_nips_2019's max_boxes_per_sample
QUATERNION_NORM_TOL = 1e-3
_VECTOR_LENGTHS = {"translation": 3, "size": 3, "rotation": 4, "velocity": 2}

# The devkit reads `num_pts` from predictions too and then drops every box whose value is 0,
# so a tracker that copies its visibility proxy in gets scored as if it had emitted nothing.
_NUM_PTS_PROBLEM = ("not part of the tracking format: the nuScenes devkit filters predictions on it "
                    "(num_pts == 0 boxes are dropped), which can silently zero AMOTA; remove it")


def write_submission(path: str | Path, results: Mapping[str, Iterable[Mapping]], meta: dict | None = None) -> dict:
    """Validate and write {"meta", "results"} atomically; numpy arrays and scalars become plain JSON numbers.

    Returns the plain object that was written."""
    obj = {"meta": dict(DEFAULT_META if meta is None else meta),
           "results": {str(token): [_plain_box(b) for b in boxes] for token, boxes in results.items()}}
    validate_submission(obj, path)
    write_json_atomic(path, obj)
    return obj


def read_submission(path: str | Path, expected_tokens: Iterable[str] | None = None) -> dict:
    """Load and validate a submission file; raises InputError naming the file and the field."""
    path = Path(path)
    obj = load_json(path, file_field="<file>", json_field="<file>")
    validate_submission(obj, path, expected_tokens)
    return obj


def merge_results(parts: Iterable[tuple[str | Path, Mapping]]) -> dict:
    """(source, {token: boxes}) parts -> one {token: boxes}, tokens in sorted order, so that the same frames give
    the same bytes however they were split into parts; a token in two parts is refused, naming both."""
    merged, origin = {}, {}
    for source, results in parts:
        for token, boxes in results.items():
            if token in origin:
                raise InputError(source, f"results.{key_name(token)}", f"frame also in {origin[token]}")
            origin[token] = source
            merged[token] = boxes
    return {token: merged[token] for token in sorted(merged)}


def read_submissions(paths: Iterable[str | Path]) -> dict:
    """Several submission files (e.g. shards of one split) -> one submission: their meta, which must be the same
    in every part, and the results merged by merge_results."""
    parts = [(p, read_submission(p)) for p in paths]
    first_path, first = parts[0]
    for path, sub in parts[1:]:
        for key in sorted(set(first["meta"]) | set(sub["meta"])):
            if sub["meta"].get(key) != first["meta"].get(key):
                raise _error(path, f"meta.{key}", f"{sub['meta'].get(key)!r} here but {first['meta'].get(key)!r} in "
                             f"{first_path}: parts of one submission must have the same meta")
    return {"meta": parts[0][1]["meta"], "results": merge_results((p, sub["results"]) for p, sub in parts)}


def validate_submission(obj, source: str | Path, expected_tokens: Iterable[str] | None = None) -> None:
    """Check `obj` against the nuScenes tracking submission format.

    expected_tokens: when given, every one of them must be a key of results and no other key may be."""
    if not isinstance(obj, dict):
        raise _error(source, ROOT_FIELD, "expected a JSON object with 'meta' and 'results'")
    for key in obj:
        if key not in ("meta", "results"):
            raise _error(source, key_name(key), "unknown field, expected only 'meta' and 'results'")
    _validate_meta(obj.get("meta"), source)
    results = obj.get("results")
    if not isinstance(results, dict):
        raise _error(source, "results", "missing or not an object mapping frame token -> list of boxes")
    if expected_tokens is not None:
        expected = list(expected_tokens)
        expected_set = set(expected)
        for token in expected:
            if token not in results:
                raise _error(source, f"results.{key_name(token)}", "frame missing: every frame token must be present "
                                                         "(an empty list where nothing is tracked)")
        for token in results:
            if token not in expected_set:
                raise _error(source, f"results.{key_name(token)}", "unknown frame token (not a frame of these scenes)")
    for token, boxes in results.items():
        where = f"results.{key_name(token)}"
        if not isinstance(boxes, list):
            raise _error(source, where, "expected a list of boxes")
        if len(boxes) > MAX_BOXES_PER_FRAME:
            raise _error(source, where, f"{len(boxes)} boxes, at most {MAX_BOXES_PER_FRAME} a frame allowed")
        ids = set()
        for i, box in enumerate(boxes):
            _validate_box(box, token, source, f"{where}[{i}]")
            if box["tracking_id"] in ids:
                raise _error(source, f"{where}[{i}].tracking_id",
                             f"{box['tracking_id']!r:.80} appears twice in this frame")
            ids.add(box["tracking_id"])


def _validate_meta(meta, source) -> None:
    if not isinstance(meta, dict):
        raise _error(source, "meta", "missing or not an object")
    for key in META_KEYS:
        if not isinstance(meta.get(key), bool):
            raise _error(source, f"meta.{key}", "missing or not a boolean")


def _validate_box(box, token: str, source, where: str) -> None:
    if not isinstance(box, dict):
        raise _error(source, where, "expected an object")
    for key in box:
        if key == "num_pts":
            raise _error(source, f"{where}.num_pts", _NUM_PTS_PROBLEM)
        if key not in BOX_KEYS:
            raise _error(source, f"{where}.{key_name(key)}", f"unknown field, a box has exactly {list(BOX_KEYS)}")
    for key in BOX_KEYS:
        if key not in box:
            raise _error(source, f"{where}.{key}", "missing")
    if box["sample_token"] != token:
        raise _error(source, f"{where}.sample_token",
                     f"{box['sample_token']!r:.80} does not match the frame token {token!r:.80} it is listed under")
    for key, n in _VECTOR_LENGTHS.items():
        v = box[key]
        if not (isinstance(v, list) and len(v) == n and all(is_number(x) for x in v)):
            raise _error(source, f"{where}.{key}", f"expected a list of {n} numbers")
        problem = next(filter(None, map(number_problem, v)), None)  # finite, and far from float32 overflow
        if problem:
            raise _error(source, f"{where}.{key}", f"not finite or out of range: {problem}")
    if not all(x > 0 for x in box["size"]):
        raise _error(source, f"{where}.size", f"every extent must be > 0, got {box['size']}")
    norm = math.sqrt(sum(x * x for x in box["rotation"]))
    if abs(norm - 1.0) > QUATERNION_NORM_TOL:
        raise _error(source, f"{where}.rotation",
                         f"not a unit quaternion [qw, qx, qy, qz]: norm {norm:.6g}")
    if not isinstance(box["tracking_id"], str) or not box["tracking_id"]:
        raise _error(source, f"{where}.tracking_id", "expected a non-empty string")
    if box["tracking_name"] not in TRACKING_CLASSES:
        raise _error(source, f"{where}.tracking_name",
                     f"{box['tracking_name']!r:.40} is not one of {list(TRACKING_CLASSES)}")
    score = box["tracking_score"]
    if number_problem(score) or not 0.0 <= score <= 1.0:  # compares an integer of any size exactly
        raise _error(source, f"{where}.tracking_score", f"expected a finite number in [0, 1], got {score!r:.40}")


def _error(source, field: str, problem: str) -> InputError:
    """The field holds the user's frame tokens and keys: escaped, so that the message stays one line."""
    return InputError(source, printable(field), problem)


def _plain_box(box: Mapping) -> dict:
    """Numpy arrays and scalars -> lists and Python numbers; other keys pass through for the validator to judge."""
    out = {}
    for key, value in box.items():
        if isinstance(value, np.ndarray):
            value = value.tolist()
        elif isinstance(value, (list, tuple)):
            value = [v.item() if isinstance(v, np.generic) else v for v in value]
        elif isinstance(value, np.generic):
            value = value.item()
        out[key] = value
    return out
