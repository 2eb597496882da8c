r"""Unit conversions on the eye: visual angle <-> retinal distance, diopters <-> microns of defocus.

References:
    Watson (2014) A formula for human retinal ganglion cell receptive field density as a function
    of visual field location. J. Vis. 14(7):15, doi:10.1167/14.7.15 (Appendix 6; ISETBio
    ``RGCmodels.Watson.convert.rhoDegsToMMs`` / ``rhoMMsToDegs``).
    Thibos et al. (2002) J. Opt. Soc. Am. A 19, 2329, doi:10.1364/JOSAA.19.002329 (defocus).
"""

from __future__ import annotations

import math

import torch

from . import _checks

__all__ = ["deg_to_mm", "mm_to_deg", "defocus_diopters_to_um", "defocus_um_to_diopters"]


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
    a = d.abs()
    return torch.sign(d) * (0.268 * a + 0.0003427 * a**2 - 8.3309e-6 * a**3)


def mm_to_deg(eccentricity_mm):
    r"""Millimetres on the retina -> degrees of visual angle (Watson 2014).

    .. math:: d = 3.556\,r + 0.05993\,r^2 - 0.007358\,r^3 + 0.0003027\,r^4
    """
    r = _t(eccentricity_mm, "eccentricity_mm")
    a = r.abs()
    return torch.sign(r) * (3.556 * a + 0.05993 * a**2 - 0.007358 * a**3 + 0.0003027 * a**4)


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
