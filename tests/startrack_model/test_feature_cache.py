"""The backbone feature cache of the frozen-backbone stages: a step from it gives the live step's loss, later steps
skip the images, a run from the cache trains exactly as a live one, and a cache of another backbone is refused."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from small_model_setup import randomize
from test_train import SIX_CAMS, data, one_thread  # noqa: F401 - fixtures

from runtime.cli.main import main
from runtime.core.errors import InputError
from runtime.scenes.reader import read_scene
from startrack_model.builder import build_model
from startrack_model.checkpoint import load_checkpoint, save_checkpoint
from startrack_model.clip_dataset import ClipDataset
from startrack_model.feature_cache import CACHE_FORMAT, CACHE_FORMAT_1, INFO_FILE, FeatureCache
from startrack_model.losses import LossWeights
from startrack_model.matcher import HungarianMatcher
from startrack_model.train import ClipLoss, TrainOptions, train

CFG = SIX_CAMS
pytestmark = pytest.mark.usefixtures("one_thread")


def frozen_model(seed=0):
    torch.manual_seed(seed)
    model = build_model(CFG)
    randomize(model, seed=seed + 1)
    model.eval()  # no dropout; the backbone is frozen, so eval mode is what training runs it in
    return model


def clip_loss(model, bf16, cache=None):
    return ClipLoss(model, matcher=HungarianMatcher(), weights=LossWeights(), p_drop=0.0, p_fp=0.0, bf16=bf16,
                    feature_cache=cache)


def test_a_step_from_the_cache_gives_the_loss_of_a_live_step_on_bfloat16_rounded_features(data, tmp_path,
                                                                                          monkeypatch):
    model = frozen_model()
    dataset = ClipDataset([read_scene(next(data.iterdir()))], CFG, 3)
    cache = FeatureCache(tmp_path / "cache", model, dataset.frame_keys, decode=dataset.decode, autocast=False)
    with torch.no_grad():
        filled, _ = clip_loss(model, False, cache).forward([dataset[0]], np.random.default_rng(0))
        assert (cache.misses, cache.hits) == (3, 0)
        dataset.skip_images = cache.has
        clip = dataset[0]
        assert all(f.images is None for f in clip)  # cached frames are not decoded again
        read, _ = clip_loss(model, False, cache).forward([clip], np.random.default_rng(0))
        assert (cache.misses, cache.hits) == (3, 3)
        dataset.skip_images = None
        plain, _ = clip_loss(model, False).forward([dataset[0]], np.random.default_rng(0))
        real = model.extract_features
        monkeypatch.setattr(model, "extract_features", lambda x: [f.bfloat16().float() for f in real(x)])
        rounded, _ = clip_loss(model, False).forward([dataset[0]], np.random.default_rng(0))
    assert float(filled) == float(read)
    assert float(read) == pytest.approx(float(rounded), rel=1e-5)
    assert abs(float(plain) - float(rounded)) > 0  # the rounding is real: float32 features give another loss


def test_a_run_from_the_cache_trains_exactly_as_a_live_run_then_reuses_the_cache(data, tmp_path):
    init = tmp_path / "init.pt"
    save_checkpoint(init, frozen_model(), CFG)
    options = TrainOptions(steps=1, seed=0, bf16=True, freeze=("backbone",), clip_len=3)
    train(data=data, out=tmp_path / "live.pt", init=str(init), options=options, progress=False)
    cached = dataclasses.replace(options, feature_cache=str(tmp_path / "cache"))
    train(data=data, out=tmp_path / "cached.pt", init=str(init), options=cached, progress=False)
    train(data=data, out=tmp_path / "again.pt", init=str(init), options=cached, progress=False)  # reads it back
    live = load_checkpoint(tmp_path / "live.pt")[0].state_dict()
    for name in ("cached.pt", "again.pt"):
        got = load_checkpoint(tmp_path / name)[0].state_dict()
        for key in live:
            torch.testing.assert_close(got[key], live[key], rtol=0, atol=0, msg=f"{name}: {key}")
    info = json.loads((tmp_path / "cache" / INFO_FILE).read_text())
    assert info["frames"] == 3 and info["dtype"] == "bfloat16"


def test_a_cache_of_another_backbone_or_without_a_frozen_backbone_is_refused(data, tmp_path):
    dataset = ClipDataset([read_scene(next(data.iterdir()))], CFG, 3)
    FeatureCache(tmp_path / "cache", frozen_model(0), dataset.frame_keys, decode="reduced")
    with pytest.raises(InputError) as e:
        FeatureCache(tmp_path / "cache", frozen_model(5), dataset.frame_keys, decode="reduced")
    assert str(e.value).startswith(f"{tmp_path / 'cache' / INFO_FILE}: fingerprint:")
    with pytest.raises(InputError, match="fingerprint"):
        FeatureCache(tmp_path / "cache", frozen_model(0), dataset.frame_keys[:2], decode="reduced")  # other frames
    with pytest.raises(InputError, match="fingerprint: .*image decode"):
        FeatureCache(tmp_path / "cache", frozen_model(0), dataset.frame_keys, decode="exact")  # another decode
    FeatureCache(tmp_path / "cache", frozen_model(0), dataset.frame_keys, decode="reduced")  # what it was made with
    init = tmp_path / "init.pt"
    save_checkpoint(init, frozen_model(), CFG)
    r = CliRunner().invoke(main, ["train", "--data", str(data), "--init", str(init), "--out", str(tmp_path / "o.pt"),
                                  "--steps", "1", "--feature-cache", str(tmp_path / "c2")])
    assert r.exit_code == 2 and r.output.strip().splitlines() == [
        "error: <command line>: --feature-cache: needs --freeze backbone (cached features are fixed)"]
    assert not (tmp_path / "o.pt").exists() and not (tmp_path / "c2").exists()


def test_a_cache_of_another_autocast_is_refused_and_a_format_1_cache_is_read_by_either(data, tmp_path):
    dataset = ClipDataset([read_scene(next(data.iterdir()))], CFG, 3)
    info_path = tmp_path / "cache" / INFO_FILE
    FeatureCache(tmp_path / "cache", frozen_model(0), dataset.frame_keys, decode="exact", autocast=True)
    info = json.loads(info_path.read_text())
    assert (info["format"], info["autocast"]) == (CACHE_FORMAT, "bfloat16")
    # the same run reads it
    FeatureCache(tmp_path / "cache", frozen_model(0), dataset.frame_keys, decode="exact", autocast=True)
    with pytest.raises(InputError) as e:
        FeatureCache(tmp_path / "cache", frozen_model(0), dataset.frame_keys, decode="exact", autocast=False)
    assert str(e.value) == (f"{info_path}: autocast: the cache was filled under bfloat16, this run computes in "
                            "float32; pass --bf16 or use a new --feature-cache directory")
    with pytest.raises(InputError, match="fingerprint"):  # another backbone too: the fingerprint is the problem
        FeatureCache(tmp_path / "cache", frozen_model(5), dataset.frame_keys, decode="exact", autocast=False)
    old = {k: v for k, v in info.items() if k != "autocast"}
    info_path.write_text(json.dumps(dict(old, format=CACHE_FORMAT_1)))
    for autocast in (True, False):
        FeatureCache(tmp_path / "cache", frozen_model(0), dataset.frame_keys, decode="exact", autocast=autocast)
    with pytest.raises(InputError, match="fingerprint"):
        FeatureCache(tmp_path / "cache", frozen_model(5), dataset.frame_keys, decode="exact")
    info_path.write_text(json.dumps(old))  # /2 without autocast: not what startrack writes
    with pytest.raises(InputError) as e:
        FeatureCache(tmp_path / "cache", frozen_model(0), dataset.frame_keys, decode="exact")
    assert (e.value.file, e.value.field) == (str(info_path), "autocast")


def test_a_resume_in_the_other_autocast_is_one_line_naming_the_cache_and_writes_nothing(data, tmp_path):
    init, out, cache = tmp_path / "init.pt", tmp_path / "out.pt", tmp_path / "cache"
    save_checkpoint(init, frozen_model(), CFG)
    runner = CliRunner()
    r = runner.invoke(main, ["train", "--data", str(data), "--init", str(init), "--out", str(out), "--steps", "1",
                             "--no-bf16", "--freeze", "backbone", "--feature-cache", str(cache)])
    assert r.exit_code == 0, r.output
    before = out.read_bytes()
    r = runner.invoke(main, ["train", "--data", str(data), "--out", str(out), "--resume", "--steps", "2", "--bf16"])
    assert r.exit_code == 2
    assert r.stderr == (f"error: {cache / INFO_FILE}: autocast: the cache was filled under float32, this run "
                        "computes in bfloat16; pass --no-bf16 or use a new --feature-cache directory\n")
    assert out.read_bytes() == before
