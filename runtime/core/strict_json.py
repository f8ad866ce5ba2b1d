"""Strict JSON loading: duplicate keys, NaN, huge integers, lone surrogates and deep nesting are
refused with the file and the dotted field."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from runtime.core.errors import InputError
from runtime.core.fields import INT64_RANGE, ROOT_FIELD, key_name, printable
from runtime.core.regular_files import read_regular_file

MAX_JSON_DEPTH = 64  # our formats nest 6 deep at most; the JSON parser recurses, Python's limit is ~1000
# A JSON string, for the nesting scan (unrolled, so matching is linear). Raw newlines are invalid inside one.
_STRING = re.compile(r'"[^"\\\n]*(?:\\.[^"\\\n]*)*"')
_SURROGATE_ESCAPE = re.compile(r"\\u[dD][89abcdefABCDEF]")
_BRACKET_STEP = np.zeros(256, dtype=np.int64)  # byte -> change of nesting depth
_BRACKET_STEP[[ord("["), ord("{")]] = 1
_BRACKET_STEP[[ord("]"), ord("}")]] = -1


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
