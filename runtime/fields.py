"""Validation at the boundary: typed field access that names the file and the dotted field, strict JSON loading,
hashes."""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import stat
from pathlib import Path
from typing import BinaryIO

import numpy as np

from runtime.errors import InputError

ROOT_FIELD = "<root>"  # the field name of a file's top-level value
MAX_JSON_DEPTH = 64  # our formats nest 6 deep at most; the JSON parser recurses, Python's limit is ~1000
INT64_RANGE = (-(2 ** 63), 2 ** 63 - 1)
MAX_ABS = 1e9  # metres, pixels, m/s: far beyond any real scene, and products of a few such values stay finite
#                in float32 (the graphs' dtype), as 1e308 would not.

# A JSON string, for the nesting scan (unrolled, so matching is linear). Raw newlines are invalid inside one.
_STRING = re.compile(r'"[^"\\\n]*(?:\\.[^"\\\n]*)*"')
_SURROGATE_ESCAPE = re.compile(r"\\u[dD][89abcdefABCDEF]")
_BRACKET_STEP = np.zeros(256, dtype=np.int64)  # byte -> change of nesting depth
_BRACKET_STEP[[ord("["), ord("{")]] = 1
_BRACKET_STEP[[ord("]"), ord("}")]] = -1


class Fields:
    """Typed field access that raises InputError naming the file and the dotted field path."""

    def __init__(self, file: Path):
        self.file = file

    def fail(self, field: str, problem: str):
        raise InputError(self.file, printable(field) or ROOT_FIELD, problem)

    def get(self, obj: dict, key: str, where: str = ""):
        if key not in obj:
            self.fail(f"{where}.{key}" if where else key, "missing")
        return obj[key]

    def no_extra(self, obj: dict, allowed: set, where: str):
        extra = sorted(set(obj) - allowed)
        if extra:
            self.fail(f"{where}.{key_name(extra[0])}" if where else key_name(extra[0]), "unknown field")

    def mapping(self, v, field: str) -> dict:
        if not isinstance(v, dict):
            self.fail(field, f"expected an object, got {type(v).__name__}")
        return v

    def string(self, v, field: str) -> str:
        if not isinstance(v, str) or not v:
            self.fail(field, "expected a non-empty string")
        return v

    def integer(self, v, field: str, minimum: int | None = None, maximum: int | None = None) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(field, f"expected an integer, got {v!r:.40}")
        lo = INT64_RANGE[0] if minimum is None else minimum
        hi = INT64_RANGE[1] if maximum is None else maximum
        if v < lo:
            self.fail(field, f"expected an integer >= {lo}, got {show_number(v)}")
        if v > hi:
            self.fail(field, f"expected an integer <= {hi}, got {show_number(v)}")
        return v

    def array(self, v, field: str, shape: tuple, limit: float = MAX_ABS) -> np.ndarray:
        """Nested lists of exactly `shape` holding JSON numbers (not strings, not booleans), finite and at most
        `limit` in magnitude -> float64 array."""
        values = _nested_values(v, shape)
        if values is None:
            self.fail(field, f"expected numbers of shape {list(shape)}, got {_describe(v)}")
        for x in values:
            problem = number_problem(x, limit)
            if problem:
                self.fail(field, f"expected numbers of shape {list(shape)}: {problem}")
        return np.array(values, dtype=np.float64).reshape(shape)

    def rigid(self, v, field: str) -> np.ndarray:
        m = self.array(v, field, (4, 4))
        if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-9):
            self.fail(field, "last row must be [0, 0, 0, 1]")
        r = m[:3, :3]
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-5) or abs(np.linalg.det(r) - 1.0) > 1e-5:
            self.fail(field, "rotation part is not orthonormal with determinant +1")
        return m

    def sha(self, v, field: str) -> str:
        if not (isinstance(v, str) and len(v) == 64 and all(ch in "0123456789abcdef" for ch in v)):
            self.fail(field, "expected 64 lowercase hex digits (sha256)")
        return v


def key_name(key: str) -> str:
    """An object key as a part of a field name; one that is empty or starts or ends with white space is
    quoted, so that the field is never blank."""
    return key if key and key.strip() == key else json.dumps(key, ensure_ascii=False)


def key_field(key) -> str:
    """A key read from a file (any type) as part of a field name: key_name's quoting, then printable."""
    return printable(key_name(str(key)))


def printable(s: str) -> str:
    """s with every character that would break the one-line message (a newline, a control character, a lone
    surrogate) written as its escape: field names hold the user's keys."""
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in s)


def is_number(x) -> bool:
    """An int or a float (numpy's float64 is one), never a bool (an int to Python) or a numeric string."""
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def number_problem(x, limit: float = MAX_ABS) -> str | None:
    """None when x is a finite JSON number of magnitude <= limit, else what is wrong with it."""
    if not is_number(x):
        return f"{_describe(x)} is not a number"
    if isinstance(x, float) and not math.isfinite(x):
        return f"contains NaN or infinity ({x})"
    if abs(x) > limit:  # exact for integers of any size: no conversion to float
        return f"{show_number(x)} is beyond +-{limit:g}"
    return None


def show_number(x) -> str:
    """A number for a message; an integer too long to print in full (str() refuses > 4300 digits) is shown by
    its size."""
    if isinstance(x, int) and abs(x) >= 10 ** 18:
        return f"an integer of {x.bit_length()} bits"
    return f"{x:g}" if isinstance(x, float) else str(x)


def _nested_values(v, shape: tuple) -> list | None:
    """The leaves of nested lists of exactly `shape`, row-major, or None if the nesting differs."""
    if not shape:
        return None if isinstance(v, (list, dict)) else [v]
    if not isinstance(v, list) or len(v) != shape[0]:
        return None
    out = []
    for x in v:
        sub = _nested_values(x, shape[1:])
        if sub is None:
            return None
        out.extend(sub)
    return out


def _describe(v) -> str:
    if isinstance(v, list):
        return f"a list of {len(v)}"
    if isinstance(v, str):
        return f"the string {v!r:.40}"
    if isinstance(v, (bool, type(None))):
        return json.dumps(v)
    return type(v).__name__


def open_regular_file(path: Path, field: str = "file") -> BinaryIO:
    """A regular file opened for binary reading. A missing path, a directory, a FIFO or a device is refused with
    a one-line InputError; the path is opened without blocking (a plain open of a FIFO would hang) and then
    checked, so nothing can be swapped in between."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except FileNotFoundError:
        raise InputError(path, field, "not found") from None
    except (OSError, ValueError) as e:  # ValueError: a NUL byte or a lone surrogate in the path
        raise InputError(path, field, f"cannot open: {getattr(e, 'strerror', None) or e}") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise InputError(path, field, "not a file (a directory)" if stat.S_ISDIR(mode) else "not a regular file")
    return os.fdopen(fd, "rb")


def read_regular_file(path: Path, field: str = "file") -> bytes:
    """The bytes of a regular file, refused as open_regular_file says."""
    with open_regular_file(path, field) as f:
        try:
            return f.read()
        except OSError as e:
            raise InputError(path, field, f"cannot read: {e.strerror}") from None


def load_json(path: Path, file_field: str = "file", json_field: str = "json"):
    """Parse a JSON file strictly, refusing with a one-line InputError: a missing file, a directory, text that is
    not UTF-8 or not JSON, nesting deeper than MAX_JSON_DEPTH, a duplicate key, the non-JSON tokens NaN and
    Infinity, numbers out of range (integers beyond 64 bits, floats beyond a double) and lone surrogates.
    file_field and json_field name the field of problems with the file and with its syntax."""
    path = Path(path)
    raw = read_regular_file(path, file_field)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(path, file_field, "not UTF-8 text") from None
    return parse_json(text, path, json_field)


def parse_json(text: str, source: str | Path, json_field: str = "json"):
    """json.loads with the refusals of load_json; `source` names the file in errors."""
    _check_depth(text, source, json_field)
    state = _Strict()
    try:
        obj = json.loads(text, object_pairs_hook=state.object, parse_constant=state.constant,
                         parse_int=state.integer, parse_float=state.float)
    except json.JSONDecodeError as e:
        raise InputError(source, json_field, f"invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    if state.flagged or _SURROGATE_ESCAPE.search(text):
        state.refuse_first(obj, source)
    return obj


class _Refused:
    """What a parse hook returns in place of a value it refuses; load_json never lets one escape."""

    def __init__(self, problem: str):
        self.problem = problem


class _Strict:
    """The parse hooks. They cannot know where in the document they are, so they only mark what they refuse;
    refuse_first then finds the first mark in document order and names its field."""

    def __init__(self):
        self.duplicates = {}  # id(dict) -> (the dict, the repeated key)
        self.flagged = False

    def object(self, pairs):
        d = dict(pairs)
        if len(d) != len(pairs):
            seen = set()
            key = next(k for k, _ in pairs if k in seen or seen.add(k))
            self.duplicates[id(d)] = (d, key)
            self.flagged = True
        return d

    def constant(self, name: str):
        self.flagged = True
        return _Refused(f"{name} is not valid JSON: numbers must be finite")

    def integer(self, s: str):
        # More digits than any 64-bit integer: refused before int() (which also refuses > 4300 digits).
        if len(s.lstrip("-")) > 19 or not INT64_RANGE[0] <= int(s) <= INT64_RANGE[1]:
            self.flagged = True
            return _Refused(f"integer {s[:20]}{'...' if len(s) > 20 else ''} ({len(s.lstrip('-'))} digits) "
                            "is out of the 64-bit range")
        return int(s)

    def float(self, s: str):
        x = float(s)
        if not math.isfinite(x):
            self.flagged = True
            return _Refused(f"number {s[:20]}{'...' if len(s) > 20 else ''} is beyond the range of a double")
        return x

    def refuse_first(self, obj, source) -> None:
        stack = [(obj, [])]
        while stack:
            v, path = stack.pop()
            if isinstance(v, _Refused):
                _raise_at(source, path, v.problem)
            if isinstance(v, str) and _has_surrogate(v):
                _raise_at(source, path, "holds a lone surrogate (\\ud800-\\udfff): not a Unicode character")
            if isinstance(v, dict):
                if id(v) in self.duplicates:
                    key = self.duplicates[id(v)][1]
                    _raise_at(source, path + [key], "duplicate key: a JSON object must not repeat a key")
                bad_key = next((k for k in v if _has_surrogate(k)), None)
                if bad_key is not None:
                    _raise_at(source, path + [bad_key], "the key holds a lone surrogate: not a Unicode character")
                stack.extend((x, path + [k]) for k, x in reversed(v.items()))
            elif isinstance(v, list):
                stack.extend((x, path + [i]) for i, x in reversed(list(enumerate(v))))
        assert not self.flagged, "a value refused by a parse hook was not found in the document"


def _has_surrogate(s: str) -> bool:
    try:
        s.encode("utf-8")
        return False
    except UnicodeEncodeError:
        return True


def _raise_at(source, path: list, problem: str):
    """The field is the path up to its last object key; list indices after it (the element of a matrix)
    go into the problem, as the validators name a whole array."""
    n = len(path)
    while n and isinstance(path[n - 1], int):
        n -= 1
    field = printable(format_path(path[:n]))
    tail = "".join(f"[{i}]" for i in path[n:])
    raise InputError(source, field, f"{tail} {problem}" if tail else problem)


def format_path(path: list) -> str:
    """['frames', 1, 'images', 'CAM'] -> 'frames[1].images.CAM'; [] -> '<root>'."""
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{key_name(p)}" if out else key_name(p))
    return out or ROOT_FIELD


def _check_depth(text: str, source, json_field: str) -> None:
    """Refuse nesting deeper than MAX_JSON_DEPTH before the recursive parser sees it (200,000 levels would raise
    RecursionError). Brackets inside strings do not count; string contents never span lines, so the line holds."""
    if text.count("[") + text.count("{") <= MAX_JSON_DEPTH:
        return
    b = np.frombuffer(_STRING.sub('""', text).encode("utf-8"), dtype=np.uint8)
    depth = np.cumsum(_BRACKET_STEP[b], dtype=np.int64)
    if depth.size and depth.max() > MAX_JSON_DEPTH:
        at = int(np.argmax(depth > MAX_JSON_DEPTH))
        line = int(np.count_nonzero(b[:at] == ord("\n"))) + 1
        raise InputError(source, json_field, f"nested deeper than {MAX_JSON_DEPTH} levels at line {line}")


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
