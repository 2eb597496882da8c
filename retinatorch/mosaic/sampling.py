r"""The :class:`ConeMosaicSampling` layer: retinal irradiance -> cone excitations.

.. math::

    n_k = t\; A_k \sum_\lambda \big(E_\lambda * \Pi_k\big)(x_k)\; q_k(\lambda)\,\Delta\lambda

with :math:`t` the integration time (s), :math:`A_k = \pi (d_k/2)^2` the aperture area (m²),
:math:`\Pi_k` the unit-integral aperture (pillbox of diameter :math:`d_k`, or a Gaussian with the same
second moment, σ = d/4), :math:`x_k` the cone position and :math:`q_k` its quantal efficiency
(:mod:`retinatorch.mosaic.pigment`). Irradiance :math:`E` in photons/(s·m²·nm) -> excitations
(R*) per integration time.

Computation (exact, scales to 10⁵ cones):

* spectral reduction first: per cone type the N_c × L quantal efficiencies are factored by SVD,
  :math:`q_k(\lambda) \approx \sum_{r<R} a_{kr} v_{c r}(\lambda)`, with R the smallest rank whose
  relative Frobenius residual is below ``qe_rank_tolerance`` (1e-6 by default; the achieved
  residual is reported as ``qe_lowrank_relative_error``; rank 1 when nothing varies with eccentricity). Only 3·R images
  :math:`\sum_\lambda v_{cr}(\lambda)\Delta\lambda E_\lambda` are formed instead of L planes;
* spatial sampling: each aperture is represented by deterministic sunflower points (more for wider
  apertures), each reading the image bilinearly; the weights form one CSR matrix (cones × pixels)
  when the image size is known, or are evaluated by ``grid_sample`` when the mosaic moves (eye
  movements). Image pixels are point samples at pixel centres; cones must lie inside the image.

Image geometry: pixel (i, j) has its centre at ``image_center_deg + ((j - (W-1)/2)·a, ((H-1)/2 - i)·a)``
(row 0 at the top, y up). With eye movements a cone at :math:`x_k` reads the image at
:math:`x_k + e(t)`, ``e`` the eye position in degrees.

Noise: ``"poisson"`` draws exact Poisson counts (integers; gradients are those of the mean,
straight-through); ``"gaussian"`` is the differentiable surrogate :math:`\mu + \sqrt\mu\,\varepsilon`
(reparameterised; gradients include the noise term).

References:
    ISETBio ``cMosaic.compute``; Cottaris et al. (2019) doi:10.1167/19.4.8.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import nn
from torch.autograd import forward_ad

from .. import _checks, diskcache
from .._cache import DerivedCache, DerivedStateMixin
from ..grid import pixel_coordinates
from ..memory import check_memory
from ..spectral import wavelength_weights_nm
from .csr_ops import csr_matmul
from .density import mm_per_deg
from .lattice import ConeMosaic
from .pigment import ConePigmentDefaults, quantal_efficiency

__all__ = [
    "ConeMosaicSampling",
    "ConeMosaicSamplingDefaults",
    "StaticSamplingTables",
    "aperture_points",
    "bilinear_sampling_csr",
    "check_irradiance",
    "photon_noise",
    "window_sampling_tables",
    "NOISE",
    "POISSON_EXACT_LIMIT",
]

_GOLDEN_ANGLE = math.pi * (3 - math.sqrt(5))


@dataclass(frozen=True)
class ConeMosaicSamplingDefaults:
    """Every default of :class:`ConeMosaicSampling`, in one place."""

    integration_time_s: float = 0.005
    noise: str = "none"
    eccentricity_varying: bool = True
    aperture: str = "pillbox"
    qe_rank_tolerance: float = 1e-6
    allow_negative_irradiance: bool = False
    samples_per_pixel_area: float = 4.0
    min_aperture_samples: int = 16
    max_aperture_samples: int = 256


DEFAULTS = ConeMosaicSamplingDefaults()
NOISE = ("none", "poisson", "gaussian")
#: Peak memory per aperture sample point of building the points and the sparse sampling matrices (bytes; an
#: upper bound of the measured 420-450 B, 20,000 cones at 0.24-0.6 arcmin pixels).
SAMPLING_BYTES_PER_POINT = 600
#: The version of the aperture points, sampling matrices and low-rank quantal efficiencies, part of the on-disk
#: cache key (:mod:`retinatorch.diskcache`): bump it, and the release version with it, when they change.
SAMPLING_ALGORITHM_VERSION = 1
PIGMENT = ConePigmentDefaults()
#: The pigment quantities a sampler can hold per observer and learn (``learnable=``).
PIGMENT_LEARNABLE = ("peak_optical_density", "macular_peak_density", "lambda_max_shift_nm")
#: Peak memory per element of the ``(B, N, L)`` quantal efficiencies of :meth:`ConeMosaicSampling.observer_qe_factors`
#: and of each derivative block (bytes: the float64 rows, their projections and the interpolation temporaries).
OBSERVER_QE_BYTES_PER_ELEMENT = 40
#: Largest mean (R*) drawn by ``torch.poisson``; above it the counts are N(μ, μ) rounded (``add_noise``).
POISSON_EXACT_LIMIT = 1e12


def check_irradiance(irradiance, n_wavelengths: int, *, allow_negative: bool, layer: str = "sampler") -> None:
    """The receptor samplers' input check (cones, rods, melanopsin): a float32/float64 tensor
    ``(B, L, H, W)`` or ``(B, T, L, H, W)`` with ``n_wavelengths`` bands, finite, and >= 0 unless
    ``allow_negative`` (the value checks follow :func:`retinatorch.set_input_checks`); ``layer`` names the layer
    in the message."""
    _checks.check_compute_dtype(_checks.check_tensor(irradiance, "irradiance"), "irradiance")
    n = n_wavelengths
    _checks.check_ndim(irradiance, "irradiance", (4, 5), f"(B, {n}, H, W) or (B, T, {n}, H, W)")
    if irradiance.shape[-3] != n:
        raise ValueError(f"irradiance must have {n} wavelength bands, got shape {tuple(irradiance.shape)}")
    _checks.check_finite(irradiance, "irradiance")
    if not allow_negative and _checks.input_checks_enabled() and irradiance.numel():
        low = float(irradiance.detach().min())
        if low < 0:
            raise ValueError(
                f"irradiance must be >= 0, got minimum {low:.6g} (the natural display's exact spectra go "
                f"negative: build the {layer} with allow_negative_irradiance=True, or the display with "
                "clip_negative=True)"
            )


def photon_noise(mean: torch.Tensor, noise: str, generator: torch.Generator | None = None) -> torch.Tensor:
    r"""Photon noise on noise-free excitations (shared by the cone, rod and melanopsin samplers).

    ``"none"`` returns ``mean``; ``"poisson"`` draws exact integer counts with the gradient of the mean
    (``counts + (mean - mean.detach())``); ``"gaussian"`` adds :math:`\sqrt{\mu}\,\varepsilon`. Above
    :data:`POISSON_EXACT_LIMIT` the Poisson counts are N(μ, μ) rounded: ``torch.poisson`` overflows its int64
    counts near 9.2e18, and beyond the limit the two laws agree to within the skewness 1/√μ < 1e-6.
    """
    _checks.check_choice(noise, "noise", NOISE)
    if noise == "none":
        return mean
    if noise == "poisson":
        rate = mean.detach().clamp(min=0)
        huge = rate > POISSON_EXACT_LIMIT
        if bool(huge.any()):
            exact = torch.poisson(torch.where(huge, torch.zeros_like(rate), rate), generator=generator)
            eps = torch.randn(rate.shape, generator=generator, dtype=torch.float64, device=rate.device)
            approx = torch.round(rate.double() + rate.double().sqrt() * eps).clamp(min=0).to(rate.dtype)
            counts = torch.where(huge, approx, exact)
        else:
            counts = torch.poisson(rate, generator=generator)
        return counts + (mean - mean.detach())  # exact integers; gradient of the mean
    eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
    return mean + mean.clamp(min=0).sqrt() * eps


def bilinear_sampling_csr(row, col, owner, weight, n_rows: int, image_size) -> tuple:
    """The sparse sampling matrix ``(n_rows, H·W)`` of weighted aperture points read bilinearly from an image, as
    plain ``(crow, col, values)`` CSR arrays (shared by the cone and rod samplers).

    Args:
        row, col: ``(P,)`` each point's pixel coordinates (inside the image).
        owner: ``(P,)`` the row (receptor) each point belongs to.
        weight: ``(P,)`` each point's weight.
        n_rows: the number of receptors.
        image_size: ``(H, W)``.
    """
    h, w = image_size
    r0 = row.floor().clamp(0, max(h - 2, 0))
    c0 = col.floor().clamp(0, max(w - 2, 0))
    fr, fc = (row - r0).clamp(0, 1), (col - c0).clamp(0, 1)
    r0, c0 = r0.long(), c0.long()
    r1 = (r0 + 1).clamp(max=h - 1)
    c1 = (c0 + 1).clamp(max=w - 1)
    pix = torch.cat([r0 * w + c0, r0 * w + c1, r1 * w + c0, r1 * w + c1])
    val = torch.cat([(1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc]) * weight.repeat(4)
    coo = torch.sparse_coo_tensor(
        torch.stack([owner.repeat(4), pix]), val, (n_rows, h * w), check_invariants=False
    ).coalesce()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        csr = coo.to_sparse_csr()
    # plain dense copies (views into a sparse tensor carry its layout, which torch.compile cannot trace)
    return csr.crow_indices().clone(), csr.col_indices().clone(), csr.values().clone()


def _points_per_cone(diam_deg: np.ndarray, pixel_deg: float, params=DEFAULTS) -> np.ndarray:
    """Sample points per aperture: ``samples_per_pixel_area`` per pixel of its area, within the bounds."""
    return np.clip(
        np.ceil(params.samples_per_pixel_area * (diam_deg / pixel_deg) ** 2),
        params.min_aperture_samples,
        params.max_aperture_samples,
    ).astype(np.int64)


def aperture_points(diam_deg: np.ndarray, pixel_deg: float, aperture: str, params=DEFAULTS):
    """Sunflower sample points of each receptor's aperture (shared by the cone and rod samplers).

    Args:
        diam_deg: ``(N,)`` aperture diameters, degrees.
        pixel_deg: the image's pixel size, degrees (the point density follows it).
        aperture: ``"pillbox"`` or ``"gaussian"``.
        params: the sampling defaults (:class:`ConeMosaicSamplingDefaults`).

    Returns:
        offsets ``(P, 2)`` deg, owner ``(P,)`` receptor index, weights ``(P,)`` summing to 1 per receptor.
    """
    n_pts = _points_per_cone(diam_deg, pixel_deg, params)
    total = float(n_pts.sum())
    check_memory(
        SAMPLING_BYTES_PER_POINT * total,
        f"ConeMosaicSampling ({diam_deg.size} cones x {total / max(diam_deg.size, 1):.3g} aperture samples each "
        f"at {pixel_deg * 60:.3g} arcmin pixels)",
        "use fewer cones, coarser pixels, or fewer samples per aperture (samples_per_pixel_area, "
        "max_aperture_samples in ConeMosaicSamplingDefaults)",
    )
    owner = np.repeat(np.arange(diam_deg.size), n_pts)
    start = np.concatenate([[0], np.cumsum(n_pts)[:-1]])
    k = np.arange(owner.size) - start[owner]
    m = n_pts[owner]
    u = (k + 0.5) / m
    theta = k * _GOLDEN_ANGLE
    radius = 0.5 * diam_deg[owner]
    if aperture == "pillbox":
        r = radius * np.sqrt(u)  # uniform over the disk
        w = 1.0 / m
    else:  # Gaussian σ = d/4 (pillbox's second moment), to 3σ
        sigma = 0.5 * radius
        r = 3 * sigma * np.sqrt(u)
        w = np.exp(-0.5 * (r / sigma) ** 2)
        w = w / np.bincount(owner, weights=w)[owner]
    offsets = np.stack([r * np.cos(theta), r * np.sin(theta)], 1)
    # a finite sunflower is not exactly centred: remove each aperture's weighted centroid (O(1/m))
    centroid = np.stack([np.bincount(owner, weights=w * offsets[:, i]) for i in range(2)], 1)
    return offsets - centroid[owner], owner, w


class ObserverQEFactors(NamedTuple):
    """What :meth:`ConeMosaicSampling.observer_qe_factors` returns for ``B`` observers.

    Attributes:
        coefficients: ``(B, N, R)`` per-observer, per-cone coefficients (float64; carry the gradient of the pigment
            parameters that require one).
        basis: ``(B, 3, R, L)`` per-observer, per-type spectral basis (float64, no gradient).
        rank: R.
        relative_error: ``(B, 3)`` achieved relative Frobenius residual of each observer's quantal efficiencies.
    """

    coefficients: torch.Tensor
    basis: torch.Tensor
    rank: int
    relative_error: torch.Tensor


def _pigment_tensor(value, name: str, shape: tuple, nonnegative: bool) -> torch.Tensor:
    """A pigment quantity as a float64 tensor of ``shape``, finite (and >= 0 for a density)."""
    t = _checks.as_tensor(value, name, dtype=torch.float64).detach().clone()
    if t.ndim == 0 and shape:  # one value for the three cone types
        t = t.expand(shape).clone()
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} must have shape {shape} ({'L, M, S' if shape else 'a scalar'}), got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} must be finite, got {t.tolist()}")
    if nonnegative and bool((t < 0).any()):
        raise ValueError(f"{name} must be >= 0 (a density cannot be negative), got {t.tolist()}")
    return t


def _span_basis(blocks: list, tol: float):
    """An orthonormal basis ``(B, L, L)`` (rows, by decreasing weight) of the rows of every block ``(B, M_k, L)``, and
    per b the smallest rank ``(B,)`` whose first rows leave each block a relative Frobenius residual <= ``tol``.

    The blocks are normalised to unit norm and summed into one Gram matrix ``(B, L, L)`` whose eigenvectors are the
    basis (float64; a residual down to ~1e-7 is resolved)."""
    b, n_wl = blocks[0].shape[0], blocks[0].shape[-1]
    gram = torch.zeros(b, n_wl, n_wl, dtype=torch.float64, device=blocks[0].device)
    used = []
    for blk in blocks:
        if blk.shape[1] == 0:
            continue
        norm2 = (blk**2).sum((1, 2))
        weight = torch.where(norm2 > 0, 1 / norm2.clamp(min=1e-300), torch.zeros_like(norm2))
        gram = gram + weight[:, None, None] * (blk.transpose(1, 2) @ blk)
        used.append((blk, norm2))
    _, vectors = torch.linalg.eigh(gram)
    vectors = vectors.flip(-1)  # columns by decreasing eigenvalue
    rank = torch.ones(b, dtype=torch.int64, device=gram.device)
    for blk, norm2 in used:
        energy = ((blk @ vectors) ** 2).sum(1) / norm2.clamp(min=1e-300)[:, None]  # (B, L)
        ok = (1 - energy.cumsum(-1)).clamp(min=0) <= tol * tol
        need = torch.where(ok.any(-1), ok.to(torch.int64).argmax(-1) + 1, torch.full_like(rank, n_wl))
        rank = torch.maximum(rank, torch.where(norm2 > 0, need, torch.ones_like(need)))
    return vectors.transpose(1, 2), rank


def _type_order(cone_index: tuple, n: int) -> torch.Tensor | None:
    """``(N,)`` each cone's row in ``cat(cone_index)`` (None when some cone has no type)."""
    where = torch.cat(cone_index)
    if where.numel() != n:
        return None
    order = torch.empty_like(where)
    order[where] = torch.arange(n, device=where.device)
    return order


def _pixel_major(images: torch.Tensor) -> torch.Tensor:
    """``(B, R, H, W)`` -> ``(H·W, B·R)`` contiguous, the dense operand of the sampling product (the same numbers
    as ``reshape(B·R, H·W).T``). How the transpose is copied matters on the CPU (256² planes, 2 threads): a few
    planes are fastest stacked as columns (0.27 ms for 6, against 0.68 ms for the 2-D transpose and 1.0 ms for a
    4-D permutation of a strided slice); many, as a 3-D permutation (0.8 ms for 24, against 1.8 ms)."""
    b, r, h, w = images.shape
    if 0 < b * r <= 8:
        return torch.stack([images[i, j].reshape(h * w) for i in range(b) for j in range(r)], dim=1)
    return images.reshape(b * r, h, w).permute(1, 2, 0).contiguous().view(h * w, b * r)


class StaticSamplingTables(NamedTuple):
    """What :meth:`ConeMosaicSampling.static_sampling_tables` returns for one image size.

    Attributes:
        csr: per cone type, the ``(crow, col, val)`` CSR arrays of its sampling matrix ``(N_c, H·W)``.
        cone_index: per cone type, the ``(N_c,)`` indices of its cones among all ``N``.
        coefficients: ``(N, R)`` the low-rank quantal-efficiency coefficients (float64).
        scale: ``(N,)`` integration time × aperture area, s·m².
        rank: R.
        image_size: ``(H, W)``.
        n_cones: the number of cones the tables give (None: all the sampler's N; a subset's size for
            :func:`window_sampling_tables`, whose ``cone_index`` then index that subset).
        type_weights: per cone type, ``(N_c, R)`` its cones' ``coefficients × scale`` in ``cone_index`` order
            (float64, or the ``dtype`` asked of :meth:`ConeMosaicSampling.static_sampling_tables`), or None (then
            formed from ``coefficients`` and ``scale`` on each call).
        type_order: ``(N,)`` each cone's row among the types' rows stacked in type order (the inverse of
            ``cat(cone_index)`` when every cone has a type), or None (then formed on each call).
    """

    csr: tuple
    cone_index: tuple
    coefficients: torch.Tensor
    scale: torch.Tensor
    rank: int
    image_size: tuple
    n_cones: int | None = None
    type_weights: tuple | None = None
    type_order: torch.Tensor | None = None


def window_sampling_tables(tables: StaticSamplingTables, cones: torch.Tensor) -> tuple:
    r"""The sampling of a subset of the cones from the crop of the image they read: the tables of ``cones`` for
    the bounding box of their aperture points' pixels, and that box.

    With ``(tables, (r0, r1, c0, c1)) = window_sampling_tables(full, cones)``,
    ``sampler.excitations_from_reduced(reduced[..., r0:r1, c0:c1], tables=tables)`` equals
    ``sampler.excitations_from_reduced(reduced, tables=full)[:, cones]``: the same sums over the same pixels, so
    a caller that needs only these cones needs only that crop of the image (the zoned front end convolves each
    optics zone over its cones' window, :meth:`~retinatorch.FrontEnd.mean_excitations`).

    Args:
        tables: :meth:`ConeMosaicSampling.static_sampling_tables` of the whole ``(H, W)`` image.
        cones: ``(N',)`` distinct indices among the sampler's N cones (int64, not empty); the result keeps this
            order.

    Returns:
        ``(StaticSamplingTables, (r0, r1, c0, c1))``: the tables of the N' cones (``image_size`` =
        ``(r1 - r0, c1 - c0)``, ``n_cones`` = N', ``cone_index`` into the N' cones), and the box's rows
        ``r0:r1`` and columns ``c0:c1`` in the whole image.

    Raises:
        TypeError: ``cones`` is not an integer tensor.
        ValueError: ``cones`` is empty or outside ``0..N-1``.
    """
    if not isinstance(cones, torch.Tensor) or cones.dtype not in (torch.int64, torch.int32) or cones.ndim != 1:
        raise TypeError(f"cones must be a 1-D int64 tensor of cone indices, got {cones!r}")
    n = int(tables.coefficients.shape[0])
    if cones.numel() == 0 or int(cones.min()) < 0 or int(cones.max()) >= n:
        raise ValueError(f"cones must be a non-empty set of indices in 0..{n - 1}, got {cones.tolist()[:8]}")
    h, w = tables.image_size
    device = tables.coefficients.device
    cones = cones.to(device=device, dtype=torch.int64)
    if torch.unique(cones).numel() != cones.numel():
        raise ValueError(f"cones must be distinct indices, got {cones.numel()} with repeats")
    local = torch.full((n,), -1, dtype=torch.int64, device=device)
    local[cones] = torch.arange(cones.numel(), device=device)  # each cone's position in the subset, or -1
    parts, pix_min, pix_max = [], [h, w], [-1, -1]
    for (crow, col, val), index in zip(tables.csr, tables.cone_index):
        pos = local[index]  # (N_c,) this type's cones in the subset
        keep_rows = torch.nonzero(pos >= 0).flatten()
        counts = (crow[1:] - crow[:-1])[keep_rows]
        starts = crow[:-1][keep_rows]
        entry = torch.repeat_interleave(starts, counts) + (
            torch.arange(int(counts.sum()), device=device) - torch.repeat_interleave(counts.cumsum(0) - counts, counts)
        )  # the kept rows' entries, in row order
        parts.append((keep_rows, counts, col[entry], val[entry], pos[keep_rows]))
        if entry.numel():
            rows, cols = col[entry] // w, col[entry] % w
            pix_min = [min(pix_min[0], int(rows.min())), min(pix_min[1], int(cols.min()))]
            pix_max = [max(pix_max[0], int(rows.max())), max(pix_max[1], int(cols.max()))]
    r0, c0 = pix_min
    r1, c1 = pix_max[0] + 1, pix_max[1] + 1
    wh, ww = r1 - r0, c1 - c0
    csr, index = [], []
    for _, counts, col, val, pos in parts:
        crow = torch.cat([counts.new_zeros(1), counts.cumsum(0)])
        csr.append((crow, (col // w - r0) * ww + (col % w - c0), val.clone()))
        index.append(pos)
    scale = tables.scale
    if isinstance(scale, torch.Tensor) and scale.ndim:
        scale = scale[cones]
    window = StaticSamplingTables(
        tuple(csr), tuple(index), tables.coefficients[cones], scale, tables.rank, (wh, ww), int(cones.numel())
    )
    return window, (r0, r1, c0, c1)


class ConeMosaicSampling(DerivedStateMixin, nn.Module):
    """Cone excitations of a :class:`ConeMosaic` viewing retinal irradiance (module docstring).

    Args:
        mosaic: the cone mosaic.
        params: a :class:`ConeMosaicSamplingDefaults` holding the defaults of the options below (and the
            aperture sampling density).
        wavelengths_nm: ``(L,)`` wavelengths of the irradiance (390–830 nm).
        pixel_size_deg: pixel pitch of the irradiance image, degrees.
        integration_time_s: integration time t.
        noise: ``"none"``, ``"poisson"`` or ``"gaussian"``.
        image_center_deg: visual-field position of the image centre (default: the mosaic centre).
        eccentricity_varying: default for the three switches below (ISETBio's ``eccVarying*``).
        vary_aperture: apertures from each cone's local spacing (else every cone has the median).
        vary_outer_segment: optical density scaled with outer-segment length.
        vary_macular: macular density falls with eccentricity.
        aperture: ``"pillbox"`` or ``"gaussian"``.
        image_size: ``(H, W)`` to precompute the sparse sampling matrix for (:attr:`image_size`; other sizes
            are built on first use and kept).
        qe_rank_tolerance: relative residual of the per-type low-rank quantal efficiencies.
        allow_negative_irradiance: accept negative irradiance (the natural display's exact spectra).
        peak_optical_density: ``(3,)`` foveal peak optical densities of the L, M, S photopigments (None:
            :class:`~retinatorch.mosaic.ConePigmentDefaults`' 0.5/0.5/0.4), >= 0; scaled with the outer-segment
            length away from the fovea (:mod:`retinatorch.mosaic.pigment`).
        macular_peak_density: foveal macular pigment peak density (None: 0.35), >= 0; falls with eccentricity.
        lambda_max_shift_nm: ``(3,)`` shifts of the L, M, S absorbances along the wavelength axis, nm (None: 0).
        learnable: names among ``("peak_optical_density", "macular_peak_density", "lambda_max_shift_nm")`` to make
            ``nn.Parameter`` s. Their gradients are exact: the low-rank basis then also spans the quantal
            efficiencies' derivatives (so the rank is larger), and the coefficients are the quantal efficiencies
            projected onto it in every forward.

    State: the buffers ``wavelengths_nm``, ``positions_deg``, ``cone_types``, ``aperture_diameter_um`` and the
    pigment tensors ``peak_optical_density``, ``macular_peak_density`` and ``lambda_max_shift_nm`` (buffers, or
    parameters when learnable). The quantal efficiencies' low-rank factors, the aperture points and the sampling
    matrices derive from them and are rebuilt when one changes (``load_state_dict``, an in-place edit, an
    optimizer step, ``.to()``).

    Shape:
        ``(B, L, H, W)`` -> ``(B, N)``; ``(B, T, L, H, W)`` -> ``(B, T, N)``; photons/(s·m²·nm) -> R* per
        integration time.
    """

    def __init__(
        self,
        mosaic: ConeMosaic,
        params: ConeMosaicSamplingDefaults | None = None,
        *,
        wavelengths_nm,
        pixel_size_deg: float,
        integration_time_s: float | None = None,
        noise: str | None = None,
        image_center_deg=None,
        eccentricity_varying: bool | None = None,
        vary_aperture: bool | None = None,
        vary_outer_segment: bool | None = None,
        vary_macular: bool | None = None,
        aperture: str | None = None,
        image_size=None,
        qe_rank_tolerance: float | None = None,
        allow_negative_irradiance: bool | None = None,
        peak_optical_density=None,
        macular_peak_density=None,
        lambda_max_shift_nm=None,
        learnable=(),
    ):
        super().__init__()
        params, v = _checks.resolve_defaults(
            params,
            ConeMosaicSamplingDefaults,
            integration_time_s=integration_time_s,
            noise=noise,
            eccentricity_varying=eccentricity_varying,
            aperture=aperture,
            qe_rank_tolerance=qe_rank_tolerance,
            allow_negative_irradiance=allow_negative_irradiance,
        )
        integration_time_s, noise, eccentricity_varying, aperture, qe_rank_tolerance, allow_negative_irradiance = (
            v.values()
        )
        self.params = params
        if not isinstance(mosaic, ConeMosaic):
            raise TypeError(f"mosaic must be a ConeMosaic, got {type(mosaic).__name__}")
        if mosaic.n_cones == 0:
            raise ValueError("mosaic holds no cones")
        self.mosaic = mosaic
        wl = _checks.as_tensor(wavelengths_nm, "wavelengths_nm", dtype=torch.float64).flatten()
        self.pixel_size_deg = _checks.check_positive_scalar(pixel_size_deg, "pixel_size_deg")
        self.integration_time_s = _checks.check_positive_scalar(integration_time_s, "integration_time_s")
        self.noise = _checks.check_choice(noise, "noise", NOISE)
        self.aperture = _checks.check_choice(aperture, "aperture", ("pillbox", "gaussian"))
        self.qe_rank_tolerance = _checks.check_positive_scalar(qe_rank_tolerance, "qe_rank_tolerance")
        self.allow_negative_irradiance = bool(allow_negative_irradiance)
        center = mosaic.center_deg if image_center_deg is None else image_center_deg
        self.image_center_deg = _checks.check_point2(center, "image_center_deg")
        va = eccentricity_varying if vary_aperture is None else vary_aperture
        vo = eccentricity_varying if vary_outer_segment is None else vary_outer_segment
        vm = eccentricity_varying if vary_macular is None else vary_macular
        self.vary_aperture, self.vary_outer_segment, self.vary_macular = bool(va), bool(vo), bool(vm)

        diam_um = mosaic.aperture_diameter_um.clone()
        if not self.vary_aperture:
            diam_um = torch.full_like(diam_um, float(diam_um.median()))
        # the state: everything else (quantal efficiencies and their low-rank factors, aperture points, sampling
        # matrices) derives from these buffers and is rebuilt when one is replaced or edited in place
        self.register_buffer("wavelengths_nm", wl.clone())
        self.register_buffer("positions_deg", mosaic.positions_deg.clone())
        self.register_buffer("cone_types", mosaic.cone_types.clone())
        self.register_buffer("aperture_diameter_um", diam_um)
        learnable = (learnable,) if isinstance(learnable, str) else tuple(learnable)
        for name in learnable:
            _checks.check_choice(name, "learnable", PIGMENT_LEARNABLE)
        self.learnable = learnable
        for name, value, default, shape, nonnegative in (
            ("peak_optical_density", peak_optical_density, PIGMENT.peak_optical_density, (3,), True),
            ("macular_peak_density", macular_peak_density, PIGMENT.macular_peak_density, (), True),
            ("lambda_max_shift_nm", lambda_max_shift_nm, PIGMENT.lambda_max_shift_nm, (3,), False),
        ):
            t = _pigment_tensor(default if value is None else value, name, shape, nonnegative)
            if name in learnable:
                setattr(self, name, nn.Parameter(t))
            else:
                self.register_buffer(name, t)
        self._derived = DerivedCache()
        self.image_size = None if image_size is None else _checks.check_size2(image_size, "image_size")
        self._qe_factors()  # checks the pigment tables cover the wavelengths
        if self.image_size is not None:
            self._csr(*self.image_size)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # retinatorch 0.1 stored these; they now derive from the buffers above
        for name in ("delta_nm", "aperture_area_m2", "qe_coefficients", "qe_basis"):
            state_dict.pop(prefix + name, None)
        # states saved before the pigments were part of the state hold the standard observer's
        if prefix + "positions_deg" in state_dict:
            for name in PIGMENT_LEARNABLE:
                if prefix + name not in state_dict:
                    state_dict[prefix + name] = torch.as_tensor(getattr(PIGMENT, name), dtype=torch.float64)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    # ------------------------------------------------------------------ derived state
    @property
    def eccentricity_deg(self) -> torch.Tensor:
        """``(N,)`` distance of each cone from the fovea, degrees (from ``positions_deg``)."""
        return torch.linalg.vector_norm(self.positions_deg, dim=-1)

    @property
    def delta_nm(self) -> torch.Tensor:
        """``(L,)`` wavelength sample widths Δλ, nm."""
        return self._derived.get("delta", (self.wavelengths_nm,), lambda: wavelength_weights_nm(self.wavelengths_nm))

    @property
    def aperture_area_m2(self) -> torch.Tensor:
        """``(N,)`` aperture areas π (d/2)², m²."""
        return math.pi * (self.aperture_diameter_um * 1e-6 / 2) ** 2

    def _pigments(self) -> tuple:
        return self.peak_optical_density, self.macular_peak_density, self.lambda_max_shift_nm

    def _pigments_learn(self) -> bool:
        return any(t.requires_grad for t in self._pigments())

    def _qe_cached(self):
        """The low-rank factors ``(coefficients, basis, rank, residuals)`` as cached (no gradient)."""
        sources = (self.wavelengths_nm, self.cone_types, self.positions_deg, *self._pigments())
        key = (self.vary_outer_segment, self.vary_macular, self.qe_rank_tolerance)
        if not self._pigments_learn():
            return self._derived.get("qe", sources, self._disk_cached_qe, key=key)
        with torch.no_grad():  # cached while the parameters keep their version (an optimizer step rebuilds it)
            return self._derived.get("qe_learnable", sources, self._make_qe_learnable, key=key)

    def _qe_factors(self):
        """The low-rank factors; with learnable pigments and grad mode on, the coefficients are recomputed from the
        parameters (the quantal efficiencies projected onto the cached basis), so they carry the gradient."""
        coeff, basis, rank, errors = self._qe_cached()
        if self._pigments_learn() and torch.is_grad_enabled():
            od, mac, shift = self._pigments()
            qe = self._observer_rows(od[None], mac[None], shift[None])
            coeff = self._project(qe, basis[None])[0]
        return coeff, basis, rank, errors

    def _observer_rows(self, od, mac, shift) -> torch.Tensor:
        """Quantal efficiencies ``(B, N, L)`` of ``B`` observers' pigments ``(B, 3)``, ``(B,)``, ``(B, 3)``."""
        return quantal_efficiency(
            self.wavelengths_nm,
            self.cone_types,
            self.eccentricity_deg,
            vary_outer_segment=self.vary_outer_segment,
            vary_macular=self.vary_macular,
            peak_optical_density=od,
            macular_peak_density=mac,
            lambda_max_shift_nm=shift,
        )

    def _project(self, qe: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
        """Coefficients ``(B, N, R)`` of quantal efficiencies ``(B, N, L)`` on per-type bases ``(B, 3, R, L)``."""
        coeff = qe.new_zeros(qe.shape[0], qe.shape[1], basis.shape[2])
        for c in range(3):
            idx = self._type_index(c)
            if idx.numel():
                coeff = coeff.index_copy(1, idx, qe[:, idx] @ basis[:, c].transpose(1, 2))
        return coeff

    def _lowrank_qe(self, od, mac, shift, derivative_of=(False, False, False)):
        """Low-rank factors of ``B`` observers (no gradient): coefficients ``(B, N, R)``, bases ``(B, 3, R, L)``, R,
        residuals ``(B, 3)``. The bases span the quantal efficiencies and, for each pigment tensor flagged in
        ``derivative_of``, their derivatives by each of its components (so a gradient through the coefficients
        is exact)."""
        n_deriv = sum(int(t.shape[-1]) if t.ndim == 2 else 1 for t, f in zip((od, mac, shift), derivative_of) if f)
        b, n, n_wl = od.shape[0], self.n_cones, self.wavelengths_nm.numel()
        check_memory(
            OBSERVER_QE_BYTES_PER_ELEMENT * b * n * n_wl * (1 + n_deriv),
            f"ConeMosaicSampling's quantal efficiencies of {b} observers ({n} cones x {n_wl} wavelengths"
            + (f", with {n_deriv} derivative blocks" if n_deriv else "")
            + ")",
            "pass fewer observers (images) at a time, or use fewer cones or wavelengths",
            device=self.wavelengths_nm.device,
        )
        primals = (od, mac, shift)
        qe = self._observer_rows(*primals)
        derivatives = []
        for i, flag in enumerate(derivative_of):
            if not flag:
                continue
            width = primals[i].shape[-1] if primals[i].ndim == 2 else 1
            for j in range(width):
                tangents = [torch.zeros_like(t) for t in primals]
                if primals[i].ndim == 2:
                    tangents[i][:, j] = 1
                else:
                    tangents[i].fill_(1)
                with forward_ad.dual_level():  # forward-mode: the derivative autograd takes through the coefficients
                    duals = [forward_ad.make_dual(p, tg) for p, tg in zip(primals, tangents)]
                    derivatives.append(forward_ad.unpack_dual(self._observer_rows(*duals)).tangent)
        vectors = []
        for c in range(3):
            idx = self._type_index(c)
            v, r = _span_basis([qe[:, idx]] + [d[:, idx] for d in derivatives], self.qe_rank_tolerance)
            # each observer keeps only its own rank (zero rows beyond it): its result does not depend on its batch
            vectors.append(v * (torch.arange(n_wl, device=v.device)[None, :, None] < r[:, None, None]))
        rank = max(int((v.abs().sum(-1) > 0).sum(-1).max()) for v in vectors)
        basis = torch.stack([v[:, :rank] for v in vectors], 1)  # (B, 3, R, L)
        coeff = self._project(qe, basis)
        errors = qe.new_zeros(b, 3)
        for c in range(3):
            idx = self._type_index(c)
            if idx.numel():
                rows = qe[:, idx]
                resid = rows - coeff[:, idx] @ basis[:, c]
                errors[:, c] = torch.linalg.vector_norm(resid, dim=(1, 2)) / torch.linalg.vector_norm(rows, dim=(1, 2))
        return coeff, basis, rank, errors

    def _make_qe_learnable(self):
        """:meth:`_make_qe` for learnable pigments: the basis also spans the derivatives by each learnable one."""
        od, mac, shift = (t.detach() for t in self._pigments())
        flags = tuple(t.requires_grad for t in self._pigments())
        coeff, basis, rank, errors = self._lowrank_qe(od[None], mac[None], shift[None], derivative_of=flags)
        return coeff[0], basis[0], rank, tuple(float(e) for e in errors[0].tolist())

    def observer_qe_factors(self, *, peak_optical_density, macular_peak_density, lambda_max_shift_nm):
        r"""Low-rank quantal efficiencies of ``B`` individual observers on this mosaic (one per image: the front
        end's :class:`~retinatorch.augmentation.RandomObserver`).

        Each observer ``b`` has its own foveal peak optical densities, macular peak density and absorbance shifts,
        so its quantal efficiencies :math:`q_{b,n}(\lambda)` (:mod:`retinatorch.mosaic.pigment`) get their own
        per-type basis :math:`v_{b,c,r}(\lambda)` and coefficients :math:`a_{b,n,r}` with the sampler's
        ``qe_rank_tolerance``; the excitations follow as for one observer, with ``coefficients=`` in
        :meth:`excitations_from_reduced`. Arguments that require grad get an exact gradient through the
        coefficients (the bases then also span the derivatives, as for learnable pigments).

        Args:
            peak_optical_density: ``(B, 3)`` foveal L, M, S peak optical densities (>= 0).
            macular_peak_density: ``(B,)`` foveal macular peak densities (>= 0).
            lambda_max_shift_nm: ``(B, 3)`` absorbance shifts, nm.

        Returns:
            :class:`ObserverQEFactors` ``(coefficients (B, N, R), basis (B, 3, R, L), rank, relative_error (B, 3))``.

        Raises:
            ValueError: wrong shapes, negative or non-finite values; the memory estimate exceeds the limit.
        """
        dev = self.wavelengths_nm.device
        od = _checks.as_tensor(peak_optical_density, "peak_optical_density", dtype=torch.float64, device=dev)
        mac = _checks.as_tensor(macular_peak_density, "macular_peak_density", dtype=torch.float64, device=dev)
        shift = _checks.as_tensor(lambda_max_shift_nm, "lambda_max_shift_nm", dtype=torch.float64, device=dev)
        b = mac.shape[0] if mac.ndim == 1 else -1
        for name, t, shape in (
            ("peak_optical_density", od, (b, 3)),
            ("macular_peak_density", mac, (b,)),
            ("lambda_max_shift_nm", shift, (b, 3)),
        ):
            if b < 0 or tuple(t.shape) != shape:
                raise ValueError(
                    f"{name} must be {'(B, 3)' if len(shape) == 2 else '(B,)'} with the same B for all three "
                    f"(macular_peak_density {tuple(mac.shape)}), got shape {tuple(t.shape)}"
                )
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} must be finite")
        for name, t in (("peak_optical_density", od), ("macular_peak_density", mac)):
            if bool((t < 0).any()):
                raise ValueError(f"{name} must be >= 0 (a density cannot be negative), got {float(t.min()):g}")
        flags = tuple(bool(t.requires_grad) and torch.is_grad_enabled() for t in (od, mac, shift))
        own_od, own_mac, own_shift = (t.detach().to(dev, torch.float64) for t in self._pigments())
        own = (od == own_od).all(-1) & (mac == own_mac) & (shift == own_shift).all(-1)
        if any(flags) or self._pigments_learn():
            own = torch.zeros_like(own)  # gradients: every observer through its own (derivative-spanning) basis
        own_coeff, own_basis, own_rank, own_errors = self._qe_cached()
        others = torch.nonzero(~own).flatten()
        if others.numel() == 0:  # the sampler's own observer (p = 0, or batch_prob False): its own factors, exactly
            errors = torch.tensor(own_errors, dtype=torch.float64, device=dev).expand(b, 3)
            return ObserverQEFactors(
                own_coeff.expand(b, -1, -1), own_basis.expand(b, -1, -1, -1), own_rank, errors.clone()
            )
        with torch.no_grad():
            coeff, basis, rank, errors = self._lowrank_qe(
                od[others].detach(), mac[others].detach(), shift[others].detach(), flags
            )
        if any(flags):
            coeff = self._project(self._observer_rows(od[others], mac[others], shift[others]), basis)
        if others.numel() == b:
            return ObserverQEFactors(coeff, basis, rank, errors)
        r = max(rank, own_rank)  # a mixed batch: the sampler's own factors where they apply, zero-padded to one rank
        n_wl = self.wavelengths_nm.numel()
        all_coeff = own_coeff.new_zeros(b, self.n_cones, r)
        all_basis = own_basis.new_zeros(b, 3, r, n_wl)
        all_errors = torch.tensor(own_errors, dtype=torch.float64, device=dev).expand(b, 3).clone()
        all_coeff[:, :, :own_rank] = own_coeff
        all_basis[:, :, :own_rank] = own_basis
        all_coeff[others] = nn.functional.pad(coeff, (0, r - rank))
        all_basis[others] = nn.functional.pad(basis, (0, 0, 0, r - rank))
        all_errors[others] = errors
        return ObserverQEFactors(all_coeff, all_basis, r, all_errors)

    def _disk_cached_qe(self):
        """:meth:`_make_qe` through the on-disk cache (:mod:`retinatorch.diskcache`): its SVDs cost about 0.5 s on
        50,000 cones."""
        inputs = dict(
            algorithm=SAMPLING_ALGORITHM_VERSION,
            wavelengths_nm=self.wavelengths_nm,
            cone_types=self.cone_types,
            eccentricity_deg=self.eccentricity_deg,
            options=(self.vary_outer_segment, self.vary_macular, self.qe_rank_tolerance),
            pigments=self._pigments(),
        )

        def build():
            coeff, basis, rank, errors = self._make_qe()
            return {"coeff": coeff, "basis": basis, "rank": torch.tensor(rank), "errors": torch.tensor(errors)}

        v = diskcache.cached("qe", inputs, build)
        dev = self.wavelengths_nm.device
        errors = tuple(float(e) for e in v["errors"].tolist())
        return v["coeff"].to(dev), v["basis"].to(dev), int(v["rank"]), errors

    def _pigment_arguments(self) -> dict:
        """The pigment tensors as :func:`quantal_efficiency` arguments (None where they hold the defaults, so the
        standard observer keeps its exact tables; detached, on the CPU)."""
        out = {}
        for name, t in zip(PIGMENT_LEARNABLE, self._pigments()):
            t = t.detach().cpu()
            default = torch.as_tensor(getattr(PIGMENT, name), dtype=torch.float64)
            out[name] = None if torch.equal(t, default) else t
        return out

    def _make_qe(self):
        """Per-type low-rank quantal efficiency: coefficients ``(N, R)``, basis ``(3, R, L)``, rank, residuals."""
        dev = self.wavelengths_nm.device
        wl = self.wavelengths_nm.detach().cpu()
        types = self.cone_types.detach().cpu()
        qe = quantal_efficiency(
            wl,
            types,
            self.eccentricity_deg.detach().cpu(),
            vary_outer_segment=self.vary_outer_segment,
            vary_macular=self.vary_macular,
            **self._pigment_arguments(),
        )
        tol = self.qe_rank_tolerance
        factors, bases, errors = [], [], []
        for c in range(3):
            rows = qe[types == c]
            if rows.shape[0] == 0:
                factors.append(torch.zeros(0, 1, dtype=torch.float64))
                bases.append(torch.zeros(1, wl.numel(), dtype=torch.float64))
                errors.append(0.0)
                continue
            u, sv, vh = torch.linalg.svd(rows, full_matrices=False)
            total = float((sv**2).sum())
            resid = torch.sqrt(torch.clamp(total - torch.cumsum(sv**2, 0), min=0) / max(total, 1e-300))
            r = int(torch.nonzero(resid <= tol)[0]) + 1 if bool((resid <= tol).any()) else sv.numel()
            factors.append(u[:, :r] * sv[:r])
            bases.append(vh[:r])
            errors.append(float(torch.linalg.norm(rows - factors[-1] @ bases[-1]) / torch.linalg.norm(rows)))
        rank = max(b.shape[0] for b in bases)
        coeff = torch.zeros(types.numel(), rank, dtype=torch.float64)
        basis = torch.zeros(3, rank, wl.numel(), dtype=torch.float64)
        for c in range(3):
            coeff[types == c, : factors[c].shape[1]] = factors[c]
            basis[c, : bases[c].shape[0]] = bases[c]
        return coeff.to(dev), basis.to(dev), rank, tuple(errors)

    @property
    def qe_coefficients(self) -> torch.Tensor:
        """``(N, R)`` per-cone coefficients of the low-rank quantal efficiency (module docstring)."""
        return self._qe_factors()[0]

    @property
    def qe_basis(self) -> torch.Tensor:
        """``(3, R, L)`` per-type spectral basis v_cr(λ) of the low-rank quantal efficiency (no gradient)."""
        return self._qe_cached()[1]

    @property
    def qe_rank(self) -> int:
        """R, the largest per-type rank (rows beyond a type's own rank are zero)."""
        return self._qe_cached()[2]

    @property
    def qe_lowrank_relative_error(self) -> tuple:
        """Achieved relative Frobenius residual of the low-rank factors, per cone type."""
        return self._qe_cached()[3]

    def _points(self):
        """Aperture sample points: offsets ``(P, 2)`` deg, owner ``(P,)``, weights ``(P,)``, on the buffers' device."""

        def build():
            ecc = self.eccentricity_deg.detach().cpu().numpy()
            um_per_deg = mm_per_deg(ecc) * 1e3
            diam = self.aperture_diameter_um.detach().cpu().numpy()
            dev = self.positions_deg.device

            def points():
                offsets, owner, weights = aperture_points(
                    diam / um_per_deg, self.pixel_size_deg, self.aperture, self.params
                )
                return {"o": torch.as_tensor(offsets), "w": torch.as_tensor(owner), "g": torch.as_tensor(weights)}

            v = diskcache.cached("points", self._geometry_inputs(), points)
            return v["o"].to(dev), v["w"].to(dev), v["g"].to(dev)

        return self._derived.get(
            "points",
            (self.positions_deg, self.aperture_diameter_um),
            build,
            key=(self.pixel_size_deg, self.aperture, self.params),
        )

    @property
    def point_offsets_deg(self) -> torch.Tensor:
        return self._points()[0]

    @property
    def point_owner(self) -> torch.Tensor:
        return self._points()[1]

    @property
    def point_weight(self) -> torch.Tensor:
        return self._points()[2]

    def _type_index(self, c: int) -> torch.Tensor:
        return self._derived.get(f"type{c}", (self.cone_types,), lambda: torch.nonzero(self.cone_types == c).flatten())

    def _csr(self, h: int, w: int):
        """The CSR sampling matrices for an ``(H, W)`` image (kept until a buffer changes)."""
        return self._derived.get(
            "csr",
            (self.positions_deg, self.aperture_diameter_um, self.cone_types),
            lambda: self._disk_cached_csr(h, w),
            key=(h, w, self.pixel_size_deg, self.aperture, self.image_center_deg, self.params),
        )

    def _geometry_inputs(self) -> dict:
        """Everything the aperture points and the sampling matrices depend on (the on-disk cache key)."""
        return dict(
            algorithm=SAMPLING_ALGORITHM_VERSION,
            positions_deg=self.positions_deg,
            aperture_diameter_um=self.aperture_diameter_um,
            eccentricity_deg=self.eccentricity_deg,
            cone_types=self.cone_types,
            pixel_size_deg=self.pixel_size_deg,
            aperture=self.aperture,
            params=self.params,
        )

    def _disk_cached_csr(self, h: int, w: int):
        """:meth:`_build_csr`, through the on-disk cache (:mod:`retinatorch.diskcache`)."""

        def build():
            return {
                f"{name}{c}": t for c, triplet in enumerate(self._build_csr(h, w)) for name, t in zip("rcv", triplet)
            }

        inputs = dict(self._geometry_inputs(), image_size=(h, w), image_center_deg=self.image_center_deg)
        v = diskcache.cached("csr", inputs, build)
        dev = self.positions_deg.device
        return [tuple(v[f"{name}{c}"].to(dev) for name in "rcv") for c in range(3)]

    # ------------------------------------------------------------------ geometry
    @property
    def n_cones(self) -> int:
        return self.positions_deg.shape[0]

    @property
    def quantal_efficiency(self) -> torch.Tensor:
        """Full per-cone quantal efficiency ``(N, L)`` (float64; what the low-rank factors approximate;
        differentiable in learnable pigments)."""
        if self._pigments_learn():
            od, mac, shift = self._pigments()
            return self._observer_rows(od[None], mac[None], shift[None])[0]
        return quantal_efficiency(
            self.wavelengths_nm,
            self.cone_types,
            self.eccentricity_deg,
            vary_outer_segment=self.vary_outer_segment,
            vary_macular=self.vary_macular,
            **{
                k: (None if v is None else v.to(self.wavelengths_nm.device))
                for k, v in self._pigment_arguments().items()
            },
        )

    def _pixel_coordinates(self, points_deg: torch.Tensor, h: int, w: int):
        return pixel_coordinates(points_deg, (h, w), self.pixel_size_deg, self.image_center_deg)

    def check_eye_positions(
        self, eye_positions_deg: torch.Tensor, image_size, *, room_px=(0.0, 0.0), remedy: str | None = None
    ) -> None:
        """Raise the ValueError of the moving path where an eye position moves a cone's aperture off an ``(H, W)``
        image and the room around it (a data-dependent check: skipped with the input checks off,
        :func:`retinatorch.set_input_checks`).

        Args:
            eye_positions_deg: ``(..., 2)`` eye positions (x, y), degrees: a cone at ``p`` samples the image at
                ``p + e``.
            image_size: ``(H, W)``.
            room_px: ``(rows, columns)`` beyond each side of the image where the caller's retinal image is also
                defined (a padded one, as :meth:`retinatorch.FrontEnd.eye_room_px`); 0 for this sampler's own path,
                which reads the given image only.
            remedy: what the message names to enlarge the room, if anything can.
        """
        h, w = image_size
        if not _checks.input_checks_enabled():
            return
        e = eye_positions_deg.detach().reshape(-1, 2).to(torch.float64)
        if e.shape[0] == 0:
            return
        pts = (self.positions_deg[self.point_owner] + self.point_offsets_deg).to(torch.float64)
        row, col = self._pixel_coordinates(pts, h, w)
        a = self.pixel_size_deg
        corners_row = torch.stack([row.min() - e[:, 1].max() / a, row.max() - e[:, 1].min() / a])
        corners_col = torch.stack([col.min() + e[:, 0].min() / a, col.max() + e[:, 0].max() / a])
        eps = 1e-9
        mr, mc = (float(v) for v in room_px)
        if bool(
            corners_row[0] < -mr - eps
            or corners_row[1] > h - 1 + mr + eps
            or corners_col[0] < -mc - eps
            or corners_col[1] > w - 1 + mc + eps
        ):
            ext_x, ext_y = (w - 1 + 2 * mc) * a / 2, (h - 1 + 2 * mr) * a / 2
            room = f" and its room of {mr:.4g} x {mc:.4g} pixels (rows x columns) on each side" if mr or mc else ""
            raise ValueError(
                f"eye positions up to x in [{float(e[:, 0].min()):.4g}, {float(e[:, 0].max()):.4g}], y in "
                f"[{float(e[:, 1].min()):.4g}, {float(e[:, 1].max()):.4g}] deg move cones (with their apertures) off "
                f"the {h}x{w} image{room}, which span x in [{self.image_center_deg[0] - ext_x:.4g}, "
                f"{self.image_center_deg[0] + ext_x:.4g}] and y in [{self.image_center_deg[1] - ext_y:.4g}, "
                f"{self.image_center_deg[1] + ext_y:.4g}] deg (pixel centres): use a larger image, a smaller mosaic, "
                "smaller eye movements" + (f" or more room ({remedy})" if remedy else "")
            )

    def _check_inside(self, row, col, h, w):
        if not _checks.input_checks_enabled():  # a data-dependent check (eye positions): reads the device
            return
        eps = 1e-9
        bad = (row < -eps) | (row > h - 1 + eps) | (col < -eps) | (col > w - 1 + eps)
        if bool(bad.any()):
            outside = bad.reshape(-1, self.point_owner.numel()).any(0)  # per aperture point, any frame
            n_bad = int(torch.unique(self.point_owner[outside]).numel())
            ext_x = (w - 1) * self.pixel_size_deg / 2
            ext_y = (h - 1) * self.pixel_size_deg / 2
            raise ValueError(
                f"{n_bad} cones (with their apertures) fall outside the {h}x{w} image, whose pixel centres span "
                f"x in [{self.image_center_deg[0] - ext_x:.4g}, {self.image_center_deg[0] + ext_x:.4g}] and "
                f"y in [{self.image_center_deg[1] - ext_y:.4g}, {self.image_center_deg[1] + ext_y:.4g}] deg; "
                f"the mosaic spans {self.mosaic.size_deg} deg around {self.mosaic.center_deg}: use a larger "
                "image or a smaller mosaic"
            )

    def _build_csr(self, h: int, w: int):
        """One CSR matrix (cones of the type × pixels) per cone type, as (crow, col, values) triplets."""
        pts = self.positions_deg[self.point_owner] + self.point_offsets_deg
        row, col = self._pixel_coordinates(pts, h, w)
        self._check_inside(row, col, h, w)
        local = torch.empty(self.n_cones, dtype=torch.long, device=self.cone_types.device)
        out = []
        for c in range(3):
            idx = torch.nonzero(self.cone_types == c).flatten()
            local[idx] = torch.arange(idx.numel(), device=idx.device)
            sel = torch.nonzero(self.cone_types[self.point_owner] == c).flatten()
            owner = local[self.point_owner[sel]]
            out.append(bilinear_sampling_csr(row[sel], col[sel], owner, self.point_weight[sel], idx.numel(), (h, w)))
        return out

    # ------------------------------------------------------------------ forward
    def _check_input(self, irradiance):
        check_irradiance(irradiance, self.wavelengths_nm.numel(), allow_negative=self.allow_negative_irradiance)

    def reduce_spectrum(self, irradiance: torch.Tensor) -> torch.Tensor:
        """``(B, L, H, W)`` -> ``(B, 3, R, H, W)``: the per-type spectral projections Σ_λ v_cr(λ) Δλ E_λ."""
        basis = (self.qe_basis * self.delta_nm).to(irradiance.dtype)
        return torch.einsum("crl,blhw->bcrhw", basis, irradiance)

    @torch.compiler.disable
    def static_sampling_tables(self, h: int, w: int, dtype: torch.dtype | None = None) -> StaticSamplingTables:
        """Everything the static sampling of an ``(H, W)`` image reads (:class:`StaticSamplingTables`), looked up at
        once: under ``torch.compile`` this call runs eagerly (the derived state is version-checked on every call,
        module :mod:`retinatorch._cache`), so the sampling itself stays inside the caller's graph.

        ``dtype``: the images' dtype, for the CSR values and ``type_weights`` (cast once and kept, not on every
        product); None keeps them in float64 (they are cast on use). ``coefficients`` stay float64."""
        triplets = self._csr(h, w)
        index = tuple(self._type_index(c) for c in range(3))
        coeff, _, rank, _ = self._qe_factors()
        scale = self.integration_time_s * self.aperture_area_m2
        weights = self._derived.get(
            "type_weights",
            (coeff, self.aperture_diameter_um, self.cone_types),
            lambda: tuple((coeff * scale[:, None])[i] for i in index),
            key=(self.integration_time_s,),
        )
        if dtype is not None and dtype != torch.float64:
            vals = tuple(v for _, _, v in triplets)
            cast = self._derived.get(
                "cast_tables",
                (*vals, *weights),
                lambda: (tuple(v.to(dtype) for v in vals), tuple(t.to(dtype) for t in weights)),
                key=(dtype, h, w),
            )
            triplets = [(crow, col, v) for (crow, col, _), v in zip(triplets, cast[0])]
            weights = cast[1]
        order = self._derived.get("type_order", (self.cone_types,), lambda: _type_order(index, self.n_cones))
        return StaticSamplingTables(tuple(triplets), index, coeff, scale, rank, (h, w), None, weights, order)

    def _sample_static(self, reduced: torch.Tensor, tables: StaticSamplingTables) -> torch.Tensor:
        b, c, r, h, w = reduced.shape
        n = self.n_cones if tables.n_cones is None else tables.n_cones
        parts, where = [], []
        for k, (crow, col, val) in enumerate(tables.csr):
            idx = tables.cone_index[k]
            if idx.numel() == 0:
                continue
            dense = _pixel_major(reduced[:, k])  # (HW, B·R): this type's images only
            parts.append(csr_matmul(crow, col, val, dense, idx.numel()))  # (N_c, B·R)
            where.append(idx)
        if not parts:
            return reduced.new_zeros(b, n, r)
        z = torch.cat(parts)  # (sum N_c, B·R) in type order
        order = self._cone_order(tables, n)
        if order is not None:  # every cone has a type: one gather into cone order (not one full copy per type)
            z = z[order.to(z.device)]
        else:
            z = z.new_zeros(n, b * r).index_copy(0, torch.cat(where).to(z.device), z)
        return z.reshape(n, b, r).permute(1, 0, 2)  # (B, N, R)

    @staticmethod
    def _cone_order(tables: StaticSamplingTables, n: int) -> torch.Tensor | None:
        """Each cone's row among the types' rows stacked in type order (``tables.type_order``, else formed here),
        or None when some cone has no type."""
        if tables.type_order is not None:
            return tables.type_order
        return _type_order(tables.cone_index, n)

    def _excitations_static(self, per_type: list, tables: StaticSamplingTables) -> torch.Tensor:
        """``(B, N)`` excitations of static reduced images, each type's own ``(B, R_c, H, W)`` (``per_type``, R_c at
        most the tables' rank), with the tables' coefficients: each type's ``(N_c, B, R_c)`` samples are combined
        with its cones' coefficients times the scale (``tables.type_weights``) as R_c fused multiply-adds on
        contiguous rows, before the cones are put in order (so the reorder moves ``(N, B)``, not ``(N, B·R)``)."""
        ref = next(x for x in per_type if x is not None)
        b = ref.shape[0]
        n = self.n_cones if tables.n_cones is None else tables.n_cones
        dev, dt = ref.device, ref.dtype
        weights = tables.type_weights
        if weights is None:
            scale = torch.as_tensor(tables.scale, dtype=tables.coefficients.dtype, device=tables.coefficients.device)
            full = tables.coefficients * (scale.reshape(-1, 1) if scale.ndim else scale)
            weights = tuple(full[i] for i in tables.cone_index)
        parts = []
        for k, (crow, col, val) in enumerate(tables.csr):
            m, images = tables.cone_index[k].numel(), per_type[k]
            if m == 0:
                continue
            r = images.shape[1]
            z = csr_matmul(crow, col, val, _pixel_major(images), m).view(m, b, r)  # (N_c, B, R_c)
            wk = weights[k][:, :r].to(device=dev, dtype=dt)  # (N_c, R_c)
            e = z[..., 0] * wk[:, :1]
            for j in range(1, r):
                e = e.addcmul(z[..., j], wk[:, j : j + 1])
            parts.append(e)  # (N_c, B)
        if not parts:
            return ref.new_zeros(b, n)
        e = torch.cat(parts)  # (sum N_c, B) in type order
        order = self._cone_order(tables, n)
        if order is not None:  # every cone has a type: one gather into cone order, transposed on the way
            return e.T[:, order.to(dev)]
        where = torch.cat(tables.cone_index).to(dev)
        return e.new_zeros(n, b).index_copy(0, where, e).T.contiguous()

    def excitations_from_planes(
        self, planes: torch.Tensor, type_ranks, *, tables: StaticSamplingTables | None = None
    ) -> torch.Tensor:
        """Noise-free excitations ``(B, N)`` of static reduced images given per cone type at its own rank.

        As :meth:`excitations_from_reduced` of images ``(B, 3, R, H, W)`` whose type-``c`` images beyond
        ``type_ranks[c]`` are not needed because its cones' coefficients there are zero: ``planes`` holds only
        the ones used, type by type (``planes[:, :R_L]`` the L cones' ranks 0..R_L-1, then M's, then S's), so a
        caller computes ``sum(type_ranks)`` images instead of 3R (the front end's static path,
        :attr:`~retinatorch.FrontEnd.qe_rank_choice`). Each type's cones use the first R_c of the tables'
        coefficients.

        Args:
            planes: ``(B, R_L + R_M + R_S, H, W)``.
            type_ranks: ``(R_L, R_M, R_S)`` non-negative ints, each at most the tables' rank; 0 only for a type
                without cones.
            tables: :meth:`static_sampling_tables` for the image size (looked up when None).

        Returns:
            ``(B, N)`` in ``planes``' dtype.
        """
        _checks.check_tensor(planes, "planes")
        ranks = tuple(int(v) for v in type_ranks) if isinstance(type_ranks, (tuple, list)) else None
        if ranks is None or len(ranks) != 3 or any(v < 0 for v in ranks):
            raise ValueError(f"type_ranks must be 3 non-negative ints (R_L, R_M, R_S), got {type_ranks!r}")
        if planes.ndim != 4 or planes.shape[1] != sum(ranks):
            raise ValueError(
                f"planes must be (B, {sum(ranks)}, H, W) (R_L + R_M + R_S = {ranks}), got shape {tuple(planes.shape)}"
            )
        if tables is None:
            tables = self.static_sampling_tables(*planes.shape[-2:])
        if tuple(tables.image_size) != planes.shape[-2:]:
            raise ValueError(
                f"tables are for {tables.image_size[0]}x{tables.image_size[1]} images, got planes of shape "
                f"{tuple(planes.shape)}"
            )
        for c, (v, idx) in enumerate(zip(ranks, tables.cone_index)):
            if v > tables.rank or (v == 0 and idx.numel() > 0):
                raise ValueError(
                    f"type_ranks[{c}] must be in 1..{tables.rank} for a type with {idx.numel()} cones "
                    f"(0 only without cones), got {v}"
                )
        if planes.shape[0] == 0 or sum(ranks) == 0:  # (no images, or no cones): zeros, in the graph
            n = self.n_cones if tables.n_cones is None else tables.n_cones
            return planes.new_zeros(planes.shape[0], n) + planes.sum()
        offsets = [0, ranks[0], ranks[0] + ranks[1], sum(ranks)]
        per_type = [planes[:, offsets[c] : offsets[c + 1]] if ranks[c] else None for c in range(3)]
        return self._excitations_static(per_type, tables)

    def _sample_moving(self, reduced: torch.Tensor, eye_deg: torch.Tensor) -> torch.Tensor:
        b, c, r, h, w = reduced.shape
        pts = (self.positions_deg[self.point_owner] + self.point_offsets_deg).to(reduced.dtype)
        moved = pts[None] + eye_deg.to(reduced.dtype)[:, None, :]  # (B, P, 2)
        row, col = self._pixel_coordinates(moved, h, w)
        self._check_inside(row, col, h, w)
        gx = 2 * col / max(w - 1, 1) - 1
        gy = 2 * row / max(h - 1, 1) - 1
        grid = torch.stack([gx, gy], -1)  # (B, P, 2)
        types = self.cone_types[self.point_owner]
        weight = self.point_weight.to(reduced.dtype)
        out = torch.zeros(b, r, self.n_cones, dtype=reduced.dtype, device=reduced.device)
        for c in range(3):  # each point reads only its own type's R images
            sel = torch.nonzero(types == c).flatten()
            if sel.numel() == 0:
                continue
            samples = nn.functional.grid_sample(
                reduced[:, c], grid[:, sel][:, None], mode="bilinear", padding_mode="border", align_corners=True
            )[:, :, 0]  # (B, R, P_c)
            out = out.index_add(2, self.point_owner[sel], samples * weight[sel])
        return out.permute(0, 2, 1)  # (B, N, R)

    @_checks.full_precision
    def mean_excitations(self, irradiance: torch.Tensor, *, eye_positions_deg=None) -> torch.Tensor:
        """Noise-free excitations (same shapes as :meth:`forward`)."""
        self._check_input(irradiance)
        video = irradiance.ndim == 5
        b = irradiance.shape[0]
        t = irradiance.shape[1] if video else 1
        x = irradiance.reshape(b * t, *irradiance.shape[-3:])
        mean = self.excitations_from_reduced(
            self.reduce_spectrum(x), eye_positions_deg=eye_positions_deg, frames=(b, t) if video else None
        )
        return mean.reshape(b, t, self.n_cones) if video else mean

    @_checks.full_precision
    def excitations_from_reduced(
        self,
        reduced: torch.Tensor,
        *,
        eye_positions_deg=None,
        frames=None,
        tables: StaticSamplingTables | None = None,
        coefficients: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Noise-free excitations ``(B', N)`` from spectrally reduced images ``(B', 3, R, H, W)``
        (:meth:`reduce_spectrum`, or the front end's low-rank path). For videos ``frames = (B, T)`` with
        ``B' = B·T`` and eye positions ``(B, T, 2)``; else eye positions are ``(B', 2)``. ``tables`` (static
        sampling only) are :meth:`static_sampling_tables` for the image size, looked up by the caller (the front
        end does, before its compute, so that ``torch.compile`` captures the compute as one graph).
        ``coefficients``: per-image low-rank coefficients ``(B', N, R)`` (or ``(B, N, R)``, one per video) of
        individual observers (:meth:`observer_qe_factors`, whose bases reduced the images) instead of this
        sampler's own."""
        _checks.check_tensor(reduced, "reduced")
        if reduced.ndim != 5:
            raise ValueError(f"reduced must be (B, 3, R, H, W), got shape {tuple(reduced.shape)}")
        if eye_positions_deg is None and tables is None:
            tables = self.static_sampling_tables(*reduced.shape[-2:])
        if tables is not None and (eye_positions_deg is not None or tuple(tables.image_size) != reduced.shape[-2:]):
            raise ValueError(
                f"tables are for static {tables.image_size[0]}x{tables.image_size[1]} images, got reduced images of "
                f"shape {tuple(reduced.shape)}" + (" with eye positions" if eye_positions_deg is not None else "")
            )
        rank = tables.rank if tables is not None else self.qe_rank
        if coefficients is not None:
            _checks.check_tensor(coefficients, "coefficients")
            n_img = reduced.shape[0]
            per_video = frames[0] if frames is not None else n_img
            if coefficients.ndim != 3 or coefficients.shape[0] not in (n_img, per_video):
                raise ValueError(
                    f"coefficients must be (B, N, R) with B = {n_img} (one per image)"
                    + (f" or {per_video} (one per video)" if per_video != n_img else "")
                    + f", got shape {tuple(coefficients.shape)}"
                )
            if coefficients.shape[1] != self.n_cones:
                raise ValueError(f"coefficients must hold {self.n_cones} cones, got shape {tuple(coefficients.shape)}")
            rank = coefficients.shape[2]
        if reduced.shape[1] != 3 or reduced.shape[2] != rank:
            raise ValueError(
                f"reduced must be (B, 3, {rank}, H, W) (3 cone types x this sampler's rank), got shape "
                f"{tuple(reduced.shape)}"
            )
        video = frames is not None
        b, t = frames if video else (reduced.shape[0], 1)
        if eye_positions_deg is None and coefficients is None:
            return self._excitations_static(list(reduced.unbind(1)), tables)
        if eye_positions_deg is None:
            z = self._sample_static(reduced, tables)
        else:
            e = _checks.check_finite(_checks.check_tensor(eye_positions_deg, "eye_positions_deg"), "eye_positions_deg")
            expected = (b, t, 2) if video else (b, 2)
            if tuple(e.shape) not in (expected, (b, 1, 2)) and not (not video and tuple(e.shape) == (b, 1, 2)):
                raise ValueError(f"eye_positions_deg must have shape {expected}, got {tuple(e.shape)}")
            e = e.expand(b, t, 2) if e.ndim == 3 else e[:, None]
            z = self._sample_moving(reduced, e.reshape(b * t, 2))
        if tables is None:
            coeff, scale = self.qe_coefficients, self.integration_time_s * self.aperture_area_m2
        else:
            coeff, scale = tables.coefficients, tables.scale
        if coefficients is not None:
            coeff = coefficients.to(z.device)
            if coeff.shape[0] != z.shape[0]:  # one set per video, shared by its frames
                n, r = z.shape[1:]
                per_video = (z.reshape(b, t, n, r) * coeff.to(z.dtype)[:, None]).sum(-1)
                return (per_video * scale.to(z.dtype)).reshape(b * t, n)
        return (z * coeff.to(z.dtype)).sum(-1) * scale.to(z.dtype)

    @_checks.full_precision
    def forward(
        self, irradiance: torch.Tensor, *, eye_positions_deg=None, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        return self.add_noise(self.mean_excitations(irradiance, eye_positions_deg=eye_positions_deg), generator)

    def add_noise(self, mean: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Photon noise of this sampler's ``noise`` setting on noise-free excitations (module docstring)."""
        return photon_noise(mean, self.noise, generator)  # an attribute set after construction is checked too

    def extra_repr(self) -> str:
        return (
            f"N={self.n_cones}, L={self.wavelengths_nm.numel()}, pixel={self.pixel_size_deg * 60:.3g} arcmin, "
            f"t={self.integration_time_s} s, noise={self.noise!r}, qe_rank={self.qe_rank}"
        )
