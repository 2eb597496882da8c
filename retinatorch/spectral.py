r"""Wavelength grids, resampling of tabulated spectra, energy <-> quanta, luminance and CIE XYZ.

Conventions: spectral images are ``(B, L, H, W)`` with ``L`` wavelength samples (the spectral axis
is ``dim=-3`` by default); radiance is in photons/(s·sr·m²·nm), energy radiance in W/(sr·m²·nm).
Spectral integrals are Riemann sums :math:`\sum_\lambda f(\lambda)\,\Delta\lambda` with the sample
widths of :func:`wavelength_weights_nm` (the sampling step on a uniform grid), as ISETBio's
``ieLuminanceFromPhotons`` does.

References:
    CIE 15:2018 Colorimetry, 4th ed., doi:10.25039/TR.015.2018.
    IEC 61966-2-1:1999, sRGB.
"""
from __future__ import annotations

import torch

from . import _checks
from .constants import HC_J_NM, MAX_LUMINOUS_EFFICACY_LM_W

__all__ = [
    "wavelengths_nm",
    "wavelength_weights_nm",
    "resample_spectra",
    "energy_to_quanta",
    "quanta_to_energy",
    "luminance_cd_m2",
    "radiance_to_xyz",
    "xyz_to_linear_srgb",
    "srgb_encode",
    "srgb_decode",
    "radiance_to_srgb",
]

#: Relative slack when checking that a requested grid lies inside a table (float round-off only).
_RANGE_SLACK_NM = 1e-6


def wavelengths_nm(start: float, stop: float, step: float) -> torch.Tensor:
    """A uniform wavelength grid from ``start`` to ``stop`` inclusive.

    Args:
        start: first wavelength in nm.
        stop: last wavelength in nm; included when ``(stop - start)/step`` is a whole number.
        step: spacing in nm (> 0).

    Returns:
        float64 tensor ``(L,)`` of wavelengths in nm.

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


def _check_grid(wl: torch.Tensor, name: str) -> torch.Tensor:
    wl = _checks.as_tensor(wl, name)
    _checks.check_ndim(wl, name, 1, "(L,)")
    _checks.check_finite(wl, name)
    if wl.numel() == 0:
        raise ValueError(f"{name} must hold at least one wavelength, got an empty tensor")
    if wl.numel() > 1 and not bool((wl[1:] > wl[:-1]).all()):
        raise ValueError(f"{name} must be strictly increasing, got {wl.tolist()[:8]}...")
    return wl


def wavelength_weights_nm(wavelengths_nm: torch.Tensor) -> torch.Tensor:
    """Sample widths Δλ (nm) for spectral sums.

    On a uniform grid every width is the step (ISETBio's ``binwidth``); on a non-uniform grid the
    width of a sample is half the distance between its neighbours (the ends take the distance to
    their one neighbour). A single wavelength gets width 1 nm.

    Shape:
        ``(L,)`` -> ``(L,)``.
    """
    wl = _check_grid(wavelengths_nm, "wavelengths_nm")
    if wl.numel() == 1:
        return torch.ones_like(wl)
    d = wl[1:] - wl[:-1]
    w = torch.empty_like(wl)
    w[0] = d[0]
    w[-1] = d[-1]
    if wl.numel() > 2:
        w[1:-1] = 0.5 * (d[1:] + d[:-1])
    return w


def resample_spectra(values: torch.Tensor, table_wavelengths_nm: torch.Tensor,
                     wavelengths_nm: torch.Tensor, *, dim: int = -1) -> torch.Tensor:
    """Linear interpolation of tabulated spectra onto another wavelength grid.

    Never extrapolates: a requested wavelength outside the table's range raises ``ValueError``.
    Differentiable with respect to ``values``.

    Args:
        values: tabulated values, with the wavelength axis at ``dim`` of length ``K``.
        table_wavelengths_nm: ``(K,)`` increasing wavelengths of the table, nm.
        wavelengths_nm: ``(L,)`` wavelengths to interpolate at, nm.
        dim: the wavelength axis of ``values``.

    Returns:
        ``values`` with axis ``dim`` resampled to length ``L`` (dtype of ``values``).
    """
    src = _check_grid(table_wavelengths_nm, "table_wavelengths_nm").to(torch.float64)
    dst = _check_grid(wavelengths_nm, "wavelengths_nm").to(torch.float64)
    values = _checks.check_tensor(_checks.as_tensor(values, "values"), "values")
    if values.shape[dim] != src.numel():
        raise ValueError(f"values must have {src.numel()} samples along dim {dim} to match "
                         f"table_wavelengths_nm, got shape {tuple(values.shape)}")
    lo, hi = float(src[0]), float(src[-1])
    if float(dst[0]) < lo - _RANGE_SLACK_NM or float(dst[-1]) > hi + _RANGE_SLACK_NM:
        raise ValueError(f"wavelengths_nm must lie inside the table's range [{lo:g}, {hi:g}] nm, got "
                         f"[{float(dst[0]):g}, {float(dst[-1]):g}] nm (no extrapolation)")
    if src.numel() == 1:
        return values.index_select(dim, torch.zeros(dst.numel(), dtype=torch.long, device=values.device))
    x = dst.clamp(lo, hi)
    idx = (torch.searchsorted(src, x, right=True) - 1).clamp(0, src.numel() - 2)
    t = (x - src[idx]) / (src[idx + 1] - src[idx])
    v = values.movedim(dim, -1)
    t = t.to(device=v.device, dtype=v.dtype if v.is_floating_point() else torch.float64)
    idx = idx.to(v.device)
    out = v[..., idx] * (1 - t) + v[..., idx + 1] * t
    return out.movedim(-1, dim)


def _spectral_view(wl: torch.Tensor, x: torch.Tensor, dim: int) -> torch.Tensor:
    """``wl`` reshaped to broadcast along axis ``dim`` of ``x``, in ``x``'s dtype and device."""
    d = dim % x.ndim
    if x.shape[d] != wl.numel():
        raise ValueError(f"the spectral axis (dim {dim}) must have {wl.numel()} samples to match "
                         f"wavelengths_nm, got shape {tuple(x.shape)}")
    shape = [1] * x.ndim
    shape[d] = wl.numel()
    return wl.to(dtype=x.dtype, device=x.device).reshape(shape)


def energy_to_quanta(x: torch.Tensor, wavelengths_nm: torch.Tensor, dim: int = -3) -> torch.Tensor:
    r"""Energy units (W, J) to photon counts per second (or photons): :math:`q = E\,\lambda/(hc)`.

    Args:
        x: spectral quantity in energy units, wavelength axis at ``dim``.
        wavelengths_nm: ``(L,)`` wavelengths, nm.
        dim: spectral axis of ``x``.

    Units:
        W/(sr·m²·nm) -> photons/(s·sr·m²·nm); hc = 1.98644586e-16 J·nm.
    """
    wl = _check_grid(wavelengths_nm, "wavelengths_nm")
    return x * (_spectral_view(wl, x, dim) / HC_J_NM)


def quanta_to_energy(x: torch.Tensor, wavelengths_nm: torch.Tensor, dim: int = -3) -> torch.Tensor:
    r"""Photon units to energy units: :math:`E = q\,hc/\lambda` (inverse of :func:`energy_to_quanta`)."""
    wl = _check_grid(wavelengths_nm, "wavelengths_nm")
    return x * (HC_J_NM / _spectral_view(wl, x, dim))


def _weights(wl: torch.Tensor, x: torch.Tensor, dim: int) -> torch.Tensor:
    return _spectral_view(wavelength_weights_nm(wl), x, dim)


def luminance_cd_m2(radiance: torch.Tensor, wavelengths_nm: torch.Tensor, dim: int = -3) -> torch.Tensor:
    r"""Photopic luminance of a spectral radiance image.

    .. math:: Y = 683\,\mathrm{lm/W} \sum_\lambda V(\lambda)\,\frac{hc}{\lambda}\,q(\lambda)\,\Delta\lambda

    with the CIE 1924 photopic :math:`V(\lambda)` from colour-science.

    Args:
        radiance: photons/(s·sr·m²·nm), spectral axis at ``dim`` (``(B, L, H, W)`` by default).
        wavelengths_nm: ``(L,)`` wavelengths in 360–830 nm.

    Returns:
        luminance in cd/m² with the spectral axis removed: ``(B, H, W)``.
    """
    from .datasets.cie import photopic_luminosity

    wl = _check_grid(wavelengths_nm, "wavelengths_nm")
    v = _spectral_view(photopic_luminosity(wl), radiance, dim)
    e = quanta_to_energy(radiance, wl, dim)
    return MAX_LUMINOUS_EFFICACY_LM_W * (e * v * _weights(wl, radiance, dim)).sum(dim)


def radiance_to_xyz(radiance: torch.Tensor, wavelengths_nm: torch.Tensor, dim: int = -3) -> torch.Tensor:
    r"""CIE 1931 2° tristimulus values of a spectral radiance image, Y in cd/m².

    .. math:: (X, Y, Z) = 683 \sum_\lambda (\bar x, \bar y, \bar z)(\lambda)\,E(\lambda)\,\Delta\lambda

    Args:
        radiance: photons/(s·sr·m²·nm), ``(B, L, H, W)`` (spectral axis ``dim``).
        wavelengths_nm: ``(L,)`` in 360–830 nm.

    Returns:
        ``(B, 3, H, W)``: the spectral axis replaced by X, Y, Z.
    """
    from .datasets.cie import cie1931_cmfs

    wl = _check_grid(wavelengths_nm, "wavelengths_nm")
    e = quanta_to_energy(radiance, wl, dim) * _weights(wl, radiance, dim)
    cmf = cie1931_cmfs(wl).to(dtype=radiance.dtype, device=radiance.device)  # (L, 3)
    xyz = torch.tensordot(e.movedim(dim, -1), cmf, dims=([-1], [0]))
    return MAX_LUMINOUS_EFFICACY_LM_W * xyz.movedim(-1, dim)


def xyz_to_linear_srgb(xyz: torch.Tensor, dim: int = -3) -> torch.Tensor:
    """CIE XYZ (Y = 1 for the sRGB white) to linear sRGB (IEC 61966-2-1 matrix, from colour-science)."""
    from .datasets.cie import srgb_rgb_to_xyz_matrix

    m = torch.linalg.inv(srgb_rgb_to_xyz_matrix()).to(dtype=xyz.dtype, device=xyz.device)
    return torch.tensordot(xyz.movedim(dim, -1), m.T, dims=([-1], [0])).movedim(-1, dim)


def srgb_decode(v: torch.Tensor) -> torch.Tensor:
    r"""sRGB transfer function (IEC 61966-2-1): encoded value in [0, 1] -> linear intensity.

    .. math:: r = v/12.92 \;(v \le 0.04045), \quad r = ((v + 0.055)/1.055)^{2.4} \;\text{otherwise}
    """
    lin = v / 12.92
    power = torch.exp(2.4 * torch.log((v.clamp(min=0.04045) + 0.055) / 1.055))   # 2.7x faster than ** 2.4 on CPU
    return torch.where(v <= 0.04045, lin, power)


def srgb_encode(r: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`srgb_decode`: linear intensity -> sRGB-encoded value (input clipped to [0, 1])."""
    r = r.clamp(0.0, 1.0)
    lin = r * 12.92
    power = 1.055 * r.clamp(min=0.0031308) ** (1 / 2.4) - 0.055
    return torch.where(r <= 0.0031308, lin, power)


def radiance_to_srgb(radiance: torch.Tensor, wavelengths_nm: torch.Tensor, *,
                     white_luminance_cd_m2: float | None = None) -> torch.Tensor:
    """Render spectral radiance ``(B, L, H, W)`` to sRGB-encoded ``(B, 3, H, W)`` in [0, 1] for viewing.

    Args:
        white_luminance_cd_m2: luminance mapped to sRGB white; default the image's maximum
            luminance, per image. Out-of-gamut colours are clipped.
    """
    xyz = radiance_to_xyz(radiance, wavelengths_nm)
    if white_luminance_cd_m2 is None:
        scale = xyz[:, 1].flatten(1).amax(1).clamp(min=torch.finfo(xyz.dtype).tiny).reshape(-1, 1, 1, 1)
    else:
        scale = _checks.check_positive_scalar(white_luminance_cd_m2, "white_luminance_cd_m2")
    return srgb_encode(xyz_to_linear_srgb(xyz / scale))
