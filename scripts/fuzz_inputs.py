"""Run the input fuzz of tests/runtime/test_fuzz_inputs.py for many examples (the test runs a fixed, small,
derandomised number): scene.json, annotations.json and results files, each mutated and read; every outcome
must be success or a one-line InputError naming the file and the field.

    python scripts/fuzz_inputs.py --examples 3000 --seed 1

Prints how many examples each target ran and how they ended (accepted, or refused by which field); a
counterexample stops the run with hypothesis's minimal failing example and exit code 1."""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "runtime"))
import test_fuzz_inputs as fuzz  # noqa: E402

TARGETS = ("scene.json", "annotations.json", "results")


def run_target(target: str, base: dict, examples: int, seed_value: int) -> None:
    @settings(max_examples=examples, deadline=None, database=None, derandomize=False,
              suppress_health_check=list(HealthCheck))
    @seed(seed_value)
    @given(data=st.data())
    def prop(data):
        if target == "results":
            fuzz.run_results_case(base, base["work"] / "results.json", data)
        else:
            fuzz.run_scene_case(base, target, base["root"], base["work"], data)

    prop()


def _field_class(field: str) -> str:
    """frames[1].images.CAM_BACK -> frames[i].images.*; results.tok0[0].size -> results.*[j].size."""
    field = re.sub(r"\[\d+\]", "[i]", field)
    field = re.sub(r"^(frames|results)\.[^.\[]*", r"\1.*", field)
    return re.sub(r"^(cameras|frames\[i\]\.images)\.[^.]*", r"\1.*", field)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=3000, help="examples per target")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--targets", nargs="+", choices=TARGETS, default=list(TARGETS))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="startrack-fuzz-") as tmp:
        base = fuzz.make_base(Path(tmp))
        for target in args.targets:
            start = time.perf_counter()
            try:
                run_target(target, base, args.examples, args.seed)
            finally:
                outcomes = Counter()
                for (t, outcome), n in fuzz.OUTCOMES.items():
                    if t == target:
                        outcomes["accepted" if outcome == "ok" else f"refused at {_field_class(outcome)}"] += n
                total = sum(outcomes.values())
                print(f"{target}: {total} examples in {time.perf_counter() - start:.0f} s, "
                      f"{outcomes['accepted']} accepted, {total - outcomes['accepted']} refused in one line")
                for outcome, n in outcomes.most_common(12):
                    print(f"  {n:6d}  {outcome}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
