r"""Rhodopsin and the :class:`RodSampling` layer: retinal irradiance -> rod excitations.

Rod quantal efficiency (isomerisations per photon at the retina, lens excluded: the optics applies it):

.. math::

    q_n(\lambda) = \eta\,\big(1 - 10^{-D\,a(\lambda)}\big)\;10^{-M(e_n)\,\mu(\lambda)}

with :math:`\eta = 2/3` (as the cones; Psychtoolbox's ``LivingHumanRod`` 'Generic' quantal efficiency), :math:`a` the
Govardovskii et al. (2000) A1 template (α and β bands) at :math:`\lambda_\max = 494.86` nm (fitted to V′(λ), below),
axial optical density :math:`D = 0.333` (Psychtoolbox ``LivingHumanRod``), and the macular pigment of the cones' sampler
(:func:`~retinatorch.mosaic.macular_density`, the Lorentzian fit to Putnam & Bland 2014, unit-peak spectrum
:math:`\mu`). The macular pigment lies in the Henle fibre layer in front of every photoreceptor at its location, so it
filters the rods as the cones; Psychtoolbox's ``LivingHumanRod`` also includes it (its CIE field-size density). Rods
start outside the 0.35 mm rod-free zone (0.62°), where it is already below its peak (0.29 at 0.62°, 0.10 at 2°, 0.012 at
10°); ``vary_macular=False`` leaves it out (then every rod has the same spectrum: rank 1).

Scotopic fit (#27 §7; :func:`rod_corneal_sensitivity`, reproduced by ``tools/fit_rod_scotopic.py``). At the cornea,
in energy units, each normalised to its peak:

.. math::

    S(\lambda) \propto \lambda\,10^{-D_\mathrm{ocul}(\lambda, A)}\,\big(1 - 10^{-0.333\,a(\lambda;\,494.86)}\big),
    \qquad A = 30\ \text{years}

with :math:`D_\mathrm{ocul}` the CIE 170-1 ocular media density (:func:`retinatorch.observer.lens_density_cie2006`;
A = 32 is the optics' Stockman, Sharpe & Fach 1999 lens), against colour-science's CIE 1951 V′(λ), a peripheral
function (Wald's 1945 small target in the periphery, Crawford's 1949 20° field; observers under 30), so without the
macular pigment. D stays at Psychtoolbox's 0.333; λmax and A minimise the largest :math:`|S - V'|` over 420–620 nm
within the physiological box :data:`SCOTOPIC_FIT_BOUNDS` (λmax 493–507 nm, A 20–30 years). Result: λmax 494.86 nm
(human rod MSP 496.3 ± 2.3 nm, Dartnall, Bowmaker & Mollon 1983), A at the box's edge (30 years), a residual of
0.076 of peak (S above V′ at 466 and 545 nm, equal), RMS 0.043; the same 0.076 over 400–700 nm.

The issue asks for 0.03 of peak; the physiology cannot reach it. Max :math:`|S - V'|` over 420–620 nm (also the
max over 400–700 nm):

====================================================  ==============  ======
model                                                 max (where)     RMS
====================================================  ==============  ======
before #27: 495 nm, D 0.333, 32-year lens             0.081 (545 nm)  0.043
shipped: D 0.333 held, λmax 494.86 nm, 30-year lens   0.076 (466 nm)  0.043
the shipped pigment behind the optics' 32-year lens   0.079 (545 nm)  0.042
D 0.333 and the optics' 32-year lens (λmax 494.6)     0.074 (466 nm)  0.041
D 0.333, least squares (λmax 493.7 nm)                0.089 (466 nm)  0.041
D fitted too (496.13 nm, D 0.2, 30-year lens)         0.056 (476 nm)  0.031
the fit at D 0.25 (λmax 495.6 nm)                     0.063 (476 nm)  0.035
the fit at D 0.5 (λmax 493.4 nm)                      0.102 (465 nm)  0.059
D fitted, least squares                               0.067 (476 nm)  0.029
D fitted, macular pigment 0.019 (Wald's 8°)           0.051 (476 nm)  0.027
D fitted, macular pigment 0.030 (Crawford's field)    0.047 (476 nm)  0.025
D fitted, Lamb (1995) template                        0.051 (549 nm)  0.029
unphysiological: D 0.001, lens factor f 0.57          0.033 (552 nm)  0.021
unphysiological: D 0.001, f 0.49, macular 0.05        0.025 (445 nm)  0.015
====================================================  ==============  ======

Why: V′ is narrower than rhodopsin seen through any lens. Both flanks of S lie above V′ with the peaks matched; a
lower D narrows the absorptance, and so a fit of D goes to the box's lower edge; a denser lens cuts the blue flank,
and so the age goes to the upper edge, against V′'s young observers. Below 0.03 needs no self-screening (D → 0)
with a lens of 57% of the 32-year age-dependent density (the CIE 170-1 formula's value near 10 years, below its
range; 0.76 at 20), or far more macular pigment than V′'s periphery has. The residual is the template's shape, not
its parameters.

The trade, and why D is held: the full fit (D 0.2) gains 0.020 of peak in shape but lowers the rods' excitations by
31.0–38.5% across 420–700 nm (−32.7% for D65, −32.6% for illuminant A), since the thinner pigment absorbs less,
and moves the absolute rate away from Makous's calibration of about 4.3 R* per rod per second per scotopic troland:
at 507 nm through a 1 mm² pupil (the optics' 17.19 mm focal length and 32-year lens), a 1.78 µm rod at 10° gets
3.16 R*/s with D 0.333 and 2.18 with D 0.2 (4.82 and 3.33 for the 2.2 µm rods from 15°). With D held, the change
from 495 nm is small: rod excitations change by −1.5% to +0.3% across 420–700 nm (−0.13% for D65, −0.26% for
illuminant A, behind the 32-year lens at 10°). In log10 units, over 400–700 nm: max 0.189 at 400 nm (V′ above S:
V′'s lens is clearer still) and RMS 0.055, against 0.211 and 0.055 before; over 420–680 nm: max 0.075 (680 nm),
against 0.079. The CIE S 026 rhodopic action spectrum equals V′ to 5e-8 and gives the same numbers.

Sampling (as :class:`~retinatorch.mosaic.ConeMosaicSampling`, one receptor type):

.. math:: n_k = t\,A_k \sum_\lambda (E_\lambda * \Pi_k)(x_k)\,q_k(\lambda)\,\Delta\lambda

the quantal efficiencies factored by SVD, :math:`q_k(\lambda) \approx \sum_{r<R} a_{kr} v_r(\lambda)` (R the
smallest rank whose relative Frobenius residual is below ``qe_rank_tolerance``; 1 without the macular pigment),
then R images :math:`\sum_\lambda v_r \Delta\lambda E_\lambda` sampled by each rod's aperture (pillbox or
Gaussian, sunflower points read bilinearly, one CSR matrix), or by ``grid_sample`` with eye movements.
Noise: ``"poisson"`` (exact counts, gradient of the mean) or ``"gaussian"`` (μ + √μ ε), as for cones.

References:
    Govardovskii, Fyhrquist, Reuter, Kuzmin & Donner (2000) In search of the visual pigment template. Vis.
    Neurosci. 17, 509, doi:10.1017/S0952523800174036.
    CIE (1951) scotopic luminous efficiency; CIE 15:2018, doi:10.25039/TR.015.2018.
    Stockman, Sharpe & Fach (1999) Vision Res. 39, 2901, doi:10.1016/S0042-6989(98)00225-9.
    CIE 170-1:2006 (the ocular media density with age; :mod:`retinatorch.observer`).
    Dartnall, Bowmaker & Mollon (1983) Proc. R. Soc. Lond. B 220, 115, doi:10.1098/rspb.1983.0005 (rod λmax).
    Lamb (1995) Vision Res. 35, 3083, doi:10.1016/0042-6989(95)00114-F.
    Psychtoolbox ``DefaultPhotoreceptors('LivingHumanRod')``; ISETBio ``s_humanRodAbsorptions`` (2.2 µm rods).

Example:
    >>> import torch, retinatorch as rt
    >>> cones = rt.ConeMosaic.generate(size_deg=0.2, center_deg=(10.0, 0.0))
    >>> rods = rt.RodMosaic.generate(cones)
    >>> wl = rt.wavelengths_nm(400, 700, 10)
    >>> s = rt.RodSampling(rods, wavelengths_nm=wl, pixel_size_deg=0.25 / 32)
    >>> s(torch.full((2, wl.numel(), 32, 32), 1e15, dtype=torch.float64)).shape == (2, rods.n_rods)
    True
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from .. import _checks, diskcache
from .._cache import DerivedCache, DerivedStateMixin
from ..datasets.pigments import macular_unit_density
from ..grid import pixel_coordinates
from ..memory import check_memory
from ..observer import lens_density_cie2006
from ..spectral import wavelength_weights_nm
from .density import mm_per_deg
from .pigment import PIGMENT, macular_density
from .rods import RodMosaic
from .sampling import (
    NOISE,
    ConeMosaicSamplingDefaults,
    aperture_points,
    bilinear_sampling_csr,
    check_irradiance,
    photon_noise,
)

__all__ = [
    "RodSampling",
    "RodSamplingDefaults",
    "RodPigmentDefaults",
    "govardovskii_a1_absorbance",
    "rod_quantal_efficiency",
    "rod_corneal_sensitivity",
]


@dataclass(frozen=True)
class RodPigmentDefaults:
    """Rhodopsin constants (module docstring), in one place.

    ``lambda_max_nm`` and ``scotopic_observer_age_years`` are the fit of the rods' corneal sensitivity to CIE 1951
    V′(λ) (#27 §7; ``tools/fit_rod_scotopic.py``, module docstring) with ``axial_density`` held at Psychtoolbox's
    0.333: the largest difference over :data:`SCOTOPIC_FIT_RANGE_NM` minimised over λmax and A within the
    physiological box :data:`SCOTOPIC_FIT_BOUNDS` (Govardovskii et al. 2000 template,
    doi:10.1017/S0952523800174036; CIE 170-1 lens at age A, after Stockman, Sharpe & Fach 1999,
    doi:10.1016/S0042-6989(98)00225-9). The fit gives λmax 494.86 nm (human rod MSP: 496.3 ± 2.3 nm, Dartnall,
    Bowmaker & Mollon 1983) and A at the box's edge (30 years); the residual, 0.076 of peak, stays above the
    issue's 0.03, which no physiological rod reaches. D is not fitted: fitting it too goes to the box's lower edge,
    0.2, for 0.056, and cuts the rods' excitations by a third, away from the absolute calibration (module
    docstring). ``scotopic_observer_age_years`` is only the lens of :func:`rod_corneal_sensitivity` (V′'s
    observers); the front end's rods see the optics' lens.
    """

    lambda_max_nm: float = 494.86  # was 495.0 (Psychtoolbox 491 nm with its CIE lens) before #27 §7
    axial_density: float = 0.333  # Psychtoolbox LivingHumanRod; held, not fitted (#27 §7: the excitations)
    peak_quantal_efficiency: float = 2.0 / 3.0
    scotopic_observer_age_years: float = 30.0  # CIE 170-1 lens age of V′'s observers (under 30)


ROD_PIGMENT = RodPigmentDefaults()
#: The wavelengths (nm) over which the rods' corneal sensitivity is fitted to V′(λ) (#27 §7): the issue's 420–620 nm.
SCOTOPIC_FIT_RANGE_NM = (420.0, 620.0)
#: The physiological box of that fit: λmax (nm; human rhodopsin 493–507), axial optical density (0.2–0.5, the range
#: assumed here; a specific density of about 0.016 per µm over 25–30 µm outer segments gives 0.4–0.5) and the age of
#: V′'s observers (years; under 30, and 20 the start of the CIE 170-1 lens formula).
SCOTOPIC_FIT_BOUNDS = ((493.0, 507.0), (0.2, 0.5), (20.0, 30.0))


@dataclass(frozen=True)
class RodSamplingDefaults:
    """Every default of :class:`RodSampling`, in one place (the aperture sampling density as the cones')."""

    integration_time_s: float = 0.005
    noise: str = "none"
    vary_macular: bool = True
    aperture: str = "pillbox"
    qe_rank_tolerance: float = 1e-6
    allow_negative_irradiance: bool = False
    samples_per_pixel_area: float = 4.0
    min_aperture_samples: int = 16
    max_aperture_samples: int = 256


DEFAULTS = RodSamplingDefaults()
#: Peak memory per aperture sample point of the points and the sparse matrix (bytes; as the cones' sampler).
SAMPLING_BYTES_PER_POINT = 600
#: Version of the rod aperture points and sampling matrices, part of the on-disk cache key
#: (:mod:`retinatorch.diskcache`): bump it, and the release version with it, when they change.
ROD_SAMPLING_ALGORITHM_VERSION = 1


def govardovskii_a1_absorbance(wavelengths_nm, lambda_max_nm: float = ROD_PIGMENT.lambda_max_nm) -> torch.Tensor:
    r"""Govardovskii et al. (2000) A1 visual-pigment template (α + β bands), peak ≈ 1, ``(L,)`` float64.

    .. math::

        \alpha(x) = \big[e^{A(a - x)} + e^{B(b - x)} + e^{C(c - x)} + D\big]^{-1},\quad x = \lambda_\max/\lambda,

        a = 0.8795 + 0.0459\,e^{-(\lambda_\max - 300)^2/11940},\ A = 69.7,\ B = 28,\ b = 0.922,\ C = -14.9,\
        c = 1.104,\ D = 0.674,

        \beta(\lambda) = 0.26\,e^{-((\lambda - \lambda_{m\beta})/b_\beta)^2},\
        \lambda_{m\beta} = 189 + 0.315\lambda_\max,\ b_\beta = -40.5 + 0.195\lambda_\max.

    Example:
        >>> round(float(govardovskii_a1_absorbance(torch.tensor([495.0]))), 2)
        1.0
    """
    wl = _checks.as_tensor(wavelengths_nm, "wavelengths_nm", dtype=torch.float64)
    _checks.check_finite(wl, "wavelengths_nm")
    if bool((wl <= 0).any()):
        raise ValueError("wavelengths_nm must be > 0")
    lm = _checks.check_positive_scalar(lambda_max_nm, "lambda_max_nm")
    x = lm / wl
    a = 0.8795 + 0.0459 * math.exp(-((lm - 300.0) ** 2) / 11940.0)
    alpha = 1.0 / (torch.exp(69.7 * (a - x)) + torch.exp(28.0 * (0.922 - x)) + torch.exp(-14.9 * (1.104 - x)) + 0.674)
    beta = 0.26 * torch.exp(-(((wl - (189.0 + 0.315 * lm)) / (-40.5 + 0.195 * lm)) ** 2))
    return alpha + beta


def rod_quantal_efficiency(
    wavelengths_nm, eccentricity_deg, *, vary_macular: bool = True, defaults: RodPigmentDefaults = ROD_PIGMENT
) -> torch.Tensor:
    """Per-rod quantal efficiency ``(N, L)`` (float64) at the corneal side of the macular pigment (module docstring).

    Args:
        wavelengths_nm: ``(L,)``, within 390–830 nm (the macular table).
        eccentricity_deg: ``(N,)`` rod eccentricities (deg).
        vary_macular: filter by the macular pigment at each rod's eccentricity (else none).
    """
    wl = torch.as_tensor(wavelengths_nm, dtype=torch.float64)
    ecc = torch.as_tensor(eccentricity_deg, dtype=torch.float64).reshape(-1)
    absorptance = 1 - 10.0 ** (-defaults.axial_density * govardovskii_a1_absorbance(wl, defaults.lambda_max_nm))
    q = defaults.peak_quantal_efficiency * absorptance[None, :].expand(ecc.numel(), -1)
    if vary_macular:
        q = q * 10.0 ** (-macular_density(ecc, PIGMENT)[:, None] * macular_unit_density(wl)[None, :])
    return q


def rod_corneal_sensitivity(
    wavelengths_nm, defaults: RodPigmentDefaults = ROD_PIGMENT, *, age_years: float | None = None
) -> torch.Tensor:
    r"""The rods' corneal spectral sensitivity in energy units, peak 1 on ``wavelengths_nm``, in the conditions of
    CIE 1951 V′(λ) (no macular pigment; module docstring for how close it comes):

    .. math:: S(\lambda) \propto \lambda\,10^{-D_\mathrm{ocul}(\lambda, A)}\,\big(1 - 10^{-D\,a(\lambda)}\big)

    Args:
        wavelengths_nm: ``(L,)`` wavelengths, nm (390–830).
        defaults: the rhodopsin constants (λmax and D of the template :math:`a`).
        age_years: the observer's age A for the CIE 170-1 ocular media density
            (:func:`retinatorch.observer.lens_density_cie2006`, 20–80 years); None: the defaults'
            ``scotopic_observer_age_years`` (30, V′'s young observers). 32 gives the optics' Stockman, Sharpe &
            Fach (1999) lens.

    Returns:
        ``(L,)`` float64.

    Example:
        >>> import torch
        >>> wl = torch.arange(400.0, 701.0)
        >>> float(wl[rod_corneal_sensitivity(wl).argmax()])
        509.0
    """
    wl = torch.as_tensor(wavelengths_nm, dtype=torch.float64)
    age = defaults.scotopic_observer_age_years if age_years is None else age_years
    absorptance = 1 - 10.0 ** (-defaults.axial_density * govardovskii_a1_absorbance(wl, defaults.lambda_max_nm))
    s = 10.0 ** -lens_density_cie2006(wl, age) * absorptance * wl
    return s / s.max()


class RodSampling(DerivedStateMixin, nn.Module):
    """Rod excitations of a :class:`~retinatorch.mosaic.RodMosaic` viewing retinal irradiance (module docstring).

    Args:
        rod_mosaic: the rod mosaic.
        params: a :class:`RodSamplingDefaults` holding the defaults of the options below.
        wavelengths_nm: ``(L,)`` wavelengths of the irradiance (390–830 nm).
        pixel_size_deg: pixel pitch of the irradiance image, degrees.
        integration_time_s: integration time t (s).
        noise: ``"none"``, ``"poisson"`` or ``"gaussian"``.
        image_center_deg: visual-field position of the image centre (default: the mosaic centre).
        vary_macular: macular pigment at each rod's eccentricity (else none: rank 1).
        aperture: ``"pillbox"`` or ``"gaussian"``.
        image_size: ``(H, W)`` to build the sparse sampling matrix for now (others on first use).
        qe_rank_tolerance: relative residual of the low-rank quantal efficiencies.
        allow_negative_irradiance: accept negative irradiance (the natural display's exact spectra).

    State: the buffers ``wavelengths_nm``, ``positions_deg`` and ``aperture_diameter_um``; the low-rank factors,
    aperture points and sampling matrix derive from them and are rebuilt when one changes (``load_state_dict``,
    an in-place edit, ``.to()``).

    Shape:
        ``(B, L, H, W)`` -> ``(B, N)``; ``(B, T, L, H, W)`` -> ``(B, T, N)``; photons/(s·m²·nm) -> R* per
        integration time.
    """

    def __init__(
        self,
        rod_mosaic: RodMosaic,
        params: RodSamplingDefaults | None = None,
        *,
        wavelengths_nm,
        pixel_size_deg: float,
        integration_time_s: float | None = None,
        noise: str | None = None,
        image_center_deg=None,
        vary_macular: bool | None = None,
        aperture: str | None = None,
        image_size=None,
        qe_rank_tolerance: float | None = None,
        allow_negative_irradiance: bool | None = None,
    ):
        super().__init__()
        params, v = _checks.resolve_defaults(
            params,
            RodSamplingDefaults,
            integration_time_s=integration_time_s,
            noise=noise,
            vary_macular=vary_macular,
            aperture=aperture,
            qe_rank_tolerance=qe_rank_tolerance,
            allow_negative_irradiance=allow_negative_irradiance,
        )
        self.params = params
        if not isinstance(rod_mosaic, RodMosaic):
            raise TypeError(f"rod_mosaic must be a RodMosaic, got {type(rod_mosaic).__name__}")
        if rod_mosaic.n_rods == 0:
            raise ValueError("rod_mosaic holds no rods (is it inside the rod-free zone?)")
        self.mosaic = rod_mosaic
        wl = _checks.as_tensor(wavelengths_nm, "wavelengths_nm", dtype=torch.float64).flatten()
        wavelength_weights_nm(wl)  # validates the grid
        self.pixel_size_deg = _checks.check_positive_scalar(pixel_size_deg, "pixel_size_deg")
        self.integration_time_s = _checks.check_positive_scalar(v["integration_time_s"], "integration_time_s")
        self.noise = _checks.check_choice(v["noise"], "noise", NOISE)
        self.aperture = _checks.check_choice(v["aperture"], "aperture", ("pillbox", "gaussian"))
        self.qe_rank_tolerance = _checks.check_positive_scalar(v["qe_rank_tolerance"], "qe_rank_tolerance")
        self.allow_negative_irradiance = bool(v["allow_negative_irradiance"])
        self.vary_macular = bool(v["vary_macular"])
        center = rod_mosaic.center_deg if image_center_deg is None else image_center_deg
        self.image_center_deg = _checks.check_point2(center, "image_center_deg")
        self.register_buffer("wavelengths_nm", wl.clone())
        self.register_buffer("positions_deg", rod_mosaic.positions_deg.clone())
        self.register_buffer("aperture_diameter_um", rod_mosaic.aperture_diameter_um.clone())
        self._derived = DerivedCache()
        self.image_size = None if image_size is None else _checks.check_size2(image_size, "image_size")
        self._qe_factors()  # checks the tables cover the wavelengths
        if self.image_size is not None:
            self._csr(*self.image_size)

    # ------------------------------------------------------------------ derived state
    @property
    def n_rods(self) -> int:
        return self.positions_deg.shape[0]

    @property
    def eccentricity_deg(self) -> torch.Tensor:
        """``(N,)`` distance of each rod from the fovea, degrees (from ``positions_deg``)."""
        return torch.linalg.vector_norm(self.positions_deg, dim=-1)

    @property
    def delta_nm(self) -> torch.Tensor:
        """``(L,)`` wavelength sample widths Δλ, nm."""
        return self._derived.get("delta", (self.wavelengths_nm,), lambda: wavelength_weights_nm(self.wavelengths_nm))

    @property
    def aperture_area_m2(self) -> torch.Tensor:
        """``(N,)`` aperture areas π (d/2)², m²."""
        return math.pi * (self.aperture_diameter_um * 1e-6 / 2) ** 2

    @property
    def quantal_efficiency(self) -> torch.Tensor:
        """Full per-rod quantal efficiency ``(N, L)`` (float64; what the low-rank factors approximate)."""
        return rod_quantal_efficiency(self.wavelengths_nm, self.eccentricity_deg, vary_macular=self.vary_macular)

    def _qe_factors(self):
        return self._derived.get(
            "qe",
            (self.wavelengths_nm, self.positions_deg),
            self._make_qe,
            key=(self.vary_macular, self.qe_rank_tolerance),
        )

    def _make_qe(self):
        """Low-rank quantal efficiency: coefficients ``(N, R)``, basis ``(R, L)``, rank, residual. The basis comes
        from the eigenvectors of the L × L Gram matrix (cheap for a million rods)."""
        dev = self.wavelengths_nm.device
        qe = rod_quantal_efficiency(
            self.wavelengths_nm.detach().cpu(), self.eccentricity_deg.detach().cpu(), vary_macular=self.vary_macular
        )
        evals, evecs = torch.linalg.eigh(qe.T @ qe)  # ascending
        evals, evecs = evals.flip(0).clamp(min=0), evecs.flip(1)
        total = float(evals.sum())
        resid = torch.sqrt(torch.clamp(total - torch.cumsum(evals, 0), min=0) / max(total, 1e-300))
        ok = resid <= self.qe_rank_tolerance
        r = int(torch.nonzero(ok)[0]) + 1 if bool(ok.any()) else evals.numel()
        basis = evecs[:, :r].T.contiguous()  # (R, L)
        if float(basis[0].sum()) < 0:
            basis[0] = -basis[0]
        coeff = qe @ basis.T  # (N, R)
        error = float(torch.linalg.norm(qe - coeff @ basis) / torch.linalg.norm(qe))
        return coeff.to(dev), basis.to(dev), r, error

    @property
    def qe_coefficients(self) -> torch.Tensor:
        """``(N, R)`` per-rod coefficients of the low-rank quantal efficiency."""
        return self._qe_factors()[0]

    @property
    def qe_basis(self) -> torch.Tensor:
        """``(R, L)`` spectral basis v_r(λ) of the low-rank quantal efficiency."""
        return self._qe_factors()[1]

    @property
    def qe_rank(self) -> int:
        """R, the rank of the low-rank quantal efficiency."""
        return self._qe_factors()[2]

    @property
    def qe_lowrank_relative_error(self) -> float:
        """Achieved relative Frobenius residual of the low-rank factors."""
        return self._qe_factors()[3]

    def _geometry_inputs(self) -> dict:
        return dict(
            algorithm=ROD_SAMPLING_ALGORITHM_VERSION,
            positions_deg=self.positions_deg,
            aperture_diameter_um=self.aperture_diameter_um,
            pixel_size_deg=self.pixel_size_deg,
            aperture=self.aperture,
            params=self.params,
        )

    def _points(self):
        """Aperture sample points: offsets ``(P, 2)`` deg, owner ``(P,)``, weights ``(P,)``."""

        def build():
            ecc = self.eccentricity_deg.detach().cpu().numpy()
            diam_deg = self.aperture_diameter_um.detach().cpu().numpy() / (mm_per_deg(ecc) * 1e3)
            dev = self.positions_deg.device
            p = self.params
            cone_style = ConeMosaicSamplingDefaults(
                samples_per_pixel_area=p.samples_per_pixel_area,
                min_aperture_samples=p.min_aperture_samples,
                max_aperture_samples=p.max_aperture_samples,
            )
            n_pts = np.clip(
                np.ceil(p.samples_per_pixel_area * (diam_deg / self.pixel_size_deg) ** 2),
                p.min_aperture_samples,
                p.max_aperture_samples,
            )
            check_memory(
                SAMPLING_BYTES_PER_POINT * float(n_pts.sum()),
                f"RodSampling ({diam_deg.size} rods x {float(n_pts.mean()):.3g} aperture samples each at "
                f"{self.pixel_size_deg * 60:.3g} arcmin pixels)",
                "use fewer rods, coarser pixels, or fewer samples per aperture (RodSamplingDefaults)",
            )

            def points():
                offsets, owner, weights = aperture_points(diam_deg, self.pixel_size_deg, self.aperture, cone_style)
                return {"o": torch.as_tensor(offsets), "w": torch.as_tensor(owner), "g": torch.as_tensor(weights)}

            v = diskcache.cached("rodpoints", self._geometry_inputs(), points)
            return v["o"].to(dev), v["w"].to(dev), v["g"].to(dev)

        return self._derived.get(
            "points", (self.positions_deg, self.aperture_diameter_um), build, key=(self.pixel_size_deg, self.aperture)
        )

    def _pixel_coordinates(self, points_deg: torch.Tensor, h: int, w: int):
        return pixel_coordinates(points_deg, (h, w), self.pixel_size_deg, self.image_center_deg)

    def _check_inside(self, row, col, h, w, owner):
        if not _checks.input_checks_enabled():
            return
        eps = 1e-9
        bad = (row < -eps) | (row > h - 1 + eps) | (col < -eps) | (col > w - 1 + eps)
        if bool(bad.any()):
            outside = bad.reshape(-1, owner.numel()).any(0)
            n_bad = int(torch.unique(owner[outside]).numel())
            raise ValueError(
                f"{n_bad} rods (with their apertures) fall outside the {h}x{w} image of {self.pixel_size_deg:.4g} deg "
                f"pixels centred at {self.image_center_deg}; the rod mosaic spans {self.mosaic.size_deg} deg around "
                f"{self.mosaic.center_deg}: use a larger image or a smaller mosaic"
            )

    def _csr(self, h: int, w: int):
        """The CSR sampling matrix (rods × pixels) for an ``(H, W)`` image, as a (crow, col, values) triplet."""
        return self._derived.get(
            "csr",
            (self.positions_deg, self.aperture_diameter_um),
            lambda: self._disk_cached_csr(h, w),
            key=(h, w, self.pixel_size_deg, self.aperture, self.image_center_deg),
        )

    def _disk_cached_csr(self, h: int, w: int):
        inputs = dict(self._geometry_inputs(), image_size=(h, w), image_center_deg=self.image_center_deg)
        v = diskcache.cached("rodcsr", inputs, lambda: dict(zip("rcv", self._build_csr(h, w))))
        dev = self.positions_deg.device
        return tuple(v[k].to(dev) for k in "rcv")

    def _build_csr(self, h: int, w: int):
        offsets, owner, weight = self._points()
        row, col = self._pixel_coordinates(self.positions_deg[owner] + offsets, h, w)
        self._check_inside(row, col, h, w, owner)
        return bilinear_sampling_csr(row, col, owner, weight, self.n_rods, (h, w))

    # ------------------------------------------------------------------ forward
    def _check_input(self, irradiance):
        check_irradiance(
            irradiance, self.wavelengths_nm.numel(), allow_negative=self.allow_negative_irradiance, layer="sampler"
        )

    def reduce_spectrum(self, irradiance: torch.Tensor) -> torch.Tensor:
        """``(B, L, H, W)`` -> ``(B, R, H, W)``: the spectral projections Σ_λ v_r(λ) Δλ E_λ."""
        basis = (self.qe_basis * self.delta_nm).to(irradiance.dtype)
        return torch.einsum("rl,blhw->brhw", basis, irradiance)

    @_checks.full_precision
    def excitations_from_reduced(self, reduced: torch.Tensor, *, eye_positions_deg=None, frames=None) -> torch.Tensor:
        """Noise-free excitations ``(B', N)`` from reduced images ``(B', R, H, W)`` (:meth:`reduce_spectrum`, or the
        front end's low-rank path). For videos ``frames = (B, T)`` with ``B' = B·T`` and eye positions ``(B, T, 2)``;
        else eye positions are ``(B', 2)``."""
        _checks.check_tensor(reduced, "reduced")
        if reduced.ndim != 4 or reduced.shape[1] != self.qe_rank:
            raise ValueError(
                f"reduced must be (B, {self.qe_rank}, H, W) (this sampler's rank), got shape {tuple(reduced.shape)}"
            )
        b, r, h, w = reduced.shape
        if eye_positions_deg is None:
            crow, col, val = self._csr(h, w)
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
                mat = torch.sparse_csr_tensor(
                    crow, col, val.to(reduced.dtype), (self.n_rods, h * w), check_invariants=False
                )
            z = (mat @ reduced.reshape(b * r, h * w).T).reshape(self.n_rods, b, r).permute(1, 0, 2)
        else:
            bb, t = frames if frames is not None else (b, 1)
            e = _checks.check_finite(_checks.check_tensor(eye_positions_deg, "eye_positions_deg"), "eye_positions_deg")
            expected = (bb, t, 2) if frames is not None else (b, 2)
            if tuple(e.shape) not in (expected, (bb, 1, 2)):
                raise ValueError(f"eye_positions_deg must have shape {expected}, got {tuple(e.shape)}")
            e = e.expand(bb, t, 2) if e.ndim == 3 else e[:, None]
            offsets, owner, weight = self._points()
            pts = (self.positions_deg[owner] + offsets).to(reduced.dtype)
            moved = pts[None] + e.reshape(b, 2).to(reduced.dtype)[:, None, :]
            row, col = self._pixel_coordinates(moved, h, w)
            self._check_inside(row, col, h, w, owner)
            grid = torch.stack([2 * col / max(w - 1, 1) - 1, 2 * row / max(h - 1, 1) - 1], -1)
            samples = nn.functional.grid_sample(
                reduced, grid[:, None], mode="bilinear", padding_mode="border", align_corners=True
            )[:, :, 0]  # (B, R, P)
            z = reduced.new_zeros(b, r, self.n_rods).index_add(2, owner, samples * weight.to(reduced.dtype))
            z = z.permute(0, 2, 1)
        coeff = self.qe_coefficients.to(z.dtype)
        scale = (self.integration_time_s * self.aperture_area_m2).to(z.dtype)
        return (z * coeff).sum(-1) * scale

    @_checks.full_precision
    def mean_excitations(self, irradiance: torch.Tensor, *, eye_positions_deg=None) -> torch.Tensor:
        """Noise-free excitations (same shapes as :meth:`forward`)."""
        self._check_input(irradiance)
        video = irradiance.ndim == 5
        b = irradiance.shape[0]
        t = irradiance.shape[1] if video else 1
        x = irradiance.reshape(b * t, *irradiance.shape[-3:])
        mean = self.excitations_from_reduced(
            self.reduce_spectrum(x), eye_positions_deg=eye_positions_deg, frames=(b, t) if video else None
        )
        return mean.reshape(b, t, self.n_rods) if video else mean

    @_checks.full_precision
    def forward(self, irradiance: torch.Tensor, *, eye_positions_deg=None, generator=None) -> torch.Tensor:
        return self.add_noise(self.mean_excitations(irradiance, eye_positions_deg=eye_positions_deg), generator)

    def add_noise(self, mean: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Photon noise of this sampler's ``noise`` setting on noise-free excitations (as the cones')."""
        return photon_noise(mean, self.noise, generator)

    def extra_repr(self) -> str:
        return (
            f"N={self.n_rods}, L={self.wavelengths_nm.numel()}, pixel={self.pixel_size_deg * 60:.3g} arcmin, "
            f"t={self.integration_time_s} s, noise={self.noise!r}, qe_rank={self.qe_rank}"
        )
