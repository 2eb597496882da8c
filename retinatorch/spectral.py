r"""Wavelength grids, resampling of tabulated spectra, energy <-> quanta, and the sRGB transfer function.

A leaf module: it imports only torch, :mod:`retinatorch._checks` and :mod:`retinatorch.constants`, so
every other module (the dataset loaders included) may build on it. Colorimetry (luminance, CIE XYZ,
sRGB rendering), which needs the CIE tables, lives in :mod:`retinatorch.colorimetry`.

Conventions: spectral images are ``(B, L, H, W)`` with ``L`` wavelength samples (the spectral axis
is ``dim=-3`` by default); radiance is in photons/(s·sr·m²·nm), energy radiance in W/(sr·m²·nm).
Spectral integrals are Riemann sums :math:`\sum_\lambda f(\lambda)\,\Delta\lambda` with the sample
widths of :func:`wavelength_weights_nm` (the sampling step on a uniform grid), as ISETBio's
``ieLuminanceFromPhotons`` does. Results follow the dtype and device of the data argument; wavelength
grids may live on any device (they are small and are moved to the data).

Backward compatibility: ``luminance_cd_m2``, ``radiance_to_xyz``, ``xyz_to_linear_srgb`` and
``radiance_to_srgb`` used to live here. They are still importable from this module (a module-level
``__getattr__`` forwards them, on first use, to :mod:`retinatorch.colorimetry`), with a ``DeprecationWarning``:
the forward is this module's one import of colorimetry and goes, with the names, in 0.3. New code imports them from
:mod:`retinatorch.colorimetry`.

References:
    CIE 15:2018 Colorimetry, 4th ed., doi:10.25039/TR.015.2018.
    IEC 61966-2-1:1999, Multimedia systems and equipment – Colour measurement and management – Part 2-1:
    Default RGB colour space – sRGB.
"""

from __future__ import annotations

import torch

from . import _checks
from .constants import HC_J_NM

__all__ = [
    "wavelengths_nm",
    "wavelength_weights_nm",
    "resample_spectra",
    "energy_to_quanta",
    "quanta_to_energy",
    "srgb_encode",
    "srgb_decode",
]

#: Names that moved to :mod:`retinatorch.colorimetry`; still importable from here (see ``__getattr__``).
_MOVED_TO_COLORIMETRY = ("luminance_cd_m2", "radiance_to_xyz", "xyz_to_linear_srgb", "radiance_to_srgb")

#: Absolute slack (nm) when checking that a requested grid lies inside a table (float round-off only).
_RANGE_SLACK_NM = 1e-6


def __getattr__(name: str):
    """Forward the colorimetry names that used to live here, importing :mod:`~retinatorch.colorimetry` lazily.

    Lazy so that importing this module never imports the dataset loaders or colour-science.
    """
    if name in _MOVED_TO_COLORIMETRY:
        import warnings

        from . import colorimetry  # the deprecated forward: the one import of colorimetry from here

        warnings.warn(
            f"retinatorch.spectral.{name} is deprecated and will be removed in 0.3: import it from "
            f"retinatorch.colorimetry (or as rt.{name})",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(colorimetry, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def wavelengths_nm(start: float, stop: float, step: float) -> torch.Tensor:
    """A uniform wavelength grid from ``start`` to ``stop`` inclusive.

    Args:
        start: first wavelength, nm.
        stop: last wavelength, nm; included when ``(stop - start)/step`` is a whole number.
        step: spacing, nm (> 0).

    Returns:
        float64 CPU tensor of wavelengths in nm.

    Shape:
        ``(L,)`` with ``L = floor((stop - start)/step) + 1``.

    Raises:
        ValueError: ``step`` not positive and finite, or ``stop < start``.

    Example:
        >>> wavelengths_nm(400, 700, 10).shape
        torch.Size([31])
    """
    step = _checks.check_positive_scalar(step, "step")
    start, stop = float(start), float(stop)
    if stop < start:
        raise ValueError(f"stop must be >= start, got start={start}, stop={stop}")
    n = int(round((stop - start) / step)) + 1
    if start + (n - 1) * step > stop + 1e-9 * max(1.0, abs(stop)):
        n -= 1
    return start + step * torch.arange(n, dtype=torch.float64)


def _check_grid(wl, name: str) -> torch.Tensor:
    """``wl`` as a finite, strictly increasing, real 1-D tensor (its own dtype and device)."""
    wl = _checks.as_tensor(wl, name)
    if wl.is_complex() or wl.dtype == torch.bool:
        raise TypeError(f"{name} must hold real wavelengths in nm, got dtype {wl.dtype}")
    _checks.check_ndim(wl, name, 1, "(L,)")
    _checks.check_finite(wl, name)
    if wl.numel() == 0:
        raise ValueError(f"{name} must hold at least one wavelength, got an empty tensor")
    if wl.numel() > 1 and not bool((wl[1:] > wl[:-1]).all()):
        raise ValueError(f"{name} must be strictly increasing, got {wl.tolist()[:8]}...")
    return wl


def _check_dim(x: torch.Tensor, dim: int, name: str) -> int:
    """``dim`` as a non-negative axis index of ``x`` (ValueError naming ``dim`` otherwise)."""
    if isinstance(dim, bool) or not isinstance(dim, int):
        raise TypeError(f"dim must be an int, got {type(dim).__name__}")
    if not -x.ndim <= dim < x.ndim:
        raise ValueError(f"dim must be in [{-x.ndim}, {x.ndim}) for {name} of shape {tuple(x.shape)}, got {dim}")
    return dim % x.ndim


def wavelength_weights_nm(wavelengths_nm: torch.Tensor) -> torch.Tensor:
    r"""Sample widths Δλ (nm) for spectral sums :math:`\sum_\lambda f(\lambda)\,\Delta\lambda`.

    On a uniform grid every width is the step (ISETBio's ``binwidth``); on a non-uniform grid the
    width of a sample is half the distance between its neighbours (the ends take the distance to
    their one neighbour). A single wavelength gets width 1 nm.

    Args:
        wavelengths_nm: strictly increasing wavelengths, nm.

    Returns:
        widths in nm, dtype and device of ``wavelengths_nm``.

    Shape:
        ``(L,)`` -> ``(L,)``.

    Example:
        >>> wavelength_weights_nm(torch.tensor([400.0, 410.0, 430.0])).tolist()
        [10.0, 15.0, 20.0]
    """
    wl = _check_grid(wavelengths_nm, "wavelengths_nm")
    if not wl.is_floating_point():
        wl = wl.to(torch.float64)
    if wl.numel() == 1:
        return torch.ones_like(wl)
    d = wl[1:] - wl[:-1]
    w = torch.empty_like(wl)
    w[0] = d[0]
    w[-1] = d[-1]
    if wl.numel() > 2:
        w[1:-1] = 0.5 * (d[1:] + d[:-1])
    return w


def resample_spectra(
    values: torch.Tensor, table_wavelengths_nm: torch.Tensor, wavelengths_nm: torch.Tensor, *, dim: int = -1
) -> torch.Tensor:
    r"""Linear interpolation of tabulated spectra onto another wavelength grid.

    For a requested wavelength :math:`\lambda` between table samples :math:`\lambda_k \le \lambda \le
    \lambda_{k+1}`:

    .. math:: f(\lambda) = (1 - t)\,f_k + t\,f_{k+1}, \qquad t = \frac{\lambda - \lambda_k}{\lambda_{k+1} - \lambda_k}

    Never extrapolates: a requested wavelength outside the table's range raises ``ValueError``.
    Differentiable with respect to ``values``. The result lives on the device of ``values`` and has
    its dtype; the two grids may be on any device (they are moved to ``values``' device, where the
    index arithmetic runs in float64), so no tensor of ``values``' size ever changes device.

    Args:
        values: tabulated values (floating point), with the wavelength axis at ``dim`` of length ``K``.
        table_wavelengths_nm: ``(K,)`` strictly increasing wavelengths of the table, nm.
        wavelengths_nm: ``(L,)`` strictly increasing wavelengths to interpolate at, nm.
        dim: the wavelength axis of ``values``.

    Returns:
        ``values`` with axis ``dim`` resampled to length ``L``, on ``values``' device and dtype.

    Shape:
        ``(..., K, ...)`` -> ``(..., L, ...)`` (axis ``dim``).

    Raises:
        TypeError: ``values`` is not a floating-point tensor.
        ValueError: a grid is not 1-D, finite and strictly increasing; ``values.shape[dim] != K``;
            ``wavelengths_nm`` reaches outside the table's range.

    Example:
        >>> table = torch.tensor([400.0, 500.0, 600.0], dtype=torch.float64)
        >>> resample_spectra(torch.tensor([0.0, 1.0, 4.0]), table, torch.tensor([450.0, 550.0])).tolist()
        [0.5, 2.5]
    """
    values = _checks.check_tensor(_checks.as_tensor(values, "values"), "values")
    device = values.device
    src = _check_grid(table_wavelengths_nm, "table_wavelengths_nm").to(device=device, dtype=torch.float64)
    dst = _check_grid(wavelengths_nm, "wavelengths_nm").to(device=device, dtype=torch.float64)
    d = _check_dim(values, dim, "values")
    if values.shape[d] != src.numel():
        raise ValueError(
            f"values must have {src.numel()} samples along dim {dim} to match "
            f"table_wavelengths_nm, got shape {tuple(values.shape)}"
        )
    lo, hi = float(src[0]), float(src[-1])
    dst_lo, dst_hi = float(dst[0]), float(dst[-1])
    if dst_lo < lo - _RANGE_SLACK_NM or dst_hi > hi + _RANGE_SLACK_NM:
        raise ValueError(
            f"wavelengths_nm must lie inside the table's range [{lo:g}, {hi:g}] nm, got "
            f"[{dst_lo:g}, {dst_hi:g}] nm (no extrapolation)"
        )
    if src.numel() == 1:
        return values.index_select(d, torch.zeros(dst.numel(), dtype=torch.long, device=device))
    x = dst.clamp(lo, hi)
    idx = (torch.searchsorted(src, x, right=True) - 1).clamp(0, src.numel() - 2)
    t = ((x - src[idx]) / (src[idx + 1] - src[idx])).to(values.dtype)
    v = values.movedim(d, -1)
    out = v[..., idx] * (1 - t) + v[..., idx + 1] * t
    return out.movedim(-1, d)


def _spectral_factor(factor: torch.Tensor, x: torch.Tensor, dim: int) -> torch.Tensor:
    """``factor`` ``(L,)`` reshaped to broadcast along axis ``dim`` of ``x``, in ``x``'s dtype and device."""
    d = _check_dim(x, dim, "x")
    if x.shape[d] != factor.numel():
        raise ValueError(
            f"the spectral axis (dim {dim}) must have {factor.numel()} samples to match "
            f"wavelengths_nm, got shape {tuple(x.shape)}"
        )
    shape = [1] * x.ndim
    shape[d] = factor.numel()
    return factor.to(dtype=x.dtype, device=x.device).reshape(shape)


def energy_to_quanta(x: torch.Tensor, wavelengths_nm: torch.Tensor, dim: int = -3) -> torch.Tensor:
    r"""Energy units to photon units: :math:`q(\lambda) = E(\lambda)\,\lambda/(hc)`.

    The factor :math:`\lambda/(hc)` is computed in float64 and cast to ``x``'s dtype and device.

    Args:
        x: spectral quantity in energy units (W/(sr·m²·nm), W/(m²·nm), J, ...), wavelength axis at ``dim``.
        wavelengths_nm: ``(L,)`` wavelengths, nm (any device).
        dim: spectral axis of ``x``.

    Returns:
        the same quantity in photons (photons/(s·sr·m²·nm), ...), shape, dtype and device of ``x``.

    Shape:
        ``x``: any, with ``x.shape[dim] == L``.

    Units:
        W/(sr·m²·nm) -> photons/(s·sr·m²·nm); hc = 1.98644586e-16 J·nm.

    Example:
        >>> q = energy_to_quanta(torch.ones(1, dtype=torch.float64), torch.tensor([555.0]), dim=0)
        >>> f"{float(q):.4e}"
        '2.7939e+18'
    """
    x = _checks.check_tensor(x, "x")
    wl = _check_grid(wavelengths_nm, "wavelengths_nm").to(torch.float64)
    return x * _spectral_factor(wl / HC_J_NM, x, dim)


def quanta_to_energy(x: torch.Tensor, wavelengths_nm: torch.Tensor, dim: int = -3) -> torch.Tensor:
    r"""Photon units to energy units: :math:`E(\lambda) = q(\lambda)\,hc/\lambda` (inverse of :func:`energy_to_quanta`).

    Args:
        x: spectral quantity in photons (photons/(s·sr·m²·nm), ...), wavelength axis at ``dim``.
        wavelengths_nm: ``(L,)`` wavelengths, nm (any device).
        dim: spectral axis of ``x``.

    Returns:
        the same quantity in energy units (W/(sr·m²·nm), ...), shape, dtype and device of ``x``.

    Shape:
        ``x``: any, with ``x.shape[dim] == L``.

    Units:
        photons/(s·sr·m²·nm) -> W/(sr·m²·nm); hc = 1.98644586e-16 J·nm.

    Example:
        >>> wl = torch.tensor([450.0, 555.0])
        >>> e = torch.tensor([1.0, 2.0], dtype=torch.float64)
        >>> torch.allclose(quanta_to_energy(energy_to_quanta(e, wl, dim=0), wl, dim=0), e)
        True
    """
    x = _checks.check_tensor(x, "x")
    wl = _check_grid(wavelengths_nm, "wavelengths_nm").to(torch.float64)
    return x * _spectral_factor(HC_J_NM / wl, x, dim)


def srgb_decode(v: torch.Tensor) -> torch.Tensor:
    r"""sRGB transfer function (IEC 61966-2-1): encoded value -> linear intensity.

    .. math:: r = v/12.92 \;(v \le 0.04045), \qquad r = \left(\frac{v + 0.055}{1.055}\right)^{2.4} \;\text{otherwise}

    An elementwise transfer function, not colorimetry: it needs no table, which is why it lives here.

    Args:
        v: sRGB-encoded values, nominally in [0, 1] (any shape, floating point).

    Returns:
        linear intensities, shape, dtype and device of ``v``.

    References:
        IEC 61966-2-1:1999, sRGB.

    Example:
        >>> round(float(srgb_decode(torch.tensor(0.5, dtype=torch.float64))), 6)
        0.214041
    """
    if torch.is_grad_enabled() and v.requires_grad:
        lin = v / 12.92
        power = torch.exp(2.4 * torch.log((v.clamp(min=0.04045) + 0.055) / 1.055))  # 2.7x faster than ** 2.4 on CPU
        return torch.where(v <= 0.04045, lin, power)
    # without a graph: the same operations in place on one fresh tensor (fewer passes over memory, same numbers)
    power = v.clamp(min=0.04045).add_(0.055).div_(1.055).log_().mul_(2.4).exp_()
    return torch.where(v <= 0.04045, v / 12.92, power, out=power)


def srgb_encode(r: torch.Tensor) -> torch.Tensor:
    r"""Inverse sRGB transfer function (IEC 61966-2-1): linear intensity -> encoded value.

    .. math:: v = 12.92\,r \;(r \le 0.0031308), \qquad v = 1.055\,r^{1/2.4} - 0.055 \;\text{otherwise}

    The input is clipped to [0, 1] first (out-of-gamut colours are clipped).

    Args:
        r: linear intensities (any shape, floating point).

    Returns:
        sRGB-encoded values in [0, 1], shape, dtype and device of ``r``.

    References:
        IEC 61966-2-1:1999, sRGB.

    Example:
        >>> round(float(srgb_encode(srgb_decode(torch.tensor(0.5, dtype=torch.float64)))), 12)
        0.5
    """
    r = r.clamp(0.0, 1.0)
    lin = r * 12.92
    power = 1.055 * r.clamp(min=0.0031308) ** (1 / 2.4) - 0.055
    return torch.where(r <= 0.0031308, lin, power)
