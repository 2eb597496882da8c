r"""Optics zones across the visual field: ISETBio's hexagonal sampling grid and its merging weights.

ISETBio models a field larger than one PSF's region of shift invariance as an *optics ensemble*
(``cMosaic.oiEnsembleGenerate`` with an ``oiSamplingGridStruct``, then ``cMosaic.computeForOIensemble``): K
shift-invariant optics, each measured at a zone centre :math:`\mathbf z_k`, and for each cone :math:`n` the mix

.. math::

    E_n = \sum_{k=1}^{K} w_{k n}\, E_n^{(k)}, \qquad \sum_k w_{kn} = 1,

of its excitations :math:`E_n^{(k)}` under each zone's optics. This module holds the two geometric parts.

**The zone grid** (ISETBio's ``oiSamplingGridFromStruct``): a hexagonal lattice of spacing :math:`s`,

.. math::

    x_{ij} = j\,s + (i \bmod 2)\,\tfrac{s}{2}, \qquad y_{ij} = i\,s\,\tfrac{\sqrt 3}{2},
    \qquad i = 0 \ldots \lceil H / (s\sqrt3/2) \rceil + 1,\; j = 0 \ldots \lceil W/s \rceil + 1,

keeping the nodes with :math:`x \le W` and :math:`y \le H` (the region's width and height), then shifted so
that their mean lies at the region's centre, and sorted by distance from the fovea (a stable sort).

**The merging weights** (ISETBio's ``computeMergingWeights``): with :math:`d_{kn} = \max(0.01°,
\lVert \mathbf p_n - \mathbf z_k \rVert)`,

.. math::

    \tilde w_{kn} = \tfrac12\big(1 + \cos(\pi \min(1, d_{kn}/s))\big) \;\;\text{(raised cosine)}, \qquad
    \tilde w_{kn} = \exp\!\big(-\tfrac12 (d_{kn}/\sigma)^2\big),\; \sigma = s/2 \;\;\text{(Gaussian)},

normalised per cone: :math:`w_{kn} = \tilde w_{kn} / \sum_k \tilde w_{kn}`. A raised-cosine zone reaches no
cone farther than one spacing, so a cone beyond one spacing of every zone has no weight at all; ISETBio then
divides by zero (NaN). Here that cone is an error that says where it is and which region covers it.

References:
    ISETBio, ``cones/cmosaic/@cMosaic/oiEnsembleGenerate.m`` (github.com/isetbio/isetbio).
    Cottaris, Wandell, Rieke & Brainard (2020) J. Vis. 20(7):17, doi:10.1167/jov.20.7.17.

Example:
    >>> centers = zone_grid_deg(2.0, (3.0, 16.0), (5.5, 0.0))   # ISETBio's 4x18 deg demo at (5.5, 0)
    >>> centers.shape
    torch.Size([20, 2])
    >>> w = merging_weights(torch.tensor([[5.5, 0.0]], dtype=torch.float64), centers, 2.0)
    >>> float(w.sum())
    1.0
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .. import _checks

__all__ = ["ZoneDefaults", "ZONE", "WEIGHTINGS", "zone_grid_deg", "merging_weights"]

#: The weighting profiles ISETBio offers (its own names).
WEIGHTINGS = ("raised cosine", "Gaussian")


@dataclass(frozen=True)
class ZoneDefaults:
    """The zone grid's and merging weights' constants (ISETBio's ``computeMergingWeights``), in one place."""

    weighting: str = "raised cosine"
    min_distance_deg: float = 0.01  # distances are floored here ("avoid dividing with too small distances")
    gaussian_sigma_per_spacing: float = 0.5  # sigma = spacing / 2


ZONE = ZoneDefaults()


def zone_grid_deg(
    zone_spacing_deg: float, region_size_deg, region_center_deg, *, max_zones: int | None = None
) -> torch.Tensor:
    """Zone centres ``(K, 2)`` (x, y) in degrees on ISETBio's hexagonal grid (module docstring), float64.

    Args:
        zone_spacing_deg: the grid spacing s, degrees, > 0.
        region_size_deg: ``(width, height)`` of the region the zones cover, degrees, each >= 0.
        region_center_deg: ``(x, y)`` of the region's centre, degrees.
        max_zones: refuse a grid of more nodes than this, before listing them (None: no bound).

    Returns:
        ``(K, 2)``, sorted by distance from the fovea (ties in the grid's order).

    Raises:
        ValueError: a spacing that is not finite and > 0, a negative or non-finite size, a centre that is not two
            finite numbers, more than ``max_zones`` nodes.
    """
    s = _checks.check_positive_scalar(zone_spacing_deg, "zone_spacing_deg")
    width, height = _checks.check_point2(region_size_deg, "region_size_deg")
    if width < 0 or height < 0:
        raise ValueError(f"region_size_deg must be (width, height) >= 0, got {(width, height)}")
    cx, cy = _checks.check_point2(region_center_deg, "region_center_deg")
    dx, dy = s, s * math.sqrt(3) / 2
    if max_zones is not None:  # the node count, bounded before the nodes are listed
        count = (math.floor(width / dx) + 1) * (math.floor(height / dy) + 1)
        if count > max_zones:
            raise ValueError(
                f"zone_spacing_deg={s:g} over a {width:g} x {height:g} deg region gives about {count} zones, more "
                f"than max_zones={max_zones} (each builds its own PSFs): use a larger spacing or a smaller "
                "zone_region_deg"
            )
    cols, rows = math.ceil(width / dx) + 2, math.ceil(height / dy) + 2
    nodes = [
        (col * dx + (row % 2) * (dx / 2), row * dy)
        for row in range(rows)
        for col in range(cols)
        if col * dx + (row % 2) * (dx / 2) <= width and row * dy <= height
    ]
    xy = np.asarray(nodes, dtype=np.float64)
    xy = xy - xy.mean(0) + np.array([cx, cy])
    order = np.argsort((xy**2).sum(1), kind="stable")
    return torch.as_tensor(xy[order])


def merging_weights(
    positions_deg: torch.Tensor,
    zone_centers_deg: torch.Tensor,
    zone_spacing_deg: float,
    *,
    weighting: str = ZONE.weighting,
    defaults: ZoneDefaults = ZONE,
) -> torch.Tensor:
    """Each receptor's weight on each zone ``(K, N)``, columns summing to 1 (module docstring).

    Args:
        positions_deg: ``(N, 2)`` receptor positions (x, y), degrees.
        zone_centers_deg: ``(K, 2)`` zone centres, degrees.
        zone_spacing_deg: the zones' spacing s, degrees, > 0.
        weighting: ``"raised cosine"`` or ``"Gaussian"`` (ISETBio's names).
        defaults: the constants (:class:`ZoneDefaults`).

    Returns:
        ``(K, N)`` in the positions' floating dtype (float64 for other inputs), on their device.

    Raises:
        ValueError: a bad weighting, spacing or shape; a receptor that no zone reaches (every zone farther than
            one spacing under the raised cosine, or all weights underflowing under the Gaussian).
    """
    s = _checks.check_positive_scalar(zone_spacing_deg, "zone_spacing_deg")
    if s <= defaults.min_distance_deg:
        raise ValueError(
            f"zone_spacing_deg must exceed the weights' distance floor of {defaults.min_distance_deg} deg (ISETBio's "
            f"minimum distance; a raised-cosine zone would reach no receptor), got {s}"
        )
    weighting = _checks.check_choice(weighting, "weighting", WEIGHTINGS)
    p = _checks.check_tensor(positions_deg, "positions_deg")
    z = _checks.check_tensor(zone_centers_deg, "zone_centers_deg")
    for t, name in ((p, "positions_deg"), (z, "zone_centers_deg")):
        if t.ndim != 2 or t.shape[1] != 2:
            raise ValueError(f"{name} must have shape (n, 2), got {tuple(t.shape)}")
    if z.shape[0] == 0:
        raise ValueError("zone_centers_deg holds no zone")
    _checks.check_finite(z, "zone_centers_deg")  # (a NaN centre would spread through every receptor's normalisation)
    _checks.check_finite(p, "positions_deg")
    dtype = p.dtype if p.is_floating_point() else torch.float64
    p, z = p.to(dtype), z.to(dtype=dtype, device=p.device)
    d = torch.cdist(z, p).clamp(min=defaults.min_distance_deg)  # (K, N)
    if weighting == "raised cosine":
        raw = 0.5 * (1 + torch.cos(math.pi * torch.clamp(d / s, max=1.0)))
    else:
        raw = torch.exp(-0.5 * (d / (defaults.gaussian_sigma_per_spacing * s)) ** 2)
    total = raw.sum(0)
    lost = total <= 0
    if bool(lost.any()):
        i = int(torch.nonzero(lost)[0])
        raise ValueError(
            f"{int(lost.sum())} of {p.shape[0]} receptors are reached by no zone (with {weighting!r} weights every "
            f"zone centre is too far), e.g. the one at ({float(p[i, 0]):.4g}, {float(p[i, 1]):.4g}) deg, "
            f"{float(d[:, i].min()):.4g} deg from the nearest of {z.shape[0]} zones spaced {s:g} deg: let the zones "
            "cover the whole mosaic (zone_region_deg) or use a larger zone_spacing_deg"
        )
    return raw / total
