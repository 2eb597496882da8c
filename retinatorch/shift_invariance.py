r"""How large is the shift-invariant region? Differences between two front ends in units of photon noise.

The chapter asks over how large a field one PSF may stand for the eye's varying optics, and answers with a
practical criterion: the difference between a cone's excitations under two optics, in units of the Poisson
standard deviation of its excitation,

.. math::

    z_n = \frac{E^{a}_n - E^{b}_n}{\sqrt{E^{a}_n}},

so :math:`|z_n| < 1` means no single trial could tell the two apart. :func:`shift_invariance_z` computes it for
two front ends that share a cone mosaic; :func:`shift_invariant_field_deg` turns it into the radius around a point
(where the single PSF was measured) within which every cone keeps :math:`|z|` below a criterion.

References:
    Wandell, Brainard & Cottaris (2022) Visual encoding: Principles and software. Prog. Brain Res. 273, 199-229,
    doi:10.1016/bs.pbr.2022.04.006 (section 3.1.2, Fig. 6).

Example:
    >>> import torch, retinatorch as rt
    >>> fe = rt.FrontEnd.human(image_size=24, field_of_view_deg=0.3)
    >>> rgb = torch.rand(1, 3, 24, 24)
    >>> float(rt.shift_invariance_z(fe, fe, rgb).abs().max())
    0.0
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

import torch

from . import _checks

if TYPE_CHECKING:  # annotations only: the front end imports this module to choose a zone spacing
    from .frontend import FrontEnd

__all__ = ["ZoneSpacingChoice", "auto_zone_spacing", "shift_invariance_z", "shift_invariant_field_deg"]


def _check_pair(front_end_a, front_end_b) -> None:
    for name, fe in (("front_end_a", front_end_a), ("front_end_b", front_end_b)):
        if not callable(getattr(fe, "mean_excitations", None)) or getattr(fe, "sampler", None) is None:
            raise TypeError(
                f"{name} must be a FrontEnd (an object with mean_excitations(rgb) and a cone sampler), "
                f"got {type(fe).__name__}"
            )
    sa, sb = front_end_a.sampler, front_end_b.sampler
    if (
        sa.positions_deg.shape != sb.positions_deg.shape
        or not torch.equal(sa.positions_deg.cpu(), sb.positions_deg.cpu())
        or not torch.equal(sa.cone_types.cpu(), sb.cone_types.cpu())
    ):
        raise ValueError(
            f"the front ends must share a cone mosaic (same positions and types), got {sa.n_cones} and {sb.n_cones} "
            "cones at different positions: build both on one mosaic"
        )


def shift_invariance_z(front_end_a: FrontEnd, front_end_b: FrontEnd, rgb: torch.Tensor) -> torch.Tensor:
    """Each cone's difference between two front ends in Poisson standard deviations, ``(B, N)`` (module docstring).

    Args:
        front_end_a: the reference (its noise-free excitations set the standard deviation).
        front_end_b: the alternative (e.g. one PSF for the whole field), on the same cone mosaic.
        rgb: ``(B, P, H, W)`` display values in [0, 1].

    Returns:
        ``(B, N)`` :math:`(E^a - E^b)/\\sqrt{E^a}` from the noise-free excitations (:meth:`FrontEnd.mean_excitations`);
        0 where both are 0, ±inf where only :math:`E^b` is not (no photon noise can hide a difference from zero).

    Raises:
        TypeError: not front ends.
        ValueError: different mosaics, negative excitations under ``front_end_a`` (a Poisson mean is >= 0).
    """
    _check_pair(front_end_a, front_end_b)
    a = front_end_a.mean_excitations(rgb)
    b = front_end_b.mean_excitations(rgb)
    if _checks.input_checks_enabled() and a.numel() and bool((a < 0).any()):
        raise ValueError(
            f"front_end_a gives negative excitations (minimum {float(a.min()):.4g}), which have no Poisson standard "
            "deviation: use a display without negative spectra (clip_negative=True)"
        )
    diff = a - b
    z = diff / a.clamp(min=0).sqrt()
    return torch.where((a == 0) & (diff == 0), torch.zeros_like(z), z)


def shift_invariant_field_deg(
    front_end_single: FrontEnd,
    front_end_reference: FrontEnd,
    rgb: torch.Tensor,
    *,
    center_deg,
    criterion: float = 1.0,
) -> dict:
    """The largest field around ``center_deg`` over which one PSF keeps every cone's ``|z|`` below ``criterion``.

    ``z`` is :func:`shift_invariance_z` with the reference (e.g. a dense :class:`~retinatorch.optics.FieldOptics`
    front end, or the optics measured at each cone) as ``a`` and the single-PSF front end (its PSF measured at
    ``center_deg``) as ``b``, worst over the batch. The radius is the distance from ``center_deg`` to the nearest
    cone whose ``|z|`` reaches the criterion; when none does, the mosaic's farthest cone bounds it from below.

    Args:
        front_end_single: a front end with one PSF for the whole image.
        front_end_reference: the reference front end on the same mosaic.
        rgb: ``(B, P, H, W)`` the stimulus.
        center_deg: ``(x, y)`` where the single PSF was measured, degrees.
        criterion: the largest ``|z|`` allowed, > 0 (1: one Poisson standard deviation).

    Returns:
        ``{"radius_deg": float, "diameter_deg": float, "limited": bool, "z": (B, N), "distance_deg": (N,)}``;
        ``limited`` is False when no cone of the mosaic reaches the criterion (the radius is then a lower bound).
    """
    crit = _checks.check_positive_scalar(criterion, "criterion")
    cx, cy = _checks.check_point2(center_deg, "center_deg")
    z = shift_invariance_z(front_end_reference, front_end_single, rgb)
    p = front_end_reference.sampler.positions_deg.to(torch.float64)
    dist = torch.hypot(p[:, 0] - cx, p[:, 1] - cy)
    worst = z.detach().abs().amax(0) if z.shape[0] else torch.zeros_like(dist)
    over = worst.to(dist.device) >= crit
    if bool(over.any()):
        radius, limited = float(dist[over].min()), True
    else:
        radius, limited = (float(dist.max()) if dist.numel() else 0.0), False
    if not math.isfinite(radius):
        raise ValueError(f"the mosaic's positions are not finite, got a radius of {radius}")
    return {"radius_deg": radius, "diameter_deg": 2 * radius, "limited": limited, "z": z, "distance_deg": dist}


class ZoneSpacingChoice(NamedTuple):
    """What :func:`auto_zone_spacing` returns.

    Attributes:
        spacing_deg: the chosen zone spacing, degrees.
        front_end: the front end built with it.
        table: ``((spacing_deg, n_zones, max_abs_z), ...)``: each tried spacing's zoning error, the largest
            ``|z|`` over the cones and images against the reference, coarse to fine, up to the chosen one.
        reference_spacing_deg: the dense reference's spacing.
        reference: the reference front end.
    """

    spacing_deg: float
    front_end: FrontEnd
    table: tuple
    reference_spacing_deg: float
    reference: FrontEnd


def auto_zone_spacing(
    make_front_end: Callable[[float], FrontEnd],
    rgb: torch.Tensor,
    *,
    spacings_deg,
    reference_spacing_deg: float,
    criterion: float = 1.0,
) -> ZoneSpacingChoice:
    r"""The coarsest optics-zone spacing whose zoning error stays below ``criterion`` Poisson SDs.

    Each candidate spacing :math:`s` (coarse to fine) gives a front end whose excitations :math:`E^{(s)}` are
    compared with a dense reference's :math:`E^{ref}` (spacing ``reference_spacing_deg``, on the same mosaic):
    :math:`\max_{n,b} |E^{ref}_{bn} - E^{(s)}_{bn}| / \sqrt{E^{ref}_{bn}}` (:func:`shift_invariance_z`). The first
    spacing below the criterion is chosen; when none is, the reference itself. This is what
    ``FrontEnd.human(zone_spacing_deg="auto")`` runs, on dead-leaves images (the chapter's criterion, section 3.1.2).

    Args:
        make_front_end: builds a front end for a zone spacing (degrees), always on the same cone mosaic.
        rgb: ``(B, P, H, W)`` the probe images.
        spacings_deg: the candidates, strictly decreasing, each > ``reference_spacing_deg``.
        reference_spacing_deg: the dense reference's spacing, > 0.
        criterion: the largest ``|z|`` allowed, > 0.

    Returns:
        :class:`ZoneSpacingChoice`.

    Raises:
        ValueError: bad spacings or criterion.
    """
    if not callable(make_front_end):
        raise TypeError(f"make_front_end must be a callable spacing -> FrontEnd, got {type(make_front_end).__name__}")
    _checks.check_tensor(rgb, "rgb")
    if rgb.ndim != 4 or rgb.shape[0] == 0:
        raise ValueError(f"rgb must be (B, P, H, W) probe images with B >= 1, got shape {tuple(rgb.shape)}")
    crit = _checks.check_positive_scalar(criterion, "criterion")
    ref_s = _checks.check_positive_scalar(reference_spacing_deg, "reference_spacing_deg")
    if isinstance(spacings_deg, (str, bytes)) or not hasattr(spacings_deg, "__iter__"):
        raise TypeError(f"spacings_deg must be a sequence of spacings in degrees, got {spacings_deg!r}")
    cands = tuple(float(v) for v in spacings_deg)
    if not cands or any(not math.isfinite(v) or v <= ref_s for v in cands) or list(cands) != sorted(cands)[::-1]:
        raise ValueError(
            f"spacings_deg must be strictly decreasing, finite and above reference_spacing_deg={ref_s:g}, got {cands}"
        )
    if len(set(cands)) != len(cands):
        raise ValueError(f"spacings_deg must be strictly decreasing, got {cands}")
    reference = make_front_end(ref_s)
    table = []
    with torch.no_grad():
        for spacing in cands:
            fe = make_front_end(spacing)
            z = float(shift_invariance_z(reference, fe, rgb).abs().max())
            table.append((spacing, fe.n_zones, z))
            if z < crit:
                return ZoneSpacingChoice(spacing, fe, tuple(table), ref_s, reference)
    return ZoneSpacingChoice(ref_s, reference, tuple(table), ref_s, reference)
