r"""Rod mosaics: rods placed in the gaps between the cones of a :class:`~retinatorch.mosaic.ConeMosaic`.

Density: Curcio et al. (1990), rods/mm² along the four principal retinal meridians
(:func:`retinatorch.datasets.rods.rod_density_table`), interpolated linearly in eccentricity (mm, Watson 2014
conversion of degrees) along each meridian and linearly in retinal angle between the two neighbouring
meridians, exactly as the cone density (:mod:`retinatorch.mosaic.density`, same eye and angle conventions).
Within the rod-free zone, :math:`r_\mathrm{mm} < 0.175` (0.35 mm across, Curcio et al. 1990), the density is 0.
Per deg² of visual field it is multiplied by the Watson map's area magnification, as for the cones.

Rod size: each rod's aperture is its inner-segment diameter at its eccentricity,
:math:`d_r(e) = 1.0 + 1.2\,(r_\mathrm{mm}(e) - 0.175)/(r_\mathrm{mm}(15°) - 0.175)` µm, clipped to [1.0, 2.2]
(:func:`rod_inner_segment_diameter_um`): 1.0 µm at the edge of the rod-free zone (Polyak 1941, as summarised on
Stockman & Sharpe's CVRL photoreceptor-dimension page: rod inner segments about 1 µm across near the fovea, widening
slowly to about 2.5 µm in the far periphery) and 2.2 µm from 15° on (ISETBio ``s_humanRodAbsorptions``:
2.22 µm, "15 deg ecc., Curcio 1993"; Rodieck 1998 quotes 2.32-2.56 µm from Curcio et al. 1993). The two anchors are
cited; the line between them (linear in retinal mm) is this module's assumption. Values: 1.03 µm at 1°, 1.11 at 2°,
1.19 at 3°, 1.36 at 5°, 1.53 at 7°, 1.78 at 10°, 2.2 from 15°. A constant ``aperture_diameter_um`` (e.g. ISETBio's
2.2) is accepted; near the fovea it cannot reach the table (below).

No rod overlaps a cone. A cone's disc is its rod-intrusion-adjusted aperture (ISETBio ``cMosaic`` with
``rodIntrusionAdjustedConeAperture``): :math:`d_c = a_c\,\kappa(e_c)`, with :math:`a_c` the cone mosaic's
aperture (0.79 × spacing, ISETBio's ratio for cones without rods between them) and
:math:`\kappa = d_\mathrm{IS}/s_\mathrm{Curcio}` the ratio of the cone inner-segment diameter to the cone
spacing Curcio et al. (1990) measured (inner segments 5.9, 6.5, 7.0, 7.5, 8.0 µm and 29, 18.5, 8, 6, 4 cones
per 38 × 26 µm² at 0.66, 1.35, 5, 8, 16 mm; κ = 1 at the fovea), linear in mm and held beyond 16 mm. A rod of
aperture :math:`d_r` at :math:`x` overlaps cone :math:`c` when :math:`M(e_c)\,|x - x_c| < (d_c + d_r)/2`
(:math:`M` the Watson radial magnification at the cone, µm/deg): the two inner-segment discs intersect. No rod
generated here overlaps any cone (tested against every cone within reach).

Why the thin parafoveal rods matter: with 2.2 µm rods the free area between these cone discs cannot hold Curcio's
density near the fovea. Measured bound (random sequential packing of rods at least 0.8 d_r apart on a 0.1 µm grid of
the free positions, which reaches 55-70% of the densest packing): 2.7×, 0.54×, 1.03×, 1.24×, 0.99×, 1.02× the
table at 1, 2, 3, 5, 7, 10° (so no packing reaches it at 2°); with 1.0 µm rods 32×, 10×, 7× at 1, 2, 3° and with
1.5 µm rods 2.5×, 2.4× at 7, 10°, room to spare for the rule above.

Algorithm (vectorised, in horizontal strips so the memory stays bounded):

1. a hexagonal lattice over the cone mosaic's region at one spacing: the density the rods need in the space the
   cones leave, :math:`\rho_\mathrm{rod}/f` (:math:`f` the free fraction), at most a lattice of spacing
   ``min_spacing_factor`` × :math:`d_r` (0.8: neighbouring rods' apertures may overlap by up to 20% of their
   diameter, as the Curcio density between the cones' inner segments needs, e.g. a 1.8 µm lattice for 2.2 µm rods
   at 10°); each point jittered (σ = 0.05 spacing);
2. every lattice point within reach of a cone's disc (above, with the rod diameter at that point) is dropped (a
   KD-tree query of the 3 nearest cones);
3. the survivors are thinned to the Curcio density: survivor :math:`k` (row-major order) is kept when the
   golden-ratio sequence :math:`\{k/\varphi + u\}` (:math:`u` drawn from the seed) lies below
   :math:`p_k = \rho_\mathrm{rod}(x_k) / (\rho_\mathrm{lattice} f_t)`, with :math:`f_t` the fraction of the
   lattice that survived step 2 in the point's tile (about 3 cone spacings across). So the expected count in
   every tile is the Curcio density times its area, and any run of survivors keeps its share to within about one
   rod: the count fluctuates less than Poisson (measured over 20 seeds on 0.3°×0.3° patches: s.d. 4.3, 4.7, 3.0
   rods at 3, 5, 10° against Poisson's 19.5, 23.4, 28.9). Where :math:`p_k > 1` the cones leave too little room:
   every survivor is kept and ``extra["density_shortfall"]`` (the expected missing fraction) says by how much,
   with a warning above 2%. With the default rod sizes it is 0 on 0.3-0.8° patches at 1-30° (0.17% over a
   10°×10° patch at 10°); with a constant 2.2 µm it is 10% at 1°, 35% at 2° and 3° (24%, 36%, 36% fewer rods
   than the table are placed).

Cost (measured on this project's loaded 2-core machine, disk cache off; peak from ``tracemalloc``, NumPy
included): a 2°×2° patch at (10°, 0) (2,969 cones, 37,238 rods) 0.3 s and 39 MB; a 10°×10° patch at (10°, 0)
(74,847 cones, 916,395 rods) 3.7 s and 0.23 GB (the cone mosaic itself: 4.4 s). The estimate checked before
allocating (:func:`retinatorch.memory.check_memory`) is :data:`LATTICE_BYTES_PER_POINT` per lattice point of a
strip plus :data:`ROD_BYTES` per surviving point; a request beyond the limit raises
:class:`~retinatorch.memory.MemoryLimitError`, and one beyond ``max_rods`` a ``ValueError``, before anything
large is allocated.

Per rod: ``aperture_diameter_um`` ``(N,)`` (above; :class:`~retinatorch.mosaic.RodSampling` uses each rod's own),
``eccentricity_deg`` from the fovea at (0, 0); positions are visual-field degrees (x right, y up).

References:
    Curcio, Sloan, Kalina & Hendrickson (1990) Human photoreceptor topography. J. Comp. Neurol. 292, 497,
    doi:10.1002/cne.902920402.
    Watson (2014) J. Vis. 14(7):15, doi:10.1167/14.7.15.
    Polyak (1941) The Retina. University of Chicago Press (rod inner-segment diameters; via
    http://cvrl.ucl.ac.uk/database/text/intros/introlength.htm).
    Curcio, Millican, Allen & Kalina (1993) Invest. Ophthalmol. Vis. Sci. 34, 3278 (rod inner segments, via ISETBio
    ``s_humanRodAbsorptions`` and Rodieck 1998, The First Steps in Seeing, p. 545).

Example:
    >>> import retinatorch as rt
    >>> cones = rt.ConeMosaic.generate(size_deg=0.3, center_deg=(10.0, 0.0))
    >>> rods = rt.RodMosaic.generate(cones, seed=0)
    >>> 700 < rods.n_rods < 1100, rods.positions_deg.shape[1]
    (True, 2)
"""

from __future__ import annotations

import math
import numbers
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from .. import _checks, diskcache
from ..datasets.rods import rod_density_table
from ..memory import check_memory
from ..units import area_magnification_mm2_per_deg2, watson_mm
from .density import (
    hex_spacing,
    meridian_interpolation,
    mm_per_deg,
    retinal_eccentricity_mm,
    visual_field_to_retinal_angle,
)
from .lattice import ConeMosaic

__all__ = [
    "RodMosaic",
    "RodMosaicDefaults",
    "rod_density_per_mm2",
    "rod_density_per_deg2",
    "rod_intrusion_factor",
    "cone_disc_diameter_um",
    "rod_inner_segment_diameter_um",
    "ROD_FREE_ZONE_DIAMETER_MM",
]

#: Diameter of the rod-free zone (mm of retina; Curcio et al. 1990, horizontal).
ROD_FREE_ZONE_DIAMETER_MM = 0.35
#: Curcio et al. (1990) cone inner segments between the rods (the table of ISETBio's ``cMosaic`` rod-intrusion
#: adjustment): retinal eccentricity (mm), inner-segment diameter (µm), cones counted per 38 x 26 µm².
CONE_IS_ECCENTRICITY_MM = (0.66, 1.35, 5.0, 8.0, 16.0)
CONE_IS_DIAMETER_UM = (5.9, 6.5, 7.0, 7.5, 8.0)
CONE_IS_COUNT_PER_988_UM2 = (29.0, 18.5, 8.0, 6.0, 4.0)
#: Rod inner-segment diameter anchors (retinal mm, µm): 1.0 µm at the edge of the rod-free zone (Polyak 1941: "from
#: 1 µm in the fovea", as summarised by Stockman & Sharpe's CVRL photoreceptor pages) and 2.2 µm at 15 deg
#: (ISETBio ``s_humanRodAbsorptions``: 2.22 µm, "15 deg ecc., Curcio 1993"; 2.2 as issue #17), linear in retinal mm
#: between them and held outside.
ROD_IS_ECCENTRICITY_MM = (ROD_FREE_ZONE_DIAMETER_MM / 2, watson_mm(15.0))
ROD_IS_DIAMETER_UM = (1.0, 2.2)
#: Peak memory per lattice point of a strip (bytes; upper bound of the measured ~150 B) and per surviving point.
LATTICE_BYTES_PER_POINT = 300
ROD_BYTES = 120
#: Lattice points per strip (bounds the transient memory).
STRIP_POINTS = 1_000_000
#: The version of the generation algorithm, part of the on-disk cache key (:mod:`retinatorch.diskcache`): bump it,
#: and the release version with it, when a seed's rod mosaic changes.
ROD_ALGORITHM_VERSION = 2

_GOLDEN = 0.61803398874989484820  # 1/φ: the golden-ratio (Kronecker) sequence


@dataclass(frozen=True)
class RodMosaicDefaults:
    """Every default of :meth:`RodMosaic.generate`, in one place."""

    seed: int = 0
    aperture_diameter_um: float | None = None  # None: rod_inner_segment_diameter_um(eccentricity)
    min_spacing_factor: float = 0.8
    jitter_fraction: float = 0.05
    tile_cone_spacings: float = 3.0
    max_rods: int = 20_000_000
    shortfall_warning: float = 0.02


DEFAULTS = RodMosaicDefaults()


def _density_mm2_np(ecc_deg, angle_deg, eye):
    out = meridian_interpolation(rod_density_table(), ecc_deg, angle_deg, eye, table_name="Curcio rod table")
    return np.where(retinal_eccentricity_mm(ecc_deg) < ROD_FREE_ZONE_DIAMETER_MM / 2, 0.0, out)


def rod_density_per_mm2(eccentricity_deg, angle_deg=0.0, eye: str = "right") -> torch.Tensor:
    """Rod density (rods/mm²) at retinal eccentricity (deg) and retinal angle (module docstring); 0 in the
    rod-free zone.

    Args:
        eccentricity_deg: eccentricities, degrees (>= 0; up to the table's end, about 60 deg).
        angle_deg: retinal polar angle, degrees (broadcasts), as :func:`~retinatorch.mosaic.cone_density_per_mm2`.
        eye: ``"right"`` or ``"left"``.

    Returns:
        float64 tensor of the broadcast shape.

    Example:
        >>> round(float(rod_density_per_mm2(0.1)), 1), float(rod_density_per_mm2(10.0)) > 1e5
        (0.0, True)
    """
    _checks.check_choice(eye, "eye", ("right", "left"))
    e = _checks.as_tensor(eccentricity_deg, "eccentricity_deg", dtype=torch.float64)
    a = _checks.as_tensor(angle_deg, "angle_deg", dtype=torch.float64)
    _checks.check_finite(e, "eccentricity_deg")
    _checks.check_finite(a, "angle_deg")
    if bool((e < 0).any()):
        raise ValueError(f"eccentricity_deg must be >= 0, got minimum {float(e.min())}")
    e, a = torch.broadcast_tensors(e, a)
    return torch.as_tensor(_density_mm2_np(e.numpy(), a.numpy(), eye))


def rod_density_per_deg2(x_deg, y_deg, eye: str = "right") -> np.ndarray:
    """Rod density per deg² of visual angle at visual-field positions (numpy, float64): the Curcio density times
    the Watson map's area magnification (radial × tangential), as :func:`~retinatorch.mosaic.cone_density_per_deg2`."""
    x = np.asarray(x_deg, dtype=np.float64)
    y = np.asarray(y_deg, dtype=np.float64)
    ecc = np.hypot(x, y)
    dens = _density_mm2_np(ecc, visual_field_to_retinal_angle(x, y), eye)
    return dens * area_magnification_mm2_per_deg2(ecc)


def rod_intrusion_factor(eccentricity_deg) -> np.ndarray:
    """κ(e): Curcio's cone inner-segment diameter / cone spacing at eccentricities (deg), 1 at the fovea, linear in
    retinal mm, held beyond 16 mm (module docstring). Numpy, float64."""
    spacing = hex_spacing(np.asarray(CONE_IS_COUNT_PER_988_UM2) / (38.0 * 26.0))
    ratio = np.concatenate([[1.0], np.asarray(CONE_IS_DIAMETER_UM) / spacing])
    return np.interp(retinal_eccentricity_mm(eccentricity_deg), (0.0, *CONE_IS_ECCENTRICITY_MM), ratio)


def rod_inner_segment_diameter_um(eccentricity_deg) -> np.ndarray:
    """The rods' inner-segment (aperture) diameter at eccentricities (deg), µm: 1.0 µm at the edge of the rod-free
    zone rising linearly in retinal mm to 2.2 µm at 15 deg, held beyond (module docstring). Numpy, float64.

    Example:
        >>> [round(float(v), 2) for v in rod_inner_segment_diameter_um([1.0, 10.0, 15.0, 40.0])]
        [1.03, 1.78, 2.2, 2.2]
    """
    return np.interp(retinal_eccentricity_mm(eccentricity_deg), ROD_IS_ECCENTRICITY_MM, ROD_IS_DIAMETER_UM)


def cone_disc_diameter_um(cone_mosaic: ConeMosaic) -> np.ndarray:
    """Each cone's disc that rods keep out of: its aperture × κ(e), µm (module docstring)."""
    ecc = cone_mosaic.eccentricity_deg.detach().cpu().numpy()
    return cone_mosaic.aperture_diameter_um.detach().cpu().numpy() * rod_intrusion_factor(ecc)


def _check_count(value, name: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer >= 0, got {value!r} ({type(value).__name__})")
    if value < 0:
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    return int(value)


def _fraction(value, name: str, lo: float, hi: float) -> float:
    v = _checks.check_positive_scalar(value, name) if lo >= 0 else float(value)
    if not (lo < v <= hi):
        raise ValueError(f"{name} must lie in ({lo}, {hi}], got {value!r}")
    return v


@dataclass(frozen=True, eq=False)
class RodMosaic:
    """A rod mosaic: per-rod float64 tensors plus how it was made (module docstring).

    Attributes:
        positions_deg: ``(N, 2)`` visual-field positions (x right, y up), degrees.
        aperture_diameter_um: ``(N,)`` inner-segment aperture diameter, µm.
        eccentricity_deg: ``(N,)`` distance from the fovea, degrees.
        size_deg, center_deg, eye: the region (that of the cone mosaic it was generated among).
        seed: the seed.
        extra: ``{"density_shortfall": ..., "lattice_spacing_deg": ...}`` (JSON-able numbers).
    """

    positions_deg: torch.Tensor
    aperture_diameter_um: torch.Tensor
    eccentricity_deg: torch.Tensor
    size_deg: tuple = (1.0, 1.0)
    center_deg: tuple = (0.0, 0.0)
    eye: str = "right"
    seed: int = 0
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        n = self.positions_deg.shape[0]
        if self.positions_deg.ndim != 2 or self.positions_deg.shape != (n, 2):
            raise ValueError(f"positions_deg must have shape (N, 2), got {tuple(self.positions_deg.shape)}")
        for name in ("aperture_diameter_um", "eccentricity_deg"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"{name} must have shape ({n},), got {tuple(getattr(self, name).shape)}")
        for name in ("positions_deg", "aperture_diameter_um", "eccentricity_deg"):
            t = getattr(self, name)
            if n and not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} must be finite, got {int((~torch.isfinite(t)).sum())} non-finite values")
        if n and float(self.aperture_diameter_um.min()) <= 0:
            raise ValueError(f"aperture_diameter_um must be > 0, got minimum {float(self.aperture_diameter_um.min())}")

    def __len__(self):
        return self.positions_deg.shape[0]

    @property
    def n_rods(self) -> int:
        return len(self)

    def microns_per_degree(self) -> torch.Tensor:
        """Local radial magnification at each rod, µm per degree (Watson 2014)."""
        return torch.as_tensor(mm_per_deg(self.eccentricity_deg.numpy()) * 1e3)

    # ------------------------------------------------------------------ generation
    @classmethod
    def generate(
        cls,
        cone_mosaic: ConeMosaic,
        *,
        seed: int = DEFAULTS.seed,
        aperture_diameter_um: float | None = DEFAULTS.aperture_diameter_um,
        min_spacing_factor: float = DEFAULTS.min_spacing_factor,
        max_rods: int = DEFAULTS.max_rods,
    ) -> RodMosaic:
        """Rods among the cones of ``cone_mosaic``, over its region (module docstring). Deterministic for a seed.

        Args:
            cone_mosaic: the :class:`ConeMosaic` whose gaps the rods fill.
            seed: random seed, an integer >= 0.
            aperture_diameter_um: ``None`` (default): each rod's inner-segment diameter at its eccentricity,
                :func:`rod_inner_segment_diameter_um` (1.0 µm at the rod-free zone's edge to 2.2 µm from 15 deg on);
                a number: one diameter for every rod, µm (> 0; e.g. 2.2 as ISETBio's ``s_humanRodAbsorptions``,
                which near the fovea leaves too little room for Curcio's density: a warning says how much is
                missing).
            min_spacing_factor: the smallest lattice spacing as a fraction of the rod aperture, in (0, 1].
            max_rods: refuse larger mosaics (a guard on the expected count).

        Returns:
            a :class:`RodMosaic`.

        Raises:
            TypeError: ``cone_mosaic`` not a ConeMosaic; a non-integer seed or ``max_rods``.
            ValueError: bad arguments; a region reaching past the Curcio table (about 60 deg); more than
                ``max_rods`` rods expected.
            MemoryLimitError: the estimated peak memory exceeds the limit (:mod:`retinatorch.memory`).
        """
        if not isinstance(cone_mosaic, ConeMosaic):
            raise TypeError(f"cone_mosaic must be a ConeMosaic, got {type(cone_mosaic).__name__}")
        seed = _check_count(seed, "seed")
        max_rods = _check_count(max_rods, "max_rods")
        d_rod = (
            None
            if aperture_diameter_um is None
            else _checks.check_positive_scalar(aperture_diameter_um, "aperture_diameter_um")
        )
        min_spacing_factor = _fraction(min_spacing_factor, "min_spacing_factor", 0.0, 1.0)
        w, h = (float(v) for v in cone_mosaic.size_deg)
        cx, cy = (float(v) for v in cone_mosaic.center_deg)
        eye = cone_mosaic.eye
        inputs = dict(
            algorithm=ROD_ALGORITHM_VERSION,
            cone_positions_deg=cone_mosaic.positions_deg,
            cone_aperture_diameter_um=cone_mosaic.aperture_diameter_um,
            cone_spacing_um=cone_mosaic.spacing_um,
            size_deg=(w, h),
            center_deg=(cx, cy),
            eye=eye,
            seed=seed,
            aperture_diameter_um="eccentricity" if d_rod is None else d_rod,
            min_spacing_factor=min_spacing_factor,
            max_rods=max_rods,
        )

        def build():
            return _generate(cone_mosaic, (w, h), (cx, cy), eye, seed, d_rod, min_spacing_factor, max_rods)

        v = diskcache.cached("rods", inputs, build)
        shortfall = float(v["shortfall"])
        if shortfall > DEFAULTS.shortfall_warning:
            warnings.warn(
                f"RodMosaic.generate: the cones leave too little room for Curcio's rod density in parts of this "
                f"region (near the fovea their apertures leave gaps narrower than a {d_rod:g} µm rod; the default "
                f"aperture_diameter_um=None uses the thinner parafoveal rods): the mosaic "
                f"holds about {shortfall:.1%} fewer rods than the table (extra['density_shortfall'])",
                UserWarning,
                stacklevel=2,
            )
        ecc = torch.linalg.vector_norm(v["positions_deg"], dim=-1)
        return cls(
            positions_deg=v["positions_deg"],
            aperture_diameter_um=torch.as_tensor(_rod_diameter_um(ecc.numpy(), d_rod), dtype=torch.float64),
            eccentricity_deg=ecc,
            size_deg=(w, h),
            center_deg=(cx, cy),
            eye=eye,
            seed=seed,
            extra={"density_shortfall": shortfall, "lattice_spacing_deg": float(v["spacing"])},
        )

    # ------------------------------------------------------------------ views
    def plot(self, ax=None, *, color=(0.55, 0.55, 0.6), values=None, cmap="viridis", vmin=None, vmax=None):
        """Draw each rod as a disc of its aperture (degrees, so it keeps its size when zoomed); returns the axes.

        ``values`` ``(N,)`` colours the rods (``ax.collections[-1]`` is then colour-mapped, for a colour bar).
        """
        import matplotlib.pyplot as plt
        from matplotlib.collections import EllipseCollection

        ax = ax or plt.gca()
        pos = self.positions_deg.detach().cpu().numpy()
        diam = (self.aperture_diameter_um.detach().cpu() / self.microns_per_degree()).numpy()
        discs = EllipseCollection(
            diam, diam, np.zeros_like(diam), units="xy", offsets=pos, offset_transform=ax.transData, edgecolors="none"
        )
        if values is None:
            discs.set_facecolor(color)
        else:
            vals = np.asarray(values.detach().cpu() if isinstance(values, torch.Tensor) else values, dtype=float)
            discs.set_array(vals)
            discs.set_cmap(cmap)
            discs.set_norm(plt.Normalize(vals.min() if vmin is None else vmin, vals.max() if vmax is None else vmax))
        ax.add_collection(discs)
        ax.set_xlim(self.center_deg[0] - self.size_deg[0] / 2, self.center_deg[0] + self.size_deg[0] / 2)
        ax.set_ylim(self.center_deg[1] - self.size_deg[1] / 2, self.center_deg[1] + self.size_deg[1] / 2)
        ax.set_aspect("equal")
        ax.set_xlabel("x (deg)")
        ax.set_ylabel("y (deg)")
        return ax


def _rod_diameter_um(ecc_deg, d_rod) -> np.ndarray:
    """Per-point rod aperture, µm: the eccentricity rule where ``d_rod`` is None, else the constant."""
    ecc = np.asarray(ecc_deg, dtype=np.float64)
    return rod_inner_segment_diameter_um(ecc) if d_rod is None else np.full(ecc.shape, float(d_rod))


def _generate(cones: ConeMosaic, size, center, eye, seed, d_rod, min_spacing_factor, max_rods) -> dict:
    from scipy.spatial import cKDTree

    (w, h), (cx, cy) = size, center
    x0, x1, y0, y1 = cx - w / 2, cx + w / 2, cy - h / 2, cy + h / 2
    rng = np.random.default_rng(seed)
    cpos = cones.positions_deg.detach().cpu().numpy()
    cecc = np.hypot(cpos[:, 0], cpos[:, 1])
    c_um_per_deg = mm_per_deg(cecc) * 1e3
    disc_um = cone_disc_diameter_um(cones)
    # the largest rod diameter in the region bounds the KD-tree search radius; each pair is then checked exactly
    corners = np.hypot(np.array([x0, x1, x0, x1]), np.array([y0, y0, y1, y1]))  # d_r grows with eccentricity
    d_rod_max = float(_rod_diameter_um(corners, d_rod).max())
    exclusion = (0.5 * (disc_um + _rod_diameter_um(cecc, d_rod))) / c_um_per_deg  # deg, per cone (probe)
    search = (0.5 * (disc_um + d_rod_max)) / c_um_per_deg
    # a coarse probe of the region: the rod density, the cones' excluded fraction and the rods' size per cell
    nx = ny = 24
    ex = np.linspace(x0, x1, nx + 1)
    ey = np.linspace(y0, y1, ny + 1)
    gx, gy = np.meshgrid(0.5 * (ex[1:] + ex[:-1]), 0.5 * (ey[1:] + ey[:-1]))
    rho = rod_density_per_deg2(gx.ravel(), gy.ravel(), eye)
    expected = float(rho.mean()) * w * h
    if expected > max_rods:
        raise ValueError(f"the rod mosaic would hold about {expected:.3g} rods > max_rods={max_rods}")
    cell_area = (w / nx) * (h / ny)
    if cpos.shape[0]:
        ix = np.clip(((cpos[:, 0] - x0) / (w / nx)).astype(int), 0, nx - 1)
        iy = np.clip(((cpos[:, 1] - y0) / (h / ny)).astype(int), 0, ny - 1)
        excluded = np.bincount(iy * nx + ix, weights=math.pi * exclusion**2, minlength=nx * ny) / cell_area
    else:
        excluded = np.zeros(nx * ny)
    free = np.clip(1.0 - excluded, 0.05, 1.0)
    r_um_per_deg = mm_per_deg(np.hypot(gx.ravel(), gy.ravel())) * 1e3
    d_cell = _rod_diameter_um(np.hypot(gx.ravel(), gy.ravel()), d_rod)
    cap = 2.0 / (math.sqrt(3.0) * (min_spacing_factor * d_cell / r_um_per_deg) ** 2)  # densest lattice, per deg²
    want = np.minimum(rho / free, cap)
    rho_lattice = float(want.max()) if want.size and want.max() > 0 else 0.0
    if rho_lattice <= 0 or expected <= 0:
        empty = torch.zeros(0, 2, dtype=torch.float64)
        return {"positions_deg": empty, "shortfall": torch.tensor(0.0), "spacing": torch.tensor(0.0)}
    s = float(hex_spacing(rho_lattice))
    dy = s * math.sqrt(3) / 2
    n_cols = int(math.floor(w / s)) + 2
    n_rows = int(math.floor(h / dy)) + 2
    n_lattice = n_cols * n_rows
    strip_rows = max(1, STRIP_POINTS // n_cols)
    check_memory(
        LATTICE_BYTES_PER_POINT * min(n_lattice, strip_rows * n_cols) + ROD_BYTES * n_lattice,
        f"RodMosaic.generate (a lattice of {n_lattice:.3g} points at {rho_lattice:.3g} per deg², thinned to about "
        f"{expected:.3g} rods among {cpos.shape[0]} cones)",
        "generate a smaller cone mosaic, or split the region into tiles",
    )
    tree = cKDTree(cpos) if cpos.shape[0] else None
    k = min(3, cpos.shape[0])
    r_max = float(search.max()) if search.size else 0.0
    median_spacing_deg = float(np.median(cones.spacing_um.numpy() / c_um_per_deg)) if cpos.shape[0] else 20 * s
    tile = max(DEFAULTS.tile_cone_spacings * median_spacing_deg, 8 * s)
    tnx, tny = max(1, int(math.ceil(w / tile))), max(1, int(math.ceil(h / tile)))
    lattice_count = np.zeros(tnx * tny)
    survivor_count = np.zeros(tnx * tny)
    offset = rng.random()
    kept_pos, kept_tile = [], []
    for r0 in range(0, n_rows, strip_rows):
        rows = np.arange(r0, min(n_rows, r0 + strip_rows))
        rr, cc = np.meshgrid(rows, np.arange(n_cols), indexing="ij")
        px = x0 + cc * s + (rr % 2) * (s / 2)
        py = y0 + rr * dy
        pts = np.stack([px.ravel(), py.ravel()], 1)
        pts += rng.normal(scale=DEFAULTS.jitter_fraction * s, size=pts.shape)
        inside = (pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1)
        pts = pts[inside]
        tid = np.clip(((pts[:, 1] - y0) / tile).astype(int), 0, tny - 1) * tnx + np.clip(
            ((pts[:, 0] - x0) / tile).astype(int), 0, tnx - 1
        )
        lattice_count += np.bincount(tid, minlength=tnx * tny)
        if tree is not None:
            d, idx = tree.query(pts, k=k, distance_upper_bound=r_max)
            d, idx = d.reshape(len(pts), k), idx.reshape(len(pts), k)
            hit = idx < cpos.shape[0]
            j = np.minimum(idx, cpos.shape[0] - 1)
            d_pt = _rod_diameter_um(np.hypot(pts[:, 0], pts[:, 1]), d_rod)[:, None]
            limit = np.where(hit, 0.5 * (disc_um[j] + d_pt) / c_um_per_deg[j], 0.0)
            ok = ~(hit & (d < limit)).any(1)
            pts, tid = pts[ok], tid[ok]
        survivor_count += np.bincount(tid, minlength=tnx * tny)
        kept_pos.append(pts)
        kept_tile.append(tid)
    pts = np.concatenate(kept_pos)
    # thresholds: the golden-ratio sequence over the survivors in row-major order (consecutive survivors are
    # neighbours), so any run of survivors keeps its expected share to within about one rod
    thr = np.mod(np.arange(pts.shape[0]) * _GOLDEN + offset, 1.0)
    tid = np.concatenate(kept_tile)
    f_tile = survivor_count / np.maximum(lattice_count, 1)
    rho_pts = rod_density_per_deg2(pts[:, 0], pts[:, 1], eye)
    p = rho_pts / (rho_lattice * np.maximum(f_tile[tid], 1e-12))
    shortfall = float(np.clip(p - 1, 0, None).sum() / max(p.sum(), 1e-300))
    pts = pts[thr < p]
    order = np.lexsort((pts[:, 0], -np.round(pts[:, 1] / s)))  # row-major, for sparse sampling in memory order
    return {
        "positions_deg": torch.as_tensor(pts[order]),
        "shortfall": torch.tensor(shortfall),
        "spacing": torch.tensor(s),
    }
