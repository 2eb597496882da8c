"""Shared timing helper for the benchmark scripts (best of a few runs after one warm-up)."""

import time


def best_time(fn, repeats=3):
    """Best wall time of ``repeats`` calls of ``fn`` after one warm-up call, in seconds."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best
