"""Long fuzzing run of the BVH parser and the JSON clip validator (the checks of tests/test_fuzz.py).

    python scripts/fuzz_long.py                # 10,000 cases, split over the strategies
    python scripts/fuzz_long.py --cases 50000  # or DMIN_FUZZ_CASES=50000
    python scripts/fuzz_long.py --seed 7

Only BVHError / ClipError may come out of a parse and each parse must finish within
tests/test_fuzz.PARSE_BOUND_S; the first failure is printed with hypothesis's shrunk example
and the script exits 1. The summary (cases, time, slowest parse) goes to stdout; docs/benchmarks.md
"## Fuzzing" records a run.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parent.parent


def _load_test_fuzz() -> Any:
    # The strategies and checks are the test suite's own (tests/ is not a package).
    spec = importlib.util.spec_from_file_location("test_fuzz", ROOT / "tests" / "test_fuzz.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


fz = _load_test_fuzz()

# (name, strategy, check, share of the cases)
PLAN: list[tuple[str, Any, Any, float]] = [
    ("bvh: real clip, token edits", fz.mutated_bvh(), fz.check_bvh, 0.35),
    ("bvh: deep nesting", fz.nested_bvh(), fz.check_bvh, 0.05),
    ("bvh: random bytes", st.binary(max_size=4000), fz.check_bvh, 0.10),
    (
        "bvh: bytes spliced into a real clip",
        st.tuples(st.binary(max_size=400), st.sampled_from(fz.REAL), st.floats(0, 1)),
        lambda t: fz.check_bvh(
            t[1].encode()[: int(len(t[1]) * t[2])] + t[0] + t[1].encode()[int(len(t[1]) * t[2]) :]
        ),
        0.10,
    ),
    ("clip: real clip, one field broken", fz.broken_clip(), fz.check_clip, 0.25),
    ("clip: generated JSON values", fz.json_values, fz.check_clip, 0.10),
    ("clip: random JSON text", st.text(max_size=300), fz.check_clip_json, 0.05),
]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=int(os.environ.get("DMIN_FUZZ_CASES", "10000")))
    ap.add_argument("--seed", type=int, default=int(os.environ.get("DMIN_FUZZ_SEED", "0")))
    args = ap.parse_args(argv)

    total, slowest, failed = 0, 0.0, False
    t_all = time.perf_counter()
    for name, strategy, check, share in PLAN:
        n = max(1, round(args.cases * share))
        count: list[float] = [0, 0.0]

        def make(check: Any, count: list) -> Any:
            def run(x: Any) -> None:
                t0 = time.perf_counter()
                check(x)
                count[0] += 1
                count[1] = max(count[1], time.perf_counter() - t0)

            return run

        runner = make(check, count)
        test = seed(args.seed)(
            settings(
                max_examples=n,
                deadline=None,  # the bound is asserted in the checks (PARSE_BOUND_S)
                database=None,
                suppress_health_check=list(HealthCheck),
            )(given(strategy)(runner))
        )
        t0 = time.perf_counter()
        try:
            test()
        except Exception as exc:
            sys.stdout.write(f"FAIL {name}: {exc!r}\n")
            failed = True
        dt = time.perf_counter() - t0
        total += int(count[0])
        slowest = max(slowest, count[1])
        sys.stdout.write(f"{name:40s} {count[0]:7d} cases {dt:7.1f} s  slowest {1000 * count[1]:7.1f} ms\n")
    dt = time.perf_counter() - t_all
    sys.stdout.write(
        f"total {total} cases in {dt:.1f} s, slowest parse {1000 * slowest:.1f} ms, "
        f"{'FAILED' if failed else 'no failure'}\n"
    )
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
