"""One graph file of an artifacts directory, read once: a regular file, its hash, no external data."""

from __future__ import annotations

import errno
import hashlib
import os
import stat
from pathlib import Path

from runtime.artifacts.contract import GraphSpec
from runtime.artifacts.external_data import external_tensor
from runtime.artifacts.formats import MANIFEST_FILE
from runtime.core.errors import InputError

GRAPH_MAX_BYTES = (1 << 31) - 1  # protobuf's limit: a larger graph would need external data, which is refused


def read_graph_file(path: Path, spec: GraphSpec) -> bytes:
    """The graph's bytes, once: a regular file in the artifacts directory itself (never a symbolic link, which
    could lead anywhere), hashing to what the manifest says, all its tensors inside it. The session is made from
    these same bytes, so nothing can be swapped in after the checks."""
    where = f"{MANIFEST_FILE} graphs.{spec.name}.file"
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)  # a FIFO must not block us
    except FileNotFoundError:
        raise InputError(path, "file", f"not found (named by {where})") from None
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise InputError(path, "file", f"is a symbolic link (named by {where}); a graph must be a regular "
                                           "file inside the artifacts directory") from None
        raise InputError(path, "file", f"cannot open: {e.strerror}") from None
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise InputError(path, "file", f"not a regular file (named by {where})")
        if st.st_size > GRAPH_MAX_BYTES:
            raise InputError(path, "file", f"{st.st_size} bytes: larger than protobuf's 2 GiB limit")
        data = f.read(GRAPH_MAX_BYTES + 1)
    actual = hashlib.sha256(data).hexdigest()
    if actual != spec.sha256:
        raise InputError(path, "sha256", f"file hashes to {actual[:16]}..., {MANIFEST_FILE} graphs.{spec.name}.sha256 "
                                         f"says {spec.sha256[:16]}... (corrupted or replaced)")
    try:
        outside = external_tensor(data)
    except ValueError as e:
        raise InputError(path, "onnx", f"not an ONNX model: {e}") from None
    if outside is not None:
        raise InputError(path, "external_data", f"tensor {outside} keeps its values in another file (ONNX external "
                                                "data); every graph must be one self-contained file")
    return data
