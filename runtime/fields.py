"""Validation at the boundary: typed field access that names the file and the dotted field, JSON loading, hashes."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from runtime.errors import InputError


class Fields:
    """Typed field access that raises InputError naming the file and the dotted field path."""

    def __init__(self, file: Path):
        self.file = file

    def fail(self, field: str, problem: str):
        raise InputError(self.file, field, problem)

    def get(self, obj: dict, key: str, where: str = ""):
        if key not in obj:
            self.fail(f"{where}.{key}" if where else key, "missing")
        return obj[key]

    def no_extra(self, obj: dict, allowed: set, where: str):
        extra = sorted(set(obj) - allowed)
        if extra:
            self.fail(f"{where}.{extra[0]}" if where else extra[0], "unknown field")

    def mapping(self, v, field: str) -> dict:
        if not isinstance(v, dict):
            self.fail(field, f"expected an object, got {type(v).__name__}")
        return v

    def string(self, v, field: str) -> str:
        if not isinstance(v, str) or not v:
            self.fail(field, "expected a non-empty string")
        return v

    def integer(self, v, field: str, minimum: int | None = None) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(field, f"expected an integer, got {v!r:.40}")
        if minimum is not None and v < minimum:
            self.fail(field, f"expected an integer >= {minimum}, got {v}")
        return v

    def array(self, v, field: str, shape: tuple) -> np.ndarray:
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            self.fail(field, f"expected numbers of shape {list(shape)}")
        if a.shape != shape or any(isinstance(x, bool) for x in np.asarray(v, dtype=object).ravel()):
            self.fail(field, f"expected numbers of shape {list(shape)}, got shape {list(a.shape)}")
        if not np.all(np.isfinite(a)):
            self.fail(field, "contains NaN or infinity")
        return a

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


def load_json(path: Path):
    """Parse a JSON file, refusing a missing, non-UTF-8 or malformed one with a one-line InputError."""
    if not path.is_file():
        raise InputError(path, "file", "not found")
    try:
        return json.loads(path.read_text())
    except UnicodeDecodeError:
        raise InputError(path, "file", "not UTF-8 text") from None
    except json.JSONDecodeError as e:
        raise InputError(path, "json", f"invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
