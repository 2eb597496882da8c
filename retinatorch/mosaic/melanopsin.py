r"""The :class:`MelanopsinSampling` layer: retinal irradiance -> melanopsin excitations of ipRGCs.

Intrinsically photosensitive retinal ganglion cells (ipRGCs) express melanopsin in their soma and dendrites.
Each cell ``k`` pools the irradiance over its dendritic field, a disc of diameter :math:`d_k` around its
position :math:`x_k`:

.. math::

    n_k = t\; A_k\, f \sum_\lambda \bar E_k(\lambda)\, a(\lambda)\,\Delta\lambda, \qquad
    \bar E_k(\lambda) = \frac{1}{A_k}\int_{|x - x_k| \le d_k/2} E_\lambda(x)\, dx, \qquad
    a(\lambda) = 1 - 10^{-D\, S(\lambda)}, \quad D = -\log_{10}(1 - a_\mathrm{peak})

with :math:`t` the integration time (s), :math:`A_k = \pi (d_k/2)^2` the field area (m²), :math:`f` the
fraction of that area whose melanopsin catches light (``membrane_fraction``: the dendrites are sparse),
:math:`S` the photopigment absorbance spectrum (:func:`melanopsin_absorbance`, peak 1 at λmax) and
:math:`a` the absorptance, :math:`a_\mathrm{peak}` at λmax. Irradiance :math:`E` in photons/(s·m²·nm) at the
retina -> excitations (R*) per integration time.

The light path. The input is the retinal irradiance after :class:`~retinatorch.WavefrontOptics`, which already
applies the lens. The macular pigment is *not* applied (the chapter, section 4.2): the ipRGCs lie in the
ganglion-cell layer, the innermost retina, so light reaches their dendrites before it crosses the layers of
photoreceptor axons (Henle fibres) where the macular pigment lies, and the pigment is confined to the central
few degrees, where melanopsin cells are sparse. The CIE S 026 melanopic action spectrum likewise has a lens and
no macular filter. So two cells with the same field and light give the same count at
any eccentricity (the cone samplers' ``vary_macular`` has no counterpart here).

Photopigment: the Govardovskii et al. (2000) A1 (retinal) template, α and β bands, at λmax 480 nm. Chosen over
the CIE S 026 melanopic spectrum divided by a lens because it is defined at every wavelength of the library's
390–830 nm grids, and because the division goes wrong: the standard's melanopic spectrum (built as Lucas et al.
2014 describe, for a 32-year-old observer) evidently assumes a less dense short-wavelength lens than the Stockman
& Sharpe lens this library's optics apply, so dividing it by this lens gives a pigment absorbance of 0.84 of its
peak at 390 nm (the template: 0.24).
Template × this library's lens (peak-normalised, quanta) matches the standard's melanopic spectrum (quanta,
peak-normalised) to 0.055 at worst (at 453 nm, where the two lenses differ) and to 0.024 from 470 nm;
its peak is at 486 nm against the standard's 488 nm (``tests/mosaic/test_melanopsin.py``).

Placement. Cells are placed as an inhomogeneous Poisson process at the density of Dacey et al. (2005,
Fig. 1g), melanopsin cells per mm² of retina against eccentricity in mm, as digitised by ISETBio
(``ipRGCRFSpacingAlongMeridianInRightEyeVisualField.m``, 16 points from 2 to 17 mm; an independent digitisation
in gkaguirrelab's ``ipRGC.m`` agrees to 0.25 cells/mm², 5 %), converted to visual degrees with the Watson (2014) map
(radial × tangential magnification, as for the cones). The same density is used on every meridian. Uncertain,
and said plainly:

* the figure has no point inside 2 mm (7°); the density is ramped linearly to 0 at the foveal centre (no
  ganglion cells lie over the foveola), an assumption, as in gkaguirrelab's model;
* beyond 17 mm (about 67°) it is held at the last value (4.06 cells/mm²);
* gkaguirrelab's notes take the figure for human retina, ISETBio's do not say; its integral over a disc of the
  human retina's area (about 1,100 mm², radius 18.7 mm) is about 6,600 cells (7,300 out to 20 mm), near the
  7,283 ± 237 melanopsin cells per human retina counted by Hannibal et al. (2017); the densities are uncertain
  to tens of percent between eyes and studies;
* real ipRGC mosaics are more regular than a Poisson process; only the density is modelled.

Dendritic field: 500 µm by default, the middle of the 250–1000 µm range the chapter gives (after Nasir-Ahmad et
al. 2019). The field grows with eccentricity (Dacey et al. 2005), but no table of that growth is at hand, so the
default is one size for all cells; pass ``dendritic_field_diameter_um`` as an ``(N,)`` tensor for per-cell sizes.
Both ``membrane_fraction`` (1e-3) and ``peak_absorptance`` (0.1) are the chapter's Fig. 12 estimates
(``Fig12_melanopsin.m``: "coverage" and "peak"), not measurements.

Computation: the spectral sum first, one plane :math:`\sum_\lambda a(\lambda)\Delta\lambda E_\lambda`, then a
sparse matrix (cells × pixels) whose row ``k`` is the area fraction of each pixel inside the disc (pixel squares,
``subsamples_per_pixel``² points each), normalised to sum to 1, so a uniform field gives the exact mean. Image
geometry as :class:`~retinatorch.ConeMosaicSampling`: pixel (i, j) has its centre at
``image_center_deg + ((j - (W-1)/2)·a, ((H-1)/2 - i)·a)``; every field must lie inside the image.

Noise: ``"poisson"`` draws exact Poisson counts (gradients of the mean, straight-through); ``"gaussian"`` is the
differentiable surrogate :math:`\mu + \sqrt\mu\,\varepsilon`; ``"none"`` returns the mean.

Port notes: ISETBio computes no melanopsin excitations of a cell population (it holds the Dacey et al. density
for its ganglion-cell models); ``Fig12_melanopsin.m`` (isetbio/isetbioencoding) computes one such estimate by
hand, reproduced in ``examples/07_melanopsin.py``.

References:
    Wandell, Brainard & Cottaris (2022) Visual encoding: Principles and software. Prog. Brain Res. 273, 199,
    doi:10.1016/bs.pbr.2022.04.006 (section 4.2, Fig. 12).
    Dacey et al. (2005) Melanopsin-expressing ganglion cells in primate retina signal colour and irradiance and
    project to the LGN. Nature 433, 749, doi:10.1038/nature03387 (density, Fig. 1g).
    Nasir-Ahmad, Lee, Martin & Grünert (2019) Melanopsin-expressing ganglion cells in human retina: morphology,
    distribution, and synaptic connections. J. Comp. Neurol. 527, 312, doi:10.1002/cne.24176.
    Liao et al. (2016) Melanopsin-expressing ganglion cells on macaque and human retinas form two morphologically
    distinct populations. J. Comp. Neurol. 524, 2845, doi:10.1002/cne.23995.
    Hannibal et al. (2017) Melanopsin expressing human retinal ganglion cells: subtypes, distribution, and
    intraretinal connectivity. J. Comp. Neurol. 525, 1934, doi:10.1002/cne.24181.
    Govardovskii, Fyhrquist, Reuter, Kuzmin & Donner (2000) In search of the visual pigment template. Vis.
    Neurosci. 17, 509, doi:10.1017/S0952523800174036.
    CIE S 026/E:2018, doi:10.25039/S026.2018; Lucas et al. (2014) Trends Neurosci. 37, 1,
    doi:10.1016/j.tins.2013.10.004.
    Watson (2014) J. Vis. 14(7):15, doi:10.1167/14.7.15.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from .. import _checks
from .._cache import DerivedCache, DerivedStateMixin
from ..absorption import absorptance
from ..grid import pixel_coordinates
from ..memory import check_memory
from ..spectral import wavelength_weights_nm
from ..units import deg_to_mm
from .density import mm_per_deg
from .rod_sampling import govardovskii_a1_absorbance
from .sampling import NOISE, check_irradiance, photon_noise

__all__ = [
    "MelanopsinSampling",
    "MelanopsinSamplingDefaults",
    "melanopsin_absorbance",
    "melanopsin_cell_density_per_mm2",
    "melanopsin_cell_density_per_deg2",
    "place_melanopsin_cells",
]

#: Dacey et al. (2005) Fig. 1g as digitised by ISETBio: eccentricity (mm) and melanopsin cells per mm², with
#: (0 mm, 0) prepended (module docstring: the ramp inside 2 mm is an assumption).
_DACEY2005_ECC_MM = (
    0.0, 2.041884816754, 3.047120418848, 4.052356020942, 5.026178010471, 6.031413612565, 7.036649214660,
    8.041884816754, 9.078534031414, 10.05235602094, 10.99476439791, 11.96858638743, 13.00523560209,
    14.01047120419, 15.07853403141, 15.98952879581, 16.96335078534,
)  # fmt: skip
_DACEY2005_PER_MM2 = (
    0.0, 21.06205250597, 15.45346062053, 11.99284009547, 8.233890214797, 5.966587112172, 8.412887828162,
    5.787589498807, 6.026252983294, 5.071599045346, 5.906921241050, 5.011933174224, 4.773269689737,
    7.458233890215, 4.713603818616, 6.264916467780, 4.057279236277,
)  # fmt: skip


@dataclass(frozen=True)
class MelanopsinSamplingDefaults:
    """Every default of :class:`MelanopsinSampling` and of the placement functions, in one place (module docstring
    for the sources and their uncertainty)."""

    integration_time_s: float = 0.05  # the chapter's Fig. 12 estimate: 50 ms
    noise: str = "none"
    lambda_max_nm: float = 480.0  # CIE S 026 / Lucas et al. (2014) melanopsin
    peak_absorptance: float = 0.1  # Fig. 12 "peak": 10 %
    membrane_fraction: float = 1e-3  # Fig. 12 "coverage"
    dendritic_field_diameter_um: float = 500.0  # middle of 250-1000 µm (Nasir-Ahmad et al. 2019, via the chapter)
    density_eccentricity_mm: tuple = _DACEY2005_ECC_MM
    density_per_mm2: tuple = _DACEY2005_PER_MM2
    center_deg: tuple = (0.0, 0.0)
    seed: int = 0
    max_cells: int = 1_000_000
    subsamples_per_pixel: int = 4
    allow_negative_irradiance: bool = False


DEFAULTS = MelanopsinSamplingDefaults()
#: Bytes per stored weight of the pooling matrix while it is built (COO indices + values, float64, with slack).
POOLING_BYTES_PER_WEIGHT = 64


# ---------------------------------------------------------------------------------------------- photopigment
def melanopsin_absorbance(wavelengths_nm, lambda_max_nm=DEFAULTS.lambda_max_nm) -> torch.Tensor:
    r"""Melanopsin photopigment absorbance S(λ): the Govardovskii et al. (2000) A1 template (α and β bands,
    :func:`~retinatorch.mosaic.govardovskii_a1_absorbance`) divided by its value at λmax, so S(λmax) = 1.

    Args:
        wavelengths_nm: ``(L,)`` wavelengths, nm (> 0).
        lambda_max_nm: peak wavelength, nm, in [300, 700] (the template's A1 range).

    Returns:
        float64 CPU tensor.

    Shape:
        ``(L,)`` -> ``(L,)``.

    References:
        Govardovskii et al. (2000) Vis. Neurosci. 17, 509, doi:10.1017/S0952523800174036.

    Example:
        >>> [round(v, 4) for v in melanopsin_absorbance(torch.tensor([400.0, 480.0, 600.0])).tolist()]
        [0.2788, 1.0, 0.0029]
    """
    lm = float(lambda_max_nm) if not isinstance(lambda_max_nm, torch.Tensor) else float(lambda_max_nm.detach())
    if not (math.isfinite(lm) and 300.0 <= lm <= 700.0):
        raise ValueError(f"lambda_max_nm must lie in [300, 700] nm (the template's A1 range), got {lambda_max_nm!r}")
    wl = _checks.as_tensor(wavelengths_nm, "wavelengths_nm", dtype=torch.float64)
    _checks.check_ndim(wl, "wavelengths_nm", 1, "(L,)")
    wl = wl.detach().cpu()
    peak = govardovskii_a1_absorbance(torch.tensor([lm], dtype=torch.float64), lm)
    return govardovskii_a1_absorbance(wl, lm) / peak


def _absorptance(absorbance: torch.Tensor, peak_absorptance: torch.Tensor) -> torch.Tensor:
    """``1 - 10^(-D S)`` with the peak optical density D set by the absorptance at λmax."""
    density = -torch.log10(1.0 - peak_absorptance)
    return absorptance(density, absorbance)


# ---------------------------------------------------------------------------------------------- density, placement
def _density_mm2_np(ecc_mm, params) -> np.ndarray:
    knots = np.asarray(params.density_eccentricity_mm, dtype=np.float64)
    values = np.asarray(params.density_per_mm2, dtype=np.float64)
    return np.interp(np.abs(np.asarray(ecc_mm, dtype=np.float64)), knots, values)


def _check_density_params(params) -> None:
    knots = np.asarray(params.density_eccentricity_mm, dtype=np.float64)
    values = np.asarray(params.density_per_mm2, dtype=np.float64)
    if knots.ndim != 1 or knots.shape != values.shape or knots.size < 2:
        raise ValueError(
            "density_eccentricity_mm and density_per_mm2 must be two equally long sequences of >= 2 numbers, got "
            f"lengths {knots.size} and {values.size}"
        )
    if not (np.all(np.isfinite(knots)) and np.all(np.isfinite(values)) and np.all(np.diff(knots) > 0)):
        raise ValueError("density_eccentricity_mm must be finite and strictly increasing, density_per_mm2 finite")
    if knots[0] != 0 or np.any(values < 0):
        raise ValueError("density_eccentricity_mm must start at 0 mm and density_per_mm2 must be >= 0")


def melanopsin_cell_density_per_mm2(eccentricity_mm, params: MelanopsinSamplingDefaults | None = None):
    """Melanopsin-cell density (cells/mm² of retina) at retinal eccentricities (mm): the piecewise-linear
    curve of the module docstring (Dacey et al. 2005, Fig. 1g; 0 at the fovea; constant beyond 17 mm).

    Args:
        eccentricity_mm: eccentricities, mm (any shape; the sign is ignored).
        params: defaults holding the density knots (``density_eccentricity_mm``, ``density_per_mm2``).

    Returns:
        float64 tensor of the input's shape.

    Example:
        >>> [round(v, 2) for v in melanopsin_cell_density_per_mm2([0.0, 1.0, 5.026]).tolist()]
        [0.0, 10.32, 8.23]
    """
    params = DEFAULTS if params is None else params
    _check_density_params(params)
    e = _checks.check_finite(
        _checks.as_tensor(eccentricity_mm, "eccentricity_mm", dtype=torch.float64), "eccentricity_mm"
    )
    return torch.as_tensor(_density_mm2_np(e.detach().cpu().numpy(), params))


def _area_magnification_np(ecc_deg: np.ndarray) -> np.ndarray:
    """mm² of retina per deg² of visual field: radial × tangential magnification of the Watson map."""
    radial = mm_per_deg(ecc_deg)
    ecc_mm = deg_to_mm(torch.as_tensor(ecc_deg)).numpy()
    with np.errstate(invalid="ignore", divide="ignore"):
        tangential = np.where(ecc_deg > 1e-9, ecc_mm / np.maximum(ecc_deg, 1e-12), radial)
    return radial * tangential


def melanopsin_cell_density_per_deg2(x_deg, y_deg, params: MelanopsinSamplingDefaults | None = None):
    """Melanopsin-cell density per deg² of visual field at positions (x right, y up; degrees from the fovea).

    :func:`melanopsin_cell_density_per_mm2` at the Watson (2014) eccentricity in mm, times the local area
    magnification (mm²/deg², radial × tangential), as :func:`~retinatorch.mosaic.cone_density_per_deg2`.

    Args:
        x_deg: horizontal positions, degrees.
        y_deg: vertical positions, degrees (broadcasts with ``x_deg``).
        params: defaults holding the density knots.

    Returns:
        float64 tensor of the broadcast shape.

    Example:
        >>> round(float(melanopsin_cell_density_per_deg2(10.0, 0.0)), 3)
        1.279
    """
    params = DEFAULTS if params is None else params
    _check_density_params(params)
    x = _checks.check_finite(_checks.as_tensor(x_deg, "x_deg", dtype=torch.float64), "x_deg")
    y = _checks.check_finite(_checks.as_tensor(y_deg, "y_deg", dtype=torch.float64), "y_deg")
    x, y = torch.broadcast_tensors(x, y)
    ecc = torch.hypot(x, y).numpy()
    ecc_mm = deg_to_mm(torch.as_tensor(ecc)).numpy()
    return torch.as_tensor(_density_mm2_np(ecc_mm, params) * _area_magnification_np(ecc))


def place_melanopsin_cells(
    *, size_deg, center_deg=DEFAULTS.center_deg, seed: int = DEFAULTS.seed, params=None
) -> torch.Tensor:
    """Cell positions in a rectangle of the visual field: an inhomogeneous Poisson process at
    :func:`melanopsin_cell_density_per_deg2` (thinning of a uniform process at the rectangle's maximum density).

    Deterministic for a ``seed`` (NumPy's PCG64). The expected count is the density's integral over the
    rectangle; counts in any region are Poisson.

    Args:
        size_deg: width and height (or one number), degrees, > 0.
        center_deg: centre (x, y) of the rectangle, degrees.
        seed: random seed, an integer >= 0.
        params: defaults (density knots, ``max_cells``).

    Returns:
        ``(N, 2)`` float64 positions (x, y), degrees, sorted by x then y.

    Raises:
        ValueError: bad sizes, centre or seed; more than ``max_cells`` cells expected.

    Example:
        >>> place_melanopsin_cells(size_deg=10.0, center_deg=(10.0, 0.0), seed=0).shape
        torch.Size([120, 2])
    """
    params = DEFAULTS if params is None else params
    if not isinstance(params, MelanopsinSamplingDefaults):
        raise TypeError(f"params must be a MelanopsinSamplingDefaults or None, got {type(params).__name__}")
    _check_density_params(params)
    if isinstance(size_deg, (int, float)) and not isinstance(size_deg, bool):
        size_deg = (size_deg, size_deg)
    try:
        width, height = (_checks.check_positive_scalar(v, "size_deg") for v in size_deg)
    except TypeError:
        raise TypeError(f"size_deg must be a number or (width, height), got {size_deg!r}") from None
    except ValueError:
        raise ValueError(f"size_deg must be a positive number or (width, height) of them, got {size_deg!r}") from None
    cx, cy = _checks.check_point2(center_deg, "center_deg")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    # the density's maximum over the rectangle (piecewise linear in eccentricity, smooth magnification): a fine
    # grid plus the knots that fall inside, with 10 % slack, bounds the thinning ratio
    gx = cx + width * (np.linspace(-0.5, 0.5, 129))
    gy = cy + height * (np.linspace(-0.5, 0.5, 129))
    grid = melanopsin_cell_density_per_deg2(*np.meshgrid(gx, gy), params=params).numpy()
    upper = 1.1 * max(float(grid.max()), 1e-300)
    expected_max = upper * width * height
    if expected_max > params.max_cells:
        raise ValueError(
            f"a {width:g}x{height:g} deg patch at ({cx:g}, {cy:g}) would hold about {expected_max:.3g} melanopsin "
            f"cells, more than max_cells={params.max_cells}: use a smaller patch or raise max_cells in "
            "MelanopsinSamplingDefaults"
        )
    rng = np.random.default_rng(int(seed))
    n = int(rng.poisson(expected_max))
    xy = np.stack([cx + width * (rng.random(n) - 0.5), cy + height * (rng.random(n) - 0.5)], 1)
    keep = rng.random(n) * upper < melanopsin_cell_density_per_deg2(xy[:, 0], xy[:, 1], params=params).numpy()
    xy = xy[keep]
    xy = xy[np.lexsort((xy[:, 1], xy[:, 0]))]
    return torch.as_tensor(xy, dtype=torch.float64).reshape(-1, 2)


# ---------------------------------------------------------------------------------------------- the layer
def _csr_matrix(csr: torch.Tensor, dtype) -> torch.Tensor:
    """A fresh CSR tensor from ``csr``'s index and value arrays, values in ``dtype``. (A product with the matrix that
    ``to_sparse_csr()`` returns measured 12 ms for 2 × 49 entries; with one built from its arrays, 0.015 ms.)"""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        return torch.sparse_csr_tensor(
            csr.crow_indices().clone(),
            csr.col_indices().clone(),
            csr.values().to(dtype).clone(),
            csr.shape,
            check_invariants=False,
        )


class MelanopsinSampling(DerivedStateMixin, nn.Module):
    """Melanopsin excitations of ipRGCs viewing retinal irradiance (module docstring: equation, sources, light path).

    Args:
        params: a :class:`MelanopsinSamplingDefaults` holding the defaults of the options below.
        wavelengths_nm: ``(L,)`` wavelengths of the irradiance, nm.
        pixel_size_deg: pixel pitch of the irradiance image, degrees.
        size_deg: width and height (or one number) of the patch to place cells in, degrees (or give
            ``positions_deg``).
        center_deg: centre of that patch, degrees; also the default image centre.
        seed: placement seed (:func:`place_melanopsin_cells`).
        positions_deg: ``(N, 2)`` cell positions (x, y), degrees, instead of placing them.
        dendritic_field_diameter_um: field diameter on the retina, µm: a number or an ``(N,)`` tensor.
        integration_time_s: integration time t, s.
        noise: ``"none"``, ``"poisson"`` or ``"gaussian"``.
        lambda_max_nm: melanopsin λmax, nm.
        peak_absorptance: absorptance at λmax, in (0, 1).
        membrane_fraction: fraction f of the field area that catches light, in (0, 1].
        image_center_deg: visual-field position of the image centre (default ``center_deg``).
        image_size: ``(H, W)`` to build the pooling matrix for now (other sizes are built on first use).
        allow_negative_irradiance: accept negative irradiance (the natural display's exact spectra).

    State: the buffers ``wavelengths_nm``, ``positions_deg`` ``(N, 2)``, ``dendritic_field_diameter_um`` ``(N,)``,
    ``lambda_max_nm``, ``peak_absorptance`` and ``membrane_fraction`` (0-d), all float64. The pooling matrix derives
    from them and is rebuilt when one changes (``load_state_dict``, an in-place edit, ``.to()``); a state with another
    cell count loads too (the buffers are resized). The absorptance is computed from the buffers in every call.

    Shape:
        ``(B, L, H, W)`` -> ``(B, N)``; ``(B, T, L, H, W)`` -> ``(B, T, N)``; photons/(s·m²·nm) -> R* per
        integration time.

    Example:
        >>> import retinatorch as rt
        >>> wl = rt.wavelengths_nm(400, 700, 10)
        >>> layer = MelanopsinSampling(wavelengths_nm=wl, pixel_size_deg=0.1, positions_deg=[[10.0, 0.0]],
        ...                            center_deg=(10.0, 0.0))
        >>> e = torch.full((1, wl.numel(), 31, 31), 3e13, dtype=torch.float64)  # photons/(s·m²·nm)
        >>> round(float(layer(e)))  # t A f Σ a(λ) E Δλ: a 500 µm field, 50 ms (~100 cd/m² white, 3 mm pupil)
        2995
    """

    def __init__(
        self,
        params: MelanopsinSamplingDefaults | None = None,
        *,
        wavelengths_nm,
        pixel_size_deg: float,
        size_deg=None,
        center_deg=None,
        seed: int | None = None,
        positions_deg=None,
        dendritic_field_diameter_um=None,
        integration_time_s: float | None = None,
        noise: str | None = None,
        lambda_max_nm: float | None = None,
        peak_absorptance: float | None = None,
        membrane_fraction: float | None = None,
        image_center_deg=None,
        image_size=None,
        allow_negative_irradiance: bool | None = None,
    ):
        super().__init__()
        params, v = _checks.resolve_defaults(
            params,
            MelanopsinSamplingDefaults,
            center_deg=center_deg,
            seed=seed,
            dendritic_field_diameter_um=dendritic_field_diameter_um,
            integration_time_s=integration_time_s,
            noise=noise,
            lambda_max_nm=lambda_max_nm,
            peak_absorptance=peak_absorptance,
            membrane_fraction=membrane_fraction,
            allow_negative_irradiance=allow_negative_irradiance,
        )
        self.params = params
        self.pixel_size_deg = _checks.check_positive_scalar(pixel_size_deg, "pixel_size_deg")
        self.integration_time_s = _checks.check_positive_scalar(v["integration_time_s"], "integration_time_s")
        self.noise = _checks.check_choice(v["noise"], "noise", NOISE)
        self.allow_negative_irradiance = bool(v["allow_negative_irradiance"])
        center = _checks.check_point2(v["center_deg"], "center_deg")
        self.image_center_deg = _checks.check_point2(
            center if image_center_deg is None else image_center_deg, "image_center_deg"
        )
        if not (
            isinstance(params.subsamples_per_pixel, int)
            and not isinstance(params.subsamples_per_pixel, bool)
            and params.subsamples_per_pixel >= 1
        ):
            raise ValueError(f"subsamples_per_pixel must be an integer >= 1, got {params.subsamples_per_pixel!r}")

        wl = _checks.as_tensor(wavelengths_nm, "wavelengths_nm", dtype=torch.float64)
        wavelength_weights_nm(wl)  # validates: 1-D, finite, strictly increasing
        if (size_deg is None) == (positions_deg is None):
            raise ValueError("give exactly one of size_deg (cells are placed there) and positions_deg")
        if positions_deg is None:
            pos = place_melanopsin_cells(size_deg=size_deg, center_deg=center, seed=v["seed"], params=params)
            if pos.shape[0] == 0:
                raise ValueError(
                    f"no melanopsin cell fell in the {size_deg} deg patch at {center} (seed {v['seed']}): the density "
                    "is a few cells per deg² at most; use a larger patch or another seed"
                )
        else:
            pos = _checks.as_tensor(positions_deg, "positions_deg", dtype=torch.float64)
            pos = self._check_positions(pos)
        diam = self._check_diameters(v["dendritic_field_diameter_um"], pos.shape[0])

        self.register_buffer("wavelengths_nm", wl.detach().clone())
        self.register_buffer("positions_deg", pos.detach().clone())
        self.register_buffer("dendritic_field_diameter_um", diam)
        self.register_buffer("lambda_max_nm", torch.tensor(float(v["lambda_max_nm"]), dtype=torch.float64))
        self.register_buffer("peak_absorptance", torch.tensor(float(v["peak_absorptance"]), dtype=torch.float64))
        self.register_buffer("membrane_fraction", torch.tensor(float(v["membrane_fraction"]), dtype=torch.float64))
        self._check_scalars()
        self._derived = DerivedCache()
        self.image_size = None if image_size is None else _checks.check_size2(image_size, "image_size")
        if self.image_size is not None:
            self._csr(*self.image_size)

    # ------------------------------------------------------------------ checks
    @staticmethod
    def _check_positions(pos: torch.Tensor) -> torch.Tensor:
        if pos.ndim != 2 or pos.shape[-1] != 2 or pos.shape[0] == 0:
            raise ValueError(f"positions_deg must have shape (N, 2) with N >= 1, got {tuple(pos.shape)}")
        return _checks.check_finite(pos, "positions_deg")

    @staticmethod
    def _check_diameters(value, n: int) -> torch.Tensor:
        d = _checks.as_tensor(value, "dendritic_field_diameter_um", dtype=torch.float64)
        if d.ndim == 0:
            d = d.expand(n)
        if tuple(d.shape) != (n,):
            raise ValueError(f"dendritic_field_diameter_um must be a number or ({n},), got shape {tuple(d.shape)}")
        if not bool(torch.isfinite(d).all()) or bool((d <= 0).any()):
            raise ValueError("dendritic_field_diameter_um must be finite and > 0")
        return d.detach().clone().contiguous()

    def _check_scalars(self) -> None:
        template_range = 300.0 <= float(self.lambda_max_nm) <= 700.0
        if not template_range:
            raise ValueError(f"lambda_max_nm must lie in [300, 700] nm, got {float(self.lambda_max_nm):g}")
        if not 0.0 < float(self.peak_absorptance) < 1.0:
            raise ValueError(f"peak_absorptance must lie in (0, 1), got {float(self.peak_absorptance):g}")
        if not 0.0 < float(self.membrane_fraction) <= 1.0:
            raise ValueError(f"membrane_fraction must lie in (0, 1], got {float(self.membrane_fraction):g}")

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # a twin placed with another seed holds another number of cells: take its buffers' shapes
        for name in ("positions_deg", "dendritic_field_diameter_um"):
            incoming = state_dict.get(prefix + name)
            mine = self._buffers.get(name)
            if isinstance(incoming, torch.Tensor) and mine is not None and incoming.shape != mine.shape:
                self._buffers[name] = torch.empty(incoming.shape, dtype=mine.dtype, device=mine.device)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    # ------------------------------------------------------------------ derived quantities
    @property
    def n_cells(self) -> int:
        return self.positions_deg.shape[0]

    @property
    def eccentricity_deg(self) -> torch.Tensor:
        """``(N,)`` distance of each cell from the fovea, degrees."""
        return torch.linalg.vector_norm(self.positions_deg, dim=-1)

    @property
    def delta_nm(self) -> torch.Tensor:
        """``(L,)`` wavelength sample widths Δλ, nm."""
        return wavelength_weights_nm(self.wavelengths_nm)

    @property
    def absorbance(self) -> torch.Tensor:
        """``(L,)`` melanopsin absorbance S(λ), peak 1 at ``lambda_max_nm`` (Govardovskii A1 template)."""
        return melanopsin_absorbance(self.wavelengths_nm, self.lambda_max_nm).to(self.wavelengths_nm.device)

    @property
    def absorptance(self) -> torch.Tensor:
        """``(L,)`` absorptance a(λ) = 1 - 10^(-D S(λ)), ``peak_absorptance`` at λmax."""
        return _absorptance(self.absorbance, self.peak_absorptance)

    @property
    def field_area_m2(self) -> torch.Tensor:
        """``(N,)`` dendritic-field areas π (d/2)², m²."""
        return math.pi * (self.dendritic_field_diameter_um * 1e-6 / 2) ** 2

    @property
    def dendritic_field_diameter_deg(self) -> torch.Tensor:
        """``(N,)`` field diameters in degrees at each cell (the Watson map's radial magnification)."""
        um_per_deg = torch.as_tensor(mm_per_deg(self.eccentricity_deg.detach().cpu().numpy()) * 1e3)
        return self.dendritic_field_diameter_um / um_per_deg.to(self.dendritic_field_diameter_um.device)

    def image_extent_deg(self) -> tuple:
        """``((x_min, x_max), (y_min, y_max))``: the visual-field box every dendritic field lies in, degrees (an
        image must cover it, pixel edges included)."""
        r = 0.5 * self.dendritic_field_diameter_deg
        p = self.positions_deg
        return (
            (float((p[:, 0] - r).min()), float((p[:, 0] + r).max())),
            (float((p[:, 1] - r).min()), float((p[:, 1] + r).max())),
        )

    # ------------------------------------------------------------------ pooling matrix
    def _csr(self, h: int, w: int, dtype=torch.float64):
        """The sparse CSR pooling matrix (cells × pixels) for an ``(H, W)`` image in ``dtype``, kept until a buffer
        changes (built once per image size, cast once per dtype)."""
        sources = (self.positions_deg, self.dendritic_field_diameter_um)
        key = (h, w, self.pixel_size_deg, self.image_center_deg, self.params.subsamples_per_pixel)
        master = self._derived.get("csr", sources, lambda: self._build_csr(h, w), key=key)
        if dtype == torch.float64:
            return master
        return self._derived.get(f"csr_{dtype}", sources, lambda: _csr_matrix(master, dtype), key=key)

    def _build_csr(self, h: int, w: int):
        """The float64 CSR matrix (cells × pixels) of area fractions, each row summing to 1."""
        a = self.pixel_size_deg
        cx, cy = self.image_center_deg
        pos = self.positions_deg.detach().cpu().numpy()
        radius_px = 0.5 * self.dendritic_field_diameter_deg.detach().cpu().numpy() / a
        row, col = pixel_coordinates(pos, (h, w), a, (cx, cy))
        eps = 1e-9
        outside = (col - radius_px < -0.5 - eps) | (col + radius_px > w - 0.5 + eps)
        outside |= (row - radius_px < -0.5 - eps) | (row + radius_px > h - 0.5 + eps)
        if _checks.input_checks_enabled() and bool(outside.any()):
            (x0, x1), (y0, y1) = self.image_extent_deg()
            half_w, half_h = w * a / 2, h * a / 2
            raise ValueError(
                f"{int(outside.sum())} of {self.n_cells} melanopsin cells have dendritic fields reaching outside the "
                f"{h}x{w} image, which covers x in [{cx - half_w:.4g}, {cx + half_w:.4g}] and y in "
                f"[{cy - half_h:.4g}, {cy + half_h:.4g}] deg; the fields span x in [{x0:.4g}, {x1:.4g}] and y in "
                f"[{y0:.4g}, {y1:.4g}] deg: use a larger image (or image_center_deg)"
            )
        s = self.params.subsamples_per_pixel
        n_weights = float(np.sum(np.pi * (radius_px + 1.5) ** 2))
        check_memory(
            POOLING_BYTES_PER_WEIGHT * n_weights + 8.0 * s * s * float(np.max((2 * radius_px + 3) ** 2)),
            f"MelanopsinSampling pooling matrix ({self.n_cells} cells x about {n_weights / self.n_cells:.3g} pixels "
            f"each at {a * 60:.3g} arcmin pixels)",
            "use coarser pixels (the fields are 1-3 deg wide), fewer cells, or smaller dendritic fields",
        )
        sub = (np.arange(s) + 0.5) / s - 0.5  # sub-pixel offsets, pixel units
        rows, cols, vals = [], [], []
        for k in range(self.n_cells):
            r = radius_px[k]
            i0, i1 = max(int(np.floor(row[k] - r - 1)), 0), min(int(np.ceil(row[k] + r + 1)), h - 1)
            j0, j1 = max(int(np.floor(col[k] - r - 1)), 0), min(int(np.ceil(col[k] + r + 1)), w - 1)
            ii, jj = np.arange(i0, i1 + 1), np.arange(j0, j1 + 1)
            dy = (ii[:, None] + sub[None, :]) - row[k]  # (I, s)
            dx = (jj[:, None] + sub[None, :]) - col[k]  # (J, s)
            inside = (dy[:, None, :, None] ** 2 + dx[None, :, None, :] ** 2) <= r * r  # (I, J, s, s)
            frac = inside.mean(axis=(2, 3))
            if frac.sum() == 0:  # a field far below a pixel: the pixel holding its centre
                frac[int(np.clip(round(row[k]), i0, i1)) - i0, int(np.clip(round(col[k]), j0, j1)) - j0] = 1.0
            nz = np.nonzero(frac)
            rows.append(np.full(nz[0].size, k))
            cols.append((ii[nz[0]] * w + jj[nz[1]]).astype(np.int64))
            vals.append(frac[nz] / frac.sum())
        dev = self.positions_deg.device
        coo = torch.sparse_coo_tensor(
            torch.as_tensor(np.stack([np.concatenate(rows), np.concatenate(cols)])),
            torch.as_tensor(np.concatenate(vals), dtype=torch.float64),
            (self.n_cells, h * w),
            check_invariants=False,
        ).coalesce()
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
            csr = coo.to(dev).to_sparse_csr()
        return _csr_matrix(csr, torch.float64)

    def pooling_matrix(self, image_size) -> torch.Tensor:
        """The dense ``(N, H·W)`` pooling weights for an ``(H, W)`` image (row ``k``: the area fraction of each
        pixel in cell ``k``'s field, summing to 1), float64; for inspection and tests (the layer keeps it sparse)."""
        h, w = _checks.check_size2(image_size, "image_size")
        return self._csr(h, w).to_dense()

    # ------------------------------------------------------------------ forward
    def _check_input(self, irradiance):
        check_irradiance(
            irradiance, self.wavelengths_nm.numel(), allow_negative=self.allow_negative_irradiance, layer="layer"
        )

    @_checks.full_precision
    def mean_excitations(self, irradiance: torch.Tensor) -> torch.Tensor:
        """Noise-free excitations (same shapes as :meth:`forward`)."""
        self._check_input(irradiance)
        self._check_scalars()  # buffers may have been edited
        video = irradiance.ndim == 5
        b = irradiance.shape[0]
        t = irradiance.shape[1] if video else 1
        h, w = irradiance.shape[-2:]
        x = irradiance.reshape(b * t, *irradiance.shape[-3:])
        weights = (self.absorptance * self.delta_nm).to(device=x.device, dtype=x.dtype)
        plane = torch.einsum("l,blhw->bhw", weights, x).reshape(b * t, h * w)
        mat = self._csr(h, w, x.dtype)
        if mat.device != x.device:
            raise ValueError(f"irradiance is on {x.device} but the layer is on {mat.device}: move one with .to()")
        pooled = (mat @ plane.T).T  # (B·T, N): the field-mean absorbed photon flux per m² of membrane
        scale = self.integration_time_s * self.field_area_m2 * self.membrane_fraction
        mean = pooled * scale.to(device=x.device, dtype=x.dtype)
        return mean.reshape(b, t, self.n_cells) if video else mean

    @_checks.full_precision
    def forward(self, irradiance: torch.Tensor, *, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.add_noise(self.mean_excitations(irradiance), generator)

    def add_noise(self, mean: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Photon noise of this layer's ``noise`` setting on noise-free excitations (module docstring)."""
        return photon_noise(mean, self.noise, generator)

    def extra_repr(self) -> str:
        return (
            f"N={self.n_cells}, L={self.wavelengths_nm.numel()}, pixel={self.pixel_size_deg * 60:.3g} arcmin, "
            f"t={self.integration_time_s} s, noise={self.noise!r}, lambda_max={float(self.lambda_max_nm):g} nm"
        )
