"""`startrack import-checkpoint` and its two halves, read_mmcv_checkpoint and import_published, on state dicts
with the published key names (published_checkpoints.py): every key lands where the spec says, converted exactly
where the conventions differ; every other key, a foreign global, code in a pickle or a broken file is refused."""

import hashlib
import math
import os
import pickle
import re

import numpy as np
import pytest
import torch

from runtime.tracking.model_config import PRESETS
from runtime.tracking.world_boxes import decoded_to_world
from startrack_model.builder import build_model
from startrack_model.checkpoint import load_checkpoint, read_checkpoint
from startrack_model.import_published import PUBLISHED_CLASSES, import_published
from startrack_model.mmcv_checkpoint import read_mmcv_checkpoint

from artifact_builders import cli
from published_checkpoints import DEFAULT_META, SMALL, detr3d_state_dict, mutr3d_state_dict, save_mmcv

STATE_DICT = {"detr3d": detr3d_state_dict, "mutr3d": mutr3d_state_dict}
DROPPED = {"detr3d": {"pts_bbox_head.code_weights": 1},
           "mutr3d": {"query_interact.": 24, "memory_bank.": 14, "criterion.code_weights": 1, "radar_encoder.": 6}}
TRACKING_ROWS = [0, 1, 3, 4, 6, 7, 8]  # DETR3D's car, truck, bus, trailer, motorcycle, bicycle, pedestrian
OWN = ("lmm.", "track_embedding.", "queries.track_position_encoder.")
PC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)


def ours_from_published(kind: str, key: str, levels: int) -> str:
    """Where a copied published tensor goes, written from the brief's table (not the importer's rules)."""
    layer = re.fullmatch(r"pts_bbox_head\.transformer\.decoder\.layers\.(\d+)\.(.+)", key)
    if layer:
        rest = layer[2]
        for old, new in ((r"attentions\.0\.attn\.out_proj\.", "self_attn.out_proj."),
                         (r"attentions\.1\.position_encoder\.", "cross_attn.position_encoder.mlp."),
                         (r"attentions\.1\.", "cross_attn."), (r"ffns\.0\.layers\.0\.0\.", "ffn.0."),
                         (r"ffns\.0\.layers\.1\.", "ffn.3.")):
            rest = re.sub("^" + old, new, rest)
        rest = re.sub(r"^norms\.(\d)\.", lambda m: f"norm{int(m[1]) + 1}.", rest)
        return f"decoder.layers.{layer[1]}.{rest}"
    m = re.fullmatch(r"img_backbone\.layer(\d)\.(.+)", key)
    if m:
        return f"backbone.stages.{int(m[1]) - 1}.{m[2]}"
    m = re.fullmatch(r"img_neck\.(lateral_convs|fpn_convs)\.(\d)\.(conv|bn)\.(.+)", key)
    if m:
        group, i = ("extra_convs", int(m[2]) - (levels - 1)) if int(m[2]) >= levels - 1 and m[1] == "fpn_convs" \
            else (m[1], int(m[2]))
        return f"fpn.{group}.{i}." + (f"{m[3]}.{m[4]}" if kind == "mutr3d" else m[4])
    m = re.fullmatch(r"pts_bbox_head\.(cls|reg|direction|velo)_branches\.(\d+)\.(.+)", key)
    if m:
        return f"decoder.heads.{m[2]}.{m[1]}_branch.{m[3]}"
    fixed = {"pts_bbox_head.transformer.reference_points.weight": "queries.reference_points.weight",
             "pts_bbox_head.transformer.reference_points.bias": "queries.reference_points.bias",
             "pts_bbox_head.query_embedding.weight": "queries.query_embedding.weight",
             "reference_points.weight": "queries.reference_points.weight",
             "reference_points.bias": "queries.reference_points.bias",
             "query_embedding.weight": "queries.query_embedding.weight",
             "bbox_size_fc.weight": "decoder.bbox_size_fc.weight", "bbox_size_fc.bias": "decoder.bbox_size_fc.bias",
             "pts_bbox_head.level_embeds": "decoder.feature_embedding.level_embeds",
             "pts_bbox_head.cam_embeds": "decoder.feature_embedding.cam_embeds"}
    if key in fixed:
        return fixed[key]
    assert key.startswith("img_backbone."), key
    return "backbone." + key.removeprefix("img_backbone.")


def is_dropped(kind: str, key: str) -> bool:
    return any(key == d or (d.endswith(".") and key.startswith(d)) for d in DROPPED[kind])


def assert_every_key_landed(kind: str, published: dict, model, levels: int) -> None:
    """Each published tensor in its key: copied bit for bit, or converted as the spec says."""
    ours = model.state_dict()
    c = ours["queries.query_embedding.weight"].shape[1] // 2
    filled = set()
    for key, theirs in published.items():
        if is_dropped(kind, key):
            continue
        m = re.fullmatch(r"pts_bbox_head\.transformer\.decoder\.layers\.(\d+)\.attentions\.0\.attn\."
                         r"in_proj_(weight|bias)", key)
        final = re.fullmatch(r"pts_bbox_head\.(cls|reg|direction)_branches\.(\d+)\.(6|4)\.(weight|bias)", key)
        if m:
            for i, p in enumerate("qkv"):
                target = f"decoder.layers.{m[1]}.self_attn.{p}_proj.{m[2]}"
                assert torch.equal(ours[target], theirs[i * c:(i + 1) * c]), target
                filled.add(target)
        elif final and kind == "detr3d" and final[3] == {"cls": "6", "reg": "4"}.get(final[1]):
            target = f"decoder.heads.{final[2]}.{final[1]}_branch.{final[3]}.{final[4]}"
            if final[1] == "cls":
                expected = theirs[TRACKING_ROWS]
            else:  # [cx, cy, cz, log w, log l, log h, -cos, -sin, vx, vy] from their rows
                expected = torch.stack([theirs[0], theirs[1], theirs[4], theirs[2], theirs[3], theirs[5], -theirs[7],
                                        -theirs[6], theirs[8], theirs[9]])
            assert torch.equal(ours[target], expected), target
            filled.add(target)
        elif final and kind == "mutr3d" and final[1] == "direction" and final[3] == "4":
            target = f"decoder.heads.{final[2]}.direction_branch.4.{final[4]}"
            assert torch.equal(ours[target], torch.stack([-theirs[1], -theirs[0]])), target
            filled.add(target)
        else:
            target = ours_from_published(kind, key, levels)
            assert ours[target].dtype == theirs.dtype and torch.equal(ours[target], theirs), (key, target)
            filled.add(target)
    assert sorted(set(ours) - filled) == sorted(k for k in ours if k.startswith(OWN))


@pytest.mark.parametrize("legacy", [False, True], ids=["zip", "legacy"])
@pytest.mark.parametrize("kind", ["detr3d", "mutr3d"])
def test_small_checkpoint_imports_every_key_to_its_place(tmp_path, kind, legacy):
    published = STATE_DICT[kind]("random", seed=3, **SMALL)
    path = save_mmcv(tmp_path / "published.pth", published, legacy=legacy)
    state, facts = read_mmcv_checkpoint(path)
    # numpy's scalar and dtypes were allowed for that call only
    assert not [g for g in torch.serialization.get_safe_globals() if "numpy" in repr(g)]
    assert list(state) == list(published) and all(torch.equal(state[k], published[k]) for k in published)
    assert facts == {"sha256": hashlib.sha256(path.read_bytes()).hexdigest(), "mmcv_version": "1.3.14",
                     "config": "point_cloud_range = [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]", "ignored": ["optimizer"],
                     "legacy_dcn_keys": 0, "classes": list(PUBLISHED_CLASSES[kind])}
    model, cfg, report = import_published(kind, state)
    assert report.dropped == DROPPED[kind]
    assert report.consumed + sum(report.dropped.values()) == len(published)
    assert report.converted == {k: 2 * SMALL["layers"] for k in report.converted} and len(report.converted) == \
        (3 if kind == "detr3d" else 2)
    assert report.config_changes == {"backbone_depth": (101, 50), "backbone_width": (64, 8), "embed_dims": (256, 64),
                                     "num_layers": (6, 2), "num_queries": (PRESETS[f"{kind}_r101"].num_queries, 20),
                                     "ffn_dims": (512, 128)}
    assert cfg.frame == "lidar" and cfg.dcn_stages == (3, 4) and cfg.num_cams == 6 and cfg.fpn_levels == 4
    assert_every_key_landed(kind, published, model, levels=4)


def test_keys_no_file_has_are_a_seed_0_build_and_the_lmm_and_track_embedding_identities():
    model, cfg, _ = import_published("detr3d", detr3d_state_dict("random", **SMALL))
    torch.manual_seed(0)
    fresh = build_model(cfg).state_dict()
    ours = model.state_dict()
    own = [k for k in ours if k.startswith(OWN)]
    assert len(own) == 21 and all(torch.equal(ours[k], fresh[k]) for k in own)
    gen = torch.Generator().manual_seed(5)
    q, tf = torch.randn(7, cfg.embed_dims, generator=gen), torch.randn(7, 9, generator=gen)
    with torch.no_grad():
        assert torch.equal(model.lmm(q, tf), q)
        # build_model's track embedding vector e is N(0, 1), not zero; the FFN's last layer is, so t' == t.
        assert torch.equal(model.track_embedding(q), q) and model.track_embedding.embedding.abs().min() > 0


def test_half_precision_tensors_come_out_float32(tmp_path):
    published = mutr3d_state_dict("random", **SMALL)
    half = {k: (v.half() if v.is_floating_point() else v) for k, v in published.items()}
    state, _ = read_mmcv_checkpoint(save_mmcv(tmp_path / "fp16.pth", half, optimizer=False))
    for k, v in state.items():
        assert v.dtype == (torch.int64 if k.endswith("num_batches_tracked") else torch.float32), k
        assert torch.equal(v, half[k].to(v.dtype)), k
    import_published("mutr3d", state)


@pytest.mark.parametrize("kind, legacy, count, parameters", [("detr3d", False, 946, 53_665_555),
                                                              ("mutr3d", True, 1094, 56_059_876)])
def test_full_size_zero_checkpoint_imports_every_key_as_the_preset(tmp_path, kind, legacy, count, parameters):
    published = STATE_DICT[kind]("zeros")
    # The spec's totals (1.6, 2.4): keys, and elements of weights and biases (BatchNorm statistics left out).
    assert len(published) == count and sum(v.numel() for k, v in published.items() if not k.endswith(
        ("running_mean", "running_var", "num_batches_tracked"))) == parameters
    state, _ = read_mmcv_checkpoint(save_mmcv(tmp_path / "full.pth", published, legacy=legacy))
    model, cfg, report = import_published(kind, state)
    assert cfg == PRESETS[f"{kind}_r101"] and report.config_changes == {}
    assert report.dropped == DROPPED[kind] and report.consumed == count - sum(DROPPED[kind].values())
    assert_every_key_landed(kind, published, model, levels=4)


YAWS_MM = (0.3, 2.0, -2.5, -1.0)  # one per quadrant


def wrapped(a: np.ndarray) -> np.ndarray:
    return (a + math.pi) % (2 * math.pi) - math.pi


@pytest.mark.parametrize("kind", ["detr3d", "mutr3d"])
def test_hand_computed_boxes_get_the_nuscenes_yaw_and_exact_sizes(kind):
    """Layer l's final regression Linear is zero but its bias: yaw_mm = YAWS_MM[l] as (r sin, r cos), r = 0.7
    (the net's pair is not unit length), centre deltas, sizes 1.9 x 4.5 x 1.6 and a velocity."""
    sizes = dict(SMALL, layers=len(YAWS_MM))
    published = STATE_DICT[kind]("random", **sizes)
    log_wlh = np.log(np.array([1.9, 4.5, 1.6], dtype=np.float32))
    delta_xyz = [0.4, -0.3, 0.25]
    for layer, yaw in enumerate(YAWS_MM):
        pair = [0.7 * math.sin(yaw), 0.7 * math.cos(yaw)]
        if kind == "detr3d":  # [cx, cy, log w, log l, cz, log h, sin, cos, vx, vy]
            bias = [delta_xyz[0], delta_xyz[1], *log_wlh[:2], delta_xyz[2], log_wlh[2], *pair, 3.0, -1.5]
            branch = f"pts_bbox_head.reg_branches.{layer}.4"
        else:
            bias, branch = pair, f"pts_bbox_head.direction_branches.{layer}.4"
        published[f"{branch}.weight"] = torch.zeros_like(published[f"{branch}.weight"])
        published[f"{branch}.bias"] = torch.tensor(bias, dtype=torch.float32)
    model, cfg, _ = import_published(kind, published)
    x = torch.randn(3, cfg.embed_dims)
    ref = torch.tensor([[0.5, 0.5, 0.5], [0.2, 0.7, 0.4], [0.9, 0.1, 0.6]])
    for layer, yaw in enumerate(YAWS_MM):
        head = model.decoder.heads[layer]
        with torch.no_grad():
            _, boxes = head.regress(x, ref) if kind == "detr3d" else head.regress(x, ref, torch.zeros(3, 3))
        centre, size, decoded_yaw, velocity = decoded_to_world(boxes.numpy(), np.eye(4))
        np.testing.assert_allclose(wrapped(decoded_yaw - (-yaw - math.pi / 2)), 0.0, atol=1e-6)
        if kind == "detr3d":
            assert (size == np.exp(log_wlh.astype(np.float64))).all()  # w, l, h in our rows 3, 4, 5, bit for bit
            low, high = np.array(PC_RANGE[:3]), np.array(PC_RANGE[3:])
            logit = np.log(ref.double().numpy() / (1 - ref.double().numpy()))
            expected = 1 / (1 + np.exp(-(np.array(delta_xyz) + logit))) * (high - low) + low  # their rows 0, 1, 4
            np.testing.assert_allclose(centre, expected, atol=1e-4)
            assert (velocity == np.array([[3.0, -1.5]] * 3)).all()


def test_legacy_conv2_offset_keys_are_accepted(tmp_path):
    published = detr3d_state_dict("random", **SMALL)
    legacy = {k.replace(".conv2.conv_offset.", ".conv2_offset."): v for k, v in published.items()}
    renamed = sum(".conv2_offset." in k for k in legacy)
    assert renamed == 2 * (6 + 3)  # ResNet-50's layer3 and layer4 blocks, weight and bias each
    state, facts = read_mmcv_checkpoint(save_mmcv(tmp_path / "old.pth", legacy))
    assert facts["legacy_dcn_keys"] == renamed and list(state) == list(published)
    model, _, _ = import_published("detr3d", state)
    assert torch.equal(model.state_dict()["backbone.stages.3.2.conv2.conv_offset.weight"],
                       published["img_backbone.layer4.2.conv2.conv_offset.weight"])


def test_both_dcn_spellings_of_one_tensor_are_refused(tmp_path):
    published = detr3d_state_dict("zeros", **SMALL)
    published["img_backbone.layer3.1.conv2_offset.bias"] = torch.zeros(27)
    path = save_mmcv(tmp_path / "both.pth", published)
    with pytest.raises(Exception) as e:
        read_mmcv_checkpoint(path)
    assert str(e.value) == (f"{path}: state_dict.img_backbone.layer3.1.conv2_offset.bias: a second tensor for "
                            "img_backbone.layer3.1.conv2.conv_offset.bias (both the legacy conv2_offset and "
                            "conv2.conv_offset spellings)")


# ---- through the command line ---------------------------------------------------------------------------------

def run_import(ckpt, out, kind="detr3d", *extra):
    return cli("import-checkpoint", "--from", kind, ckpt, "--out", out, *extra)


@pytest.fixture(scope="module")
def mutr3d_cli(tmp_path_factory):
    root = tmp_path_factory.mktemp("mutr3d-cli")
    ckpt = save_mmcv(root / "mutr3d.pth", mutr3d_state_dict("random", **SMALL))
    out = root / "imported.pt"
    return run_import(ckpt, out, "mutr3d", "--image-size", "800x450"), ckpt, out


def test_cli_lists_the_dropped_keys_and_writes_a_loadable_checkpoint(mutr3d_cli):
    r, ckpt, out = mutr3d_cli
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0] == "MUTR3D checkpoint -> config mutr3d_r101: 493 keys consumed (485 copied, 8 converted)"
    assert "dropped (not used by inference): query_interact.* (24), memory_bank.* (14), criterion.code_weights (1), " \
           "radar_encoder.* (6)" in lines
    assert lines[-1].startswith(f"wrote {out}: config mutr3d_r101 800x450, from mutr3d sha256 "
                                f"{hashlib.sha256(ckpt.read_bytes()).hexdigest()} (mmcv 1.3.14, config ")
    meta = read_checkpoint(out)["meta"]
    assert meta["created_by"] == "import-checkpoint" and meta["source_kind"] == "mutr3d"
    assert meta["source_sha256"] == hashlib.sha256(ckpt.read_bytes()).hexdigest()
    assert meta["source_mmcv_version"] == "1.3.14" and meta["import"]["dropped"]["memory_bank."] == 14
    load_checkpoint(out)


def test_image_size_sets_the_config(mutr3d_cli):
    r, _, out = mutr3d_cli
    assert r.returncode == 0, r.stderr
    model, cfg, _ = load_checkpoint(out)
    assert (cfg.image_width, cfg.image_height) == (800, 450)
    attn = model.decoder.layers[0].cross_attn
    assert (attn.image_width, attn.image_height) == (800, 480)  # normalised by the padded size, as DETR3D


class RunsCode:
    """Unpickling this would run a shell command that creates `marker`."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def broken_checkpoint(tmp_path, case: str):
    """(file, text its one-line error must hold) for each way a checkpoint is refused."""
    sd = detr3d_state_dict("zeros", **SMALL)
    path = tmp_path / f"{case}.pth"
    if case == "extra key":
        sd["pts_bbox_head.transformer.extra_proj.weight"] = torch.zeros(2, 2)
        return save_mmcv(path, sd), "state_dict.pts_bbox_head.transformer.extra_proj.weight: unexpected key"
    if case == "missing key":
        del sd["img_backbone.layer2.1.bn2.running_var"]
        return save_mmcv(path, sd), "state_dict.img_backbone.layer2.1.bn2.running_var: missing"
    if case == "wrong shape":
        sd["pts_bbox_head.cls_branches.1.6.weight"] = torch.zeros(9, 64)
        return save_mmcv(path, sd), ("state_dict.pts_bbox_head.cls_branches.1.6.weight: expected shape [10, 64], "
                                     "got [9, 64]")
    if case == "foreign global":
        import datetime
        return save_mmcv(path, sd, meta={"time": datetime.datetime(2021, 6, 10)}), "global datetime.datetime"
    if case == "code in the pickle":
        return save_mmcv(path, sd, meta={"hook": RunsCode(tmp_path / "ran")}), "global posix.system"
    if case == "raw pickle":  # not torch's format at all: the legacy reader's first unpickle meets the global
        path.write_bytes(pickle.dumps(RunsCode(tmp_path / "ran"), protocol=2))
        return path, "file: holds the global posix.system, which is not read (only tensors, plain values and " \
                     "numpy scalars/dtypes are; nothing was run)"
    if case in ("truncated zip", "truncated legacy"):
        save_mmcv(path, sd, legacy=case.endswith("legacy"))
        path.write_bytes(path.read_bytes()[:path.stat().st_size // 2])
        return path, "file: not a readable torch checkpoint (truncated or corrupt"
    if case == "NaN":
        sd["pts_bbox_head.query_embedding.weight"][3, 5] = float("nan")
        return save_mmcv(path, sd), "state_dict.pts_bbox_head.query_embedding.weight: contains NaN or inf"
    raise AssertionError(case)


@pytest.mark.parametrize("case", ["extra key", "missing key", "wrong shape", "foreign global", "code in the pickle",
                                  "raw pickle", "truncated zip", "truncated legacy", "NaN"])
def test_bad_checkpoints_are_refused_in_one_line_with_exit_2(tmp_path, case):
    path, expected = broken_checkpoint(tmp_path, case)
    out = tmp_path / "out.pt"
    r = run_import(path, out)
    assert r.returncode == 2 and r.stdout == "", (r.stdout, r.stderr)
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {path}: ") and expected in lines[0], r.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == [path]  # nothing written, nothing run


def test_a_checkpoint_of_the_other_kind_is_named(tmp_path):
    path = save_mmcv(tmp_path / "detr3d.pth", detr3d_state_dict("zeros", **SMALL))
    r = run_import(path, tmp_path / "out.pt", "mutr3d")
    assert r.returncode == 2 and r.stderr.splitlines() == [(
        f"error: {path}: state_dict.pts_bbox_head.transformer.reference_points.weight: a DETR3D key: this is a "
        "DETR3D checkpoint, not MUTR3D (--from detr3d)")]


@pytest.mark.parametrize("value, problem", [("800", "expected WIDTHxHEIGHT in pixels such as 1600x900, got '800'"),
                                            ("16x9", "expected each side from 32 to 8192 pixels, got 16x9")])
def test_a_bad_image_size_names_the_option(tmp_path, value, problem):
    path = tmp_path / "unread.pth"
    path.write_bytes(b"never read")
    r = run_import(path, tmp_path / "out.pt", "detr3d", "--image-size", value)
    assert r.returncode == 2 and r.stderr == f"error: <command line>: --image-size: {problem}\n"
    assert not (tmp_path / "out.pt").exists()


@pytest.mark.parametrize("args, message", [
    (["--from", "detr4d"], "error: <command line>: --from: expected detr3d or mutr3d, got 'detr4d'"),
    ([], "error: python -m runtime import-checkpoint: Missing option '--from'.")])
def test_a_bad_or_missing_kind_is_one_line(tmp_path, args, message):
    r = cli("import-checkpoint", *args, tmp_path / "unread.pth", "--out", tmp_path / "out.pt")
    assert r.returncode == 2 and r.stderr == message + "\n"


def test_the_output_may_not_be_the_input(tmp_path):
    path = save_mmcv(tmp_path / "detr3d.pth", detr3d_state_dict("zeros", **SMALL))
    before = path.read_bytes()
    r = run_import(path, path)
    assert r.returncode == 2 and r.stderr == (f"error: {path}: --out: is the input CKPT {path}; refusing to overwrite "
                                              "an input\n")
    assert path.read_bytes() == before


def test_a_detr3d_trained_with_another_class_order_is_refused(tmp_path):
    """The class rows are converted by position, so the order the file's meta names must be DETR3D's."""
    classes = ["truck", "car", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle", "bicycle",
               "pedestrian", "traffic_cone"]
    meta = {**DEFAULT_META, "CLASSES": classes}
    path = save_mmcv(tmp_path / "swapped.pth", detr3d_state_dict(**SMALL), meta=meta)
    r = cli("import-checkpoint", "--from", "detr3d", path, "--out", tmp_path / "out.pt")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert r.stderr.startswith(f"error: {path}: meta.CLASSES: ['truck', 'car', ")
    assert "is not detr3d's class order" in r.stderr
    assert not (tmp_path / "out.pt").exists()
