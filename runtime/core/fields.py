"""Validation at the boundary: typed field access that names the file and the dotted field, and the
names and numbers in one printable line."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from runtime.core.errors import InputError

ROOT_FIELD = "<root>"  # the field name of a file's top-level value
INT64_RANGE = (-(2 ** 63), 2 ** 63 - 1)
MAX_ABS = 1e9  # metres, pixels, m/s: far beyond any real scene, and products of a few such values stay finite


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

    def sequence(self, v, field: str) -> list:
        """v itself, refused unless it is a JSON list."""
        if not isinstance(v, list):
            self.fail(field, f"expected a list, got {_describe(v)}")
        return v

    def boolean(self, v, field: str) -> bool:
        """v itself, refused unless it is JSON true or false (not 0, 1 or a string)."""
        if not isinstance(v, bool):
            self.fail(field, f"expected true or false, got {_describe(v)}")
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

    def quaternion(self, v, field: str, tolerance: float = 1e-3) -> np.ndarray:
        """4 finite numbers (w, x, y, z) whose norm is 1 within `tolerance` -> float64 array [4]."""
        q = self.array(v, field, (4,))
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > tolerance:
            self.fail(field, f"quaternion norm {norm:.4f} is not 1")
        return q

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
