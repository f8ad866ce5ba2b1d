"""LMM pretraining (paper Sec. IV-A): run the tracker without the LMM, store (latent query at t, object and ego
transforms, the same track's latent query at t+1), and fit the LMM alone to map the first to the last by MSE."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from runtime.core.errors import InputError
from runtime.core.geometry import ego_motion, object_motion, rigid_to_9d
from runtime.core.progress import progressbar
from runtime.scenes.reader import read_scene
from runtime.scenes.scene import Scene
from runtime.tracking.preprocess import DEFAULT_DECODE, model_to_world, preprocess_frame
from runtime.tracking.thresholds import TrackerThresholds
from runtime.tracking.tracker import Tracker
from startrack_model.checkpoint import load_checkpoint, save_checkpoint
from startrack_model.clip_dataset import find_scenes
from startrack_model.eager_graphs import EagerGraphs
from startrack_model.model import StarTrack
from startrack_model.train import lr_factor


class GraphsWithoutLmm(EagerGraphs):
    """The eager graphs with the LMM left out (identity): the tracker the paper collects its pairs from."""

    def lmm(self, query: np.ndarray, transform: np.ndarray) -> np.ndarray:
        return np.array(query, dtype=np.float32)


@dataclass(frozen=True)
class LmmPairs:
    query: np.ndarray  # [P, C] decoder output query of a track at frame t (what the LMM receives)
    object_transform: np.ndarray  # [P, 9] rigid_to_9d of T_{e'_t <- e_t} from the track's predicted velocity
    ego_transform: np.ndarray  # [P, 9] rigid_to_9d of T_{e_{t+1} <- e_t}
    target: np.ndarray  # [P, C] decoder output query of the same track at frame t+1

    def __len__(self) -> int:
        return len(self.query)


def collect_pairs(model: StarTrack, scenes: list[Scene], thresholds: TrackerThresholds = TrackerThresholds(),
                  progress: bool = False, decode: str = DEFAULT_DECODE) -> LmmPairs:
    """Track every scene with the inference loop (LMM bypassed). A pair is stored for each track shown at t
    (score >= keep) that is still in the table after frame t+1; the transforms are the ones Tracker.predict
    computes for it. Only tracks still shown at t+1 (score >= keep there too) count: a missed track's query
    at t+1 is not what the LMM should predict."""
    graphs = GraphsWithoutLmm(model)
    c = model.config.embed_dims
    parts: dict[str, list[np.ndarray]] = {"query": [], "object_transform": [], "ego_transform": [], "target": []}
    bar = (progressbar(length=sum(len(s.frames) for s in scenes), label="collecting LMM pairs") if progress
           else contextlib.nullcontext(None))
    with bar as shown:
        for scene in scenes:
            tracker = Tracker(graphs, thresholds)
            for frame in scene.frames:
                before, prev_pose, prev_time = tracker.tracks, tracker.prev_pose, tracker.prev_timestamp_us
                images, ego_to_img = preprocess_frame(scene, frame, graphs.config, decode=decode)
                tracker.step(images, ego_to_img, model_to_world(scene, frame, graphs.config), frame.timestamp_us)
                if shown is not None:
                    shown.update(1)
                if prev_pose is None or len(before) == 0:
                    continue
                row_of = {int(i): r for r, i in enumerate(tracker.tracks.id)}
                after = tracker.tracks.score
                keep = [r for r, i in enumerate(before.id) if int(i) in row_of and before.score[r] >= thresholds.keep
                        and after[row_of[int(i)]] >= thresholds.keep]  # a track missed at t+1 is no target
                if not keep:
                    continue
                dt = (frame.timestamp_us - prev_time) * 1e-6
                ego9 = rigid_to_9d(ego_motion(prev_pose, frame.ego_to_world))  # [9]
                parts["query"].append(before.query[keep])
                parts["object_transform"].append(rigid_to_9d(object_motion(before.box[keep, 8:10], dt)))  # [P, 9]
                parts["ego_transform"].append(np.broadcast_to(ego9, (len(keep), 9)))
                parts["target"].append(tracker.tracks.query[[row_of[int(before.id[r])] for r in keep]])
    widths = {"query": c, "object_transform": 9, "ego_transform": 9, "target": c}
    return LmmPairs(**{k: (np.concatenate(v) if v else np.zeros((0, widths[k]))).astype(np.float32)
                       for k, v in parts.items()})


def lmm_mse(model: StarTrack, pairs: LmmPairs, batch_size: int = 4096) -> float:
    """Mean squared error of move_tracks(query, object, ego) against the next-frame query, float32."""
    total = 0.0
    with torch.no_grad():
        for i in range(0, len(pairs), batch_size):
            sl = slice(i, i + batch_size)
            pred = model.move_tracks(torch.from_numpy(pairs.query[sl]), torch.from_numpy(pairs.object_transform[sl]),
                                     torch.from_numpy(pairs.ego_transform[sl]))  # [B, C]
            total += float(((pred - torch.from_numpy(pairs.target[sl])) ** 2).sum())
    return total / max(1, pairs.query.size)


def fit_lmm(model: StarTrack, pairs: LmmPairs, *, steps: int, lr: float = 1e-3, batch_size: int = 256,
            seed: int = 0, progress: bool = False) -> tuple[float, float]:
    """Fit model.lmm (TfNet + in/out projections; nothing else is given to the optimiser) by MSE on minibatches,
    AdamW without weight decay (it would pull the identity start away), cosine lr. -> (MSE before, after)."""
    assert len(pairs) > 0
    before = lmm_mse(model, pairs)
    params = list(model.lmm.parameters())
    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, steps=steps, warmup=0,
                                                                                 min_ratio=1e-2))
    rng = np.random.default_rng(seed)
    tensors = [torch.from_numpy(a) for a in (pairs.query, pairs.object_transform, pairs.ego_transform, pairs.target)]
    model.lmm.train()
    bar = (progressbar(length=steps, label="fitting the LMM") if progress
           else contextlib.nullcontext(None))
    with bar as shown:
        for _ in range(steps):
            idx = torch.from_numpy(rng.integers(0, len(pairs), size=min(batch_size, len(pairs))))
            query, obj9, ego9, target = (t[idx] for t in tensors)
            loss = ((model.move_tracks(query, obj9, ego9) - target) ** 2).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            scheduler.step()
            if shown is not None:
                shown.update(1)
    model.eval()
    return before, lmm_mse(model, pairs)


def pretrain_lmm(*, data: str | Path, init: str | Path, out: str | Path, steps: int, lr: float = 1e-3,
                 seed: int = 0, thresholds: TrackerThresholds = TrackerThresholds(),
                 progress: bool = True, decode: str = DEFAULT_DECODE) -> tuple[float, float, int]:
    """The `startrack train --pretrain-lmm` stage: checkpoint `init` -> `out` with a fitted LMM, everything
    else bit for bit unchanged. -> (MSE before, MSE after, number of pairs)."""
    scenes = [read_scene(p, check_images=False) for p in find_scenes(data)]
    if Path(out).exists():
        raise InputError(out, "--out", "exists; choose another path")
    model, cfg, digest = load_checkpoint(init)
    pairs = collect_pairs(model, scenes, thresholds, progress=progress, decode=decode)
    if len(pairs) == 0:
        raise InputError(init, "model", "the tracker kept no track over two frames, so there is nothing to fit "
                                        "the LMM to (train the model first)")
    before, after = fit_lmm(model, pairs, steps=steps, lr=lr, seed=seed, progress=progress)
    save_checkpoint(out, model, cfg, meta={"created_by": "startrack train --pretrain-lmm", "init_sha256": digest,
                                           "lmm_pairs": len(pairs), "lmm_mse_before": before, "lmm_mse_after": after,
                                           "steps": steps, "lr": lr, "data": str(data),
                                           "torch_version": str(torch.__version__)})
    return before, after, len(pairs)
