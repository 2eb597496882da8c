"""PhotocurrentODE's torch loop: host reads (device->host syncs on an accelerator) and time per call, with the
substep checks read after each block of 8 steps (``defer_checks=False``, the CPU's default) or once per call
(``defer_checks=True``, the default off the CPU); issue #18 §4. Prints a table.

Workload: foveal cones, float64, inference, 1 ms steps; "steady": a rate of 1e4 R*/s times e^N(0, 0.3²), new for
every cone and step (no step redone); "onset": darkness, then 1e6 R*/s from a third of the way (a few blocks redone
with substeps). Paths: ``exponential_integrate`` eagerly and with the ``torch.compile`` d 8-step chunk (as
``backend="eager"`` and ``"compile"``). Host reads are counted at the Python calls that read a tensor's value
(``item``, ``bool``, ``tolist``, ``nonzero``, boolean masks, ...; tests/photocurrent/test_sync_free.py), over the
whole call: the reads before the loop (the step constants, about a dozen) are included. Times: best and median of 3
calls, the two settings interleaved. On the CPU a read costs no wait, so the times show only what deferring costs
there (a selection of the block's start state per block, and the speculative blocks past a redone one); the gain
is on a GPU, where each read drains the queue.

Run: ``.venv/bin/python benchmarks/photocurrent_syncs.py`` (about two minutes, most of it compiling).
"""

import statistics
import sys
import time
import warnings
from pathlib import Path

import pytest
import torch

import retinatorch as rt
from retinatorch.photocurrent.solvers import _chunk, _step, exponential_integrate

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "photocurrent"))
from test_sync_free import HostReads

warnings.filterwarnings("ignore")
N = 2000  # cones
REPEATS = 3


def workload(kind, T):
    if kind == "steady":
        g = torch.Generator().manual_seed(0)
        return 1e4 * (0.3 * torch.randn(1, T, N, generator=g, dtype=torch.float64)).exp()
    rate = torch.zeros(1, T, N, dtype=torch.float64)
    rate[:, T // 3 :] = 1e6
    return rate


def main():
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, {N} cones, float64, inference")
    rhs = rt.PhotocurrentODE("foveal").rhs
    compiled = dict(chunk_fn=torch.compile(_chunk, dynamic=False), step_fn=torch.compile(_step, dynamic=False))
    print("| path | input | steps | host reads: checked / deferred | checked s (best / median) | deferred s |")
    print("|---|---|---|---|---|---|")
    for path, kw in (("eager", {}), ("compile", compiled)):
        for kind in ("steady", "onset"):
            for T in (250, 1000):
                rate = workload(kind, T)
                state0 = rhs.steady_state(rate[:, 0])

                def call(defer, rate=rate, state0=state0, kw=kw):
                    with torch.no_grad():
                        return exponential_integrate(rhs, state0, rate, 1e-3, time_dim=1, defer_checks=defer, **kw)

                reads, times = {}, {False: [], True: []}
                for defer in (False, True):
                    call(defer)  # warm-up (compiles the chunk for this shape)
                    with HostReads(pytest.MonkeyPatch()) as counter:
                        call(defer)
                    reads[defer] = counter.count
                for _ in range(REPEATS):
                    for defer in (False, True):
                        t = time.perf_counter()
                        call(defer)
                        times[defer].append(time.perf_counter() - t)
                cells = [f"{min(times[d]):.3f} / {statistics.median(times[d]):.3f}" for d in (False, True)]
                print(f"| {path} | {kind} | {T} | {reads[False]} / {reads[True]} | {cells[0]} | {cells[1]} |")


if __name__ == "__main__":
    main()
