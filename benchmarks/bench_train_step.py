"""Seconds per training step on 3-frame clips (not a test): unfrozen live, frozen-backbone live, and frozen from the
feature cache (startrack_model.feature_cache), on the same clips of a checkpoint. The cache is filled by one pass
over the clips before its steps are timed, as a later epoch or a later run of the ablation finds it. Medians.
--precision both also times every row in float32 and in bfloat16 autocast (startrack train's default is the
machine's native choice, startrack_model.train.native_bf16).

    python benchmarks/bench_train_step.py --ckpt artifacts/tiny.pt --data SCENES [--steps 10] [--threads 2]
        [--precision auto|bf16|fp32|both] [--clip-len 3]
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
from startrack_model.train import ClipLoss, native_bf16, set_frozen, set_train_mode  # noqa: E402


def time_steps(ckpt: str, dataset: ClipDataset, clips: list[int], freeze: tuple, cache_dir: Path | None,
               bf16: bool) -> list:
    model, _, _ = load_checkpoint(ckpt)
    params = set_frozen(model, freeze)
    set_train_mode(model, freeze)
    cache = None
    if cache_dir is not None:
        cache = FeatureCache(cache_dir, model, dataset.frame_keys, decode=dataset.decode, autocast=bf16)
        dataset.skip_images = cache.has
    opt = torch.optim.AdamW(params, lr=1e-5)
    loss_fn = ClipLoss(model, matcher=HungarianMatcher(), weights=LossWeights(), p_drop=0.1, p_fp=0.3, bf16=bf16,
                       feature_cache=cache)
    if cache is not None:  # fill: the first epoch's cost, not timed
        for i in clips:
            with torch.no_grad():
                loss_fn([dataset[i]], np.random.default_rng(0))
    rng = np.random.default_rng(0)
    seconds = []
    for i in clips:
        start = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss, _ = loss_fn([dataset[i]], rng)  # the clip's images are read inside the timed step, as in training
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
    p.add_argument("--precision", choices=("auto", "bf16", "fp32", "both"), default="auto")
    p.add_argument("--clip-len", type=int, default=3)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    native, why = native_bf16(torch.device("cpu"))
    modes = {"auto": [native], "bf16": [True], "fp32": [False], "both": [False, True]}[args.precision]
    _, cfg, _ = load_checkpoint(args.ckpt)
    dataset = ClipDataset(load_training_scenes(args.data), cfg, args.clip_len)
    clips = np.random.default_rng(0).choice(len(dataset), size=args.steps + 1, replace=False).tolist()
    rows = {}
    for bf16 in modes:
        kind = "bf16" if bf16 else "fp32"
        with tempfile.TemporaryDirectory(prefix="startrack-cache-") as tmp:
            rows[f"{kind} unfrozen, live"] = time_steps(args.ckpt, dataset, clips, (), None, bf16)
            rows[f"{kind} backbone frozen, live"] = time_steps(args.ckpt, dataset, clips, ("backbone",), None, bf16)
            rows[f"{kind} backbone frozen, cached"] = time_steps(args.ckpt, dataset, clips, ("backbone",),
                                                                 Path(tmp) / "c", bf16)
    first = "bf16" if modes[0] else "fp32"
    base = statistics.median(rows[f"{first} unfrozen, live"])
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, cpu {torch.backends.cpu.get_cpu_capability()}"
          f" (native bf16: {'yes' if native else 'no'}, {why}), {args.steps} timed {args.clip_len}-frame clips each, "
          "medians")
    for name, s in rows.items():
        m = statistics.median(s)
        print(f"{name:<31} {m:7.3f} s a clip   {first} unfrozen/this {base / m:5.2f}x")


if __name__ == "__main__":
    main()
