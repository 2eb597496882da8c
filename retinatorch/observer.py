r"""The individual observer: the CIE 170-1:2006 physiological observer, and the lens, macular and photopigment
densities that vary with age, field size and from person to person (the chapter's Figs. 9 and 10).

CIE 170-1:2006 cone fundamentals at the cornea, in quanta, for cone type :math:`c \in \{L, M, S\}`, field size
:math:`x` (deg) and age :math:`A` (years):

.. math::

    \bar c_q(\lambda) \propto \big(1 - 10^{-D_c(x)\, a_c(\lambda)}\big)\;
        10^{-D_\text{mac}(x)\,\mu(\lambda)\; -\; D_\text{ocul}(\lambda, A)},
    \qquad \bar c_E(\lambda) \propto \lambda\, \bar c_q(\lambda)

each normalised to a peak of 1, with :math:`a_c` the low-density photopigment absorbance of peak 1 (Stockman &
Sharpe 2000), :math:`\mu` the macular pigment density of unit value at 460 nm, and

.. math::

    D_\text{mac}(x) &= 0.485\, e^{-x/6.132} \\
    D_L(x) = D_M(x) &= 0.38 + 0.54\, e^{-x/1.333}, \qquad D_S(x) = 0.30 + 0.45\, e^{-x/1.333} \\
    D_\text{ocul}(\lambda, A) &= D_1(\lambda)\, f(A) + D_2(\lambda), \qquad
    f(A) = \begin{cases} 1 + 0.02\,(A - 32) & 20 \le A \le 60 \\ 1.56 + 0.0667\,(A - 60) & 60 < A \le 80 \end{cases}

(field sizes 1–10°, ages 20–80 years, the standard's ranges; outside them a ``ValueError``). :math:`D_2` is the
age-independent component tabulated by the standard (390–455 nm, zero from 460 nm; cubic spline between the 5 nm
values, as the CIE TC 1-97 computation), and :math:`D_1 = D_\text{ocul}(\lambda, 32) - D_2` with
:math:`D_\text{ocul}(\lambda, 32)` the Stockman, Sharpe & Fach (1999) lens density of a 32-year-old (small pupil).
So age 32 and 2° or 10° give the Stockman & Sharpe (2000) 2° and 10° fundamentals.

As the CIE TC 1-97 computation, the three field-size densities are rounded to three decimals in
:func:`cie2006_fundamentals` (2°: 0.50/0.50/0.40 and 0.35; 10°: 0.38/0.38/0.30 and 0.095); the pure functions
:func:`macular_peak_density_cie2006` and :func:`photopigment_peak_density_cie2006` return the unrounded,
differentiable values. The S-cone fundamental is zero above 615 nm, where the standard does not tabulate it.

Individual observers (:func:`individual_fundamentals`, Asano, Fairchild & Blondé 2016): the ocular media density,
the macular peak density and the three photopigment peak densities are scaled by :math:`1 + \delta/100` and each
photopigment absorbance is shifted along the wavelength axis, :math:`a_c(\lambda) \to a_c(\lambda -
\Delta\lambda_c)` (linear interpolation of :math:`\log_{10} a_c` in the 1 nm table; linear extrapolation of the
log absorbance for the few nm beyond its 390 and 830 nm ends).

Tables: the Stockman–Sharpe log10 absorbances, lens and macular densities shipped in ``data/pigments`` (the
Psychophysics Toolbox files) agree with the CIE 170-1 tables of the CIE TC 1-97 computation to their five
decimals (5e-6), except the L and M log10 absorbances at 661–664 and 671–673 nm, which differ by up to 1.2e-4
(0.03 % in absorbance), as they do from CVRL's own 1 nm table.

References:
    CIE 170-1:2006 Fundamental chromaticity diagram with physiological axes - Part 1. Vienna: CIE.
    Stockman & Sharpe (2000) Vision Res. 40, 1711, doi:10.1016/S0042-6989(00)00021-3.
    Stockman, Sharpe & Fach (1999) Vision Res. 39, 2901, doi:10.1016/S0042-6989(98)00225-9.
    Pokorny, Smith & Lutze (1987) Appl. Opt. 26, 1437, doi:10.1364/AO.26.001437.
    Asano, Fairchild & Blondé (2016) PLoS ONE 11(2), e0145671, doi:10.1371/journal.pone.0145671.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from . import _checks
from .absorption import absorptance
from .datasets._io import read_table
from .datasets.pigments import lens_unit_density
from .spectral import resample_spectra

__all__ = [
    "ObserverDefaults",
    "Observer",
    "lens_age_factor",
    "ocular_density_components",
    "lens_density_cie2006",
    "macular_peak_density_cie2006",
    "photopigment_peak_density_cie2006",
    "cone_log10_absorbance",
    "macular_density_cie2006",
    "individual_fundamentals",
    "cie2006_fundamentals",
    "UNITS",
]


@dataclass(frozen=True)
class ObserverDefaults:
    """The CIE 170-1:2006 observer's constants and ranges (module docstring), in one place."""

    age_years: float = 32.0
    field_size_deg: float = 2.0
    age_range_years: tuple = (20.0, 80.0)
    field_size_range_deg: tuple = (1.0, 10.0)
    # ocular media: f(A) = 1 + slope (A - reference) up to the break, then factor_at_break + slope_after (A - break)
    lens_reference_age_years: float = 32.0
    lens_slope_per_year: float = 0.02
    lens_break_age_years: float = 60.0
    lens_factor_at_break: float = 1.56
    lens_slope_after_break_per_year: float = 0.0667
    # macular pigment peak density 0.485 exp(-x / 6.132), normalised where the table's spectrum is 1
    macular_amplitude: float = 0.485
    macular_field_scale_deg: float = 6.132
    macular_normalisation_nm: float = 460.0
    # photopigment peak optical densities (L, M, S): asymptote + amplitude exp(-x / 1.333)
    photopigment_asymptote: tuple = (0.38, 0.38, 0.30)
    photopigment_amplitude: tuple = (0.54, 0.54, 0.45)
    photopigment_field_scale_deg: float = 1.333
    density_decimals: int = 3
    s_cone_limit_nm: float = 615.0


OBSERVER = ObserverDefaults()
#: The ``units`` :func:`cie2006_fundamentals` takes.
UNITS = ("energy", "quanta")
#: Names an :class:`Observer` may make learnable (the optics' lens, the sampler's pigments).
LEARNABLE = ("lens_density", "macular_peak_density", "peak_optical_density", "lambda_max_shift_nm")


def _scalar_tensor(value, name: str) -> torch.Tensor:
    t = _checks.as_tensor(value, name, dtype=torch.float64)
    if t.ndim != 0:
        raise ValueError(f"{name} must be a scalar, got shape {tuple(t.shape)}")
    if not bool(torch.isfinite(t)):
        raise ValueError(f"{name} must be finite, got {float(t.detach())}")
    return t


def lens_age_factor(age_years, defaults: ObserverDefaults = OBSERVER) -> torch.Tensor:
    r"""The CIE 170-1 age factor :math:`f(A)` of the age-dependent ocular media density :math:`D_1`.

    .. math:: f(A) = 1 + 0.02\,(A - 32)\ (20 \le A \le 60), \qquad 1.56 + 0.0667\,(A - 60)\ (60 < A \le 80)

    Args:
        age_years: the observer's age A, years (a number or a scalar tensor; differentiable).

    Returns:
        ``()`` float64 tensor (1 at 32 years, 1.56 at 60, 2.894 at 80).

    Raises:
        ValueError: an age outside the standard's 20–80 years, or not finite.

    Example:
        >>> import retinatorch as rt
        >>> [round(float(rt.observer.lens_age_factor(a)), 4) for a in (20, 32, 60, 80)]
        [0.76, 1.0, 1.56, 2.894]
    """
    a = _scalar_tensor(age_years, "age_years")
    lo, hi = defaults.age_range_years
    if not lo <= float(a.detach()) <= hi:
        raise ValueError(
            f"age_years must lie in [{lo:g}, {hi:g}] years (the range of the CIE 170-1 lens formula), got "
            f"{float(a.detach()):g}"
        )
    young = 1 + defaults.lens_slope_per_year * (a - defaults.lens_reference_age_years)
    old = defaults.lens_factor_at_break + defaults.lens_slope_after_break_per_year * (a - defaults.lens_break_age_years)
    return torch.where(a <= defaults.lens_break_age_years, young, old)


def ocular_density_components(wavelengths_nm) -> torch.Tensor:
    """The two CIE 170-1 ocular media density components ``(2, L)`` (float64): the age-dependent :math:`D_1` and the
    age-independent :math:`D_2` (module docstring); :math:`D_1 + D_2` is the Stockman, Sharpe & Fach (1999) lens
    density (``data/pigments/lens_density_stockman1999.csv``). Wavelengths within 390–830 nm.

    Example:
        >>> import torch, retinatorch as rt
        >>> d1, d2 = rt.observer.ocular_density_components(torch.tensor([400.0, 500.0]))
        >>> [round(v, 4) for v in (d1 + d2).tolist()], round(float(d2[0]), 6), abs(float(d2[1])) < 1e-12
        ([1.7649, 0.1537], 1.103063, True)
    """
    from scipy.interpolate import InterpolatedUnivariateSpline

    wl = _checks.as_tensor(wavelengths_nm, "wavelengths_nm", dtype=torch.float64).flatten()
    total = lens_unit_density(wl)  # raises outside 390-830 nm
    t = read_table("pigments/ocular_density_age_independent_cie2006.csv")
    x, y = t["wavelength_nm"], t["density"]
    pad = np.arange(x[-1] + 5.0, 830.0 + 2.5, 5.0)  # zero from 460 nm (the standard's table ends at 455 nm)
    spline = InterpolatedUnivariateSpline(np.concatenate([x, pad]), np.concatenate([y, np.zeros_like(pad)]), k=3)
    d2 = torch.as_tensor(spline(wl.detach().cpu().numpy()), dtype=torch.float64).to(wl.device)
    return torch.stack([total - d2, d2])


def lens_density_cie2006(wavelengths_nm, age_years=None, defaults: ObserverDefaults = OBSERVER) -> torch.Tensor:
    """Optical density of the lens and ocular media ``(L,)`` (float64) of an observer of ``age_years`` (CIE 170-1,
    module docstring; None: 32 years, where it is the Stockman, Sharpe & Fach 1999 density). Differentiable in a
    tensor age.

    Example:
        >>> import torch, retinatorch as rt
        >>> round(float(rt.observer.lens_density_cie2006(torch.tensor([400.0]), 80)[0]), 4)  # 0.661837·2.894 + 1.103063
        3.0184
    """
    age = defaults.age_years if age_years is None else age_years
    d1, d2 = ocular_density_components(wavelengths_nm)
    return d1 * lens_age_factor(age, defaults) + d2


def _field_size(field_size_deg, defaults: ObserverDefaults) -> torch.Tensor:
    x = _scalar_tensor(field_size_deg, "field_size_deg")
    lo, hi = defaults.field_size_range_deg
    if not lo <= float(x.detach()) <= hi:
        raise ValueError(
            f"field_size_deg must lie in [{lo:g}, {hi:g}] deg (the range of the CIE 170-1 field-size formulas), "
            f"got {float(x.detach()):g}"
        )
    return x


def macular_peak_density_cie2006(field_size_deg, defaults: ObserverDefaults = OBSERVER) -> torch.Tensor:
    r"""Macular pigment peak optical density (at 460 nm) for a centred field of ``field_size_deg`` (1–10°):
    :math:`0.485\, e^{-x/6.132}` (CIE 170-1; unrounded, differentiable). ``()`` float64.

    Example:
        >>> import retinatorch as rt
        >>> [round(float(rt.observer.macular_peak_density_cie2006(x)), 4) for x in (2.0, 10.0)]
        [0.35, 0.095]
    """
    x = _field_size(field_size_deg, defaults)
    return defaults.macular_amplitude * torch.exp(-x / defaults.macular_field_scale_deg)


def photopigment_peak_density_cie2006(field_size_deg, defaults: ObserverDefaults = OBSERVER) -> torch.Tensor:
    r"""Peak optical densities ``(3,)`` (L, M, S; float64) of the photopigments for a centred field of
    ``field_size_deg`` (1–10°): :math:`0.38 + 0.54\, e^{-x/1.333}` (L, M) and :math:`0.30 + 0.45\, e^{-x/1.333}` (S)
    (CIE 170-1; unrounded, differentiable).

    Example:
        >>> import retinatorch as rt
        >>> [round(v, 3) for v in rt.observer.photopigment_peak_density_cie2006(2.0).tolist()]
        [0.5, 0.5, 0.4]
    """
    x = _field_size(field_size_deg, defaults)
    a = torch.tensor(defaults.photopigment_asymptote, dtype=torch.float64, device=x.device)
    b = torch.tensor(defaults.photopigment_amplitude, dtype=torch.float64, device=x.device)
    return a + b * torch.exp(-x / defaults.photopigment_field_scale_deg)


def cone_log10_absorbance(wavelengths_nm, lambda_max_shift_nm=None) -> torch.Tensor:
    r"""L, M, S log10 photopigment absorbance (peak 0) ``(..., 3, L)`` (float64), each shifted along the wavelength
    axis by ``lambda_max_shift_nm`` ``(..., 3)`` (nm; positive moves λmax to longer wavelengths, as Asano et al.
    2016): :math:`\log_{10} a_c(\lambda - \Delta\lambda_c)`.

    Linear interpolation of the 1 nm Stockman–Sharpe table (``data/pigments/cone_log10_absorbance_stockman2000.csv``;
    with no shift this is :func:`retinatorch.datasets.pigments.cone_absorbance`); beyond the table's 390 and 830 nm
    ends the log absorbance is extrapolated linearly from its last two samples. Differentiable in the shift (its
    derivative is piecewise constant between the table's samples).

    Args:
        wavelengths_nm: ``(L,)`` within 390–830 nm.
        lambda_max_shift_nm: ``(..., 3)`` shifts, nm (None: no shift).

    Raises:
        ValueError: wavelengths outside 390–830 nm, shifts not finite or without a last axis of 3.

    Example:
        >>> import torch, retinatorch as rt
        >>> a = rt.observer.cone_log10_absorbance(torch.tensor([560.0, 562.0]), torch.tensor([2.0, 0.0, 0.0]))
        >>> bool(torch.isclose(a[0, 1], rt.observer.cone_log10_absorbance(torch.tensor([560.0]))[0, 0]))
        True
    """
    table = read_table("pigments/cone_log10_absorbance_stockman2000.csv")
    wl = _checks.as_tensor(wavelengths_nm, "wavelengths_nm", dtype=torch.float64).flatten()
    dev = wl.device
    if lambda_max_shift_nm is None:
        shift = torch.zeros(3, dtype=torch.float64, device=dev)
    else:
        shift = _checks.as_tensor(lambda_max_shift_nm, "lambda_max_shift_nm", dtype=torch.float64).to(dev)
    if shift.ndim == 0 or shift.shape[-1] != 3:
        raise ValueError(f"lambda_max_shift_nm must have a last axis of 3 (L, M, S), got shape {tuple(shift.shape)}")
    if not bool(torch.isfinite(shift).all()):
        raise ValueError("lambda_max_shift_nm must be finite")
    x_tab = torch.as_tensor(table["wavelength_nm"], dtype=torch.float64, device=dev)
    lo, hi = float(x_tab[0]), float(x_tab[-1])
    if wl.numel() and (float(wl.min()) < lo or float(wl.max()) > hi):
        raise ValueError(
            f"wavelengths_nm must lie within the absorbance table's {lo:g}-{hi:g} nm, got "
            f"[{float(wl.min()):g}, {float(wl.max()):g}]"
        )
    y_tab = torch.as_tensor(table.matrix(["L", "M", "S"]).T.copy(), dtype=torch.float64, device=dev)  # (3, K)
    x = wl - shift[..., None]  # (..., 3, L)
    k = torch.searchsorted(x_tab, x.detach().contiguous(), right=True) - 1
    k = k.clamp(0, x_tab.numel() - 2)
    frac = (x - x_tab[k]) / (x_tab[k + 1] - x_tab[k])  # outside [0, 1] beyond the ends: linear extrapolation
    rows = y_tab.expand(*x.shape[:-1], -1)
    y0 = torch.gather(rows, -1, k)
    y1 = torch.gather(rows, -1, k + 1)
    return y0 + frac * (y1 - y0)


def macular_density_cie2006(wavelengths_nm, defaults: ObserverDefaults = OBSERVER) -> torch.Tensor:
    """Macular pigment density spectrum ``(L,)`` (float64) of unit value at 460 nm (CIE 170-1's normalisation: the
    Bone et al. 1992 table divided by its 460 nm value). Wavelengths within 390–830 nm."""
    t = read_table("pigments/macular_density_bone1992.csv")
    x = torch.as_tensor(t["wavelength_nm"])
    y = torch.as_tensor(t["density"])
    wl = _checks.as_tensor(wavelengths_nm, "wavelengths_nm", dtype=torch.float64).flatten()
    ref = resample_spectra(y, x, torch.tensor([defaults.macular_normalisation_nm], dtype=torch.float64))
    return resample_spectra(y, x, wl.cpu()).to(wl.device) / ref


def _batch_param(value, name: str, default, size: int | None) -> torch.Tensor:
    t = _checks.as_tensor(default if value is None else value, name, dtype=torch.float64)
    if size is not None and (t.ndim == 0 or t.shape[-1] != size):
        raise ValueError(f"{name} must have a last axis of {size} (L, M, S), got shape {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} must be finite")
    return t


def _peak(values: torch.Tensor) -> torch.Tensor:
    """Peak ``(...)`` of curves ``(..., K)`` on a uniform grid: the largest value of the local cubics (4-point Lagrange)
    through the largest sample and its neighbours, over the two intervals beside it (CVRL normalises on a spline
    interpolated 0.1 nm grid; a parabola overshoots the flat-topped S peak by 3e-5)."""
    n = values.shape[-1]
    k = values.argmax(-1, keepdim=True).clamp(2, n - 3)
    pts = torch.gather(values, -1, k + torch.arange(-2, 3, device=values.device))  # (..., 5): samples k-2 .. k+2
    t = torch.linspace(0.0, 1.0, 101, dtype=values.dtype, device=values.device)

    def lagrange(p0, p1, p2, p3, x):  # the cubic through (-1, p0), (0, p1), (1, p2), (2, p3), at x
        return (
            -p0 * x * (x - 1) * (x - 2) / 6
            + p1 * (x + 1) * (x - 1) * (x - 2) / 2
            - p2 * (x + 1) * x * (x - 2) / 2
            + p3 * (x + 1) * x * (x - 1) / 6
        )

    left = lagrange(*(pts[..., i, None] for i in range(4)), t)  # interval [k-1, k]
    right = lagrange(*(pts[..., i, None] for i in range(1, 5)), t)  # interval [k, k+1]
    return torch.maximum(torch.cat([left, right], -1).amax(-1), values.amax(-1))


def individual_fundamentals(
    wavelengths_nm,
    *,
    age_years=None,
    field_size_deg=None,
    lens_density_scale=1.0,
    macular_density_scale=1.0,
    photopigment_density_scale=(1.0, 1.0, 1.0),
    lambda_max_shift_nm=(0.0, 0.0, 0.0),
    units: str = "energy",
    round_densities: bool = True,
    defaults: ObserverDefaults = OBSERVER,
) -> torch.Tensor:
    r"""Cone fundamentals of individual observers (Asano, Fairchild & Blondé 2016, on the CIE 170-1 observer).

    .. math::

        \bar c_q(\lambda) \propto \big(1 - 10^{-s_c D_c(x)\, a_c(\lambda - \Delta\lambda_c)}\big)\;
            10^{-s_\text{mac} D_\text{mac}(x)\,\mu(\lambda) - s_\text{lens} D_\text{ocul}(\lambda, A)}

    (module docstring; :math:`s = 1 + \delta/100` in the paper's percentages), each normalised to a peak of 1
    (found on the table's 1 nm grid, refined by local cubics through the largest sample and its neighbours).

    Args:
        wavelengths_nm: ``(L,)`` within 390–830 nm.
        age_years: 20–80 years (None: 32).
        field_size_deg: 1–10° (None: 2°).
        lens_density_scale: ``()`` or ``(B,)`` factor of the ocular media density (>= 0).
        macular_density_scale: ``()`` or ``(B,)`` factor of the macular peak density (>= 0).
        photopigment_density_scale: ``(3,)`` or ``(B, 3)`` factors of the L, M, S peak optical densities (>= 0).
        lambda_max_shift_nm: ``(3,)`` or ``(B, 3)`` shifts of the L, M, S absorbances, nm.
        units: ``"energy"`` (per unit energy) or ``"quanta"`` (per photon).
        round_densities: round the field-size densities to three decimals, as the CIE TC 1-97 computation.

    Returns:
        ``(3, L)`` or ``(B, 3, L)`` float64 (rows L, M, S), or the dtype of a floating-point ``wavelengths_nm``
        tensor. Differentiable in tensor arguments.

    Raises:
        ValueError: an age, field size or wavelength outside its range, a negative scale, a bad ``units``.

    Example:
        >>> import torch, retinatorch as rt
        >>> wl = rt.wavelengths_nm(400, 700, 10)
        >>> lms = rt.observer.individual_fundamentals(wl, lambda_max_shift_nm=torch.tensor([[2.0, 0, 0], [-2.0, 0, 0]]))
        >>> lms.shape
        torch.Size([2, 3, 31])
    """
    if not isinstance(units, str) or units not in UNITS:
        raise ValueError(f"units must be one of {list(UNITS)}, got {units!r}")
    out_dtype = (
        wavelengths_nm.dtype
        if isinstance(wavelengths_nm, torch.Tensor) and wavelengths_nm.is_floating_point()
        else torch.float64
    )
    wl = _checks.as_tensor(wavelengths_nm, "wavelengths_nm", dtype=torch.float64).flatten()
    age = defaults.age_years if age_years is None else age_years
    field = defaults.field_size_deg if field_size_deg is None else field_size_deg
    f_age = lens_age_factor(age, defaults)
    d_mac = macular_peak_density_cie2006(field, defaults)
    d_pig = photopigment_peak_density_cie2006(field, defaults)
    if round_densities:
        scale = 10.0**defaults.density_decimals
        d_mac = torch.round(d_mac * scale) / scale
        d_pig = torch.round(d_pig * scale) / scale
    s_lens = _batch_param(lens_density_scale, "lens_density_scale", None, None)
    s_mac = _batch_param(macular_density_scale, "macular_density_scale", None, None)
    s_pig = _batch_param(photopigment_density_scale, "photopigment_density_scale", None, 3)
    shift = _batch_param(lambda_max_shift_nm, "lambda_max_shift_nm", None, 3)
    for name, t in (("lens_density_scale", s_lens), ("macular_density_scale", s_mac)):
        if t.ndim > 1:
            raise ValueError(f"{name} must be a scalar or (B,), got shape {tuple(t.shape)}")
    for name, t in (("photopigment_density_scale", s_pig), ("lambda_max_shift_nm", shift)):
        if t.ndim > 2:
            raise ValueError(f"{name} must be (3,) or (B, 3), got shape {tuple(t.shape)}")
    for name, t in (
        ("lens_density_scale", s_lens),
        ("macular_density_scale", s_mac),
        ("photopigment_density_scale", s_pig),
    ):
        if bool((t < 0).any()):
            raise ValueError(f"{name} must be >= 0 (a density cannot be negative), got {t.min().item():g}")
    batch = torch.broadcast_shapes(s_lens.shape, s_mac.shape, s_pig.shape[:-1], shift.shape[:-1])
    table_wl = torch.as_tensor(read_table("pigments/lens_density_stockman1999.csv")["wavelength_nm"])

    def fundamentals(grid: torch.Tensor) -> torch.Tensor:
        d1, d2 = ocular_density_components(grid)
        ocular = d1 * f_age + d2  # (L,)
        mac = macular_density_cie2006(grid, defaults)
        log_a = cone_log10_absorbance(grid, shift)  # (..., 3, L)
        absorbed = absorptance((d_pig * s_pig)[..., None], 10.0**log_a)
        filt = -(d_mac * s_mac)[..., None, None] * mac - s_lens[..., None, None] * ocular
        q = absorbed * 10.0**filt
        q = q.expand(*batch, 3, grid.numel()) if batch else q.reshape(3, grid.numel())
        if units == "energy":
            q = q * grid
        s_zero = grid > defaults.s_cone_limit_nm
        return torch.cat(
            [q[..., :2, :], torch.where(s_zero, torch.zeros_like(q[..., 2, :]), q[..., 2, :])[..., None, :]], -2
        )

    on_table = fundamentals(table_wl)
    out = fundamentals(wl)
    peak = torch.maximum(_peak(on_table), out.amax(-1)) if wl.numel() else _peak(on_table)
    return (out / peak[..., None]).to(out_dtype)


def cie2006_fundamentals(wavelengths_nm, *, age_years=32, field_size_deg=2.0, units: str = "energy") -> torch.Tensor:
    r"""The CIE 170-1:2006 physiological observer's L, M, S cone fundamentals ``(3, L)``, each of peak 1 (module
    docstring).

    Lens and ocular media density vary with age (20–80 years), macular and photopigment densities with the field
    size (1–10°). At 32 years and 2° or 10° they are the Stockman & Sharpe (2000) fundamentals (colour-science's
    ``"Stockman & Sharpe 2 Degree Cone Fundamentals"`` and ``"... 10 Degree ..."``).

    Args:
        wavelengths_nm: ``(L,)`` within 390–830 nm.
        age_years: the observer's age, years.
        field_size_deg: the diameter of the centred field, degrees.
        units: ``"energy"`` (sensitivity per unit radiant energy, as the standard's tables) or ``"quanta"``.

    Returns:
        ``(3, L)`` rows L, M, S; float64, or the dtype of a floating-point ``wavelengths_nm`` tensor.

    Raises:
        ValueError: an age outside 20–80 years, a field size outside 1–10°, wavelengths outside 390–830 nm, or
            ``units`` not ``"energy"``/``"quanta"``.

    Example:
        >>> import retinatorch as rt
        >>> lms = rt.cie2006_fundamentals(rt.wavelengths_nm(390, 830, 1), age_years=32, field_size_deg=2.0)
        >>> lms.shape, [round(float(v), 4) for v in lms.amax(-1)]
        (torch.Size([3, 441]), [1.0, 1.0, 1.0])
    """
    return individual_fundamentals(wavelengths_nm, age_years=age_years, field_size_deg=field_size_deg, units=units)


@dataclass(frozen=True)
class Observer:
    """An individual observer for the front end (:meth:`retinatorch.FrontEnd.human` ``observer=``): the lens,
    macular pigment and photopigments relative to the standard ones.

    In the front end each cone's macular and photopigment densities follow its own eccentricity
    (:class:`~retinatorch.ConeMosaicSampling`), so an observer scales them rather than giving a field size.

    Attributes:
        age_years: None (the optics' Stockman & Sharpe lens, = the CIE 170-1 lens at 32 years) or 20–80 years: the
            CIE 170-1 ocular media density at that age (:func:`lens_density_cie2006`).
        lens_density_scale: factor of the ocular media density (the optics' ``lens_density``), >= 0.
        macular_density_scale: factor of the macular pigment peak density (the sampler's
            ``macular_peak_density``), >= 0.
        photopigment_density_scale: factors of the L, M, S peak optical densities (the sampler's
            ``peak_optical_density``), >= 0.
        lambda_max_shift_nm: shifts of the L, M, S absorbances along the wavelength axis, nm.
        learnable: names among ``("lens_density", "macular_peak_density", "peak_optical_density",
            "lambda_max_shift_nm")`` the front end makes ``nn.Parameter`` s.

    Example:
        >>> Observer(age_years=60, macular_density_scale=1.365).photopigment_density_scale
        (1.0, 1.0, 1.0)
    """

    age_years: float | None = None
    lens_density_scale: float = 1.0
    macular_density_scale: float = 1.0
    photopigment_density_scale: tuple = (1.0, 1.0, 1.0)
    lambda_max_shift_nm: tuple = (0.0, 0.0, 0.0)
    learnable: tuple = ()

    def __post_init__(self):
        if self.age_years is not None:
            lens_age_factor(self.age_years)  # raises outside the formula's range
        for name in ("lens_density_scale", "macular_density_scale"):
            v = getattr(self, name)
            if isinstance(v, (bool, str)) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"Observer.{name} must be a finite number >= 0 (a density scale), got {v!r}")
        for name, nonneg in (("photopigment_density_scale", True), ("lambda_max_shift_nm", False)):
            v = getattr(self, name)
            try:
                items = tuple(float(x) for x in v)
            except (TypeError, ValueError):
                raise TypeError(f"Observer.{name} must be three numbers (L, M, S), got {v!r}") from None
            if len(items) != 3 or not all(math.isfinite(x) for x in items) or (nonneg and min(items) < 0):
                bound = "finite and >= 0" if nonneg else "finite"
                raise ValueError(f"Observer.{name} must be three {bound} numbers (L, M, S), got {v!r}")
            object.__setattr__(self, name, items)
        learnable = (self.learnable,) if isinstance(self.learnable, str) else tuple(self.learnable)
        for name in learnable:
            _checks.check_choice(name, "Observer.learnable", LEARNABLE)
        object.__setattr__(self, "learnable", learnable)
