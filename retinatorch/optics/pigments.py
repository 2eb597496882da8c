r"""Pre-receptoral filters: lens and macular pigment transmittance.

.. math:: T(\lambda) = 10^{-d\,\delta(\lambda)}

with :math:`\delta` the unit-density spectrum and :math:`d` the peak optical density (lens: ISETBio's
``Lens`` default density 1 on ``lensDensity.mat``; macular: ISETBio's ``Macular`` default 0.35 on
``macularPigment.mat`` divided by its 0.3521 peak). Tables cover 390–830 nm; other wavelengths
raise ``ValueError`` (ISETBio silently sets the density to 0 outside the table).

References:
    Stockman, Sharpe & Fach (1999) Vision Res. 39, 2901, doi:10.1016/S0042-6989(98)00225-9.
    Bone, Landrum & Cains (1992) Vision Res. 32, 105, doi:10.1016/0042-6989(92)90118-3.
"""

from __future__ import annotations

import torch

from ..absorption import transmittance
from ..datasets.pigments import lens_unit_density, macular_unit_density

__all__ = ["lens_transmittance", "macular_transmittance"]


def _density(density, like: torch.Tensor) -> torch.Tensor:
    d = density if isinstance(density, torch.Tensor) else torch.tensor(float(density), dtype=torch.float64)
    if not bool(torch.isfinite(d).all()) or bool((d < 0).any()):
        raise ValueError(f"density must be finite and >= 0, got {d.tolist()}")
    return d.to(like.dtype) if d.is_floating_point() else d.to(torch.float64)


def lens_transmittance(wavelengths_nm, density=1.0) -> torch.Tensor:
    """Lens transmittance ``(L,)`` (float64; differentiable in a tensor ``density``)."""
    unit = lens_unit_density(wavelengths_nm)
    return transmittance(_density(density, unit), unit)


def macular_transmittance(wavelengths_nm, density=0.35) -> torch.Tensor:
    """Macular pigment transmittance ``(L,)`` for a peak optical density ``density`` (ISETBio default 0.35)."""
    unit = macular_unit_density(wavelengths_nm)
    return transmittance(_density(density, unit), unit)
