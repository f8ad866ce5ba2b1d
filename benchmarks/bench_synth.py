"""Time `startrack synth` scene writing on one core: median seconds per scene (6 cameras x F frames) and images/s.

    python benchmarks/bench_synth.py [--scenes 3] [--frames 40] [--width 800] [--height 450]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy loads
    os.environ[_var] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from runtime.scenes.synth import write_scene  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=3)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--width", type=int, default=800)
    ap.add_argument("--height", type=int, default=450)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    wall, cpu = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.scenes):
            t0, c0 = time.perf_counter(), time.process_time()
            write_scene(tmp, args.seed, i, args.frames, args.width, args.height)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    images = 6 * args.frames
    med_wall, med_cpu = statistics.median(wall), statistics.median(cpu)
    print(f"{args.scenes} scenes of 6 x {args.frames} images at {args.width}x{args.height}, one thread")
    print(f"median per scene: {med_wall:.2f} s wall, {med_cpu:.2f} s cpu")
    print(f"images/s: {images / med_wall:.1f} wall, {images / med_cpu:.1f} cpu")


if __name__ == "__main__":
    main()
