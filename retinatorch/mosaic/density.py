r"""Cone density over the retina (Curcio et al. 1990) and visual-field <-> retina geometry.

Retinal angle convention (as ISETBio's ``coneDensityReadData``): for the **right eye** 0° is the
temporal retina, 90° superior, 180° nasal, 270° inferior; the **left eye** is mirrored (0° nasal,
180° temporal). Density is interpolated linearly in eccentricity (mm, Watson 2014 conversion of
degrees) along each principal meridian and linearly in angle between the two neighbouring meridians.

Visual field -> retina: the optics invert the image, so a visual-field point at polar angle
:math:`\phi` (0° = right, 90° = up, seen by the observer) falls on the retina at
:math:`\alpha = \phi + 180°`: for the right eye the right visual field lands on the nasal retina and
the upper field on the inferior retina. With the mirrored left-eye convention the same formula holds
for both eyes (:func:`visual_field_to_retinal_angle`).

Densities per deg² use the local area magnification of the Watson map,
:math:`(dr_\mathrm{mm}/dr_\mathrm{deg})(r_\mathrm{mm}/r_\mathrm{deg})` (radial × tangential).

References:
    Curcio, Sloan, Kalina & Hendrickson (1990) Human photoreceptor topography. J. Comp. Neurol. 292,
    497, doi:10.1002/cne.902920402.
    Watson (2014) J. Vis. 14(7):15, doi:10.1167/14.7.15.
"""

from __future__ import annotations

import numpy as np
import torch

from .. import _checks
from ..datasets._io import read_table
from ..units import area_magnification_mm2_per_deg2, mm_to_deg, watson_mm, watson_mm_per_deg

__all__ = [
    "cone_density_per_mm2",
    "cone_density_per_deg2",
    "visual_field_to_retinal_angle",
    "mm_per_deg",
    "hex_spacing",
    "meridian_interpolation",
    "retinal_eccentricity_mm",
]

_MERIDIANS_RIGHT = (("temporal", 0.0), ("superior", 90.0), ("nasal", 180.0), ("inferior", 270.0))
_MERIDIANS_LEFT = (("nasal", 0.0), ("superior", 90.0), ("temporal", 180.0), ("inferior", 270.0))


def _curcio():
    t = read_table("cones/cone_density_curcio1990.csv")
    out = {}
    for name in ("nasal", "temporal", "superior", "inferior"):
        m = t["meridian"] == name
        out[name] = (t["ecc_mm"][m], t["density_per_mm2"][m])
    return out


def retinal_eccentricity_mm(eccentricity_deg) -> np.ndarray:
    """Watson (2014) visual-field eccentricity (deg) -> retinal eccentricity (mm), of ``|d|``, float64 NumPy
    (:func:`retinatorch.units.deg_to_mm`'s polynomial)."""
    return watson_mm(np.abs(np.asarray(eccentricity_deg, dtype=np.float64)))


def mm_per_deg(eccentricity_deg):
    """Radial magnification dr_mm/dr_deg of the Watson (2014) map at an eccentricity (mm/deg), float64 NumPy
    (:func:`retinatorch.units.mm_per_deg`'s polynomial)."""
    return watson_mm_per_deg(np.abs(np.asarray(eccentricity_deg, dtype=np.float64)))


def meridian_interpolation(table: dict, eccentricity_deg, angle_deg, eye: str, *, table_name: str) -> np.ndarray:
    """A receptor density from Curcio-style tables on the four retinal meridians, float64 NumPy.

    Each meridian's table (``table[name] = (ecc_mm, density)``, names ``"temporal"``, ``"superior"``, ``"nasal"``,
    ``"inferior"``) is interpolated linearly at the retinal eccentricity (Watson 2014), then linearly in the retinal
    angle between the two neighbouring meridians (0° temporal in the right eye, nasal in the left; 90° superior).

    Raises:
        ValueError: an eccentricity beyond the shortest meridian's table (``table_name`` names it).
    """
    ecc_mm = retinal_eccentricity_mm(eccentricity_deg)
    meridians = _MERIDIANS_RIGHT if eye == "right" else _MERIDIANS_LEFT
    max_mm = min(float(table[name][0].max()) for name, _ in meridians)
    if np.any(ecc_mm > max_mm + 1e-12):
        raise ValueError(
            f"eccentricity_deg must be <= {float(mm_to_deg(float(max_mm))):.1f} deg (the {table_name} ends "
            f"at {max_mm:g} mm on one meridian), got {float(np.max(eccentricity_deg)):.3g}"
        )
    values = np.stack([np.interp(ecc_mm, *table[name]) for name, _ in meridians])  # (4, ...)
    a = np.mod(angle_deg, 360.0)
    k = np.floor(a / 90.0).astype(int) % 4
    t = (a - 90.0 * np.floor(a / 90.0)) / 90.0
    lo = np.take_along_axis(values, k[None], 0)[0]
    hi = np.take_along_axis(values, ((k + 1) % 4)[None], 0)[0]
    return lo * (1 - t) + hi * t


def _density_np(ecc_deg, angle_deg, eye):
    return meridian_interpolation(_curcio(), ecc_deg, angle_deg, eye, table_name="Curcio table")


def cone_density_per_mm2(eccentricity_deg, angle_deg=0.0, eye: str = "right") -> torch.Tensor:
    """Cone density (cones/mm²) at retinal eccentricity (deg) and retinal angle (module docstring).

    Args:
        eccentricity_deg: tensor or array of eccentricities, degrees (>= 0).
        angle_deg: retinal polar angle, degrees (broadcasts with ``eccentricity_deg``).
        eye: ``"right"`` or ``"left"``.

    Returns:
        float64 tensor of the broadcast shape.
    """
    _checks.check_choice(eye, "eye", ("right", "left"))
    e = _checks.as_tensor(eccentricity_deg, "eccentricity_deg", dtype=torch.float64)
    a = _checks.as_tensor(angle_deg, "angle_deg", dtype=torch.float64)
    _checks.check_finite(e, "eccentricity_deg")
    _checks.check_finite(a, "angle_deg")
    if bool((e < 0).any()):
        raise ValueError(f"eccentricity_deg must be >= 0, got minimum {float(e.min())}")
    e, a = torch.broadcast_tensors(e, a)
    return torch.as_tensor(_density_np(e.numpy(), a.numpy(), eye))


def visual_field_to_retinal_angle(x_deg, y_deg):
    """Retinal polar angle (deg, module convention) of visual-field positions (x right, y up)."""
    return np.mod(np.degrees(np.arctan2(np.asarray(y_deg), np.asarray(x_deg))) + 180.0, 360.0)


def cone_density_per_deg2(x_deg, y_deg, eye: str = "right") -> np.ndarray:
    """Cone density per deg² of visual angle at visual-field positions (numpy, float64)."""
    x = np.asarray(x_deg, dtype=np.float64)
    y = np.asarray(y_deg, dtype=np.float64)
    ecc = np.hypot(x, y)
    dens_mm2 = _density_np(ecc, visual_field_to_retinal_angle(x, y), eye)
    return dens_mm2 * area_magnification_mm2_per_deg2(ecc)


def hex_spacing(density):
    """Centre-to-centre spacing of a hexagonal lattice of the given density: √(2/(√3 ρ))."""
    return np.sqrt(2.0 / (np.sqrt(3.0) * np.asarray(density, dtype=np.float64)))
