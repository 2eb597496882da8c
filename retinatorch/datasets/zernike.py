"""Measured human wavefronts (OSA Zernike coefficients, µm) shipped in ``data/zernike``.

- Thibos et al. (2002) virtual-eyes statistics for 3.0/4.5/6.0/7.5 mm pupils (mean, covariance
  and 100 (70 at 7.5 mm) individual right/left eyes), measured at 550 nm. **Research use only.**
- Jaeken & Artal (2012): 130 subjects, both eyes, horizontal meridian −40..40° in 1° steps, 4 mm pupil.
- Polans et al. (2015): 10 right eyes, 891 positions (horizontal −40..40°, vertical −25..25°), 4 mm pupil.

References:
    Thibos, Hong, Bradley & Cheng (2002) J. Opt. Soc. Am. A 19, 2329, doi:10.1364/JOSAA.19.002329.
    Jaeken & Artal (2012) Invest. Ophthalmol. Vis. Sci. 53, 3405, doi:10.1167/iovs.11-8993.
    Polans, Jaeken, McNabb, Artal & Izatt (2015) Optica 2, 124, doi:10.1364/OPTICA.2.000124.
"""

from __future__ import annotations

import numpy as np
import torch

from ._io import load_npz, read_table

THIBOS_PUPILS_MM = (3.0, 4.5, 6.0, 7.5)
JAEKEN_ARTAL_PUPIL_MM = 4.0
POLANS_PUPIL_MM = 4.0
EYES = ("right", "left")


def thibos_pupil_for(pupil_diameter_mm: float) -> float:
    """Smallest Thibos measurement pupil >= the requested calculation pupil (ISETBio picks the same)."""
    for p in THIBOS_PUPILS_MM:
        if pupil_diameter_mm <= p + 1e-9:
            return p
    raise ValueError(f"pupil_diameter_mm must be <= 7.5 mm (largest Thibos measurement pupil), got {pupil_diameter_mm}")


def _thibos(pupil_mm: float, kind: str):
    if pupil_mm not in THIBOS_PUPILS_MM:
        raise ValueError(f"Thibos data exist for measured pupils {THIBOS_PUPILS_MM} mm, got {pupil_mm}")
    return read_table(f"zernike/thibos2002_pupil{int(round(pupil_mm * 10))}_{kind}.csv")


def thibos_mean(measured_pupil_diameter_mm: float = 3.0) -> torch.Tensor:
    """Sample-mean coefficients ``(J,)`` µm (J = 15, 28, 36, 66 for 3/4.5/6/7.5 mm)."""
    return torch.as_tensor(_thibos(measured_pupil_diameter_mm, "mean")["coefficient_um"])


def thibos_covariance(measured_pupil_diameter_mm: float = 3.0) -> torch.Tensor:
    """Covariance ``(J, J)`` µm² of the coefficients."""
    t = _thibos(measured_pupil_diameter_mm, "cov")
    return torch.as_tensor(t.matrix([c for c in t.columns if c != "j"]))


def thibos_subjects(measured_pupil_diameter_mm: float = 3.0, eye: str = "right") -> torch.Tensor:
    """Individual eyes ``(S, J)`` µm (S = 100, or 70 at 7.5 mm)."""
    if eye not in EYES:
        raise ValueError(f"eye must be one of {EYES}, got {eye!r}")
    t = _thibos(measured_pupil_diameter_mm, "od_subjects" if eye == "right" else "os_subjects")
    return torch.as_tensor(t.matrix([c for c in t.columns if c != "j"]).T)


def jaeken_artal() -> dict:
    """``zcoeffs_um (130, 2, 81, 15)`` [subject, eye (right, left), ecc −40..40°, j 0..14] and the eccentricities."""
    z = load_npz("zernike/jaeken_artal2012.npz")
    return {
        "zcoeffs_um": torch.as_tensor(z["zcoeffs_um"]),
        "horizontal_ecc_deg": torch.as_tensor(z["horizontal_ecc_deg"].astype(np.float64)),
    }


def polans() -> dict:
    """``zcoeffs_um (10, 891, 21)`` (j 0..20, j < 3 zero), with per-position horizontal/vertical eccentricity."""
    z = load_npz("zernike/polans2015.npz")
    data = z["data"]
    coeffs = np.zeros(data.shape[:2] + (21,))
    coeffs[..., 3:] = data[..., 2:]
    return {
        "zcoeffs_um": torch.as_tensor(coeffs),
        "vertical_ecc_deg": torch.as_tensor(data[..., 0]),
        "horizontal_ecc_deg": torch.as_tensor(data[..., 1]),
    }
