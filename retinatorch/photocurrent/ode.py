r"""The :class:`PhotocurrentODE` layer: isomerisation rates ``(B, T, N)`` -> membrane currents ``(B, T, N)`` (pA).

Model: :mod:`retinatorch.photocurrent.biophys`. Time grid: the input ``rate[:, k]`` holds on
``[k·dt, (k+1)·dt)``; ``output[:, k]`` is the current at ``k·dt`` (``output[:, 0]`` is the initial
state's current). ``initial="steady"`` adapts each cone to its first input value (the true fixed
point), ``"dark"`` starts in darkness, or pass a state tensor ``(B, N, 5)``.

Methods: ``"exponential"`` (default; exact for the linear stages, a second-order exponential scheme for the rest,
see :mod:`retinatorch.photocurrent.solvers`), or any
torchdiffeq method (``"dopri5"``, ``"rk4"``, ``"euler"``, ...) with ``rtol``/``atol``; ``adjoint=True``
uses ``torchdiffeq.odeint_adjoint`` (torchdiffeq methods only).

Internal steps. The exponential scheme is stable at every light level for steps up to about 16 ms, and its error
grows with the step, so an input step ``dt_s`` is taken as :meth:`PhotocurrentODE.internal_steps` equal
internal steps of at most ``max_step_s`` (default 1 ms), the rate held over them: a 30 fps video (``dt_s=1/30``)
runs 34 internal steps per frame, and a run at 40 ms gives the currents of the run at 1 ms on the same input,
taken at the same times. A constant input started from its steady state stays there to round-off at every
``dt_s``. Where a cone's PDE activity changes by more than ``max_pde_change`` within an internal step (the onset
of a bright step), that cone's internal step is redone with more substeps; the decision is per cone, on every
backend, so no cone's current depends on its batch-mates.
``noise=True`` adds Angueyra & Rieke photocurrent noise (:mod:`retinatorch.photocurrent.noise`).

Backends (``backend=``, exponential method only; torchdiffeq methods run eagerly and take ``"auto"`` or
``"eager"``). Each call's backend is decided in one place, :meth:`PhotocurrentODE.resolve_backend`, from the
layer's settings and the call's input; :attr:`PhotocurrentODE.backend_in_use` reports the one the last call used.

============  ===============================================================================================
``backend``   what a call runs on
============  ===============================================================================================
``"auto"``    (default) ``"native"`` where the call is CPU inference the kernel serves (no gradient,
              float32/float64) and the kernel can be built (lazily, on the first such call);
              otherwise ``"eager"``. No warning when it falls back: ``backend_in_use`` says which ran.
``"eager"``   the torch implementation (:func:`~retinatorch.photocurrent.solvers.exponential_integrate`);
              any device, dtype, gradients.
``"compile"`` the same steps through ``torch.compile``, 8 steps per call (compiled on first use; for
              gradients and GPUs). Where compilation fails: a warning, eager from then on (not retried).
``"native"``  the C++ kernel (:mod:`retinatorch.photocurrent.native`; built once per machine in about two
              seconds, cached): CPU inference in float32/float64; it also checks the rates'
              values inside its loop. A call it cannot serve (a gradient, another device or dtype) raises a
              ValueError saying why; where the kernel cannot be built (no compiler, a refused cache):
              a warning, eager.
============  ===============================================================================================

All backends give the same currents, each cone's its own whatever its batch-mates: ``"compile"`` to
round-off, ``"native"`` to 1e-9 pA in float64 (tested, onsets included). Off the CPU, ``"eager"`` and
``"compile"`` read nothing back from the device inside their time loop while no step is redone (its checks are
read once, at its end; see :mod:`retinatorch.photocurrent.solvers`, "Host syncs").

``compile=True`` (deprecated: use ``backend=``) keeps its old meaning: the kernel for CPU inference, otherwise
``torch.compile``, otherwise eager, each fallback with a warning. It combines with ``backend="auto"`` (the
default) or ``"compile"`` only; with ``"eager"`` or ``"native"`` it raises.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch
from torch import nn

from .. import _checks
from .._cache import DerivedCache, DerivedStateMixin
from ..memory import check_memory
from .biophys import PARAM_NAMES, PRESETS, BiophysicalRHS, PhotocurrentParams
from .native import load_exponential_kernel
from .noise import photocurrent_noise
from .solvers import TORCHDIFFEQ_METHODS, _chunk, _step, exponential_integrate, internal_steps, torchdiffeq_integrate

__all__ = ["PhotocurrentODE", "PhotocurrentODEDefaults", "BACKENDS"]

#: The values of ``backend=`` (module docstring).
BACKENDS = ("auto", "eager", "compile", "native")


@dataclass(frozen=True)
class PhotocurrentODEDefaults:
    """Every default of :class:`PhotocurrentODE`, in one place; pass an instance as the layer's ``params`` to
    change several at once (keywords given to the layer override it).

    Attributes:
        params: the biophysical parameters: ``"foveal"``, ``"peripheral"`` or a :class:`PhotocurrentParams`.
        method: ``"exponential"`` or a torchdiffeq method name.
        rtol: relative tolerance of adaptive torchdiffeq methods.
        atol: absolute tolerance of adaptive torchdiffeq methods (pA-scale state units).
        adjoint: torchdiffeq's adjoint for gradients (torchdiffeq methods only).
        learnable: names of parameters to make ``nn.Parameter`` s.
        substeps: the fewest internal steps per input step (exponential method).
        max_step_s: the longest internal step (s): an input step ``dt_s`` is taken as
            ``max(substeps, ceil(dt_s / max_step_s))`` equal internal steps (issue #14: the scheme is stable and
            within 0.5% of the dark current of a 1 ms run at every input step, video frame rates included).
        max_pde_change: relative PDE change within an internal step above which that cone's step is redone with
            more substeps; None: no redo.
        backend: ``"auto"``, ``"eager"``, ``"compile"`` or ``"native"`` (module docstring).
        compile: deprecated alias (module docstring); use ``backend``.
        noise: add photocurrent noise.

    Example:
        >>> PhotocurrentODEDefaults(params="peripheral", backend="eager").backend
        'eager'
    """

    params: str | PhotocurrentParams = "foveal"
    method: str = "exponential"
    rtol: float = 1e-6
    atol: float = 1e-8
    adjoint: bool = False
    learnable: tuple = ()
    substeps: int = 1
    max_step_s: float = 1e-3
    max_pde_change: float | None = 0.1
    backend: str = "auto"
    compile: bool = False
    noise: bool = False


DEFAULTS = PhotocurrentODEDefaults()


class _FromDefaults:
    """The default of an argument for which None has a meaning of its own (``max_pde_change``)."""

    def __repr__(self) -> str:
        return "<from PhotocurrentODEDefaults>"


FROM_DEFAULTS = _FromDefaults()


def resolve_params(params) -> PhotocurrentParams:
    if isinstance(params, PhotocurrentParams):
        return params
    if isinstance(params, str) and params in PRESETS:
        return PRESETS[params]
    raise ValueError(
        f"params must be 'foveal', 'peripheral', 'rod', a PhotocurrentParams or a defaults dataclass, got {params!r}"
    )


def check_rate(rate, name: str = "rate", *, values: bool = True) -> torch.Tensor:
    """A (B, T, N) float tensor; with ``values`` also finite and non-negative (one pass)."""
    _checks.check_tensor(rate, name)
    _checks.check_ndim(rate, name, 3, "(B, T, N)")
    if values:
        _checks.check_finite_within(rate, name, 0.0)
    return rate


def _integer_exponents(p: PhotocurrentParams) -> bool:
    return all(float(e).is_integer() and 1 <= e <= 8 for e in (p.h, p.n))


class PhotocurrentODE(DerivedStateMixin, nn.Module):
    """Biophysical cone photocurrents (module docstring: model, time grid, methods, backends).

    Every keyword left at its default (None) takes its value from :class:`PhotocurrentODEDefaults`: the
    dataclass passed as ``params``, else the module's defaults.

    Args:
        params: the biophysical parameters, ``"foveal"``, ``"peripheral"``, ``"rod"`` (primate rods,
            :data:`~retinatorch.photocurrent.biophys.ROD`) or a :class:`PhotocurrentParams`;
            or a :class:`PhotocurrentODEDefaults`, whose ``params`` then names them and whose other fields
            replace the defaults.
        method: ``"exponential"`` or a torchdiffeq method name.
        rtol, atol: tolerances for adaptive torchdiffeq methods.
        adjoint: use torchdiffeq's adjoint for gradients (torchdiffeq methods only).
        learnable: parameter names (``"sigma"``, ``"gain"``, ...) to make ``nn.Parameter`` s.
        substeps: the fewest internal steps per input step (exponential method).
        max_step_s: the longest internal step (s, exponential method and the fixed-step torchdiffeq methods):
            each input step of ``dt_s`` is taken as :meth:`internal_steps` equal internal steps, the rate held.
            At the default 1 ms the exponential scheme is stable at every light level and within 0.1% of
            LSODA's dark current on moderate steps; above about 16 ms it is not stable (the calcium feedback).
        max_pde_change: redo an internal step with more substeps for a cone whose PDE activity changes by more
            than this (relative) within it, as at the onset of bright steps; None: no redo (so its default is
            a marker, not None).
        backend: ``"auto"``, ``"eager"``, ``"compile"`` or ``"native"`` (module docstring's table); only the
            exponential method has backends.
        compile: deprecated alias: ``compile=True`` is the old behaviour (kernel for CPU inference, else
            ``torch.compile``, else eager, with warnings); use ``backend``.
        noise: add photocurrent noise (needs a ``generator`` for reproducibility).

    Attributes:
        backend: the requested backend (one of :data:`BACKENDS`).
        backend_in_use: the backend the last forward call ran on (``"eager"``, ``"compile"`` or ``"native"``);
            None before the first call.

    Raises:
        ValueError: an unknown method or backend; a backend other than ``"auto"``/``"eager"`` for a torchdiffeq
            method; ``backend="native"`` with non-integer Hill exponents; ``compile=True``
            with ``backend="eager"`` or ``"native"``.

    Shape:
        ``(B, T, N)`` R*/s -> ``(B, T, N)`` pA.

    Example:
        >>> ode = PhotocurrentODE("foveal")
        >>> ode.backend_in_use is None
        True
        >>> ode(torch.full((1, 100, 3), 1e4), dt_s=1e-3).shape
        torch.Size([1, 100, 3])
        >>> ode.backend_in_use in ("native", "eager")      # "native" where a C++ compiler is found
        True
        >>> ode(torch.full((1, 100, 3), 1e4, requires_grad=True), dt_s=1e-3).requires_grad, ode.backend_in_use
        (True, 'eager')
        >>> PhotocurrentODE(PhotocurrentODEDefaults(params="peripheral", backend="eager")).backend
        'eager'
    """

    def __init__(
        self,
        params=None,
        *,
        method: str | None = None,
        rtol: float | None = None,
        atol: float | None = None,
        adjoint: bool | None = None,
        learnable=None,
        substeps: int | None = None,
        max_step_s: float | None = None,
        max_pde_change=FROM_DEFAULTS,
        backend: str | None = None,
        compile: bool | None = None,
        noise: bool | None = None,
    ):
        super().__init__()
        defaults = params if isinstance(params, PhotocurrentODEDefaults) else DEFAULTS

        def pick(value, name):
            return getattr(defaults, name) if value is None else value

        initial = resolve_params(defaults.params if params is None or params is defaults else params)
        method = pick(method, "method")
        if method != "exponential" and method not in TORCHDIFFEQ_METHODS:
            raise ValueError(f"method must be 'exponential' or one of {list(TORCHDIFFEQ_METHODS)}, got {method!r}")
        adjoint = bool(pick(adjoint, "adjoint"))
        if adjoint and method == "exponential":
            raise ValueError(
                "adjoint=True needs a torchdiffeq method (e.g. method='rk4' or 'dopri5'); the "
                "exponential method backpropagates directly"
            )
        self.method = method
        self.rtol = _checks.check_positive_scalar(pick(rtol, "rtol"), "rtol")
        self.atol = _checks.check_positive_scalar(pick(atol, "atol"), "atol")
        self.adjoint = adjoint
        substeps = pick(substeps, "substeps")
        if isinstance(substeps, bool) or not isinstance(substeps, (int, float)):
            raise TypeError(f"substeps must be an integer, got {type(substeps).__name__}")
        if not (math.isfinite(substeps) and substeps == int(substeps) and substeps >= 1):
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        self.substeps = int(substeps)
        self.max_step_s = _checks.check_positive_scalar(pick(max_step_s, "max_step_s"), "max_step_s")
        if max_pde_change is FROM_DEFAULTS:
            max_pde_change = defaults.max_pde_change
        self.max_pde_change = (
            None if max_pde_change is None else _checks.check_positive_scalar(max_pde_change, "max_pde_change")
        )
        self.noise = bool(pick(noise, "noise"))
        learnable = pick(learnable, "learnable")
        if isinstance(learnable, str):  # one name (it was iterated letter by letter)
            learnable = (learnable,)
        self.rhs = BiophysicalRHS(initial, learnable=tuple(learnable))
        self._derived = DerivedCache()

        backend = pick(backend, "backend")
        if not isinstance(backend, str):
            raise TypeError(f"backend must be a str, one of {list(BACKENDS)}, got {type(backend).__name__}")
        _checks.check_choice(backend, "backend", BACKENDS)
        legacy = bool(pick(compile, "compile"))
        if legacy:
            warnings.warn(
                "PhotocurrentODE(compile=True) is deprecated: pass backend='auto' (the C++ kernel for "
                "CPU inference, else eager), 'native' or 'compile'",
                DeprecationWarning,
                stacklevel=2,
            )
            if backend not in ("auto", "compile"):
                raise ValueError(f"compile=True (deprecated) conflicts with backend={backend!r}: pass backend= alone")
        if method != "exponential" and backend not in ("auto", "eager"):
            raise ValueError(
                f"backend={backend!r} needs method='exponential' (only the exponential method has "
                f"compiled and native backends); method={method!r} takes backend='auto' or 'eager'"
            )
        if backend == "native" and not _integer_exponents(self.params):
            raise ValueError(
                "backend='native' compiles integer Hill exponents in 1..8, got "
                f"h={self.params.h}, n={self.params.n}: use backend='compile' or 'eager'"
            )
        self.backend = backend
        #: deprecated ``compile=True`` (exponential method, backend "auto"): kernel, else torch.compile, else eager
        self._legacy_compile = legacy and backend == "auto" and method == "exponential"
        self.backend_in_use: str | None = None
        self._reset_runtime()

    def _reset_runtime(self) -> None:
        """Forget what is built at run time (the kernel, the compiled functions, a compile failure)."""
        self._native = None  # the loaded kernel (an ExponentialKernel), once tried
        self._native_tried = False
        self._compiled_chunk = None  # torch.compile'd solvers._chunk and _step (onset redo steps)
        self._compiled_step = None
        self._compile_failed = False

    def __getstate__(self):
        # copies (deepcopy, pickle) rebuild the kernel and compiled functions on first use
        state = self.__dict__.copy()
        state.update(
            _native=None, _native_tried=False, _compiled_chunk=None, _compiled_step=None, _compile_failed=False
        )
        return state

    def _kernel(self, warn: bool):
        """The C++ kernel, built and loaded on first need (once per layer; None where it cannot be)."""
        exponents = (self.params.h, self.params.n)
        if self._native_tried != exponents:  # the kernel is compiled for the Hill exponents: follow them
            self._native_tried = exponents
            self._native = load_exponential_kernel(*exponents, warn=warn)
        return self._native

    @property
    def params(self) -> PhotocurrentParams:
        """The biophysical parameters this layer holds now (its ``rhs`` buffers and parameters, so they follow
        ``load_state_dict``, in-place edits and training)."""
        tensors = tuple(getattr(self.rhs, name) for name in PARAM_NAMES)
        return self._derived.get(
            "params",
            tensors,
            lambda: PhotocurrentParams(**{name: float(t.detach()) for name, t in zip(PARAM_NAMES, tensors)}),
        )

    def _native_refusal(self, rate: torch.Tensor, needs_grad: bool) -> str | None:
        """Why the kernel cannot serve a call on ``rate`` ("this call ..."), or None."""
        if needs_grad:
            return "this call needs gradients"
        if rate.device.type != "cpu":
            return f"this call's rate is on {rate.device}"
        if rate.dtype not in (torch.float32, torch.float64):
            return f"this call's rate is {rate.dtype}"
        if not _integer_exponents(self.params):
            return f"this layer's Hill exponents are h={self.params.h}, n={self.params.n}, not integers in 1..8"
        return None

    def resolve_backend(self, rate: torch.Tensor, *, needs_grad: bool | None = None) -> str:
        """The backend a forward call on ``rate`` runs on (module docstring's table): the one place it is decided.

        Args:
            rate: the call's input ``(B, T, N)`` (only its device, dtype and ``requires_grad`` are read).
            needs_grad: whether the call records gradients; None: grad mode is on and ``rate`` or a parameter
                of the layer requires grad (``forward`` also counts an initial state that does).

        Returns:
            ``"eager"``, ``"compile"`` or ``"native"``. May build the kernel (first call with ``"auto"`` or
            ``"native"`` that it serves, and with deprecated ``compile=True``).

        Raises:
            ValueError: ``backend="native"`` and a call it cannot serve (gradients, a device other than the
                CPU, a dtype other than float32/float64), saying why and what to use instead.
        """
        if self.method != "exponential":
            return "eager"
        if needs_grad is None:
            needs_grad = torch.is_grad_enabled() and (
                rate.requires_grad or any(p.requires_grad for p in self.parameters())
            )
        refusal = self._native_refusal(rate, needs_grad)
        if self.backend == "eager":
            return "eager"
        if self.backend == "compile":
            return "eager" if self._compile_failed else "compile"
        if self.backend == "native":
            if refusal is not None:
                raise ValueError(
                    f"backend='native' serves CPU inference in float32/float64; "
                    f"{refusal}: use backend='compile' or 'eager' (or 'auto', which picks)"
                )
            return "native" if self._kernel(warn=True) is not None else "eager"
        if self._legacy_compile:  # compile=True: kernel, else torch.compile, else eager (with warnings)
            if refusal is None and self._kernel(warn=True) is not None:
                return "native"
            return "eager" if self._compile_failed else "compile"
        # auto: silent fallbacks (backend_in_use tells)
        return "native" if refusal is None and self._kernel(warn=False) is not None else "eager"

    def steady_state(self, rate) -> tuple:
        """Fixed point for constant ``rate`` (any shape): ``(state (..., 5), current (...))``."""
        r = _checks.as_tensor(rate, "rate")
        if not r.is_floating_point():
            r = r.to(torch.float64)
        _checks.check_finite(r, "rate")
        _checks.check_nonnegative(r.detach(), "rate")
        state = self.rhs.steady_state(r)
        return state, self.rhs.current(state)

    def internal_steps(self, dt_s: float) -> int:
        """How many equal internal steps an input step of ``dt_s`` seconds is taken as (exponential method):
        ``max(substeps, ceil(dt_s / max_step_s))``.

        Example:
            >>> PhotocurrentODE().internal_steps(1 / 30), PhotocurrentODE().internal_steps(1e-3)
            (34, 1)
        """
        return internal_steps(_checks.check_positive_scalar(dt_s, "dt_s"), self.max_step_s, self.substeps)

    def dark_current_pa(self) -> float:
        """−k g_dark^h / 2 (pA)."""
        p = self.params
        return -p.k * p.g_dark**p.h / 2

    @_checks.full_precision
    def forward(
        self, rate: torch.Tensor, *, dt_s: float, initial="steady", generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Currents for isomerisation rates ``rate`` (R*/s) held over steps of ``dt_s`` seconds.

        Args:
            rate: ``(B, T, N)`` R*/s, finite and non-negative.
            dt_s: the step (s).
            initial: ``"steady"``, ``"dark"`` or a state ``(B, N, 5)``.
            generator: for the noise (``noise=True``).

        Returns:
            ``(B, T, N)`` pA; sets :attr:`backend_in_use`. An empty input (B, T or N = 0) gives an empty result
            of the same shape (its arguments still checked).
        """
        check_rate(rate, values=False)
        if rate.numel() == 0:
            dt = _checks.check_positive_scalar(dt_s, "dt_s")
            if isinstance(initial, str):
                _checks.check_choice(initial, "initial", ("steady", "dark"))
            elif tuple(_checks.check_tensor(initial, "initial").shape) != (rate.shape[0], rate.shape[2], 5):
                raise ValueError(
                    f"initial state must have shape ({rate.shape[0]}, {rate.shape[2]}, 5), got {tuple(initial.shape)}"
                )
            self.backend_in_use = self.resolve_backend(rate)
            return rate * 0 if rate.is_floating_point() else torch.zeros(rate.shape, dtype=torch.float64)
        needs_grad = torch.is_grad_enabled() and (
            rate.requires_grad
            or (isinstance(initial, torch.Tensor) and initial.requires_grad)
            or any(p.requires_grad for p in self.parameters())
        )
        backend = self.resolve_backend(rate, needs_grad=needs_grad)
        native = backend == "native"
        # the native kernel checks the rates' values inside its loop (one pass over the input fewer)
        if native:
            _checks.check_finite_within(rate[:, 0], "rate", 0.0)  # the first step sets the initial state
        else:
            _checks.check_finite_within(rate, "rate", 0.0)
        dt = _checks.check_positive_scalar(dt_s, "dt_s")
        b, T, n = rate.shape
        if isinstance(initial, str):
            _checks.check_choice(initial, "initial", ("steady", "dark"))
            if initial == "steady":
                state0 = self.rhs.steady_state(rate[:, 0])
            else:  # one dark state, shared by every cone
                state0 = self.rhs.steady_state(rate.new_zeros(1, 1)).expand(b, n, 5)
        else:
            state0 = _checks.check_tensor(initial, "initial")
            if tuple(state0.shape) != (b, n, 5):
                raise ValueError(f"initial state must have shape ({b}, {n}, 5), got {tuple(state0.shape)}")
            _checks.check_finite(state0, "initial")
        state0 = state0.to(rate.dtype)
        # the output and (torch paths) a time-major copy of the rates, plus the per-step intermediates of the
        # torch paths; with autograd every step's intermediates are kept (about 30 per cone and internal step)
        per_step = 30 * self.internal_steps(dt) if needs_grad else 0
        check_memory(
            rate.element_size() * b * n * (T * (3 + per_step) + 64),
            f"PhotocurrentODE ({b} x {T} steps x {n} cones, {self.internal_steps(dt)} internal step(s) each"
            f"{', with gradients' if needs_grad else ''}, {rate.dtype})",
            "pass fewer cones at a time (each cone is independent of the others), or raise max_step_s",
            device=rate.device,
        )
        if self.method == "exponential":
            kw = dict(
                substeps=self.substeps, max_pde_change=self.max_pde_change, time_dim=1, max_step_s=self.max_step_s
            )
            out = None
            if backend == "compile":
                if self._compiled_chunk is None:
                    self._compiled_chunk = torch.compile(_chunk, dynamic=False)
                    self._compiled_step = torch.compile(_step, dynamic=False)
                try:
                    out = exponential_integrate(
                        self.rhs, state0, rate, dt, chunk_fn=self._compiled_chunk, step_fn=self._compiled_step, **kw
                    )
                except ValueError:
                    raise
                except Exception as e:  # compilation needs a C++ toolchain; eager mode gives the same result
                    self._compile_failed = True  # not retried on later calls
                    warnings.warn(
                        f"torch.compile failed ({type(e).__name__}: {e}); running eagerly from now on",
                        RuntimeWarning,
                        stacklevel=2,
                    )
                    backend = "eager"
            if backend == "native":
                out = exponential_integrate(self.rhs, state0, rate, dt, native=self._native, check_rates=True, **kw)
            elif out is None:
                out = exponential_integrate(self.rhs, state0, rate, dt, **kw)
        else:
            fixed = self.method in ("euler", "midpoint", "rk4")  # fixed-step methods: internal steps too
            out = torchdiffeq_integrate(
                self.rhs,
                state0,
                rate.transpose(1, 2),
                dt,
                method=self.method,
                rtol=self.rtol,
                atol=self.atol,
                adjoint=self.adjoint,
                options={"step_size": dt / self.internal_steps(dt)} if fixed else None,
            ).transpose(1, 2)
        self.backend_in_use = backend
        # the exponential scheme carries a non-finite value forward to the last step (every update is a
        # combination of the previous state), so its last row is checked; other methods are checked whole
        checked = out[:, -1] if self.method == "exponential" else out
        if not _checks._all_finite(checked):
            if self.method == "exponential":  # stable at any step: a non-finite result comes from the input
                p = self.params
                limit = torch.finfo(rate.dtype).max * p.sigma / p.gain / 1e3  # the opsin activity G·X/σ overflows
                wider = "; pass float64 rates for more range" if rate.dtype != torch.float64 else ""
                advice = (
                    f"check the rates and the initial state (finite, non-negative, below ~{limit:.0e} R*/s in "
                    f"{rate.dtype}, past which the opsin activity G·X/σ overflows{wider}) and the parameters"
                )
            else:
                advice = (
                    "the model is stiff in bright light (explicit steps are unstable above ~1e-4 s at "
                    "1e6 R*/s): use method='exponential' or a smaller step"
                )
            raise ValueError(
                f"method {self.method!r} diverged (non-finite current) at dt_s={dt:g} for rates up to "
                f"{float(rate.max()):.3g} R*/s: {advice}"
            )
        if self.noise:
            out = out + photocurrent_noise(
                out.shape, dt_s=dt, generator=generator, dtype=out.dtype, device=out.device, time_dim=1
            )
        return out

    def extra_repr(self) -> str:
        return (
            f"method={self.method!r}, backend={self.backend!r}, substeps={self.substeps}, "
            f"max_step_s={self.max_step_s:g}, params={self.params}"
        )
