"""The exponential scheme's torch loop without host syncs in the steady case (issue #18 §4).

What a GPU user needs: while no cone needs a redone step, the loop queues its steps without waiting on the device
(reading a tensor's value on the host waits for the queue to drain). Without a GPU the syncs are counted on the
CPU at the Python calls that read a tensor's value on the host (``item``, ``bool``, ``float``, ``tolist``,
``nonzero``, a boolean mask, ...): their number must not grow with the number of steps.

References: the loop as it was before the change, written out below (:func:`_reference`: every internal step
through :func:`_checked_step`, the former ``solvers._one_step``, whose check reads the device after each step), and
currents printed by the code before the change (``GOLDEN``). Deferring the checks only changes when the flags are
read, never what is computed, so the currents must be bit-identical to the reference (same operations on the same
machine), and gradients too. On a GPU, CUDA's sync detector counts the syncs themselves (the ``gpu`` test).
"""

import warnings

import pytest
import torch

import retinatorch as rt
from retinatorch.photocurrent import solvers
from retinatorch.photocurrent.biophys import _int_pow
from retinatorch.photocurrent.solvers import _advance, _chunk, _constants, _step, exponential_integrate

RHS = rt.PhotocurrentODE("foveal").rhs


class HostReads:
    """Counts the calls that read a tensor's value on the host (a device->host sync on an accelerator)."""

    METHODS = ("item", "tolist", "numpy", "cpu", "nonzero", "__bool__", "__float__", "__int__", "__index__")
    FUNCTIONS = ("nonzero", "argwhere", "equal", "allclose", "is_nonzero", "masked_select", "unique")

    def __init__(self, monkeypatch):
        self.count, self.mp = 0, monkeypatch

    def _counting(self, fn):
        def wrapped(*args, **kw):
            self.count += 1
            return fn(*args, **kw)

        return wrapped

    def __enter__(self):
        for name in self.METHODS:
            self.mp.setattr(torch.Tensor, name, self._counting(getattr(torch.Tensor, name)))
        for name in self.FUNCTIONS:
            self.mp.setattr(torch, name, self._counting(getattr(torch, name)))
        getitem = torch.Tensor.__getitem__

        def masked(t, index):  # indexing by a boolean mask finds its True entries on the host
            parts = index if isinstance(index, tuple) else (index,)
            if any(isinstance(p, torch.Tensor) and p.dtype == torch.bool for p in parts):
                self.count += 1
            return getitem(t, index)

        self.mp.setattr(torch.Tensor, "__getitem__", masked)
        return self

    def __exit__(self, *exc):
        self.mp.undo()


def _noise(T, n=6, dtype=torch.float64, seed=0):
    # rates that vary every step but never change a cone's PDE activity by 10% within 1 ms (no redo)
    g = torch.Generator().manual_seed(seed)
    return (1e3 * (1 + 0.5 * torch.rand(2, T, n, generator=g, dtype=torch.float64))).to(dtype)


def _onsets(T=60, n=6, dtype=torch.float64, at=10):
    # steps from darkness at `at`: to 1e6 R*/s (redone: PDE rises > 10% per 1 ms step), 1e5 (redone), 1e3 (not)
    rate = torch.zeros(2, T, n, dtype=dtype)
    rate[:, at:, 0::3], rate[:, at:, 1::3], rate[:, at:, 2::3] = 1e6, 1e5, 1e3
    rate[1, :, :] *= 0.5
    return rate


def _integrate(rate, dt_s=1e-3, rhs=RHS, path="eager", **kw):
    chunk = dict(chunk_fn=_chunk) if path == "chunk" else {}
    state0 = rhs.steady_state(rate[:, 0].detach()).to(rate.dtype)
    return exponential_integrate(rhs, state0, rate, dt_s, time_dim=1, max_step_s=1e-3, **chunk, **kw)


def _checked_step(start, x, consts, rhs, like, h, max_pde_change):
    """One internal step as before the change: the step, then each substep count's cones found on the host."""
    h_exp, n_exp = float(rhs.h), float(rhs.n)
    *state, change = _step(*start, x, consts[1], h_exp, n_exp)
    if max_pde_change is None:
        return tuple(state)
    over = change > max_pde_change
    if not bool(over.any()):
        return tuple(state)
    m = torch.where(over, torch.ceil(change / max_pde_change).clamp(max=16), 1.0)
    for count in sorted({int(v) for v in m[over].tolist()}):
        if count <= 1:
            continue
        idx = torch.nonzero(m == count).flatten()
        if count not in consts:
            consts[count] = _constants(rhs, like, h / count)
        sub = tuple(v.index_select(0, idx) for v in start)
        xi = x.index_select(0, idx)
        for _ in range(count):
            sub = _advance(*sub, xi, consts[count], h_exp, n_exp)
        state = [v.index_copy(0, idx, w) for v, w in zip(state, sub)]
    return tuple(state)


def _reference(rate, dt_s=1e-3, rhs=RHS, max_pde_change=0.1):
    """The loop before the change: every internal step checked on the host as it ends, a row per input step."""
    state0 = rhs.steady_state(rate[:, 0].detach()).to(rate.dtype)
    b, T, n = rate.shape
    n_int = solvers.internal_steps(dt_s, 1e-3)
    h = dt_s / n_int
    consts = {1: _constants(rhs, state0, h)}
    k_pa, inv_cd = (consts[1][solvers._CONSTANTS.index(x)].to(rate.dtype) for x in ("k", "inv_cd"))
    r, pde, ca, cs, g = (v.reshape(-1) for v in state0.unbind(-1))
    u = _int_pow(g.clamp(min=0), float(rhs.h)) / (1 + cs * inv_cd)
    state, rows = (r, pde, ca, cs, g, u), [-k_pa * u]
    rate_t = rate.transpose(0, 1).reshape(T, -1)
    for j in range((T - 1) * n_int):
        state = _checked_step(state, rate_t[j // n_int], consts, rhs, state0, h, max_pde_change)
        if (j + 1) % n_int == 0:
            rows.append(-k_pa * state[5])
    return torch.stack(rows).reshape(T, b, n).transpose(0, 1)


def _reads(monkeypatch, T, **kw):
    with torch.no_grad(), HostReads(monkeypatch) as reads:
        _integrate(_noise(T), **kw)
    return reads.count


@pytest.mark.parametrize("path", ["eager", "chunk"])
@pytest.mark.parametrize("dt_s", [1e-3, 5e-3])  # 1 and 5 internal steps per input step
@pytest.mark.parametrize("max_pde_change", [0.1, None])
def test_steady_loop_reads_the_device_a_fixed_number_of_times(monkeypatch, path, dt_s, max_pde_change):
    # deferred: the same number of reads at T = 100 and T = 400 (those outside the loop, plus one for the flags);
    # checked per block (the CPU's default) the count grows with T, which shows the counter sees the loop's reads
    kw = dict(path=path, dt_s=dt_s, max_pde_change=max_pde_change)
    deferred = [_reads(monkeypatch, T, defer_checks=True, **kw) for T in (100, 400)]
    assert deferred[0] == deferred[1], deferred
    if max_pde_change is not None:
        checked = [_reads(monkeypatch, T, defer_checks=False, **kw) for T in (100, 400)]
        assert checked[1] > checked[0] > deferred[0], (checked, deferred)


def test_steady_loop_with_gradients_reads_the_device_a_fixed_number_of_times(monkeypatch):
    counts = []
    for T in (100, 400):
        rate = _noise(T).requires_grad_(True)
        with HostReads(monkeypatch) as reads:
            out = _integrate(rate, path="chunk", defer_checks=True)
        counts.append(reads.count)
        assert out.requires_grad
    assert counts[0] == counts[1], counts


def test_the_layer_defers_off_the_cpu_only(monkeypatch):
    # the default (defer_checks=None) follows the device: on the CPU a read costs no wait, so each block is
    # checked as it ends (no speculative work past a flagged block); elsewhere the checks wait to the end
    seen = []
    real = solvers._Loop.run

    def run(self, state, defer):
        seen.append(defer)
        return real(self, state, defer)

    monkeypatch.setattr(solvers._Loop, "run", run)
    with torch.no_grad():
        rt.PhotocurrentODE("foveal", backend="eager")(_noise(20), dt_s=1e-3)
    assert seen == [False]


@pytest.mark.parametrize("path", ["eager", "chunk"])
@pytest.mark.parametrize("defer", [False, True])
@pytest.mark.parametrize(
    "dt_s,T,dtype,max_pde_change",
    [
        (1e-3, 60, torch.float64, 0.1),  # a tail of 3 steps after 7 blocks of 8
        (5e-3, 14, torch.float64, 0.1),  # chunks that cross input steps
        (1 / 30, 5, torch.float64, 0.1),  # 34 internal steps per input step
        (1e-3, 60, torch.float32, 0.1),
        (1e-3, 60, torch.float64, None),
    ],
)
def test_bit_identical_to_the_checked_loop(path, defer, dt_s, T, dtype, max_pde_change):
    # the onsets are redone (as _checked_step redoes them); the same operations on the same machine,
    # so the currents are equal to the bit, whether the flags are read after each block or at the end
    for rate in (_noise(T, dtype=dtype), _onsets(T, dtype=dtype, at=T // 3)):
        with torch.no_grad():
            ours = _integrate(rate, dt_s, path=path, defer_checks=defer, max_pde_change=max_pde_change)
        torch.testing.assert_close(ours, _reference(rate, dt_s, max_pde_change=max_pde_change), rtol=0, atol=0)


@pytest.mark.parametrize("path", ["eager", "chunk"])
@pytest.mark.parametrize("defer", [False, True])
def test_gradients_identical_to_the_checked_loop(path, defer):
    # with autograd the discarded speculative blocks must leave no trace: the same currents, and the same gradients
    # for the rates and a learned gain (1e-12 relative: the same operations, summed by autograd in an order that
    # may differ between the two graphs' shapes; measured: equal to the bit)
    rhs = rt.PhotocurrentODE("foveal", learnable=("gain",)).rhs
    base = _onsets(30, n=4, at=9)
    grads = []
    for fn in (
        lambda x: _integrate(x, rhs=rhs, path=path, defer_checks=defer),
        lambda x: _reference(x, rhs=rhs),
    ):
        rhs.gain.grad = None
        x = base.clone().requires_grad_(True)
        out = fn(x)
        weight = torch.linspace(0.5, 1.5, out.numel(), dtype=out.dtype).reshape(out.shape)
        (out * weight).sum().backward()
        grads.append((out.detach(), x.grad, rhs.gain.grad.clone()))
    torch.testing.assert_close(grads[0][0], grads[1][0], rtol=0, atol=0)
    torch.testing.assert_close(grads[0][1], grads[1][1], rtol=1e-12, atol=1e-300)
    torch.testing.assert_close(grads[0][2], grads[1][2], rtol=1e-12, atol=0)


#: Currents (pA) of a step from darkness at 10 ms (foveal, float64, 1 ms steps) printed by the code before the
#: change (retinatorch 256fbcb, eager path); rows: t = 9, 10, 11, 12, 15, 59 ms; columns: 1e6, 1e5, 1e3 R*/s.
GOLDEN = [
    [-86.15124999999995, -86.15124999999995, -86.15124999999995],
    [-86.15124999999995, -86.15124999999995, -86.15124999999995],
    [-85.64504676779649, -86.10079276287408, -86.15074528077248],
    [-82.24036113263271, -85.75327647999306, -86.14726109871624],
    [-43.24634739423631, -80.40349839793166, -86.0918065057603],
    [-4.5952003573599834e-05, -0.030496381159589192, -65.93769581125756],
]


@pytest.mark.parametrize("path", ["eager", "chunk"])
@pytest.mark.parametrize("defer", [False, True])
def test_onset_redone_as_before(monkeypatch, path, defer):
    # the onset steps are still redone (with substeps: _one_step builds the constants of h/m for m > 1), and the
    # currents are those of the code before the change (1e-9 pA: the float64 round-off of 60 steps on another
    # machine's exp; on this one they agree to the bit)
    redone, counts = [], []
    real_one_step, real_constants = solvers._one_step, solvers._constants

    def one_step(*args):
        redone.append(1)
        return real_one_step(*args)

    def constants(rhs, like, h):
        counts.append(round(1e-3 / h) if isinstance(h, float) else 1)
        return real_constants(rhs, like, h)

    monkeypatch.setattr(solvers, "_one_step", one_step)
    monkeypatch.setattr(solvers, "_constants", constants)
    rate = torch.zeros(1, 60, 3, dtype=torch.float64)
    rate[:, 10:, 0], rate[:, 10:, 1], rate[:, 10:, 2] = 1e6, 1e5, 1e3
    with torch.no_grad():
        out = _integrate(rate, path=path, defer_checks=defer)
    assert len(redone) >= 8 and max(counts) > 1, (len(redone), counts)  # blocks of 8 steps redone, with substeps
    expected = torch.tensor(GOLDEN, dtype=torch.float64)
    torch.testing.assert_close(out[0, [9, 10, 11, 12, 15, 59]], expected, rtol=0, atol=1e-9)


def test_deferred_onset_reads_fewer_times(monkeypatch):
    # one onset in 400 steps (3 of the 50 blocks redone): deferred, the rounds after a redone block restart at one
    # block and double, so the reads are those of the redone steps (one per step) plus about log2(50 blocks);
    # checked, one per block (measured: 117 against 158)
    rate = _onsets(400, n=6, at=100)
    counts = {}
    for defer in (False, True):
        with torch.no_grad(), HostReads(monkeypatch) as reads:
            out = _integrate(rate, path="chunk", defer_checks=defer)
        counts[defer] = (reads.count, out)
    torch.testing.assert_close(counts[True][1], counts[False][1], rtol=0, atol=0)
    assert counts[True][0] + 30 < counts[False][0], {k: v[0] for k, v in counts.items()}


@pytest.mark.slow
def test_compiled_chunks_deferred_equal_checked():
    # torch.compile d chunks: deferring changes when the flags are read, not the steps (equal to the bit); and the
    # compiled path equals the eager reference to round-off (1e-10 pA: fused arithmetic, as in test_backends.py)
    # one batch of 4 cones in float64 over 30 steps, as test_backends.py's compile test: the same compiled graphs
    chunk_fn, step_fn = torch.compile(_chunk, dynamic=False), torch.compile(_step, dynamic=False)
    rate = _onsets(30, n=4, at=9)[:1]
    with torch.no_grad():
        outs = [_integrate(rate, chunk_fn=chunk_fn, step_fn=step_fn, defer_checks=defer) for defer in (False, True)]
    torch.testing.assert_close(outs[1], outs[0], rtol=0, atol=0)
    torch.testing.assert_close(outs[1], _reference(rate), rtol=1e-10, atol=1e-10)


@pytest.mark.gpu
@pytest.mark.parametrize("backend", ["eager", "compile"])
def test_no_device_sync_in_the_steady_loop_on_a_gpu(backend):
    # CUDA's own detector (sync debug mode "warn": one warning per synchronising call) on the layer, whose default
    # off the CPU defers the checks: the number of syncs per call does not grow with the number of steps
    if not torch.cuda.is_available():
        pytest.skip("needs a CUDA GPU (none present)")
    ode = rt.PhotocurrentODE("foveal", backend=backend).to("cuda")
    counts = []
    for T in (100, 400):
        rate = _noise(T).to("cuda")
        with torch.no_grad():
            ode(rate, dt_s=1e-3)  # warm-up (compiles the chunk)
            torch.cuda.synchronize()
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                torch.cuda.set_sync_debug_mode("warn")
                try:
                    ode(rate, dt_s=1e-3)
                finally:
                    torch.cuda.set_sync_debug_mode("default")
        counts.append(sum("synchroniz" in str(w.message) for w in caught))
    assert ode.backend_in_use == backend
    assert counts[0] == counts[1], counts
