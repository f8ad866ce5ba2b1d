"""A feature cache that does not match cache.json is refused, never repaired: a short, long, missing or directory
level file or done.bin, a done flag other than 0/1, NaN or inf features of a frame marked done, or a cache.json
that does not parse or does not match each raise one InputError naming the file and the field, and leave every
cache file as it was. Entries not done yet are still computed and stored. The fuzz test (derandomised, like
tests/runtime/test_fuzz_inputs.py) mutates the files of a filled cache and reads it back: InputError or success,
never another exception, never a changed file."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from small_model_setup import randomize
from test_train import SIX_CAMS

from runtime.cli.main import main
from runtime.core.errors import InputError
from runtime.scenes.reader import read_scene
from runtime.scenes.synth import write_scene
from startrack_model.builder import build_model
from startrack_model.checkpoint import save_checkpoint
from startrack_model.clip_dataset import ClipDataset
from startrack_model.feature_cache import INFO_FILE, FeatureCache
from startrack_model.train import TrainOptions, train

EXAMPLES = int(os.environ.get("STARTRACK_FUZZ_EXAMPLES", "150"))
FUZZ = settings(derandomize=True, deadline=None, max_examples=EXAMPLES, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
LEVELS = ("level0.bin", "level1.bin", "level2.bin")
FILES = (*LEVELS, "done.bin", INFO_FILE)
NAN_BF16 = b"\xc0\x7f"  # 0x7fc0, little-endian


@pytest.fixture(scope="module", autouse=True)
def one_thread_module():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    m = build_model(SIX_CAMS)
    randomize(m, seed=1)
    m.eval()
    return m


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """One synthetic scene of 3 frames (one clip), as tests/startrack_model/test_train.py makes it."""
    root = tmp_path_factory.mktemp("synth")
    write_scene(root, 3, 0, 3, 112, 64)
    return root


@pytest.fixture(scope="module")
def dataset(scenes):
    return ClipDataset([read_scene(next(scenes.iterdir()))], SIX_CAMS, 3)


@pytest.fixture(scope="module")
def pristine(tmp_path_factory, model, dataset):
    """A cache with every frame of the one clip filled."""
    root = tmp_path_factory.mktemp("pristine") / "cache"
    cache = FeatureCache(root, model, dataset.frame_keys, decode=dataset.decode, autocast=False)
    for frame in dataset[0]:
        cache.features(frame.index, frame.images)
    assert sorted(p.name for p in root.iterdir()) == sorted(FILES)
    return root


def copy_of(pristine: Path, where: Path) -> Path:
    root = where / "cache"
    shutil.copytree(pristine, root)
    return root


def snapshot(root: Path) -> dict:
    """Every entry under root: a directory's marker or a file's bytes, so any write, truncation or growth shows."""
    return {str(p.relative_to(root)): ("dir" if p.is_dir() else p.read_bytes()) for p in sorted(root.rglob("*"))}


def read_all(root: Path, model, dataset) -> FeatureCache:
    """Open the cache and read every frame it marks done, the way a run from the cache does."""
    cache = FeatureCache(root, model, dataset.frame_keys, decode=dataset.decode, autocast=False)
    for index in range(len(dataset.frame_keys)):
        if cache.has(index):
            cache.features(index, None)
    return cache


def refusal(root: Path, model, dataset) -> InputError:
    """The InputError reading root raises, checked to be one line and to leave every cache file unchanged."""
    before = snapshot(root)
    with pytest.raises(InputError) as e:
        read_all(root, model, dataset)
    assert snapshot(root) == before
    assert str(e.value) == f"{e.value.file}: {e.value.field}: {e.value.problem}"
    assert len(str(e.value).splitlines()) == 1
    return e.value


def resize(path: Path, size: int) -> None:
    with open(path, "r+b") as f:
        f.truncate(size)


def random_bytes(path: Path, seed: int = 0) -> None:
    path.write_bytes(np.random.default_rng(seed).bytes(path.stat().st_size))


def patch(path: Path, offset: int, payload: bytes) -> None:
    with open(path, "r+b") as f:
        f.seek(offset)
        f.write(payload)


def edit_info(root: Path, change) -> None:
    info = json.loads((root / INFO_FILE).read_text())
    change(info)
    (root / INFO_FILE).write_text(json.dumps(info))


def directory(path: Path) -> None:
    path.unlink()
    path.mkdir()
    (path / "x").write_bytes(b"x")


FRAME_BYTES = {"level2.bin": 6 * 32 * 2 * 4 * 2}  # one frame of level 2: [V, C, h, w] int16
CASES = {  # name -> (damage(root), file, field, words the problem holds)
    "truncated level": (lambda r: resize(r / "level0.bin", 129024 - 100), "level0.bin", "size",
                        "128924 bytes, expected 129024"),
    "empty level": (lambda r: resize(r / "level1.bin", 0), "level1.bin", "size", "0 bytes, expected 32256"),
    "long level": (lambda r: resize(r / "level2.bin", 9216 + 2), "level2.bin", "size", "9218 bytes, expected 9216"),
    "missing level": (lambda r: (r / "level1.bin").unlink(), "level1.bin", "file", "missing"),
    "level is a directory": (lambda r: directory(r / "level0.bin"), "level0.bin", "file", "is a directory"),
    "random level bytes": (lambda r: random_bytes(r / "level1.bin"), "level1.bin", "features",
                           "frame 0 holds NaN or inf"),
    "one NaN in frame 2": (lambda r: patch(r / "level2.bin", 2 * FRAME_BYTES["level2.bin"] + 10, NAN_BF16),
                           "level2.bin", "features", "frame 2 holds NaN or inf"),
    "an inf in frame 1": (lambda r: patch(r / "level0.bin", 129024 // 3 + 4, b"\x80\x7f"), "level0.bin",
                          "features", "frame 1 holds NaN or inf"),
    "missing done.bin": (lambda r: (r / "done.bin").unlink(), "done.bin", "file", "missing"),
    "done.bin is a directory": (lambda r: directory(r / "done.bin"), "done.bin", "file", "is a directory"),
    "short done.bin": (lambda r: resize(r / "done.bin", 2), "done.bin", "size", "2 bytes, expected 3"),
    "long done.bin": (lambda r: resize(r / "done.bin", 4), "done.bin", "size", "4 bytes, expected 3"),
    "random done.bin": (lambda r: (r / "done.bin").write_bytes(b"\x01\xc7\x01"), "done.bin", "done",
                        "frame 1 has flag 199, expected 0 or 1"),
    "cache.json not JSON": (lambda r: (r / INFO_FILE).write_text('{"format": '), INFO_FILE, "file", "unreadable"),
    "cache.json a directory": (lambda r: directory(r / INFO_FILE), INFO_FILE, "file", "unreadable"),
    "frames of another type": (lambda r: edit_info(r, lambda i: i.update(frames="3")), INFO_FILE, "frames",
                               "expected 3, found '3'"),
    "frames as a float": (lambda r: edit_info(r, lambda i: i.update(frames=3.0)), INFO_FILE, "frames",
                          "expected 3, found 3.0"),
    "other shapes": (lambda r: edit_info(r, lambda i: i["shapes"][0].__setitem__(0, 5)), INFO_FILE, "shapes",
                     "expected [[6, 32, 8, 14]"),
    "missing dtype": (lambda r: edit_info(r, lambda i: i.pop("dtype")), INFO_FILE, "dtype", "missing"),
    "extra key": (lambda r: edit_info(r, lambda i: i.update(note=1)), INFO_FILE, "note", "unexpected key"),
    "other fingerprint": (lambda r: edit_info(r, lambda i: i.update(fingerprint="0" * 64)), INFO_FILE,
                          "fingerprint", "another backbone"),
}


@pytest.mark.parametrize("name", CASES)
def test_a_damaged_cache_is_refused_naming_the_file_and_field_and_left_as_it_was(name, pristine, model, dataset,
                                                                                 tmp_path):
    damage, file, field, words = CASES[name]
    root = copy_of(pristine, tmp_path)
    damage(root)
    e = refusal(root, model, dataset)
    assert (e.file, e.field) == (str(root / file), field)
    assert words in e.problem


def test_the_frames_not_done_yet_are_computed_and_stored_and_the_rest_is_read(pristine, model, dataset, tmp_path):
    root = copy_of(pristine, tmp_path)
    (root / "done.bin").write_bytes(b"\x01\x00\x01")
    level = bytearray((root / "level1.bin").read_bytes())
    third = len(level) // 3
    level[third:2 * third] = bytes(third)
    (root / "level1.bin").write_bytes(bytes(level))
    cache = read_all(root, model, dataset)
    assert (cache.hits, cache.misses, cache.writable) == (2, 0, False)
    frame = dataset[0][1]
    cache.features(frame.index, frame.images)
    assert (cache.misses, cache.writable) == (1, True)
    assert snapshot(root) == snapshot(pristine)


def test_train_refuses_nan_features_of_a_frame_marked_done_before_writing_a_checkpoint(scenes, pristine, model,
                                                                                       tmp_path):
    root = copy_of(pristine, tmp_path)
    patch(root / "level0.bin", 6, NAN_BF16)
    init, out = tmp_path / "init.pt", tmp_path / "out.pt"
    save_checkpoint(init, model, SIX_CAMS)
    # the default decode on both sides: the pristine cache was made with the dataset's
    options = TrainOptions(steps=1, seed=0, bf16=False, freeze=("backbone",), clip_len=3, feature_cache=str(root))
    before = snapshot(root)
    with pytest.raises(InputError) as e:
        train(data=scenes, out=out, init=str(init), options=options, progress=False)
    assert (e.value.file, e.value.field) == (str(root / "level0.bin"), "features")
    assert snapshot(root) == before and not out.exists()


def test_startrack_train_on_a_truncated_cache_is_exit_2_one_line_and_writes_nothing(scenes, model, tmp_path):
    init, cache = tmp_path / "init.pt", tmp_path / "cache"
    save_checkpoint(init, model, SIX_CAMS)
    args = ["train", "--data", str(scenes), "--init", str(init), "--steps", "1", "--no-bf16", "--freeze", "backbone",
            "--feature-cache", str(cache)]
    r = CliRunner().invoke(main, args + ["--out", str(tmp_path / "first.pt")])
    assert r.exit_code == 0, r.output
    resize(cache / "level0.bin", 1000)
    before = snapshot(cache)
    r = CliRunner().invoke(main, args + ["--out", str(tmp_path / "second.pt")])
    assert r.exit_code == 2
    assert r.stderr == f"error: {cache / 'level0.bin'}: size: 1000 bytes, expected 129024; the cache is damaged; " \
                       "use a new --feature-cache directory\n"
    assert snapshot(cache) == before and not (tmp_path / "second.pt").exists()


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-2, 2 ** 40) | st.floats(allow_nan=True) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=8)
INFO_KEYS = ("format", "fingerprint", "dtype", "autocast", "frames", "shapes", "extra")
MUTATIONS = st.one_of(
    st.tuples(st.just("truncate"), st.sampled_from(FILES), st.integers(0, 2 ** 20)),
    st.tuples(st.just("extend"), st.sampled_from(FILES), st.binary(min_size=1, max_size=32)),
    st.tuples(st.just("overwrite"), st.sampled_from(FILES), st.integers(0, 2 ** 20), st.binary(min_size=1,
                                                                                            max_size=64)),
    st.tuples(st.just("nan"), st.sampled_from(LEVELS), st.integers(0, 2 ** 20)),
    st.tuples(st.just("not done"), st.integers(0, 2)),
    st.tuples(st.just("directory"), st.sampled_from(FILES)),
    st.tuples(st.just("delete"), st.sampled_from(FILES)),
    st.tuples(st.just("key"), st.sampled_from(INFO_KEYS), JSON_VALUES),
    st.tuples(st.just("drop key"), st.sampled_from(INFO_KEYS)),
    st.tuples(st.just("shape"), st.integers(0, 2), st.integers(0, 3), JSON_VALUES),
    st.tuples(st.just("text"), st.sampled_from(["", "[" * 100000, "NaN", "{", '{"format": 1e999}', "\x00"])),
    st.tuples(st.just("bytes"), st.binary(max_size=64)),
)


def mutate(root: Path, mutation: tuple) -> None:
    """Apply one mutation; one whose target is already gone or no longer a file does nothing."""
    kind, *args = mutation
    info = root / INFO_FILE
    if kind in ("truncate", "extend", "overwrite", "nan", "directory", "delete"):
        path = root / args[0]
        if not path.is_file():
            return
        size = path.stat().st_size
        if kind == "truncate":
            resize(path, args[1] % max(size, 1))
        elif kind == "extend":
            path.write_bytes(path.read_bytes() + args[1])
        elif kind in ("overwrite", "nan"):
            patch(path, (args[1] % max(size, 1)) & ~1, args[2] if kind == "overwrite" else NAN_BF16)
        elif kind == "directory":
            directory(path)
        else:
            path.unlink()
    elif kind == "not done":
        if (root / "done.bin").is_file() and (root / "done.bin").stat().st_size > args[0]:
            patch(root / "done.bin", args[0], b"\x00")
    elif kind == "text":
        if info.is_file():
            info.write_text(args[0])
    elif kind == "bytes":
        if info.is_file():
            info.write_bytes(args[0])
    else:
        mutate_info(info, kind, args)


def mutate_info(info: Path, kind: str, args: list) -> None:
    try:
        doc = json.loads(info.read_text())
    except (OSError, ValueError, RecursionError):
        return
    if not isinstance(doc, dict):
        return
    if kind == "key":
        doc[args[0]] = args[1]
    elif kind == "drop key":
        doc.pop(args[0], None)
    elif isinstance(doc.get("shapes"), list) and len(doc["shapes"]) > args[0] \
            and isinstance(doc["shapes"][args[0]], list) and len(doc["shapes"][args[0]]) > args[1]:
        doc["shapes"][args[0]][args[1]] = args[2]
    info.write_text(json.dumps(doc))


@FUZZ
@given(mutations=st.lists(MUTATIONS, min_size=1, max_size=3))
def test_fuzz_a_mutated_cache_is_read_or_refused_with_one_line_and_never_changed(mutations, pristine, model,
                                                                                 dataset):
    with tempfile.TemporaryDirectory() as tmp:
        root = copy_of(pristine, Path(tmp))
        for mutation in mutations:
            mutate(root, mutation)
        before = snapshot(root)
        try:
            cache = read_all(root, model, dataset)
        except InputError as e:
            message = str(e)
            assert message == f"{e.file}: {e.field}: {e.problem}"
            assert len(message.splitlines()) == 1 and message.isprintable()
            assert root in (Path(e.file), Path(e.file).parent) and e.field
            event(f"{Path(e.file).name}: {e.field}")
        else:
            assert not cache.writable and cache.misses == 0
            event("read")
        assert snapshot(root) == before
