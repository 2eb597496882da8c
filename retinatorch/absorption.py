r"""Beer–Lambert absorption, written once: a pigment's absorptance and a filter's transmittance.

A layer of peak optical density :math:`D` (axial, base 10) whose absorbance spectrum is :math:`A(\lambda)`
(normalised to a peak of 1) absorbs the fraction

.. math:: \alpha(\lambda) = 1 - 10^{-D\,A(\lambda)}

of the quanta that enter it (the photopigment's absorptance: cones, rods, melanopsin, the CIE 170 fundamentals), and
a filter of density :math:`d` on a unit-density spectrum :math:`\delta(\lambda)` transmits

.. math:: T(\lambda) = 10^{-d\,\delta(\lambda)}

(the lens and the macular pigment). Both broadcast their arguments and follow their dtype and device; they are
differentiable in either.

References:
    Stockman & Sharpe (2000) Vision Res. 40, 1711, doi:10.1016/S0042-6989(00)00021-3 (the self-screening form).
    CIE 170-1:2006, Fundamental chromaticity diagram with physiological axes, Part 1.

Example:
    >>> import torch
    >>> from retinatorch.absorption import absorptance, transmittance
    >>> one = torch.tensor(1.0, dtype=torch.float64)
    >>> round(float(absorptance(0.5 * one, one)), 6)  # 1 - 10^-0.5
    0.683772
    >>> round(float(transmittance(2.0 * one, 0.5 * one)), 12)  # 10^-1
    0.1
"""

from __future__ import annotations

import torch

__all__ = ["absorptance", "transmittance"]


def absorptance(optical_density, absorbance) -> torch.Tensor:
    r"""The fraction of quanta absorbed, :math:`1 - 10^{-D A}` (module docstring).

    Args:
        optical_density: peak axial optical density :math:`D` (base 10), broadcasting with ``absorbance``.
        absorbance: the absorbance spectrum :math:`A(\lambda)`, peak 1.

    Returns:
        The absorptance, in [0, 1) for non-negative arguments, of the broadcast shape.
    """
    return 1 - 10.0 ** (-optical_density * absorbance)


def transmittance(density, unit_density) -> torch.Tensor:
    r"""The fraction of quanta transmitted by a filter, :math:`10^{-d \delta}` (module docstring).

    Args:
        density: the filter's density scale :math:`d`, broadcasting with ``unit_density``.
        unit_density: its unit-density spectrum :math:`\delta(\lambda)`.

    Returns:
        The transmittance, in (0, 1] for non-negative arguments, of the broadcast shape.
    """
    return 10.0 ** (-density * unit_density)
