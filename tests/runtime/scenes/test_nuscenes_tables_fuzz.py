"""Property: whatever is done to one table of a valid nuScenes dataroot (values, types, shapes, tokens, missing
keys, records, the whole table, its bytes), read_tables either returns or raises InputError whose message is one
printable line naming a table file and a field, never another exception; where it returns, the import either
refuses the same way or writes a scene that the scene reader accepts. Derandomised, so CI runs the same examples
every time; STARTRACK_FUZZ_EXAMPLES raises the count."""

from __future__ import annotations

import copy
import json
import os
import shutil
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from nuscenes_dataroot import SCENE, build_dataroot, load_table, table_path

from runtime.core.errors import InputError
from runtime.evaluation.nuscenes_tables import VERSION
from runtime.scenes.nuscenes_import import import_scene, load_nuscenes
from runtime.scenes.nuscenes_tables_reader import TABLES, read_tables
from runtime.scenes.reader import read_scene

EXAMPLES = int(os.environ.get("STARTRACK_FUZZ_EXAMPLES", "150"))
FUZZ = settings(derandomize=True, deadline=None, max_examples=EXAMPLES, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
IMPORT_FUZZ = settings(FUZZ, max_examples=max(1, EXAMPLES // 3))  # each example also imports the scene


class Raw:
    """Text put into the table verbatim: what json.dumps cannot write (NaN tokens, huge integers, broken syntax)."""

    def __init__(self, text: str):
        self.text = text

    def __repr__(self):
        return f"Raw({self.text[:60]!r})"


def dump(v) -> str:
    if isinstance(v, Raw):
        return v.text
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)}: {dump(x)}" for k, x in v.items()) + "}"
    if isinstance(v, list):
        return "[" + ", ".join(dump(x) for x in v) + "]"
    return json.dumps(v)


WEIRD_NUMBERS = (0, -1, 1, 2, 8192, 8193, 2 ** 62 + 1, 2 ** 63 - 1, -(2 ** 63), -0.0, 0.5, 1e-320, 1e9, 1e9 + 1,
                 1e10, 1e308, float("nan"), float("inf"), -float("inf"))
WEIRD_STRINGS = ("", " ", "0", "1533000000000000", "true", "CAM_FRONT", "CAM_BACK", "LIDAR_TOP", "camera",
                 "x.bmp", "samples/x.png", "a\nb.png", "a\x00b.jpg", "/", "..", "x" * 300 + ".png", "\U0001f600")
RAW = tuple(Raw(t) for t in ("NaN", "Infinity", "-Infinity", "1e400", "9223372036854775808", "1" + "0" * 30,
                             "[" * 70 + "]" * 70, '"\\ud800"', "{", "]", "", "[1,]", "tru"))
numbers = st.one_of(st.integers(), st.floats(), st.sampled_from(WEIRD_NUMBERS))
texts = st.one_of(st.text(max_size=8), st.sampled_from(WEIRD_STRINGS))
scalars = st.one_of(st.none(), st.booleans(), numbers, texts)
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(texts, inner, max_size=3)), max_leaves=10)
OPS = ("similar",) * 4 + ("token",) * 3 + ("value", "raw", "delete", "duplicate", "element", "root")


def _similar(v):
    """A value of the same kind: a number for a number, a list as long or one longer or shorter of such."""
    if isinstance(v, bool) or v is None:
        return scalars
    if isinstance(v, (int, float)):
        return st.one_of(numbers, st.sampled_from([-v, v * 2, v + 1, v + 1e-9, v * 1e300 if v else 1e300]))
    if isinstance(v, str):
        return texts
    if isinstance(v, list) and v:
        return st.lists(_similar(v[0]), min_size=max(0, len(v) - 1), max_size=len(v) + 1)
    return values


def mutate_table(data, records: list, tokens: list) -> list | object:
    """One change to a table: a field's value (of its kind, another record's token, any value, raw text), a field
    deleted, a record repeated or replaced, or the whole table replaced."""
    op = data.draw(st.sampled_from(OPS), label="op")
    if op == "root":
        return data.draw(st.one_of(values, st.just({"records": records})), label="table")
    if not records:
        return records
    i = data.draw(st.integers(0, len(records) - 1), label="record")
    rec = records[i]
    if op == "duplicate":
        records.insert(i, copy.deepcopy(rec))
    elif op == "element":
        records[i] = data.draw(st.one_of(values, st.sampled_from(RAW)), label="element")
    elif isinstance(rec, dict) and rec:
        key = data.draw(st.sampled_from(sorted(rec)), label="field")
        if op == "delete":
            del rec[key]
        elif op == "similar":
            rec[key] = data.draw(_similar(rec[key]), label="value")
        elif op == "token":
            rec[key] = data.draw(st.sampled_from(tokens), label="token")
        elif op == "raw":
            rec[key] = data.draw(st.sampled_from(RAW), label="value")
        else:
            rec[key] = data.draw(values, label="value")
    return records


def mutated_bytes(data, base: dict) -> tuple[str, bytes]:
    """-> (the table changed, its new bytes): one or two changes, then maybe the bytes cut short."""
    table = data.draw(st.sampled_from(TABLES), label="table")
    value = copy.deepcopy(base["tables"][table])
    for _ in range(data.draw(st.sampled_from([1, 1, 2]), label="changes")):
        value = mutate_table(data, value, base["tokens"]) if isinstance(value, list) else value
    raw = dump(value).encode("utf-8", "surrogatepass")
    if data.draw(st.sampled_from([False] * 7 + [True]), label="truncate"):
        raw = raw[:data.draw(st.integers(0, len(raw)), label="at")]
    return table, raw


def check_one_line(e: InputError, files: set, under: Path | None = None) -> None:
    message = str(e)
    assert message.isprintable(), f"not one printable line: {message!r}"
    assert e.field and e.field.strip(), message
    assert e.file in files or (under is not None and e.file.startswith(f"{under}/")), message
    assert message == f"{e.file}: {e.field}: {e.problem}", message


class Base(dict):
    def __repr__(self):  # hypothesis prints the arguments of a failing example
        return f"Base({self['dataroot']})"


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """The valid dataroot, its tables as bytes and parsed, and every token in them (and the empty string)."""
    root = tmp_path_factory.mktemp("tables_fuzz")
    dataroot = build_dataroot(root)
    out = Base(dataroot=dataroot, work=root, files={str(table_path(dataroot, t)) for t in TABLES})
    out["bytes"] = {t: table_path(dataroot, t).read_bytes() for t in TABLES}
    out["tables"] = {t: load_table(dataroot, t) for t in TABLES}
    out["tokens"] = sorted({r["token"] for t in TABLES for r in out["tables"][t]}) + [""]
    read_tables(dataroot, VERSION)  # the untouched tables are valid
    return out


def _with_mutated_table(base: Base, data, use) -> None:
    table, raw = mutated_bytes(data, base)
    path = table_path(base["dataroot"], table)
    path.write_bytes(raw)
    try:
        use()
    finally:
        path.write_bytes(base["bytes"][table])


@FUZZ
@given(data=st.data())
def test_fuzzed_tables_are_read_or_refused_in_one_line(base, data):
    def read():
        try:
            read_tables(base["dataroot"], VERSION)
        except InputError as e:
            check_one_line(e, base["files"])

    _with_mutated_table(base, data, read)


@IMPORT_FUZZ
@given(data=st.data())
def test_fuzzed_tables_import_to_a_readable_scene_or_are_refused(base, data):
    out = base["work"] / "out"

    def run_import():
        try:
            import_scene(load_nuscenes(base["dataroot"], VERSION), SCENE, out, progress=False)
        except InputError as e:
            check_one_line(e, base["files"], under=base["dataroot"])
            assert not out.exists()
            return
        try:
            read_scene(out)
        finally:
            shutil.rmtree(out)

    _with_mutated_table(base, data, run_import)
