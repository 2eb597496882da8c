r"""The :class:`PhotocurrentODE` layer: isomerisation rates ``(B, T, N)`` -> membrane currents ``(B, T, N)`` (pA).

Model: :mod:`retinatorch.photocurrent.biophys`. Time grid: the input ``rate[:, k]`` holds on
``[k·dt, (k+1)·dt)``; ``output[:, k]`` is the current at ``k·dt`` (``output[:, 0]`` is the initial
state's current). ``initial="steady"`` adapts each cone to its first input value (the true fixed
point), ``"dark"`` starts in darkness, or pass a state tensor ``(B, N, 5)``.

Methods: ``"exponential"`` (default; exact for the linear stages, a second-order exponential scheme for the rest,
stable at any light level at dt = 1 ms, see :mod:`retinatorch.photocurrent.solvers`), or any
torchdiffeq method (``"dopri5"``, ``"rk4"``, ``"euler"``, ...) with ``rtol``/``atol``; ``adjoint=True``
uses ``torchdiffeq.odeint_adjoint`` (torchdiffeq methods only). ``compile=True`` builds native code for the
exponential method: for CPU inference (no gradient, float32/float64, one substep) a C++ kernel
(:mod:`retinatorch.photocurrent.native`, compiled once per machine in a few seconds and cached), which also
checks the rates' values inside its loop; otherwise (gradients, GPU) the steps go through
``torch.compile``, 8 steps per call. Each falls back, with a warning, to the next (kernel → torch.compile →
eager) where it cannot be built.
``noise=True`` adds Angueyra & Rieke photocurrent noise (:mod:`retinatorch.photocurrent.noise`).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
from torch import nn

from .. import _checks
from .biophys import PRESETS, BiophysicalRHS, PhotocurrentParams
from .native import load_exponential_kernel
from .noise import photocurrent_noise
from .solvers import TORCHDIFFEQ_METHODS, _chunk, _step, exponential_integrate, torchdiffeq_integrate

__all__ = ["PhotocurrentODE", "PhotocurrentODEDefaults"]


@dataclass(frozen=True)
class PhotocurrentODEDefaults:
    """Every default of :class:`PhotocurrentODE`, in one place."""

    params: str = "foveal"
    method: str = "exponential"
    rtol: float = 1e-6
    atol: float = 1e-8
    substeps: int = 1
    max_pde_change: float = 0.1


DEFAULTS = PhotocurrentODEDefaults()


def resolve_params(params) -> PhotocurrentParams:
    if isinstance(params, PhotocurrentParams):
        return params
    if isinstance(params, str) and params in PRESETS:
        return PRESETS[params]
    raise ValueError(f"params must be 'foveal', 'peripheral' or a PhotocurrentParams, got {params!r}")


def check_rate(rate, name: str = "rate", *, values: bool = True) -> torch.Tensor:
    """A (B, T, N) float tensor; with ``values`` also finite and non-negative (one pass)."""
    _checks.check_tensor(rate, name)
    _checks.check_ndim(rate, name, 3, "(B, T, N)")
    if values:
        _checks.check_finite_within(rate, name, 0.0)
    if rate.shape[1] < 1:
        raise ValueError(f"{name} must hold at least one time step, got shape {tuple(rate.shape)}")
    return rate


class PhotocurrentODE(nn.Module):
    """Biophysical cone photocurrents (module docstring).

    Args:
        params: ``"foveal"``, ``"peripheral"`` or a :class:`PhotocurrentParams`.
        method: ``"exponential"`` or a torchdiffeq method name.
        rtol, atol: tolerances for adaptive torchdiffeq methods.
        adjoint: use torchdiffeq's adjoint for gradients (torchdiffeq methods only).
        learnable: parameter names (``"sigma"``, ``"gain"``, ...) to make ``nn.Parameter`` s.
        substeps: exponential-method substeps per input step (accuracy/speed trade).
        max_pde_change: redo a step with more substeps where the PDE activity changes by more than this
            (relative) within it, as at the onset of bright steps; None: fixed substeps.
        compile: native code for the exponential method: the C++ kernel for CPU inference, ``torch.compile``
            for gradients and other devices (module docstring); same currents as eager mode (tested).
        noise: add photocurrent noise (needs a ``generator`` for reproducibility).

    Shape:
        ``(B, T, N)`` R*/s -> ``(B, T, N)`` pA.

    Example:
        >>> ode = PhotocurrentODE(params="foveal")
        >>> ode(torch.full((1, 100, 3), 1e4), dt_s=1e-3).shape
        torch.Size([1, 100, 3])
    """

    def __init__(self, *, params=DEFAULTS.params, method: str = DEFAULTS.method, rtol: float = DEFAULTS.rtol,
                 atol: float = DEFAULTS.atol, adjoint: bool = False, learnable=(), substeps: int = DEFAULTS.substeps,
                 max_pde_change: float | None = DEFAULTS.max_pde_change, compile: bool = False, noise: bool = False):
        super().__init__()
        self.params = resolve_params(params)
        if method != "exponential" and method not in TORCHDIFFEQ_METHODS:
            raise ValueError(f"method must be 'exponential' or one of {list(TORCHDIFFEQ_METHODS)}, got {method!r}")
        if adjoint and method == "exponential":
            raise ValueError("adjoint=True needs a torchdiffeq method (e.g. method='rk4' or 'dopri5'); the "
                             "exponential method backpropagates directly")
        self.method = method
        self.rtol = _checks.check_positive_scalar(rtol, "rtol")
        self.atol = _checks.check_positive_scalar(atol, "atol")
        self.adjoint = bool(adjoint)
        if int(substeps) < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.substeps = int(substeps)
        self.max_pde_change = None if max_pde_change is None else _checks.check_positive_scalar(
            max_pde_change, "max_pde_change")
        self.noise = bool(noise)
        self.rhs = BiophysicalRHS(self.params, learnable=tuple(learnable))
        compiled = compile and method == "exponential"
        self._compiled_chunk = torch.compile(_chunk, dynamic=False) if compiled else None
        self._compiled_step = torch.compile(_step, dynamic=False) if compiled else None   # onset redo steps
        # CPU inference: the C++ kernel (built here, once per machine); None where it cannot be built
        self._native = load_exponential_kernel(self.params.h, self.params.n) if compiled else None

    def steady_state(self, rate) -> tuple:
        """Fixed point for constant ``rate`` (any shape): ``(state (..., 5), current (...))``."""
        r = _checks.as_tensor(rate, "rate")
        if not r.is_floating_point():
            r = r.to(torch.float64)
        _checks.check_finite(r, "rate")
        _checks.check_nonnegative(r.detach(), "rate")
        state = self.rhs.steady_state(r)
        return state, self.rhs.current(state)

    def dark_current_pa(self) -> float:
        """−k g_dark^h / 2 (pA)."""
        p = self.params
        return -p.k * p.g_dark ** p.h / 2

    def forward(self, rate: torch.Tensor, *, dt_s: float, initial="steady",
                generator: torch.Generator | None = None) -> torch.Tensor:
        # with the native kernel, the rates' values are checked inside its loop (one pass over the input fewer)
        native = self._native is not None          # set only for method="exponential" with compile=True
        check_rate(rate, values=not native)
        if native:
            _checks.check_finite_within(rate[:, 0], "rate", 0.0)    # the first step sets the initial state
        dt = _checks.check_positive_scalar(dt_s, "dt_s")
        b, T, n = rate.shape
        if isinstance(initial, str):
            _checks.check_choice(initial, "initial", ("steady", "dark"))
            if initial == "steady":
                state0 = self.rhs.steady_state(rate[:, 0])
            else:                               # one dark state, shared by every cone
                state0 = self.rhs.steady_state(rate.new_zeros(1, 1)).expand(b, n, 5)
        else:
            state0 = _checks.check_tensor(initial, "initial")
            if tuple(state0.shape) != (b, n, 5):
                raise ValueError(f"initial state must have shape ({b}, {n}, 5), got {tuple(state0.shape)}")
            _checks.check_finite(state0, "initial")
        state0 = state0.to(rate.dtype)
        if self.method == "exponential":
            kw = dict(substeps=self.substeps, max_pde_change=self.max_pde_change)
            out = None
            if self._compiled_chunk is not None:
                try:
                    out = exponential_integrate(self.rhs, state0, rate, dt, chunk_fn=self._compiled_chunk,
                                                step_fn=self._compiled_step, time_dim=1, native=self._native,
                                                check_rates=native, **kw)
                except ValueError:
                    raise
                except Exception as e:  # compilation needs a C++ toolchain; eager mode gives the same result
                    warnings.warn(f"torch.compile failed ({type(e).__name__}: {e}); running eagerly")
            if out is None:
                out = exponential_integrate(self.rhs, state0, rate, dt, time_dim=1, check_rates=native, **kw)
        else:
            out = torchdiffeq_integrate(self.rhs, state0, rate.transpose(1, 2), dt, method=self.method,
                                        rtol=self.rtol, atol=self.atol, adjoint=self.adjoint).transpose(1, 2)
        # the exponential scheme carries a non-finite value forward to the last step (every update is a
        # combination of the previous state), so its last row is checked; other methods are checked whole
        checked = out[:, -1] if self.method == "exponential" else out
        if not _checks._all_finite(checked):
            raise ValueError(f"method {self.method!r} diverged (non-finite current) at dt_s={dt:g} for rates up to "
                             f"{float(rate.max()):.3g} R*/s: the model is stiff in bright light (explicit steps are "
                             "unstable above ~1e-4 s at 1e6 R*/s); use method='exponential' or a smaller step")
        if self.noise:
            out = out + photocurrent_noise(out.shape, dt_s=dt, generator=generator, dtype=out.dtype,
                                           device=out.device, time_dim=1)
        return out

    def extra_repr(self) -> str:
        return f"method={self.method!r}, substeps={self.substeps}, params={self.params}"
