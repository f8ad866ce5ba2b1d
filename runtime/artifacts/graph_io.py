"""The check of a loaded graph's names, dtypes and shapes against its manifest entry, for any backend."""

from __future__ import annotations

from runtime.artifacts.contract import GraphSpec, shape_text
from runtime.artifacts.formats import MANIFEST_FILE
from runtime.core.errors import InputError


def check_io(path, spec: GraphSpec, kind: str, actual: list[tuple[str, str, tuple]]) -> None:
    """A loaded graph's `kind` ("inputs" | "outputs") as its backend reports them, each (name, numpy dtype name,
    shape with an int per fixed axis and None or a str per dynamic one), against the manifest's spec: the same
    names in the same order, the same dtypes, a fixed size where the manifest fixes one and a dynamic axis where
    it names one."""
    declared = spec.inputs if kind == "inputs" else spec.outputs
    names = [name for name, _, _ in actual]
    if names != [t.name for t in declared]:
        raise InputError(path, kind, f"the graph's {kind} are {names}, {MANIFEST_FILE} graphs.{spec.name} "
                                     f"names {[t.name for t in declared]}")
    for t, (_, dtype, shape) in zip(declared, actual):
        if dtype != t.dtype:
            raise InputError(path, f"{kind}.{t.name}.dtype", f"the graph has {dtype}, {MANIFEST_FILE} says {t.dtype}")
        shape = tuple(d if isinstance(d, int) else (d or "?") for d in shape)
        if len(shape) != len(t.shape) or any(
                (isinstance(e, int) and d != e) or (isinstance(e, str) and isinstance(d, int))
                for d, e in zip(shape, t.shape)):
            raise InputError(path, f"{kind}.{t.name}.shape",
                             f"the graph has {shape_text(shape)}, {MANIFEST_FILE} graphs.{spec.name} "
                             f"says {shape_text(t.shape)}")
