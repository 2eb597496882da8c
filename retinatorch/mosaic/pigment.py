r"""Cone photopigment and its variation with eccentricity: quantal efficiency per cone.

.. math::

    q_n(\lambda) = \eta\,\big(1 - 10^{-D_n\,a_{c(n)}(\lambda)}\big)\;10^{-M(e_n)\,\mu(\lambda)}

with :math:`\eta = 2/3` the peak quantal efficiency (isomerisations per absorbed photon),
:math:`a_c` the normalised Stockman–Sharpe absorbance of type :math:`c`, the axial optical density
:math:`D_n = D_c\,\ell(e_n)/\ell(0)` (peak densities :math:`D_c` L/M/S 0.5/0.5/0.4 scaled by the outer-segment
length :math:`\ell` of Banks, Sekuler & Anderson 1991), and macular pigment of unit-peak spectrum
:math:`\mu` and density :math:`M(e) = M_0 \cdot 3.6028/(e^2 + 3.6028)`, :math:`M_0 = 0.35` (ISETBio's Lorentzian
fit to Putnam & Bland 2014). The lens is *not* included: the optics applies it.

An individual observer (:mod:`retinatorch.observer`) has other peak densities :math:`D_c`, another macular peak
:math:`M_0`, and absorbances shifted along the wavelength axis, :math:`a_c(\lambda - \Delta\lambda_c)` (Asano,
Fairchild & Blondé 2016; :func:`retinatorch.observer.cone_log10_absorbance`): the arguments
``peak_optical_density``, ``macular_peak_density`` and ``lambda_max_shift_nm`` of :func:`quantal_efficiency`, with
a leading batch axis for several observers at once.

References:
    Stockman & Sharpe (2000) doi:10.1016/S0042-6989(00)00021-3.
    Banks, Sekuler & Anderson (1991) J. Opt. Soc. Am. A 8, 1775, doi:10.1364/JOSAA.8.001775.
    Putnam & Bland (2014) J. Biomed. Opt. 19, 096018 (macular pigment vs eccentricity).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..absorption import absorptance, transmittance
from ..datasets.pigments import cone_absorbance, macular_unit_density
from ..observer import cone_log10_absorbance

__all__ = ["ConePigmentDefaults", "outer_segment_length_um", "macular_density", "quantal_efficiency"]


@dataclass(frozen=True)
class ConePigmentDefaults:
    """Photopigment and pre-receptoral constants (ISETBio cMosaic defaults), in one place."""

    peak_optical_density: tuple = (0.5, 0.5, 0.4)
    peak_quantal_efficiency: float = 2.0 / 3.0
    macular_peak_density: float = 0.35
    lambda_max_shift_nm: tuple = (0.0, 0.0, 0.0)
    macular_lorentzian_deg2: float = 3.6028
    # Banks, Sekuler & Anderson (1991): eccentricity (deg) -> outer-segment length (µm)
    os_eccentricity_deg: tuple = (0.0, 1.82, 4.86, 9.86, 19.78, 39.9)
    os_length_um: tuple = (47.81, 26.16, 21.2, 21.2, 21.2, 13.22)


PIGMENT = ConePigmentDefaults()


def outer_segment_length_um(eccentricity_deg, defaults: ConePigmentDefaults = PIGMENT) -> torch.Tensor:
    """Outer-segment length (µm), linear in the Banks et al. table; held at 13.22 µm beyond 39.9°."""
    e = np.abs(np.asarray(eccentricity_deg, dtype=np.float64))
    return torch.as_tensor(np.interp(e, defaults.os_eccentricity_deg, defaults.os_length_um))


def macular_density(eccentricity_deg, defaults: ConePigmentDefaults = PIGMENT) -> torch.Tensor:
    """Macular pigment peak optical density at an eccentricity: 0.35·3.6028/(e² + 3.6028)."""
    e = torch.as_tensor(eccentricity_deg, dtype=torch.float64)
    k = defaults.macular_lorentzian_deg2
    return defaults.macular_peak_density * k / (e**2 + k)


def quantal_efficiency(
    wavelengths_nm,
    cone_types,
    eccentricity_deg,
    *,
    vary_outer_segment: bool = True,
    vary_macular: bool = True,
    peak_optical_density=None,
    macular_peak_density=None,
    lambda_max_shift_nm=None,
    defaults: ConePigmentDefaults = PIGMENT,
) -> torch.Tensor:
    """Per-cone quantal efficiency ``(N, L)`` (float64) at the corneal side of the macular pigment (module
    docstring); ``(B, N, L)`` for ``B`` observers.

    Args:
        wavelengths_nm: ``(L,)``, within 390–830 nm.
        cone_types: ``(N,)`` 0/1/2.
        eccentricity_deg: ``(N,)``.
        vary_outer_segment: scale optical density with outer-segment length (else the foveal density).
        vary_macular: macular density follows eccentricity (else the foveal peak everywhere).
        peak_optical_density: ``(3,)`` or ``(B, 3)`` foveal peak optical densities D_c of L, M, S (None: the
            defaults' 0.5/0.5/0.4).
        macular_peak_density: ``()`` or ``(B,)`` foveal macular peak density M_0 (None: the defaults' 0.35).
        lambda_max_shift_nm: ``(3,)`` or ``(B, 3)`` absorbance shifts, nm (None: none).

    Differentiable in tensor ``peak_optical_density``, ``macular_peak_density`` and ``lambda_max_shift_nm``.

    Example:
        >>> import torch
        >>> q = quantal_efficiency(torch.tensor([450.0, 550.0]), torch.tensor([0, 2]), torch.tensor([0.0, 5.0]))
        >>> q.shape
        torch.Size([2, 2])
    """
    wl = torch.as_tensor(wavelengths_nm, dtype=torch.float64)
    types = torch.as_tensor(cone_types, dtype=torch.long)
    ecc = torch.as_tensor(eccentricity_deg, dtype=torch.float64)
    if peak_optical_density is None and macular_peak_density is None and lambda_max_shift_nm is None:
        absorb = cone_absorbance(wl).T  # (3, L)
        od = torch.tensor(defaults.peak_optical_density, dtype=torch.float64)[types]
        if vary_outer_segment:
            od = od * outer_segment_length_um(ecc, defaults) / defaults.os_length_um[0]
        absorbed = absorptance(od[:, None], absorb[types])
        mac = macular_density(ecc, defaults) if vary_macular else torch.full_like(ecc, defaults.macular_peak_density)
        t_mac = transmittance(mac[:, None], macular_unit_density(wl)[None, :])
        return defaults.peak_quantal_efficiency * absorbed * t_mac
    dev = wl.device
    peak = torch.as_tensor(
        defaults.peak_optical_density if peak_optical_density is None else peak_optical_density, dtype=torch.float64
    ).to(dev)
    m0 = torch.as_tensor(
        defaults.macular_peak_density if macular_peak_density is None else macular_peak_density, dtype=torch.float64
    ).to(dev)
    if peak.ndim == 0 or peak.shape[-1] != 3:
        raise ValueError(f"peak_optical_density must have a last axis of 3 (L, M, S), got shape {tuple(peak.shape)}")
    if lambda_max_shift_nm is None:
        log_a = cone_log10_absorbance(wl)  # (3, L)
    else:
        log_a = cone_log10_absorbance(wl, lambda_max_shift_nm)  # (..., 3, L)
    absorb = (10.0**log_a)[..., types, :]  # (..., N, L)
    od = peak[..., types]  # (..., N)
    if vary_outer_segment:
        od = od * (outer_segment_length_um(ecc.detach().cpu(), defaults).to(dev) / defaults.os_length_um[0])
    absorbed = absorptance(od[..., None], absorb)
    k = defaults.macular_lorentzian_deg2
    profile = k / (ecc**2 + k) if vary_macular else torch.ones_like(ecc)
    mac = m0[..., None] * profile  # (..., N)
    t_mac = transmittance(mac[..., None], macular_unit_density(wl)[None, :])
    return defaults.peak_quantal_efficiency * absorbed * t_mac
