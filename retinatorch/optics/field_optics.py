r"""``FieldOptics``: shift-variant optics across the visual field, as ISETBio's optics ensemble.

The eye's point spread function changes across the visual field (Polans et al. 2015; Jaeken & Artal 2012). Over a
field larger than one PSF's region of shift invariance, ISETBio (``cMosaic.oiEnsembleGenerate`` +
``cMosaic.computeForOIensemble``) uses K shift-invariant optics, each measured at a zone centre
:math:`\mathbf z_k` of a hexagonal grid, and mixes each cone's K excitations with merging weights:

.. math::

    E_n = \sum_{k=1}^{K} w_{kn}\, E_n^{(k)}, \qquad
    E_n^{(k)} = \text{the cone's excitation under zone } k\text{'s optics (over the whole image)},

with :math:`w_{kn}` the raised-cosine (or Gaussian) weights of :mod:`retinatorch.optics.zones`, normalised per cone.
This layer holds the K zones (each a :class:`~retinatorch.optics.WavefrontOptics` for the whole image, sharing
wavelengths, pixel grid, padding and the image's field position) and their centres; :meth:`merging_weights`
gives the weights of any receptor positions. Its :meth:`forward` is the definition: the K retinal images of a
radiance. A front end mixes the excitations (``FrontEnd(display, field_optics, sampler)``).

The subject constructors (:meth:`FieldOptics.from_polans`, :meth:`FieldOptics.from_jaeken_artal`) take the cones
they serve (``receptor_positions_deg``, as ``FrontEnd.human`` passes its mosaic's) and build only the zones of the
grid that reach one of them (:func:`~retinatorch.optics.zones.zones_reaching`): a zone farther than its reach
(one spacing, for the raised cosine) from every cone has a weight of exactly zero on every cone, so leaving it out
changes no cone's excitation, and its PSFs are never computed. A zone region much larger than the mosaic then
costs the zones over the mosaic alone.

References:
    ISETBio, ``cones/cmosaic/@cMosaic/oiEnsembleGenerate.m`` and ``computeForOIensemble.m``.
    Polans, Jaeken, McNabb, Artal & Izatt (2015) Optica 2, 124, doi:10.1364/OPTICA.2.000124.
    Jaeken & Artal (2012) Invest. Ophthalmol. Vis. Sci. 53, 3405, doi:10.1167/iovs.11-8993.

Example:
    >>> import torch, retinatorch as rt
    >>> wl = rt.wavelengths_nm(500, 600, 50)
    >>> fo = rt.FieldOptics.from_polans(subject_rank=1, wavelengths_nm=wl, pixel_size_deg=1 / 30,
    ...                                 image_size=(24, 48), image_center_deg=(5.0, 0.0), zone_spacing_deg=0.8)
    >>> fo.n_zones, tuple(fo.zone_centers_deg.shape)
    (5, (5, 2))
    >>> fo(torch.ones(1, 3, 24, 48)).shape  # one retinal image per zone
    torch.Size([1, 5, 3, 24, 48])
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
from torch import nn

from .. import _checks
from .wavefront_optics import WavefrontOptics, shared_pupil_grids
from .zones import WEIGHTINGS, ZONE, merging_weights, zone_grid_deg, zone_reach_deg, zones_reaching

__all__ = ["FieldOptics", "FieldOpticsDefaults"]


@dataclass(frozen=True)
class FieldOpticsDefaults:
    """Every default of :class:`FieldOptics` and its subject constructors, in one place."""

    weighting: str = ZONE.weighting
    pupil_diameter_mm: float = 3.0  # the calculation pupil of the subject constructors (ISETBio's default)
    max_zones: int = 2000  # the subject constructors refuse more zones (each is a full optics with its PSFs)


DEFAULTS = FieldOpticsDefaults()

# what every zone must share for their retinal images to be mixed cone by cone
_SHARED = ("pixel_size_deg", "padding", "off_axis_falloff", "image_center_deg", "allow_negative_radiance", "image_size")


class FieldOptics(nn.Module):
    """K shift-invariant zone optics and their merging weights (module docstring).

    Args:
        zone_optics: one :class:`~retinatorch.optics.WavefrontOptics` per zone (a single eye each), sharing
            wavelengths, pixel size, padding, the off-axis falloff setting and the image centre.
        zone_centers_deg: ``(K, 2)`` the zone centres (x, y), degrees.
        zone_spacing_deg: the zones' spacing s (the weights' scale), degrees; None only for one zone.
        weighting: ``"raised cosine"`` or ``"Gaussian"`` (ISETBio's names).
        params: a :class:`FieldOpticsDefaults`.
        left_out_centers_deg: ``(J, 2)`` the centres of the grid's zones that were not built because they reached
            none of the receptors the optics were built for (the subject constructors' ``receptor_positions_deg``),
            or None (none). Kept (a non-persistent buffer, :attr:`left_out_centers_deg`) so that
            :meth:`merging_weights` refuses positions that one of them would reach, rather than mixing them
            without it.

    Shape:
        ``forward``: ``(B, L, H, W)`` photons/(s·sr·m²·nm) -> ``(B, K, L, H, W)`` photons/(s·m²·nm).

    Raises:
        TypeError: a zone that is not a WavefrontOptics.
        ValueError: no zones, a count that differs from the centres', zones that differ in what they must share, a
            batched-eye zone, a spacing that is not > 0 (or None with several zones), a bad weighting.
    """

    def __init__(
        self,
        zone_optics,
        zone_centers_deg,
        *,
        zone_spacing_deg: float | None = None,
        weighting: str | None = None,
        params: FieldOpticsDefaults | None = None,
        left_out_centers_deg=None,
    ):
        super().__init__()
        params, v = _checks.resolve_defaults(params, FieldOpticsDefaults, weighting=weighting)
        (weighting,) = v.values()
        self.params = params
        zones = list(zone_optics) if isinstance(zone_optics, (list, tuple, nn.ModuleList)) else None
        if zones is None:
            raise TypeError(f"zone_optics must be a list of WavefrontOptics, got {type(zone_optics).__name__}")
        if not zones:
            raise ValueError("zone_optics must hold at least one zone")
        for k, o in enumerate(zones):
            if not isinstance(o, WavefrontOptics):
                raise TypeError(f"zone_optics[{k}] must be a WavefrontOptics, got {type(o).__name__}")
            if o.batched_eyes:
                raise ValueError(f"zone_optics[{k}] holds a batch of eyes; each zone is one eye")
            if not torch.equal(o.wavelengths_nm.cpu(), zones[0].wavelengths_nm.cpu()):
                raise ValueError(f"zone_optics[{k}] has other wavelengths than zone 0")
            for name in _SHARED:
                if getattr(o, name) != getattr(zones[0], name):
                    raise ValueError(
                        f"zone_optics[{k}].{name} is {getattr(o, name)!r}, zone 0's is {getattr(zones[0], name)!r}: "
                        "the zones must share it"
                    )
        centers = _checks.as_tensor(zone_centers_deg, "zone_centers_deg", dtype=torch.float64)
        if centers.ndim != 2 or centers.shape[1] != 2 or centers.shape[0] != len(zones):
            raise ValueError(
                f"zone_centers_deg must have shape ({len(zones)}, 2) (one centre per zone), got {tuple(centers.shape)}"
            )
        _checks.check_finite(centers, "zone_centers_deg")
        if zone_spacing_deg is None:
            if len(zones) > 1:
                raise ValueError("zone_spacing_deg is required with more than one zone (it scales the weights)")
            self.zone_spacing_deg = None
        else:
            self.zone_spacing_deg = _checks.check_positive_scalar(zone_spacing_deg, "zone_spacing_deg")
            if self.zone_spacing_deg <= ZONE.min_distance_deg:
                raise ValueError(
                    f"zone_spacing_deg must exceed the weights' distance floor of {ZONE.min_distance_deg} deg, got "
                    f"{zone_spacing_deg}"
                )
        self.weighting = _checks.check_choice(weighting, "weighting", WEIGHTINGS)
        self.zones = nn.ModuleList(zones)
        self.register_buffer("zone_centers_deg", centers.clone())
        left = torch.zeros(0, 2, dtype=torch.float64) if left_out_centers_deg is None else left_out_centers_deg
        left = _checks.as_tensor(left, "left_out_centers_deg", dtype=torch.float64)
        if left.ndim != 2 or left.shape[1] != 2:
            raise ValueError(f"left_out_centers_deg must have shape (J, 2), got {tuple(left.shape)}")
        _checks.check_finite(left, "left_out_centers_deg")
        if left.shape[0] and self.zone_spacing_deg is None:
            raise ValueError("left_out_centers_deg needs zone_spacing_deg (the zones' reach)")
        #: ``(J, 2)`` the grid's zones not built (they reached none of the receptors the optics were built for)
        self.register_buffer("left_out_centers_deg", left.clone(), persistent=False)

    # ------------------------------------------------------------------ the zones
    @property
    def n_zones(self) -> int:
        """K."""
        return len(self.zones)

    def zone_optics(self, k: int) -> WavefrontOptics:
        """Zone ``k``'s shift-invariant optics (for the whole image), 0 <= k < K, sorted as the centres."""
        if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k < self.n_zones:
            raise ValueError(f"k must be a zone index in 0..{self.n_zones - 1}, got {k!r}")
        return self.zones[k]

    @property
    def wavelengths_nm(self) -> torch.Tensor:
        """``(L,)`` the zones' wavelengths, nm."""
        return self.zones[0].wavelengths_nm

    @property
    def pixel_size_deg(self) -> float:
        return self.zones[0].pixel_size_deg

    @property
    def image_center_deg(self) -> tuple:
        """``(x, y)`` the image centre's field position, degrees (where the zones' falloff is evaluated)."""
        return self.zones[0].image_center_deg

    @property
    def off_axis_falloff(self) -> bool:
        return self.zones[0].off_axis_falloff

    @property
    def allow_negative_radiance(self) -> bool:
        return self.zones[0].allow_negative_radiance

    @property
    def padding(self) -> str:
        return self.zones[0].padding

    @property
    def image_size(self):
        """``(H, W)`` the zones were built for, or None."""
        return self.zones[0].image_size

    @property
    def batched_eyes(self) -> bool:
        """False: each zone is one eye (a batch of eyes is refused at construction)."""
        return False

    def merging_weights(self, positions_deg) -> torch.Tensor:
        """``(K, N)`` each receptor's weight on each zone, columns summing to 1
        (:func:`~retinatorch.optics.zones.merging_weights`; one zone: all ones, unless it is what is left of a
        pruned grid, whose weights then say which receptors it reaches).

        Args:
            positions_deg: ``(N, 2)`` receptor positions (x, y), degrees.

        Raises:
            ValueError: a receptor that no zone reaches (say where), a bad shape, a receptor that a zone left out at
                construction would reach (:attr:`left_out_centers_deg`: the optics were built for other positions).
        """
        p = _checks.check_tensor(positions_deg, "positions_deg")
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"positions_deg must have shape (N, 2), got {tuple(p.shape)}")
        left = self.left_out_centers_deg
        if left.shape[0] and p.shape[0]:
            near = zones_reaching(left, p, self.zone_spacing_deg, weighting=self.weighting)  # (N,)
            if bool(near.any()):
                i = int(torch.nonzero(near)[0])
                raise ValueError(
                    f"{int(near.sum())} of {p.shape[0]} positions lie within reach of the {left.shape[0]} zones left "
                    f"out when these optics were built for other receptors (none of which they reached), e.g. the one "
                    f"at ({float(p[i, 0]):.4g}, {float(p[i, 1]):.4g}) deg: build the optics for these positions "
                    "(receptor_positions_deg, or FrontEnd.human on this mosaic) or without pruning "
                    "(receptor_positions_deg=None, prune_zones=False)"
                )
        if self.n_zones == 1 and not left.shape[0]:
            dtype = p.dtype if p.is_floating_point() else torch.float64
            return torch.ones(1, p.shape[0], dtype=dtype, device=p.device)
        return merging_weights(p, self.zone_centers_deg, self.zone_spacing_deg, weighting=self.weighting)

    def forward(self, radiance: torch.Tensor) -> torch.Tensor:
        """The K retinal images ``(B, K, L, H, W)`` of ``radiance`` ``(B, L, H, W)`` (ISETBio's K ``oiCompute``)."""
        return torch.stack([zone(radiance) for zone in self.zones], dim=1)

    # ------------------------------------------------------------------ subject constructors
    @classmethod
    def _from_subject(
        cls,
        make,
        *,
        image_size,
        pixel_size_deg,
        image_center_deg,
        zone_spacing_deg,
        zone_region_deg,
        weighting,
        params,
        receptor_positions_deg,
    ):
        h, w = _checks.check_size2(image_size, "image_size")
        pix = _checks.check_positive_scalar(pixel_size_deg, "pixel_size_deg")
        center = _checks.check_point2(image_center_deg, "image_center_deg")
        left = None
        if zone_spacing_deg is None:
            centers = torch.tensor([center], dtype=torch.float64)
        else:
            region = (w * pix, h * pix) if zone_region_deg is None else zone_region_deg
            centers = zone_grid_deg(zone_spacing_deg, region, center, max_zones=(params or DEFAULTS).max_zones)
            if receptor_positions_deg is not None:  # before any optics: the zones over no receptor are not built
                weighting = (params or DEFAULTS).weighting if weighting is None else weighting
                centers, left = cls._zones_over(
                    centers, receptor_positions_deg, zone_spacing_deg, weighting, region, center
                )
        with shared_pupil_grids():  # the zones differ only in their coefficients: one pupil grid for all
            zones = [make(tuple(float(v) for v in c)) for c in centers]
        return cls(
            zones,
            centers,
            zone_spacing_deg=zone_spacing_deg,
            weighting=weighting,
            params=params,
            left_out_centers_deg=left,
        )

    @staticmethod
    def _zones_over(centers, positions_deg, spacing, weighting, region, center) -> tuple:
        """The grid's ``centers`` that reach one of the receptors (:func:`zones_reaching`), in the grid's order, and
        those left out.

        Raises:
            ValueError: no zone reaches any receptor, or a receptor that no zone reaches (said before any PSF).
        """
        p = _checks.as_tensor(positions_deg, "receptor_positions_deg", dtype=torch.float64)
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"receptor_positions_deg must have shape (N, 2), got {tuple(p.shape)}")
        if p.shape[0] == 0:
            raise ValueError("receptor_positions_deg holds no receptor: there is nothing for the zones to reach")
        keep = zones_reaching(p, centers, spacing, weighting=weighting)
        if not bool(keep.any()):
            (x0, y0), (x1, y1) = p.min(0).values.tolist(), p.max(0).values.tolist()
            rw, rh = _checks.check_point2(region, "zone_region_deg")
            raise ValueError(
                f"no zone of the {len(centers)}-zone grid (spacing {spacing:g} deg over a {rw:g} x {rh:g} deg "
                f"zone_region_deg centred at ({center[0]:g}, {center[1]:g}) deg) reaches any of the "
                f"{p.shape[0]} receptors (x {x0:.4g}..{x1:.4g}, y {y0:.4g}..{y1:.4g} deg, each zone reaching "
                f"{zone_reach_deg(spacing, weighting=weighting):.4g} deg): let zone_region_deg cover the mosaic"
            )
        kept = centers[keep]
        # a receptor that no kept zone may reach: merging_weights says how many and where, as it would over the
        # whole grid (the left-out zones reach none)
        if not bool(zones_reaching(kept, p, spacing, weighting=weighting).all()):
            merging_weights(p, kept, spacing, weighting=weighting)
        return kept, centers[~keep]

    @classmethod
    def from_polans(
        cls,
        subject: int | None = None,
        *,
        eye: str = "right",
        subject_rank: int | None = None,
        wavelengths_nm,
        pixel_size_deg: float,
        image_size,
        image_center_deg,
        pupil_diameter_mm: float | None = None,
        zone_spacing_deg: float | None,
        zone_region_deg=None,
        weighting: str | None = None,
        params: FieldOpticsDefaults | None = None,
        receptor_positions_deg=None,
        **kwargs,
    ) -> FieldOptics:
        """A Polans et al. (2015) right eye, measured at each zone centre
        (:meth:`WavefrontOptics.polans_zernike <retinatorch.optics.WavefrontOptics.polans_zernike>`).

        Args:
            subject: published subject number 1..10, or ``subject_rank`` (ISETBio's foveal ranking, 1 = best).
            eye: ``"right"`` (Polans et al. measured right eyes only).
            wavelengths_nm, pixel_size_deg: the image's grid.
            image_size: ``(H, W)`` of the image the zones blur.
            image_center_deg: ``(x, y)`` field position of the image centre, degrees.
            pupil_diameter_mm: calculation pupil (default :attr:`FieldOpticsDefaults.pupil_diameter_mm`).
            zone_spacing_deg: the zone grid's spacing, degrees; None: one zone at the image centre.
            zone_region_deg: ``(width, height)`` the zones cover, degrees, centred on the image (default: the image).
            weighting: the merging weights' profile.
            receptor_positions_deg: ``(N, 2)`` the positions (x, y, degrees) of the cones the zones serve, or None.
                Given, only the zones of the grid that reach one of them are built
                (:func:`~retinatorch.optics.zones.zones_reaching`; each left out weighs exactly zero on all of
                them), in the grid's order; their PSFs are the only ones computed, and the others' centres are kept
                in :attr:`left_out_centers_deg`. None builds the whole grid.
            **kwargs: go to each zone's :class:`~retinatorch.optics.WavefrontOptics`.

        Raises:
            ValueError: a zone centre outside the data (the message gives the range), a left eye, a bad subject; with
                ``receptor_positions_deg``: no zone over the receptors, or a receptor that no zone reaches.
        """
        params = params or DEFAULTS
        pupil = params.pupil_diameter_mm if pupil_diameter_mm is None else pupil_diameter_mm

        def make(c):
            return WavefrontOptics.from_polans(
                subject,
                c,
                eye=eye,
                subject_rank=subject_rank,
                wavelengths_nm=wavelengths_nm,
                pixel_size_deg=pixel_size_deg,
                pupil_diameter_mm=pupil,
                image_size=image_size,
                image_center_deg=image_center_deg,
                **kwargs,
            )

        return cls._from_subject(
            make,
            image_size=image_size,
            pixel_size_deg=pixel_size_deg,
            image_center_deg=image_center_deg,
            zone_spacing_deg=zone_spacing_deg,
            zone_region_deg=zone_region_deg,
            weighting=weighting,
            params=params,
            receptor_positions_deg=receptor_positions_deg,
        )

    @classmethod
    def from_jaeken_artal(
        cls,
        subject: int | None = None,
        eye: str = "right",
        *,
        subject_rank: int | None = None,
        wavelengths_nm,
        pixel_size_deg: float,
        image_size,
        image_center_deg,
        pupil_diameter_mm: float | None = None,
        zone_spacing_deg: float | None,
        zone_region_deg=None,
        weighting: str | None = None,
        params: FieldOpticsDefaults | None = None,
        receptor_positions_deg=None,
        **kwargs,
    ) -> FieldOptics:
        """A Jaeken & Artal (2012) eye, measured at each zone centre's horizontal position
        (:meth:`WavefrontOptics.jaeken_artal_zernike <retinatorch.optics.WavefrontOptics.jaeken_artal_zernike>`).

        The data hold the horizontal meridian only: a zone off it takes the data at its horizontal position (y = 0),
        as ISETBio's ``oiEnsembleGenerate`` does, with a warning that says how far off the meridian the zones lie.
        The other arguments are as :meth:`from_polans` (``receptor_positions_deg`` included: the off-meridian
        warning counts the zones built); ``eye`` is ``"right"`` or ``"left"``.
        """
        params = params or DEFAULTS
        pupil = params.pupil_diameter_mm if pupil_diameter_mm is None else pupil_diameter_mm
        off = []

        def make(c):
            if abs(c[1]) > 1e-9:
                off.append(c[1])
            return WavefrontOptics.from_jaeken_artal(
                subject,
                eye,
                (c[0], 0.0),
                subject_rank=subject_rank,
                wavelengths_nm=wavelengths_nm,
                pixel_size_deg=pixel_size_deg,
                pupil_diameter_mm=pupil,
                image_size=image_size,
                image_center_deg=image_center_deg,
                **kwargs,
            )

        out = cls._from_subject(
            make,
            image_size=image_size,
            pixel_size_deg=pixel_size_deg,
            image_center_deg=image_center_deg,
            zone_spacing_deg=zone_spacing_deg,
            zone_region_deg=zone_region_deg,
            weighting=weighting,
            params=params,
            receptor_positions_deg=receptor_positions_deg,
        )
        if off:
            warnings.warn(
                f"{len(off)} of {out.n_zones} zones lie off the horizontal meridian (|y| up to "
                f"{max(abs(y) for y in off):.3g} deg), where Jaeken & Artal (2012) did not measure: they use the data "
                "at their horizontal position (y = 0), as ISETBio does",
                UserWarning,
                stacklevel=2,
            )
        return out

    def extra_repr(self) -> str:
        s = "None" if self.zone_spacing_deg is None else f"{self.zone_spacing_deg:g} deg"
        left = f", left out={self.left_out_centers_deg.shape[0]}" if self.left_out_centers_deg.shape[0] else ""
        return f"K={self.n_zones}, spacing={s}, weighting={self.weighting!r}{left}"
