"""Training on 3-frame clips (paper Sec. IV-A, MUTR3D's ClipMatcher): tracks carried with the inference motion
math, losses on every decoder layer, AdamW + warmup/cosine, atomic checkpoints that --resume continues."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import click
import numpy as np
import torch
from torch import nn

from runtime.core.atomic_io import check_path_text
from runtime.core.errors import InputError
from runtime.core.geometry import ego_motion, move_reference_points, object_motion, rigid_to_9d
from runtime.core.progress import progressbar
from runtime.tracking.model_config import ModelConfig
from startrack_model.aux_head import DenseAuxHead, dense_aux_loss, dense_targets, read_aux_head
from startrack_model.builder import build_model
from startrack_model.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from startrack_model.clip_dataset import ClipDataset, ClipFrame, load_training_scenes
from startrack_model.decoder import DecoderLayers
from startrack_model.denoising import denoising_attention_mask, make_denoising_queries
from startrack_model.feature_cache import FeatureCache
from startrack_model.losses import LossWeights, layer_losses
from startrack_model.matcher import HungarianMatcher, assign_targets
from startrack_model.model import StarTrack
from startrack_model.sampling import SAMPLINGS, ClipSampler
from startrack_model.train_state import Range, check_options, check_train_keys, check_train_state

# --freeze groups: the paper keeps backbone + FPN fixed when adding the LMM; freezing lmm and track_embedding
# (both start as exact identities) trains the MUTR3D baseline the LMM pretraining starts from.
FREEZE_GROUPS = {"backbone": ("backbone", "fpn"), "lmm": ("lmm",), "track_embedding": ("track_embedding",)}


@dataclass(frozen=True)
class TrainOptions:
    steps: int = 1000  # optimiser steps in total (one clip per step and process)
    lr: float = 2e-4
    weight_decay: float = 0.01
    warmup_steps: int = 500  # DETR3D: linear warmup from lr / 3 over 500 iterations; capped at steps // 10
    min_lr_ratio: float = 1e-3  # DETR3D's cosine floor
    # DETR3D's max norm: its losses, like ours, are in metres with weights 2.0 / 0.25, so early gradients are
    # large; DETR's 0.1 would clip every step of this loss scale, 35 only clips the outliers.
    grad_clip: float = 35.0
    clip_len: int = 3
    seed: int = 0
    # bfloat16 autocast; None = on where the device computes it natively (native_bf16), resolved when the run
    # starts or resumes, so a checkpoint always records what its steps used.
    bf16: bool | None = None
    p_drop: float = 0.1  # each carried track is dropped with this probability (its object is then re-matched)
    p_fp: float = 0.3  # each carried track adds, with this probability, a false-positive track next to it
    save_every: int = 200
    freeze: tuple[str, ...] = ()
    # Weight of the training-only dense auxiliary loss on the first FPN level (startrack_model.aux_head); 0 = off.
    aux_weight: float = 0.0
    # Also write a model-only copy <out stem>.step<N>.pt every this many steps (learning curves); 0 = never.
    snapshot_every: int = 0
    # Denoising queries (DN-DETR, startrack_model.denoising): at most this many a frame, in groups of one per
    # object; 0 = off. Training only, like the auxiliary head.
    dn_queries: int = 0
    dn_weight: float = 1.0
    # Directory of the backbone feature cache (startrack_model.feature_cache); needs "backbone" in freeze.
    feature_cache: str | None = None
    # Clips a step and process: their backbone runs as one batch, their losses are averaged.
    batch: int = 1
    # How camera images are decoded (runtime.tracking.preprocess.DECODES): as inference will decode them. A run
    # saved before the option existed decoded "exact"; from_dict reads it so.
    decode: str = "reduced"
    # Which clip a sample takes (startrack_model.sampling.SAMPLINGS): "uniform", or "cbgs" (class-balanced).
    sampling: str = "uniform"

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["freeze"] = list(self.freeze)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainOptions":
        return cls(**dict({"decode": "exact", **d}, freeze=tuple(d.get("freeze", ()))))

    @property
    def warmup(self) -> int:
        return min(self.warmup_steps, self.steps // 10)


# What a saved option may hold beyond its declared type: the command's own limits, and what the loop needs.
OPTION_RANGES = {"steps": Range(1), "lr": Range(0, open_lo=True), "weight_decay": Range(0), "warmup_steps": Range(0),
                 "min_lr_ratio": Range(0, 1), "grad_clip": Range(0, open_lo=True), "clip_len": Range(1),
                 "seed": Range(0), "p_drop": Range(0, 1, open_hi=True), "p_fp": Range(0, 1), "save_every": Range(1),
                 "aux_weight": Range(0), "snapshot_every": Range(0), "dn_queries": Range(0), "dn_weight": Range(0),
                 "batch": Range(1)}


def native_bf16(device: torch.device) -> tuple[bool, str]:
    """(whether bfloat16 autocast is the fast choice on device, why). A GPU that supports it, or a CPU with AMX or
    AVX512-BF16, computes it natively. Elsewhere torch emulates it: on a 2-core AMD EPYC with AVX2 only, a
    single-frame step of the tiny preset took 6.0 s in bfloat16 against 0.67 s in float32."""
    if device.type == "cuda":
        ok = torch.cuda.is_bf16_supported()
        return ok, "the GPU supports bfloat16" if ok else "the GPU has no bfloat16"
    if torch.cpu._is_amx_tile_supported():
        return True, "the CPU has AMX"
    if torch.cpu._is_avx512_bf16_supported():
        return True, "the CPU has AVX512-BF16"
    return False, (f"the CPU has no AMX or AVX512-BF16 ({torch.backends.cpu.get_cpu_capability()}), where bfloat16 is "
                   "emulated and several times slower")


def lr_factor(step: int, *, steps: int, warmup: int, min_ratio: float, warmup_ratio: float = 1.0 / 3.0) -> float:
    """Multiplier of the base lr at `step`: linear from warmup_ratio to 1 over `warmup`, then cosine to min_ratio."""
    if step < warmup:
        return warmup_ratio + (1.0 - warmup_ratio) * step / warmup
    progress = min(1.0, (step - warmup) / max(1, steps - warmup))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


@dataclass
class TrainTracks:
    """Track queries carried to the next frame of a clip; instance "" marks a false-positive track."""

    query: torch.Tensor  # [T, C] float32; its gradient reaches the frame it came from
    ref: np.ndarray  # [T, 3] float32, normalised over pc_range
    velocity: np.ndarray  # [T, 2] float32, predicted (ego frame, m/s): drives the object motion
    instances: list[str]  # [T]

    @classmethod
    def empty(cls, channels: int, device: torch.device) -> "TrainTracks":
        return cls(torch.zeros(0, channels, device=device), np.zeros((0, 3), np.float32), np.zeros((0, 2), np.float32),
                   [])


@dataclass
class _ClipRun:
    """One clip's running sums and carried tracks inside ClipLoss.forward."""

    tracks: TrainTracks
    total: torch.Tensor | float = 0.0
    cls: float = 0.0
    box: float = 0.0
    aux: float = 0.0
    dn: float = 0.0
    objects: int = 0


class ClipLoss(nn.Module):
    """forward(clips, rng) -> (loss, stats): a batch of clips' loss, a module so DDP can wrap it."""

    def __init__(self, model: StarTrack, *, matcher: HungarianMatcher, weights: LossWeights, p_drop: float,
                 p_fp: float, bf16: bool, aux_head: DenseAuxHead | None = None, aux_weight: float = 0.0,
                 dn_queries: int = 0, dn_weight: float = 1.0, feature_cache: FeatureCache | None = None):
        super().__init__()
        self.model = model
        self.aux_head = aux_head
        self.aux_weight = aux_weight
        self.matcher = matcher
        self.weights = weights
        self.p_drop = p_drop
        self.p_fp = p_fp
        self.bf16 = bf16
        self.pc_range = model.config.pc_range
        self.num_queries = model.config.num_queries
        self.dn_queries = dn_queries
        self.dn_weight = dn_weight
        self.feature_cache = feature_cache

    def forward(self, clips: list[list[ClipFrame]], rng: np.random.Generator) -> tuple[torch.Tensor, dict]:
        """Loss of a batch of clips = mean over clips of the mean over frames of the sum over decoder layers of
        focal + L1; stats are floats, averaged the same way. Frame k of every clip goes through the backbone as
        one batch; the clips' decoders, matching and random draws follow clip after clip."""
        device = next(self.model.parameters()).device
        runs = [_ClipRun(TrainTracks.empty(self.model.config.embed_dims, device)) for _ in clips]
        for k in range(len(clips[0])):
            frames = [clip[k] for clip in clips]
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=self.bf16):
                feats = self.batch_features(frames, device)
            for b, (run, clip) in enumerate(zip(runs, clips)):
                self.frame_loss(run, clip, k, [f[b] for f in feats], rng, device)
        n = len(clips[0])
        losses = [run.total / n for run in runs]
        loss = losses[0] if len(losses) == 1 else sum(losses) / len(losses)
        stats = {"loss": float(loss.detach())}
        for name in ("cls", "box", "aux", "dn", "objects"):
            stats[name] = sum(getattr(run, name) / n for run in runs) / len(runs)
        return loss, stats

    def frame_loss(self, run: "_ClipRun", clip: list[ClipFrame], k: int, feats: list[torch.Tensor],
                   rng: np.random.Generator, device: torch.device) -> None:
        """Frame k of one clip, on its features: its losses added to run, its tracks carried in run."""
        frame = clip[k]
        tracks = run.tracks
        if k:
            tracks = self.carry(tracks, clip[k - 1], frame)
        n_match = self.num_queries + len(tracks.instances)
        dn = (make_denoising_queries(frame.targets.boxes, self.pc_range, rng, max_queries=self.dn_queries)
              if self.dn_queries else None)
        dn_ref = mask = None
        if dn is not None and dn.groups:
            dn_ref = torch.from_numpy(dn.ref).to(device)
            mask = denoising_attention_mask(n_match, len(frame.targets), dn.groups).to(device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=self.bf16):
            out = self.model.decode(feats, torch.from_numpy(frame.ego_to_img).to(device),
                                    tracks.query, torch.from_numpy(tracks.ref).to(device), dn_ref, mask)
            if self.aux_head is not None:
                aux = self.aux_weight * self.dense_loss(feats[0], frame)
                run.total = run.total + aux
                run.aux += float(aux.detach())
        gt_labels = torch.from_numpy(frame.targets.labels).to(device)
        gt_boxes = torch.from_numpy(frame.targets.boxes).to(device)
        if dn_ref is not None:
            dn_target = torch.from_numpy(dn.target).to(device)
            for d in range(out.logits.shape[0]):
                cls, box = layer_losses(out.logits[d, n_match:], out.boxes[d, n_match:], dn_target, gt_labels,
                                        gt_boxes, self.weights)
                term = self.dn_weight * (cls + box)
                run.total = run.total + term
                run.dn += float(term.detach())
            out = DecoderLayers(*(x[:, :n_match] for x in out))
        logits_np = out.logits.detach().float().cpu().numpy()  # [D, N, K]
        boxes_np = out.boxes.detach().float().cpu().numpy()  # [D, N, 10]
        for d in range(len(logits_np)):
            # DETR: every layer is matched on its own outputs; tracks keep their instance in all of them.
            target = assign_targets(self.matcher, logits_np[d], boxes_np[d], self.num_queries, tracks.instances,
                                    frame.targets)
            cls, box = layer_losses(out.logits[d], out.boxes[d], torch.from_numpy(target).to(device),
                                    gt_labels, gt_boxes, self.weights)
            run.total = run.total + cls + box
            run.cls += float(cls.detach())
            run.box += float(box.detach())
        run.objects += len(frame.targets)
        run.tracks = tracks
        if k + 1 < len(clip):
            run.tracks = self.select(out, target, boxes_np[-1], frame, rng, tracks.instances)

    def batch_features(self, frames: list[ClipFrame], device: torch.device) -> list[list[torch.Tensor]]:
        """Per level, per frame: the backbone + FPN features [V, C, h, w], the frames' cameras as one batch."""
        if self.feature_cache is not None or len(frames) == 1:
            return [list(level) for level in zip(*(self.features(f, device) for f in frames))]
        images = torch.from_numpy(np.concatenate([f.images for f in frames])).to(device)  # [B V, H, W, 3]
        return [list(level.chunk(len(frames))) for level in self.model.extract_features(images)]

    def features(self, frame: ClipFrame, device: torch.device) -> list[torch.Tensor]:
        """The backbone + FPN features of the frame: live, or from the feature cache (frozen backbone)."""
        if self.feature_cache is None:
            return self.model.extract_features(torch.from_numpy(frame.images).to(device))
        feats = [f.to(device) for f in self.feature_cache.features(frame.index, frame.images)]
        return feats if self.bf16 else [f.float() for f in feats]  # a live step without autocast has float32

    def dense_loss(self, feat: torch.Tensor, frame: ClipFrame) -> torch.Tensor:
        """The auxiliary head's loss on feat [V, C, h, w] against this frame's projected box centres."""
        cfg = self.model.config
        targets = dense_targets(frame.targets.boxes, frame.targets.labels, frame.ego_to_img,
                                image_hw=(cfg.image_height, cfg.image_width), feat_hw=tuple(feat.shape[-2:]),
                                num_classes=self.model.config.num_classes)
        return dense_aux_loss(self.aux_head, feat, targets)

    def carry(self, tracks: TrainTracks, prev: ClipFrame, frame: ClipFrame) -> TrainTracks:
        """runtime.tracking.tracker.Tracker.predict in torch: reference points by object then ego motion (numpy,
        the same functions), query through the one LMM twice and the track embedding. float32, as the exported
        graphs."""
        if not tracks.instances:
            return tracks
        dt = (frame.timestamp_us - prev.timestamp_us) * 1e-6
        object_tf = object_motion(tracks.velocity, dt)  # [T, 4, 4]
        ego_tf = ego_motion(prev.ego_to_world, frame.ego_to_world)  # [4, 4]
        ref = move_reference_points(tracks.ref, object_tf, ego_tf, self.pc_range).astype(np.float32)
        t = len(tracks.instances)
        device = tracks.query.device
        obj9 = torch.from_numpy(rigid_to_9d(object_tf).astype(np.float32)).to(device)  # [T, 9]
        ego9 = torch.from_numpy(np.broadcast_to(rigid_to_9d(ego_tf), (t, 9)).astype(np.float32)).to(device)  # [T, 9]
        query = self.model.track_embedding(self.model.move_tracks(tracks.query, obj9, ego9))
        return TrainTracks(query, ref, tracks.velocity, tracks.instances)

    def select(self, out, target: np.ndarray, boxes: np.ndarray, frame: ClipFrame, rng: np.random.Generator,
               carried: list[str]) -> TrainTracks:
        """Last-layer rows -> next frame's tracks (MUTR3D's ClipMatcher). Kept: every carried track of a real
        instance, whether or not its object is in this frame (it stays with its instance, so the inactive path
        and re-identification after an occlusion are trained); false-positive tracks that matched an object that
        appeared (they then take its instance); fresh detections matched to an object. Each is dropped with
        p_drop. Then per kept track, with p_fp, the unmatched detection query nearest to it (BEV centres, MOTR's
        hard false positive) joins as a track of instance "" for one frame: unmatched there, it is let go."""
        q = self.num_queries
        real = [q + i for i, inst in enumerate(carried) if inst]
        fp_matched = [q + i for i, inst in enumerate(carried) if not inst and target[q + i] >= 0]
        fresh = np.flatnonzero(target[:q] >= 0).tolist()
        active = np.asarray(real + fp_matched + fresh, dtype=np.int64)
        active = active[rng.random(len(active)) >= self.p_drop]
        free = np.flatnonzero(target[:q] < 0)
        fp: list[int] = []
        for row in active[rng.random(len(active)) < self.p_fp]:
            if len(free):
                dist = np.linalg.norm(boxes[free, :2] - boxes[row, :2], axis=1)  # [F]
                fp.append(int(free[np.argmin(dist)]))
                free = free[free != fp[-1]]
        rows = np.concatenate([active, np.asarray(fp, dtype=np.int64)]).astype(np.int64)
        rows_t = torch.from_numpy(rows).to(out.query.device)
        instances = [carried[r - q] if r >= q and carried[r - q] else frame.targets.instances[target[r]]
                     for r in active] + [""] * len(fp)
        # MUTR3D: the reference point (and the velocity that drives the object motion) is detached, the query is
        # not, so the next frame's loss trains this frame's decoder, the LMM and the track embedding jointly.
        return TrainTracks(out.query[-1, rows_t].float(), out.ref[-1, rows_t].detach().float().cpu().numpy(),
                           boxes[rows, 8:10].astype(np.float32), instances)


def set_frozen(model: StarTrack, freeze: tuple[str, ...]) -> list[nn.Parameter]:
    """requires_grad off for the frozen groups -> the trainable parameters."""
    for group in freeze:
        for name in FREEZE_GROUPS[group]:
            for p in getattr(model, name).parameters():
                p.requires_grad_(False)
    return [p for p in model.parameters() if p.requires_grad]


def set_train_mode(model: StarTrack, freeze: tuple[str, ...]) -> None:
    """Train mode (dropout, BatchNorm batch statistics) except frozen groups, which keep their statistics."""
    model.train()
    for group in freeze:
        for name in FREEZE_GROUPS[group]:
            getattr(model, name).eval()


@dataclass
class Distributed:
    rank: int
    world: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: str | None = None) -> Distributed:
    """torchrun sets WORLD_SIZE, RANK, LOCAL_RANK, MASTER_ADDR/PORT: then join the group (NCCL on GPUs, gloo on
    CPUs) and take the GPU LOCAL_RANK. Without WORLD_SIZE: one process, the first GPU or the CPU. device "cpu" or
    "cuda" chooses instead of torch.cuda.is_available(); "cuda" without a GPU is refused."""
    if device not in (None, "cpu", "cuda"):
        raise InputError("<command line>", "--device", f"expected cpu or cuda, got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("<command line>", "--device", f"cuda: this torch ({torch.__version__}) sees no GPU; "
                                                       "use --device cpu")
    cuda = torch.cuda.is_available() if device is None else device == "cuda"
    if "WORLD_SIZE" not in os.environ:
        return Distributed(0, 1, torch.device("cuda" if cuda else "cpu"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if cuda:
        torch.cuda.set_device(local)
    torch.distributed.init_process_group("nccl" if cuda else "gloo")
    return Distributed(torch.distributed.get_rank(), torch.distributed.get_world_size(),
                       torch.device(f"cuda:{local}" if cuda else "cpu"))


@dataclass
class TrainResult:
    step: int  # steps done in total, including those before a resume
    losses: list[float]  # per step of this run, this process's clip


def _saved_options(out: str | Path, raw) -> TrainOptions:
    """The options a resumable checkpoint was trained with: each of the type TrainOptions declares, within
    OPTION_RANGES, freeze naming FREEZE_GROUPS, feature_cache a usable path; one this version does not know
    (another version of startrack, or a tampered file) is refused, naming it."""
    raw = check_options(out, raw, TrainOptions, OPTION_RANGES)
    for i, group in enumerate(raw.get("freeze", ())):
        if group not in FREEZE_GROUPS:
            raise InputError(out, f"train.options.freeze[{i}]",
                             f"unknown group {group!r:.40}, expected {sorted(FREEZE_GROUPS)}")
    for name, choices in (("decode", ("reduced", "exact")), ("sampling", SAMPLINGS)):
        if name in raw and raw[name] not in choices:
            raise InputError(out, f"train.options.{name}", f"unknown {name} {raw[name]!r:.40}, expected one of "
                                                           f"{list(choices)}")
    if raw.get("feature_cache") is not None:
        try:
            check_path_text(raw["feature_cache"], "train.options.feature_cache")
        except InputError as e:
            raise InputError(out, e.field, e.problem) from None
    return TrainOptions.from_dict(raw)


def trainable_parameters(model: StarTrack, freeze: tuple[str, ...],
                         aux_head: DenseAuxHead | None) -> list[tuple[str, torch.Tensor]]:
    """(name, parameter) in the order train hands them to AdamW: the model's outside the frozen groups (what
    set_frozen returns, without changing the model), then the auxiliary head's."""
    frozen = {id(p) for group in freeze for name in FREEZE_GROUPS[group] for p in getattr(model, name).parameters()}
    params = [(n, p) for n, p in model.named_parameters() if p.requires_grad and id(p) not in frozen]
    if aux_head is not None:
        params += [(f"aux_head.{n}", p) for n, p in aux_head.named_parameters()]
    return params


def read_train_state(path: str | Path, raw, model: StarTrack) -> TrainOptions:
    """The options of a checkpoint's "train" entry once every field of it (step, options, optimiser, scheduler,
    random states, world size, auxiliary head) is what startrack train writes for `model`; raises InputError
    naming train.<field>. Applies nothing: the state is only read."""
    state = check_train_keys(path, raw)
    saved = _saved_options(path, state["options"])
    head = None
    if saved.aux_weight > 0:
        with torch.device("meta"):  # shapes only
            head = DenseAuxHead(in_channels=model.config.embed_dims, num_classes=model.config.num_classes)
    check_train_state(path, state, params=trainable_parameters(model, saved.freeze, head),
                      aux_head=head.state_dict() if head is not None else None, steps=saved.steps)
    return saved


def _start(out: Path, config: ModelConfig | None, init: str | None, options: TrainOptions, resume: bool):
    """-> (model, options, train state or None). Resuming takes the saved options except steps."""
    if resume:
        obj = read_checkpoint(out)
        if "train" not in obj:
            raise InputError(out, "train", "no training state to resume (not written by startrack train)")
        model, cfg, _ = load_checkpoint(out)
        if config is not None and config != cfg:
            raise InputError(out, "config", f"checkpoint holds config {cfg.name!r}, not {config.name!r}")
        state = obj["train"]
        saved = read_train_state(out, state, model)
        if options.steps < state["step"]:
            raise InputError("<command line>", "--steps", f"{options.steps} is below the saved step {state['step']}")
        # The precision belongs to the machine, not the run: --bf16/--no-bf16 or this machine's choice.
        return model, dataclasses.replace(saved, steps=options.steps, bf16=options.bf16), state
    if out.exists():
        raise InputError(out, "--out", "exists; pass --resume to continue it, or choose another path")
    if init is not None:
        model, cfg, _ = load_checkpoint(init)
        if config is not None and config != cfg:
            raise InputError(init, "config", f"checkpoint holds config {cfg.name!r}, not {config.name!r}")
    else:
        assert config is not None
        torch.manual_seed(options.seed)
        model = build_model(config)
    return model, options, None


def train(*, data: str | Path, out: str | Path, options: TrainOptions, config: ModelConfig | None = None,
          init: str | None = None, resume: bool = False, progress: bool = True, device: str | None = None,
          time_budget: float | None = None, init_aux_head: str | None = None) -> TrainResult:
    """Train `config` from scratch (or the checkpoint `init`, or continue `out` with resume) for options.steps
    steps on the clips of every scene under `data`; writes `out` every save_every steps and at the end. device:
    see setup_distributed. time_budget: seconds; the run ends (saved, resumable) after the first step that ends
    past it. init_aux_head: a head file (or training checkpoint) whose auxiliary head the run starts from, not a
    fresh one (read_aux_head); needs options.aux_weight > 0 and no resume."""
    out = Path(out)
    scenes = load_training_scenes(data)  # bad --data fails before any model is built
    unknown = sorted(set(options.freeze) - set(FREEZE_GROUPS))
    if unknown:
        raise InputError("<command line>", "--freeze",
                         f"unknown group {unknown[0]!r}, expected {sorted(FREEZE_GROUPS)}")
    if init_aux_head is not None and (resume or options.aux_weight <= 0):
        raise InputError("<command line>", "--init-aux-head",
                         "cannot be combined with --resume" if resume else "needs --aux-weight > 0")
    model, options, state = _start(out, config, init, options, resume)
    head_state = read_aux_head(init_aux_head, model.config)[0] if init_aux_head is not None else None
    if options.feature_cache is not None and "backbone" not in options.freeze:
        raise InputError("<command line>", "--feature-cache", "needs --freeze backbone (cached features are fixed)")
    cfg = model.config
    dataset = ClipDataset(scenes, cfg, options.clip_len, decode=options.decode)
    sampler = _sampler(dataset, options, data)
    saved_bf16 = state["options"].get("bf16") if state is not None else None
    dist = setup_distributed(device)
    try:
        if state is not None and state["world_size"] != dist.world:
            raise InputError(out, "train.world_size",
                             f"saved by {state['world_size']} processes, resumed by {dist.world}")
        options, precision = _resolve_bf16(options, saved_bf16, dist.device)
        aux_head = None
        if options.aux_weight > 0:
            torch.manual_seed(options.seed + 1)
            aux_head = DenseAuxHead(in_channels=cfg.embed_dims, num_classes=cfg.num_classes)
            if state is not None:
                aux_head.load_state_dict(state["aux_head"])
            elif head_state is not None:
                aux_head.load_state_dict(head_state)
            aux_head.to(dist.device)
        model.to(dist.device)
        cache = None
        if options.feature_cache is not None:
            set_train_mode(model, options.freeze)  # the cache computes what the frozen, eval-mode backbone does
            cache = FeatureCache(options.feature_cache, model, dataset.frame_keys, autocast=options.bf16,
                                 decode=options.decode)
            dataset.skip_images = cache.has
        params = set_frozen(model, options.freeze) + (list(aux_head.parameters()) if aux_head is not None else [])
        optimizer = torch.optim.AdamW(params, lr=options.lr, weight_decay=options.weight_decay)
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda s: lr_factor(s, steps=options.steps, warmup=options.warmup,
                                           min_ratio=options.min_lr_ratio))
        rng = np.random.default_rng([options.seed, dist.rank])
        start = 0
        if state is not None:
            optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
            # The schedule is a function of --steps, which a resume may change (a longer run, or a cooldown
            # branch): the next step takes the new schedule's rate, not the saved one (the same bits when unchanged).
            for group, factor, base in zip(optimizer.param_groups, scheduler.lr_lambdas, scheduler.base_lrs):
                group["lr"] = base * factor(scheduler.last_epoch)
            scheduler._last_lr = [group["lr"] for group in optimizer.param_groups]
            rng.bit_generator.state = state["numpy_rng"][dist.rank]
            torch.set_rng_state(state["torch_rng"][dist.rank])
            if dist.device.type == "cuda" and state["cuda_rng"][dist.rank] is not None:
                torch.cuda.set_rng_state(state["cuda_rng"][dist.rank], dist.device)
            start = int(state["step"])
        else:
            torch.manual_seed(options.seed + dist.rank)  # dropout
        clip_loss = ClipLoss(model, matcher=HungarianMatcher(), weights=LossWeights(), p_drop=options.p_drop,
                             p_fp=options.p_fp, bf16=options.bf16, aux_head=aux_head, aux_weight=options.aux_weight,
                             dn_queries=options.dn_queries, dn_weight=options.dn_weight, feature_cache=cache)
        runner: nn.Module = clip_loss
        if dist.world > 1 or "WORLD_SIZE" in os.environ:
            # find_unused_parameters: a clip without tracks never reaches the LMM or the track embedding.
            runner = nn.parallel.DistributedDataParallel(
                clip_loss, device_ids=[dist.device.index] if dist.device.type == "cuda" else None,
                find_unused_parameters=True)
        set_train_mode(model, options.freeze)
        if progress and dist.main:  # said once everything is set up, so a refusal stays the only line
            click.echo(precision, err=True)
            if dist.device.type == "cpu":  # the machine's too, so a --resume at torch's default says so
                n = torch.get_num_threads()
                click.echo(f"train: {n} CPU thread{'s' * (n != 1)} (--threads; a checkpoint does not keep it)",
                           err=True)
        deadline = None if time_budget is None else time.monotonic() + time_budget
        step, losses = _loop(runner, clip_loss, dataset, sampler, optimizer, scheduler, rng, dist, out, options, start,
                             data, progress, deadline)
        return TrainResult(step, losses)
    finally:
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


def _resolve_bf16(options: TrainOptions, saved: bool | None, device: torch.device) -> tuple[TrainOptions, str]:
    """(options with bf16 decided, native_bf16 when None; the line that says which precision the steps use)."""
    if options.bf16 is None:
        on, why = native_bf16(device)
        options = dataclasses.replace(options, bf16=on)
    else:
        why = "--bf16" if options.bf16 else "--no-bf16"
    changed = f"; the run was saved with it {'on' if saved else 'off'}" if saved not in (None, options.bf16) else ""
    return options, f"train: bfloat16 autocast {'on' if options.bf16 else 'off'} ({why}){changed}"


def _sampler(dataset: ClipDataset, options: TrainOptions, data) -> ClipSampler:
    """The run's ClipSampler; cbgs over a dataset with no target at all is refused naming --data."""
    if options.sampling != "cbgs":
        return ClipSampler(options.sampling, len(dataset), options.seed)
    classes = dataset.clip_classes()
    if not any(classes):
        raise InputError(data, "--data", "--sampling cbgs: no clip holds a target to "
                                                                  "balance by (no visible box inside pc_range)")
    return ClipSampler("cbgs", len(dataset), options.seed, classes)


def _loop(runner, clip_loss, dataset, sampler, optimizer, scheduler, rng, dist, out, options, start, data, progress,
          deadline=None) -> tuple[int, list[float]]:
    """-> (the steps done in total, this run's losses)."""
    model = clip_loss.model
    losses: list[float] = []
    bar = (progressbar(length=options.steps - start, label="train", item_show_func=lambda s: s)
           if progress and dist.main else contextlib.nullcontext(None))
    with bar as shown:
        for step in range(start, options.steps):
            clips = [dataset[sampler(step * options.batch + b, rank=dist.rank, world=dist.world)]
                     for b in range(options.batch)]
            optimizer.zero_grad(set_to_none=True)
            loss, stats = runner(clips, rng)
            loss.backward()
            grad_norm = float(nn.utils.clip_grad_norm_(clip_loss.parameters(), options.grad_clip))
            optimizer.step()
            scheduler.step()
            losses.append(stats["loss"])
            if shown is not None:
                dn = f" dn {stats['dn']:.3f}" if options.dn_queries else ""
                aux = f" aux {stats['aux']:.3f}" if options.aux_weight else ""
                shown.update(1, f"step {step + 1} loss {stats['loss']:.3f} (cls {stats['cls']:.3f} "
                                f"box {stats['box']:.3f}{dn}{aux}) |g| {grad_norm:.1f}")
            late = deadline is not None and _past(deadline, dist)
            if (step + 1) % options.save_every == 0 or step + 1 == options.steps or late:
                _save(out, clip_loss, optimizer, scheduler, rng, dist, options, step + 1, stats, data)
            if options.snapshot_every and (step + 1) % options.snapshot_every == 0 and dist.main:
                save_checkpoint(out.with_name(f"{out.stem}.step{step + 1}{out.suffix}"), model, model.config,
                                meta=_meta(options, step + 1, stats, data))
            if late:
                if shown is not None:
                    click.echo(f"\ntrain: the time budget is spent after step {step + 1}; --resume continues",
                               err=True)
                return step + 1, losses
    return options.steps, losses


def _past(deadline: float, dist: Distributed) -> bool:
    """Whether the deadline has passed, as rank 0 sees it, so that every process stops after the same step."""
    late = torch.tensor([time.monotonic() > deadline], dtype=torch.uint8, device=dist.device)
    if torch.distributed.is_initialized():
        torch.distributed.broadcast(late, src=0)
    return bool(late.item())


def _gather(obj) -> list:
    """Every process's obj (its RNG state), in rank order; just [obj] without a process group."""
    if not torch.distributed.is_initialized():
        return [obj]
    objs = [None] * torch.distributed.get_world_size()
    torch.distributed.all_gather_object(objs, obj)
    return objs


def _meta(options: TrainOptions, step: int, stats: dict, data) -> dict:
    return {"created_by": "startrack train", "step": step, "steps": options.steps, "data": str(data),
            "loss": stats["loss"], "torch_version": str(torch.__version__)}


def _save(out, clip_loss, optimizer, scheduler, rng, dist, options, step, stats, data) -> None:
    """Atomic checkpoint with everything --resume needs to continue bit for bit (on the same hardware)."""
    numpy_rngs, torch_rngs = _gather(rng.bit_generator.state), _gather(torch.get_rng_state())
    cuda_rngs = _gather(torch.cuda.get_rng_state(dist.device) if dist.device.type == "cuda" else None)
    if not dist.main:
        return
    train_state = {"step": step, "options": options.to_dict(), "optimizer": optimizer.state_dict(),
                   "scheduler": scheduler.state_dict(), "numpy_rng": numpy_rngs, "torch_rng": torch_rngs,
                   "cuda_rng": cuda_rngs,
                   "world_size": dist.world}
    if clip_loss.aux_head is not None:
        train_state["aux_head"] = {k: v.detach().cpu().clone() for k, v in clip_loss.aux_head.state_dict().items()}
    save_checkpoint(out, clip_loss.model, clip_loss.model.config, meta=_meta(options, step, stats, data),
                    train=train_state)
