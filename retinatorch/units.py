r"""Unit conversions on the eye: visual angle <-> retinal distance, diopters <-> microns of defocus.

References:
    Watson (2014) A formula for human retinal ganglion cell receptive field density as a function
    of visual field location. J. Vis. 14(7):15, doi:10.1167/14.7.15 (Appendix 6; ISETBio
    ``RGCmodels.Watson.convert.rhoDegsToMMs`` / ``rhoMMsToDegs``).
    Thibos et al. (2002) J. Opt. Soc. Am. A 19, 2329, doi:10.1364/JOSAA.19.002329 (defocus).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from . import _checks

__all__ = [
    "deg_to_mm",
    "mm_to_deg",
    "mm_per_deg",
    "area_magnification_mm2_per_deg2",
    "defocus_diopters_to_um",
    "defocus_um_to_diopters",
    "WATSON_DEG_TO_MM",
    "WATSON_MM_TO_DEG",
]

#: Watson (2014) Appendix 6 polynomial coefficients of r_mm(d_deg) (powers 1, 2, 3): the only place they live.
WATSON_DEG_TO_MM = (0.268, 0.0003427, -8.3309e-6)
#: Watson (2014) Appendix 6 polynomial coefficients of d_deg(r_mm) (powers 1, 2, 3, 4).
WATSON_MM_TO_DEG = (3.556, 0.05993, -0.007358, 0.0003027)


def _poly(a, coefficients):
    """``sum_k c_k a^(k+1)`` for a NumPy array or a tensor ``a`` (no constant term), in ``a``'s type."""
    out = 0.0 * a
    for k, c in enumerate(coefficients, start=1):
        out = out + c * a**k
    return out


def _dpoly(a, coefficients):
    """The derivative of :func:`_poly` in ``a``: ``sum_k (k+1) c_k a^k``."""
    out = 0.0 * a + coefficients[0]
    for k, c in enumerate(coefficients[1:], start=2):
        out = out + k * c * a ** (k - 1)
    return out


def watson_mm(abs_eccentricity_deg):
    """Watson's r_mm(d) of a non-negative eccentricity, on NumPy arrays or tensors alike (no checks; the checked,
    signed public form is :func:`deg_to_mm`)."""
    return _poly(abs_eccentricity_deg, WATSON_DEG_TO_MM)


def watson_mm_per_deg(abs_eccentricity_deg):
    """Watson's radial magnification dr_mm/dd at a non-negative eccentricity, on NumPy arrays or tensors alike."""
    return _dpoly(abs_eccentricity_deg, WATSON_DEG_TO_MM)


def _t(x, name):
    t = _checks.as_tensor(x, name)
    if not t.is_floating_point():
        t = t.to(torch.float64)
    return _checks.check_finite(t, name)


def deg_to_mm(eccentricity_deg):
    r"""Eccentricity in degrees of visual angle -> millimetres on the retina (Watson 2014).

    .. math:: r = 0.268\,d + 0.0003427\,d^2 - 8.3309\times10^{-6}\,d^3

    Applied to :math:`|d|` and signed, so negative eccentricities map to negative distances.
    """
    d = _t(eccentricity_deg, "eccentricity_deg")
    return torch.sign(d) * watson_mm(d.abs())


def mm_to_deg(eccentricity_mm):
    r"""Millimetres on the retina -> degrees of visual angle (Watson 2014).

    .. math:: d = 3.556\,r + 0.05993\,r^2 - 0.007358\,r^3 + 0.0003027\,r^4
    """
    r = _t(eccentricity_mm, "eccentricity_mm")
    return torch.sign(r) * _poly(r.abs(), WATSON_MM_TO_DEG)


def mm_per_deg(eccentricity_deg):
    r"""Radial magnification of the Watson (2014) map, :math:`dr/dd` in mm of retina per degree, at ``|d|``.

    .. math:: \frac{dr}{dd} = 0.268 + 2\cdot 0.0003427\,d - 3\cdot 8.3309\times10^{-6}\,d^2

    Example:
        >>> round(float(mm_per_deg(0.0)), 4)
        0.268
    """
    return watson_mm_per_deg(_t(eccentricity_deg, "eccentricity_deg").abs())


def area_magnification_mm2_per_deg2(eccentricity_deg):
    r"""Local area magnification of the Watson (2014) map, mm² of retina per deg² of visual field.

    .. math:: m(d) = \frac{dr}{dd}\;\frac{r(d)}{d}

    radial × tangential, with the tangential factor's limit :math:`0.268` mm/deg at :math:`d = 0`. A density per
    mm² times :math:`m` is a density per deg². Works on NumPy arrays (float64 out) and tensors (dtype kept).

    Example:
        >>> round(float(area_magnification_mm2_per_deg2(0.0)), 6)
        0.071824
    """
    if isinstance(eccentricity_deg, torch.Tensor):
        a = _t(eccentricity_deg, "eccentricity_deg").abs()
        tangential = torch.where(a > 1e-9, watson_mm(a) / a.clamp_min(1e-12), WATSON_DEG_TO_MM[0])
        return watson_mm_per_deg(a) * tangential
    a = np.abs(np.asarray(eccentricity_deg, dtype=np.float64))
    if not np.isfinite(a).all():
        raise ValueError("eccentricity_deg must be finite, got NaN or infinite values")
    tangential = np.where(a > 1e-9, watson_mm(a) / np.maximum(a, 1e-12), WATSON_DEG_TO_MM[0])
    return watson_mm_per_deg(a) * tangential


def defocus_diopters_to_um(diopters, pupil_diameter_mm):
    r"""Defocus in diopters -> OSA Zernike defocus coefficient :math:`c_4` in µm over a pupil.

    .. math:: c_4 = \frac{D\,p^2}{16\sqrt{3}}

    with :math:`p` the pupil diameter in mm (ISETBio ``wvfDefocusDioptersToMicrons``).
    """
    p = (
        _checks.check_positive_scalar(pupil_diameter_mm, "pupil_diameter_mm")
        if not isinstance(pupil_diameter_mm, torch.Tensor)
        else pupil_diameter_mm
    )
    return _t(diopters, "diopters") * p**2 / (16 * math.sqrt(3))


def defocus_um_to_diopters(microns, pupil_diameter_mm):
    r"""Inverse of :func:`defocus_diopters_to_um`: :math:`D = 16\sqrt{3}\,c_4/p^2`."""
    p = (
        _checks.check_positive_scalar(pupil_diameter_mm, "pupil_diameter_mm")
        if not isinstance(pupil_diameter_mm, torch.Tensor)
        else pupil_diameter_mm
    )
    return _t(microns, "microns") * 16 * math.sqrt(3) / p**2
