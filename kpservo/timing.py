"""Wall-clock timing for the benchmarks (``scripts/bench_*.py``): the median of repeats."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable


def median_time(fn: Callable[[], object], repeats: int, warmup: int = 1) -> tuple[float, list]:
    """Call ``fn`` ``warmup`` times untimed (compilation, caches), then ``repeats`` times
    timed -> (median seconds, the timed seconds). ``fn`` must block until its work is done
    (``jax.block_until_ready`` for JAX results)."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times
