"""Property: whatever is done to a valid scene.json, annotations.json or results file (types, numbers, nesting,
keys, unicode, bytes), reading it either succeeds or raises InputError whose message is one printable line
naming the file and a field; never any other exception. Derandomised, so CI runs the same examples every time;
STARTRACK_FUZZ_EXAMPLES raises the count (scripts/fuzz_inputs.py runs thousands)."""

from __future__ import annotations

import copy
import json
import os
import struct
import tempfile
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from runtime.core.errors import InputError
from runtime.evaluation.nuscenes_tables import build_tables
from runtime.evaluation.submission import DEFAULT_META, read_submission
from runtime.scenes.reader import read_scene
from runtime.scenes.scene import Box, Camera, Frame
from runtime.scenes.writer import SceneWriter
from runtime.tracking.preprocess import preprocess_frame

EXAMPLES = int(os.environ.get("STARTRACK_FUZZ_EXAMPLES", "150"))
FUZZ = settings(derandomize=True, deadline=None, max_examples=EXAMPLES, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
CAMS = ("CAM_FRONT", "CAM_BACK")
W, H = 8, 6
CONFIG = {"num_cams": 2, "image_width": 4, "image_height": 4}
OUTCOMES: dict = {}  # (target, "ok" | field) -> count, for scripts/fuzz_inputs.py to report


class Raw:
    """Text put into the document verbatim: what json.dumps cannot write (deep nesting, huge integers,
    NaN tokens, broken syntax)."""

    def __init__(self, text: str):
        self.text = text

    def __repr__(self):
        return f"Raw({self.text[:60]!r}{'...' if len(self.text) > 60 else ''})"


class Pairs(list):
    """An object written from (key, value) pairs, so that a key can repeat."""


def dump(v) -> str:
    if isinstance(v, Raw):
        return v.text
    if isinstance(v, (Pairs, dict)):
        pairs = v if isinstance(v, Pairs) else v.items()
        return "{" + ", ".join(f"{json.dumps(k)}: {dump(x)}" for k, x in pairs) + "}"
    if isinstance(v, list):
        return "[" + ", ".join(dump(x) for x in v) + "]"
    return json.dumps(v)  # writes nan as NaN, lone surrogates as \ud800 escapes


# ---- the valid inputs ---------------------------------------------------------------------------------------

def _write_base(root: Path) -> Path:
    k = np.array([[5.0, 0, 4], [0, 5.0, 3], [0, 0, 1]])
    cam_to_ego = np.array([[0, 0, 1, 1.5], [-1, 0, 0, 0], [0, -1, 0, 1.6], [0, 0, 0, 1.0]])
    frames, ann = [], {}
    with SceneWriter(root) as w:
        for i in range(2):
            images = {c: w.write_image(f"img/{i}_{c}.png", np.full((H, W, 3), 40 * i + v, np.uint8))
                      for v, c in enumerate(CAMS)}
            pose = np.eye(4)
            pose[0, 3] = i
            frames.append(Frame(f"tok{i}", 1_000_000 + 500_000 * i, pose, images))
            ann[f"tok{i}"] = [Box("a", "car", np.array([5.0 + i, 0, 0.8]), np.array([1.9, 4.6, 1.7]),
                                  np.array([1.0, 0, 0, 0]), np.array([2.0, 0]), 10)]
        w.write_image("img/other.jpg", np.zeros((H, W, 3), np.uint8))
        w.write_image("img/bigger.png", np.zeros((H + 1, W, 3), np.uint8))
        w.set_scene("fuzz", {c: Camera(c, W, H, k, cam_to_ego) for c in CAMS}, frames)
        w.set_annotations(ann)
    img = cv2.imencode(".png", np.zeros((H, W, 3), np.uint8))[1].tobytes()
    (root / "img" / "bmp.png").write_bytes(cv2.imencode(".bmp", np.zeros((H, W, 3), np.uint8))[1].tobytes())
    ihdr = b"IHDR" + struct.pack(">IIBBBBB", 20000, 20000, 8, 2, 0, 0, 0)  # a bomb's header, valid
    (root / "img" / "bomb.png").write_bytes(img[:12] + ihdr + struct.pack(">I", zlib.crc32(ihdr)) + img[33:])
    idat = img.index(b"IDAT")
    (root / "img" / "corrupt.png").write_bytes(img[:idat + 6] + bytes([img[idat + 6] ^ 0xFF]) + img[idat + 7:])
    os.mkfifo(root / "img" / "fifo.png")
    (root / "img" / "loop.png").symlink_to("loop.png")
    return root


def _results() -> dict:
    box = {"sample_token": "tok0", "translation": [5.0, 0.0, 0.8], "size": [1.9, 4.6, 1.7],
           "rotation": [1.0, 0.0, 0.0, 0.0], "velocity": [2.0, 0.0], "tracking_id": "1",
           "tracking_name": "car", "tracking_score": 0.9}
    return {"meta": dict(DEFAULT_META), "results": {"tok0": [box], "tok1": [dict(box, sample_token="tok1")]}}


# ---- what is done to them -----------------------------------------------------------------------------------

WEIRD_NUMBERS = (0, -1, 1, 8192, 8193, 2 ** 53 + 1, 2 ** 63 - 1, -(2 ** 63), 10 ** 18, -0.0, 0.5, 1e-320,
                 1e9, 1e9 + 1, 3.4e38, 1e39, 1e308, -1e308, float("nan"), float("inf"), -float("inf"))
WEIRD_STRINGS = ("", " ", "571", "1e308", "NaN", "true", "null", "car", "pedestrian", "CAM_FRONT", "LIDAR_TOP",
                 "tok0", "tok1", "startrack.scene/1", "startrack.annotations/1", "img/0_CAM_FRONT.png",
                 "img/1_CAM_BACK.png", "img/other.jpg", "img/bigger.png", "img/bmp.png", "img/bomb.png",
                 "img/corrupt.png", "img/fifo.png", "img/loop.png", "img", "scene.json", "../scene.png",
                 "img/../img/0_CAM_BACK.png", "/etc/passwd.png", "a\x00b.png", "a\nb", "\ud800", "x\udfff.png",
                 "\u202e", "\U0001f600", "é" * 200, "x" * 300 + ".png", "a/" * 3000 + "b.png", "../" * 40 + "x")
RAW = tuple(Raw(t) for t in (
    "[" * 65 + "]" * 65, "[" * 200_000 + "]" * 200_000, '{"a":' * 100 + "0" + "}" * 100, "1" + "0" * 400,
    "-" + "9" * 5000, "9223372036854775808", "NaN", "Infinity", "-Infinity", "1e400", "-0", "1E+2", "1.0e-400",
    '"\\ud800"', '"\\udfff\\ud800"', '"\\u0000"', "{", "]", "", "tru", "[1,]", '{"a" 1}', "0x10", "'s'"))

numbers = st.one_of(st.integers(), st.floats(), st.sampled_from(WEIRD_NUMBERS))
texts = st.one_of(st.text(max_size=12), st.sampled_from(WEIRD_STRINGS))
scalars = st.one_of(st.none(), st.booleans(), numbers, texts)
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(texts, inner, max_size=4)), max_leaves=8)
# Most changes keep the kind of value (a number for a number), so that the reader gets past the first check.
TREE_OPS = ("similar",) * 5 + ("replace", "replace", "raw", "delete", "add_key", "rename_key", "duplicate_key",
                               "wrap", "stringify", "repeat_element")


def _similar(node):
    if isinstance(node, bool) or node is None:
        return scalars
    if isinstance(node, (int, float)):
        return st.one_of(numbers, st.sampled_from([node * 2, -node, node + 1e-9, node * 1e300 if node else 1e300]))
    if isinstance(node, str):
        return texts
    if isinstance(node, list) and node:
        return st.lists(_similar(node[0]), min_size=max(0, len(node) - 1), max_size=len(node) + 1)
    return values


def _paths(v, path=()):
    yield path
    if isinstance(v, dict):
        for k, x in v.items():
            yield from _paths(x, path + (k,))
    elif isinstance(v, list) and not isinstance(v, Pairs):
        for i, x in enumerate(v):
            yield from _paths(x, path + (i,))


def _get(tree, path):
    for p in path:
        tree = tree[p]
    return tree


def _set(tree, path, value):
    if not path:
        return value
    _get(tree, path[:-1])[path[-1]] = value
    return tree


def _mutate_tree(data, tree):
    paths = list(_paths(tree))
    # The root last: hypothesis favours the first choices, and a replaced root teaches little.
    path = data.draw(st.sampled_from(paths[1:] + paths[:1]), label="path")
    node = _get(tree, path)
    parent = _get(tree, path[:-1]) if path else None
    op = data.draw(st.sampled_from(TREE_OPS), label="op")
    if op == "delete" and path:
        del parent[path[-1]]
    elif op == "add_key" and isinstance(node, dict):
        node[data.draw(texts, label="key")] = data.draw(values, label="value")
    elif op == "rename_key" and isinstance(parent, dict):
        parent[data.draw(texts, label="key")] = parent.pop(path[-1])
    elif op == "duplicate_key" and isinstance(node, dict) and node:
        key = data.draw(st.sampled_from(list(node)), label="key")
        tree = _set(tree, path, Pairs(list(node.items()) + [(key, data.draw(values, label="value"))]))
    elif op == "wrap":
        tree = _set(tree, path, data.draw(st.sampled_from([[node], {"k": node}, [[node]]]), label="wrapped"))
    elif op == "stringify" and not isinstance(node, (dict, list, Raw)):
        tree = _set(tree, path, json.dumps(node))
    elif op == "repeat_element" and isinstance(parent, list) and not isinstance(parent, Pairs):
        parent.insert(path[-1], copy.deepcopy(node))
    elif op == "similar":
        tree = _set(tree, path, data.draw(_similar(node), label="value"))
    elif op == "raw":
        tree = _set(tree, path, data.draw(st.sampled_from(RAW), label="value"))
    else:
        tree = _set(tree, path, data.draw(values, label="value"))
    return tree


def mutated_bytes(data, original: dict) -> bytes:
    """One to three changes to the parsed document, then maybe one to its bytes."""
    tree = copy.deepcopy(original)
    for _ in range(data.draw(st.sampled_from([1, 1, 1, 2, 3]), label="changes")):
        tree = _mutate_tree(data, tree)
    raw = dump(tree).encode("utf-8", "surrogatepass")
    byte_op = data.draw(st.sampled_from(["none"] * 6 + ["truncate", "invalid_utf8", "bom"]), label="bytes")
    if byte_op == "truncate":
        raw = raw[:data.draw(st.integers(0, len(raw)), label="at")]
    elif byte_op == "invalid_utf8":
        at = data.draw(st.integers(0, len(raw)), label="at")
        raw = raw[:at] + b"\xff" + raw[at:]
    elif byte_op == "bom":
        raw = b"\xef\xbb\xbf" + raw
    return raw


# ---- the property -------------------------------------------------------------------------------------------

def check_one_line(error: InputError, files: set, under: Path | None = None) -> str:
    message = str(error)
    assert message.isprintable(), f"not one printable line: {message!r}"
    assert error.field and error.field.strip(), f"no field named: {message!r}"
    assert error.file in files or (under is not None and error.file.startswith(f"{under}/")), message
    assert message.startswith(f"{error.file}: {error.field}: "), message
    return error.field


def read_and_use_scene(root: Path, work: Path) -> None:
    """The reader and its first consumers: preprocessing (decodes images) and the evaluation tables."""
    scene = read_scene(root)
    for cam in scene.cameras.values():  # whatever was accepted stays finite in the graphs' float32
        assert np.all(np.isfinite(cam.intrinsic.astype(np.float32)))
        assert np.all(np.isfinite(cam.cam_to_ego.astype(np.float32)))
    for fr in scene.frames:
        assert np.all(np.isfinite(fr.ego_to_world.astype(np.float32)))
    preprocess_frame(scene, scene.frames[0], CONFIG)
    if scene.annotations is not None:
        with tempfile.TemporaryDirectory(dir=work) as tmp:
            build_tables([scene], Path(tmp) / "nuscenes")


def _record(target: str, outcome: str) -> None:
    OUTCOMES[(target, outcome)] = OUTCOMES.get((target, outcome), 0) + 1


def run_scene_case(base: dict, file: str, root: Path, work: Path, data) -> None:
    """Write one mutated file of the scene (the other as it was) and read the scene."""
    raw = mutated_bytes(data, base[file])
    for name in ("scene.json", "annotations.json"):
        (root / name).write_bytes(raw if name == file else base[name + ".bytes"])
    files = {str(root / "scene.json"), str(root / "annotations.json")}
    try:
        read_and_use_scene(root, work)
        _record(file, "ok")
    except InputError as e:
        _record(file, check_one_line(e, files, under=root))


def run_results_case(base: dict, path: Path, data) -> None:
    path.write_bytes(mutated_bytes(data, base["results"]))
    try:
        read_submission(path, expected_tokens=("tok0", "tok1"))
        _record("results", "ok")
    except InputError as e:
        _record("results", check_one_line(e, {str(path)}))


class Base(dict):
    def __repr__(self):  # hypothesis prints the arguments of a failing example
        return f"Base({self['work']})"


def make_base(work: Path) -> Base:
    """The valid scene under work/scene, its two files as bytes and parsed, and a valid results object."""
    root = _write_base(work / "scene")
    out = Base(work=work, root=root)
    for name in ("scene.json", "annotations.json"):
        out[name + ".bytes"] = (root / name).read_bytes()
        out[name] = json.loads(out[name + ".bytes"])
    out["results"] = _results()
    read_and_use_scene(root, work)  # the unmutated inputs are valid
    return out


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return make_base(tmp_path_factory.mktemp("fuzz"))


@pytest.mark.parametrize("file", ["scene.json", "annotations.json"])
@FUZZ
@given(data=st.data())
def test_fuzzed_scene_files_are_read_or_refused_in_one_line(base, file, data):
    run_scene_case(base, file, base["root"], base["work"], data)


@FUZZ
@given(data=st.data())
def test_fuzzed_results_are_read_or_refused_in_one_line(base, data):
    run_results_case(base, base["work"] / "results.json", data)
