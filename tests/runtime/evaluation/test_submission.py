"""The submission validator refuses each kind of bad input naming the field; a valid submission round-trips."""

import copy
import json

import numpy as np
import pytest

from runtime.core.errors import InputError
from runtime.evaluation.submission import DEFAULT_META, read_submission, validate_submission, write_submission

TOKENS = ("tok-a", "tok-b", "tok-c")


def _box(token: str, i: int) -> dict:
    return {"sample_token": token, "translation": [10.0 + i, -2.0, 0.9], "size": [1.9, 4.5, 1.6],
            "rotation": [0.8, 0.0, 0.0, 0.6], "velocity": [3.0, 0.5], "tracking_id": str(i),
            "tracking_name": "car" if i % 2 else "pedestrian", "tracking_score": 0.75}


def _valid() -> dict:
    return {"meta": dict(DEFAULT_META),
            "results": {"tok-a": [_box("tok-a", 0), _box("tok-a", 1)], "tok-b": [_box("tok-b", 0)], "tok-c": []}}


def _field_of_error(obj, expected_tokens=TOKENS) -> str:
    with pytest.raises(InputError) as e:
        validate_submission(obj, "tracks.json", expected_tokens)
    assert e.value.file == "tracks.json"
    return e.value.field


def test_valid_submission_round_trips(tmp_path):
    obj = _valid()
    validate_submission(obj, "tracks.json", TOKENS)
    # numpy values, as the tracker produces them, are written as plain JSON numbers.
    results = copy.deepcopy(obj["results"])
    results["tok-a"][0]["translation"] = np.array(results["tok-a"][0]["translation"], dtype=np.float64)
    results["tok-a"][0]["tracking_score"] = np.float32(0.75)
    write_submission(tmp_path / "tracks.json", results)
    assert json.loads((tmp_path / "tracks.json").read_text()) == obj
    assert read_submission(tmp_path / "tracks.json", TOKENS) == obj


def test_missing_key():
    obj = _valid()
    del obj["results"]["tok-a"][1]["velocity"]
    assert _field_of_error(obj) == "results.tok-a[1].velocity"


def test_nan_number():
    obj = _valid()
    obj["results"]["tok-b"][0]["translation"][1] = float("nan")
    assert _field_of_error(obj) == "results.tok-b[0].translation"


def test_wrong_length_vector():
    obj = _valid()
    obj["results"]["tok-a"][0]["size"] = [1.0, 2.0]
    assert _field_of_error(obj) == "results.tok-a[0].size"


def test_non_positive_size():
    obj = _valid()
    obj["results"]["tok-a"][0]["size"] = [1.0, 0.0, 2.0]
    assert _field_of_error(obj) == "results.tok-a[0].size"


def test_bad_quaternion():
    obj = _valid()
    obj["results"]["tok-a"][1]["rotation"] = [1.0, 0.0, 0.0, 1.0]
    assert _field_of_error(obj) == "results.tok-a[1].rotation"


def test_unknown_class():
    obj = _valid()
    obj["results"]["tok-b"][0]["tracking_name"] = "van"
    assert _field_of_error(obj) == "results.tok-b[0].tracking_name"


@pytest.mark.parametrize("score", [1.5, -0.1, float("inf"), "0.5", True])
def test_bad_score(score):
    obj = _valid()
    obj["results"]["tok-a"][0]["tracking_score"] = score
    assert _field_of_error(obj) == "results.tok-a[0].tracking_score"


def test_tracking_id_must_be_a_string():
    obj = _valid()
    obj["results"]["tok-a"][0]["tracking_id"] = 7
    assert _field_of_error(obj) == "results.tok-a[0].tracking_id"


def test_duplicate_tracking_id_in_a_frame():
    obj = _valid()
    obj["results"]["tok-a"][1]["tracking_id"] = "0"
    assert _field_of_error(obj) == "results.tok-a[1].tracking_id"


def test_num_pts_is_refused_because_it_zeroes_amota():
    obj = _valid()
    obj["results"]["tok-a"][0]["num_pts"] = 0
    with pytest.raises(InputError) as e:
        validate_submission(obj, "tracks.json", TOKENS)
    assert e.value.field == "results.tok-a[0].num_pts"
    assert "AMOTA" in e.value.problem


def test_other_extra_key_is_refused():
    obj = _valid()
    obj["results"]["tok-b"][0]["detection_score"] = 0.5
    assert _field_of_error(obj) == "results.tok-b[0].detection_score"


def test_missing_frame_token():
    obj = _valid()
    del obj["results"]["tok-c"]
    assert _field_of_error(obj) == "results.tok-c"


def test_unknown_frame_token():
    obj = _valid()
    obj["results"]["tok-z"] = []
    assert _field_of_error(obj) == "results.tok-z"


def test_more_than_500_boxes_a_frame():
    obj = _valid()
    obj["results"]["tok-c"] = [_box("tok-c", i) for i in range(501)]
    assert _field_of_error(obj) == "results.tok-c"
    obj["results"]["tok-c"] = obj["results"]["tok-c"][:500]
    validate_submission(obj, "tracks.json", TOKENS)


def test_wrong_sample_token():
    obj = _valid()
    obj["results"]["tok-b"][0]["sample_token"] = "tok-a"
    assert _field_of_error(obj) == "results.tok-b[0].sample_token"


def test_meta_is_required():
    obj = _valid()
    del obj["meta"]["use_camera"]
    assert _field_of_error(obj) == "meta.use_camera"


def test_write_refuses_invalid_and_leaves_nothing(tmp_path):
    results = _valid()["results"]
    results["tok-a"][0]["rotation"] = [0.0, 0.0, 0.0, 0.0]
    with pytest.raises(InputError):
        write_submission(tmp_path / "tracks.json", results)
    assert list(tmp_path.iterdir()) == []


def test_read_refuses_malformed_json(tmp_path):
    path = tmp_path / "tracks.json"
    path.write_text('{"meta": {}, "results": {')
    with pytest.raises(InputError) as e:
        read_submission(path)
    assert e.value.file == str(path)
    assert e.value.field == "<file>"


def _read_text(tmp_path, text: str, expected_tokens=TOKENS) -> InputError:
    path = tmp_path / "tracks.json"
    path.write_text(text)
    with pytest.raises(InputError) as e:
        read_submission(path, expected_tokens)
    assert e.value.file == str(path) and "\n" not in str(e.value)
    return e.value


def test_duplicate_key_is_refused(tmp_path):
    text = json.dumps(_valid()).replace('"tracking_score": 0.75', '"tracking_score": 0.75, "tracking_score": 0.1', 1)
    e = _read_text(tmp_path, text)
    assert e.field == "results.tok-a[0].tracking_score" and "duplicate key" in e.problem


def test_deep_nesting_is_one_line_not_a_recursion_error(tmp_path):
    e = _read_text(tmp_path, '{"meta": ' + "[" * 200_000 + "]" * 200_000 + "}")
    assert (e.field, e.problem) == ("<file>", "nested deeper than 64 levels at line 1")


def test_huge_integer_is_refused_not_an_overflow_error(tmp_path):
    text = json.dumps(_valid()).replace('"tracking_score": 0.75', '"tracking_score": 1' + "0" * 400, 1)
    e = _read_text(tmp_path, text)
    assert e.field == "results.tok-a[0].tracking_score" and "out of the 64-bit range" in e.problem


def test_huge_integer_in_memory_is_refused_not_an_overflow_error():
    obj = _valid()
    obj["results"]["tok-b"][0]["velocity"][0] = 10 ** 400
    assert _field_of_error(obj) == "results.tok-b[0].velocity"
    obj = _valid()
    obj["results"]["tok-b"][0]["tracking_score"] = 10 ** 400
    assert _field_of_error(obj) == "results.tok-b[0].tracking_score"


def test_nan_token_is_refused_even_where_no_number_is_checked(tmp_path):
    obj = _valid()
    obj["meta"]["note"] = "NAN"
    e = _read_text(tmp_path, json.dumps(obj).replace('"NAN"', "NaN"))
    assert (e.field, e.problem) == ("meta.note", "NaN is not valid JSON: numbers must be finite")


def test_float32_overflow_is_refused():
    obj = _valid()
    obj["results"]["tok-a"][1]["translation"][2] = 1e308
    assert _field_of_error(obj) == "results.tok-a[1].translation"


def test_a_token_with_a_newline_stays_one_line():
    obj = _valid()
    obj["results"]["tok\nz"] = []
    with pytest.raises(InputError) as e:
        validate_submission(obj, "tracks.json", TOKENS)
    assert e.value.field == "results.tok\\nz" and "\n" not in str(e.value)


def test_a_directory_is_not_a_file(tmp_path):
    with pytest.raises(InputError) as e:
        read_submission(tmp_path)
    assert (e.value.field, e.value.problem) == ("<file>", "not a file (a directory)")
