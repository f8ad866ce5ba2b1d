"""Checkpoints: {"format", "config", "model", "meta"} saved atomically, loaded only with weights_only=True
and validated field by field, so a crafted file is refused before any of it is trusted."""

from __future__ import annotations

import io
import math
import zipfile
from pathlib import Path

import torch

from runtime.core.atomic_io import write_bytes_atomic
from runtime.core.errors import InputError
from runtime.core.fields import key_field
from runtime.core.regular_files import file_sha256
from runtime.tracking.model_config import ModelConfig
from startrack_model.builder import build_model
from startrack_model.model import StarTrack

CHECKPOINT_FORMAT = "startrack.checkpoint/1"
HALF_FORMAT = "startrack.checkpoint-half/1"  # a model-only copy in float16, for carrying (save_half_checkpoint)
_KEYS = {"format", "config", "model", "meta"}
_OPTIONAL_KEYS = {"train"}  # optimiser/scheduler state for --resume, left to the trainer
MAX_PICKLE_BYTES = 64 << 20  # the archive's data.pkl: names, config, meta and tensor records, never the weights
# Training state beyond the weights: AdamW's two moments per parameter (2x), the auxiliary head and its moments,
# per-parameter step counters and RNG states: 3x the weights plus this slack bounds every file train writes.
TRAIN_SLACK_BYTES = 64 << 20
MAX_META_DEPTH = 16


def save_checkpoint(path: str | Path, model: StarTrack, cfg: ModelConfig, meta: dict | None = None,
                    train: dict | None = None) -> None:
    """Write atomically: a crash leaves either the old file or the new one. Serialised in memory first so
    the zip's record prefix is always "archive" (not the temp name): same weights, same bytes, same sha256."""
    obj = {"format": CHECKPOINT_FORMAT, "config": cfg.to_dict(),
           "model": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
           "meta": dict(meta or {})}
    if train is not None:
        obj["train"] = train
    buf = io.BytesIO()
    torch.save(obj, buf)
    # Never write a file that load_checkpoint would refuse (e.g. meta holding a non-plain object).
    buf.seek(0)
    torch.load(buf, weights_only=True, map_location="cpu")
    write_bytes_atomic(path, buf.getvalue())


def _check_archive(path: Path) -> None:
    """torch.save writes a zip whose members are stored, not compressed: refuse anything else before torch reads
    a byte of it, so no member can inflate beyond the file's own size (a zip bomb), and a raw pickle never
    reaches torch's legacy loader."""
    try:
        with zipfile.ZipFile(path) as zf:
            members = zf.infolist()
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise InputError(path, "file", f"not a weights-only checkpoint (not a torch zip archive: {type(e).__name__})") \
            from None
    for m in members:
        if m.compress_type != zipfile.ZIP_STORED:
            raise InputError(path, m.filename,
                             "compressed member (torch.save stores members uncompressed; refusing what could "
                             "inflate beyond the file size)")
        if m.filename.endswith(".pkl") and m.file_size > MAX_PICKLE_BYTES:
            raise InputError(path, m.filename, f"{m.file_size} bytes of pickle, at most {MAX_PICKLE_BYTES}")
    declared = sum(m.file_size for m in members)
    if declared > path.stat().st_size:
        raise InputError(path, "file", f"members declare {declared} bytes, more than the file's {path.stat().st_size}")


def _tensor_bytes(obj) -> int:
    """Bytes of every tensor inside obj, at any depth (an explicit stack: no nesting hides a tensor)."""
    total, stack = 0, [obj]
    while stack:
        x = stack.pop()
        if isinstance(x, torch.Tensor):
            total += x.numel() * x.element_size()
        elif isinstance(x, dict):
            stack.extend(x.values())
        elif isinstance(x, (list, tuple)):
            stack.extend(x)
    return total


def _check_meta(path: Path, value, field: str = "meta", depth: int = 0) -> None:
    """meta holds JSON-like values only: str keys, str, bool, int, finite float, None, lists and mappings."""
    if depth > MAX_META_DEPTH:
        raise InputError(path, field, f"nested deeper than {MAX_META_DEPTH}")
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                raise InputError(path, field, f"key {k!r} is not a string")
            _check_meta(path, v, f"{field}.{key_field(k)}", depth + 1)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_meta(path, v, f"{field}[{i}]", depth + 1)
    elif isinstance(value, float):
        if not math.isfinite(value):
            raise InputError(path, field, "not a finite number")
    elif not (value is None or isinstance(value, (str, bool, int))):
        raise InputError(path, field, f"expected a plain JSON-like value, got {type(value).__name__}")


def load_archive(path: str | Path, formats: tuple[str, ...]) -> dict:
    """The top-level mapping of a torch.save archive whose "format" is one of formats, read with weights_only=True
    once its zip is known to be plain (_check_archive); tensors memory-mapped. Raises InputError naming the file
    and the field; the rest of the mapping is the caller's to check."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file", "not found (expected a startrack checkpoint)")
    _check_archive(path)
    try:
        obj = torch.load(path, weights_only=True, map_location="cpu", mmap=True)
    except Exception as e:  # noqa: BLE001 - any failure here means the bytes are not a checkpoint we trust
        raise InputError(path, "file", f"not a weights-only checkpoint ({type(e).__name__})") from None
    if not isinstance(obj, dict):
        raise InputError(path, "file", "not a weights-only checkpoint (expected a mapping at the top level)")
    if obj.get("format") not in formats:
        expected = " or ".join(repr(f) for f in formats)
        raise InputError(path, "format", f"expected {expected}, got {obj.get('format')!r}")
    return obj


def check_meta(path: str | Path, meta) -> None:
    """meta as every startrack weights file holds it: a mapping of JSON-like values; raises InputError."""
    if not isinstance(meta, dict):
        raise InputError(path, "meta", "expected a mapping")
    _check_meta(Path(path), meta)


def check_header(path: str | Path, obj: dict, required: frozenset, optional: frozenset = frozenset()) -> ModelConfig:
    """The top level of a weights file (load_archive): every required key, none beyond required | optional, its
    meta checked; -> its "config" as a ModelConfig. Raises InputError naming file and field."""
    missing = sorted(required - set(obj))
    if missing:
        raise InputError(path, missing[0], "missing")
    unknown = sorted(set(obj) - required - optional, key=str)  # a crafted pickle may hold non-str keys
    if unknown:
        raise InputError(path, key_field(unknown[0]), "unknown field")
    check_meta(path, obj["meta"])
    try:
        return ModelConfig.from_dict(obj["config"], source=str(path))
    except (TypeError, ValueError) as e:
        raise InputError(path, "config", f"invalid ({e})") from None


def read_checkpoint(path: str | Path, fmt: str = CHECKPOINT_FORMAT) -> dict:
    """The validated checkpoint dict with "config" as a ModelConfig; raises InputError naming file and field.
    Tensors are memory-mapped, so their bytes are only read once their shapes match what the config builds.
    fmt: the format expected (HALF_FORMAT for a float16 copy)."""
    path = Path(path)
    obj = load_archive(path, (fmt,))
    cfg = check_header(path, obj, _KEYS, _OPTIONAL_KEYS)
    state = obj["model"]
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                              for k, v in state.items()):
        raise InputError(path, "model", "expected a mapping of parameter names to tensors")
    # The weights themselves are checked key by key against the config in _check_state.
    with torch.device("meta"):
        weights = _tensor_bytes(build_model(cfg, source=str(path)).state_dict())
    if "train" in obj and _tensor_bytes(obj["train"]) > 3 * weights + TRAIN_SLACK_BYTES:
        raise InputError(path, "train", f"holds {_tensor_bytes(obj['train'])} bytes of tensors, more than training "
                                        f"state for {weights} bytes of weights can need")
    return dict(obj, config=cfg)


def _check_state(path: Path, cfg: ModelConfig, state: dict) -> None:
    # The expected shapes come from a model on the meta device: no memory, so a crafted config cannot
    # make us allocate before the file is known to match it.
    with torch.device("meta"):
        expected = build_model(cfg, source=str(path)).state_dict()
    for key in sorted(expected.keys() - state.keys()):
        raise InputError(path, f"model.{key}", "missing")
    for key in sorted(state.keys() - expected.keys()):
        raise InputError(path, f"model.{key_field(key)}", "unexpected key for this config")
    for key, ref in expected.items():
        got = state[key]
        if got.shape != ref.shape:
            raise InputError(path, f"model.{key}", f"expected shape {list(ref.shape)}, got {list(got.shape)}")
        if got.dtype != ref.dtype:
            raise InputError(path, f"model.{key}", f"expected dtype {ref.dtype}, got {got.dtype}")
        if got.is_floating_point() and not bool(torch.isfinite(got).all()):
            raise InputError(path, f"model.{key}", "contains NaN or inf")


def load_checkpoint(path: str | Path) -> tuple[StarTrack, ModelConfig, str]:
    """-> (model in eval mode on CPU, its config, sha256 of the file)."""
    path = Path(path)
    digest = file_sha256(path) if path.is_file() else ""
    obj = read_checkpoint(path)
    cfg = obj["config"]
    _check_state(path, cfg, obj["model"])
    model = build_model(cfg, source=str(path))
    model.load_state_dict(obj["model"], strict=True)
    return model.eval(), cfg, digest


def save_half_checkpoint(src: str | Path, dst: str | Path) -> None:
    """A model-only copy of the checkpoint src with its floating-point tensors in float16 (half the bytes), to carry
    a checkpoint off a machine that lets only small files out; expand_half_checkpoint makes it an ordinary one."""
    model, cfg, _ = load_checkpoint(src)
    half = {}
    for key, value in model.state_dict().items():
        value = value.detach().cpu()
        if value.is_floating_point():
            value = value.to(torch.float16)
            if not bool(torch.isfinite(value).all()):
                raise InputError(src, f"model.{key}", "holds values beyond float16's range; keep the float32 file")
        half[key] = value.clone()
    obj = {"format": HALF_FORMAT, "config": cfg.to_dict(), "model": half,
           "meta": dict(read_checkpoint(src)["meta"], half_of=Path(src).name)}
    buf = io.BytesIO()
    torch.save(obj, buf)
    write_bytes_atomic(dst, buf.getvalue())


def expand_half_checkpoint(src: str | Path, dst: str | Path) -> None:
    """The float16 copy src (save_half_checkpoint) -> an ordinary model-only checkpoint dst in float32, checked key
    by key as load_checkpoint checks one."""
    src = Path(src)
    obj = read_checkpoint(src, fmt=HALF_FORMAT)
    cfg = obj["config"]
    for key, value in obj["model"].items():
        if value.is_floating_point() and value.dtype != torch.float16:
            raise InputError(src, f"model.{key}", f"expected dtype torch.float16, got {value.dtype}")
    state = {k: v.float() if v.is_floating_point() else v for k, v in obj["model"].items()}
    _check_state(src, cfg, state)
    model = build_model(cfg, source=str(src))
    model.load_state_dict(state, strict=True)
    save_checkpoint(dst, model, cfg, meta=obj["meta"])
