"""Seconds per training step on 3-frame clips (not a test): unfrozen live, frozen-backbone live, and frozen from the
feature cache (startrack_model.feature_cache), on the same clips of a checkpoint. The cache is filled by one pass
over the clips before its steps are timed, as a later epoch or a later run of the ablation finds it. Medians.

    python benchmarks/bench_train_step.py --ckpt artifacts/tiny.pt --data SCENES [--steps 10] [--threads 2]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from startrack_model.checkpoint import load_checkpoint  # noqa: E402
from startrack_model.clip_dataset import ClipDataset, load_training_scenes  # noqa: E402
from startrack_model.feature_cache import FeatureCache  # noqa: E402
from startrack_model.losses import LossWeights  # noqa: E402
from startrack_model.matcher import HungarianMatcher  # noqa: E402
from startrack_model.train import ClipLoss, set_frozen, set_train_mode  # noqa: E402


def time_steps(ckpt: str, dataset: ClipDataset, clips: list[int], freeze: tuple, cache_dir: Path | None) -> list:
    model, _, _ = load_checkpoint(ckpt)
    params = set_frozen(model, freeze)
    set_train_mode(model, freeze)
    cache = None
    if cache_dir is not None:
        cache = FeatureCache(cache_dir, model, dataset.frame_keys)
        dataset.skip_images = cache.has
    opt = torch.optim.AdamW(params, lr=1e-5)
    loss_fn = ClipLoss(model, matcher=HungarianMatcher(), weights=LossWeights(), p_drop=0.1, p_fp=0.3, bf16=True,
                       feature_cache=cache)
    if cache is not None:  # fill: the first epoch's cost, not timed
        for i in clips:
            with torch.no_grad():
                loss_fn(dataset[i], np.random.default_rng(0))
    rng = np.random.default_rng(0)
    seconds = []
    for i in clips:
        start = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss, _ = loss_fn(dataset[i], rng)  # the clip's images are read inside the timed step, as in training
        loss.backward()
        opt.step()
        seconds.append(time.perf_counter() - start)
    dataset.skip_images = None
    return seconds[1:]  # the first step warms up allocators


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--threads", type=int, default=None)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    _, cfg, _ = load_checkpoint(args.ckpt)
    dataset = ClipDataset(load_training_scenes(args.data), cfg, 3)
    clips = np.random.default_rng(0).choice(len(dataset), size=args.steps + 1, replace=False).tolist()
    with tempfile.TemporaryDirectory(prefix="startrack-cache-") as tmp:
        rows = {"unfrozen, live": time_steps(args.ckpt, dataset, clips, (), None),
                "backbone frozen, live": time_steps(args.ckpt, dataset, clips, ("backbone",), None),
                "backbone frozen, cached": time_steps(args.ckpt, dataset, clips, ("backbone",), Path(tmp) / "c")}
    base = statistics.median(rows["unfrozen, live"])
    frozen = statistics.median(rows["backbone frozen, live"])
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {args.steps} timed 3-frame clips each, "
          "medians")
    for name, s in rows.items():
        m = statistics.median(s)
        print(f"{name:<26} {m:7.3f} s a clip   unfrozen/this {base / m:5.2f}x   frozen live/this {frozen / m:5.2f}x")


if __name__ == "__main__":
    main()
