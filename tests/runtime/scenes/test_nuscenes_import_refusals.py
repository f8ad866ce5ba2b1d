"""import-nuscenes refuses bad tables in one line naming the table's file, the record's token and the field, and
writes nothing: truncated JSON, a table that is not a list, a record without a field that is read, a value of the
wrong type or shape, a token that names no record, and what would give a scene the scene reader refuses."""

import json
import os
import re
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from nuscenes_dataroot import (
    CAMS,
    SCENE,
    H,
    K,
    W,
    build_dataroot,
    edit_record,
    load_table,
    record_index,
    save_table,
    table_path,
)

from runtime.cli.main import main
from runtime.core.errors import InputError
from runtime.evaluation.nuscenes_tables import VERSION
from runtime.scenes.nuscenes_import import import_scene, load_nuscenes

MISSING = "no-such-token"
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")  # what NuScenes() always loads


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    return build_dataroot(tmp_path_factory.mktemp("refusals"))


@pytest.fixture
def dataroot(pristine, tmp_path) -> Path:
    return Path(shutil.copytree(pristine, tmp_path / "nuscenes", symlinks=True))


def refusal(dataroot: Path, out: Path) -> InputError:
    """The InputError of importing the scene to out; out and nothing beside it is left behind."""
    before = sorted(os.listdir(out.parent))
    with pytest.raises(InputError) as e:
        import_scene(load_nuscenes(dataroot, VERSION), SCENE, out, progress=False)
    assert not out.exists() and not os.path.lexists(out)
    assert sorted(os.listdir(out.parent)) == before
    message = str(e.value)
    assert message.isprintable() and message == f"{e.value.file}: {e.value.field}: {e.value.problem}"
    return e.value


def refused_field(dataroot: Path, tmp_path: Path, table: str, field: str) -> str:
    """The problem of the refusal, which must name table's file and field."""
    e = refusal(dataroot, tmp_path / "out")
    assert (e.file, e.field) == (str(table_path(dataroot, table)), field)
    return e.problem


@pytest.mark.parametrize("table", TABLES)
def test_truncated_table(dataroot, tmp_path, table):
    path = table_path(dataroot, table)
    text = path.read_text()
    path.write_text(text[:len(text) // 2])
    assert refused_field(dataroot, tmp_path, table, "json").startswith("invalid JSON at line")


@pytest.mark.parametrize("table", TABLES)
def test_table_that_is_an_object(dataroot, tmp_path, table):
    save_table(dataroot, table, {"records": load_table(dataroot, table)})
    assert refused_field(dataroot, tmp_path, table, "<root>") == "expected a list, got dict"


def test_record_that_is_not_an_object(dataroot, tmp_path):
    records = load_table(dataroot, "sample")
    save_table(dataroot, "sample", records + [[1, 2]])
    assert refused_field(dataroot, tmp_path, "sample", f"sample[{len(records)}]") == "expected an object, got list"


@pytest.mark.parametrize("table", TABLES)
def test_record_without_a_token(dataroot, tmp_path, table):
    edit_record(dataroot, table, "first", lambda r: r.pop("token"))
    assert refused_field(dataroot, tmp_path, table, f"{table}[0].token") == "missing"


@pytest.mark.parametrize("token", ["", 7, None])
def test_token_that_is_not_a_string(dataroot, tmp_path, token):
    edit_record(dataroot, "calibrated_sensor", "first", lambda r: r.update(token=token))
    problem = refused_field(dataroot, tmp_path, "calibrated_sensor", "calibrated_sensor[0].token")
    assert problem == "expected a non-empty string"


def test_duplicate_token(dataroot, tmp_path):
    records = load_table(dataroot, "sample_annotation")
    save_table(dataroot, "sample_annotation", records + [dict(records[0])])
    problem = refused_field(dataroot, tmp_path, "sample_annotation", f"sample_annotation[{len(records)}].token")
    assert problem == f"duplicate token {records[0]['token']!r} (also record 0)"


# (table, field, which record): every field that the devkit or the importer reads
READ_FIELDS = [
    ("category", "name", "first"), ("instance", "category_token", "first"),
    ("sensor", "channel", "first"), ("sensor", "modality", "first"),
    ("calibrated_sensor", "sensor_token", "first"), ("calibrated_sensor", "translation", "first"),
    ("calibrated_sensor", "rotation", "first"), ("calibrated_sensor", "camera_intrinsic", "CAM_FRONT"),
    ("ego_pose", "translation", "LIDAR_TOP"), ("ego_pose", "rotation", "LIDAR_TOP"),
    ("scene", "name", "first"), ("scene", "first_sample_token", "first"),
    ("sample", "timestamp", "first"), ("sample", "next", "first"),
    ("sample_data", "calibrated_sensor_token", "first"), ("sample_data", "is_key_frame", "first"),
    ("sample_data", "sample_token", "CAM_FRONT"), ("sample_data", "ego_pose_token", "LIDAR_TOP"),
    ("sample_data", "filename", "CAM_FRONT"), ("sample_data", "width", "CAM_FRONT"),
    ("sample_data", "height", "CAM_FRONT"),
    *[("sample_annotation", f, "first") for f in ("sample_token", "instance_token", "translation", "size",
                                                   "rotation", "num_lidar_pts", "num_radar_pts", "prev", "next")],
    ("map", "log_tokens", "first"), ("map", "filename", "first"),
]


@pytest.mark.parametrize("table, field, role", READ_FIELDS)
def test_record_without_a_field_that_is_read(dataroot, tmp_path, table, field, role):
    token = edit_record(dataroot, table, role, lambda r: r.pop(field))
    assert refused_field(dataroot, tmp_path, table, f"{table}[token={token}].{field}") == "missing"


# (table, field, which record, the token's table)
REFERENCES = [
    ("instance", "category_token", "first", "category"), ("calibrated_sensor", "sensor_token", "first", "sensor"),
    ("scene", "first_sample_token", "first", "sample"), ("sample", "next", "first", "sample"),
    ("sample_data", "calibrated_sensor_token", "first", "calibrated_sensor"),
    ("sample_data", "sample_token", "CAM_FRONT", "sample"), ("sample_data", "ego_pose_token", "LIDAR_TOP", "ego_pose"),
    ("sample_annotation", "sample_token", "first", "sample"),
    ("sample_annotation", "instance_token", "first", "instance"),
    ("sample_annotation", "prev", "first", "sample_annotation"),
    ("sample_annotation", "next", "first", "sample_annotation"),
]


@pytest.mark.parametrize("table, field, role, target", REFERENCES)
def test_token_that_names_no_record(dataroot, tmp_path, table, field, role, target):
    token = edit_record(dataroot, table, role, lambda r: r.update({field: MISSING}))
    problem = refused_field(dataroot, tmp_path, table, f"{table}[token={token}].{field}")
    assert problem == f"no {target} record has token {MISSING!r}"


# (table, field, which record, value, problem): strings where numbers belong, and values of the wrong shape
WRONG_VALUES = [
    ("sample", "timestamp", "first", "1533000000000000", "expected an integer, got '1533000000000000'"),
    ("sample", "timestamp", "first", 1.5e15, "expected an integer, got 1500000000000000.0"),
    ("sample", "timestamp", "first", -5, "expected an integer >= 0, got -5"),
    ("calibrated_sensor", "translation", "first", ["1.0", 0.0, 0.0],
     "expected numbers of shape [3]: the string '1.0' is not a number"),
    ("calibrated_sensor", "translation", "first", [1e10, 0.0, 0.0],
     "expected numbers of shape [3]: 1e+10 is beyond +-1e+09"),
    ("calibrated_sensor", "rotation", "first", [0, 0, 0, 0], "quaternion norm 0.0000 is not 1"),
    ("ego_pose", "rotation", "LIDAR_TOP", "1 0 0 0", "expected numbers of shape [4], got the string '1 0 0 0'"),
    ("ego_pose", "translation", "LIDAR_TOP", [1.0, 2.0], "expected numbers of shape [3], got a list of 2"),
    ("sample_annotation", "num_lidar_pts", "first", "12", "expected an integer, got '12'"),
    ("sample_annotation", "num_radar_pts", "first", -1, "expected an integer >= 0, got -1"),
    ("sample_annotation", "size", "first", [1.8, "4.2", 1.5],
     "expected numbers of shape [3]: the string '4.2' is not a number"),
    ("sample_annotation", "size", "first", [1.8, 0.0, 1.5], "sizes must be positive"),
    ("sample_annotation", "rotation", "first", [2.0, 0.0, 0.0, 0.0], "quaternion norm 2.0000 is not 1"),
    ("sample_annotation", "translation", "first", [1.0, True, 0.0],
     "expected numbers of shape [3]: true is not a number"),
    ("sample_data", "width", "CAM_FRONT", "8", "expected an integer, got '8'"),
    ("sample_data", "height", "CAM_FRONT", 0, "expected an integer >= 1, got 0"),
    ("sample_data", "width", "CAM_FRONT", 9000, "expected an integer <= 8192, got 9000"),
    ("sample_data", "is_key_frame", "first", "true", "expected true or false, got the string 'true'"),
    ("sample_data", "filename", "CAM_FRONT", "samples/CAM_FRONT/x.bmp", "'x.bmp' is not a JPEG or PNG file name"),
    ("sample_data", "filename", "CAM_FRONT", "samples/x\n.png", "path 'samples/x\\n.png' holds a control character"),
    ("sample", "next", "first", 7, "expected a token or the empty string"),
    ("scene", "name", "first", ["scene-rf"], "expected a non-empty string"),
    ("map", "log_tokens", "first", "abc", "expected a list, got the string 'abc'"),
    ("map", "log_tokens", "first", ["abc", 3], "[1] expected a non-empty string"),
    ("calibrated_sensor", "camera_intrinsic", "CAM_FRONT", [["5", 0, 4], [0, 5, 3], [0, 0, 1]],
     "expected numbers of shape [3, 3]: the string '5' is not a number"),
    ("calibrated_sensor", "camera_intrinsic", "CAM_FRONT", [[5.0, 0.0], [0.0, 5.0]],
     "expected numbers of shape [3, 3], got a list of 2"),
    ("calibrated_sensor", "camera_intrinsic", "CAM_FRONT", [], "expected numbers of shape [3, 3], got a list of 0"),
    ("calibrated_sensor", "camera_intrinsic", "CAM_FRONT", [[0, 0, 4], [0, 5, 3], [0, 0, 1]],
     "focal lengths must be positive"),
    ("calibrated_sensor", "camera_intrinsic", "CAM_FRONT", [[5, 0, 4], [0, 5, 3], [0, 1, 1]],
     "expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"),
]


@pytest.mark.parametrize("table, field, role, value, problem", WRONG_VALUES)
def test_value_of_the_wrong_type_or_shape(dataroot, tmp_path, table, field, role, value, problem):
    token = edit_record(dataroot, table, role, lambda r: r.update({field: value}))
    assert refused_field(dataroot, tmp_path, table, f"{table}[token={token}].{field}") == problem


def test_principal_point_outside_the_image(dataroot, tmp_path):
    token = edit_record(dataroot, "calibrated_sensor", "CAM_FRONT",
                        lambda r: r.update(camera_intrinsic=[[5.0, 0.0, 40.0], [0.0, 5.0, 3.0], [0.0, 0.0, 1.0]]))
    keyframe = load_table(dataroot, "sample_data")[record_index(dataroot, "sample_data", "CAM_FRONT")]["token"]
    problem = refused_field(dataroot, tmp_path, "calibrated_sensor",
                            f"calibrated_sensor[token={token}].camera_intrinsic")
    assert problem == f"principal point (40, 3) outside the {W}x{H} image of sample_data {keyframe}"


def test_non_json_number(dataroot, tmp_path):
    path = table_path(dataroot, "ego_pose")
    records = load_table(dataroot, "ego_pose")
    records[0]["translation"] = [0.0, 0.0, 0.0]
    path.write_text(json.dumps(records).replace("[0.0, 0.0, 0.0]", "[0.0, NaN, 0.0]", 1))
    assert refused_field(dataroot, tmp_path, "ego_pose", "[0].translation") == (
        "[1] NaN is not valid JSON: numbers must be finite")


def test_no_map_record(dataroot, tmp_path):
    save_table(dataroot, "map", [])
    problem = refused_field(dataroot, tmp_path, "map", "<root>")
    assert problem == "no map records (the devkit needs one listing every log)"


def test_map_mask_not_found(dataroot, tmp_path):
    token = edit_record(dataroot, "map", "first", lambda r: r.update(filename="maps/none.png"))
    problem = refused_field(dataroot, tmp_path, "map", f"map[token={token}].filename")
    assert problem == f"map mask {dataroot / 'maps/none.png'} not found"


def test_log_that_no_map_lists(dataroot, tmp_path):
    edit_record(dataroot, "map", "first", lambda r: r.update(log_tokens=[]))
    log = load_table(dataroot, "log")[0]["token"]
    problem = refused_field(dataroot, tmp_path, "log", f"log[token={log}].token")
    assert problem == "no map record lists this log in its log_tokens"


def test_lidarseg_is_refused_until_its_categories_and_labels_are_there(dataroot, tmp_path):
    save_table(dataroot, "lidarseg", [{"token": "seg-1", "sample_data_token": "x", "filename": "lidarseg/a.bin"}])
    category = load_table(dataroot, "category")[0]["token"]
    assert refused_field(dataroot, tmp_path, "category", f"category[token={category}].index") == "missing"

    categories = load_table(dataroot, "category")
    save_table(dataroot, "category", [dict(c, index=i) for i, c in enumerate(categories)])
    folder = dataroot / "lidarseg" / VERSION
    assert refused_field(dataroot, tmp_path, "lidarseg", "<root>") == (
        f"cannot list its label folder {folder}: No such file or directory")
    folder.mkdir(parents=True)
    assert refused_field(dataroot, tmp_path, "lidarseg", "<root>") == f"1 records but 0 label files in {folder}"
    (folder / "seg-1_lidarseg.bin").write_bytes(b"")
    assert len(load_nuscenes(dataroot, VERSION).lidarseg) == 1


def test_sample_chain_that_loops(dataroot, tmp_path):
    samples = load_table(dataroot, "sample")
    samples[-1]["next"] = samples[0]["token"]
    save_table(dataroot, "sample", samples)

    def too_long(*_):
        raise TimeoutError("the sample chain was followed for 5 s")

    previous = signal.signal(signal.SIGALRM, too_long)
    signal.setitimer(signal.ITIMER_REAL, 5.0)
    try:
        problem = refused_field(dataroot, tmp_path, "sample", f"sample[token={samples[-1]['token']}].next")
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert problem == f"leads back to sample {samples[0]['token']!r}: the scene's sample chain is a loop"


def test_sample_timestamps_that_do_not_increase(dataroot, tmp_path):
    samples = load_table(dataroot, "sample")
    samples[1]["timestamp"] = samples[0]["timestamp"]
    save_table(dataroot, "sample", samples)
    problem = refused_field(dataroot, tmp_path, "sample", f"sample[token={samples[1]['token']}].timestamp")
    assert problem == f"{samples[0]['timestamp']} is not after {samples[0]['timestamp']}, the previous sample's"


def test_velocity_beyond_any_scene(dataroot, tmp_path):
    samples = load_table(dataroot, "sample")
    save_table(dataroot, "sample", [dict(s, timestamp=samples[0]["timestamp"] + i) for i, s in enumerate(samples)])
    annotations = load_table(dataroot, "sample_annotation")
    first = annotations[0]
    following = next(a for a in annotations if a["token"] == first["next"])
    following["translation"][0] += 1e4  # 1e4 m in 1 us
    save_table(dataroot, "sample_annotation", annotations)
    problem = refused_field(dataroot, tmp_path, "sample_annotation",
                            f"sample_annotation[token={first['token']}].translation")
    # about 1e10 m/s: the devkit's seconds (1e-6 * timestamp) round the 1 us
    assert re.fullmatch(r"gives a velocity of 1(\.\d+)?e\+10 m/s against its prev/next annotations, beyond \+-1e\+09",
                        problem), problem


def _keyframes(dataroot: Path, channel: str) -> list[dict]:
    """The keyframe sample_data records of channel, in frame order."""
    sensors = {s["token"]: s["channel"] for s in load_table(dataroot, "sensor")}
    channels = {c["token"]: sensors[c["sensor_token"]] for c in load_table(dataroot, "calibrated_sensor")}
    return [r for r in load_table(dataroot, "sample_data") if channels[r["calibrated_sensor_token"]] == channel]


def _edit_sample_data(dataroot: Path, token: str, change) -> None:
    records = load_table(dataroot, "sample_data")
    change(next(r for r in records if r["token"] == token))
    save_table(dataroot, "sample_data", records)


def test_calibration_that_changes_within_the_scene(dataroot, tmp_path):
    calibrations = load_table(dataroot, "calibrated_sensor")
    first = calibrations[record_index(dataroot, "calibrated_sensor", "CAM_FRONT")]
    save_table(dataroot, "calibrated_sensor", calibrations + [dict(first, token="cs-2")])
    keyframe = _keyframes(dataroot, "CAM_FRONT")[1]["token"]
    _edit_sample_data(dataroot, keyframe, lambda r: r.update(calibrated_sensor_token="cs-2"))
    problem = refused_field(dataroot, tmp_path, "sample_data", f"sample_data[token={keyframe}].calibrated_sensor_token")
    assert problem == (f"CAM_FRONT calibration changes within the scene (the first sample's is {first['token']!r}); "
                       "the scene format has one per camera")


def test_first_sample_without_a_lidar_keyframe(dataroot, tmp_path):
    _edit_sample_data(dataroot, _keyframes(dataroot, "LIDAR_TOP")[0]["token"], lambda r: r.update(is_key_frame=False))
    first = load_table(dataroot, "sample")[0]["token"]
    assert refused_field(dataroot, tmp_path, "sample", f"sample[token={first}]") == (
        "no LIDAR_TOP keyframe for the ego pose")


def test_two_camera_images_of_one_base_name(dataroot, tmp_path):
    frames = _keyframes(dataroot, "CAM_FRONT")
    name = Path(frames[0]["filename"]).name
    other = dataroot / "samples" / "other" / name
    other.parent.mkdir()
    shutil.copyfile(dataroot / frames[1]["filename"], other)
    _edit_sample_data(dataroot, frames[1]["token"], lambda r: r.update(filename=f"samples/other/{name}"))
    problem = refused_field(dataroot, tmp_path, "sample_data", f"sample_data[token={frames[1]['token']}].filename")
    assert problem == (f"its base name is also that of {dataroot / frames[0]['filename']}, another CAM_FRONT image "
                       f"of the scene: images/CAM_FRONT/{name} would hold only one of them")


def test_image_of_another_size_than_its_sample_data(dataroot, tmp_path):
    import cv2

    image = dataroot / _keyframes(dataroot, CAMS[1])[1]["filename"]
    image.unlink()  # a link to the scene's image: replaced, not written through
    image.write_bytes(cv2.imencode(image.suffix, np.zeros((H, W + 1, 3), np.uint8))[1].tobytes())
    e = refusal(dataroot, tmp_path / "out")
    assert (e.file, e.field) == (str(image), "image")
    assert e.problem == f"image is {W + 1}x{H}, {CAMS[1]} is {W}x{H} in the scene's first sample_data"


def _truncate_sample(dataroot):
    path = table_path(dataroot, "sample")
    path.write_text(path.read_text()[:-3])
    return "sample", "json"


def _two_by_two_intrinsic(dataroot):
    token = edit_record(dataroot, "calibrated_sensor", "CAM_FRONT",
                        lambda r: r.update(camera_intrinsic=[row[:2] for row in K[:2]]))
    return "calibrated_sensor", f"calibrated_sensor[token={token}].camera_intrinsic"


def _dangling_calibration(dataroot):
    token = edit_record(dataroot, "sample_data", "CAM_FRONT", lambda r: r.update(calibrated_sensor_token=MISSING))
    return "sample_data", f"sample_data[token={token}].calibrated_sensor_token"


def _timestamp_missing(dataroot):
    token = edit_record(dataroot, "sample", "first", lambda r: r.pop("timestamp"))
    return "sample", f"sample[token={token}].timestamp"


def _string_translation(dataroot):
    token = edit_record(dataroot, "sample_annotation", "first", lambda r: r.update(translation=["1", "2", "3"]))
    return "sample_annotation", f"sample_annotation[token={token}].translation"


@pytest.mark.parametrize("damage", [_truncate_sample, _two_by_two_intrinsic, _dangling_calibration,
                                    _timestamp_missing, _string_translation])
def test_cli_refuses_in_one_line_with_exit_2_and_writes_nothing(dataroot, tmp_path, damage):
    table, field = damage(dataroot)
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["import-nuscenes", "--dataroot", str(dataroot), "--version", VERSION,
                                  "--scene", SCENE, "--out", str(out)])
    assert r.exit_code == 2, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {table_path(dataroot, table)}: {field}: "), r.stderr
    assert "Traceback" not in r.output
    assert not out.exists()
    assert sorted(os.listdir(tmp_path)) == ["nuscenes"]
