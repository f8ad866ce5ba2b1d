"""Damaged input files for the refusal tests."""

from __future__ import annotations

from pathlib import Path


def corrupt_jpeg(path: Path) -> None:
    """Damage the entropy-coded data, not the header: read_scene accepts it, libjpeg decodes it grey and warns."""
    data = bytearray(path.read_bytes())
    for i in range(data.index(b"\xff\xda") + 40, len(data) - 10, 37):
        data[i] ^= 0x55
    path.write_bytes(bytes(data))
