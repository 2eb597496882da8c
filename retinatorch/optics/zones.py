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

normalised per cone: :math:`w_{kn} = \tilde w_{kn} / \sum_k \tilde w_{kn}` (the distances computed one by one, the
sum taken zone after zone). A raised-cosine zone reaches no
cone farther than one spacing, so a cone beyond one spacing of every zone has no weight at all; ISETBio then
divides by zero (NaN). Here that cone is an error that says where it is and which region covers it.

**The zones that reach a mosaic** (:func:`zones_reaching`): a zone's raw weight is exactly zero (in float64)
beyond its reach :math:`r` (:func:`zone_reach_deg`): :math:`r = s` for the raised cosine (:math:`\cos\pi = -1`),
and :math:`r = \sigma\sqrt{2 \cdot 746}` (about 19.3 s) for the Gaussian, where :math:`\exp(-\tfrac12 (d/\sigma)^2)`
underflows to zero. A zone farther than its reach from every cone of a mosaic adds exactly nothing to any cone's
weights, normalisation included, so it can be left out of the grid before its optics are built.

References:
    ISETBio, ``cones/cmosaic/@cMosaic/oiEnsembleGenerate.m`` (github.com/isetbio/isetbio).
    Cottaris, Wandell, Rieke & Brainard (2020) J. Vis. 20(7):17, doi:10.1167/jov.20.7.17.

Example:
    >>> centers = zone_grid_deg(2.0, (3.0, 16.0), (5.5, 0.0))   # ISETBio's 4x18 deg demo at (5.5, 0)
    >>> centers.shape
    torch.Size([20, 2])
    >>> w = merging_weights(torch.tensor([[5.5, 0.0]], dtype=torch.float64), centers, 2.0)
    >>> round(float(w.sum()), 12)
    1.0
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .. import _checks

__all__ = ["ZoneDefaults", "ZONE", "WEIGHTINGS", "zone_grid_deg", "merging_weights", "zone_reach_deg", "zones_reaching"]

#: The weighting profiles ISETBio offers (its own names).
WEIGHTINGS = ("raised cosine", "Gaussian")


@dataclass(frozen=True)
class ZoneDefaults:
    """The zone grid's and merging weights' constants (ISETBio's ``computeMergingWeights``), in one place."""

    weighting: str = "raised cosine"
    min_distance_deg: float = 0.01  # distances are floored here ("avoid dividing with too small distances")
    gaussian_sigma_per_spacing: float = 0.5  # sigma = spacing / 2
    #: the Gaussian's exponent beyond which exp(-x) is exactly 0 in float64 (it underflows past x = 745.13; rounded
    #: up, so the reach is an upper bound)
    gaussian_underflow_exponent: float = 746.0
    #: added to a zone's reach when pruning (degrees): far above the round-off of the distances (a few ulp), so that
    #: no zone with a non-zero weight is ever left out
    reach_margin_deg: float = 1e-6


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


def _checked_points(positions_deg, zone_centers_deg, *, require: str) -> tuple:
    """``(positions, centres)`` checked as ``(n, 2)`` finite tensors, the one named by ``require`` non-empty."""
    p = _checks.check_tensor(positions_deg, "positions_deg")
    z = _checks.check_tensor(zone_centers_deg, "zone_centers_deg")
    for t, name in ((p, "positions_deg"), (z, "zone_centers_deg")):
        if t.ndim != 2 or t.shape[1] != 2:
            raise ValueError(f"{name} must have shape (n, 2), got {tuple(t.shape)}")
    if require == "zone_centers_deg" and z.shape[0] == 0:
        raise ValueError("zone_centers_deg holds no zone")
    if require == "positions_deg" and p.shape[0] == 0:
        raise ValueError("positions_deg holds no receptor: there is nothing for the zones to reach")
    _checks.check_finite(z, "zone_centers_deg")
    _checks.check_finite(p, "positions_deg")
    return p, z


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
    # (a NaN centre would spread through every receptor's normalisation)
    p, z = _checked_points(positions_deg, zone_centers_deg, require="zone_centers_deg")
    dtype = p.dtype if p.is_floating_point() else torch.float64
    p, z = p.to(dtype), z.to(dtype=dtype, device=p.device)
    # each distance on its own (not cdist's |x|² + |y|² − 2x·y matrix form, whose rounding depends on the other
    # rows), and the zones summed one after another (x + 0 = x): a zone whose weights are all zero, left out or
    # kept, changes no bit of the others' weights (zones_reaching)
    d = torch.cdist(z, p, compute_mode="donot_use_mm_for_euclid_dist").clamp(min=defaults.min_distance_deg)  # (K, N)
    if weighting == "raised cosine":
        raw = 0.5 * (1 + torch.cos(math.pi * torch.clamp(d / s, max=1.0)))
    else:
        raw = torch.exp(-0.5 * (d / (defaults.gaussian_sigma_per_spacing * s)) ** 2)
    total = raw[0]
    for row in raw[1:]:
        total = total + row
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


def zone_reach_deg(zone_spacing_deg: float, *, weighting: str = ZONE.weighting, defaults: ZoneDefaults = ZONE) -> float:
    r"""The distance beyond which a zone's raw merging weight is exactly zero in float64, degrees (module docstring).

    .. math::

        r = s \;\;\text{(raised cosine)}, \qquad
        r = \sigma \sqrt{2 x_u},\; \sigma = s/2,\; x_u = 746 \;\;\text{(Gaussian: } e^{-x} = 0 \text{ for } x > x_u)

    (float32 weights underflow sooner, so :math:`r` bounds their reach too).

    Args:
        zone_spacing_deg: the zones' spacing s, degrees, > 0.
        weighting: ``"raised cosine"`` or ``"Gaussian"``.
        defaults: the constants (:class:`ZoneDefaults`).

    Returns:
        r, degrees.

    Example:
        >>> zone_reach_deg(1.0), round(zone_reach_deg(1.0, weighting="Gaussian"), 2)
        (1.0, 19.31)
    """
    s = _checks.check_positive_scalar(zone_spacing_deg, "zone_spacing_deg")
    weighting = _checks.check_choice(weighting, "weighting", WEIGHTINGS)
    if weighting == "raised cosine":
        return s
    return defaults.gaussian_sigma_per_spacing * s * math.sqrt(2 * defaults.gaussian_underflow_exponent)


def zones_reaching(
    positions_deg,
    zone_centers_deg,
    zone_spacing_deg: float,
    *,
    weighting: str = ZONE.weighting,
    defaults: ZoneDefaults = ZONE,
) -> torch.Tensor:
    r"""``(K,)`` bool: which zones can weigh on at least one of the receptors (module docstring).

    Zone k is kept when its centre lies within its reach of a receptor,
    :math:`\min_n \lVert \mathbf p_n - \mathbf z_k \rVert < r + \delta` (:func:`zone_reach_deg`, :math:`\delta` =
    ``defaults.reach_margin_deg``). Every zone left out has a raw weight of exactly zero at every receptor, so
    :func:`merging_weights` over the kept zones equals the whole grid's rows for them (the left-out rows are zero);
    a kept zone may still weigh nothing (within the margin of its reach).

    Args:
        positions_deg: ``(N, 2)`` receptor positions (x, y), degrees, N >= 1.
        zone_centers_deg: ``(K, 2)`` zone centres, degrees.
        zone_spacing_deg: the zones' spacing s, degrees, > 0.
        weighting: ``"raised cosine"`` or ``"Gaussian"``.
        defaults: the constants (:class:`ZoneDefaults`).

    Returns:
        ``(K,)`` bool, on the centres' device. The nearest receptor of each centre is found with a k-d tree
        (``scipy.spatial.cKDTree``, exact distances), so the cost is O((N + K) log N), not O(KN).

    Raises:
        ValueError: a bad shape, spacing or weighting, no receptor, a position or centre that is not finite.

    Example:
        >>> centers = zone_grid_deg(1.0, (20.0, 20.0), (0.0, 0.0))
        >>> mosaic = torch.tensor([[-0.9, -0.9], [0.9, 0.9]], dtype=torch.float64)
        >>> len(centers), int(zones_reaching(mosaic, centers, 1.0).sum())
        (492, 7)
    """
    from scipy.spatial import cKDTree

    reach = zone_reach_deg(zone_spacing_deg, weighting=weighting, defaults=defaults)
    p, z = _checked_points(positions_deg, zone_centers_deg, require="positions_deg")
    tree = cKDTree(p.detach().to("cpu", torch.float64).numpy())
    nearest, _ = tree.query(z.detach().to("cpu", torch.float64).numpy(), k=1)
    return torch.as_tensor(nearest < reach + defaults.reach_margin_deg, device=z.device)
