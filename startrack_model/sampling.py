"""Which clip a training sample takes. A pure function of the sample's number, so resuming needs no sampler state.

uniform: every clip once an epoch, in a seeded permutation per epoch.
cbgs: class-balanced grouping and sampling (Zhu et al. 2019, "Class-balanced grouping and sampling for point
cloud 3D object detection"), as DETR3D and MUTR3D train on nuScenes: the clips are grouped by the classes their
targets hold (a clip is in the group of every class it holds), and an epoch draws the same number of clips from
each class's group, with replacement, then shuffles them. A clip of rare classes is drawn more often; a clip
with no target is never drawn. The epoch is as long as the groups together, each class's share 1 / (classes
present)."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

SAMPLINGS = ("uniform", "cbgs")


@lru_cache(maxsize=4)
def _uniform_epoch(seed: int, epoch: int, n: int) -> np.ndarray:
    return np.random.default_rng([seed, epoch]).permutation(n)


def clip_index(step: int, *, rank: int, world: int, num_clips: int, seed: int) -> int:
    """uniform: the clip a process trains on at sample `step` (step x batch + b with --batch): a seeded
    permutation per epoch, the processes interleaved."""
    epoch, pos = divmod(step * world + rank, num_clips)
    return int(_uniform_epoch(seed, epoch, num_clips)[pos])


def class_groups(classes: list[frozenset[int]]) -> dict[int, np.ndarray]:
    """class -> the sorted indices of the clips holding it, for every class some clip holds."""
    groups: dict[int, list[int]] = {}
    for i, held in enumerate(classes):
        for c in held:
            groups.setdefault(c, []).append(i)
    return {c: np.asarray(groups[c], dtype=np.int64) for c in sorted(groups)}


class ClipSampler:
    """sampler(sample, rank=, world=) -> clip index, for sampling "uniform" or "cbgs" (classes: clip_classes of
    the dataset, needed by cbgs)."""

    def __init__(self, sampling: str, num_clips: int, seed: int, classes: list[frozenset[int]] | None = None):
        if sampling not in SAMPLINGS:
            raise ValueError(f"sampling must be one of {SAMPLINGS}, got {sampling!r}")
        self.sampling, self.num_clips, self.seed = sampling, num_clips, seed
        if sampling == "cbgs":
            assert classes is not None and len(classes) == num_clips
            self.groups = class_groups(classes)
            if not self.groups:
                raise ValueError("no clip holds a target: nothing to balance")
            total = sum(len(g) for g in self.groups.values())
            self.per_class = max(1, total // len(self.groups))
            self.epoch_length = self.per_class * len(self.groups)
        else:
            self.epoch_length = num_clips
        self._epochs: dict[int, np.ndarray] = {}

    def epoch(self, epoch: int) -> np.ndarray:
        """The clip indices of one epoch, in order (cbgs)."""
        if epoch not in self._epochs:
            rng = np.random.default_rng([self.seed, epoch])
            drawn = np.concatenate([rng.choice(g, self.per_class, replace=True) for g in self.groups.values()])
            self._epochs = {epoch: rng.permutation(drawn)}  # one epoch kept: the steps walk them in order
        return self._epochs[epoch]

    def __call__(self, sample: int, *, rank: int, world: int) -> int:
        if self.sampling == "uniform":
            return clip_index(sample, rank=rank, world=world, num_clips=self.num_clips, seed=self.seed)
        epoch, pos = divmod(sample * world + rank, self.epoch_length)
        return int(self.epoch(epoch)[pos])

    def draws(self, samples: int, *, world: int = 1) -> np.ndarray:
        """How often each clip is drawn by the first `samples` samples of every rank: [num_clips] int64."""
        counts = np.zeros(self.num_clips, np.int64)
        for s in range(samples):
            for r in range(world):
                counts[self(s, rank=r, world=world)] += 1
        return counts
