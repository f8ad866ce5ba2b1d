"""Checkpoints round-trip exactly and every kind of bad file is refused with an InputError naming it."""

import io
import pickle
import subprocess
import sys
import zipfile

import pytest
import torch
from small_model_setup import SMALL, frame_inputs, randomize, small_model

from runtime.core.errors import InputError
from runtime.core.regular_files import file_sha256
from startrack_model.checkpoint import CHECKPOINT_FORMAT, TRAIN_SLACK_BYTES, load_checkpoint, save_checkpoint


class _WritesMarker:
    """Unpickling this runs open(marker, "w"): the file appears if and only if the pickle's code ran."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _good_dict():
    model = small_model()
    return {"format": CHECKPOINT_FORMAT, "config": SMALL.to_dict(),
            "model": {k: v.clone() for k, v in model.state_dict().items()}, "meta": {}}


def _refused(path, field):
    with pytest.raises(InputError) as e:
        load_checkpoint(path)
    assert e.value.file == str(path) and e.value.field == field, e.value
    return e.value


def test_round_trip_gives_identical_outputs(tmp_path):
    model = small_model()
    randomize(model)
    path = tmp_path / "x.pt"
    save_checkpoint(path, model, SMALL, meta={"seed": 0})
    loaded, cfg, digest = load_checkpoint(path)
    assert cfg == SMALL and digest == file_sha256(path) and len(digest) == 64
    assert not loaded.training
    images, e2i, tq, tr = (torch.from_numpy(x) for x in frame_inputs())
    with torch.no_grad():
        a = model.forward(images, e2i, tq, tr)
        b = loaded.forward(images, e2i, tq, tr)
    assert all(torch.equal(x, y) for x, y in zip(a, b))


def test_same_weights_give_the_same_bytes(tmp_path):
    save_checkpoint(tmp_path / "a.pt", small_model(seed=3), SMALL)
    save_checkpoint(tmp_path / "b.pt", small_model(seed=3), SMALL)
    assert file_sha256(tmp_path / "a.pt") == file_sha256(tmp_path / "b.pt")


@pytest.mark.parametrize("container", ["torch.save", "pickle"])
def test_a_pickle_that_runs_code_is_refused_without_running(tmp_path, container):
    marker = tmp_path / "ran"
    payload = pickle.dumps(_WritesMarker(marker), protocol=2)
    pickle.loads(payload).close()  # the payload is live: plain unpickling runs it
    assert marker.exists()
    marker.unlink()
    path = tmp_path / "evil.pt"
    if container == "torch.save":
        torch.save(dict(_good_dict(), meta={"x": _WritesMarker(marker)}), path)
    else:
        path.write_bytes(payload)
    err = _refused(path, "file")
    assert "weights-only" in err.problem
    assert not marker.exists()


def test_wrong_format_string(tmp_path):
    path = tmp_path / "x.pt"
    torch.save(dict(_good_dict(), format="startrack.checkpoint/99"), path)
    _refused(path, "format")


def test_truncated_file(tmp_path):
    good = tmp_path / "good.pt"
    save_checkpoint(good, small_model(), SMALL)
    path = tmp_path / "x.pt"
    path.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    _refused(path, "file")


def test_missing_file_and_not_a_mapping(tmp_path):
    _refused(tmp_path / "nope.pt", "file")
    path = tmp_path / "list.pt"
    torch.save([1, 2], path)
    _refused(path, "file")


def test_missing_unexpected_and_misshapen_keys(tmp_path):
    d = _good_dict()
    key = "lmm.in_proj.weight"
    missing = dict(d, model={k: v for k, v in d["model"].items() if k != key})
    torch.save(missing, tmp_path / "a.pt")
    _refused(tmp_path / "a.pt", f"model.{key}")
    torch.save(dict(d, model=dict(d["model"], extra=torch.zeros(1))), tmp_path / "b.pt")
    _refused(tmp_path / "b.pt", "model.extra")
    torch.save(dict(d, model=dict(d["model"], **{"x\n": torch.zeros(1)})), tmp_path / "d.pt")
    assert str(_refused(tmp_path / "d.pt", 'model."x\\n"')).isprintable()  # a crafted key stays on one line
    torch.save({**d, 7: 1}, tmp_path / "e.pt")  # a non-string key among the top-level ones
    _refused(tmp_path / "e.pt", "7")
    torch.save(dict(d, model=dict(d["model"], **{key: torch.zeros(3, 3)})), tmp_path / "c.pt")
    err = _refused(tmp_path / "c.pt", f"model.{key}")
    assert "shape" in err.problem


def test_nan_weight(tmp_path):
    d = _good_dict()
    key = "decoder.layers.0.ffn.0.weight"
    bad = d["model"][key].clone()
    bad[0, 0] = float("nan")
    torch.save(dict(d, model=dict(d["model"], **{key: bad})), tmp_path / "x.pt")
    _refused(tmp_path / "x.pt", f"model.{key}")


def test_bad_config(tmp_path):
    d = _good_dict()
    torch.save(dict(d, config=dict(d["config"], embed_dims="wide")), tmp_path / "a.pt")
    _refused(tmp_path / "a.pt", "config.embed_dims")
    torch.save(dict(d, config=dict(d["config"], backbone_depth=20)), tmp_path / "b.pt")
    _refused(tmp_path / "b.pt", "config.backbone_depth")
    torch.save(dict(d, config=dict(d["config"], pc_range=["a"] * 6)), tmp_path / "c.pt")
    _refused(tmp_path / "c.pt", "config.pc_range")


def test_saved_file_is_a_plain_zip_archive(tmp_path):
    save_checkpoint(tmp_path / "x.pt", small_model(), SMALL)
    obj = torch.load(io.BytesIO((tmp_path / "x.pt").read_bytes()), weights_only=True)
    assert set(obj) == {"format", "config", "model", "meta"} and obj["config"] == SMALL.to_dict()


def test_save_refuses_meta_that_load_would_refuse(tmp_path):
    with pytest.raises(pickle.UnpicklingError):
        save_checkpoint(tmp_path / "x.pt", small_model(), SMALL, meta={"version": torch.__version__})
    assert not (tmp_path / "x.pt").exists()


def test_a_huge_config_is_refused_on_shapes_before_anything_is_allocated(tmp_path):
    d = _good_dict()
    torch.save(dict(d, config=dict(d["config"], embed_dims=1 << 16)), tmp_path / "x.pt")
    err = _refused_prefix(tmp_path / "x.pt")
    assert "shape" in err.problem


def _refused_prefix(path):
    with pytest.raises(InputError) as e:
        load_checkpoint(path)
    assert e.value.file == str(path) and e.value.field.startswith("model."), e.value
    return e.value


def _rezip(src, dst, compression):
    """The same members in the same order, written again with `compression`."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", compression=compression) as zout:
        for info in zin.infolist():
            zout.writestr(info.filename, zin.read(info.filename))


def test_a_compressed_member_is_refused_before_torch_inflates_it(tmp_path):
    d = _good_dict()
    torch.save(dict(d, meta={"pad": torch.zeros(1 << 20)}), tmp_path / "plain.pt")  # 4 MB of zeros
    _rezip(tmp_path / "plain.pt", tmp_path / "bomb.pt", zipfile.ZIP_DEFLATED)
    assert (tmp_path / "bomb.pt").stat().st_size < 0.2 * (tmp_path / "plain.pt").stat().st_size
    assert torch.load(tmp_path / "bomb.pt", weights_only=True)["meta"]["pad"].numel() == 1 << 20  # torch would
    err = _refused(tmp_path / "bomb.pt", "plain/data.pkl")  # members are named after the file torch.save wrote
    assert "compressed" in err.problem
    _rezip(tmp_path / "plain.pt", tmp_path / "stored.pt", zipfile.ZIP_STORED)
    _refused(tmp_path / "stored.pt", "meta.pad")  # stored is fine, but meta never holds a tensor


def test_meta_holds_plain_values_only(tmp_path):
    d = _good_dict()
    for meta, field in (({"a": [1, {"b": torch.ones(2)}]}, "meta.a[1].b"), ({"x": float("nan")}, "meta.x"),
                        ({1: "int key"}, "meta"), ({"deep": _nested(40)}, None),
                        ({"\x1b[2J": float("inf")}, "meta.\\x1b[2J")):
        torch.save(dict(d, meta=meta), tmp_path / "x.pt")
        with pytest.raises(InputError) as e:
            load_checkpoint(tmp_path / "x.pt")
        assert e.value.field == field if field else e.value.field.startswith("meta.deep"), e.value
    torch.save(dict(d, meta={"ok": [1, 2.5, "s", None, True, {"k": []}]}), tmp_path / "ok.pt")
    load_checkpoint(tmp_path / "ok.pt")


def _nested(depth):
    value = []
    for _ in range(depth):
        value = [value]
    return value


def test_training_state_is_bounded_by_what_the_config_implies(tmp_path):
    d = _good_dict()
    moments = {k: v.clone() for k, v in d["model"].items() if v.is_floating_point()}
    adam = {"state": {i: {"step": torch.tensor(3.0), "exp_avg": m, "exp_avg_sq": m.clone()}
                      for i, m in enumerate(moments.values())}}
    torch.save(dict(d, train={"optimizer": adam}), tmp_path / "adam.pt")
    load_checkpoint(tmp_path / "adam.pt")  # real AdamW state: two moments per weight
    slack = torch.zeros(TRAIN_SLACK_BYTES // 4 + 1)
    torch.save(dict(d, train={"optimizer": adam, "pad": [m.clone() for m in moments.values()], "x": slack}),
               tmp_path / "big.pt")
    err = _refused(tmp_path / "big.pt", "train")
    assert "bytes of tensors" in err.problem


def test_a_raw_pickle_is_one_line_with_no_torch_warning_before_it(tmp_path):
    path = tmp_path / "raw.pt"
    path.write_bytes(pickle.dumps({"format": CHECKPOINT_FORMAT}, protocol=2))  # not a torch zip archive
    r = subprocess.run([sys.executable, "-m", "runtime", "export", "--ckpt", str(path), "--out", str(tmp_path / "art")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and r.stderr.startswith(f"error: {path}: file: "), r.stderr
