r"""Midget retinal ganglion cell receptive-field density: Watson's (2014) formula.

Total RGC receptive-field (RF) density along meridian :math:`k` (Watson 2014, eq. 4), in RFs/deg² at eccentricity
:math:`r` (deg):

.. math::

    d_{gf}(r, k) = d_{gf}(0)\left[a_k\left(1 + \frac{r}{r_{2,k}}\right)^{-2} + (1 - a_k)\,e^{-r/r_{e,k}}\right],
    \qquad d_{gf}(0) = \frac{2\,d_c(0)}{f_0} = 2 \times 1.12 \times 14804.6 = 33162.3\ \mathrm{deg^{-2}},

the midget fraction (eq. 7) :math:`f(r) = f_0\,(1 + r/r_m)^{-1}` with :math:`f_0 = 1/1.12`, :math:`r_m = 41.03°`, and
the midget RF density (eq. 8), ON and OFF together,

.. math::

    d_{mf}(r, k) = f(r)\,d_{gf}(r, k) = 2\,d_c(0)\left(1 + \frac{r}{r_m}\right)^{-1}
    \left[a_k\left(1 + \frac{r}{r_{2,k}}\right)^{-2} + (1 - a_k)\,e^{-r/r_{e,k}}\right],

so that at the fovea there are two midget RFs (one ON, one OFF) per cone (eq. 1: :math:`d_{mf}(0) = 2\,d_c(0) =
29609.2` deg⁻²). The constants :math:`a_k, r_{2,k}, r_{e,k}` (Table 1) are read from
``data/rgc/mrgc_density_watson2014.csv``. Watson's RF density is already that of the receptive fields in the visual
field: the displacement of the ganglion-cell bodies (his eqs. 5-6) is not needed for it. ON or OFF alone is half
the density (spacing :math:`\sqrt2` times the ON+OFF spacing).

**Meridians** are those of the visual field of the right eye, as Watson and ISETBio's ``WatsonRGCModel`` name them:
polar angle 0° temporal, 90° superior, 180° nasal, 270° inferior. The left eye is the mirror image (its temporal
field on the left).

**Between the meridians** (Watson 2014, section "Formula for RF spacing at arbitrary locations"): the spacing at
:math:`(x, y)`, :math:`r = \sqrt{x^2 + y^2}`, combines the spacings of the horizontal and vertical meridians of its
quadrant at the same eccentricity,

.. math::

    s(x, y) = \frac{1}{r}\sqrt{x^2\,s_h(r)^2 + y^2\,s_v(r)^2}
    \quad\Longleftrightarrow\quad
    \frac{1}{d(x, y)} = \frac{\cos^2\theta}{d_h(r)} + \frac{\sin^2\theta}{d_v(r)},

(with the hexagonal spacing :math:`s = \sqrt{2/(\sqrt3\,d)}`, his eq. 9), so iso-spacing contours are ellipses through
the four meridians' values. (ISETBio's ``WatsonRGCModel.interpolatedValuesFromMeridianValues`` interpolates the
densities in polar angle instead; the two agree on the meridians.)

References:
    Watson, A. B. (2014) A formula for human retinal ganglion cell receptive field density as a function of visual
    field location. J. Vis. 14(7):15, doi:10.1167/14.7.15.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .. import _checks
from ..datasets._io import read_table

__all__ = [
    "MERIDIANS",
    "watson_mrgc_density",
    "watson_mrgc_spacing_deg",
    "watson_mrgc_density_at",
    "watson_constants",
]

#: Watson's meridians of the right eye's visual field, in order of polar angle (0, 90, 180, 270 deg).
MERIDIANS = ("temporal", "superior", "nasal", "inferior")
_SUBTYPES = ("onoff", "on", "off")
_TABLE = "rgc/mrgc_density_watson2014.csv"


def watson_constants() -> dict:
    """Watson's (2014) constants from ``data/rgc/mrgc_density_watson2014.csv``: ``{"a_k": (4,), "r2_deg": (4,),
    "re_deg": (4,)}`` in :data:`MERIDIANS` order, and the scalars ``peak_cone_density_per_deg2`` (:math:`d_c(0)`),
    ``midget_fraction_at_fovea`` (:math:`f_0`), ``rm_deg`` (:math:`r_m`). Read on each call (cheap)."""
    t = read_table(_TABLE)
    order = [list(t["meridian"]).index(m) for m in MERIDIANS]
    out = {k: t[k][order].copy() for k in ("a_k", "r2_deg", "re_deg")}
    for k in ("peak_cone_density_per_deg2", "midget_fraction_at_fovea", "rm_deg"):
        out[k] = float(t[k][0])
    return out


def _meridian_density_np(r, k, c) -> np.ndarray:
    """Eq. 8 on meridian index ``k`` (array broadcasting with ``r``), ON+OFF, RFs/deg², float64 NumPy."""
    a, r2, re = c["a_k"][k], c["r2_deg"][k], c["re_deg"][k]
    peak = 2.0 * c["peak_cone_density_per_deg2"]
    return peak / (1.0 + r / c["rm_deg"]) * (a * (1.0 + r / r2) ** -2 + (1.0 - a) * np.exp(-r / re))


def _density_polar_np(r, angle_deg, c) -> np.ndarray:
    """ON+OFF density at eccentricity ``r`` and polar angle (right eye's visual field), Watson's elliptical rule."""
    theta = np.radians(np.mod(angle_deg, 360.0))
    cos, sin = np.cos(theta), np.sin(theta)
    horizontal = np.where(cos >= 0, 0, 2)  # temporal (x >= 0) or nasal
    vertical = np.where(sin >= 0, 1, 3)  # superior (y >= 0) or inferior
    d_h = _meridian_density_np(r, horizontal, c)
    d_v = _meridian_density_np(r, vertical, c)
    return 1.0 / (cos**2 / d_h + sin**2 / d_v)


def _subtype_factor(subtype: str) -> float:
    if not isinstance(subtype, str) or subtype not in _SUBTYPES:
        raise ValueError(f"subtype must be one of {list(_SUBTYPES)}, got {subtype!r}")
    return 1.0 if subtype == "onoff" else 0.5


def _eccentricity(eccentricity_deg) -> torch.Tensor:
    e = _checks.as_tensor(eccentricity_deg, "eccentricity_deg")
    if not e.is_floating_point():
        e = e.to(torch.float64)
    if bool(torch.isnan(e).any()) or bool(torch.isinf(e).any()):
        raise ValueError(f"eccentricity_deg must be finite, got {int((~torch.isfinite(e)).sum())} non-finite values")
    if e.numel() and float(e.min()) < 0:
        raise ValueError(f"eccentricity_deg must be >= 0 (degrees from the fovea), got minimum {float(e.min()):.6g}")
    return e


def _angle(meridian) -> np.ndarray:
    if isinstance(meridian, str):
        if meridian not in MERIDIANS:
            raise ValueError(
                f"meridian must be one of {list(MERIDIANS)} (the right eye's visual field, as Watson 2014 and "
                f"ISETBio's WatsonRGCModel name them) or a polar angle in degrees, got {meridian!r}"
            )
        return np.asarray(90.0 * MERIDIANS.index(meridian))
    a = _checks.as_tensor(meridian, "meridian", dtype=torch.float64)
    if not bool(torch.isfinite(a).all()):
        raise ValueError("meridian must be a meridian name or finite polar angles in degrees, got non-finite values")
    return a.detach().cpu().numpy()


def watson_mrgc_density(eccentricity_deg, meridian="temporal", *, subtype: str = "onoff") -> torch.Tensor:
    r"""Midget RGC receptive-field density (Watson 2014, eq. 8; module docstring), RFs per deg² of visual field.

    Args:
        eccentricity_deg: ``(...)`` eccentricities, degrees of visual angle, finite and >= 0.
        meridian: ``"temporal"``, ``"superior"``, ``"nasal"`` or ``"inferior"`` (the right eye's visual field, as
            ISETBio's ``WatsonRGCModel``), or polar angles in degrees in that field (0 temporal, 90 superior;
            broadcasting with ``eccentricity_deg``): between the meridians Watson's elliptical rule applies.
        subtype: ``"onoff"`` (ON and OFF together, Watson's :math:`d_{mf}`), ``"on"`` or ``"off"`` (half of it).

    Returns:
        The density, of the broadcast shape, in the dtype of a floating-point ``eccentricity_deg`` tensor (float64
        otherwise), on its device.

    Units:
        RFs/deg².

    Raises:
        ValueError: a negative or non-finite eccentricity, an unknown meridian or subtype.

    Example:
        >>> import retinatorch as rt
        >>> round(float(rt.watson_mrgc_density(0.0)), 1)  # 2 d_c(0): two midget RFs per foveal cone
        29609.2
        >>> round(float(rt.watson_mrgc_density(10.0, "temporal", subtype="on")), 2)
        220.24
    """
    factor = _subtype_factor(subtype)
    e = _eccentricity(eccentricity_deg)
    angle = _angle(meridian)
    r = e.detach().cpu().to(torch.float64).numpy()
    d = factor * _density_polar_np(r, angle, watson_constants())
    out_dtype = e.dtype if isinstance(eccentricity_deg, torch.Tensor) else torch.float64
    return torch.as_tensor(d, dtype=torch.float64).to(dtype=out_dtype, device=e.device)


def watson_mrgc_spacing_deg(eccentricity_deg, meridian="temporal", *, subtype: str = "onoff") -> torch.Tensor:
    r"""Midget RGC receptive-field spacing, degrees: the hexagonal spacing of :func:`watson_mrgc_density`,
    :math:`s = \sqrt{2/(\sqrt3\,d)}` (Watson 2014, eq. 9); ``subtype="on"``/``"off"`` is :math:`\sqrt2` times the
    ON+OFF spacing. Arguments as :func:`watson_mrgc_density`.

    Example:
        >>> import retinatorch as rt
        >>> round(float(rt.watson_mrgc_spacing_deg(0.0, subtype="on")) * 60, 4)  # Watson: 0.5299 arcmin
        0.5299
    """
    d = watson_mrgc_density(eccentricity_deg, meridian, subtype=subtype)
    return torch.sqrt(2.0 / (math.sqrt(3.0) * d))


def watson_mrgc_density_at(x_deg, y_deg, eye: str = "right", *, subtype: str = "onoff") -> np.ndarray:
    """:func:`watson_mrgc_density` at visual-field positions (x right, y up, degrees; retinatorch's mosaic
    convention) of the ``eye``: the right eye's temporal field is +x, the left eye's is -x. float64 NumPy."""
    _checks.check_choice(eye, "eye", ("right", "left"))
    factor = _subtype_factor(subtype)
    x = np.asarray(x_deg, dtype=np.float64)
    y = np.asarray(y_deg, dtype=np.float64)
    if eye == "left":
        x = -x
    r = np.hypot(x, y)
    angle = np.degrees(np.arctan2(y, x))
    return factor * _density_polar_np(r, angle, watson_constants())
