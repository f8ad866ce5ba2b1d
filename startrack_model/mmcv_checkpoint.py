"""read_mmcv_checkpoint: an mmcv checkpoint (DETR3D's, MUTR3D's: {meta, state_dict, optimizer}, zip or legacy
serialisation) read with torch.load(weights_only=True), so tensors and plain values only, never code."""

from __future__ import annotations

import hashlib
import io
import pickle
import re
import warnings
import zipfile
from pathlib import Path

import numpy as np
import torch

from runtime.core.errors import InputError
from runtime.core.fields import key_field, printable
from runtime.core.regular_files import open_regular_file

TOP_LEVEL = ("state_dict", "meta", "optimizer")  # what mmcv's save_checkpoint writes
MAX_FILE_BYTES = 4 << 30  # a ResNet-101 DETR3D is ~0.2 GiB, with Adam's two moments ~0.7 GiB
MAX_CONFIG_LINE = 200  # characters of meta.config's first line kept for the report
# mmcv < 1.3 / mmdet v1 spelling of a DCN block's offset conv (ModulatedDeformConv2dPack._load_from_state_dict).
LEGACY_DCN_OFFSET = re.compile(r"^(.+\.conv2)_offset\.(weight|bias)$")
_GLOBAL = re.compile(r"GLOBAL (\S+)")


def numpy_safe_globals() -> list:
    """Exactly what a numpy scalar or dtype in mmcv's meta needs: the scalar reconstructor under the names numpy 1.x
    and 2.x pickles give it, numpy.dtype, and the dtype classes numpy.dtypes.*DType (a dtype's own type in
    numpy >= 1.25, whose __setstate__ the unpickler calls). Never ndarray, never a class that runs code."""
    try:
        from numpy._core.multiarray import scalar  # numpy 2 (1.26 ships the alias for reading its pickles)
    except ImportError:  # pragma: no cover - numpy < 1.26
        from numpy.core.multiarray import scalar
    dtype_classes = [c for c in (getattr(np.dtypes, n) for n in dir(np.dtypes) if n.endswith("DType"))
                     if isinstance(c, type) and issubclass(c, np.dtype)]
    return [(scalar, "numpy.core.multiarray.scalar"), (scalar, "numpy._core.multiarray.scalar"), np.dtype,
            *dtype_classes]


def _read_bytes(path: Path) -> bytes:
    with open_regular_file(path) as f:
        size = f.seek(0, io.SEEK_END)
        if size > MAX_FILE_BYTES:
            raise InputError(path, "file", f"{size} bytes, more than any DETR3D/MUTR3D checkpoint "
                                           f"({MAX_FILE_BYTES} at most)")
        f.seek(0)
        return f.read()


def _check_zip(path: Path, data: bytes) -> None:
    """torch.save's zip stores its members uncompressed: refuse anything else before torch reads it, so no member
    inflates beyond the file (a zip bomb). The legacy serialisation is one pickle stream and needs no such check."""
    if not data.startswith(b"PK\x03\x04"):
        return
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            members = zf.infolist()
    except (zipfile.BadZipFile, ValueError, EOFError) as e:
        raise InputError(path, "file", f"not a readable torch checkpoint (truncated or corrupt zip "
                                       f"archive: {type(e).__name__})") from None
    for m in members:
        if m.compress_type != zipfile.ZIP_STORED:
            raise InputError(path, key_field(m.filename), "compressed member (torch.save stores members "
                                                          "uncompressed)")
    declared = sum(m.file_size for m in members)
    if declared > len(data):
        raise InputError(path, "file", f"members declare {declared} bytes, more than the file's {len(data)}")


def _load(path: Path, data: bytes):
    """torch.load(weights_only=True) with numpy's scalars and dtypes allowed for this call only."""
    try:
        with torch.serialization.safe_globals(numpy_safe_globals()), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. "Detected pickle protocol 4": the error, if any, says enough
            return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        found = _GLOBAL.search(str(e))
        if found:
            raise InputError(path, "file", f"holds the global {printable(found[1])}, which is not read (only tensors, "
                                           "plain values and numpy scalars/dtypes are; nothing was run)") from None
        # torch's message is a paragraph; the unpickler's own reason is the first line after this marker
        after = str(e).partition("WeightsUnpickler error:")[2]
        reason = next((ln.strip() for ln in after.splitlines() if ln.strip()), type(e).__name__)
        raise InputError(path, "file", f"not a weights-only checkpoint ({printable(reason)[:200]})") from None
    except Exception as e:  # noqa: BLE001 - torch raises RuntimeError, EOFError, KeyError.. on bad bytes
        raise InputError(path, "file", f"not a readable torch checkpoint (truncated or corrupt: "
                                       f"{type(e).__name__})") from None


def _summarise_meta(meta) -> dict:
    """The facts worth reporting or checking, as plain strings: mmcv_version, the config's first line, and the
    class names the model was trained with (CLASSES); everything else in meta is left unread."""
    out = {}
    if isinstance(meta, dict):
        if isinstance(meta.get("mmcv_version"), str):
            out["mmcv_version"] = printable(meta["mmcv_version"])[:MAX_CONFIG_LINE]
        if isinstance(meta.get("config"), str) and meta["config"].strip():
            out["config"] = printable(meta["config"].strip().splitlines()[0])[:MAX_CONFIG_LINE]
        classes = meta.get("CLASSES")
        if isinstance(classes, (list, tuple)) and all(isinstance(c, str) for c in classes):
            out["classes"] = [printable(c)[:MAX_CONFIG_LINE] for c in classes]
    return out


def _state_dict_of(path: Path, obj) -> tuple[dict, object, list[str]]:
    """-> (state_dict, meta, top-level entries ignored)."""
    if not isinstance(obj, dict):
        raise InputError(path, "file", f"expected a mapping at the top level, got {type(obj).__name__}")
    if "state_dict" in obj:
        for key in obj:
            if key not in TOP_LEVEL:
                raise InputError(path, key_field(key), f"unknown top-level entry (an mmcv checkpoint holds "
                                                       f"{', '.join(TOP_LEVEL)})")
        return obj["state_dict"], obj.get("meta"), [k for k in ("optimizer",) if k in obj]
    if obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        return obj, None, []  # a bare state_dict (publish_model-style tools may write one)
    raise InputError(path, "state_dict", "missing (expected an mmcv checkpoint {meta, state_dict, optimizer} or a "
                                         "bare mapping of names to tensors)")


def _as_float32(path: Path, key: str, t) -> torch.Tensor:
    """float32, or int64 for a BatchNorm's num_batches_tracked (fp16-trained weights come out float32)."""
    field = f"state_dict.{key_field(key)}"
    if not isinstance(t, torch.Tensor):
        raise InputError(path, field, f"expected a tensor, got {type(t).__name__}")
    if t.layout != torch.strided or t.is_complex() or t.dtype == torch.bool or t.is_quantized:
        raise InputError(path, field, f"expected a dense real tensor, got {t.dtype} {t.layout}")
    if key.endswith("num_batches_tracked"):
        return t.to(torch.int64)
    return t.to(torch.float32)


def read_mmcv_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict]:
    """-> (state_dict: name -> float32 tensor (num_batches_tracked int64), meta: plain facts for the report:
    sha256 of the file, mmcv_version and the config's first line when the file has them, `ignored` top-level
    entries, `legacy_dcn_keys` renamed). optimizer and the rest of meta are never looked at; the state_dict's
    `_metadata` (module versions) is dropped. Bad input -> InputError naming the file and the field."""
    path = Path(path)
    data = _read_bytes(path)
    _check_zip(path, data)
    obj = _load(path, data)
    raw, meta, ignored = _state_dict_of(path, obj)
    if not isinstance(raw, dict):
        raise InputError(path, "state_dict", f"expected a mapping of names to tensors, got {type(raw).__name__}")
    state: dict[str, torch.Tensor] = {}
    renamed = 0
    for key, value in raw.items():  # a plain dict: OrderedDict's _metadata does not come along
        if not isinstance(key, str):
            raise InputError(path, f"state_dict.{key_field(key)}", "expected a string key")
        old = LEGACY_DCN_OFFSET.match(key)
        name = f"{old[1]}.conv_offset.{old[2]}" if old else key
        if name in state:
            raise InputError(path, f"state_dict.{key_field(key)}", f"a second tensor for {name} (both the legacy "
                                                                   "conv2_offset and conv2.conv_offset spellings)")
        state[name] = _as_float32(path, key, value)
        renamed += bool(old)
    summary = {"sha256": hashlib.sha256(data).hexdigest(), **_summarise_meta(meta), "ignored": ignored,
               "legacy_dcn_keys": renamed}
    return state, summary
