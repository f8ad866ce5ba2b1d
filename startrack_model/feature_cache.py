"""A disk cache of backbone + FPN features for the stages that keep the backbone fixed (paper Sec. IV-A: clip
tracking, the STAR-Track fine-tune, the ablation). Each training frame's features are computed once, the first
time a clip needs them, exactly as a frozen live step computes them (eval mode, the same autocast), and stored
as their 16-bit bits in one memory-mapped file per FPN level; later steps, and later runs on the same backbone,
read them instead of decoding six JPEGs and running the backbone.

A cache belongs to one backbone and one list of frames: its fingerprint (the backbone, FPN and normaliser
tensors, the model config, the scenes and their frame tokens) and the autocast it was filled under (bfloat16 or
float32, as the run computes) are written beside it, and a cache made for anything else is refused. A frame's
flag is set only after its features are written, so a run that stops half-way leaves nothing that is read as
valid; runs that share a cache write the same bytes. The empty cache is made beside its directory and renamed
into place, so runs that start together agree on one.

An existing cache is checked before use and refused (InputError naming the file and what is wrong), never
repaired: cache.json must parse and match this run, every level file and done.bin must be a regular file of the
size cache.json implies, each done flag must be 0 or 1, and the features of a frame marked done must be finite.
The files are mapped read-only; they are remapped writable, after their sizes are checked again, only when this
run computes a frame that is not done yet.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
from pathlib import Path

import numpy as np
import torch

from runtime.core.atomic_io import write_json_atomic
from runtime.core.errors import InputError

CACHE_FORMAT = "startrack.feature_cache/2"  # /1 lacks "autocast" (one version of startrack wrote it); still read
CACHE_FORMAT_1 = "startrack.feature_cache/1"
INFO_FILE = "cache.json"
FEATURE_GROUPS = ("normalizer", "backbone", "fpn")
DTYPES = {"bfloat16": torch.bfloat16, "float16": torch.float16}
DONE_FILE = "done.bin"
DAMAGED = "the cache is damaged; use a new --feature-cache directory"


def backbone_fingerprint(model, frames: list[tuple[str, str]], dtype: str, decode: str = "exact") -> str:
    """sha256 over the backbone, FPN and normaliser tensors (BatchNorm statistics included), the config, the
    cached dtype, the (scene, frame token) list and, unless "exact" (what caches made before the choice existed
    hold), the image decode: what the cached features depend on."""
    h = hashlib.sha256()
    what = {"config": model.config.to_dict(), "dtype": dtype, "frames": frames}
    if decode != "exact":
        what["decode"] = decode
    h.update(json.dumps(what).encode())
    for group in FEATURE_GROUPS:
        for name, t in getattr(model, group).state_dict().items():
            h.update(f"{group}.{name}".encode())
            h.update(t.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()


class FeatureCache:
    """features(index, images) -> the L feature maps [V, C, h_l, w_l] (dtype) of frame `index` of `frames`.
    Opening an existing cache that does not match this run, or whose files are damaged, raises InputError and
    writes nothing. `writable` says whether this run has mapped the files for writing (it has computed a frame).
    decode: how the frames' images are decoded (the ClipDataset's), part of the fingerprint; no default, since a
    cache made before the option existed holds "exact" decodes and training defaults to "reduced"."""

    def __init__(self, root: str | Path, model, frames: list[tuple[str, str]], *, decode: str,
                 dtype: str = "bfloat16", autocast: bool = True):
        self.root = Path(root)
        self.model = model
        self.dtype = DTYPES[dtype]
        self.autocast = autocast
        self.shapes = feature_shapes(model)
        fingerprint = backbone_fingerprint(model, frames, dtype, decode)
        info = {"format": CACHE_FORMAT, "fingerprint": fingerprint, "dtype": dtype,
                "autocast": "bfloat16" if autocast else "float32", "frames": len(frames),
                "shapes": [list(s) for s in self.shapes]}
        info_path = self.root / INFO_FILE
        if not info_path.exists():
            self._create(info)
        check_info(info_path, read_info(info_path), info)
        self.files = [(self.root / f"level{l}.bin", np.int16, (len(frames),) + s) for l, s in enumerate(self.shapes)]
        self.files.append((self.root / DONE_FILE, np.uint8, (len(frames),)))
        self.writable = False
        *self.levels, self.done = self._map("r")
        check_done(self.root / DONE_FILE, self.done)
        self.hits = self.misses = 0

    def _create(self, info: dict) -> None:
        """Make the empty cache beside root and rename it into place, so runs that start together share one."""
        if self.root.exists() and (not self.root.is_dir() or any(self.root.iterdir())):
            raise InputError(self.root, "--feature-cache", f"exists and holds no {INFO_FILE}")
        tmp = self.root.with_name(f".{self.root.name}.partial-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for l, shape in enumerate(self.shapes):
            np.memmap(tmp / f"level{l}.bin", dtype=np.int16, mode="w+", shape=(info["frames"],) + shape).flush()
        np.memmap(tmp / DONE_FILE, dtype=np.uint8, mode="w+", shape=(info["frames"],)).flush()
        write_json_atomic(tmp / INFO_FILE, info, indent=1, field="--feature-cache")
        try:
            os.rename(tmp, self.root)  # replaces an empty directory; fails if another run got there first
        except OSError:
            shutil.rmtree(tmp, ignore_errors=True)
            if not (self.root / INFO_FILE).exists():
                raise

    def has(self, index: int) -> bool:
        """Whether the frame's features are stored (its done flag is set)."""
        return bool(self.done[index])

    def features(self, index: int, images: np.ndarray | None) -> list[torch.Tensor]:
        """The frame's features from the cache; computed from images [V, H, W, 3] uint8 (and stored) if absent.
        Raises InputError naming the level file if a frame marked done holds NaN or inf."""
        if self.done[index]:
            self.hits += 1
            return self._read(index)
        if images is None:
            raise ValueError(f"frame {index} is not cached and no images were given")
        self.misses += 1
        feats = self.compute(images)
        if not self.writable:
            *self.levels, self.done = self._map("r+")
            self.writable = True
        for level, f in zip(self.levels, feats):
            level[index] = f.view(torch.int16).numpy()
            level.flush()
        self.done[index] = 1
        self.done.flush()
        return feats

    def _read(self, index: int) -> list[torch.Tensor]:
        """The stored features of a frame marked done, each checked finite."""
        feats = []
        for (path, _, _), level in zip(self.files, self.levels):
            f = torch.from_numpy(np.array(level[index])).view(self.dtype)
            if not bool(torch.isfinite(f).all()):
                raise InputError(path, "features", f"frame {index} holds NaN or inf; {DAMAGED}")
            feats.append(f)
        return feats

    def _map(self, mode: str) -> list[np.memmap]:
        """Every cache file mapped in mode ("r" or "r+"), each checked first to be a regular file of its size:
        numpy's "r+" would extend a short file, so nothing is mapped until all of them are checked."""
        for path, dtype, shape in self.files:
            check_file(path, int(np.prod(shape)) * np.dtype(dtype).itemsize)
        maps = []
        for path, dtype, shape in self.files:
            try:
                maps.append(np.memmap(path, dtype=dtype, mode=mode, shape=shape))
            except (OSError, ValueError) as e:
                raise InputError(path, "file", f"cannot be mapped: {_one_line(e)}") from None
        return maps

    def compute(self, images: np.ndarray) -> list[torch.Tensor]:
        """What a frozen live step computes: the backbone in eval mode under the same autocast, rounded to dtype."""
        assert not (self.model.backbone.training or self.model.fpn.training), "the cached backbone must be frozen"
        device = next(self.model.parameters()).device
        with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=self.autocast):
            feats = self.model.extract_features(torch.from_numpy(images).to(device))
        return [f.to(self.dtype).cpu().contiguous() for f in feats]


def read_info(path: Path):
    """The parsed cache.json; InputError(path, "file") if it cannot be read or is not JSON."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError, RecursionError) as e:
        raise InputError(path, "file", f"unreadable: {_one_line(e)}") from None


def check_info(path: Path, found, info: dict) -> None:
    """Refuse a cache.json (found) that is not this run's (info): InputError naming the key that differs."""
    if not isinstance(found, dict) or found.get("format") not in (CACHE_FORMAT, CACHE_FORMAT_1):
        raise InputError(path, "format", f"expected {CACHE_FORMAT!r}")
    if found["format"] == CACHE_FORMAT_1:  # filled under an autocast it does not record: any run reads it
        info = {k: v for k, v in dict(info, format=CACHE_FORMAT_1).items() if k != "autocast"}
    elif (found.get("autocast") in ("bfloat16", "float32") and found["autocast"] != info["autocast"]
          and {**found, "autocast": info["autocast"]} == info):
        raise InputError(path, "autocast", f"the cache was filled under {found['autocast']}, this run computes "
                                           f"in {info['autocast']}; pass "
                                           f"{'--bf16' if found['autocast'] == 'bfloat16' else '--no-bf16'}"
                                           " or use a new --feature-cache directory")
    if found.get("fingerprint") != info["fingerprint"]:
        raise InputError(path, "fingerprint", "the cache was made for another backbone, config, set of frames or "
                                              "image decode (--decode); "
                                              "use a new --feature-cache directory")
    for key in info:
        if key not in found:
            raise InputError(path, key, f"missing; {DAMAGED}")
        if found[key] != info[key] or type(found[key]) is not type(info[key]):
            raise InputError(path, key, f"expected {_short(info[key])}, found {_short(found[key])}; {DAMAGED}")
    for key in found:
        if key not in info:
            raise InputError(path, key if key.isprintable() and len(key) <= 80 else _short(key),
                             f"unexpected key; {DAMAGED}")


def check_file(path: Path, size: int) -> None:
    """Refuse a cache file that is missing, not a regular file, or not `size` bytes long."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise InputError(path, "file", f"missing; {DAMAGED}") from None
    except OSError as e:
        raise InputError(path, "file", f"unreadable: {_one_line(e)}") from None
    if not stat.S_ISREG(st.st_mode):
        kind = "a directory" if stat.S_ISDIR(st.st_mode) else "not a regular file"
        raise InputError(path, "file", f"is {kind}; {DAMAGED}")
    if st.st_size != size:
        raise InputError(path, "size", f"{st.st_size} bytes, expected {size}; {DAMAGED}")


def check_done(path: Path, done: np.ndarray) -> None:
    """Refuse a done.bin with a flag other than 0 or 1."""
    bad = np.flatnonzero(done > 1)
    if len(bad):
        raise InputError(path, "done", f"frame {int(bad[0])} has flag {int(done[bad[0]])}, expected 0 or 1; {DAMAGED}")


def _short(value, limit: int = 80) -> str:
    """repr(value) on one line, cut to about `limit` characters."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _one_line(e: Exception) -> str:
    """The exception's message with its whitespace runs (newlines included) made single spaces."""
    return " ".join(str(e).split())


def feature_shapes(model) -> list[tuple[int, ...]]:
    """[V, C, h_l, w_l] per FPN level, as the model computes them (one forward of a blank frame)."""
    cfg = model.config
    blank = torch.zeros(cfg.num_cams, cfg.image_height, cfg.image_width, 3, dtype=torch.uint8,
                        device=next(model.parameters()).device)
    modes = {m: m.training for m in model.modules()}
    model.eval()
    with torch.no_grad():
        shapes = [tuple(f.shape) for f in model.extract_features(blank)]
    for m, training in modes.items():
        m.train(training)
    return shapes
