"""The C++ kernel of the exponential scheme (PhotocurrentODE(backend="native"), and "auto" for CPU inference).

References: the torch implementation of the same scheme (eager), which the other tests hold to LSODA, and
LSODA itself (tests/photocurrent/reference.py) where the kernel decides substeps per cone.
"""

import ctypes
import os
import stat
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

import retinatorch as rt
from retinatorch.photocurrent import FOVEAL, native
from retinatorch.photocurrent.native import ExponentialKernel, StepConstants, load_exponential_kernel
from retinatorch.photocurrent.solvers import _CONSTANTS, _chunk, _step, _step_constants, exponential_integrate

from .conftest import NO_COMPILER, has_compiler
from .reference import reference_current

DARK = -0.02 * 20.5**3 / 2

pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")  # a failed build must not pass silently


@pytest.fixture(scope="module")
def native_ode():
    if not has_compiler():
        pytest.skip(NO_COMPILER)
    ode = rt.PhotocurrentODE(params="foveal", backend="native")
    with torch.no_grad():
        ode(torch.ones(1, 2, 1), dt_s=1e-3)  # built lazily, on the first call it serves
    assert ode.backend_in_use == "native" and isinstance(ode._native, ExponentialKernel), (
        "the kernel must build where a compiler is found"
    )
    return ode


def _eager(**kw):
    return rt.PhotocurrentODE(params="foveal", backend="eager", **kw)


def _dim_varying(dtype, T=200, n=300, seed=0):
    # rates that never trigger the substep check (relative PDE change per step < 10%): both paths take the
    # same plain steps, so any difference is the kernel's arithmetic (its polynomial exp, FMA contraction)
    g = torch.Generator().manual_seed(seed)
    base = torch.logspace(0, 5, n, dtype=torch.float64)
    wobble = 1 + 0.02 * torch.randn(1, T, n, generator=g, dtype=torch.float64).cumsum(1).clamp(-20, 20)
    return (base * wobble.clamp(min=0.1)).to(dtype)


class TestAgainstTorchPath:
    @pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-9), (torch.float32, 5e-3)])
    def test_plain_steps(self, native_ode, dtype, atol):
        # atol: float64 agrees to ~4e-13 pA (measured), so 1e-9 pA leaves room for other compilers; float32
        # differs by its own rounding (measured 4e-4 pA = 5e-6 of the dark current over 200 steps)
        rate = _dim_varying(dtype)
        with torch.no_grad():
            ours = native_ode(rate, dt_s=1e-3)
        eager = _eager()(rate, dt_s=1e-3)
        assert ours.dtype == dtype
        torch.testing.assert_close(ours, eager, rtol=0, atol=atol)

    @pytest.mark.parametrize("level", [1e2, 1e4, 1e6, 1e7, 1e8])
    def test_onsets_redone_like_the_torch_path(self, native_ode, level):
        # identical cones: the torch path's one substep count for all cones is each cone's own count, so the
        # redone onset steps must agree to round-off (float64)
        rate = torch.zeros(2, 120, 40, dtype=torch.float64)
        rate[:, 30:] = level
        rate[:, 80:] = level / 50
        with torch.no_grad():
            ours = native_ode(rate, dt_s=1e-3, initial="dark")
        eager = _eager()(rate, dt_s=1e-3, initial="dark")
        torch.testing.assert_close(ours, eager, rtol=0, atol=1e-9)

    def test_without_the_substep_check(self):
        # max_pde_change=None: one plain step per input step in both paths, onsets included (tolerance as
        # test_plain_steps: the kernel's arithmetic alone)
        rate = torch.zeros(1, 80, 30, dtype=torch.float64)
        rate[:, 20:] = torch.logspace(2, 8, 30, dtype=torch.float64)
        fixed = rt.PhotocurrentODE(params="foveal", backend="native", max_pde_change=None)
        with torch.no_grad():
            ours = fixed(rate, dt_s=1e-3, initial="dark")
        eager = _eager(max_pde_change=None)(rate, dt_s=1e-3, initial="dark")
        torch.testing.assert_close(ours, eager, rtol=0, atol=1e-9)

    @pytest.mark.parametrize("dt", [2e-6, 1e-5, 1e-3])
    def test_small_step_integrals(self, native_ode, dt):
        # the kernel leaves out the torch path's small-z branch ((1 - e^{-z})/z as 1 - z/2 below z = ∫P dt =
        # 1e-4) in blocks where z provably stays above 2e-4: at dt = 2e-6 it is kept (z ~ 6e-5 in darkness),
        # at 1e-5 and 1e-3 left out; and a block with a cone started at a PDE activity far below its dark
        # value keeps it at any step. All agree with eager (tolerance as test_plain_steps).
        rate = torch.logspace(0, 7, 400, dtype=torch.float64).reshape(1, 1, -1).expand(1, 50, -1).contiguous()
        rate[:, 25:] *= 1.05
        state = native_ode.steady_state(rate[:, 0])[0].clone()
        state[0, 300:, 1] = 1e-3  # the last 100 cones (all in the second block)
        eager = _eager()
        for initial in ("steady", state):
            with torch.no_grad():
                ours = native_ode(rate, dt_s=dt, initial=initial)
            torch.testing.assert_close(ours, eager(rate, dt_s=dt, initial=initial), rtol=0, atol=1e-9)

    def test_portable_build(self, native_ode, monkeypatch, tmp_path):
        # where torch reports no AVX2 the kernel is built without -mavx2/-mfma: the portable exp (the degree-11
        # polynomial, not the AVX2 table-and-gather one) and no FMA. Plain steps against eager, onsets (the
        # per-cone redo, which eager does not share on mixed cones) against the AVX2 build; tolerances as
        # test_plain_steps (arithmetic alone)
        monkeypatch.setenv("RETINATORCH_CACHE_DIR", str(tmp_path))
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "DEFAULT")
        kernel = load_exponential_kernel(3, 4)
        assert isinstance(kernel, ExponentialKernel) and str(kernel.path).startswith(str(tmp_path))
        ode = _eager()
        for dtype, atol in ((torch.float64, 1e-9), (torch.float32, 5e-3)):
            rate = _dim_varying(dtype)
            onsets = rate.clone()
            onsets[:, 100:] *= 100
            with torch.no_grad():
                for x, ref in ((rate, ode(rate, dt_s=1e-3)), (onsets, native_ode(onsets, dt_s=1e-3))):
                    ours = exponential_integrate(
                        ode.rhs, ode.rhs.steady_state(x[:, 0]), x, 1e-3, time_dim=1, native=kernel
                    )
                    torch.testing.assert_close(ours, ref, rtol=0, atol=atol)

    def test_compiled_chunk_path_agrees(self, native_ode):
        # the torch.compile path (no kernel) and the kernel, on mixed cones with onsets: both within the
        # scheme's accuracy of each other (they redo onset steps differently: 0.5% of the dark current)
        ode = _eager()
        rate = torch.zeros(1, 48, 64, dtype=torch.float64)
        rate[:, 12:, ::2] = 1e6
        rate[:, 20:, 1::2] = 1e3
        state0 = ode.rhs.steady_state(rate[:, 0])
        kernel = load_exponential_kernel(3, 4)
        with torch.no_grad():
            a = exponential_integrate(ode.rhs, state0, rate, 1e-3, time_dim=1, native=kernel)
            b = exponential_integrate(
                ode.rhs,
                state0,
                rate,
                1e-3,
                time_dim=1,
                chunk_fn=torch.compile(_chunk, dynamic=False),
                step_fn=torch.compile(_step, dynamic=False),
            )
        assert float((a - b).abs().max()) < 0.005 * abs(DARK)

    def test_gradients_take_the_torch_path(self, native_ode):
        # explicit native refuses a call that needs gradients (the kernel has no autograd); "auto" runs it
        # eagerly, with eager's gradients
        rate = torch.full((1, 30, 4), 1e3, dtype=torch.float64)
        rate[:, 10:] = 1e5
        with pytest.raises(ValueError, match="this call needs gradients: use backend='compile' or 'eager'"):
            native_ode(rate.clone().requires_grad_(True), dt_s=1e-3)
        auto = rt.PhotocurrentODE(params="foveal")
        x = rate.clone().requires_grad_(True)
        out = auto(x, dt_s=1e-3)
        out.sum().backward()
        assert auto.backend_in_use == "eager"
        assert out.requires_grad and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
        x2 = rate.clone().requires_grad_(True)
        ref = _eager()(x2, dt_s=1e-3)
        ref.sum().backward()
        torch.testing.assert_close(x.grad, x2.grad, rtol=1e-8, atol=1e-12)


@pytest.fixture(scope="module")
def mixed_cones():
    """Four cones with different histories and their LSODA references (computed once for both dtypes)."""
    T, dt = 100, 1e-3
    traces = np.zeros((4, T))
    traces[0, 30:] = 1e7
    traces[1, 30:35] = 1e6
    traces[2, :] = 1e2
    traces[2, 60:] = 1e5
    traces[3, :] = 1e4
    traces[3, 40:] = 0.0
    return traces, [reference_current(FOVEAL, tr, dt) for tr in traces], dt


class TestAgainstReference:
    @pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
    def test_steps_and_flashes_per_cone(self, native_ode, mixed_cones, dtype):
        # cones with different histories in one call (each decides its own onset substeps): each within
        # 0.5% of the dark current of LSODA at rtol 1e-10 (the goal), as the torch path is
        traces, refs, dt = mixed_cones
        rate = torch.tensor(traces.T[None], dtype=dtype)
        with torch.no_grad():
            ours = native_ode(rate, dt_s=dt)[0].double().numpy()
        for i, ref in enumerate(refs):
            assert np.abs(ours[:, i] - ref).max() < 0.005 * abs(DARK), i


class TestNumerics:
    def test_cone_independent_of_the_others(self, native_ode):
        # a dim cone next to bright onsets gives what it gives alone (the torch path redoes every cone's
        # step with the largest substep count, so only the kernel has this property); rtol: the cone may
        # sit in a vector lane or in the scalar remainder, whose FMA contraction may differ by an ulp
        rate = torch.full((1, 100, 37), 50.0, dtype=torch.float64)
        rate[:, 20:, 1:] = torch.logspace(3, 8, 36, dtype=torch.float64)
        with torch.no_grad():
            together = native_ode(rate, dt_s=1e-3)
            alone = native_ode(rate[:, :, :1].contiguous(), dt_s=1e-3)
        torch.testing.assert_close(together[:, :, :1], alone, rtol=1e-14, atol=1e-12)

    def test_thread_split(self, native_ode):
        # the split of the cones over threads does not change any cone's result
        kernel = native_ode._native
        n, T = 9000, 20
        g = torch.Generator().manual_seed(1)
        rate_t = (10 ** (8 * torch.rand(T, n, generator=g, dtype=torch.float64))).contiguous()
        rhs = native_ode.rhs
        s0 = rhs.steady_state(rate_t[0])
        u0 = s0[..., 4] ** 3 / (1 + s0[..., 3])
        constants = _step_constants(rhs, [1e-3 / m for m in range(1, 17)], learned=False)
        outs = []
        for threads in (1, 2, 3):
            state = torch.cat([s0.T, u0[None]]).contiguous()
            out = torch.zeros(T, n, dtype=torch.float64)
            assert kernel.integrate(state, rate_t, out, constants, 0.1, threads=threads) == 0
            outs.append(out)
        assert torch.equal(outs[0], outs[1]) and torch.equal(outs[0], outs[2])
        assert torch.isfinite(outs[0][1:]).all()

    def test_batched_equals_per_sample(self, native_ode):
        rate = _dim_varying(torch.float64, T=60, n=50).expand(3, 60, 50).clone()
        rate[1] *= 30
        rate[2, 20:] = 1e7
        with torch.no_grad():
            batched = native_ode(rate, dt_s=1e-3)
            singles = torch.cat([native_ode(rate[i : i + 1], dt_s=1e-3) for i in range(3)])
        torch.testing.assert_close(batched, singles, rtol=1e-14, atol=1e-12)

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_extremes_finite(self, native_ode, dtype):
        # darkness to 1e12 R*/s (far past the cone's saturation), steps both ways, a dt from 10 µs to 50 ms
        levels = torch.tensor([0.0, 1.0, 1e4, 1e8, 1e10, 1e12], dtype=dtype)
        rate = levels.repeat(1, 40, 1)
        rate[:, 20:] = levels.flip(0)
        for dt in (1e-5, 1e-3, 5e-2):
            with torch.no_grad():
                out = native_ode(rate, dt_s=dt, initial="dark")
            assert torch.isfinite(out).all(), dt
            assert float(out.max()) <= 0 and float(out.min()) >= DARK * 1.5  # currents stay physical

    def test_dark_and_steady_fixed_points(self, native_ode):
        # the kernel keeps fixed points (the scheme does exactly): 1 s at constant input stays put
        for level in (0.0, 1e2, 1e5):
            rate = torch.full((1, 1000, 3), level, dtype=torch.float64)
            with torch.no_grad():
                out = native_ode(rate, dt_s=1e-3)
            _, i_ss = native_ode.steady_state(torch.tensor(level, dtype=torch.float64))
            assert float((out - i_ss).abs().max()) < 1e-9 * abs(DARK), level


class TestBadInput:
    @pytest.mark.parametrize("where", [0, 7, -1])
    @pytest.mark.parametrize("value,match", [(-1.0, ">= 0"), (float("nan"), "finite"), (float("inf"), "finite")])
    def test_rate_checked_by_the_kernel(self, native_ode, where, value, match):
        # first step (checked up front: it sets the initial state), a middle step (checked in the kernel's
        # loop) and the last step (not read by the integration, checked apart): same errors as eager mode
        rate = torch.ones(1, 12, 5000)
        rate[0, where, 4321] = value
        with pytest.raises(ValueError, match=match):
            native_ode(rate, dt_s=1e-3)

    def test_huge_finite_rates_accepted(self, native_ode):
        # the kernel catches NaN and inf by their lasting trace in the opsin state; finite rates so large
        # that the opsin state overflows leave that trace too, and the caller's check must then let them
        # pass, with the torch path's result
        rate = torch.ones(1, 12, 3000, dtype=torch.float64)
        rate[0, 5, 17], rate[0, 6, 2900] = 1e300, 1.7e308
        with torch.no_grad():
            ours = native_ode(rate, dt_s=1e-3)
        eager = _eager()(rate, dt_s=1e-3)
        assert torch.isfinite(ours).all()
        torch.testing.assert_close(ours, eager, rtol=0, atol=1e-9)

    def test_unavailable_kernel_falls_back(self, monkeypatch, tmp_path):
        monkeypatch.setenv("RETINATORCH_CACHE_DIR", str(tmp_path))
        monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
        with pytest.warns(RuntimeWarning, match="native photocurrent kernel is unavailable"):
            assert load_exponential_kernel(3, 4) is None
        with pytest.warns(RuntimeWarning, match="Hill exponents must be integers"):
            assert load_exponential_kernel(2.5, 4) is None
        assert load_exponential_kernel(2.5, 4, warn=False) is None

    def test_read_only_cache_uses_a_temporary_folder(self, monkeypatch, tmp_path, fast_build):
        # a cache directory that cannot be written (here: a path under a regular file) is not an error
        blocker = tmp_path / "file"
        blocker.write_text("")
        monkeypatch.setenv("RETINATORCH_CACHE_DIR", str(blocker / "cache"))
        kernel = load_exponential_kernel(3, 4)
        assert isinstance(kernel, ExponentialKernel) and "retinatorch-" in str(kernel.path.parent)
        # a fresh private folder of this process (tempfile.mkdtemp), not a predictable /tmp/retinatorch-UID
        folder = kernel.path.parent
        assert folder.name != f"retinatorch-{os.getuid()}" and folder.parent == Path(tempfile.gettempdir())
        st = os.lstat(folder)
        assert stat.S_IMODE(st.st_mode) == 0o700 and st.st_uid == os.getuid()


class TestConstantsByName:
    def test_layout_matches_the_c_side(self, native_ode):
        # the ctypes struct and the C++ StepConstants: same size, same names in the same order, same offsets
        # (the C side reports its own with sizeof/offsetof); the names are the solver's
        kernel = native_ode._native
        c_size, c_fields = kernel.constants_layout
        assert c_size == ctypes.sizeof(StepConstants) == 8 * len(_CONSTANTS)
        assert tuple(name for name, _ in c_fields) == _CONSTANTS == tuple(n for n, _ in StepConstants._fields_)
        assert c_fields == tuple((name, getattr(StepConstants, name).offset) for name in _CONSTANTS)

    def test_layout_mismatch_refused(self, native_ode, monkeypatch):
        # a ctypes struct that disagrees with the library (here: two fields swapped) cannot load silently
        names = list(_CONSTANTS)
        names[0], names[1] = names[1], names[0]
        swapped = type("Swapped", (ctypes.Structure,), {"_fields_": [(n, ctypes.c_double) for n in names]})
        monkeypatch.setattr(native, "StepConstants", swapped)
        with pytest.raises(RuntimeError, match="layout"):
            ExponentialKernel(native_ode._native.path)

    def test_filled_by_name(self):
        # a mapping's order does not matter; a missing or unknown name is an error naming it
        values = {name: float(i) for i, name in enumerate(_CONSTANTS)}
        shuffled = dict(reversed(list(values.items())))
        a, b = ExponentialKernel.pack_constants([values]), ExponentialKernel.pack_constants([shuffled])
        assert bytes(a) == bytes(b) and a[0].k == float(_CONSTANTS.index("k"))
        with pytest.raises(ValueError, match=r"missing \['r_es'\]"):
            ExponentialKernel.pack_constants([{k: v for k, v in values.items() if k != "r_es"}])
        with pytest.raises(ValueError, match=r"unknown \['speed'\]"):
            ExponentialKernel.pack_constants([{**values, "speed": 1.0}])
        with pytest.raises(ValueError, match="non-empty sequence"):
            ExponentialKernel.pack_constants(values)


class TestVersion:
    def test_version_from_python(self, native_ode):
        # one place: native.KERNEL_VERSION, passed as -DRETINATORCH_KERNEL_VERSION and returned by the library
        assert native_ode._native._lib.retinatorch_kernel_version() == native.KERNEL_VERSION
        assert f"-DRETINATORCH_KERNEL_VERSION={native.KERNEL_VERSION}" in native._flags(3, 4)
        assert native.KERNEL_VERSION >= 5  # 5: constants passed by name

    def test_source_needs_the_version_macro(self, native_ode):
        source = native._SOURCE
        assert "return RETINATORCH_KERNEL_VERSION;" in source.read_text()
        proc = subprocess.run(
            [native._compiler(), "-fsyntax-only", "-std=c++17", "-DHILL_H=3", "-DHILL_N=4", str(source)],
            capture_output=True,
            text=True,
        )
        assert proc.returncode != 0 and "RETINATORCH_KERNEL_VERSION" in proc.stderr
