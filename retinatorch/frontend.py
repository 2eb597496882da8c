r"""The composed front end: display -> optics -> cone mosaic (-> photocurrent), with a low-rank path.

A display image has spectral rank P (its primaries), and the optics and cone absorption are linear,
so the excitations follow from P × (cone types) × R effective kernels instead of L wavelength planes:

.. math::

    K_{c,r,k}(x) = F \sum_\lambda v_{c,r}(\lambda)\,\Delta\lambda\; T_\text{lens}(\lambda)\,
                   \mathrm{spd}_k(\lambda)\; \mathrm{PSF}_\lambda(x)

with :math:`F` the irradiance factor, :math:`\mathrm{spd}_k` the primaries in quanta, and
:math:`v_{c,r}` the per-type low-rank basis of the cones' quantal efficiencies (the sampler's,
``qe_lowrank_relative_error`` reports its residual). Then the reduced retinal images are
:math:`Y_{c,r} = \sum_k (r_k - \bar r_k) \circledast K_{c,r,k} + \sum_k \bar r_k \textstyle\sum K_{c,r,k} + A_{c,r}`
(:math:`r_k` the gamma-corrected linear intensities, :math:`\bar r_k` their means, which reproduces the
optics' mean padding exactly, :math:`A_{c,r}` the ambient term), sampled by the cones' apertures. The gamma
stage comes first and stays exact; per-image mean-luminance scaling is linear and applied to
:math:`r_k` and :math:`A`. With the optics' off-axis falloff :math:`R(x)`
(:meth:`~retinatorch.optics.WavefrontOptics.off_axis_factor`, applied before the PSF as in ISETBio), :math:`r_k`
becomes :math:`R\,r_k` and the ambient term the image :math:`R` convolved with the ambient's kernel (one table per
image size). At the sampler's full rank both paths run the same arithmetic in a different order, so they agree
to round-off (1e-12 in float64); the low-rank path does P forward and 3R inverse FFTs instead of L of
each. The rank R is truncated to what an error budget in Poisson standard deviations needs
(:class:`QERankChoice`, ``qe_error_budget_sd``; 0.1 SD by default in :meth:`FrontEnd.human`, 0: the full rank).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn

from . import _checks
from ._cache import DerivedCache, DerivedStateMixin
from .augmentation import (
    FrontEndAugmentation,
    RandomDisplay,
    RandomEye,
    RandomFixation,
    RandomLuminance,
    RandomObserver,
    noise_generator,
)
from .memory import check_memory
from .mosaic import ConeMosaic, ConeMosaicDefaults, ConeMosaicSampling, ConePigmentDefaults, RodMosaic, RodSampling
from .mosaic.csr_ops import csr_matmul
from .mosaic.sampling import StaticSamplingTables, window_sampling_tables
from .observer import Observer
from .optics import FieldOptics, WavefrontOptics, WavefrontOpticsDefaults
from .optics.shift import shift_phase
from .optics.wavefront_optics import irfft2_cropped
from .photocurrent import PhotocurrentODE, PhotocurrentParams
from .rgc import MidgetRGCLayer, MidgetRGCMosaic
from .scene import DisplayToSpectral
from .spectral import wavelengths_nm as _grid

__all__ = [
    "FrontEnd",
    "FrontEndDefaults",
    "ReceptorResponses",
    "ZoneWindow",
    "QERankChoice",
    "TOLERANCE_TABLE",
    "LINEAR_PHOTOCURRENT_ERROR_COEFFICIENT",
]


@dataclass(frozen=True)
class FrontEndDefaults:
    """The defaults of :meth:`FrontEnd.human` that belong to no single stage (the stages' own defaults live in
    their dataclasses: :class:`~retinatorch.optics.WavefrontOpticsDefaults`, ...)."""

    display: str = "natural"
    wavelength_range_nm: tuple = (400.0, 700.0)
    wavelength_step_nm: float = 10.0
    #: ``zone_spacing_deg="auto"``: the candidate spacings (coarse to fine), the dense reference's spacing, the
    #: criterion (largest |z|, Poisson SDs), and the probe (dead-leaves images: how many, their seed)
    auto_zone_spacings_deg: tuple = (4.0, 2.0, 1.0)
    auto_zone_reference_deg: float = 0.5
    auto_zone_criterion_z: float = 1.0
    auto_zone_probe_images: int = 2
    auto_zone_probe_seed: int = 0
    #: the quantal efficiency's low-rank truncation error budget, Poisson SDs at the mosaic's mean excitation of
    #: the display's white (:class:`QERankChoice`): 0.1 keeps ranks 3, 3 and 2 (L, M, S) over a 4° standard mosaic
    #: at 5 ms, instead of the 6 of ``qe_rank_tolerance=1e-6``
    qe_error_budget_sd: float = 0.1
    #: the room the retinal image extends beyond each side of the image for eye movements when ``eye_room_deg`` is
    #: None: the larger of a fraction of the image's size along that axis (ISETBio pads the optical image by 1/8 of
    #: its size on each side, ``oiPadParams``: padSize = imSize/8, padValue 'mean photons') and a floor in degrees.
    #: The floor holds fixational paths of seconds: ISETBio-like paths (rt.FixationalEyeMovements) of 0.2 s reached
    #: 10.9 arcmin (400 paths) and of 1 s up to 0.30 deg (24 paths), beyond the 7.5 arcmin of 1/8 of a 1 deg image. Room
    #: costs nothing until a path uses it (the FFT grid is sized by the largest shift of the call)
    eye_room_fraction: float = 0.125
    eye_room_min_deg: float = 0.5
    #: ``FrontEnd.human`` with zones: build only the zones that reach a cone of the mosaic (the others weigh exactly
    #: zero on every cone; issue #27 §5)
    prune_zones: bool = True


DEFAULTS = FrontEndDefaults()

#: Largest error of the linearised photocurrent, in units of the dark current per squared contrast,
#: measured against the ODE for ±c steps (c <= 0.3) on 1e2-1e5 R*/s backgrounds, foveal and peripheral
#: parameters (worst: 0.42, peripheral at 1e5 R*/s); rounded up.
LINEAR_PHOTOCURRENT_ERROR_COEFFICIENT = 0.5
#: Exponential-integrator configurations by tolerance (fraction of the dark current), from
#: ``benchmarks/photocurrent.py``: one fixed step per ms stays within 0.12%, adaptive substeps within 0.05%.
PHOTOCURRENT_FIXED_STEP_TOLERANCE = 2e-3

#: Cheapest optics configuration meeting a relative-error tolerance per image: (tolerance, wavelength step nm, PSF
#: radius factor in λ/p). Measured by ``benchmarks/tolerance.py`` (``benchmarks/results/tolerance.md``) on the varied
#: image set ``benchmarks/images`` (photographs, faces, text, edges) at 128² over 2° (0.94 arcmin pixels), natural
#: display, standard human 3 mm, against float64 / 0.5 nm / radius 128 λ/p (itself converged to 2.7e-4): the worst
#: image's :func:`~retinatorch.excitation_errors` ``relative`` (max |Δ| over a type's cones / that image's mean
#: excitation of the type) is below the level: 1.43%, 0.92%, 0.55%, 0.44%, 0.13%. "Cheapest" is the smallest FFT
#: grid (the fast path's time does not depend on the number of wavelengths). 10 and 20 nm grids meet no level below
#: 2.5% per image: the natural display's spectra on them differ from the fine grid's, the S cones most.
TOLERANCE_TABLE = (
    (2e-2, 5.0, 4.0),
    (1.2e-2, 5.0, 8.0),
    (7e-3, 5.0, 16.0),
    (5e-3, 1.0, 16.0),
    (2e-3, 1.0, 64.0),
)


def _config_for(tolerance: float):
    for tol, step, radius in TOLERANCE_TABLE:
        if tolerance >= tol:
            return step, radius
    raise ValueError(
        f"tolerance={tolerance:g} is below the smallest measured error ({TOLERANCE_TABLE[-1][0]:g}); "
        "build the stages by hand for tighter accuracy"
    )


def _differ(a, b) -> bool:
    """Whether two ``(x, y)`` positions (degrees) differ beyond round-off."""
    return any(abs(float(u) - float(v)) > 1e-9 * max(1.0, abs(float(u))) for u, v in zip(a, b))


def _check_convolution_memory(lin, n_kernels: int, padded_size, what: str) -> None:
    """The memory of a low-rank convolution (:meth:`FrontEnd._convolve_kernels`) of ``lin`` ``(B, P, H, W)`` with
    ``n_kernels`` kernels per primary, checked before it is spent: the padded images and their spectra, the
    per-kernel products, and the kernel spectra."""
    b, p = lin.shape[:2]
    hp, wp = padded_size
    check_memory(
        hp * wp * lin.element_size() * (b * (2 * p + n_kernels) + 2 * n_kernels * p),
        f"FrontEnd's {what} ({b} images x {p} primaries x {n_kernels} kernels x {hp}x{wp} padded pixels, {lin.dtype})",
        "pass fewer images at a time, or smaller images",
        device=lin.device,
    )


#: the memory a batch of optics zones' stacked windows may take in the zoned low-rank path (bytes)
_ZONE_BATCH_BYTES = 1 << 29


#: on the CPU the static low-rank path runs its images in chunks whose product spectra (one per reduced image
#: computed) take at most this many
#: bytes (the transforms then work in cache: 1.7x faster for 8 images at 256² than the whole batch at once); on
#: other devices the batch goes at once
_CPU_CHUNK_BYTES = 1 << 23


def _images_per_chunk(rgb: torch.Tensor, n_kernels: int, padded_size) -> int:
    """How many images the static and moving-eye low-rank paths take at a time, for ``n_kernels`` kernel spectra
    on the ``(Hp, Wp)`` grid (:data:`_CPU_CHUNK_BYTES`)."""
    if rgb.device.type != "cpu":
        return max(rgb.shape[0], 1)
    hp, wp = padded_size
    per_image = n_kernels * hp * (wp // 2 + 1) * 2 * rgb.element_size()
    return max(1, _CPU_CHUNK_BYTES // per_image)


def _image_spectrum(lin, padding: str, padded_size) -> tuple:
    """``(rfft2 of the padded images (B, P, F1, F2), their means (B, P, 1, 1) or None)``: the forward half of
    :meth:`FrontEnd._convolve_kernels`."""
    b, p, h, w = lin.shape
    hp, wp = padded_size
    mu = lin.mean(dim=(-2, -1), keepdim=True) if padding == "mean" else None  # (B, P, 1, 1)
    x = lin - mu if mu is not None else lin
    return torch.fft.rfft2(nn.functional.pad(x, (0, wp - w, 0, hp - h))), mu


def _primary_products(xf: torch.Tensor, otf: torch.Tensor) -> torch.Tensor:
    """``Σ_p xf_p · otf_{o,p}``: image spectra ``(..., P, F1, F2)`` times kernel spectra ``(..., O, P, F1, F2)``
    (leading dimensions broadcast) summed over the few primaries -> ``(..., O, F1, F2)``, as fused multiply-adds
    in place (2.8x faster than out-of-place; an einsum was 11x slower)."""
    xf = xf.unsqueeze(-4)  # (..., 1, P, F1, F2)
    spec = xf[..., 0, :, :] * otf[..., 0, :, :]
    for k in range(1, xf.shape[-3]):
        spec.addcmul_(xf[..., k, :, :], otf[..., k, :, :])
    return spec


class LowRankTables(NamedTuple):
    """What :meth:`FrontEnd.lowrank_tables` returns for one image size and dtype.

    Attributes:
        otf: ``(3R, P, F1, F2)`` the effective kernels' spectra on the padded grid.
        sums: ``(3R, P)`` the kernels' sums.
        const: ``(1, 3R)`` the ambient term (zero with the off-axis falloff, whose ambient is ``ambient_image``).
        sampling: the sampler's :class:`~retinatorch.mosaic.sampling.StaticSamplingTables`.
        padded_size: ``(Hp, Wp)`` the optics' FFT grid for the image size.
        off_axis: ``(H, W)`` the optics' off-axis factor the linear intensities are multiplied by before the
            kernels (:meth:`~retinatorch.optics.WavefrontOptics.off_axis_factor`), or None when it is off.
        ambient_image: ``(1, 3R, H, W)`` the ambient light's reduced images with the falloff (the falloff
            makes it non-uniform, then blurred), or None when it is off.
    """

    otf: torch.Tensor
    sums: torch.Tensor
    const: torch.Tensor
    sampling: StaticSamplingTables
    padded_size: tuple
    off_axis: torch.Tensor | None = None
    ambient_image: torch.Tensor | None = None


class ZoneWindow(NamedTuple):
    """Where one optics zone of a zoned front end is computed (:meth:`FrontEnd.zone_windows`).

    Attributes:
        zone: the zone's index k.
        cones: ``(N_k,)`` the cones its merging weight reaches (weight > 0), among the sampler's N.
        weights: ``(N_k,)`` their weights on the zone (float64).
        output_box: ``(r0, r1, c0, c1)`` rows ``r0:r1`` and columns ``c0:c1`` of the image the cones read
            (their aperture points' bilinear pixels).
        input_box: the output box grown by the zone's PSF half-width on each side, clipped to the image: every
            pixel whose light reaches the output box (beyond the image the optics' padding holds).
        sampling: the cones' :class:`~retinatorch.mosaic.sampling.StaticSamplingTables` on the output box
            (:func:`~retinatorch.mosaic.sampling.window_sampling_tables`).
    """

    zone: int
    cones: torch.Tensor
    weights: torch.Tensor
    output_box: tuple
    input_box: tuple
    sampling: StaticSamplingTables


class _ZoneBatch(NamedTuple):
    """Zones convolved together by the zoned low-rank path (:meth:`FrontEnd._zone_batches`): their windows
    ``(Hw, Ww)`` (the largest input box) at the corners of one ``(Hp, Wp)`` FFT grid, their kernels padded to one
    odd size, and one CSR sampling matrix whose columns are the ``(zone, cone type, Hw, Ww)`` window pixels and
    whose rows are (zone, cone) pairs: each row's cone, merging weight, zone slot, cone type and row sum."""

    windows: tuple
    window_size: tuple
    kernel_px: int
    grid: tuple
    csr: tuple
    row_cone: torch.Tensor
    row_weight: torch.Tensor
    row_slot: torch.Tensor
    row_type: torch.Tensor
    row_sum: torch.Tensor


class QERankChoice(NamedTuple):
    r"""The quantal-efficiency rank the low-rank path uses, chosen from an error budget in photon-noise units
    (:attr:`FrontEnd.qe_rank_choice`).

    The per-cone quantal efficiency :math:`q_n(\lambda)` is approximated by its rank-:math:`R` projection
    :math:`q_n^R = \sum_{r<R} a_{nr} v_{c r}` (:class:`~retinatorch.mosaic.ConeMosaicSampling`). For any image
    the display can show, the spectral irradiance at a cone is at most the reference field's
    :math:`W(\lambda)` at every wavelength (the PSF is non-negative with unit sum, and every primary at most at
    full drive), so the error of cone :math:`n`'s excitation is bounded by

    .. math:: |\Delta E_n| \le \beta_n(R) = s_n \sum_\lambda |q_n(\lambda) - q_n^R(\lambda)|\, W(\lambda)\,
        \Delta\lambda,

    with :math:`s_n` the integration time times the aperture area. In Poisson standard deviations at the mosaic's
    mean excitation of that field, :math:`\bar E_c = \operatorname{mean}_{n \in c} s_n \sum_\lambda q_n W
    \Delta\lambda`, type :math:`c` needs the smallest :math:`R_c` with :math:`\max_{n\in c} \beta_n(R_c) /
    \sqrt{\bar E_c} \le z`. Each type's cones use their own :math:`R_c` terms (the coefficients beyond are
    zero), in tensors of :math:`R = \max_c R_c` ranks; the static path computes only the :math:`\sum_c R_c`
    reduced images the types use (one inverse FFT each).

    The reference field :math:`W` is the uniform full white of the display (every primary at 1, plus its ambient),
    through the optics' lens and irradiance factor; with mean-luminance scaling, that white scaled to the target
    mean luminance (a scaled image's pixels above its mean exceed it in proportion). The off-axis falloff only
    lowers the irradiance, so the bound holds with it.

    Attributes:
        rank: R, the largest rank a type uses (at most ``full_rank``): the rank of the reduced images.
        type_ranks: ``(R_L, R_M, R_S)`` each type's own need (0 for a type absent from the mosaic).
        bound_sd: ``(3,)`` each type's bound :math:`\max_n \beta_n/\sqrt{\bar E_c}` at the rank it uses
            (``used_ranks``; Poisson SDs).
        bounds_sd: ``(3, full_rank)`` the bound at every rank 1..full_rank, for the error/speed trade.
        budget_sd: the budget z (Poisson SDs), or None (the sampler's full rank).
        mean_excitation: ``(3,)`` :math:`\bar E_c`, R* per integration time.
        full_rank: the sampler's own rank (its ``qe_rank_tolerance``).
        used_ranks: ``(3,)`` the rank each type's cones use: ``type_ranks``, or ``full_rank`` for every type with
            learnable pigments (0 for a type absent from the mosaic).
    """

    rank: int
    type_ranks: tuple
    bound_sd: tuple
    bounds_sd: tuple
    budget_sd: float | None
    mean_excitation: tuple
    full_rank: int
    used_ranks: tuple = (0, 0, 0)


class ReceptorResponses(NamedTuple):
    """What a front end with rods (``FrontEnd.human(..., rods=True)``) returns: one tensor per receptor kind, so
    ``out.cones`` / ``out.rods`` (or ``cones, rods = fe(x)``) tell them apart. Images give ``(B, N_cones)`` and
    ``(B, N_rods)`` excitations; videos ``(B, T, N_cones)`` and ``(B, T, N_rods)`` (photocurrents in pA with a
    photocurrent stage: the cones' model for the cones, ``PhotocurrentODE("rod")`` for the rods). A front end
    without rods returns the cones' tensor alone, as before.
    """

    cones: torch.Tensor
    rods: torch.Tensor


class FrontEnd(DerivedStateMixin, nn.Module):
    """Display -> WavefrontOptics -> ConeMosaicSampling (-> PhotocurrentODE), checked for consistency.

    Args:
        display: a :class:`DisplayToSpectral`.
        optics: a :class:`WavefrontOptics` (one eye: ``zernike_um`` of shape ``(J,)``).
        sampler: a :class:`ConeMosaicSampling`.
        photocurrent: optional :class:`PhotocurrentODE` (used for videos).
        tolerance: the relative error :meth:`human` configured the stages for (the photocurrent's path choice).
        qe_error_budget_sd: the largest error the quantal efficiency's low-rank truncation may add to a cone's
            excitation, in Poisson standard deviations at the mosaic's mean excitation of the display's white
            (:class:`QERankChoice`): the low-rank path then uses the smallest rank within it. None (default here;
            :meth:`human` defaults to :attr:`FrontEndDefaults.qe_error_budget_sd`) or 0: the sampler's full rank.
        eye_room_deg: how far beyond each side of the image cones may move with ``eye_positions_deg``, degrees, into
            the image's padding (:meth:`eye_room_px`); None: :attr:`FrontEndDefaults.eye_room_fraction` (1/8, as
            ISETBio pads the optical image) of the image's size along each axis, and at least
            :attr:`FrontEndDefaults.eye_room_min_deg` (0.5°).
        rgc: optional :class:`~retinatorch.rgc.MidgetRGCLayer` over the sampler's cones: :meth:`forward` then returns
            its responses (issue #28).

    Shape:
        ``forward(rgb)``: ``(B, P, H, W)`` -> ``(B, N)`` excitations per integration time.
        ``forward(video, dt_s=...)``: ``(B, T, P, H, W)`` -> ``(B, T, N)``, photocurrents (pA) when a
        photocurrent stage is set (rates = excitations / integration time), else excitations per frame.
    """

    def __init__(
        self,
        display: DisplayToSpectral,
        optics: WavefrontOptics,
        sampler: ConeMosaicSampling,
        photocurrent: PhotocurrentODE | None = None,
        *,
        tolerance: float | None = None,
        augment=None,
        rod_sampler: RodSampling | None = None,
        rod_photocurrent: PhotocurrentODE | None = None,
        qe_error_budget_sd: float | None = None,
        eye_room_deg: float | None = None,
        rgc: MidgetRGCLayer | None = None,
    ):
        super().__init__()
        for name, obj, cls in (
            ("display", display, DisplayToSpectral),
            ("optics", optics, (WavefrontOptics, FieldOptics)),
            ("sampler", sampler, ConeMosaicSampling),
        ):
            if not isinstance(obj, cls):
                expected = " or ".join(c.__name__ for c in cls) if isinstance(cls, tuple) else cls.__name__
                raise TypeError(f"{name} must be a {expected}, got {type(obj).__name__}")
        if photocurrent is not None and not isinstance(photocurrent, PhotocurrentODE):
            raise TypeError(f"photocurrent must be a PhotocurrentODE or None, got {type(photocurrent).__name__}")
        problems = []
        grids = {"display": display.wavelengths_nm, "optics": optics.wavelengths_nm, "sampler": sampler.wavelengths_nm}
        grids = {k: v.detach().to("cpu", torch.float64) for k, v in grids.items()}  # (stages in other dtypes)
        ref = grids["display"]
        for name, wl in grids.items():
            if wl.shape != ref.shape or not torch.allclose(wl, ref, rtol=0, atol=1e-9):
                problems.append(
                    f"wavelengths differ: display has {ref.numel()} samples "
                    f"[{float(ref[0]):g}..{float(ref[-1]):g}] nm, {name} has {wl.numel()} "
                    f"[{float(wl[0]):g}..{float(wl[-1]):g}] nm"
                )
        if abs(optics.pixel_size_deg - sampler.pixel_size_deg) > 1e-12 * optics.pixel_size_deg:
            problems.append(
                f"pixel sizes differ: optics {optics.pixel_size_deg:.6g} deg, sampler {sampler.pixel_size_deg:.6g} deg"
            )
        if optics.batched_eyes:
            problems.append("optics holds a batch of eyes; the front end takes one eye")
        sizes = {k: v for k, v in (("optics", optics.image_size), ("sampler", sampler.image_size)) if v is not None}
        if len(set(sizes.values())) > 1:
            problems.append(f"image sizes differ: {sizes}")
        if optics.off_axis_falloff and _differ(optics.image_center_deg, sampler.image_center_deg):
            problems.append(
                f"image centres differ: the optics evaluate the off-axis falloff at {optics.image_center_deg} deg, the "
                f"sampler places the image at {sampler.image_center_deg} deg (build the optics with "
                "image_center_deg=sampler.image_center_deg, or off_axis_falloff=False)"
            )
        negative = bool((display.spd_quanta < 0).any() or (display.ambient_quanta < 0).any())
        if (
            negative
            and not display.clip_negative
            and not (optics.allow_negative_radiance and sampler.allow_negative_irradiance)
        ):
            problems.append(
                f"display {display.display.name!r} has negative primary spectra, so its radiance can be "
                "negative, which the optics or the sampler rejects: build them with "
                "allow_negative_radiance=True / allow_negative_irradiance=True (the exact linear "
                "spectra), or the display with clip_negative=True"
            )
        if problems:
            raise ValueError("the stages do not agree: " + "; ".join(problems))
        self.display, self.optics, self.sampler, self.photocurrent = display, optics, sampler, photocurrent
        self.image_size = next(iter(sizes.values()), None)
        self.tolerance = None if tolerance is None else _checks.check_positive_scalar(tolerance, "tolerance")
        #: the quantal efficiency's truncation budget in Poisson SDs (:class:`QERankChoice`), or None
        self.qe_error_budget_sd = (
            None
            if qe_error_budget_sd is None
            else _checks.check_nonnegative_scalar(qe_error_budget_sd, "qe_error_budget_sd")
        )
        #: how far beyond each side of the image the retinal image extends for eye movements, degrees, or None for
        #: the defaults' fraction of the image's size and floor in degrees (:meth:`eye_room_px`)
        self.eye_room_deg = (
            None if eye_room_deg is None else _checks.check_nonnegative_scalar(eye_room_deg, "eye_room_deg")
        )
        if isinstance(optics, FieldOptics) and (augment is not None or rod_sampler is not None):
            raise ValueError(
                "field optics (FieldOptics) work with cones and without augmentations so far: build the front end "
                "without augment= and rod_sampler=, or with one WavefrontOptics"
            )
        #: the augmentation layers (an ``nn.ModuleDict`` keyed by ``display``/``luminance``/``eye``/``fixation``)
        #: applied in training mode, or None
        self.augment = self._check_augment(augment)
        #: the rods' sampler (:class:`~retinatorch.mosaic.RodSampling`) and photocurrent, or None
        self.rod_sampler, self.rod_photocurrent = self._check_rods(rod_sampler, rod_photocurrent)
        #: the midget RGC layer (:class:`~retinatorch.rgc.MidgetRGCLayer`) fed by the cones' output, or None (#28)
        self.rgc = self._check_rgc(rgc)
        # the effective kernels' OTFs derive from the stages' state: they live in this cache, keyed on the
        # stages' derived tensors (rebuilt when a stage's buffer changes or a stage is replaced)
        self._derived = DerivedCache()
        if self.field_optics:
            self.merging_weights()  # every cone must be reached by a zone (a clear error now, not NaN later)
        if self.image_size is not None and not self._has_trainable_parameters() and self.n_zones == 1:
            with torch.no_grad():  # (zoned front ends build their windows' tables on first use, per dtype)
                zone = 0 if self.field_optics else None
                self._kernel_spectra(torch.float64, self.sampler.wavelengths_nm.device, *self.image_size, zone=zone)

    def _has_trainable_parameters(self) -> bool:
        return any(p.requires_grad for p in self.parameters())

    @property
    def field_optics(self) -> bool:
        """Whether the optics vary across the field (a :class:`~retinatorch.optics.FieldOptics`, issue #16)."""
        return isinstance(self.optics, FieldOptics)

    @property
    def n_zones(self) -> int:
        """The number of optics zones K built (1 for shift-invariant optics; ``FrontEnd.human`` builds only the zones
        that reach a cone, ``prune_zones``)."""
        return self.optics.n_zones if self.field_optics else 1

    def zone_optics(self, zone: int | None = None) -> WavefrontOptics:
        """The shift-invariant optics of ``zone`` (field optics), or the optics (``zone`` None or 0 otherwise)."""
        if self.field_optics:
            if zone is None:
                raise ValueError(f"zone is required with field optics (0..{self.n_zones - 1})")
            return self.optics.zone_optics(zone)
        if zone not in (None, 0):
            raise ValueError(f"zone must be None or 0 for shift-invariant optics, got {zone!r}")
        return self.optics

    def merging_weights(self) -> torch.Tensor:
        """``(K, N)`` each cone's weight on each optics zone (:meth:`FieldOptics.merging_weights
        <retinatorch.optics.FieldOptics.merging_weights>` at the sampler's cone positions; ones for one zone),
        float64 (kept until the positions or the zone centres change)."""
        if not self.field_optics:
            p = self.sampler.positions_deg
            return torch.ones(1, p.shape[0], dtype=torch.float64, device=p.device)
        return self._derived.get(
            "merging_weights",
            (self.sampler.positions_deg, self.optics.zone_centers_deg),
            lambda: self.optics.merging_weights(self.sampler.positions_deg.to(torch.float64)),
            key=(self.optics.zone_spacing_deg, self.optics.weighting),
        )

    @property
    def qe_rank_choice(self) -> QERankChoice:
        """The quantal efficiency's rank on the low-rank paths and its error bound (:class:`QERankChoice`), from
        :attr:`qe_error_budget_sd`; kept until the display's spectra, the lens, the cones or their low-rank
        factors change. Learnable pigments keep the full rank (their basis also spans the derivatives)."""
        d, s = self.display, self.sampler
        o = self.zone_optics(0) if self.field_optics else self.optics
        budget = self.qe_error_budget_sd
        coeff, basis = s.qe_coefficients, s.qe_basis

        def build():
            with torch.no_grad():
                full = basis.shape[1]
                q = s.quantal_efficiency.to(torch.float64)  # (N, L)
                white = (d.spd_quanta.sum(0) + d.ambient_quanta).to(q) * o.lens_transmittance().to(q)
                white = white * o.irradiance_factor()
                if d.mean_luminance_cd_m2 is not None:
                    prim_y, amb_y = d.primary_luminances_cd_m2()
                    white = white * (d.mean_luminance_cd_m2 / float(prim_y.sum() + amb_y))
                wts = white * s.delta_nm.to(q)  # (L,)
                scale = (s.integration_time_s * s.aperture_area_m2).to(q)  # (N,)
                a, v = coeff.detach().to(q), basis.to(q)
                bounds = torch.zeros(3, full, dtype=torch.float64)
                means = torch.zeros(3, dtype=torch.float64)
                need = [0, 0, 0]
                for c in range(3):
                    idx = torch.nonzero(s.cone_types == c).flatten()
                    if idx.numel() == 0:
                        continue
                    qc, ac, sc = q[idx], a[idx], scale[idx]
                    means[c] = (sc * (qc @ wts)).mean()
                    for r in range(1, full + 1):
                        worst = (sc * ((qc - ac[:, :r] @ v[c, :r]).abs() @ wts)).max()
                        bounds[c, r - 1] = (
                            worst / means[c].sqrt() if means[c] > 0 else (0.0 if worst == 0 else math.inf)
                        )
                    ok = (bounds[c] <= (budget or 0.0)).nonzero().flatten()
                    need[c] = int(ok[0]) + 1 if budget and ok.numel() else full
                learnable = any(p.requires_grad for p in s.parameters())
                rank = full if learnable else max(max(need), 1)
                used = tuple(full if learnable and need[c] else need[c] for c in range(3))  # (0: no such cones)
                return QERankChoice(
                    rank,
                    tuple(need),
                    tuple(float(bounds[c, used[c] - 1]) if used[c] else 0.0 for c in range(3)),
                    tuple(tuple(float(x) for x in row) for row in bounds),
                    budget,
                    tuple(float(m) for m in means),
                    full,
                    used,
                )

        return self._derived.get(
            "qe_rank",
            (d.spd_quanta, d.ambient_quanta, o.lens_transmittance(), coeff, basis, s.aperture_diameter_um),
            build,
            key=(budget, s.integration_time_s, o.irradiance_factor(), d.mean_luminance_cd_m2),
        )

    @property
    def qe_rank(self) -> int:
        """R, the quantal efficiency's rank on the static, moving-eye and zoned low-rank paths
        (:attr:`qe_rank_choice`; the augmented path uses the sampler's own ``qe_rank``)."""
        return self.qe_rank_choice.rank

    def _qe_basis(self) -> torch.Tensor:
        """``(3, R, L)`` the sampler's basis truncated to :attr:`qe_rank` (its leading, orthonormal rows)."""
        return self.sampler.qe_basis[:, : self.qe_rank]

    def _sampling_tables(self, h: int, w: int, dtype: torch.dtype | None = None) -> StaticSamplingTables:
        """The sampler's static tables (its values in ``dtype``) with their coefficients truncated to
        :attr:`qe_rank`, and each type's beyond the rank it uses (``qe_rank_choice.used_ranks``) set to zero."""
        full = self.sampler.static_sampling_tables(h, w, dtype)
        choice = self.qe_rank_choice
        r, used = choice.rank, choice.used_ranks
        if r == full.rank and all(u in (0, r) for u in used):
            return full
        s = self.sampler

        def build():
            coeff = full.coefficients[:, :r].clone()
            weights = None if full.type_weights is None else tuple(t[:, :r].clone() for t in full.type_weights)
            for c in range(3):
                if used[c] < r:
                    coeff[s.cone_types == c, used[c] :] = 0.0
                    if weights is not None:
                        weights[c][:, used[c] :] = 0.0
            return coeff, weights

        sources = (full.coefficients, s.cone_types, *(full.type_weights or ()))
        coeff, weights = self._derived.get("truncated_coefficients", sources, build, key=(r, used))
        return StaticSamplingTables(
            full.csr, full.cone_index, coeff, full.scale, r, full.image_size, full.n_cones, weights, full.type_order
        )

    def _kernel_sources(self, zone: int | None = None) -> tuple:
        d, o, s = self.display, self.zone_optics(zone), self.sampler
        return (o.psf(torch.float64), o.lens_transmittance(), d.spd_quanta, d.ambient_quanta, s.qe_basis, s.delta_nm)

    def _kernel_spectra(self, dtype, device, h: int, w: int, zone: int | None = None, cache_name: str = "kernels"):
        """``rfft2`` of the centred, padded effective kernels ``(3R, P, F1, F2)`` and their sums ``(3R, P)``
        (of one optics zone with field optics; kept until a stage's state changes)."""
        o = self.zone_optics(zone)

        def build():
            kern = self.effective_kernels(dtype, zone=zone).to(device)  # (3, R, P, K, K)
            c, r, p, k, _ = kern.shape
            otf = o.kernel_spectrum(kern.reshape(c * r, p, k, k), (h, w))
            return otf, kern.reshape(c * r, p, -1).sum(-1)

        name = cache_name if zone is None else f"{cache_name}{zone}"
        return self._derived.get(
            name, self._kernel_sources(zone), build, key=(h, w, dtype, device, o.irradiance_factor(), self.qe_rank)
        )

    def _ambient_spatial_kernels(self, o: WavefrontOptics, dtype) -> torch.Tensor:
        """The ambient light's kernels as one more primary, ``(3R, 1, K, K)`` (with the off-axis falloff ``R``
        the ambient radiance is the image ``R``); not cached."""
        d, s = self.display, self.sampler
        spec = (self._qe_basis() * s.delta_nm) * (o.lens_transmittance() * d.ambient_quanta) * o.irradiance_factor()
        kern = torch.einsum("crl,lij->crij", spec.to(dtype), o.psf(dtype))  # (3, R, K, K)
        return kern.reshape(-1, 1, *kern.shape[-2:])

    def _ambient_kernels(self, o: WavefrontOptics, dtype, device, h: int, w: int) -> tuple:
        """:meth:`_ambient_spatial_kernels`' spectra ``(3R, 1, F1, F2)`` on the grid of ``(H, W)`` images and their
        sums ``(3R, 1)``; not cached."""
        kern = self._ambient_spatial_kernels(o, dtype).to(device)
        return o.kernel_spectrum(kern, (h, w)), kern.flatten(-2).sum(-1)

    def _ambient_kernel_spectra(self, dtype, device, h: int, w: int):
        """:meth:`_ambient_kernels` of the optics on the moving path's grid (kept until a stage changes)."""
        o = self.optics
        return self._derived.get(
            "moving_ambient",
            self._kernel_sources(),
            lambda: self._ambient_kernels(o, dtype, device, h, w),
            key=(h, w, dtype, device, o.irradiance_factor(), self.qe_rank),
        )

    def _check_tables(self) -> None:
        """The low-rank path's counterpart of the spectral path's radiance checks, on the display's tables (small:
        checked once per change, issue #14): finite, and non-negative unless every stage takes negative values."""
        d, o, s = self.display, self.optics, self.sampler

        def build():
            for name, t in (("spd_quanta", d.spd_quanta), ("ambient_quanta", d.ambient_quanta)):
                if not bool(torch.isfinite(t).all()):
                    raise ValueError(
                        f"the display's {name} holds non-finite values (after an edit?), so every radiance would: "
                        "restore the display's tables"
                    )
            negative = bool((d.spd_quanta < 0).any() or (d.ambient_quanta < 0).any())
            if negative and not d.clip_negative and not (o.allow_negative_radiance and s.allow_negative_irradiance):
                raise ValueError(
                    f"display {d.display.name!r} has negative spectra, so its radiance can be negative, which the "
                    "optics or the sampler rejects (forward_spectral raises on it): build them with "
                    "allow_negative_radiance=True / allow_negative_irradiance=True, or the display with "
                    "clip_negative=True"
                )
            return True

        self._derived.get(
            "tables",
            (d.spd_quanta, d.ambient_quanta),
            build,
            key=(d.clip_negative, o.allow_negative_radiance, s.allow_negative_irradiance),
        )

    # ------------------------------------------------------------------ construction
    @staticmethod
    def _subject_optics(subject, zernike_um, zone_spacing_deg, pupil_diameter_mm, optics_kw, positions_deg=None):
        """The optics of ``FrontEnd.human(subject=...)``: one eye at the image centre, or field optics (built only
        over the zones that reach ``positions_deg``, the cones, when given)."""
        if zernike_um is not None:
            raise ValueError("pass zernike_um or subject, not both")
        if not isinstance(subject, (tuple, list)) or not subject or subject[0] not in ("polans", "jaeken_artal"):
            raise ValueError(
                "subject must be ('polans', n) or ('jaeken_artal', n, eye) with a published subject number, got "
                f"{subject!r}"
            )
        expected = 2 if subject[0] == "polans" else 3
        if len(subject) != expected:
            raise ValueError(
                f"subject must be {'(polans, n)' if expected == 2 else '(jaeken_artal, n, eye)'}, got {subject!r}"
            )
        kw = dict(optics_kw)
        center = kw.pop("image_center_deg")
        if zone_spacing_deg is None:
            if subject[0] == "polans":
                return WavefrontOptics.from_polans(
                    subject[1], center, pupil_diameter_mm=pupil_diameter_mm, image_center_deg=center, **kw
                )
            return WavefrontOptics.from_jaeken_artal(
                subject[1], subject[2], center, pupil_diameter_mm=pupil_diameter_mm, image_center_deg=center, **kw
            )
        field = dict(
            wavelengths_nm=kw.pop("wavelengths_nm"),
            pixel_size_deg=kw.pop("pixel_size_deg"),
            image_size=kw.pop("image_size"),
            image_center_deg=center,
            pupil_diameter_mm=pupil_diameter_mm,
            zone_spacing_deg=zone_spacing_deg,
            receptor_positions_deg=positions_deg,
        )
        if subject[0] == "polans":
            return FieldOptics.from_polans(subject[1], **field, **kw)
        return FieldOptics.from_jaeken_artal(subject[1], subject[2], **field, **kw)

    @classmethod
    def human(
        cls,
        *,
        image_size,
        field_of_view_deg: float,
        display=None,
        wavelengths_nm=None,
        pupil_diameter_mm: float | None = None,
        defocus_diopters: float | None = None,
        zernike_um=None,
        mean_luminance_cd_m2: float | None = None,
        mosaic_center_deg=None,
        integration_time_s: float | None = None,
        noise: str | None = None,
        photocurrent=None,
        seed: int | None = None,
        tolerance: float | None = None,
        eccentricity_varying: bool | None = None,
        qe_rank_tolerance: float | None = None,
        observer: Observer | None = None,
        augment=None,
        off_axis_falloff: bool | None = None,
        rods: bool = False,
        subject=None,
        zone_spacing_deg: float | str | None = None,
        zone_region_deg=None,
        prune_zones: bool | None = None,
        subtract_central_refraction: bool | None = None,
        qe_error_budget_sd: float | None = None,
        eye_room_deg: float | None = None,
        params: FrontEndDefaults | None = None,
        rgc: str | None = None,
    ) -> FrontEnd:
        """A consistent standard human front end in one call.

        The pixel size is ``field_of_view_deg / W``; the image is centred on ``mosaic_center_deg`` and the
        mosaic fills it (minus a margin for the apertures). ``zernike_um=None`` uses the Thibos mean for the
        smallest measured pupil >= ``pupil_diameter_mm`` (ISETBio's standard human at 3 mm); given
        coefficients are taken as measured over ``pupil_diameter_mm``. ``tolerance`` picks the wavelength
        step and PSF support from :data:`TOLERANCE_TABLE` (else ``params``' grid, 400:10:700 nm, and the optics
        defaults). ``eccentricity_varying`` and ``qe_rank_tolerance`` go to the sampler: the low-rank path costs
        one inverse FFT per cone type and rank, so ``eccentricity_varying=False`` (rank 1) is the fastest.
        ``qe_error_budget_sd`` (default :attr:`FrontEndDefaults.qe_error_budget_sd`, 0.1) truncates that rank to
        the smallest whose error bound, in Poisson SDs at the mosaic's mean excitation of the display's white,
        stays within it (:attr:`qe_rank_choice`, :class:`QERankChoice`); 0 keeps the sampler's full rank.
        ``tolerance`` and ``qe_error_budget_sd`` add: the optics' relative error and the truncation's photon-noise
        bound. ``eye_room_deg`` (default: 1/8 of the image per side as ISETBio pads, at least 0.5°) is how far cones
        may move off the image with ``eye_positions_deg`` (:meth:`eye_room_px`), so ISETBio-like fixational paths
        (:class:`~retinatorch.mosaic.FixationalEyeMovements`) run on the mosaic that fills the image.
        With a photocurrent stage, ``tolerance >= 2e-3`` uses one fixed exponential step per input step, and
        low-contrast videos use the linearised model where its measured error is below ``tolerance``
        (:meth:`photocurrent_path`).

        ``augment``: a :class:`~retinatorch.augmentation.FrontEndAugmentation` (None: none) naming the
        augmentations to build on this front end's grid, pixel size and sampler; they apply in training mode
        (:meth:`forward`).

        ``observer``: an :class:`~retinatorch.observer.Observer` (None: the standard one): the optics get its lens
        (``lens_density`` = its ``lens_density_scale``, ``lens_age_years`` = its ``age_years``), the sampler its
        macular peak density, photopigment peak optical densities (the defaults scaled) and λmax shifts; the names
        in its ``learnable`` become ``nn.Parameter`` s of the optics (``lens_density``) or the sampler (the pigments),
        with exact gradients on the low-rank path.

        ``off_axis_falloff`` (default on, as ISETBio): the optics' cos⁴ irradiance falloff, evaluated at the
        image's field position (``mosaic_center_deg``; :meth:`~retinatorch.optics.WavefrontOptics.off_axis_factor`).

        ``rods=True`` adds a rod mosaic among the cones (:meth:`~retinatorch.mosaic.RodMosaic.generate`, same seed)
        and its :class:`~retinatorch.mosaic.RodSampling` (same integration time, noise and grid); the front end then
        returns :class:`ReceptorResponses` ``(cones=..., rods=...)``, and with a photocurrent stage the
        rods go through ``PhotocurrentODE("rod")``. Rods ride the low-rank path (:meth:`rod_excitations`).

        ``subject``: a measured eye instead of the Thibos mean, ``("polans", n)`` (Polans et al. 2015, right eyes
        1..10) or ``("jaeken_artal", n, eye)`` (Jaeken & Artal 2012, 1..130, ``"right"``/``"left"``), published
        subject numbers. ``zone_spacing_deg``: None (default) uses the subject's optics measured at the mosaic
        centre for the whole image (one zone, shift-invariant: today's behaviour); a spacing builds a
        :class:`~retinatorch.optics.FieldOptics` of zones on ISETBio's hexagonal grid over the image, each measured
        at its centre, mixed per cone as ISETBio's ``computeForOIensemble`` (:meth:`mean_excitations`);
        ``"auto"`` picks the coarsest of ``params.auto_zone_spacings_deg`` (4, 2, 1°) whose largest zoning error,
        ``|z|`` in Poisson SDs (:func:`~retinatorch.shift_invariance_z`) on two dead-leaves images against a dense
        reference at ``params.auto_zone_reference_deg`` (0.5°), stays below ``params.auto_zone_criterion_z`` (1),
        else the reference (:func:`~retinatorch.auto_zone_spacing`); the measurements are kept in
        ``fe.zone_spacing_choice``. It builds the reference's zones (one PSF per 0.43 deg² of field) and every tried
        spacing's, so it costs about as much as building them. ``zone_region_deg``: ``(width, height)`` the zones
        cover, centred on the image (None: the image; ISETBio's demos use 1° less than the mosaic).
        ``prune_zones`` (default :attr:`FrontEndDefaults.prune_zones`, on): only the zones of that grid that reach
        a cone of the mosaic are built (``receptor_positions_deg`` of
        :meth:`~retinatorch.optics.FieldOptics.from_polans`): the others weigh exactly zero on every cone, so the
        excitations are the same, and a region far larger than the mosaic costs no more PSFs than the zones over
        it (:attr:`n_zones` counts the built ones); ``False`` builds the whole grid. And
        ``subtract_central_refraction`` (None: ISETBio's per-subject lists) go to the subject's optics
        (:meth:`~retinatorch.optics.FieldOptics.from_polans`).

        ``photocurrent``: None (default: the output is excitations, also for videos), ``"foveal"`` or
        ``"peripheral"`` (the :class:`~retinatorch.photocurrent.PhotocurrentParams` presets of ISETBio's foveal and
        peripheral cones), a ``PhotocurrentParams``, or a built :class:`PhotocurrentODE` used as it is; with one,
        videos ``fe(video, dt_s=...)`` return photocurrents in pA.

        ``rgc="midget"`` (issue #28) adds the ON and OFF midget RGCs over the cone mosaic
        (:meth:`~retinatorch.rgc.MidgetRGCMosaic.generate`, same seed) and their
        :class:`~retinatorch.rgc.MidgetRGCLayer` (its defaults): the front end then returns their responses
        ``(B, M)`` / ``(B, T, M)`` from every path, after the augmentations, from the cones' excitations (images) or
        photocurrents (videos with a photocurrent stage). None (default): the cones' output.

        Every argument left None takes its stage's default (:class:`~retinatorch.optics.WavefrontOpticsDefaults`,
        :class:`~retinatorch.mosaic.ConeMosaicSamplingDefaults`, :class:`~retinatorch.mosaic.ConeMosaicDefaults`)
        or, for the display and the wavelength grid, ``params`` (:class:`FrontEndDefaults`).
        """
        if not isinstance(rods, bool):
            raise TypeError(f"rods must be True or False, got {rods!r} ({type(rods).__name__})")
        if rgc not in (None, "midget"):
            raise ValueError(f"rgc must be None or 'midget', got {rgc!r}")
        if params is None:
            params = DEFAULTS
        if not isinstance(params, FrontEndDefaults):
            raise TypeError(f"params must be a FrontEndDefaults or None, got {type(params).__name__}")
        prune_zones = params.prune_zones if prune_zones is None else prune_zones
        if not isinstance(prune_zones, bool):
            raise TypeError(
                f"prune_zones must be True, False or None, got {prune_zones!r} ({type(prune_zones).__name__})"
            )
        optics_defaults, mosaic_defaults = WavefrontOpticsDefaults(), ConeMosaicDefaults()
        pigment_defaults = ConePigmentDefaults()
        display = params.display if display is None else display
        pupil_diameter_mm = optics_defaults.pupil_diameter_mm if pupil_diameter_mm is None else pupil_diameter_mm
        mosaic_center_deg = mosaic_defaults.center_deg if mosaic_center_deg is None else mosaic_center_deg
        seed = mosaic_defaults.seed if seed is None else seed
        h, w = _checks.check_size2(image_size, "image_size", minimum=2)
        mosaic_center_deg = _checks.check_point2(mosaic_center_deg, "mosaic_center_deg")
        if photocurrent is not None and not isinstance(photocurrent, (str, PhotocurrentParams, PhotocurrentODE)):
            raise TypeError(
                "photocurrent must be None, 'foveal', 'peripheral', a PhotocurrentParams or a PhotocurrentODE, got "
                f"{type(photocurrent).__name__}"
            )
        if observer is None:
            observer = Observer()
        if not isinstance(observer, Observer):
            raise TypeError(f"observer must be a retinatorch.observer.Observer or None, got {type(observer).__name__}")
        fov = _checks.check_positive_scalar(field_of_view_deg, "field_of_view_deg")
        pix = fov / w
        radius = None
        lo, hi = params.wavelength_range_nm
        if tolerance is not None:
            step, radius = _config_for(_checks.check_positive_scalar(tolerance, "tolerance"))
            if wavelengths_nm is None:
                wavelengths_nm = _grid(lo, hi, step)
        wl = (
            _grid(lo, hi, params.wavelength_step_nm)
            if wavelengths_nm is None
            else _checks.as_tensor(wavelengths_nm, "wavelengths_nm", dtype=torch.float64)
        )
        is_natural = isinstance(display, str) and display == "natural"
        if augment is not None:
            if not isinstance(augment, FrontEndAugmentation):
                raise TypeError(f"augment must be a FrontEndAugmentation or None, got {type(augment).__name__}")
            aug_display = (
                None
                if augment.display is None
                else RandomDisplay(augment.display, wavelengths_nm=wl, clip_negative=False)
            )
            if aug_display is not None and any(bool((d.spd_quanta < 0).any()) for d in aug_display.layers):
                is_natural = True  # the exact linear spectra of a drawn display can go negative downstream
        disp = DisplayToSpectral(display, wavelengths_nm=wl, mean_luminance_cd_m2=mean_luminance_cd_m2)
        optics_kw = dict(
            wavelengths_nm=wl,
            pixel_size_deg=pix,
            defocus_diopters=defocus_diopters,
            image_size=(h, w),
            allow_negative_radiance=is_natural,
            psf_radius_factor=radius,
            image_center_deg=mosaic_center_deg,
            off_axis_falloff=off_axis_falloff,
            lens_density=optics_defaults.lens_density * observer.lens_density_scale,
            lens_age_years=observer.age_years,
            learnable=tuple(n for n in observer.learnable if n == "lens_density"),
        )
        if subject is None and (zone_region_deg is not None or subtract_central_refraction is not None):
            raise ValueError("zone_region_deg and subtract_central_refraction need a measured subject: pass subject=")
        if zone_region_deg is not None and zone_spacing_deg is None:
            raise ValueError("zone_region_deg needs zones: pass zone_spacing_deg= (a spacing or 'auto')")
        if subject is not None:
            optics_kw["subtract_central_refraction"] = subtract_central_refraction
            if zone_region_deg is not None:
                optics_kw["zone_region_deg"] = zone_region_deg
        auto = isinstance(zone_spacing_deg, str)
        if auto and zone_spacing_deg != "auto":
            raise ValueError(f"zone_spacing_deg must be None, a spacing in degrees or 'auto', got {zone_spacing_deg!r}")
        if auto and subject is None:
            raise ValueError("zone_spacing_deg needs a measured subject across the field: pass subject=")
        if subject is None and zone_spacing_deg is not None:
            raise ValueError("zone_spacing_deg needs a measured subject across the field: pass subject=")
        cx, cy = (float(c) for c in mosaic_center_deg)
        ecc_edge = math.hypot(abs(cx) + (w - 1) * pix / 2, abs(cy) + (h - 1) * pix / 2)
        probe = (
            ConeMosaic.generate(
                size_deg=min(0.05, pix * 3),
                center_deg=(cx + (w - 1) * pix / 2 * 0.98, cy + (h - 1) * pix / 2 * 0.98),
                seed=seed,
                relaxation_iterations=0,
            )
            if ecc_edge > 0
            else None
        )
        margin = pix + (
            float(probe.aperture_diameter_um.max() / probe.microns_per_degree().min())
            if probe is not None and probe.n_cones
            else 0.0
        )
        if augment is not None and augment.fixation is not None:
            margin += float(augment.fixation.max_offset_deg)  # room for the drawn placements
        size = ((w - 1) * pix - 2 * margin, (h - 1) * pix - 2 * margin)
        if min(size) <= 0:
            extra = (
                f" with the fixation augmentation's offsets of up to {augment.fixation.max_offset_deg} deg (a "
                "smaller max_offset_deg leaves more room)"
                if augment is not None and augment.fixation is not None
                else ""
            )
            raise ValueError(f"the image ({h}x{w} px over {fov} deg) is too small to hold a cone mosaic{extra}")
        mosaic = ConeMosaic.generate(size_deg=size, center_deg=(cx, cy), seed=seed)
        sampler = ConeMosaicSampling(
            mosaic,
            wavelengths_nm=wl,
            pixel_size_deg=pix,
            integration_time_s=integration_time_s,
            noise=noise,
            image_center_deg=(cx, cy),
            image_size=(h, w),
            allow_negative_irradiance=is_natural,
            eccentricity_varying=eccentricity_varying,
            qe_rank_tolerance=qe_rank_tolerance,
            peak_optical_density=[
                d * k for d, k in zip(pigment_defaults.peak_optical_density, observer.photopigment_density_scale)
            ],
            macular_peak_density=pigment_defaults.macular_peak_density * observer.macular_density_scale,
            lambda_max_shift_nm=observer.lambda_max_shift_nm,
            learnable=tuple(n for n in observer.learnable if n != "lens_density"),
        )
        # the optics once the mosaic is known: zones that reach none of its cones are never built
        reach = sampler.positions_deg if prune_zones else None
        if subject is not None:  # ("auto": chosen below, on this mosaic)
            spacing = params.auto_zone_reference_deg if auto else zone_spacing_deg
            optics = cls._subject_optics(subject, zernike_um, spacing, pupil_diameter_mm, optics_kw, reach)
        elif zernike_um is None:
            optics = WavefrontOptics.from_thibos(pupil_diameter_mm, **optics_kw)
        else:
            optics = WavefrontOptics(
                zernike_um=zernike_um,
                measured_pupil_diameter_mm=pupil_diameter_mm,
                pupil_diameter_mm=pupil_diameter_mm,
                **optics_kw,
            )
        pc = photocurrent if isinstance(photocurrent, PhotocurrentODE) else None
        if photocurrent is not None and pc is None:
            fast = tolerance is not None and tolerance >= PHOTOCURRENT_FIXED_STEP_TOLERANCE
            pc = (
                PhotocurrentODE(params=photocurrent, max_pde_change=None)
                if fast
                else PhotocurrentODE(params=photocurrent)
            )
        layers = None
        if augment is not None:
            layers = {}
            if aug_display is not None:
                layers["display"] = aug_display
            if augment.luminance is not None:
                layers["luminance"] = RandomLuminance(augment.luminance, wavelengths_nm=wl)
            if augment.eye is not None:
                layers["eye"] = RandomEye(
                    augment.eye,
                    wavelengths_nm=wl,
                    pixel_size_deg=pix,
                    allow_negative_radiance=True,
                    image_center_deg=mosaic_center_deg,
                    off_axis_falloff=off_axis_falloff,
                )
            if augment.fixation is not None:
                layers["fixation"] = RandomFixation(sampler, augment.fixation)
            if augment.observer is not None:
                layers["observer"] = RandomObserver(sampler, augment.observer)
        rod_sampler = rod_pc = None
        if rods:
            if augment is not None:
                raise ValueError("rods=True does not take augment yet: build the front end without one of them")
            rod_mosaic = RodMosaic.generate(mosaic, seed=seed)
            if rod_mosaic.n_rods == 0:
                raise ValueError(
                    f"rods=True, but the mosaic around {mosaic_center_deg} deg lies inside the rod-free zone (0.35 mm "
                    "across): it holds no rods"
                )
            rod_sampler = RodSampling(
                rod_mosaic,
                wavelengths_nm=wl,
                pixel_size_deg=pix,
                integration_time_s=sampler.integration_time_s,
                noise=sampler.noise,
                image_center_deg=(cx, cy),
                image_size=(h, w),
                allow_negative_irradiance=is_natural,
                qe_rank_tolerance=qe_rank_tolerance,
            )
            if photocurrent is not None:
                rod_pc = PhotocurrentODE(params="rod")
        choice = None
        if auto:  # the coarsest spacing within the criterion against the reference built above, on this mosaic
            from .scene import dead_leaves
            from .shift_invariance import auto_zone_spacing

            probe_rgb = dead_leaves(
                max(h, w),
                batch_size=params.auto_zone_probe_images,
                generator=torch.Generator().manual_seed(params.auto_zone_probe_seed),
            )[..., :h, :w]
            built = {params.auto_zone_reference_deg: cls(disp, optics, sampler)}

            def make(spacing):
                if spacing not in built:
                    built[spacing] = cls(
                        disp, cls._subject_optics(subject, None, spacing, pupil_diameter_mm, optics_kw, reach), sampler
                    )
                return built[spacing]

            choice = auto_zone_spacing(
                make,
                probe_rgb,
                spacings_deg=params.auto_zone_spacings_deg,
                reference_spacing_deg=params.auto_zone_reference_deg,
                criterion=params.auto_zone_criterion_z,
            )
            optics = choice.front_end.optics
        fe = cls(
            disp,
            optics,
            sampler,
            pc,
            tolerance=tolerance,
            augment=layers,
            rod_sampler=rod_sampler,
            rod_photocurrent=rod_pc,
            qe_error_budget_sd=params.qe_error_budget_sd if qe_error_budget_sd is None else qe_error_budget_sd,
            eye_room_deg=eye_room_deg,
            rgc=None if rgc is None else MidgetRGCLayer(MidgetRGCMosaic.generate(mosaic, seed=seed)),
        )
        #: with ``zone_spacing_deg="auto"``, the choice (:class:`~retinatorch.shift_invariance.ZoneSpacingChoice`:
        #: the spacing and each tried spacing's measured zoning error); else None
        fe.zone_spacing_choice = choice
        return fe

    # ------------------------------------------------------------------ paths
    def _check_rgb(self, rgb: torch.Tensor) -> torch.Tensor:
        """``rgb`` checked (float16/bfloat16 images are computed in float32, issue #15)."""
        rgb = _checks.as_image_dtype(_checks.check_tensor(rgb, "rgb"))
        self._check_layout(rgb)
        _checks.check_compute_dtype(rgb, "rgb")
        _checks.check_compute_dtype(self.display.spd_quanta, "the display's primaries (after .half()?)")
        if self.image_size is not None and tuple(rgb.shape[-2:]) != tuple(self.image_size):
            raise ValueError(
                f"rgb must be {self.image_size[0]}x{self.image_size[1]} pixels (the front end's image "
                f"size), got {tuple(rgb.shape[-2:])}"
            )
        return rgb

    def effective_kernels(self, dtype=torch.float64, *, zone: int | None = None) -> torch.Tensor:
        """``K_{c,r,k}`` ``(3, R, P, K, K)`` (module docstring), in photons per integration-free unit (of optics
        zone ``zone`` with field optics)."""
        d, o, s = self.display, self.zone_optics(zone), self.sampler
        spec = (self._qe_basis() * s.delta_nm)[:, :, None, :] * (o.lens_transmittance() * d.spd_quanta)[None, None]
        spec = spec * o.irradiance_factor()  # (3, R, P, L)
        return torch.einsum("crkl,lij->crkij", spec.to(dtype), o.psf(dtype))

    def ambient_term(self, dtype=torch.float64, *, zone: int | None = None) -> torch.Tensor:
        """``A_{c,r}`` ``(3, R)``: the ambient light's contribution (uniform, so the PSF leaves it unchanged)."""
        d, o, s = self.display, self.zone_optics(zone), self.sampler
        amb = o.irradiance_factor() * o.lens_transmittance() * d.ambient_quanta
        return torch.einsum("crl,l->cr", self._qe_basis() * s.delta_nm, amb).to(dtype)

    @torch.compiler.disable
    def lowrank_tables(self, h: int, w: int, dtype: torch.dtype, device, *, zone: int | None = None) -> LowRankTables:
        """Everything the low-rank path reads for ``(H, W)`` images (:class:`LowRankTables`), looked up at once.

        Under ``torch.compile`` this call runs eagerly (one graph break): each derived table is version-checked
        on every call (:mod:`retinatorch._cache`), so the compute after it, from the padding through the FFTs and
        the sparse sampling to the excitations, is one traced graph, and an in-place edit of any stage after
        compilation still takes effect. With field optics, ``zone`` picks the optics zone.
        """
        self._check_tables()
        o = self.zone_optics(zone)
        otf, sums = self._kernel_spectra(dtype, device, h, w, zone=zone)  # (3R, P, F1, F2)
        const = self.ambient_term(dtype, zone=zone).to(device).reshape(1, -1)
        padded = o.fft_shape((h, w))
        off_axis = ambient = None
        if o.off_axis_falloff:
            off_axis = o.off_axis_factor((h, w), dtype, device)
            ambient = self._ambient_image(off_axis, dtype, device, h, w, zone=zone)
            const = torch.zeros_like(const)
        return LowRankTables(otf, sums, const, self._sampling_tables(h, w, dtype), padded, off_axis, ambient)

    def _ambient_image(self, off_axis: torch.Tensor, dtype, device, h: int, w: int, zone=None) -> torch.Tensor:
        r"""``(1, 3R, H, W)``: the ambient light's reduced images when the off-axis factor ``R`` (``(H, W)``) makes
        it non-uniform: :math:`\sum_\lambda v_{cr}\Delta\lambda\,F\,T\,A_\lambda\,(R \circledast
        \mathrm{PSF}_\lambda)`, the convolution with the optics' padding (kept until a stage changes)."""

        o = self.zone_optics(zone)

        def build():
            otf, sums = self._ambient_kernels(o, dtype, device, h, w)
            zero = torch.zeros(1, otf.shape[0], dtype=dtype, device=device)
            return self._convolve_kernels(
                off_axis[None, None], otf[None], sums[None], zero, o.padding, o.fft_shape((h, w))
            )

        return self._derived.get(
            "ambient_image" if zone is None else f"ambient_image{zone}",
            self._kernel_sources(zone) + (off_axis,),
            build,
            key=(h, w, dtype, device, o.irradiance_factor(), self.qe_rank),
        )

    def reduced_images_lowrank(self, rgb: torch.Tensor, *, tables: LowRankTables | None = None) -> torch.Tensor:
        """The exact low-rank path up to the sampler: ``(B, P, H, W)`` -> ``(B, 3, R, H, W)``.

        Args:
            rgb: ``(B, P, H, W)`` display values in [0, 1].
            tables: :meth:`lowrank_tables` for this image size and dtype (looked up here when None).

        Raises:
            ValueError: the display is not linear in its intensities (``clip_negative`` on negative primaries),
                which the low-rank path cannot represent: use :meth:`forward_spectral`.
        """
        rgb = self._check_rgb(rgb)
        if tables is None:
            if self.field_optics:
                raise ValueError(
                    "with field optics the reduced images are per zone: pass tables=fe.lowrank_tables(..., zone=k)"
                )
            tables = self.lowrank_tables(rgb.shape[-2], rgb.shape[-1], rgb.dtype, rgb.device)
        return self._reduced_lowrank(rgb, tables)

    def _check_linear_display(self) -> None:
        """The low-rank paths (cones, zones, rods) need a display linear in its intensities."""
        if not self.display.is_linear:
            raise ValueError(
                "the low-rank path needs a display linear in its intensities, but this one clips its "
                "negative spectra (clip_negative=True): use fe.forward_spectral(rgb), or build the "
                "display with clip_negative=False (and the optics/sampler with allow_negative_*=True)"
            )

    def _plane_kernels(self, tables: LowRankTables):
        """The static path's kernels of the reduced images the types use (``qe_rank_choice.used_ranks``):
        ``(index into the 3R, otf, sums, ambient image)``, or None when every type uses all R (kept until the
        tables change)."""
        used, r = self.qe_rank_choice.used_ranks, tables.sampling.rank
        sel = [c * r + j for c in range(3) for j in range(used[c])]
        if len(sel) == 3 * r:
            return None

        def build():
            idx = torch.tensor(sel, device=tables.otf.device)
            amb = None if tables.ambient_image is None else tables.ambient_image[:, idx].contiguous()
            return idx, tables.otf[idx].contiguous(), tables.sums[idx].contiguous(), amb

        return self._derived.get("plane_kernels", (tables.otf, tables.sums, tables.ambient_image), build, key=used)

    def _convolved(
        self, rgb: torch.Tensor, tables: LowRankTables, otf, sums, const, padded_size, *, phase=None, extra=None
    ) -> tuple:
        """``(Σ_p lin_p ⊛ K_{o,p} + const (B, O, H, W), the luminance scale (B,) or None)`` of checked images: the
        display's linear intensities (with the off-axis falloff, before the PSF as in ISETBio) through the kernel
        spectra ``otf`` ``(O, P, F1, F2)`` on ``padded_size`` (:meth:`_convolve_kernels`), without the ambient image
        and the scale, which each caller adds where it is cheapest. Shared by the static, plane and moving paths."""
        self._check_linear_display()
        lin = self.display.linear_intensities(rgb)  # (B, P, H, W)
        scale = self.display.luminance_scale(lin)
        if tables.off_axis is not None:
            lin = lin * tables.off_axis
        b, _, h, w = lin.shape
        if b == 0:  # an empty batch: an empty result (the FFT libraries refuse zero-length transforms), in the
            return lin.new_zeros(b, otf.shape[0], h, w) + lin.sum(), scale  # graph (a zero-size backward works)
        _check_convolution_memory(lin, otf.shape[0], padded_size, "low-rank path")
        y = self._convolve_kernels(
            lin, otf[None], sums[None], const, self.optics.padding, padded_size, phase=phase, extra=extra
        )
        return y, scale

    def _plane_excitations(self, rgb: torch.Tensor, tables: LowRankTables, planes) -> torch.Tensor:
        """The static path's ``(B, N)`` from only the reduced images the types use ``(B, sum R_c, H, W)``
        (:meth:`_plane_kernels`; :meth:`_reduced_lowrank` computes all 3R). The sampling is linear, so the ambient
        image's excitations are added after it (computed once, kept with the tables), and the luminance scale
        multiplies the excitations rather than the images."""
        idx, otf, sums, amb = planes
        used, s = self.qe_rank_choice.used_ranks, self.sampler
        y, scale = self._convolved(rgb, tables, otf, sums, tables.const[:, idx], tables.padded_size)
        e = s.excitations_from_planes(y, used, tables=tables.sampling)
        if amb is not None:
            e = e + self._derived.get(
                "plane_ambient_excitations",
                (amb, *(tables.sampling.type_weights or ()), *(v for _, _, v in tables.sampling.csr)),
                lambda: s.excitations_from_planes(amb, used, tables=tables.sampling),
                key=used,
            )
        if scale is not None:
            e = e * scale.reshape(-1, 1)
        return e

    def _reduced_lowrank(self, rgb: torch.Tensor, tables: LowRankTables) -> torch.Tensor:
        """:meth:`reduced_images_lowrank` of checked images, with its tables (no look-up: traced as is)."""
        y, scale = self._convolved(rgb, tables, tables.otf, tables.sums, tables.const, tables.padded_size)
        if tables.ambient_image is not None:
            y = y + tables.ambient_image
        if scale is not None:
            y = y * scale.reshape(-1, 1, 1, 1)
        b, _, h, w = y.shape
        return y.reshape(b, 3, tables.sampling.rank, h, w)

    @_checks.full_precision
    def excitations(self, rgb: torch.Tensor, *, generator=None) -> torch.Tensor:
        """Low-rank path: ``(B, P, H, W)`` -> ``(B, N)`` (noise as the sampler's setting).

        Its look-ups come first (:meth:`lowrank_tables`), then the compute, which ``torch.compile`` captures as
        one graph."""
        return self.sampler.add_noise(self.mean_excitations(rgb), generator)

    @_checks.full_precision
    def mean_excitations(
        self, rgb: torch.Tensor, *, eye_positions_deg=None, eye_interpolation: str = "auto"
    ) -> torch.Tensor:
        r"""Noise-free excitations ``(B, N)`` of images ``(B, P, H, W)`` on the low-rank path.

        ``eye_positions_deg`` ``(B, 2)`` (x, y) degrees moves the retinal image across the cones: a cone at
        :math:`\mathbf p` sees the retinal image at :math:`\mathbf p + \mathbf e`, as the sampler's eye-movement path
        (:meth:`~retinatorch.mosaic.ConeMosaicSampling.mean_excitations`). Cones may move off the image into its
        padding, as ISETBio pads the optical image: up to :meth:`eye_room_px` beyond each side (by default 1/8 of the
        image, at least 0.5°), where the scene is the image's mean (the optics' ``padding="mean"``) or black
        (``"zero"``). The shift is a multiplier on the P image spectra (:func:`~retinatorch.optics.shift.shift_phase`),
        one complex multiply per frame and primary, with gradients to the positions.
        ``eye_interpolation="band-limited"``, the shift theorem, is exact where the pixel grid resolves the retinal
        image (a pixel no wider than :math:`\lambda_{min}/2p`, the Nyquist limit of the pupil's cut-off: 0.23 arcmin for
        a 3 mm pupil at 400 nm) and rings at the sharp edges of an aliased one; ``"linear"``, the exact Fourier form of
        linear interpolation, never overshoots but adds a second interpolation to the sampling's own (3% off the
        sampler's bilinear path at 0.25 arcmin, where the band-limited shift is within 0.25%); ``"auto"`` (default)
        picks band-limited where the grid resolves the image and linear elsewhere (:meth:`eye_interpolation_for`).

        With field optics (:class:`~retinatorch.optics.FieldOptics`) each cone's excitation is ISETBio's
        ``computeForOIensemble`` mix :math:`E_n = \sum_k w_{kn} E_n^{(k)}` of its excitations under each zone's
        optics (:meth:`merging_weights`), each zone on the exact low-rank path.
        """
        rgb = self._check_rgb(rgb)
        h, w = rgb.shape[-2:]
        s = self.sampler
        if eye_positions_deg is not None:
            return self._moving_excitations(rgb, eye_positions_deg, eye_interpolation)
        if not self.field_optics or self.n_zones == 1:  # one zone's weights are all 1: the plain path
            tables = self.lowrank_tables(h, w, rgb.dtype, rgb.device, zone=0 if self.field_optics else None)
            planes = self._plane_kernels(tables)

            def chunk(x):  # the reduced images each type uses only (one inverse FFT each), when that is fewer
                if planes is None:
                    return s.excitations_from_reduced(self._reduced_lowrank(x, tables), tables=tables.sampling)
                return self._plane_excitations(x, tables, planes)

            n_kernels = tables.otf.shape[0] if planes is None else planes[0].numel()
            n = _images_per_chunk(rgb, n_kernels, tables.padded_size)
            if n >= rgb.shape[0]:
                return chunk(rgb)
            # (the rows of a batch are independent: the same numbers, image by image)
            return torch.cat([chunk(rgb[i : i + n]) for i in range(0, rgb.shape[0], n)])
        return self._zoned_excitations(rgb)

    @torch.compiler.disable
    def zone_windows(self, h: int, w: int) -> list:
        r"""Where each optics zone is computed for ``(H, W)`` images: a :class:`ZoneWindow` per zone that reaches a
        cone (kept until the cone positions, the sampling or the zones change).

        A zone's merging weight is zero beyond one spacing from its centre, so its excitations are needed only for
        the cones within it, and its retinal image only over their pixels (the output box); that image depends
        only on the display image within the PSF's half-width of it (the input box). Convolving each zone over its
        input box alone (:meth:`mean_excitations`) gives the same excitations as over the whole image, at a cost
        that grows with the field's area times the number of zones over each point (about 3.6 for the raised
        cosine on the hexagonal grid), not with K times the whole image.
        """
        if not self.field_optics:
            raise ValueError("zone_windows needs field optics (a FieldOptics front end)")
        h, w = _checks.check_size2((h, w), "(h, w)")
        full = self._sampling_tables(h, w)
        weights = self.merging_weights()
        kernel_px = tuple(self.optics.zone_optics(k).psf_size_px for k in range(self.n_zones))

        def build():
            windows = []
            for k in range(self.n_zones):
                cones = torch.nonzero(weights[k] > 0).flatten()
                if cones.numel() == 0:
                    continue  # a zone over no cone (the mosaic is smaller than the zones' region)
                sampling, (r0, r1, c0, c1) = window_sampling_tables(full, cones)
                m = kernel_px[k] // 2
                box = (max(r0 - m, 0), min(r1 + m, h), max(c0 - m, 0), min(c1 + m, w))
                windows.append(ZoneWindow(k, cones, weights[k, cones], (r0, r1, c0, c1), box, sampling))
            return windows

        sources = tuple(t for triplet in full.csr for t in triplet) + (weights,)
        return self._derived.get("zone_windows", sources, build, key=(h, w, kernel_px, self.qe_rank))

    def _zone_batches(self, h: int, w: int, per_batch: int) -> list:
        """The zones of :meth:`zone_windows` in :class:`_ZoneBatch` es of ``per_batch``, each convolved on one
        shared grid and sampled by one CSR matrix (kept until the windows change)."""
        windows = self.zone_windows(h, w)

        def build():
            batches = []
            for start in range(0, len(windows), per_batch):
                group = tuple(windows[start : start + per_batch])
                hw = max(i1 - i0 for (i0, i1, _, _) in (win.input_box for win in group))
                ww = max(j1 - j0 for (_, _, j0, j1) in (win.input_box for win in group))
                kernel_px = max(self.zone_optics(win.zone).psf_size_px for win in group)
                crows, cols, vals, rows, offset = [], [], [], [], 0
                for slot, win in enumerate(group):
                    (i0, _, j0, _), (r0, _, c0, c1) = win.input_box, win.output_box
                    for c, ((crow, col, val), index) in enumerate(zip(win.sampling.csr, win.sampling.cone_index)):
                        row, px = col // (c1 - c0) + (r0 - i0), col % (c1 - c0) + (c0 - j0)
                        cols.append(((slot * 3 + c) * hw + row) * ww + px)
                        vals.append(val)
                        crows.append(crow[1:] + offset)
                        offset += int(crow[-1])
                        n = index.numel()
                        sums = torch.zeros(n, dtype=val.dtype).index_add_(
                            0, torch.repeat_interleave(torch.arange(n), crow.diff()), val
                        )
                        rows.append((win.cones[index], win.weights[index], torch.full((n,), slot), c, sums))
                batches.append(
                    _ZoneBatch(
                        group,
                        (hw, ww),
                        kernel_px,
                        self.optics.zone_optics(group[0].zone).fft_shape((hw, ww), kernel_px),
                        (torch.cat([crows[0].new_zeros(1)] + crows), torch.cat(cols), torch.cat(vals)),
                        torch.cat([r[0] for r in rows]),
                        torch.cat([r[1] for r in rows]),
                        torch.cat([r[2] for r in rows]),
                        torch.cat([torch.full_like(r[2], r[3]) for r in rows]),
                        torch.cat([r[4] for r in rows]),
                    )
                )
            return batches

        sources = tuple(win.cones for win in windows) + tuple(win.sampling.csr[0][2] for win in windows)
        return self._derived.get("zone_batches", sources, build, key=(h, w, per_batch))

    def _zone_kernel_spectra(self, batch: _ZoneBatch, dtype, device) -> tuple:
        """A batch of zones' effective kernels zero-padded to the batch's PSF size and transformed on its grid:
        ``(G, 3R, P, F1, F2)``, their sums ``(G, 3R, P)``, and the ambient light's kernels' ``(G, 3R, 1, F1, F2)``
        and sums (None without the off-axis falloff; kept until a stage changes)."""
        optics = [self.zone_optics(win.zone) for win in batch.windows]
        falloff = self.optics.off_axis_falloff

        def spectrum(o, kern):
            m = (batch.kernel_px - kern.shape[-1]) // 2
            kern = nn.functional.pad(kern.to(device), (m, m, m, m))
            return o.kernel_spectrum(kern, batch.window_size), kern.flatten(-2).sum(-1)

        def build():
            image, ambient = [], []
            for win, o in zip(batch.windows, optics):
                kern = self.effective_kernels(dtype, zone=win.zone)  # (3, R, P, k, k)
                image.append(spectrum(o, kern.reshape(-1, *kern.shape[2:])))
                if falloff:
                    ambient.append(spectrum(o, self._ambient_spatial_kernels(o, dtype)))
            stack = [torch.stack([sp[i] for sp in image]) for i in (0, 1)]
            stack += [torch.stack([sp[i] for sp in ambient]) for i in (0, 1)] if falloff else [None, None]
            return tuple(stack)

        sources = tuple(t for win in batch.windows for t in self._kernel_sources(win.zone))
        factors = tuple(o.irradiance_factor() for o in optics)
        return self._derived.get(
            f"zone_kernels{batch.windows[0].zone}",
            sources,
            build,
            key=(
                tuple(win.zone for win in batch.windows),
                batch.grid,
                batch.kernel_px,
                dtype,
                device,
                factors,
                falloff,
                self.qe_rank,
            ),
        )

    @staticmethod
    def _sample_zone_batch(batch: _ZoneBatch, x: torch.Tensor, otf: torch.Tensor, mu, sums) -> torch.Tensor:
        r"""``(rows, B, R)``: each batch row's cone sampling of :math:`\sum_p x_p \circledast K_{k,c,r,p}` (its zone
        k, its cone type c), over the zones' windows of ``x`` ``(B, P, H, W)`` (the mean ``mu`` ``(B, P, 1, 1)``
        removed, or None), plus what the mean contributes through the kernels' ``sums`` ``(G, 3R, P)``."""
        g, (hw, ww), (hp, wp) = len(batch.windows), batch.window_size, batch.grid
        b, p = x.shape[:2]
        stack = x.new_zeros(g, b, p, hp, wp)  # each window at the corner of its zero-padded grid
        for slot, win in enumerate(batch.windows):
            i0, i1, j0, j1 = win.input_box
            stack[slot, :, :, : i1 - i0, : j1 - j0] = x[..., i0:i1, j0:j1]
        spec = _primary_products(torch.fft.rfft2(stack), otf[:, None])  # (G, B, 3R, F1, F2)
        r = otf.shape[1] // 3
        y = irfft2_cropped(spec, (hp, wp), (hw, ww)).reshape(g, b, 3, r, hw, ww)
        dense = y.permute(0, 2, 4, 5, 1, 3).reshape(g * 3 * hw * ww, b * r)  # one copy: (zone, type, pixel) x (B·R)
        z = csr_matmul(*batch.csr, dense, batch.row_cone.numel()).reshape(-1, b, r)
        if mu is not None:  # the sampling is linear: the mean's uniform image adds mean x sum x the row's weights
            term = torch.einsum("bp,gop->gbo", mu[..., 0, 0], sums).reshape(g, b, 3, r)
            slot, kind = batch.row_slot.to(x.device), batch.row_type.to(x.device)
            z = z + term[slot, :, kind] * batch.row_sum.to(dtype=x.dtype, device=x.device)[:, None, None]
        return z

    def _zoned_excitations(self, rgb: torch.Tensor) -> torch.Tensor:
        r""":meth:`mean_excitations` with field optics: :math:`E_n = \sum_k w_{kn} E_n^{(k)}`, each zone's low-rank
        path convolved over its window alone (:meth:`zone_windows`), the windows of a batch of zones stacked on one
        grid (one forward and one inverse FFT call, one sparse sampling): the same numbers as K passes over the whole
        image, since the windows hold every pixel whose light reaches the zone's cones."""
        s = self.sampler
        self._check_linear_display()
        h, w = rgb.shape[-2:]
        dtype, device = rgb.dtype, rgb.device
        full = self._sampling_tables(h, w)
        lin = self.display.linear_intensities(rgb)  # (B, P, H, W)
        scale = self.display.luminance_scale(lin)
        b, p = lin.shape[:2]
        if b == 0:
            return lin.new_zeros(0, s.n_cones) + lin.sum()
        off_axis = None
        if self.optics.off_axis_falloff:  # the zones share the image's field position, so its falloff
            off_axis = self.optics.zone_optics(0).off_axis_factor((h, w), dtype, device)
            lin = lin * off_axis
        padding = self.optics.padding
        mu = lin.mean(dim=(-2, -1), keepdim=True) if padding == "mean" else None  # the whole image's mean pads it
        x = lin - mu if mu is not None else lin
        r = full.rank
        windows = self.zone_windows(h, w)
        area = max((i1 - i0) * (j1 - j0) for (i0, i1, j0, j1) in (win.input_box for win in windows))
        # one image's share of a zone in a batch: its window, its spectra, the 3R products and inverse transforms;
        # the zones are batched for one image (so the batches, and their cached tables, do not depend on B) and
        # the images go through them in chunks that keep a batch within the budget
        per_zone = lin.element_size() * (4 * p + 8 * 3 * r) * area
        per_batch = int(max(1, min(len(windows), _ZONE_BATCH_BYTES // per_zone)))
        images = int(max(1, _ZONE_BATCH_BYTES // (per_zone * per_batch)))
        coeff = full.coefficients.to(dtype=dtype, device=device)
        aperture = full.scale.to(dtype=dtype, device=device) if full.scale.ndim else full.scale
        out = []
        for i in range(0, b, images):
            xi, mui = x[i : i + images], None if mu is None else mu[i : i + images]
            part = lin.new_zeros(s.n_cones, xi.shape[0])
            for batch in self._zone_batches(h, w, per_batch):
                otf, sums, amb_otf, amb_sums = self._zone_kernel_spectra(batch, dtype, device)
                _check_convolution_memory(  # (a stand-in of the batch's stacked windows' shape, dtype and device)
                    x.new_empty(len(batch.windows) * xi.shape[0], p, 1, 1), 3 * r, batch.grid, "zoned low-rank path"
                )
                z = self._sample_zone_batch(batch, xi, otf, mui, sums)
                z = z + self._zone_ambient(batch, off_axis, amb_otf, amb_sums, dtype, device)
                cone = batch.row_cone.to(device)
                e = (z * coeff[cone][:, None]).sum(-1)  # (rows, B)
                weight = batch.row_weight.to(dtype=dtype, device=device)
                weight = weight * (aperture[cone] if full.scale.ndim else aperture)
                part = part.index_add(0, cone, e * weight[:, None])
            out.append(part.T)
        out = torch.cat(out) if len(out) > 1 else out[0]
        return out * scale.reshape(-1, 1) if scale is not None else out

    def _zone_ambient(self, batch: _ZoneBatch, off_axis, amb_otf, amb_sums, dtype, device) -> torch.Tensor:
        """``(rows, 1, R)``: the ambient light's sampled reduced images of a batch's rows: uniform without the
        falloff (:meth:`ambient_term`), else the falloff image ``R`` through the ambient kernels (kept until a
        stage changes)."""

        def build():
            if off_axis is None:
                const = torch.stack([self.ambient_term(dtype, zone=win.zone) for win in batch.windows]).to(device)
                slot, kind = batch.row_slot.to(device), batch.row_type.to(device)
                z = const[slot, kind] * batch.row_sum.to(dtype=dtype, device=device)[:, None]
                return z[:, None]
            image = off_axis[None, None]
            mu = image.mean(dim=(-2, -1), keepdim=True) if self.optics.padding == "mean" else None
            return self._sample_zone_batch(batch, image - mu if mu is not None else image, amb_otf, mu, amb_sums)

        sources = tuple(t for win in batch.windows for t in self._kernel_sources(win.zone)) + (off_axis, batch.row_cone)
        return self._derived.get(
            f"zone_ambient{batch.windows[0].zone}",
            sources,
            build,
            key=(tuple(win.zone for win in batch.windows), batch.grid, dtype, device, off_axis is None, self.qe_rank),
        )

    def eye_interpolation_for(self) -> str:
        """What ``eye_interpolation="auto"`` uses: ``"band-limited"`` where the pixel grid resolves the retinal image
        (pixel size <= the shortest wavelength / (2 × pupil diameter), radians), else ``"linear"``."""
        o = self.optics
        lam_min_m = float(o.wavelengths_nm.min()) * 1e-9
        resolved = math.radians(o.pixel_size_deg) <= lam_min_m / (2 * o.pupil_diameter_mm * 1e-3)
        return "band-limited" if resolved else "linear"

    def eye_room_px(self, h: int, w: int) -> tuple:
        """``(rows, columns)``: how far beyond each side of an ``(H, W)`` image cones may move, in pixels.

        There the scene is the image's padding (the optics' ``padding``: its mean in linear intensities, ISETBio's
        'mean photons', or black with ``"zero"``), and the retinal image is the exact blur of the padded scene.
        ``eye_room_deg`` sets it; by default it is :attr:`FrontEndDefaults.eye_room_fraction` (1/8, as ISETBio
        pads) of the image's size along each axis, and at least :attr:`FrontEndDefaults.eye_room_min_deg` (0.5°,
        room for fixational paths of seconds). A path that moves a cone (with its aperture) further is refused with
        a clear error.
        """
        if self.eye_room_deg is not None:
            room = self.eye_room_deg / self.optics.pixel_size_deg
            return (room, room)
        floor = DEFAULTS.eye_room_min_deg / self.optics.pixel_size_deg
        return (max(DEFAULTS.eye_room_fraction * h, floor), max(DEFAULTS.eye_room_fraction * w, floor))

    def _moving_excitations(self, rgb: torch.Tensor, eye_positions_deg, interpolation: str) -> torch.Tensor:
        """:meth:`mean_excitations` with eye positions ``(B, 2)``: the low-rank path on a grid padded for the
        largest shift, the shift as a phase ramp, the static sampling matrices."""
        if self.field_optics:
            raise ValueError("eye movements through field optics are not supported yet: use one WavefrontOptics")
        e = _checks.check_finite(_checks.check_tensor(eye_positions_deg, "eye_positions_deg"), "eye_positions_deg")
        b, _, h, w = rgb.shape
        if tuple(e.shape) != (b, 2):
            raise ValueError(f"eye_positions_deg must have shape ({b}, 2) for {b} images, got {tuple(e.shape)}")
        self.sampler.check_eye_positions(
            e, (h, w), room_px=self.eye_room_px(h, w), remedy="eye_room_deg= of the FrontEnd (FrontEnd.human)"
        )
        dtype, dev = rgb.dtype, rgb.device
        e = e.to(dtype=dtype, device=dev)
        pix = self.optics.pixel_size_deg
        shift_r, shift_c = -e[:, 1] / pix, e[:, 0] / pix  # the image at p + e: rows grow downwards (y up)
        # room for the largest shift on each side (in steps of 8 px, so the kernel spectra are reused across calls)
        mr, mc = (8 * math.ceil(float(v.detach().abs().max()) / 8) if b else 0 for v in (shift_r, shift_c))
        tables = self.lowrank_tables(h, w, dtype, dev)
        otf, sums = self._kernel_spectra(dtype, dev, h + mr, w + mc, cache_name="moving_kernels")
        padded = self.optics.fft_shape((h + mr, w + mc))
        const = self.ambient_term(dtype).to(dev).reshape(1, -1)
        amb = None
        if tables.off_axis is not None:  # the falloff before the PSF; the ambient is the image R, shifted with the rest
            amb_otf, amb_sums = self._ambient_kernel_spectra(dtype, dev, h + mr, w + mc)
            amb_xf, amb_mu = _image_spectrum(tables.off_axis.expand(1, 1, h, w), self.optics.padding, padded)
            if amb_mu is not None:  # (the same for every frame: its mean enters through the kernels' sums)
                const = amb_mu.reshape(1, 1) * amb_sums.reshape(1, -1)
            else:
                const = torch.zeros_like(const)
            amb = (amb_xf[:, 0], amb_otf[:, 0])  # (1, F1, F2), (3R, F1, F2)
        if b == 0:
            return rgb.new_zeros(0, self.sampler.n_cones) + rgb.sum()
        _check_convolution_memory(rgb, otf.shape[0], padded, "moving-eye low-rank path")
        if interpolation == "auto":
            interpolation = self.eye_interpolation_for()
        r = tables.sampling.rank
        n = _images_per_chunk(rgb, otf.shape[0], padded)
        out = []
        for i in range(0, b, n):  # in chunks on the CPU (as the static path; each decoded there, in cache)
            phase = shift_phase(padded, shift_r[i : i + n], shift_c[i : i + n], interpolation=interpolation)
            y, scale = self._convolved(rgb[i : i + n], tables, otf, sums, const, padded, phase=phase, extra=amb)
            if scale is not None:
                y = y * scale.reshape(-1, 1, 1, 1)
            reduced = y.reshape(y.shape[0], 3, r, h, w)
            out.append(self.sampler.excitations_from_reduced(reduced, tables=tables.sampling))
        return out[0] if len(out) == 1 else torch.cat(out)

    @_checks.full_precision
    def forward_spectral(self, rgb: torch.Tensor, *, generator=None) -> torch.Tensor:
        """The plain stage-by-stage path: display -> full spectral optics -> sampling, ``(B, N)``."""
        rgb = self._check_rgb(rgb)
        if self.field_optics:  # ISETBio's computeForOIensemble: K retinal images, each cone's K excitations mixed
            radiance = self.display(rgb)
            weights = self.merging_weights().to(dtype=radiance.dtype, device=radiance.device)
            mean = sum(
                weights[k] * self.sampler.mean_excitations(self.optics.zone_optics(k)(radiance))
                for k in range(self.n_zones)
            )
            return self.sampler.add_noise(mean, generator)
        irradiance = self.optics(self.display(rgb))
        cones = self.sampler.add_noise(self.sampler.mean_excitations(irradiance), generator)
        if self.rod_sampler is None:
            return cones
        rods = self.rod_sampler.add_noise(self.rod_sampler.mean_excitations(irradiance), generator)
        return ReceptorResponses(cones, rods)

    @_checks.full_precision
    def retinal_image(self, rgb: torch.Tensor) -> torch.Tensor:
        """Spectral retinal irradiance ``(B, L, H, W)`` (the full spectral path's intermediate); with field optics
        one per zone, ``(B, K, L, H, W)``."""
        rgb = self._check_rgb(rgb)
        return self.optics(self.display(rgb))

    @_checks.full_precision
    def forward(
        self,
        rgb: torch.Tensor,
        *,
        dt_s: float | None = None,
        generator=None,
        params: dict | None = None,
        return_params: bool = False,
        eye_positions_deg=None,
        eye_interpolation: str = "auto",
    ):
        """Excitations ``(B, N)`` of images ``(B, P, H, W)``, or photocurrents ``(B, T, N)`` of videos.

        ``eye_positions_deg``: ``(B, T, 2)`` for videos (``(B, 2)`` for images), degrees, e.g. the paths of
        :meth:`FixationalEyeMovements.sample <retinatorch.mosaic.FixationalEyeMovements.sample>` at the video's frame
        times: each frame's retinal image moves across the cones on the low-rank path (:meth:`mean_excitations`), so a
        fixating eye's photocurrents come from one call, ``fe(video, dt_s=dt, eye_positions_deg=paths)``;
        ``eye_interpolation`` as :meth:`mean_excitations`.

        With augmentations (:attr:`augment`) and in training mode, each image (video) first gets its drawn
        display, mean luminance, eye and placement, all on the low-rank path (:meth:`augmented_excitations`);
        ``params`` (from :meth:`augment_parameters` or an earlier ``return_params=True``) replays them exactly,
        and ``generator`` draws them (and the photon noise). In eval mode, or without augmentations, ``params``
        must be None.

        Returns:
            The output, or ``(output, params)`` with ``return_params`` (``params`` None without augmentation).
        """
        _checks.check_tensor(rgb, "rgb")
        self._check_layout(rgb)
        augmenting = self.augment is not None and self.training
        if params is not None and not augmenting:
            raise ValueError(
                "params replays augmentations, but this front end applies none now: "
                + ("it has no augment layers" if self.augment is None else "it is in eval mode (call fe.train())")
            )
        _checks.check_ndim(rgb, "rgb", (4, 5), "(B, P, H, W) or (B, T, P, H, W)")
        video = rgb.ndim == 5
        if eye_positions_deg is not None:
            if augmenting or self.rod_sampler is not None:
                raise ValueError(
                    "eye_positions_deg works with cones and without augmentations so far (in training mode the "
                    "fixation augmentation moves the eye): call fe.eval(), or build the front end without rods"
                )
            e = _checks.check_tensor(eye_positions_deg, "eye_positions_deg")
            expected = (rgb.shape[0], rgb.shape[1], 2) if video else (rgb.shape[0], 2)
            if tuple(e.shape) != expected:
                raise ValueError(
                    f"eye_positions_deg must have shape {expected} for rgb of shape {tuple(rgb.shape)}, got "
                    f"{tuple(e.shape)}"
                )
            frames = rgb.reshape(-1, *rgb.shape[-3:])
            mean = self.mean_excitations(
                frames, eye_positions_deg=e.reshape(-1, 2), eye_interpolation=eye_interpolation
            )
            exc = self.sampler.add_noise(mean, generator)
            exc = exc.reshape(*rgb.shape[: rgb.ndim - 3], exc.shape[-1])
            out = self._rgc_output(exc if not video else self._video_output(exc, dt_s), dt_s, generator)
            return (out, None) if return_params else out
        if augmenting:
            noise_gen = noise_generator(generator, self.sampler)
            if params is None:
                params = self.augment_parameters(rgb.shape[0], generator, frames=rgb.shape[1] if video else None)
            exc = self.augmented_excitations(rgb, params, generator=noise_gen)
        elif not video:
            exc = self.excitations(rgb, generator=generator)
        else:
            b, t = rgb.shape[:2]
            exc = self.excitations(rgb.reshape(b * t, *rgb.shape[2:]), generator=generator)
            exc = exc.reshape(b, t, exc.shape[-1])
        out = self._rgc_output(exc if not video else self._video_output(exc, dt_s), dt_s, generator)
        if self.rod_sampler is not None:
            out = ReceptorResponses(out, self._rod_output(rgb, dt_s, generator))
        return (out, params) if return_params else out

    def _check_rgc(self, rgc):
        """The midget RGC layer checked against the cones (None without one)."""
        if rgc is None:
            return None
        if not isinstance(rgc, MidgetRGCLayer):
            raise TypeError(f"rgc must be a MidgetRGCLayer or None, got {type(rgc).__name__}")
        n = self.sampler.positions_deg.shape[0]
        if rgc.n_cones != n:
            raise ValueError(f"the rgc layer pools {rgc.n_cones} cones, the sampler has {n}")
        if self.rod_sampler is not None:
            raise ValueError("a front end with rods takes no rgc layer yet")
        return rgc

    def _rgc_output(self, out: torch.Tensor, dt_s, generator):
        """The cones' output (excitations or photocurrents) through the midget RGC layer, if any (#28): every path
        of :meth:`forward` (static, video, moving eye, augmented) ends here."""
        return out if self.rgc is None else self.rgc(out, dt_s=dt_s, generator=generator)

    def _video_output(self, exc: torch.Tensor, dt_s):
        if self.photocurrent is None:
            return exc
        if dt_s is None:
            raise ValueError("dt_s is required for a video through a photocurrent stage")
        rate = exc / self.sampler.integration_time_s
        if self._linear_is_enough(rate):
            return self._linear_photocurrent(rate, dt_s)
        return self.photocurrent(rate, dt_s=dt_s)

    # ------------------------------------------------------------------ rods
    def _check_rods(self, rod_sampler, rod_photocurrent):
        """The rods' stages checked against the others (None, None without rods)."""
        if rod_sampler is None:
            if rod_photocurrent is not None:
                raise ValueError("rod_photocurrent needs a rod_sampler")
            return None, None
        if not isinstance(rod_sampler, RodSampling):
            raise TypeError(f"rod_sampler must be a RodSampling or None, got {type(rod_sampler).__name__}")
        if rod_photocurrent is not None and not isinstance(rod_photocurrent, PhotocurrentODE):
            raise TypeError(
                f"rod_photocurrent must be a PhotocurrentODE or None, got {type(rod_photocurrent).__name__}"
            )
        if self.augment is not None:
            raise ValueError("a front end with rods takes no augment layers yet")
        wl, ref = rod_sampler.wavelengths_nm, self.sampler.wavelengths_nm
        problems = []
        if wl.shape != ref.shape or not torch.allclose(wl, ref, rtol=0, atol=1e-9):
            problems.append("the rod sampler's wavelengths differ from the cone sampler's")
        if abs(rod_sampler.pixel_size_deg - self.optics.pixel_size_deg) > 1e-12 * self.optics.pixel_size_deg:
            problems.append(
                f"pixel sizes differ: optics {self.optics.pixel_size_deg:.6g} deg, rod sampler "
                f"{rod_sampler.pixel_size_deg:.6g} deg"
            )
        if self.image_size is not None and rod_sampler.image_size not in (None, tuple(self.image_size)):
            problems.append(f"image sizes differ: front end {self.image_size}, rod sampler {rod_sampler.image_size}")
        if self.optics.off_axis_falloff and _differ(self.optics.image_center_deg, rod_sampler.image_center_deg):
            problems.append("image centres differ between the optics and the rod sampler")
        if problems:
            raise ValueError("the rod stages do not agree: " + "; ".join(problems))
        return rod_sampler, rod_photocurrent

    def _no_rods(self):
        if self.rod_sampler is None:
            raise ValueError("this front end has no rods (build it with FrontEnd.human(..., rods=True))")
        return self.rod_sampler

    def rod_effective_kernels(self, dtype=torch.float64) -> torch.Tensor:
        r"""The rods' effective kernels ``(R, P, K, K)``: :math:`K_{r,k} = F \sum_\lambda v_r(\lambda)\Delta\lambda\,
        T_\text{lens}(\lambda)\,\mathrm{spd}_k(\lambda)\,\mathrm{PSF}_\lambda` (the cones' formula with the rods'
        basis: R = 1 without the macular pigment, else its SVD rank)."""
        d, o, s = self.display, self.optics, self._no_rods()
        spec = (s.qe_basis * s.delta_nm)[:, None, :] * (o.lens_transmittance() * d.spd_quanta)[None]
        spec = spec * o.irradiance_factor()  # (R, P, L)
        return torch.einsum("rkl,lij->rkij", spec.to(dtype), o.psf(dtype))

    def rod_ambient_term(self, dtype=torch.float64) -> torch.Tensor:
        """``(R,)``: the ambient light's contribution to the rods' reduced images."""
        d, o, s = self.display, self.optics, self._no_rods()
        amb = o.irradiance_factor() * o.lens_transmittance() * d.ambient_quanta
        return torch.einsum("rl,l->r", s.qe_basis * s.delta_nm, amb).to(dtype)

    def _rod_kernel_spectra(self, dtype, device, h: int, w: int):
        d, o, s = self.display, self.optics, self._no_rods()

        def build():
            kern = self.rod_effective_kernels(dtype).to(device)  # (R, P, K, K)
            return o.kernel_spectrum(kern, (h, w)), kern.reshape(*kern.shape[:2], -1).sum(-1)

        sources = (o.psf(torch.float64), o.lens_transmittance(), d.spd_quanta, d.ambient_quanta, s.qe_basis, s.delta_nm)
        return self._derived.get(
            "rod_kernels", sources, build, key=(h, w, dtype, device, o.irradiance_factor(), o.padding)
        )

    def rod_reduced_images_lowrank(self, rgb: torch.Tensor) -> torch.Tensor:
        """The rods' exact low-rank path up to their sampler: ``(B, P, H, W)`` -> ``(B, R, H, W)``; P forward and R
        inverse FFTs (the cones' path does P and 3R), then one sparse product in :meth:`rod_excitations`."""
        s = self._no_rods()
        rgb = self._check_rgb(rgb)
        self._check_linear_display()
        self._check_tables()
        lin = self.display.linear_intensities(rgb)
        scale = self.display.luminance_scale(lin)
        b, p, h, w = lin.shape
        r = s.qe_rank
        if b == 0:
            return lin.new_zeros(b, r, h, w) + lin.sum()
        hp, wp = self.optics.fft_shape((h, w))
        _check_convolution_memory(lin, r, (hp, wp), "rod low-rank path")
        otf, sums = self._rod_kernel_spectra(lin.dtype, lin.device, h, w)
        const = self.rod_ambient_term(lin.dtype).to(lin.device).reshape(1, r)
        ambient = None
        if self.optics.off_axis_falloff:  # the optics' per-pixel factor R on the radiance, before the PSF
            lin = lin * self.optics.off_axis_factor((h, w), lin.dtype, lin.device)
            ambient = self._rod_ambient_image(lin.dtype, lin.device, h, w)  # (1, R, H, W): A (R ⊛ PSF)
            const = torch.zeros_like(const)
        y = self._convolve_kernels(lin, otf[None], sums[None], const, self.optics.padding, (hp, wp))
        if ambient is not None:
            y = y + ambient
        return y * scale.reshape(-1, 1, 1, 1) if scale is not None else y

    def _rod_ambient_image(self, dtype, device, h: int, w: int) -> torch.Tensor:
        """``(1, R, H, W)``: the ambient light through the off-axis factor and the PSF (kept until a stage changes)."""
        d, o, s = self.display, self.optics, self._no_rods()

        def build():
            spec = (s.qe_basis * s.delta_nm) * (o.lens_transmittance() * d.ambient_quanta) * o.irradiance_factor()
            kern = torch.einsum("rl,lij->rij", spec.to(dtype), o.psf(dtype)).to(device)[:, None]  # (R, 1, K, K)
            otf = o.kernel_spectrum(kern, (h, w))
            factor = o.off_axis_factor((h, w), dtype, device)[None, None]
            zero = torch.zeros(1, kern.shape[0], dtype=dtype, device=device)
            return self._convolve_kernels(
                factor, otf[None], kern.sum((-2, -1))[None], zero, o.padding, o.fft_shape((h, w))
            )

        sources = (o.psf(torch.float64), o.lens_transmittance(), d.ambient_quanta, s.qe_basis, s.delta_nm)
        return self._derived.get(
            "rod_ambient", sources, build, key=(h, w, dtype, device, o.irradiance_factor(), o.padding)
        )

    @_checks.full_precision
    def rod_excitations(self, rgb: torch.Tensor, *, generator=None) -> torch.Tensor:
        """Rods' low-rank path: ``(B, P, H, W)`` -> ``(B, N_rods)`` (noise as the rod sampler's setting)."""
        s = self._no_rods()
        return s.add_noise(s.excitations_from_reduced(self.rod_reduced_images_lowrank(rgb)), generator)

    def _rod_output(self, rgb: torch.Tensor, dt_s, generator) -> torch.Tensor:
        if rgb.ndim == 4:
            return self.rod_excitations(rgb, generator=generator)
        b, t = rgb.shape[:2]
        exc = self.rod_excitations(rgb.reshape(b * t, *rgb.shape[2:]), generator=generator).reshape(b, t, -1)
        if self.rod_photocurrent is None:
            return exc
        if dt_s is None:
            raise ValueError("dt_s is required for a video through a photocurrent stage")
        return self.rod_photocurrent(exc / self.rod_sampler.integration_time_s, dt_s=dt_s)

    def _check_layout(self, rgb: torch.Tensor) -> None:
        """A clear message for channels-last input ``(B, H, W, P)`` (or ``(B, T, H, W, P)``)."""
        p = self.display.n_primaries
        if rgb.ndim in (4, 5) and rgb.shape[-3] != p and rgb.shape[-1] == p:
            lead = "(B, T, " if rgb.ndim == 5 else "(B, "
            raise ValueError(
                f"rgb must be channels-first {lead}{p}, H, W), got shape {tuple(rgb.shape)}, which looks "
                f"channels-last {lead}H, W, {p}): pass rgb.movedim(-1, {rgb.ndim - 3})"
            )

    # ------------------------------------------------------------------ augmentation
    _AUGMENT_KINDS = (
        ("display", RandomDisplay),
        ("luminance", RandomLuminance),
        ("eye", RandomEye),
        ("fixation", RandomFixation),
        ("observer", RandomObserver),
    )

    def _check_augment(self, augment):
        """The augmentation layers as an ``nn.ModuleDict``, checked against the stages (or None)."""
        if augment is None:
            return None
        if not isinstance(augment, (dict, nn.ModuleDict)):
            raise TypeError(f"augment must be a dict of augmentation layers or None, got {type(augment).__name__}")
        kinds = dict(self._AUGMENT_KINDS)
        layers = dict(augment.items())
        for name, layer in layers.items():
            if name not in kinds:
                raise ValueError(f"augment keys must be among {list(kinds)}, got {name!r}")
            if not isinstance(layer, kinds[name]):
                raise TypeError(f"augment[{name!r}] must be a {kinds[name].__name__}, got {type(layer).__name__}")
        wl = self.sampler.wavelengths_nm
        grids = {}
        if "display" in layers:
            for d in layers["display"].layers:
                grids[f"display {d.display.name!r}"] = d.wavelengths_nm
                if not d.is_linear:
                    raise ValueError(
                        f"augment['display'] display {d.display.name!r} clips its negative spectra, which the "
                        "front end's low-rank path cannot represent: build the RandomDisplay with clip_negative=False"
                    )
                if d.n_primaries != self.display.n_primaries:
                    raise ValueError(
                        f"augment['display'] display {d.display.name!r} has {d.n_primaries} primaries, the front "
                        f"end's display {self.display.n_primaries}"
                    )
        if "luminance" in layers:
            grids["luminance"] = layers["luminance"].wavelengths_nm
        if "eye" in layers:
            eye_optics = layers["eye"].optics
            grids["eye"] = eye_optics.wavelengths_nm
            if abs(eye_optics.pixel_size_deg - self.sampler.pixel_size_deg) > 1e-12 * self.sampler.pixel_size_deg:
                raise ValueError(
                    f"augment['eye'] has pixels of {eye_optics.pixel_size_deg:.6g} deg, the sampler "
                    f"{self.sampler.pixel_size_deg:.6g} deg"
                )
            if eye_optics.off_axis_falloff and _differ(eye_optics.image_center_deg, self.sampler.image_center_deg):
                raise ValueError(
                    f"augment['eye'] evaluates the off-axis falloff at {eye_optics.image_center_deg} deg, the sampler "
                    f"places the image at {self.sampler.image_center_deg} deg (build the RandomEye with "
                    "image_center_deg=sampler.image_center_deg, or off_axis_falloff=False)"
                )
        for name, g in grids.items():
            if g.shape != wl.shape or not torch.allclose(g.to(wl), wl, rtol=0, atol=1e-9):
                raise ValueError(f"augment's {name} has another wavelength grid than the front end's")
        if "fixation" in layers and layers["fixation"].sampler is not self.sampler:
            raise ValueError("augment['fixation'] must wrap this front end's sampler (RandomFixation(fe.sampler))")
        if "observer" in layers and layers["observer"].sampler is not self.sampler:
            raise ValueError("augment['observer'] must wrap this front end's sampler (RandomObserver(fe.sampler))")
        return nn.ModuleDict({name: layers[name] for name, _ in self._AUGMENT_KINDS if name in layers})

    def augment_parameters(self, batch_size: int, generator=None, frames: int | None = None) -> dict:
        """Draw every augmentation's parameters for ``batch_size`` images (videos of ``frames`` frames), in the
        order display, luminance, eye, fixation, observer: ``{name: that layer's generate_parameters(...)}``."""
        if self.augment is None:
            raise ValueError("this front end has no augment layers")
        out = {}
        for name, layer in self.augment.items():
            if name == "fixation":
                out[name] = layer.generate_parameters(batch_size, generator, frames=frames)
            else:
                out[name] = layer.generate_parameters(batch_size, generator)
        return out

    @_checks.full_precision
    def augmented_excitations(self, rgb: torch.Tensor, params: dict, *, generator=None) -> torch.Tensor:
        r"""Excitations of images ``(B, P, H, W)`` (or videos ``(B, T, P, H, W)``, per frame) with the
        augmentations ``params`` (:meth:`augment_parameters`), on the low-rank path.

        Each image ``b`` has its own display (primaries :math:`\Phi_{b,p}(\lambda)`, ambient :math:`A_b`,
        gamma), luminance factor :math:`s_b`, eye (PSF :math:`\mathrm{PSF}_{b,\lambda}`, irradiance factor
        :math:`\pi/(1 + 4N_b^2)`) and placement. All stages are linear in the primaries' intensities
        :math:`r_{b,p}`, so the effective kernels of the front end become per image,

        .. math:: K_{b,c,r,p} = \sum_\lambda v_{cr}(\lambda)\Delta\lambda\,\frac{\pi}{1 + 4N_b^2}\,
                  T(\lambda)\,\Phi_{b,p}(\lambda)\,\mathrm{PSF}_{b,\lambda},

        and the reduced images are :math:`s_b\,(\sum_p r_{b,p} \circledast K_{b,c,r,p} + A_{b,c,r})`, sampled
        at the drawn placements: the result of the chain ``RandomDisplay -> RandomLuminance -> RandomEye ->
        RandomFixation`` with the same parameters, to round-off (tested), without the spectral images.
        A video's luminance factor is computed from its mean over all frames (one factor per video).

        The lens :math:`T` is the front end's optics' (a drawn eye varies the wavefront and pupil, not the lens).
        With an observer augmentation (:class:`~retinatorch.augmentation.RandomObserver`) each image (video) also
        has its own observer: the lens becomes :math:`T^{s_b}` and the quantal efficiencies the observer's, with
        their own low-rank basis :math:`v_{b,c,r}` in the kernels and coefficients in the sampling
        (:meth:`~retinatorch.ConeMosaicSampling.observer_qe_factors`), which equals the front end built for that
        observer (:meth:`human` ``observer=``) to the sampler's ``qe_rank_tolerance`` (tested).
        """
        aug = self.augment
        if aug is None:
            raise ValueError("this front end has no augment layers")
        if not isinstance(params, dict):
            raise TypeError(f"params must be a dict from augment_parameters, got {type(params).__name__}")
        missing = [k for k in aug if k not in params]
        if missing:
            raise ValueError(f"params lacks the parameters of {missing} (draw them with augment_parameters)")
        video = rgb.ndim == 5
        b = rgb.shape[0]
        t = rgb.shape[1] if video else 1
        x = rgb.reshape(b * t, *rgb.shape[-3:]) if video else rgb
        x = self._check_rgb(x)
        n, p, h, w = x.shape
        dev, dt = x.device, x.dtype
        required = {
            "display": ("display_index",),
            "luminance": ("mean_luminance_cd_m2", "batch_prob"),
            "eye": ("zernike_um", "defocus_diopters"),
            "fixation": ("path_deg",) if video else ("offset_deg",),
            "observer": RandomObserver.PARAMETERS,
        }
        for section in aug:
            given = params[section]
            lacking = [k for k in required[section] if not isinstance(given, dict) or k not in given]
            if lacking:
                hint = " (a video needs parameters drawn with frames=T)" if section == "fixation" and video else ""
                raise ValueError(f"params[{section!r}] lacks {lacking}{hint}: draw them with augment_parameters")
        if n == 0:  # an empty batch or video: an empty result, in the graph (the FFTs refuse zero-length inputs)
            empty = x.new_zeros(n, self.sampler.n_cones) + x.sum()
            return empty.reshape(b, t, self.sampler.n_cones) if video else empty

        def per_frame(v: torch.Tensor) -> torch.Tensor:
            v = v.to(dev)
            if v.shape[0] != b:
                raise ValueError(f"augmentation parameters are for {v.shape[0]} images, the input has {b}")
            return v.repeat_interleave(t, 0) if video else v

        # displays: linear intensities, primaries, ambient and the display's own luminance factor per frame
        if "display" in aug:
            displays = list(aug["display"].layers)
            idx = per_frame(params["display"]["display_index"]).long()
        else:
            displays = [self.display]
            idx = torch.zeros(n, dtype=torch.long, device=dev)
        lin = x.new_zeros(n, p, h, w)
        spd = x.new_zeros(n, p, self.sampler.wavelengths_nm.numel())
        amb = x.new_zeros(n, spd.shape[-1])
        scale = x.new_ones(n)
        for k in torch.unique(idx).tolist():
            if not 0 <= k < len(displays):
                raise ValueError(f"params['display']['display_index'] must lie in 0..{len(displays) - 1}, got {k}")
            sel = torch.nonzero(idx == k).flatten()
            d = displays[k]
            lk = d.linear_intensities(x[sel])
            lin = lin.index_copy(0, sel, lk)
            spd[sel] = d.spd_quanta.to(dtype=dt, device=dev)
            amb[sel] = d.ambient_quanta.to(dtype=dt, device=dev)
            sk = d.luminance_scale(lk)
            if sk is not None:
                scale = scale.index_copy(0, sel, sk.to(dt))
        if "luminance" in aug:
            lp = params["luminance"]
            target, keep = per_frame(lp["mean_luminance_cd_m2"]).to(dt), per_frame(lp["batch_prob"]).bool()
            wy = aug["luminance"].luminance_weights.to(dtype=dt, device=dev)
            frame_y = scale * ((lin.mean(dim=(-2, -1)) * (spd @ wy)).sum(-1) + amb @ wy)  # (n,) cd/m²
            mean_y = frame_y.reshape(b, t).mean(1).repeat_interleave(t, 0) if video else frame_y
            if _checks.input_checks_enabled() and bool(((mean_y <= 0) & keep).any()):
                raise ValueError("images with zero mean luminance cannot be scaled to a mean luminance")
            factor = torch.where(keep, target / mean_y.clamp(min=torch.finfo(dt).tiny), torch.ones_like(mean_y))
            scale = scale * factor
        s = self.sampler
        observer = coefficients = None
        if "observer" in aug:  # one observer per image (video): its own basis, lens and coefficients
            pig = aug["observer"].observer_pigments(params["observer"], b, dev)
            factors = s.observer_qe_factors(
                peak_optical_density=pig["peak_optical_density"],
                macular_peak_density=pig["macular_peak_density"],
                lambda_max_shift_nm=pig["lambda_max_shift_nm"],
            )
            observer = (per_frame(factors.basis), per_frame(pig["lens_density_scale"]))
            coefficients = factors.coefficients  # (b, N, R): per video for videos
        reduced = self._augmented_reduced(lin, spd, amb, params.get("eye"), per_frame, observer)
        reduced = reduced * scale.reshape(-1, 1, 1, 1, 1)
        if "fixation" in aug:
            key = "path_deg" if video else "offset_deg"
            eye_pos = params["fixation"][key].to(device=dev, dtype=dt)
            mean = s.excitations_from_reduced(
                reduced, eye_positions_deg=eye_pos, frames=(b, t) if video else None, coefficients=coefficients
            )
        else:
            mean = s.excitations_from_reduced(reduced, frames=(b, t) if video else None, coefficients=coefficients)
        out = s.add_noise(mean, generator)
        return out.reshape(b, t, self.sampler.n_cones) if video else out

    def _augmented_reduced(self, lin, spd, amb, eye_params, per_frame, observer=None) -> torch.Tensor:
        """Reduced images ``(n, 3, R, H, W)`` for per-frame primaries ``spd (n, P, L)`` / ambient ``(n, L)`` and
        the eyes of ``eye_params`` (None: the front end's own optics), before the luminance factor; ``observer``:
        per-frame bases ``(n, 3, R, L)`` and lens density scales ``(n,)`` (None: the sampler's own observer)."""
        n, p, h, w = lin.shape
        dt, dev = lin.dtype, lin.device
        s = self.sampler
        if eye_params is not None:
            eye = self.augment["eye"]
            o = eye.optics
            z = eye_params["zernike_um"].to(device=dev, dtype=torch.float64)
            d = eye_params["defocus_diopters"].to(device=dev, dtype=torch.float64)
            pupils = eye_params.get("pupil_diameter_mm")
            if pupils is not None:
                pupils = pupils.to(device=dev, dtype=torch.float64)
                if not bool((pupils < o.pupil_diameter_mm).any()):
                    pupils = None
            # the eye's own PSF path (RandomEye.psf_for: fast by default, psf_spacing_ratio), as the chain's
            psf = per_frame(eye.psf_for(z, defocus_diopters=d, pupil_diameter_mm=pupils, dtype=dt))  # (n, L, K, K)
            factor = (
                o.irradiance_factor()
                if pupils is None
                else per_frame(o.irradiance_factor(pupils)).to(dt).reshape(-1, 1, 1, 1, 1)
            )
        else:
            o = self.optics
            psf = o.psf(dt)[None].expand(n, -1, -1, -1)
            factor = o.irradiance_factor()
            pupils = None
        if o.off_axis_falloff:  # R·radiance before the PSF: R·lin, and the ambient becomes the image R (one more
            # primary with the ambient's spectrum, no constant)
            off_axis = o.off_axis_factor((h, w), dt, dev, pupil_diameter_mm=pupils)  # (H, W) or (b, H, W)
            off_axis = (off_axis if pupils is None else per_frame(off_axis)).expand(n, h, w)[:, None]
            lin = torch.cat([lin * off_axis, off_axis], dim=1)
            spd = torch.cat([spd, amb[:, None]], dim=1)
            amb = torch.zeros_like(amb)
            p = p + 1
        lens = self.optics.lens_transmittance().to(device=dev, dtype=dt)  # the observer's lens, whatever the eye
        if observer is None:
            weights = ((s.qe_basis * s.delta_nm).to(device=dev, dtype=dt) * lens)[None].expand(n, -1, -1, -1)
        else:
            basis, lens_scale = observer
            lens = lens.clamp(min=torch.finfo(dt).tiny) ** lens_scale.to(device=dev, dtype=dt)[:, None]  # (n, L)
            weights = (basis * s.delta_nm).to(device=dev, dtype=dt) * lens[:, None, None, :]  # (n, 3, R, L)
        c, r = weights.shape[1:3]
        spec = torch.einsum("ncrl,npl->ncrpl", weights, spd) * factor  # (n, 3, R, P, L)
        kern = torch.einsum("ncrpl,nlij->ncrpij", spec, psf)  # (n, 3, R, P, K, K)
        k = kern.shape[-1]
        const = torch.einsum("ncrl,nl->ncr", weights, amb) * (
            factor.reshape(-1, 1, 1) if torch.is_tensor(factor) else factor
        )
        hp, wp = o.fft_shape((h, w), k)
        check_memory(
            hp * wp * lin.element_size() * n * (2 * p + 2 * c * r * p + 3 * c * r),
            f"FrontEnd's augmented low-rank path ({n} images x {c * r * p} per-image kernels x {hp}x{wp} padded "
            f"pixels, {dt})",
            "pass fewer images at a time, or smaller images",
            device=dev,
        )
        otf = o.kernel_spectrum(kern.reshape(n, c * r, p, k, k), (h, w))  # (n, 3R, P, F1, F2)
        sums = kern.reshape(n, c * r, p, -1).sum(-1)
        y = self._convolve_kernels(lin, otf, sums, const.reshape(n, c * r), o.padding, (hp, wp))
        return y.reshape(n, c, r, h, w)

    @staticmethod
    def _convolve_kernels(lin, otf, sums, const, padding: str, padded_size, phase=None, extra=None) -> torch.Tensor:
        """``Σ_p lin_p ⊛ K_{o,p} + A_o`` ``(B, 3R, H, W)``: the low-rank path's convolution, for kernels shared by
        the batch (leading dimension 1) or one set per image (B).

        Args:
            lin: ``(B, P, H, W)`` linear intensities.
            otf: ``(1 or B, 3R, P, F1, F2)`` kernel spectra on the padded grid (``kernel_spectrum``).
            sums: ``(1 or B, 3R, P)`` the kernels' sums (what the mean of each primary contributes).
            const: ``(1 or B, 3R)`` the ambient term.
            padding: ``"mean"`` (the mean is removed before padding and added back through ``sums``) or ``"zero"``.
            padded_size: ``(Hp, Wp)``.
            phase: ``(B, F1, F2)`` per-image phase ramps (:func:`~retinatorch.optics.shift.shift_phase`) that shift
                each image's result, or None.
            extra: ``(spectrum (1, F1, F2), kernels (3R, F1, F2))``: one more input plane shared by the batch,
                already transformed (mean removed: its mean belongs in ``const``), with its kernel spectra; shifted
                with the images. None: none.
        """
        b, p, h, w = lin.shape
        hp, wp = padded_size
        xf, mu = _image_spectrum(lin, padding, padded_size)
        if mu is not None:
            const = const + torch.einsum("bp,bop->bo", mu[..., 0, 0], sums.expand(b, -1, -1))
        if phase is not None:  # the shift commutes with the kernels: applied to the P image spectra, not 3R
            xf = xf * phase[:, None]
        spec = _primary_products(xf, otf)
        if extra is not None:
            ex = extra[0] * phase if phase is not None else extra[0]  # (B or 1, F1, F2)
            spec = spec.addcmul_(ex[:, None], extra[1])
        return irfft2_cropped(spec, (hp, wp), (h, w), constant=const)

    @staticmethod
    def _contrast(rate: torch.Tensor) -> float:
        """Largest temporal contrast |x_t - x_0| / x_0 over cones and frames (x_0: each cone's first frame)."""
        x0 = rate[:, :1]
        return float(((rate - x0).abs() / x0.clamp(min=torch.finfo(rate.dtype).tiny)).amax())

    def _linear_is_enough(self, rate: torch.Tensor) -> bool:
        if self.tolerance is None or self.photocurrent is None or rate.numel() == 0 or bool((rate[:, 0] <= 0).any()):
            return False
        c = self._contrast(rate)
        return c <= 0.3 and LINEAR_PHOTOCURRENT_ERROR_COEFFICIENT * c * c <= self.tolerance

    def photocurrent_path(self, rate: torch.Tensor) -> str:
        """``"linear"`` or ``"ode"``: which photocurrent model :meth:`forward` uses for these rates ``(B, T, N)``."""
        return "linear" if self._linear_is_enough(rate) else "ode"

    def _linear_photocurrent(self, rate: torch.Tensor, dt_s: float) -> torch.Tensor:
        from .photocurrent import PhotocurrentLinear

        b, t, n = rate.shape
        flat = rate.transpose(0, 1).reshape(1, t, b * n)  # every (image, cone) its own cone
        lin = PhotocurrentLinear(self.photocurrent.params, flat[0, 0].detach().to(torch.float64))
        return lin(flat, dt_s=dt_s).reshape(t, b, n).transpose(0, 1)
