"""The nuScenes tables of a dataroot, read strictly before the devkit sees them.

read_tables checks what the devkit's NuScenes() constructor, its box_velocity and our importer read, and only
that: each table is a JSON list of objects, each with a non-empty string token that no other record of the table
has; each field read is there, of the type and shape the importer needs to write a scene that
runtime.scenes.reader accepts; each token looked up names a record of its table. A problem is refused with
InputError(<dataroot>/<version>/<table>.json, "<table>[token=<token>].<field>", problem); a record without a
usable token is named by its position, "<table>[<index>]".
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from runtime.core.fields import ROOT_FIELD, Fields, printable
from runtime.core.strict_json import load_json
from runtime.scenes.nuscenes_names import CAMERA_NAMES, LIDAR_NAME
from runtime.scenes.scene import IMAGE_SUFFIXES, MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE

# What NuScenes() loads, in its order; then what it loads where the file exists.
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")
LIDAR_TASKS = ("lidarseg", "panoptic")
EXTRA_TABLES = ("image_annotations",)  # loaded by NuScenes(), read by nothing: only its JSON is checked
MAX_COUNT = 2 ** 62  # num_lidar_pts and num_radar_pts: their sum stays a 64-bit integer
MAX_NAME_BYTES = 255


def table_file(dataroot: str | Path, version: str, table: str) -> Path:
    """The file of `table`: <dataroot>/<version>/<table>.json."""
    return Path(dataroot) / version / f"{table}.json"


def record_field(table: str, token: str, field: str) -> str:
    """The field of a record for an error: table[token=abc].field."""
    return f"{table}[token={token}].{field}"


class Table:
    """One table's records in file order and the position of each token. Refused unless it is a list of objects,
    each with a non-empty string token that no other record has."""

    def __init__(self, name: str, path: Path, value):
        self.name = name
        self.f = Fields(path)
        self.records = self.f.sequence(value, ROOT_FIELD)
        self.index = {}
        for i, rec in enumerate(self.records):
            where = f"{name}[{i}]"
            self.f.mapping(rec, where)
            token = self.f.string(self.f.get(rec, "token", where), f"{where}.token")
            if token in self.index:
                self.f.fail(f"{where}.token", f"duplicate token {token!r:.60} (also record {self.index[token]})")
            self.index[token] = i

    def where(self, rec: dict) -> str:
        return f"{self.name}[token={rec['token']}]"

    def field(self, rec: dict, key: str) -> str:
        return record_field(self.name, rec["token"], key)


def read_tables(dataroot: str | Path, version: str) -> dict:
    """The tables NuScenes(version, dataroot) loads -> {table name: its parsed JSON}, every one checked as the
    module says; refused with InputError naming the table's file, the record and the field."""
    root = Path(dataroot) / version
    names = TABLES + tuple(n for n in LIDAR_TASKS + EXTRA_TABLES if os.path.exists(root / f"{n}.json"))
    values = {n: load_json(table_file(dataroot, version, n)) for n in names}
    tables = {n: Table(n, table_file(dataroot, version, n), values[n]) for n in names if n not in EXTRA_TABLES}
    for name, fields in _FIELDS.items():
        t = tables[name]
        for rec in t.records:
            for key, kind in fields:
                _check(tables, t, rec, key, kind)
    _check_intrinsics(tables)
    _check_keyframes(tables)
    _check_maps(tables, dataroot)
    _check_lidar_tasks(tables, dataroot, version)
    return values


def _check(tables: dict, t: Table, rec: dict, key: str, kind):
    """rec[key] checked by kind(tables, t, field, value) -> what kind returns; refused where it is missing."""
    where = t.where(rec)
    return kind(tables, t, f"{where}.{key}", t.f.get(rec, key, where))


def _string(tables, t: Table, field: str, v) -> str:
    return t.f.string(v, field)


def _position(tables, t: Table, field: str, v) -> np.ndarray:
    return t.f.array(v, field, (3,))


def _size(tables, t: Table, field: str, v) -> np.ndarray:
    size = t.f.array(v, field, (3,))
    if np.any(size <= 0):
        t.f.fail(field, "sizes must be positive")
    return size


def _rotation(tables, t: Table, field: str, v) -> np.ndarray:
    return t.f.quaternion(v, field)


def _timestamp(tables, t: Table, field: str, v) -> int:
    return t.f.integer(v, field, minimum=0)


def _count(tables, t: Table, field: str, v) -> int:
    return t.f.integer(v, field, minimum=0, maximum=MAX_COUNT)


def _integer(tables, t: Table, field: str, v) -> int:
    return t.f.integer(v, field)


def _flag(tables, t: Table, field: str, v) -> bool:
    return t.f.boolean(v, field)


def _side(tables, t: Table, field: str, v) -> int:
    return t.f.integer(v, field, minimum=1, maximum=MAX_IMAGE_SIDE)


def _tokens(tables, t: Table, field: str, v) -> list:
    """A list of non-empty strings; an element is named in the problem, as the strict JSON reader does."""
    for j, x in enumerate(t.f.sequence(v, field)):
        if not isinstance(x, str) or not x:
            t.f.fail(field, f"[{j}] expected a non-empty string")
    return v


class _Ref:
    """A token of a record of `target`; with optional, the empty string too (no record)."""

    def __init__(self, target: str, optional: bool = False):
        self.target = target
        self.optional = optional

    def __call__(self, tables, t: Table, field: str, v) -> dict | None:
        if self.optional and v == "":
            return None
        if not isinstance(v, str) or not v:
            t.f.fail(field, "expected a token or the empty string" if self.optional else "expected a non-empty string")
        target = tables[self.target]
        if v not in target.index:
            t.f.fail(field, f"no {self.target} record has token {v!r:.60}")
        return target.records[target.index[v]]


def _intrinsic(tables, t: Table, field: str, v) -> np.ndarray:
    """As the scene reader's camera intrinsic: [[fx, s, cx], [0, fy, cy], [0, 0, 1]], fx and fy positive."""
    k = t.f.array(v, field, (3, 3))
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        t.f.fail(field, "focal lengths must be positive")
    if not np.allclose(k[2], [0, 0, 1]) or k[1, 0] != 0:
        t.f.fail(field, "expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    return k


def _image_name(tables, t: Table, field: str, v) -> str:
    """A path whose base name the importer can copy to as images/<camera>/<name> and the scene reader accepts."""
    t.f.string(v, field)
    if not v.isprintable():
        t.f.fail(field, f"path {v!r:.80} holds a control character")
    name = Path(v).name
    if len(os.fsencode(name)) > MAX_NAME_BYTES:
        t.f.fail(field, f"file name of {len(os.fsencode(name))} bytes is too long ({MAX_NAME_BYTES} at most)")
    if Path(name).suffix.lower() not in IMAGE_SUFFIXES:
        t.f.fail(field, f"{name!r:.80} is not a JPEG or PNG file name")
    return v


# Fields read of every record, beyond its token, in the order they are checked.
_FIELDS = {
    "category": [("name", _string)],
    "instance": [("category_token", _Ref("category"))],
    "sensor": [("channel", _string), ("modality", _string)],
    "calibrated_sensor": [("sensor_token", _Ref("sensor")), ("translation", _position), ("rotation", _rotation)],
    "scene": [("name", _string), ("first_sample_token", _Ref("sample"))],
    "sample": [("timestamp", _timestamp), ("next", _Ref("sample", optional=True))],
    "sample_data": [("calibrated_sensor_token", _Ref("calibrated_sensor")), ("is_key_frame", _flag)],
    "sample_annotation": [("sample_token", _Ref("sample")), ("instance_token", _Ref("instance")),
                          ("translation", _position), ("size", _size), ("rotation", _rotation),
                          ("num_lidar_pts", _count), ("num_radar_pts", _count),
                          ("prev", _Ref("sample_annotation", optional=True)),
                          ("next", _Ref("sample_annotation", optional=True))],
    "map": [("log_tokens", _tokens), ("filename", _string)],
}


def _channel(tables: dict, calibrated_sensor: dict) -> str:
    """The channel of a checked calibrated_sensor record's sensor."""
    sensors = tables["sensor"]
    return sensors.records[sensors.index[calibrated_sensor["sensor_token"]]]["channel"]


def _calibration(tables: dict, sample_data: dict) -> dict:
    cs = tables["calibrated_sensor"]
    return cs.records[cs.index[sample_data["calibrated_sensor_token"]]]


def _check_intrinsics(tables: dict) -> None:
    """The camera_intrinsic of every calibration of one of the cameras the importer reads."""
    cs = tables["calibrated_sensor"]
    for rec in cs.records:
        if _channel(tables, rec) in CAMERA_NAMES:
            _check(tables, cs, rec, "camera_intrinsic", _intrinsic)


def _check_keyframes(tables: dict) -> None:
    """Keyframes: the sample they belong to. Those of a camera: the image's name and size, and the principal point
    of their calibration inside the image. Those of the lidar: the ego pose, its translation and rotation."""
    sd, cs = tables["sample_data"], tables["calibrated_sensor"]
    for rec in sd.records:
        if not rec["is_key_frame"]:
            continue
        _check(tables, sd, rec, "sample_token", _Ref("sample"))
        calibration = _calibration(tables, rec)
        channel = _channel(tables, calibration)
        if channel == LIDAR_NAME:
            pose = _check(tables, sd, rec, "ego_pose_token", _Ref("ego_pose"))
            _check(tables, tables["ego_pose"], pose, "translation", _position)
            _check(tables, tables["ego_pose"], pose, "rotation", _rotation)
        elif channel in CAMERA_NAMES:
            _check(tables, sd, rec, "filename", _image_name)
            width = _check(tables, sd, rec, "width", _side)
            height = _check(tables, sd, rec, "height", _side)
            if width * height > MAX_IMAGE_PIXELS:
                sd.f.fail(sd.where(rec), f"{width}x{height} is {width * height / 1e6:.1f} megapixels, "
                                         f"at most {MAX_IMAGE_PIXELS / 1e6:g} allowed")
            k = calibration["camera_intrinsic"]
            if not (0 < k[0][2] < width and 0 < k[1][2] < height):
                cs.f.fail(cs.field(calibration, "camera_intrinsic"),
                          f"principal point ({k[0][2]:g}, {k[1][2]:g}) outside the {width}x{height} image of "
                          f"sample_data {rec['token']}")


def _check_maps(tables: dict, dataroot: str | Path) -> None:
    """NuScenes() reads the first map record's log_tokens, finds every map's mask file and looks every log up in
    some map's log_tokens."""
    maps, logs = tables["map"], tables["log"]
    if not maps.records:
        maps.f.fail(ROOT_FIELD, "no map records (the devkit needs one listing every log)")
    for rec in maps.records:
        path = os.path.join(str(dataroot), rec["filename"])
        if not os.path.exists(path):
            maps.f.fail(maps.field(rec, "filename"), f"map mask {printable(path)} not found")
    listed = {token for rec in maps.records for token in rec["log_tokens"]}
    for rec in logs.records:
        if rec["token"] not in listed:
            logs.f.fail(logs.field(rec, "token"), "no map record lists this log in its log_tokens")


def _check_lidar_tasks(tables: dict, dataroot: str | Path, version: str) -> None:
    """Where lidarseg.json or panoptic.json exists, NuScenes() also reads every category's index and colour and
    counts the task's label files (.bin, .npz) in <dataroot>/<task>/<version>: one a record."""
    tasks = [n for n in LIDAR_TASKS if n in tables]
    if not tasks:
        return
    from nuscenes.utils.color_map import get_colormap

    colours = get_colormap()
    categories = tables["category"]
    for rec in categories.records:
        _check(tables, categories, rec, "index", _integer)
        if rec["name"] not in colours:
            categories.f.fail(categories.field(rec, "name"), f"{rec['name']!r:.60} has no colour in the devkit's "
                                                             f"colormap, which it needs where {tasks[0]}.json exists")
    for task in tasks:
        folder = Path(dataroot) / task / version
        try:
            names = os.listdir(folder)
        except OSError as e:
            tables[task].f.fail(ROOT_FIELD, f"cannot list its label folder {printable(str(folder))}: {e.strerror}")
        found = sum(1 for n in names if n.endswith((".bin", ".npz")))
        if found != len(tables[task].records):
            tables[task].f.fail(ROOT_FIELD, f"{len(tables[task].records)} records but {found} label files in "
                                            f"{printable(str(folder))}")
