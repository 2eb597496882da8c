r"""CIE S 026:2018 α-opic quantities: α-opic irradiance (or radiance) and equivalent daylight (D65) illuminance.

For the five photoreceptor types α = s-cone, m-cone, l-cone, rhodopic, melanopic (in that order, on a new last
axis of size 5) with action spectra :math:`s_\alpha(\lambda)` (energy units, peak 1;
:mod:`retinatorch.datasets.cie_s026`):

.. math::

    E_\alpha = \sum_\lambda E_e(\lambda)\, s_\alpha(\lambda)\, \Delta\lambda \quad [\mathrm{W/m^2}],
    \qquad E_e(\lambda) = q(\lambda)\,\frac{hc}{\lambda} \ \text{for photon input,}

    E_{v,\alpha}^{D65} = \frac{E_\alpha}{K_{\alpha,v}^{D65}} \quad [\mathrm{lx}],

with :math:`K_{\alpha,v}^{D65}` the α-opic efficacy of luminous radiation of D65 (the standard's 0.8173,
1.4558, 1.6289, 1.4497, 1.3262 mW/lm, :data:`D65_EFFICACY_MW_PER_LM`), so that D65 of illuminance E lux has
α-opic equivalent daylight illuminance (EDI) E lux for every α.

Units: ``units="quanta"`` (the library's native unit) takes spectral irradiance in photons/(s·m²·nm);
``units="energy"`` takes W/(m²·nm). The sums are linear in the spectrum and carry no solid angle, so a
spectral *radiance* (photons/(s·sr·m²·nm) or W/(sr·m²·nm)) gives α-opic radiance in W/(sr·m²) and
:func:`alpha_opic_edi_lux` then gives the α-opic equivalent daylight (D65) luminance (EDL) in cd/m²
(the same efficacies serve both).

Wavelength sampling: the sums run on the input's own grid with the widths Δλ of
:func:`~retinatorch.spectral.wavelength_weights_nm` (the step on a uniform grid, as
:func:`~retinatorch.colorimetry.luminance_cd_m2` does), the action spectra interpolated linearly onto that
grid. The standard tabulates them from 380 to 780 nm and integrates over that range only: grid points
outside it get zero sensitivity (a spectrum that extends past 780 nm adds nothing there), and a grid that
covers only part of 380–780 nm misses what lies beyond it.

A single wavelength has no spacing to give Δλ, so it needs ``bandwidth_nm=``, the width of the band the sample
stands for: :math:`E_\alpha = E_e(\lambda_0)\, s_\alpha(\lambda_0)\, \Delta\lambda` (CIE S 026's sum over
one band). For monochromatic radiation of irradiance :math:`E` in W/m² (a laser, a line) pass :math:`E` as the
spectrum with ``bandwidth_nm=1.0``: :math:`E_\alpha = E\, s_\alpha(\lambda_0)`. Without it a single
wavelength is a ``ValueError`` (it used to imply Δλ = 1 nm silently, #27 §6); with two or more wavelengths
``bandwidth_nm`` is refused, their widths come from their spacing.

Coarse grids, measured against the 1 nm sums (the 1 nm grid is exact for the table; largest relative
difference over the five α, and the melanopic one):

==========================================  ==============  ===============
spectrum (uniform 380–780 nm grid)          5 nm            10 nm
==========================================  ==============  ===============
CIE D65                                     0.031 % (s)     0.40 % (s); mel 0.20 %
CIE illuminant A (Planck, 2856 K)           0.007 %         0.23 % (s); mel 0.09 %
Gaussian LED, 450 nm, 20 nm FWHM            0.013 %         0.61 % (s); mel 0.21 %
==========================================  ==============  ===============

A narrow band where an action spectrum ends (the s-cone table is 0 from 616 nm) can be far off in relative
terms (16 % of a negligible s-cone irradiance for a 620 nm LED at 5 nm): use 5 nm or finer for such light.
``tests/test_alpha_opic.py`` checks the D65 rows.

Port notes: no ISETBio function computes these (the chapter's ``Fig12_melanopsin.m`` sums a melanopsin
spectrum by hand, see ``examples/07_melanopsin.py``).

References:
    CIE S 026/E:2018 CIE System for Metrology of Optical Radiation for ipRGC-Influenced Responses to Light,
    doi:10.25039/S026.2018 (definitions, action spectra, the D65 efficacies).
    CIE 15:2018 Colorimetry, 4th ed., doi:10.25039/TR.015.2018 (D65, V(λ), K_m = 683 lm/W).
"""

from __future__ import annotations

import torch

from . import _checks
from .constants import HC_J_NM
from .datasets.cie_s026 import ALPHA_OPIC_QUANTITIES, alpha_opic_action_spectra
from .spectral import wavelength_weights_nm

__all__ = [
    "ALPHA_OPIC_QUANTITIES",
    "D65_EFFICACY_MW_PER_LM",
    "UNITS",
    "alpha_opic_weights",
    "alpha_opic_irradiance",
    "alpha_opic_edi_lux",
]

#: α-opic efficacy of luminous radiation of CIE D65, :math:`K_{\alpha,v}^{D65}`, mW/lm, in
#: :data:`ALPHA_OPIC_QUANTITIES` order (CIE S 026:2018, Table 2).
D65_EFFICACY_MW_PER_LM = (0.8173, 1.4558, 1.6289, 1.4497, 1.3262)
#: The spectrum units :func:`alpha_opic_irradiance` accepts: photons/(s·m²·nm) or W/(m²·nm) (per sr for radiance).
UNITS = ("quanta", "energy")


def _spectral_dim(x: torch.Tensor, dim) -> int:
    if isinstance(dim, bool) or not isinstance(dim, int):
        raise TypeError(f"dim must be an int, got {type(dim).__name__}")
    if x.ndim == 0 or not -x.ndim <= dim < x.ndim:
        raise ValueError(
            f"dim must be in [{-max(x.ndim, 1)}, {max(x.ndim, 1)}) for spectrum of shape {tuple(x.shape)}, got {dim}"
        )
    return dim % x.ndim


def alpha_opic_weights(wavelengths_nm, *, units: str = "quanta", bandwidth_nm: float | None = None) -> torch.Tensor:
    r"""Per-wavelength factors ``w`` of the α-opic sums, :math:`E_\alpha = \sum_\lambda w_\alpha(\lambda)\,x(\lambda)`.

    :math:`w_\alpha(\lambda) = s_\alpha(\lambda)\,\Delta\lambda` for energy input and
    :math:`s_\alpha(\lambda)\,\Delta\lambda\,hc/\lambda` for photon input (module docstring), float64, for a layer
    to keep as a buffer.

    Args:
        wavelengths_nm: ``(L,)`` strictly increasing wavelengths, nm (any range: zero weight outside 380–780 nm).
        units: ``"quanta"`` (photons/(s·m²·nm)) or ``"energy"`` (W/(m²·nm)): the units of the spectrum.
        bandwidth_nm: Δλ of a single wavelength, nm: required when ``wavelengths_nm`` holds one wavelength,
            refused otherwise (module docstring).

    Returns:
        float64 CPU tensor: nm for energy input, J·nm (J per photon times nm) for photon input, so that the sum
        over λ of the factors times the spectrum is in W/m² (W/(sr·m²) for a radiance).

    Shape:
        ``(L,)`` -> ``(L, 5)``.

    Raises:
        ValueError: unknown ``units``; ``wavelengths_nm`` not 1-D, finite and strictly increasing; a single
            wavelength without ``bandwidth_nm``, or ``bandwidth_nm`` with two or more.

    Example:
        >>> w = alpha_opic_weights(torch.tensor([490.0]), units="energy", bandwidth_nm=1.0)
        >>> w[0, 4].item()  # the melanopic peak, a band 1 nm wide
        1.0
    """
    _checks.check_choice(units, "units", UNITS)
    wl = _checks.as_tensor(wavelengths_nm, "wavelengths_nm")
    if wl.dtype == torch.bool or not (wl.is_floating_point() or wl.dtype in (torch.int32, torch.int64)):
        raise TypeError(f"wavelengths_nm must hold real wavelengths in nm, got dtype {wl.dtype}")
    _checks.check_ndim(wl, "wavelengths_nm", 1, "(L,)")
    wl = wl.detach().to(device="cpu", dtype=torch.float64)
    s = alpha_opic_action_spectra(wl)  # validates the grid: finite, strictly increasing, not empty
    bandwidth_nm = _checks.check_bandwidth_nm(bandwidth_nm, wl.numel(), "the alpha-opic sums")
    widths = wavelength_weights_nm(wl) if bandwidth_nm is None else torch.full_like(wl, bandwidth_nm)
    w = s * widths[:, None]
    if units == "quanta":
        w = w * (HC_J_NM / wl)[:, None]
    return w


def alpha_opic_irradiance(
    spectrum: torch.Tensor, wavelengths_nm, *, units: str = "quanta", dim: int = -1, bandwidth_nm: float | None = None
):
    r"""α-opic irradiance (W/m²) of spectral irradiance, or α-opic radiance (W/(sr·m²)) of spectral radiance.

    .. math:: E_\alpha = \sum_\lambda E_e(\lambda)\, s_\alpha(\lambda)\, \Delta\lambda

    (module docstring: units, wavelength range, sampling accuracy). Linear, differentiable in ``spectrum``;
    dtype and device follow ``spectrum`` (the factors are computed in float64 and cast).

    Args:
        spectrum: spectral irradiance, photons/(s·m²·nm) (``units="quanta"``) or W/(m²·nm) (``"energy"``), or
            the same per sr (radiance); non-negative and finite, float32 or float64, wavelength axis ``dim``.
        wavelengths_nm: ``(L,)`` strictly increasing wavelengths of ``spectrum``, nm.
        units: ``"quanta"`` or ``"energy"``: the units of ``spectrum``.
        dim: the wavelength axis of ``spectrum``.
        bandwidth_nm: Δλ of a single wavelength, nm (a line of irradiance E W/m²: E as the spectrum and 1.0):
            required when ``wavelengths_nm`` holds one wavelength, refused otherwise (module docstring).

    Returns:
        s-cone, m-cone, l-cone, rhodopic and melanopic irradiance (W/m²) or radiance (W/(sr·m²)) on a new last
        axis; axis ``dim`` is removed.

    Shape:
        ``(..., L, ...)`` (``L`` at ``dim``) -> ``(..., ..., 5)``.

    Raises:
        TypeError: ``spectrum`` is not a float32/float64 tensor; ``dim`` not an int.
        ValueError: unknown ``units``; ``wavelengths_nm`` not 1-D, finite and strictly increasing, or its length
            differs from ``spectrum.shape[dim]``; a single wavelength without ``bandwidth_nm`` (no Δλ to sum
            with), or ``bandwidth_nm`` with two or more; ``spectrum`` holds NaN, infinite or negative values (a
            difference of spectra: take the difference of their α-opic irradiances, the sums are linear).

    Example:
        >>> wl = torch.arange(380.0, 781.0, 5.0)
        >>> flat = torch.full((wl.numel(),), 0.01, dtype=torch.float64)   # 0.01 W/(m²·nm), flat
        >>> [round(v, 3) for v in alpha_opic_irradiance(flat, wl, units="energy").tolist()]
        [0.552, 1.019, 1.196, 0.971, 0.877]
        >>> line = torch.tensor([2.0], dtype=torch.float64)   # a 490 nm line of 2 W/m²
        >>> round(alpha_opic_irradiance(line, [490.0], units="energy", bandwidth_nm=1.0)[4].item(), 6)
        2.0
    """
    _checks.check_choice(units, "units", UNITS)
    x = _checks.check_compute_dtype(_checks.check_tensor(spectrum, "spectrum"), "spectrum")
    d = _spectral_dim(x, dim)
    w = alpha_opic_weights(wavelengths_nm, units=units, bandwidth_nm=bandwidth_nm)
    if x.shape[d] != w.shape[0]:
        raise ValueError(
            f"spectrum must have {w.shape[0]} samples along dim {dim} to match wavelengths_nm, "
            f"got shape {tuple(x.shape)}"
        )
    if _checks.input_checks_enabled() and x.numel():
        _checks.check_finite(x, "spectrum")
        low = float(x.detach().min())
        if low < 0:
            raise ValueError(
                f"spectrum must be >= 0, got minimum {low:.6g} (for a difference of two spectra take the difference "
                "of their alpha-opic irradiances: the sums are linear)"
            )
    return torch.matmul(x.movedim(d, -1), w.to(dtype=x.dtype, device=x.device))


def alpha_opic_edi_lux(
    spectrum: torch.Tensor, wavelengths_nm, *, units: str = "quanta", dim: int = -1, bandwidth_nm: float | None = None
):
    r"""α-opic equivalent daylight (D65) illuminance (lux), or luminance (cd/m²) for a radiance.

    .. math:: E_{v,\alpha}^{D65} = E_\alpha \,/\, K_{\alpha,v}^{D65}

    with :math:`E_\alpha` of :func:`alpha_opic_irradiance` (same arguments, checks and shapes) and
    :math:`K_{\alpha,v}^{D65}` = :data:`D65_EFFICACY_MW_PER_LM` × 1e-3 W/lm: the illuminance of D65 that gives the
    same α-opic irradiance. For D65 itself every one of the five equals its illuminance.

    Args:
        spectrum: spectral irradiance (or radiance), as for :func:`alpha_opic_irradiance`.
        wavelengths_nm: ``(L,)`` wavelengths, nm.
        units: ``"quanta"`` (photons/(s·m²·nm)) or ``"energy"`` (W/(m²·nm)).
        dim: the wavelength axis of ``spectrum``.
        bandwidth_nm: Δλ of a single wavelength, nm, as for :func:`alpha_opic_irradiance`.

    Returns:
        s-cone-, m-cone-, l-cone-opic, rhodopic and melanopic EDI in lux (EDL in cd/m² for a radiance), last axis.

    Shape:
        ``(..., L, ...)`` -> ``(..., ..., 5)``.

    Example:
        >>> wl = torch.arange(380.0, 781.0, 5.0)
        >>> flat = torch.full((wl.numel(),), 0.01, dtype=torch.float64)
        >>> [round(v) for v in alpha_opic_edi_lux(flat, wl, units="energy").tolist()]
        [676, 700, 734, 670, 661]
    """
    e = alpha_opic_irradiance(spectrum, wavelengths_nm, units=units, dim=dim, bandwidth_nm=bandwidth_nm)
    k_w_per_lm = torch.tensor(D65_EFFICACY_MW_PER_LM, dtype=torch.float64) * 1e-3
    return e / k_w_per_lm.to(dtype=e.dtype, device=e.device)
