"""Argument checks shared by every layer: each error names the argument, the expectation and the value.

Checks of a tensor's *values* (finite, non-negative, in range) read the data, which on a GPU waits for
it (a host synchronisation). They can be switched off, as kornia allows, with
:func:`set_input_checks` / the :func:`input_checks` context manager / ``RETINATORCH_INPUT_CHECKS=0`` in the
environment, and are skipped while ``torch.compile`` traces. Checks of types, shapes and arguments (no
data read) always run.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import threading
from collections.abc import Sequence

import torch

__all__ = ["set_input_checks", "input_checks_enabled", "input_checks"]

_INPUT_CHECKS = os.environ.get("RETINATORCH_INPUT_CHECKS", "1").strip().lower() not in ("0", "false", "off", "no")
#: per-thread overrides set by the :func:`input_checks` context manager (a stack; empty: the process setting)
_LOCAL = threading.local()


def set_input_checks(enabled: bool) -> None:
    """Switch the data-dependent input checks (finite, non-negative, in range) on or off for the process.

    Args:
        enabled: True (the default state) runs them; False skips them, so no check waits for a GPU.

    Example:
        >>> import retinatorch as rt
        >>> rt.set_input_checks(False); rt.input_checks_enabled()
        False
        >>> rt.set_input_checks(True)
    """
    global _INPUT_CHECKS
    if not isinstance(enabled, bool):
        raise TypeError(f"enabled must be a bool, got {type(enabled).__name__}")
    _INPUT_CHECKS = enabled


def input_checks_enabled() -> bool:
    """Whether data-dependent input checks run now in this thread (the innermost :func:`input_checks` block,
    else the process setting; never inside ``torch.compile``)."""
    stack = getattr(_LOCAL, "stack", None)
    enabled = stack[-1] if stack else _INPUT_CHECKS
    return enabled and not torch.compiler.is_compiling()


@contextlib.contextmanager
def input_checks(enabled: bool):
    """Context manager: data-dependent input checks on or off inside the block, in this thread only.

    Example:
        >>> import retinatorch as rt
        >>> with rt.input_checks(False):
        ...     rt.input_checks_enabled()
        False
    """
    if not isinstance(enabled, bool):
        raise TypeError(f"enabled must be a bool, got {type(enabled).__name__}")
    stack = _LOCAL.__dict__.setdefault("stack", [])
    stack.append(enabled)
    try:
        yield
    finally:
        stack.pop()


def as_tensor(x, name: str, *, dtype=None, device=None) -> torch.Tensor:
    if isinstance(x, complex) or (isinstance(x, torch.Tensor) and x.is_complex()):
        raise TypeError(f"{name} must be real, got a complex value (pass its real part or magnitude)")
    if isinstance(x, torch.Tensor):
        t = x
    else:
        try:
            t = torch.as_tensor(x, dtype=dtype if dtype is not None else torch.float64)
        except (TypeError, ValueError, RuntimeError) as e:
            raise TypeError(f"{name} must be a tensor or array-like of numbers, got {type(x).__name__}") from e
    if dtype is not None or device is not None:
        t = t.to(dtype=dtype if dtype is not None else t.dtype, device=device)
    return t


def check_tensor(x, name: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.is_complex():  # issue #14: complex input passed here and failed later, obscurely
        raise TypeError(
            f"{name} must be a real floating-point tensor, got dtype {x.dtype}: pass its real part (x.real) or "
            "its magnitude (x.abs()), whichever your data means"
        )
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    return x


def _extremes(x: torch.Tensor):
    """(min, max) as floats in one pass (NaN if any NaN), or None for an empty tensor."""
    if x.numel() == 0:
        return None
    lo, hi = torch.aminmax(x.detach())
    return float(lo), float(hi)


def _all_finite(x: torch.Tensor) -> bool:
    if x.is_floating_point():  # one pass: NaN and ±inf show in the extremes
        ext = _extremes(x)
        return ext is None or (math.isfinite(ext[0]) and math.isfinite(ext[1]))
    return bool(torch.isfinite(x).all())


def _all_finite_within(x: torch.Tensor, lo: float, hi: float | None = None) -> bool:
    """Whether a float tensor is finite and in ``[lo, hi]`` (``hi=None``: ``>= lo``), in one pass."""
    ext = _extremes(x)
    return ext is None or (
        math.isfinite(ext[0]) and math.isfinite(ext[1]) and ext[0] >= lo and (hi is None or ext[1] <= hi)
    )


def check_finite(x: torch.Tensor, name: str) -> torch.Tensor:
    if not input_checks_enabled():
        return x
    if not _all_finite(x):
        n_nan = int(torch.isnan(x).sum())
        n_inf = int(torch.isinf(x).sum())
        raise ValueError(f"{name} must be finite, got {n_nan} NaN and {n_inf} infinite values")
    return x


def check_ndim(x: torch.Tensor, name: str, ndim: int | Sequence[int], layout: str) -> torch.Tensor:
    allowed = (ndim,) if isinstance(ndim, int) else tuple(ndim)
    if x.ndim not in allowed:
        raise ValueError(
            f"{name} must have shape {layout} ({' or '.join(map(str, allowed))} dims), got shape {tuple(x.shape)}"
        )
    return x


def check_nonnegative(x: torch.Tensor, name: str) -> torch.Tensor:
    if not input_checks_enabled():
        return x
    if x.numel() and float(x.detach().min()) < 0:
        raise ValueError(f"{name} must be >= 0, got minimum {float(x.min()):.6g}")
    return x


def check_finite_within(x: torch.Tensor, name: str, lo: float, hi: float | None = None) -> torch.Tensor:
    """Finite and in ``[lo, hi]`` (``hi=None``: ``>= lo``), checked in one pass over a float tensor; the
    detailed messages of :func:`check_finite` / :func:`check_range` when it fails."""
    if not input_checks_enabled() or _all_finite_within(x, lo, hi):
        return x
    ext = _extremes(x)
    check_finite(x, name)
    if hi is not None:
        return check_range(x, name, lo, hi)
    raise ValueError(f"{name} must be >= {lo:g}, got minimum {ext[0]:.6g}")


def check_range(x: torch.Tensor, name: str, lo: float, hi: float) -> torch.Tensor:
    if not input_checks_enabled():
        return x
    ext = _extremes(x)
    if ext is not None and not (ext[0] >= lo and ext[1] <= hi):
        raise ValueError(f"{name} must lie in [{lo}, {hi}], got values in [{ext[0]:.6g}, {ext[1]:.6g}]")
    return x


def _real_scalar(value, name: str) -> float:
    if isinstance(value, (bool, str, bytes)):  # float(True) is 1.0: dt_s=True ran as 1 s (issue #14)
        raise TypeError(f"{name} must be a real number, got {value!r} ({type(value).__name__})")
    try:
        return float(value)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name} must be a real number, got {value!r}") from e


def check_positive_scalar(value, name: str) -> float:
    v = _real_scalar(value, name)
    if not (v > 0) or v != v or v == float("inf"):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return v


def check_bandwidth_nm(bandwidth_nm, n_wavelengths: int, what: str) -> float | None:
    """The width Δλ (nm) that a single-wavelength grid stands for in a spectral sum :math:`\\sum f\\,\\Delta\\lambda`.

    One sample has no spacing to take a width from, so a sum over it needs the band's width: ``bandwidth_nm`` is
    required (positive, finite) when ``n_wavelengths == 1``, and refused otherwise (two or more samples take their
    widths from their spacing). Returns it as a float, or None for a grid of two or more.

    Args:
        bandwidth_nm: the width given, nm, or None.
        n_wavelengths: the number of wavelengths in ``wavelengths_nm``.
        what: the sum, for the message (``"the alpha-opic sums"``).
    """
    if n_wavelengths == 1:
        if bandwidth_nm is None:
            raise ValueError(
                f"wavelengths_nm holds a single wavelength, which gives {what} no width Δλ to integrate with: "
                "pass bandwidth_nm=, the width in nm of the band that sample stands for (1.0 for a line whose "
                "irradiance in W/m² is given as the spectrum), or sample two or more wavelengths"
            )
        return check_positive_scalar(bandwidth_nm, "bandwidth_nm")
    if bandwidth_nm is not None:
        raise ValueError(
            f"bandwidth_nm is only for a single-wavelength grid: wavelengths_nm holds {n_wavelengths} wavelengths, "
            f"whose widths come from their spacing; got bandwidth_nm={bandwidth_nm!r}"
        )
    return None


def check_nonnegative_scalar(value, name: str) -> float:
    v = _real_scalar(value, name)
    if not (v >= 0) or v == float("inf"):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return v


def check_size2(value, name: str, minimum: int = 1) -> tuple:
    """``(H, W)`` positive integers (one integer: a square); a clear error for floats, bools, None or lengths != 2."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = (value, value)
    try:
        items = tuple(value)
    except TypeError:
        raise TypeError(f"{name} must be an integer or (H, W) integers, got {value!r}") from None
    ok = len(items) == 2 and all(
        not isinstance(v, bool) and (isinstance(v, int) or (hasattr(v, "__index__") and not isinstance(v, float)))
        for v in items
    )
    if not ok or min(int(v) for v in items) < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum} or (H, W) of them, got {value!r}")
    return tuple(int(v) for v in items)


def check_point2(value, name: str) -> tuple:
    """``(x, y)``: two finite numbers (degrees, usually)."""
    try:
        items = tuple(float(v) for v in value)
    except TypeError:
        raise TypeError(f"{name} must be (x, y) numbers, got {value!r}") from None
    except ValueError:
        raise ValueError(f"{name} must be (x, y) numbers, got {value!r}") from None
    if len(items) != 2 or not all(math.isfinite(v) for v in items):
        raise ValueError(f"{name} must be (x, y), two finite numbers, got {value!r}")
    return items


def check_choice(value, name: str, choices: Sequence[str]) -> str:
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")
    return value


def resolve_defaults(params, cls, **values) -> tuple:
    """A layer's defaults dataclass and its arguments: ``(params, {name: value})`` where every value left None is
    taken from ``params`` (an instance of ``cls``; None: ``cls()``). TypeError names ``params`` otherwise."""
    if params is None:
        params = cls()
    if not isinstance(params, cls):
        raise TypeError(f"params must be a {cls.__name__} or None, got {type(params).__name__}")
    return params, {name: getattr(params, name) if value is None else value for name, value in values.items()}


#: dtypes the spectral stages compute in (photon radiances of ~1e17 overflow float16; the CPU FFTs take no half)
COMPUTE_DTYPES = (torch.float32, torch.float64)


def full_precision(fn):
    """Decorator for a layer's entry points: run ``fn`` with ``torch.autocast`` disabled (CPU and CUDA).

    Under autocast the matmuls and einsums would run in bfloat16/float16: the sparse sampling has no bfloat16
    kernel on the CPU (issue #15: "addmm_out_sparse_csr_impl_mkl not implemented for BFloat16"), and photon
    radiances of ~1e17 overflow float16. So the layers compute in their inputs' dtype (float32 or float64) and
    return it; autocast resumes for the network downstream, which casts the excitations at its first op.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if not (torch.is_autocast_enabled("cpu") or (torch.cuda.is_available() and torch.is_autocast_enabled("cuda"))):
            return fn(*args, **kwargs)
        with contextlib.ExitStack() as stack:
            stack.enter_context(torch.autocast("cpu", enabled=False))
            if torch.cuda.is_available():
                stack.enter_context(torch.autocast("cuda", enabled=False))
            return fn(*args, **kwargs)

    return wrapper


def as_image_dtype(x: torch.Tensor) -> torch.Tensor:
    """Digital images in float16/bfloat16 (as mixed-precision data loaders give them) computed in float32."""
    return x.float() if x.dtype in (torch.float16, torch.bfloat16) else x


def check_compute_dtype(x: torch.Tensor, name: str) -> torch.Tensor:
    """TypeError unless ``x`` is float32 or float64 (what the spectral stages compute in)."""
    if x.dtype not in COMPUTE_DTYPES:
        raise TypeError(
            f"{name} is {x.dtype}: retinatorch's spectral stages compute in float32 or float64 (photon radiances of "
            "~1e17 overflow float16, and the FFTs take no half precision on the CPU): convert it with .float(), "
            "and keep the layer in float32 or float64"
        )
    return x
