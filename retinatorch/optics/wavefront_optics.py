r"""The :class:`WavefrontOptics` layer: scene radiance -> retinal spectral irradiance.

.. math::

    E(\lambda, x) = \frac{\pi}{1 + 4 N^2 (1 + |m|)^2}\; T_\text{lens}(\lambda)\;
                    \big((R\,L_\lambda) \circledast \mathrm{PSF}_\lambda\big)(x),
    \qquad N = f / p

with radiance :math:`L` in photons/(s·sr·m²·nm), irradiance :math:`E` in photons/(s·m²·nm), ``f``
the focal length, ``p`` the calculation pupil and ``m`` the magnification (0 for a distant scene;
:math:`|m| = f/(d - f)` for an object distance ``d``). :math:`R(x)` is the off-axis (cos⁴) irradiance
falloff at each pixel's field position (:func:`~retinatorch.optics.off_axis.cos4th_falloff`; 1 with
``off_axis_falloff=False``), applied before the PSF as ISETBio's ``opticsSICompute`` applies
``opticsCos4th`` before the OTF. ISETBio ``oiCalculateIrradiance`` and ``oiCompute`` with wavefront optics.

How the PSF is put on the image's pixel grid (pixel pitch ``a``):

* It is first computed at a fine spacing ``a/s`` with ``s`` odd and ``a/s <= λ_min/(2p)``
  (no aliasing, :mod:`retinatorch.optics.wavefront` condition 1), on ``s·K`` samples.
* ``K`` (odd, pixels) covers a radius ``1.25 × geometric blur + psf_radius_factor × λ_max/p``; the
  geometric blur is the largest wavefront slope over the pupil (with LCA and defocus), so condition
  2 holds by construction. A request needing more than ``max_fine_samples`` fine samples, or
  pixels coarser than that radius, is an error.
* ``psf_sampling="area"`` (default) sums the ``s×s`` fine samples of each pixel: the exact image of
  square (display) pixels, non-negative. ``"point"`` keeps the central ``K×K`` frequencies
  (band-limited resampling): the OTF sampled at the image's frequencies, as ISETBio interpolates it.
* The image is padded (with its per-band mean by default, as ISETBio pads with the mean) to a fast FFT
  size of at least ``H + K//2``, which is enough for nothing to wrap around (:func:`padded_fft_size`);
  the output keeps ``H×W``.

References:
    Goodman (2005) Introduction to Fourier Optics, 3rd ed.
    Thibos et al. (2002) doi:10.1364/JOSAA.19.002329; Jaeken & Artal (2012) doi:10.1167/iovs.11-8993;
    Polans et al. (2015) doi:10.1364/OPTICA.2.000124.
"""

from __future__ import annotations

import contextlib
import math
import numbers
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn

from .. import _checks, diskcache
from .._cache import DerivedCache, DerivedStateMixin
from ..absorption import transmittance
from ..datasets import zernike as zdata
from ..datasets.pigments import lens_unit_density
from ..memory import check_memory
from ..observer import lens_age_factor, lens_density_cie2006
from .off_axis import cos4th_falloff
from .wavefront import (
    ARCMIN_PER_RADIAN,
    DEFOCUS_J,
    STILES_CRAWFORD_RHO_PER_MM2,
    PupilSampling,
    _coefficients_per_wavelength,
    psf_from_pupil,
    pupil_sampling,
)
from .zernike import zernike_osa

__all__ = [
    "WavefrontOptics",
    "WavefrontOpticsDefaults",
    "convolve_psf",
    "irfft2_cropped",
    "padded_fft_size",
    "sample_thibos_zernike",
    "max_wavefront_slope_mrad",
]


@dataclass(frozen=True)
class WavefrontOpticsDefaults:
    """Every default of :class:`WavefrontOptics`, in one place."""

    measured_pupil_diameter_mm: float = 3.0
    pupil_diameter_mm: float = 3.0
    measured_wavelength_nm: float = 550.0
    lca: bool = True
    defocus_diopters: float = 0.0
    lens_density: float = 1.0
    lens_age_years: float | None = None
    focal_length_mm: float = 17.1883  # ISETBio human optics (59.94 D)
    stiles_crawford: bool = False
    psf_radius_factor: float = 32.0  # PSF radius beyond the geometric blur, in λ_max/p
    max_fine_samples: int = 2048
    psf_sampling: str = "area"
    padding: str = "mean"
    allow_negative_radiance: bool = False
    off_axis_falloff: bool = True  # ISETBio's cos4th relative illumination (retinatorch.optics.off_axis)
    image_center_deg: tuple = (0.0, 0.0)  # visual-field position of the image centre, for the falloff


DEFAULTS = WavefrontOpticsDefaults()
#: Peak memory of the plan per fine PSF sample: the pupil grid and basis per wavelength (bytes, plus 1 B per
#: Zernike coefficient) and the fine PSFs per eye; upper bounds of the measured 84-122 B per wavelength and
#: sample (3-7 mm pupils, 0.25-0.5 arcmin pixels, 15-66 coefficients, 31-61 wavelengths).
PUPIL_BYTES_PER_SAMPLE = 100
FINE_PSF_BYTES_PER_SAMPLE = 100
#: Peak memory of :meth:`WavefrontOptics.forward` in elements of the input's dtype per padded FFT sample and
#: band (the padded input, its spectrum, the product, the inverse and the scaled output).
FORWARD_ELEMENTS_PER_SAMPLE = 6
#: The version of the PSF computation, part of the on-disk cache key (:mod:`retinatorch.diskcache`): bump it, and
#: the release version with it, when the PSFs change.
PSF_ALGORITHM_VERSION = 1


class _Plan(NamedTuple):
    psf_size_px: int
    oversampling: int
    num_fine_samples: int
    fine_spacing_arcmin: float
    grid_key: tuple  # what the pupil grid depends on (WavefrontOptics._sampling builds it on first need)


LEARNABLE = ("zernike_um", "defocus_diopters", "lens_density")


def _fast_size(n: int) -> int:
    """Smallest m >= n whose prime factors are 2, 3, 5 (fast FFT sizes)."""
    m = max(1, int(n))
    while not _is_smooth(m, (2, 3, 5)):
        m += 1
    return m


def padded_fft_size(n: int, k: int) -> int:
    """FFT length for an exact linear convolution of ``n`` samples with a centred kernel of odd size ``k``.

    The signal sits at ``[0, n)`` with zeros after it and the kernel is rolled so its centre is at 0; the
    circular result on ``[0, n)`` has no wrap-around when the length is >= ``n + k//2`` (an offset ``d``
    with ``|d| <= n - 1`` only aliases with ``d ± N``, outside the kernel's ``[-k//2, k//2]``): half the
    padding of a symmetric ``k//2`` on each side.
    """
    return _fast_size(max(n + k // 2, k))


_padded_size = padded_fft_size


#: pupil grids shared while :func:`shared_pupil_grids` is active (None otherwise): key -> PupilSampling
_SHARED_GRIDS: dict | None = None


@contextlib.contextmanager
def shared_pupil_grids():
    """Within this block, optics built on the same pupil grid share one grid and Zernike basis (:func:`pupil_sampling`
    of the same numbers), as the zones of a :class:`~retinatorch.optics.FieldOptics` do (they differ only in their
    coefficients); the grids are dropped when the block ends. Not thread-safe: build field optics in one thread."""
    global _SHARED_GRIDS
    outer = _SHARED_GRIDS
    _SHARED_GRIDS = {} if outer is None else outer
    try:
        yield
    finally:
        _SHARED_GRIDS = outer


def _shared_pupil_sampling(key: tuple) -> PupilSampling:
    """:func:`pupil_sampling` of a plan's grid key (shared within :func:`shared_pupil_grids`)."""
    if _SHARED_GRIDS is not None and key in _SHARED_GRIDS:
        return _SHARED_GRIDS[key]
    n_coeff, n_fine, spacing, p, measured, wl = key
    grid = pupil_sampling(
        n_coeff,
        wavelengths_nm=torch.tensor(wl, dtype=torch.float64),
        num_samples=n_fine,
        sample_spacing_arcmin=spacing,
        measured_pupil_diameter_mm=measured,
        pupil_diameter_mm=p,
    )
    if _SHARED_GRIDS is not None:
        _SHARED_GRIDS[key] = grid
    return grid


def _is_smooth(n: int, primes=(2, 3, 5, 7)) -> bool:
    """True when n has no prime factor beyond ``primes``."""
    for p in primes:
        while n % p == 0:
            n //= p
    return n == 1


def max_wavefront_slope_mrad(
    coefficients_um: torch.Tensor,
    *,
    measured_pupil_diameter_mm: float,
    pupil_diameter_mm: float,
    n_rings: int = 24,
    n_angles: int = 48,
) -> float:
    """Largest |∇W| (µm/mm = mrad) over the calculation pupil for coefficients ``(..., J)``."""
    c = coefficients_um.detach().to(torch.float64).reshape(-1, coefficients_um.shape[-1])
    r_max = pupil_diameter_mm / measured_pupil_diameter_mm
    rho = torch.linspace(0, r_max, n_rings, dtype=torch.float64)[:, None]
    th = torch.linspace(0, 2 * math.pi, n_angles + 1, dtype=torch.float64)[None, :-1]
    x = (rho * torch.cos(th)).flatten()
    y = (rho * torch.sin(th)).flatten()
    h = 1e-5

    def w_at(xx, yy):
        r = torch.sqrt(xx**2 + yy**2)
        t = torch.atan2(yy, xx)
        basis = torch.stack([zernike_osa(j, r, t) for j in range(c.shape[-1])])  # (J, P)
        return c @ basis  # (C, P)

    gx = (w_at(x + h, y) - w_at(x - h, y)) / (2 * h)
    gy = (w_at(x, y + h) - w_at(x, y - h)) / (2 * h)
    slope = torch.sqrt(gx**2 + gy**2) / (measured_pupil_diameter_mm / 2)  # µm per mm
    return float(slope.max())


def irfft2_cropped(spec: torch.Tensor, padded_size, out_size, *, constant: torch.Tensor | None = None) -> torch.Tensor:
    r"""``irfft2(spec, s=padded_size)[..., :H, :W] + constant``, computing only the rows that are kept.

    The 2-D inverse is separable: an inverse complex FFT along the rows' axis, then a real inverse along the
    columns'. The rows beyond ``H`` are dropped between the two, so the second transform runs on ``H`` of the
    ``Hp`` rows; and torch's fused ``irfft2`` copies its input twice on the CPU. Measured on this project's
    2-core CPU for ``(8, 6, 300, 151)`` spectra: 25 ms fused, 9 ms this way. A ``constant`` per image and
    channel enters the frequency-zero bin, :math:`X_{00} \mathrel{+}= c\,H_p W_p`, which adds :math:`c` to
    every output pixel without a pass over the output (added, as :math:`c\,W_p`, to the frequency-zero column of
    each kept row after the first transform).

    Args:
        spec: ``(..., Hp, Wp//2 + 1)`` complex, an ``rfft2`` of ``(..., Hp, Wp)`` real signals.
        padded_size: ``(Hp, Wp)``.
        out_size: ``(H, W)`` with ``H <= Hp`` and ``W <= Wp``: the top-left part kept.
        constant: optional real tensor broadcastable to ``spec.shape[:-2]``.

    Returns:
        ``(..., H, W)`` real, ``spec``'s real dtype (a view of the inverse's first ``W`` columns).

    Example:
        >>> x = torch.arange(12.0).reshape(1, 3, 4)
        >>> irfft2_cropped(torch.fft.rfft2(x), (3, 4), (2, 2), constant=torch.tensor([10.0])).round()
        tensor([[[10., 11.],
                 [14., 15.]]])
    """
    hp, wp = (int(v) for v in padded_size)
    h, w = (int(v) for v in out_size)
    if spec.shape[-2] != hp or spec.shape[-1] != wp // 2 + 1:
        raise ValueError(
            f"padded_size {(hp, wp)} needs spectra (..., {hp}, {wp // 2 + 1}), got shape {tuple(spec.shape)}"
        )
    if not (0 < h <= hp and 0 < w <= wp):
        raise ValueError(f"out_size must be within padded_size {(hp, wp)}, got {(h, w)}")
    rows = torch.fft.ifft(spec, dim=-2)[..., :h, :]  # a fresh tensor: the constant goes in place
    if constant is not None:  # in each kept row's frequency-zero column: +c at every pixel after the last step
        rows[..., 0] += constant.to(rows.real.dtype)[..., None] * wp
    return torch.fft.irfft(rows, n=wp, dim=-1)[..., :w]


def convolve_psf(
    radiance: torch.Tensor, psf: torch.Tensor, *, padding: str = "mean", otf: torch.Tensor | None = None
) -> torch.Tensor:
    """Linear (non-wrapping) convolution of each band with its PSF by FFT; output keeps ``H×W``.

    Args:
        radiance: ``(B, L, H, W)``.
        psf: ``(L, K, K)`` or ``(B, L, K, K)`` with K odd, centred at ``K//2``.
        padding: ``"mean"`` (each image's band mean, ISETBio) or ``"zero"``.
        otf: optional precomputed ``rfft2`` of the centred, padded PSF (shape must match).
    """
    b, L, h, w = radiance.shape
    k = psf.shape[-1]
    half = k // 2
    hp, wp = _padded_size(h, k), _padded_size(w, k)
    if padding == "mean":
        mu = radiance.mean(dim=(-2, -1), keepdim=True)
        x = radiance - mu
    elif padding == "zero":
        mu = None
        x = radiance
    else:
        raise ValueError(f"padding must be 'mean' or 'zero', got {padding!r}")
    x = nn.functional.pad(x, (0, wp - w, 0, hp - h))
    if otf is None:
        kern = nn.functional.pad(psf.to(radiance.dtype), (0, wp - k, 0, hp - k))
        kern = torch.roll(kern, shifts=(-half, -half), dims=(-2, -1))
        otf = torch.fft.rfft2(kern)
    out = torch.fft.irfft2(torch.fft.rfft2(x) * otf.to(device=x.device), s=(hp, wp))[..., :h, :w]
    if mu is not None:
        out = out + mu
    return out


def sample_thibos_zernike(
    n: int, pupil_diameter_mm: float, generator: torch.Generator | None = None, *, device=None
) -> torch.Tensor:
    """Random virtual eyes: ``(n, J)`` OSA coefficients (µm) ~ N(Thibos mean, Thibos covariance).

    ``pupil_diameter_mm`` must be one of the measured pupils (3.0, 4.5, 6.0, 7.5 mm); the coefficients
    are defined over that pupil (pass it as ``measured_pupil_diameter_mm``; any calculation pupil up
    to it may be used). The covariance is factorised by its eigen-decomposition (negative round-off
    eigenvalues clipped to 0). Thibos data: research use only.

    ``device`` (default: the generator's, else the CPU) is where the draws are made and returned, float64.
    """
    p = float(pupil_diameter_mm)
    if p not in zdata.THIBOS_PUPILS_MM:
        raise ValueError(f"pupil_diameter_mm must be a Thibos measurement pupil {zdata.THIBOS_PUPILS_MM}, got {p}")
    n = int(n)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    mean = zdata.thibos_mean(p)
    cov = zdata.thibos_covariance(p)
    evals, evecs = torch.linalg.eigh(0.5 * (cov + cov.T))
    factor = evecs * evals.clamp(min=0).sqrt()
    if device is None:
        device = generator.device if generator is not None else torch.device("cpu")
    z = torch.randn(n, mean.numel(), generator=generator, dtype=torch.float64, device=device)
    return mean.to(device) + z @ factor.T.to(device)


def _positions_deg(eccentricity_deg) -> tuple:
    """``(N, 2)`` float64 positions from a number x (y = 0), ``(x, y)`` or ``(N, 2)``, and whether one was given."""
    try:
        e = torch.as_tensor(eccentricity_deg, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        raise TypeError(
            f"eccentricity_deg must be a number, (x, y) or (N, 2) degrees, got {eccentricity_deg!r}"
        ) from None
    if e.ndim == 0:
        e = torch.stack([e, torch.zeros((), dtype=torch.float64)])
    single = e.ndim == 1
    if e.shape[-1] != 2 or e.ndim > 2 or e.numel() == 0:
        raise ValueError(f"eccentricity_deg must be a number, (x, y) or (N, 2) degrees, got shape {tuple(e.shape)}")
    e = e.reshape(-1, 2)
    if not bool(torch.isfinite(e).all()):
        raise ValueError(f"eccentricity_deg must be finite, got {e.tolist()}")
    return e, single


def _bracket(grid: torch.Tensor, x: torch.Tensor) -> tuple:
    """Left node index ``(N,)`` and fraction ``t`` in [0, 1] of each ``x`` on an ascending, evenly spaced grid."""
    step = float(grid[1] - grid[0])
    i = torch.floor((x - grid[0]) / step).long().clamp(0, grid.numel() - 2)
    return i, (x - grid[i]) / step


def _central_refraction_choice(value, dataset: str, subject: int, eye: str) -> bool:
    """``subtract_central_refraction``: None follows ISETBio's list, a bool forces it."""
    if value is None:
        return zdata.requires_central_refraction(dataset, subject, eye)
    if not isinstance(value, bool):
        raise TypeError(f"subtract_central_refraction must be None (ISETBio's list), True or False, got {value!r}")
    return value


def _stiles_crawford_rho(value) -> float | None:
    """The Stiles-Crawford rho (1/mm²) for a constructor's ``stiles_crawford``: True (the default rho), False /
    None / 0 (off) or a finite rho >= 0; TypeError or ValueError naming the argument otherwise."""
    expected = "stiles_crawford must be True, False or a finite rho >= 0 (1/mm²)"
    if value is None or value is False or value is True:
        return STILES_CRAWFORD_RHO_PER_MM2 if value is True else None
    try:
        if isinstance(value, (str, bytes)):
            raise TypeError
        rho = float(value)  # a number, or a 0-dim tensor or array
    except (TypeError, ValueError, RuntimeError) as e:
        raise TypeError(f"{expected}, got {value!r} ({type(value).__name__})") from e
    if not (math.isfinite(rho) and rho >= 0):
        raise ValueError(f"{expected}, got {value!r}")
    return rho or None


class WavefrontOptics(DerivedStateMixin, nn.Module):
    """Zernike wavefront optics: radiance ``(B, L, H, W)`` -> retinal irradiance ``(B, L, H, W)``.

    Args:
        params: a :class:`WavefrontOpticsDefaults` holding the defaults of every option below (None: the
            standard ones); an explicit keyword overrides it.
        wavelengths_nm: ``(L,)`` wavelengths of the radiance, nm (the lens table covers 390–830 nm;
            set ``lens_density=0`` to go below 390 nm).
        pixel_size_deg: pixel pitch of the input image, degrees.
        zernike_um: ``(J,)`` or ``(B, J)`` OSA coefficients (µm) over the measured pupil; None is
            ISETBio's standard human ("wvf human": the Thibos 3 mm sample mean).
        measured_pupil_diameter_mm, pupil_diameter_mm, measured_wavelength_nm, lca: as
            :func:`retinatorch.wavefront_psf`.
        defocus_diopters: extra defocus, added to ``c_4`` over the measured pupil.
        lens_density: lens optical density multiplier (1 = ISETBio default).
        lens_age_years: None (the Stockman, Sharpe & Fach 1999 lens of a 32-year-old, ISETBio's) or 20–80 years: the
            CIE 170-1 ocular media density at that age (:func:`retinatorch.observer.lens_density_cie2006`; equal to
            the default at 32), times ``lens_density``.
        focal_length_mm: posterior focal length (17.1883 mm, ISETBio).
        stiles_crawford: apodise with ρ = 0.041 mm⁻² (or a float ρ).
        learnable: names among ``("zernike_um", "defocus_diopters", "lens_density")`` to make
            ``nn.Parameter`` s (the PSF is then rebuilt in every forward, differentiably).
        psf_size_px: PSF support K in pixels (odd); default from the blur estimate.
        psf_radius_factor: PSF support radius beyond the geometric blur, in λ_max/p (module docstring).
        max_fine_samples: largest fine PSF grid (samples per side) a plan may use; more is an error.
        psf_sampling: ``"area"`` or ``"point"`` (module docstring).
        padding: ``"mean"`` or ``"zero"``.
        object_distance_m: object distance for the magnification term (None: at infinity).
        image_size: ``(H, W)`` to precompute the OTF for (optional speed-up).
        allow_negative_radiance: accept negative radiance (the natural display's exact linear spectra).
        off_axis_falloff: multiply the irradiance by ISETBio's off-axis (cos⁴) relative illumination before the
            PSF, as ISETBio's ``oiCompute`` does by default (:meth:`off_axis_factor`,
            :mod:`retinatorch.optics.off_axis`); False leaves it out.
        image_center_deg: ``(x, y)`` visual-field position of the image centre, degrees from the fovea (the
            optical axis): where the falloff is evaluated (default ``(0, 0)``; the front end passes the
            sampler's).

    Shape:
        ``(B, L, H, W)`` photons/(s·sr·m²·nm) -> ``(B, L, H, W)`` photons/(s·m²·nm).

    Example:
        >>> import torch, retinatorch as rt
        >>> optics = rt.WavefrontOptics(wavelengths_nm=rt.wavelengths_nm(400, 700, 10), pixel_size_deg=1 / 60)
        >>> optics(torch.ones(1, 31, 32, 32)).shape
        torch.Size([1, 31, 32, 32])
    """

    def __init__(
        self,
        params: WavefrontOpticsDefaults | None = None,
        *,
        wavelengths_nm,
        pixel_size_deg: float,
        zernike_um=None,
        measured_pupil_diameter_mm: float | None = None,
        pupil_diameter_mm: float | None = None,
        measured_wavelength_nm: float | None = None,
        lca: bool | None = None,
        defocus_diopters: float | None = None,
        lens_density: float | None = None,
        lens_age_years: float | None = None,
        focal_length_mm: float | None = None,
        stiles_crawford=None,
        learnable=(),
        psf_size_px: int | None = None,
        psf_sampling: str | None = None,
        padding: str | None = None,
        psf_radius_factor: float | None = None,
        max_fine_samples: int | None = None,
        object_distance_m: float | None = None,
        image_size=None,
        allow_negative_radiance: bool | None = None,
        off_axis_falloff: bool | None = None,
        image_center_deg=None,
    ):
        super().__init__()
        params, v = _checks.resolve_defaults(
            params,
            WavefrontOpticsDefaults,
            measured_pupil_diameter_mm=measured_pupil_diameter_mm,
            pupil_diameter_mm=pupil_diameter_mm,
            measured_wavelength_nm=measured_wavelength_nm,
            lca=lca,
            defocus_diopters=defocus_diopters,
            lens_density=lens_density,
            focal_length_mm=focal_length_mm,
            stiles_crawford=stiles_crawford,
            psf_sampling=psf_sampling,
            padding=padding,
            psf_radius_factor=psf_radius_factor,
            max_fine_samples=max_fine_samples,
            allow_negative_radiance=allow_negative_radiance,
            off_axis_falloff=off_axis_falloff,
            image_center_deg=image_center_deg,
        )
        (
            measured_pupil_diameter_mm,
            pupil_diameter_mm,
            measured_wavelength_nm,
            lca,
            defocus_diopters,
            lens_density,
            focal_length_mm,
            stiles_crawford,
            psf_sampling,
            padding,
            psf_radius_factor,
            max_fine_samples,
            allow_negative_radiance,
            off_axis_falloff,
            image_center_deg,
        ) = v.values()
        self.params = params
        wl = _checks.as_tensor(wavelengths_nm, "wavelengths_nm", dtype=torch.float64).flatten()
        # construction-time checks: they run even with the input checks off (the grid fixes every PSF)
        wl_cpu = wl.detach().to(device="cpu", dtype=torch.float64)
        if wl_cpu.numel() == 0:
            raise ValueError("wavelengths_nm must hold at least one wavelength, got an empty grid")
        if not bool((torch.isfinite(wl_cpu) & (wl_cpu > 0)).all()):
            raise ValueError(f"wavelengths_nm must be finite and > 0 (nm), got {wl_cpu.tolist()}")
        if wl_cpu.numel() > 1 and not bool((wl_cpu[1:] > wl_cpu[:-1]).all()):
            raise ValueError(f"wavelengths_nm must be strictly increasing (no duplicates), got {wl_cpu.tolist()}")
        self.pixel_size_deg = _checks.check_positive_scalar(pixel_size_deg, "pixel_size_deg")
        self.measured_pupil_diameter_mm = _checks.check_positive_scalar(
            measured_pupil_diameter_mm, "measured_pupil_diameter_mm"
        )
        self.pupil_diameter_mm = _checks.check_positive_scalar(pupil_diameter_mm, "pupil_diameter_mm")
        if self.pupil_diameter_mm > self.measured_pupil_diameter_mm * (1 + 1e-12):
            raise ValueError(
                f"pupil_diameter_mm ({pupil_diameter_mm}) must not exceed measured_pupil_diameter_mm "
                f"({measured_pupil_diameter_mm})"
            )
        self.measured_wavelength_nm = _checks.check_positive_scalar(measured_wavelength_nm, "measured_wavelength_nm")
        self.focal_length_mm = _checks.check_positive_scalar(focal_length_mm, "focal_length_mm")
        self.lca = bool(lca)
        self.psf_sampling = _checks.check_choice(psf_sampling, "psf_sampling", ("area", "point"))
        self.padding = _checks.check_choice(padding, "padding", ("mean", "zero"))
        self.allow_negative_radiance = bool(allow_negative_radiance)
        if not isinstance(off_axis_falloff, bool):
            raise TypeError(f"off_axis_falloff must be True or False, got {off_axis_falloff!r}")
        #: whether forward applies the off-axis (cos⁴) irradiance falloff, :meth:`off_axis_factor`
        self.off_axis_falloff = off_axis_falloff
        #: ``(x, y)`` visual-field position of the image centre, degrees from the fovea (the optical axis)
        self.image_center_deg = _checks.check_point2(image_center_deg, "image_center_deg")
        self.stiles_crawford_rho = _stiles_crawford_rho(stiles_crawford)
        self.psf_radius_factor = float(psf_radius_factor)
        self.max_fine_samples = int(max_fine_samples)
        if psf_size_px is not None:
            if isinstance(psf_size_px, bool) or not isinstance(psf_size_px, numbers.Integral):
                raise TypeError(
                    f"psf_size_px must be an odd integer >= 3 or None, got {psf_size_px!r} "
                    f"({type(psf_size_px).__name__})"
                )
            if psf_size_px < 3 or psf_size_px % 2 == 0:
                raise ValueError(f"psf_size_px must be an odd integer >= 3 or None, got {psf_size_px!r}")
        #: the PSF support K the user fixed (None: planned from the blur, module docstring)
        self.fixed_psf_size_px = None if psf_size_px is None else int(psf_size_px)
        learnable = tuple(learnable)
        for name in learnable:
            _checks.check_choice(name, "learnable", LEARNABLE)
        self.learnable = learnable
        if object_distance_m is None:
            self.magnification = 0.0
        else:
            d_mm = _checks.check_positive_scalar(object_distance_m, "object_distance_m") * 1e3
            if d_mm <= self.focal_length_mm:
                raise ValueError(f"object_distance_m must exceed the focal length, got {object_distance_m}")
            self.magnification = self.focal_length_mm / (d_mm - self.focal_length_mm)

        if zernike_um is None:
            if self.measured_pupil_diameter_mm != 3.0:
                raise ValueError(
                    "zernike_um=None is ISETBio's standard human (Thibos 3 mm mean): it needs "
                    f"measured_pupil_diameter_mm=3.0, got {measured_pupil_diameter_mm}"
                )
            z = zdata.thibos_mean(3.0)
        else:
            z = _checks.as_tensor(zernike_um, "zernike_um", dtype=torch.float64)
        _checks.check_ndim(z, "zernike_um", (1, 2), "(J,) or (B, J)")
        _checks.check_finite(z, "zernike_um")
        n_coeff = max(z.shape[-1], DEFOCUS_J + 1)
        z = nn.functional.pad(z, (0, n_coeff - z.shape[-1]))
        defocus = torch.as_tensor(float(defocus_diopters), dtype=torch.float64)
        lens = torch.as_tensor(float(lens_density), dtype=torch.float64)
        if not math.isfinite(float(defocus)):
            raise ValueError(f"defocus_diopters must be finite, got {defocus_diopters}")
        if float(lens) < 0 or not math.isfinite(float(lens)):
            raise ValueError(f"lens_density must be finite and >= 0, got {lens_density}")
        age = params.lens_age_years if lens_age_years is None else lens_age_years
        if age is not None:
            try:
                lens_age_factor(age)  # the CIE 170-1 formula's range, 20-80 years
            except (TypeError, ValueError) as e:
                raise type(e)(str(e).replace("age_years", "lens_age_years", 1)) from None
        #: the age of the CIE 170-1 ocular media density, years (None: the Stockman & Sharpe table)
        self.lens_age_years = None if age is None else float(age)
        for name, t in (("zernike_um", z), ("defocus_diopters", defocus), ("lens_density", lens)):
            if name in learnable:
                setattr(self, name, nn.Parameter(t.clone()))
            else:
                self.register_buffer(name, t.clone())
        self.register_buffer("wavelengths_nm", wl.clone())
        self.image_size = None if image_size is None else _checks.check_size2(image_size, "image_size")
        # PSFs, OTFs, the sampling plan and the lens transmittance derive from the buffers above: they live in
        # this cache and are rebuilt whenever a buffer is replaced or edited in place (load_state_dict too)
        self._derived = DerivedCache()
        self._pupil_grid = None  # (key, PupilSampling on the CPU): see _make_plan
        self.lens_transmittance()  # checks the lens table covers the wavelengths
        self._plan()  # raises now for a request that cannot be met
        if not self._psf_depends_on_parameters():
            with torch.no_grad():
                self.psf()
                if self.image_size is not None:
                    self.otf(self.image_size)

    def __getstate__(self):
        # copies rebuild the pupil grid from the buffers on first use (it can be large)
        return {**self.__dict__, "_pupil_grid": None}

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # retinatorch 0.1 stored the lens table, which now derives from wavelengths_nm
        state_dict.pop(prefix + "lens_unit_density", None)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    # ----- sampling plan (module docstring) -----
    @property
    def batched_eyes(self) -> bool:
        """Whether this layer holds a batch of eyes (``zernike_um`` of shape ``(B, J)``)."""
        return self.zernike_um.ndim == 2

    def _config_key(self) -> tuple:
        return (
            self.pixel_size_deg,
            self.measured_pupil_diameter_mm,
            self.pupil_diameter_mm,
            self.measured_wavelength_nm,
            self.lca,
            self.psf_radius_factor,
            self.max_fine_samples,
            self.fixed_psf_size_px,
        )

    def _plan_sources(self) -> tuple:
        # a learnable PSF keeps the plan it was built with (its support must not change while it trains)
        if self._psf_depends_on_parameters():
            return (self.wavelengths_nm,)
        return (self.zernike_um, self.defocus_diopters, self.wavelengths_nm)

    def _plan(self) -> _Plan:
        """The sampling plan (support K, oversampling s, pupil grid) for the current buffers (cached)."""
        return self._derived.get(
            "plan", self._plan_sources(), self._make_plan, key=(self._config_key(), self.wavelengths_nm.device)
        )

    def _make_plan(self) -> _Plan:
        wl = self.wavelengths_nm.detach().to(device="cpu", dtype=torch.float64)
        z = self.zernike_um.detach().to(device="cpu", dtype=torch.float64)
        n_coeff = z.shape[-1]
        pix_rad = math.radians(self.pixel_size_deg)
        lam_min_mm, lam_max_mm = float(wl.min()) * 1e-6, float(wl.max()) * 1e-6
        p = self.pupil_diameter_mm
        s = max(1, math.ceil(2 * p * pix_rad / lam_min_mm - 1e-9))
        s += s % 2 == 0
        coeffs = _coefficients_per_wavelength(
            z.reshape(-1, n_coeff),
            n_coeff,
            wl,
            measured_wavelength_nm=self.measured_wavelength_nm,
            measured_pupil_diameter_mm=self.measured_pupil_diameter_mm,
            lca=self.lca,
            defocus_diopters=self.defocus_diopters.detach().cpu(),
        )
        geom_rad = 1e-3 * max_wavefront_slope_mrad(
            coeffs, measured_pupil_diameter_mm=self.measured_pupil_diameter_mm, pupil_diameter_mm=p
        )
        radius_rad = 1.25 * geom_rad + self.psf_radius_factor * lam_max_mm / p
        if self.fixed_psf_size_px is None:
            if pix_rad > radius_rad:
                raise ValueError(
                    f"pixels of {self.pixel_size_deg:g} deg are coarser than the whole PSF support "
                    f"({math.degrees(radius_rad):.3g} deg): the optics cannot be represented at this sampling; "
                    "use finer pixels or leave the optics out"
                )
            k = 2 * math.ceil(radius_rad / pix_rad) + 1
            # widen the support (by at most a few pixels) so the fine grid s·K has only small prime factors:
            # the pupil FFT of an N with a large prime factor is 2-3x slower (e.g. N = 261 = 9·29)
            bumped = k
            while not _is_smooth(s * bumped) and bumped < k + 16:
                bumped += 2
            if _is_smooth(s * bumped) and s * bumped <= self.max_fine_samples:
                k = bumped
        else:
            k = self.fixed_psf_size_px
        n_fine = s * k
        if n_fine > self.max_fine_samples:
            raise ValueError(
                f"this optics needs {n_fine} PSF samples per side ({k} px x oversampling {s}; geometric blur "
                f"{math.degrees(geom_rad) * 60:.1f} arcmin) > max_fine_samples={self.max_fine_samples}: reduce the "
                "pupil, the defocus or the pixel size, or raise max_fine_samples"
            )
        spacing = pix_rad / s * ARCMIN_PER_RADIAN
        n_eyes, n_wl = z.reshape(-1, n_coeff).shape[0], wl.numel()
        check_memory(
            n_fine**2 * (n_wl * (PUPIL_BYTES_PER_SAMPLE + n_coeff) + n_eyes * FINE_PSF_BYTES_PER_SAMPLE),
            f"WavefrontOptics ({n_wl} wavelengths x {n_fine}² fine PSF samples x {n_coeff} Zernike coefficients, "
            f"{n_eyes} eye(s))",
            "use fewer wavelengths, coarser pixels, a smaller pupil or fewer Zernike orders",
        )
        # the pupil grid depends on these numbers alone: kept on the CPU, keyed on their values, so a new plan
        # with the same grid (after .to(), or an edit that leaves the support unchanged) does not rebuild it
        key = (n_coeff, n_fine, spacing, p, self.measured_pupil_diameter_mm, tuple(wl.tolist()))
        return _Plan(k, s, n_fine, spacing, key)

    def _sampling(self) -> PupilSampling:
        """The plan's pupil grid and Zernike basis on the buffers' device, built on first need (a PSF that comes
        from the on-disk cache needs none)."""
        key = self._plan().grid_key
        entry = self._pupil_grid
        if entry is None or entry[0] != key:
            entry = (key, _shared_pupil_sampling(key))
            self._pupil_grid = entry
        ps, dev = entry[1], self.wavelengths_nm.device
        return self._derived.get(
            "sampling",
            (),
            lambda: PupilSampling(
                ps.num_samples,
                ps.index.to(dev),
                ps.valid.to(dev),
                ps.basis.to(dev),
                ps.r2_mm2.to(dev),
                ps.dx_mm.to(dev),
                ps.wavelengths_nm.to(dev),
            ),
            key=(key, dev),
        )

    @property
    def psf_size_px(self) -> int:
        """PSF support K in pixels (odd)."""
        return self._plan().psf_size_px

    @property
    def oversampling(self) -> int:
        """Fine PSF samples per pixel s (odd)."""
        return self._plan().oversampling

    @property
    def num_fine_samples(self) -> int:
        """Fine PSF grid size s·K."""
        return self._plan().num_fine_samples

    @property
    def fine_spacing_arcmin(self) -> float:
        """Spacing of the fine PSF grid, arcmin."""
        return self._plan().fine_spacing_arcmin

    # ----- PSF -----
    def _psf_depends_on_parameters(self) -> bool:
        return "zernike_um" in self.learnable or "defocus_diopters" in self.learnable

    def _fine_psf(self, dtype) -> torch.Tensor:
        """``(B or 1, L, sK, sK)`` PSFs at the fine spacing, from the current parameters."""
        z = self.zernike_um.to(dtype)
        return psf_from_pupil(
            z if z.ndim == 2 else z[None],
            self._sampling(),
            measured_wavelength_nm=self.measured_wavelength_nm,
            measured_pupil_diameter_mm=self.measured_pupil_diameter_mm,
            lca=self.lca,
            defocus_diopters=self.defocus_diopters.to(dtype),
            stiles_crawford_rho_per_mm2=self.stiles_crawford_rho,
        )

    #: fine-grid complex samples per block of wavelengths (bounds the memory of a PSF computation: a 301-λ,
    #: 1215² plan would otherwise hold several 7 GB arrays at once)
    _FINE_BLOCK_ELEMENTS = 1 << 25

    def _blocked_pixel_psf(self, z: torch.Tensor, defocus, aperture=None) -> torch.Tensor:
        """Pixel-grid PSFs ``(B, L, K, K)`` for ``(B, J)`` coefficients, computed a block of wavelengths at a
        time (each block's fine PSFs are integrated to pixels before the next is made)."""
        plan = self._plan()
        full = self._sampling()
        L = full.wavelengths_nm.numel()
        step = max(1, self._FINE_BLOCK_ELEMENTS // max(1, z.shape[0] * plan.num_fine_samples**2))
        blocks = []
        for start in range(0, L, step):
            sl = slice(start, min(L, start + step))
            sampling = (
                full
                if (start == 0 and sl.stop == L)
                else type(full)(
                    full.num_samples,
                    full.index[sl],
                    full.valid[sl],
                    full.basis[sl],
                    full.r2_mm2[sl],
                    full.dx_mm[sl],
                    full.wavelengths_nm[sl],
                )
            )
            fine = psf_from_pupil(
                z,
                sampling,
                measured_wavelength_nm=self.measured_wavelength_nm,
                measured_pupil_diameter_mm=self.measured_pupil_diameter_mm,
                lca=self.lca,
                defocus_diopters=defocus,
                stiles_crawford_rho_per_mm2=self.stiles_crawford_rho,
                aperture_diameter_mm=aperture,
                normalize=False,
            )
            blocks.append(self._pixel_psf(fine, plan))
        return blocks[0] if len(blocks) == 1 else torch.cat(blocks, dim=1)

    def psf_for(
        self, zernike_um: torch.Tensor, *, defocus_diopters=None, pupil_diameter_mm=None, dtype=torch.float64
    ) -> torch.Tensor:
        """Pixel-grid PSFs ``(B, L, K, K)`` for other eyes ``(B, J)`` on this layer's sampling plan (pupil,
        wavelengths, pixel size, support): the batched path of random-eye augmentation.

        ``defocus_diopters`` (scalar or ``(B,)``) replaces the layer's own extra defocus.
        ``pupil_diameter_mm`` (scalar or ``(B,)``, each <= this layer's ``pupil_diameter_mm``) stops each eye
        down to its own calculation pupil on the same grid (the coefficients stay defined over
        ``measured_pupil_diameter_mm``); the support must then have been sized for the smallest pupil's
        diffraction (``psf_size_px``). Eyes whose blur exceeds the support the layer was built for raise the
        pupil-sampling error. The PSFs are computed on the device of this layer's buffers.
        """
        return self._blocked_pixel_psf(*self.psf_arguments(zernike_um, defocus_diopters, pupil_diameter_mm, dtype))

    def psf_arguments(self, zernike_um, defocus_diopters=None, pupil_diameter_mm=None, dtype=torch.float64) -> tuple:
        """The arguments of :meth:`psf_for` checked and put in its form, for it and for other PSF paths on this
        layer's plan (:meth:`~retinatorch.augmentation.RandomEye.psf_for`).

        Returns:
            ``(zernike_um (B, J_layer) in dtype, zero-padded to the layer's basis; defocus: scalar or (B,) in dtype,
            the layer's own when None; pupils (B,) float64 or None)``, on the device of the layer's buffers.

        Raises:
            ValueError: non-finite or non-``(B, J)`` coefficients, more of them than the layer's basis holds,
                defocus or pupils neither scalar nor ``(B,)``, pupils above the layer's.
        """
        dev = self.wavelengths_nm.device
        z = _checks.check_finite(_checks.as_tensor(zernike_um, "zernike_um", dtype=dtype, device=dev), "zernike_um")
        _checks.check_ndim(z, "zernike_um", 2, "(B, J)")
        n_coeff = self.zernike_um.shape[-1]  # (the plan's pupil basis holds as many; not built here)
        if z.shape[1] > n_coeff:
            raise ValueError(f"zernike_um has {z.shape[1]} coefficients; this layer's pupil basis holds {n_coeff}")
        z = nn.functional.pad(z, (0, n_coeff - z.shape[1]))
        b = z.shape[0]
        d = (
            self.defocus_diopters.to(dtype)
            if defocus_diopters is None
            else torch.as_tensor(defocus_diopters, dtype=dtype, device=dev)
        )
        if d.ndim and d.numel() not in (1, b):
            raise ValueError(f"defocus_diopters must be a scalar or ({b},), got shape {tuple(d.shape)}")
        aperture = None
        if pupil_diameter_mm is not None:
            aperture = torch.as_tensor(pupil_diameter_mm, dtype=torch.float64, device=dev).reshape(-1)
            if aperture.numel() not in (1, b):
                raise ValueError(f"pupil_diameter_mm must be a scalar or ({b},), got shape {tuple(aperture.shape)}")
            if _checks.input_checks_enabled() and bool((aperture > self.pupil_diameter_mm * (1 + 1e-12)).any()):
                raise ValueError(
                    f"pupil_diameter_mm must be <= this layer's pupil ({self.pupil_diameter_mm:g} mm), "
                    f"got max {float(aperture.max()):g}"
                )
        return z, d, aperture

    def _compute_psf(self, dtype) -> torch.Tensor:
        z = self.zernike_um.to(dtype)
        psf = self._blocked_pixel_psf(z if z.ndim == 2 else z[None], self.defocus_diopters.to(dtype))
        return psf if self.batched_eyes else psf[0]

    def _pixel_psf(self, fine: torch.Tensor, plan: _Plan) -> torch.Tensor:
        """Fine ``(B, L, sK, sK)`` PSFs (any normalisation) -> pixel-grid ``(B, L, K, K)`` summing to 1 (area
        or point sampling)."""
        k, s = plan.psf_size_px, plan.oversampling
        if self.psf_sampling == "area":
            psf = fine.reshape(*fine.shape[:-2], k, s, k, s).sum(dim=(-3, -1))
            psf = psf / psf.sum(dim=(-2, -1), keepdim=True)
        else:
            spec = torch.fft.fftshift(torch.fft.fft2(torch.fft.ifftshift(fine, dim=(-2, -1))), dim=(-2, -1))
            c = plan.num_fine_samples // 2
            block = spec[..., c - k // 2 : c + k // 2 + 1, c - k // 2 : c + k // 2 + 1]
            psf = torch.fft.fftshift(torch.fft.ifft2(torch.fft.ifftshift(block, dim=(-2, -1))), dim=(-2, -1)).real
            psf = psf / psf.sum(dim=(-2, -1), keepdim=True)
        return psf

    def _psf_sources(self) -> tuple:
        return (self.zernike_um, self.defocus_diopters, self.wavelengths_nm)

    def psf(self, dtype=torch.float64) -> torch.Tensor:
        """The pixel-grid PSFs forward uses: ``(L, K, K)`` (or ``(B, L, K, K)``), each summing to 1.

        Computed in float64 from the current buffers and kept until one of them changes (or computed in
        ``dtype`` on every call where a learnable parameter needs its gradient)."""
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating-point torch.dtype, got {dtype!r}")
        if torch.is_grad_enabled() and self._psf_depends_on_parameters():
            return self._compute_psf(dtype)
        psf = self._derived.get(
            "psf",
            self._psf_sources(),
            self._cached_psf,
            key=(self._config_key(), self.stiles_crawford_rho, self.psf_sampling, self.psf_size_px, self.oversampling),
        )
        return psf.to(dtype)

    def _cached_psf(self) -> torch.Tensor:
        """The float64 pixel PSFs, from the on-disk cache (:mod:`retinatorch.diskcache`) where they were computed
        before for the same configuration and coefficients."""
        plan = self._plan()
        inputs = dict(
            algorithm=PSF_ALGORITHM_VERSION,
            config=self._config_key(),
            wavelengths_nm=self.wavelengths_nm,
            zernike_um=self.zernike_um,
            defocus_diopters=self.defocus_diopters,
            stiles_crawford_rho=self.stiles_crawford_rho,
            psf_sampling=self.psf_sampling,
            plan=(plan.psf_size_px, plan.oversampling, plan.num_fine_samples, plan.fine_spacing_arcmin),
            batched=self.batched_eyes,
        )
        psf = diskcache.cached("psf", inputs, lambda: {"psf": self._compute_psf(torch.float64)})["psf"]
        return psf.to(self.wavelengths_nm.device)

    def psf_fine(self, dtype=torch.float64) -> torch.Tensor:
        """The PSFs at the fine spacing ``fine_spacing_arcmin`` before pixel integration, ``(L, sK, sK)``."""
        fine = self._fine_psf(dtype)
        return fine if self.batched_eyes else fine[0]

    def fft_shape(self, image_size, psf_size_px: int | None = None) -> tuple:
        """``(Hp, Wp)``: the padded FFT grid an ``(H, W)`` image is convolved on (:func:`padded_fft_size` of each
        side with the PSF support ``psf_size_px``, default this layer's)."""
        size = tuple(image_size) if isinstance(image_size, (tuple, list, torch.Size)) else None
        if size is None or len(size) != 2 or any(int(v) != v or int(v) < 1 for v in size):
            raise ValueError(f"image_size must be (H, W) with positive integers, got {image_size!r}")
        h, w = (int(v) for v in size)
        k = self.psf_size_px if psf_size_px is None else int(psf_size_px)
        return padded_fft_size(h, k), padded_fft_size(w, k)

    def kernel_spectrum(self, kernels: torch.Tensor, image_size) -> torch.Tensor:
        """``rfft2`` of centred kernels ``(..., K, K)`` (K odd) on the padded grid of an ``(H, W)`` image:
        what :meth:`forward` multiplies an image's spectrum by (for the PSF, :meth:`otf` with ``image_size``).

        Shape:
            ``(..., K, K)`` -> ``(..., Hp, Wp // 2 + 1)`` complex, ``(Hp, Wp)`` = :meth:`fft_shape`.
        """
        k = kernels.shape[-1]
        if kernels.shape[-2] != k or k % 2 == 0:
            raise ValueError(f"kernels must be (..., K, K) with K odd, got shape {tuple(kernels.shape)}")
        hp, wp = self.fft_shape(image_size, k)
        kern = nn.functional.pad(kernels, (0, wp - k, 0, hp - k))
        return torch.fft.rfft2(torch.roll(kern, shifts=(-(k // 2), -(k // 2)), dims=(-2, -1)))

    def otf(self, image_size=None, dtype=torch.float64) -> torch.Tensor:
        """OTF of :meth:`psf`. Without ``image_size``: ``fft2`` on the K×K grid, DC at the centre (``(L, K, K)``
        complex; frequencies ``(k - K//2) / (K · pixel_size_deg)`` cycles/deg). With ``image_size``: the
        ``rfft2`` OTF on the padded grid forward multiplies by (kept until a buffer changes)."""
        if image_size is None:
            psf = self.psf(dtype)
            return torch.fft.fftshift(torch.fft.fft2(torch.fft.ifftshift(psf, dim=(-2, -1))), dim=(-2, -1))
        size = tuple(int(v) for v in image_size)
        if torch.is_grad_enabled() and self._psf_depends_on_parameters():
            return self.kernel_spectrum(self.psf(dtype), size)
        psf64 = self.psf(torch.float64)
        return self._derived.get(
            "otf",
            (psf64,),
            lambda: self.kernel_spectrum(psf64, size).to(
                torch.complex128 if dtype == torch.float64 else torch.complex64
            ),
            key=(size, dtype),
        )

    # ----- forward -----
    def irradiance_factor(self, pupil_diameter_mm=None):
        """π / (1 + 4 N² (1 + |m|)²) with N = focal length / pupil diameter (sr): a float for this layer's
        pupil, or a float64 tensor for a tensor of pupils ``pupil_diameter_mm``."""
        if pupil_diameter_mm is None:
            n = self.focal_length_mm / self.pupil_diameter_mm
            return math.pi / (1 + 4 * n**2 * (1 + abs(self.magnification)) ** 2)
        n = self.focal_length_mm / torch.as_tensor(pupil_diameter_mm, dtype=torch.float64)
        return math.pi / (1 + 4 * n**2 * (1 + abs(self.magnification)) ** 2)

    def off_axis_factor(self, image_size, dtype=torch.float64, device=None, *, pupil_diameter_mm=None) -> torch.Tensor:
        r"""The per-pixel off-axis irradiance factor :math:`R` that :meth:`forward` multiplies the radiance by before
        the PSF (ISETBio's ``cos4th``, :func:`~retinatorch.optics.off_axis.cos4th_falloff`), for an ``(H, W)``
        image centred on :attr:`image_center_deg`, from this layer's focal length, pupil and magnification.

        All ones when :attr:`off_axis_falloff` is False. ``pupil_diameter_mm``: None (this layer's pupil) or
        ``(B,)`` per-image pupils (:meth:`apply_psf`), which give ``(B, H, W)``. Computed in float64 (kept until
        the geometry changes) and returned in ``dtype`` on ``device`` (default: the buffers').

        Shape:
            ``(H, W)``, or ``(B, H, W)`` for per-image pupils.

        Example:
            >>> import retinatorch as rt
            >>> o = rt.WavefrontOptics(wavelengths_nm=[550.0], pixel_size_deg=1 / 60, image_center_deg=(10.0, 0.0))
            >>> round(float(o.off_axis_factor((33, 33))[16, 16]), 4)  # cos⁴(10°)
            0.9406
        """
        h, w = _checks.check_size2(image_size, "image_size")
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating-point torch.dtype, got {dtype!r}")
        dev = self.wavelengths_nm.device if device is None else torch.device(device)
        if pupil_diameter_mm is not None:
            pupils = _checks.as_tensor(pupil_diameter_mm, "pupil_diameter_mm", dtype=torch.float64).reshape(-1)
            if not self.off_axis_falloff:
                return torch.ones(pupils.numel(), h, w, dtype=dtype, device=dev)
            # (one image's pupil gave (H, W): the formula takes a one-element tensor for a scalar)
            return self._falloff(h, w, pupils.cpu()).to(dtype=dtype, device=dev).reshape(pupils.numel(), h, w)
        if not self.off_axis_falloff:
            return torch.ones(h, w, dtype=dtype, device=dev)
        geometry = (h, w, self.pixel_size_deg, self.focal_length_mm, self.pupil_diameter_mm, self.magnification)
        return self._derived.get(
            "off_axis",
            (),
            lambda: self._falloff(h, w, self.pupil_diameter_mm).to(dtype=dtype, device=dev),
            key=(geometry, self.image_center_deg, dtype, dev),
        )

    def _falloff(self, h: int, w: int, pupils) -> torch.Tensor:
        return cos4th_falloff(
            (h, w),
            pixel_size_deg=self.pixel_size_deg,
            focal_length_mm=self.focal_length_mm,
            pupil_diameter_mm=pupils,
            image_center_deg=self.image_center_deg,
            magnification=abs(self.magnification),
        )

    def _with_falloff(self, radiance: torch.Tensor, pupil_diameter_mm=None) -> torch.Tensor:
        """``radiance`` times the off-axis factor (itself when the falloff is off), before the PSF."""
        if not self.off_axis_falloff:
            return radiance
        h, w = radiance.shape[-2:]
        if pupil_diameter_mm is not None:  # one factor per image (a scalar broadcasts)
            r = self.off_axis_factor((h, w), radiance.dtype, radiance.device, pupil_diameter_mm=pupil_diameter_mm)
            return radiance * r[:, None]
        return radiance * self.off_axis_factor((h, w), radiance.dtype, radiance.device)

    def _lens_unit_density(self) -> torch.Tensor:
        wl = self.wavelengths_nm
        try:
            if self.lens_age_years is not None:
                return lens_density_cie2006(wl.detach().cpu(), self.lens_age_years).to(wl.device)
            return lens_unit_density(wl.detach().cpu()).to(wl.device)
        except ValueError as e:  # outside the table: only a lens of density 0 can go there
            if "lens_density" in self.learnable or float(self.lens_density) != 0:
                raise ValueError(f"{e}; set lens_density=0 to use wavelengths outside the lens table") from None
        return torch.zeros_like(wl)

    def lens_transmittance(self) -> torch.Tensor:
        """``10^(-lens_density · D(λ))`` ``(L,)`` with D the unit lens density (Stockman & Sharpe table), or the CIE
        170-1 ocular media density at ``lens_age_years``."""
        if torch.is_grad_enabled() and self.lens_density.requires_grad:
            return transmittance(self.lens_density, self._lens_unit_density())
        return self._derived.get(
            "lens",
            (self.lens_density, self.wavelengths_nm),
            lambda: transmittance(self.lens_density, self._lens_unit_density()),
            key=(self.lens_age_years,),
        )

    def check_input(self, radiance: torch.Tensor) -> torch.Tensor:
        """Raise a clear error unless ``radiance`` is a ``(B, L, H, W)`` float tensor this layer can take (its
        wavelength count, finite, non-negative unless ``allow_negative_radiance``; one image per eye for a batch
        of eyes). The value checks follow :func:`retinatorch.set_input_checks`."""
        _checks.check_compute_dtype(_checks.check_tensor(radiance, "radiance"), "radiance")
        _checks.check_ndim(radiance, "radiance", 4, f"(B, {self.wavelengths_nm.numel()}, H, W)")
        if radiance.shape[1] != self.wavelengths_nm.numel():
            raise ValueError(
                f"radiance must have {self.wavelengths_nm.numel()} wavelength bands, got shape {tuple(radiance.shape)}"
            )
        ext = _checks._extremes(radiance) if _checks.input_checks_enabled() else None  # one pass over the data
        if ext is not None:
            lo, hi = ext
            if not (math.isfinite(lo) and math.isfinite(hi)):
                _checks.check_finite(radiance, "radiance")  # the detailed message
            if not self.allow_negative_radiance and lo < 0:
                raise ValueError(
                    f"radiance must be >= 0, got minimum {lo:.6g} (the natural display's exact spectra go "
                    "negative: build the optics with allow_negative_radiance=True, or the display with "
                    "clip_negative=True)"
                )
            # the FFT convolution sums up to Hp·Wp samples: past this the result overflows to inf/NaN (issue #14)
            hp, wp = self.fft_shape(radiance.shape[-2:])
            largest = torch.finfo(radiance.dtype).max / (4.0 * hp * wp)
            if max(abs(lo), abs(hi)) > largest:
                raise ValueError(
                    f"radiance reaches {max(abs(lo), abs(hi)):.3g}, past {largest:.3g}, where the {hp}x{wp} FFT "
                    f"convolution overflows {radiance.dtype}: pass float64 radiance, or scale it down"
                )
        if self.batched_eyes and radiance.shape[0] != self.zernike_um.shape[0]:
            raise ValueError(
                f"radiance batch ({radiance.shape[0]}) must match the {self.zernike_um.shape[0]} eyes in zernike_um"
            )
        return radiance

    @_checks.full_precision
    def apply_psf(self, radiance: torch.Tensor, psf: torch.Tensor, *, pupil_diameter_mm=None) -> torch.Tensor:
        r"""Retinal irradiance of ``radiance`` through given PSFs: :meth:`forward` with another eye's PSFs.

        .. math:: E = \frac{\pi}{1 + 4 N_b^2 (1 + |m|)^2}\, T_\text{lens}(\lambda)\,((R_b L) \circledast \mathrm{PSF})

        with :math:`R_b` the off-axis factor (:meth:`off_axis_factor` for that pupil; 1 when it is off).

        Args:
            radiance: ``(B, L, H, W)`` photons/(s·sr·m²·nm).
            psf: ``(L, K, K)`` or ``(B, L, K, K)`` pixel-grid PSFs (e.g. :meth:`psf_for`), each summing to 1.
            pupil_diameter_mm: None (this layer's pupil) or ``(B,)`` per-image pupils, mm, for the
                irradiance factor (N_b = focal length / pupil).

        Returns:
            ``(B, L, H, W)`` photons/(s·m²·nm).
        """
        self.check_input(radiance)
        _checks.check_tensor(psf, "psf")
        b, n_wl = radiance.shape[:2]
        k = psf.shape[-1]
        if (
            psf.ndim not in (3, 4)
            or psf.shape[-3] != n_wl
            or psf.shape[-2] != k
            or k % 2 == 0
            or (psf.ndim == 4 and psf.shape[0] != b)
        ):
            raise ValueError(
                f"psf must be (L, K, K) or (B, L, K, K) with K odd, L = {n_wl} and B = {b} (the radiance's), got "
                f"shape {tuple(psf.shape)}"
            )
        if pupil_diameter_mm is not None:
            pupils = _checks.as_tensor(pupil_diameter_mm, "pupil_diameter_mm", dtype=torch.float64).reshape(-1)
            if pupils.numel() not in (1, b):
                raise ValueError(
                    f"pupil_diameter_mm must be a scalar or ({b},) (one per image), got shape {tuple(pupils.shape)}"
                )
            _checks.check_finite_within(pupils, "pupil_diameter_mm", torch.finfo(torch.float64).tiny)
        if b == 0:  # an empty batch: an empty result (the FFT libraries refuse zero-length transforms)
            return radiance * self._irradiance_scale(radiance)
        self._check_forward_memory(radiance, psf.shape[-1])
        out = convolve_psf(
            self._with_falloff(radiance, pupil_diameter_mm), psf.to(radiance.dtype), padding=self.padding
        )
        return out * self._irradiance_scale(radiance, pupil_diameter_mm)

    def _check_forward_memory(self, radiance: torch.Tensor, psf_size_px: int | None = None) -> None:
        """Refuse a convolution whose padded FFTs would exceed the memory limit (:mod:`retinatorch.memory`)."""
        b, n_wl, h, w = radiance.shape
        hp, wp = self.fft_shape((h, w), psf_size_px)
        check_memory(
            FORWARD_ELEMENTS_PER_SAMPLE * b * n_wl * hp * wp * radiance.element_size(),
            f"WavefrontOptics.forward ({b} images x {n_wl} wavelengths x {hp}x{wp} padded pixels, {radiance.dtype})",
            "pass fewer images at a time, or use fewer wavelengths or smaller images",
            device=radiance.device,
        )

    def _irradiance_scale(self, radiance: torch.Tensor, pupil_diameter_mm=None) -> torch.Tensor:
        """``(1 or B, L, 1, 1)``: the irradiance factor times the lens transmittance, in radiance's dtype."""
        lens = self.lens_transmittance().to(device=radiance.device, dtype=radiance.dtype)
        if pupil_diameter_mm is None:
            return (self.irradiance_factor() * lens).reshape(1, -1, 1, 1)
        factor = self.irradiance_factor(
            torch.as_tensor(pupil_diameter_mm, dtype=torch.float64, device=radiance.device).reshape(-1)
        )
        return factor.to(radiance.dtype).reshape(-1, 1, 1, 1) * lens.reshape(1, -1, 1, 1)

    @_checks.full_precision
    def forward(self, radiance: torch.Tensor) -> torch.Tensor:
        self.check_input(radiance)
        if radiance.shape[0] == 0:  # an empty batch: an empty result (the FFT libraries refuse zero-length ones)
            return radiance * self._irradiance_scale(radiance)
        self._check_forward_memory(radiance)
        otf = self.otf(radiance.shape[-2:], dtype=radiance.dtype)
        blurred = convolve_psf(self._with_falloff(radiance), self.psf(radiance.dtype), padding=self.padding, otf=otf)
        return blurred * self._irradiance_scale(radiance)

    # ----- constructors -----
    @classmethod
    def diffraction_limited(
        cls,
        params: WavefrontOpticsDefaults | None = None,
        *,
        wavelengths_nm,
        pixel_size_deg: float,
        pupil_diameter_mm: float | None = None,
        lca: bool = False,
        **kwargs,
    ) -> WavefrontOptics:
        """Aberration-free optics (no LCA unless asked for), calculation pupil = measured pupil (default
        ``params.pupil_diameter_mm``)."""
        if pupil_diameter_mm is None:
            pupil_diameter_mm = (params or DEFAULTS).pupil_diameter_mm
        kwargs.setdefault("measured_pupil_diameter_mm", pupil_diameter_mm)
        return cls(
            params,
            wavelengths_nm=wavelengths_nm,
            pixel_size_deg=pixel_size_deg,
            zernike_um=torch.zeros(15),
            pupil_diameter_mm=pupil_diameter_mm,
            lca=lca,
            **kwargs,
        )

    @classmethod
    def from_thibos(
        cls,
        pupil_diameter_mm: float,
        subject=None,
        *,
        wavelengths_nm,
        pixel_size_deg: float,
        eye: str = "right",
        **kwargs,
    ) -> WavefrontOptics:
        """Thibos et al. (2002) eyes: the sample mean (``subject=None``) or subject index 0..99 (or 0..69).

        The coefficients come from the smallest measurement pupil >= ``pupil_diameter_mm`` (3, 4.5, 6, 7.5 mm).
        """
        p = _checks.check_positive_scalar(pupil_diameter_mm, "pupil_diameter_mm")
        meas = zdata.thibos_pupil_for(p)
        if subject is None:
            z = zdata.thibos_mean(meas)
        else:
            subjects = zdata.thibos_subjects(meas, eye)
            i = int(subject)
            if not 0 <= i < subjects.shape[0]:
                raise ValueError(
                    f"subject must be in 0..{subjects.shape[0] - 1} for the {meas} mm Thibos data, got {subject}"
                )
            z = subjects[i]
        return cls(
            wavelengths_nm=wavelengths_nm,
            pixel_size_deg=pixel_size_deg,
            zernike_um=z,
            measured_pupil_diameter_mm=meas,
            pupil_diameter_mm=p,
            **kwargs,
        )

    @staticmethod
    def jaeken_artal_zernike(
        subject: int | None = None,
        eye: str = "right",
        eccentricity_deg=0.0,
        *,
        subject_rank: int | None = None,
        subtract_central_refraction: bool | None = None,
    ) -> torch.Tensor:
        r"""Jaeken & Artal (2012) coefficients at horizontal-meridian positions, as ISETBio's
        ``ArtalOptics.oiForSubjectAtEccentricity`` prepares them.

        .. math:: c_j(x) = (1 - t)\,\tilde c_j(x_i) + t\,\tilde c_j(x_{i+1}), \qquad
                  \tilde c_4 = c_4 - c_4(0)\ \text{(central refraction subtracted)}

        (``interp1`` linear between the 1° measurements, :math:`x_i \le x \le x_{i+1}`). Piston and tilt
        (j < 3) are zeroed: they only shift the PSF (ISETBio centres its ensemble PSFs, ``zeroCenterPSF``).

        Args:
            subject: published subject number, 1..130 (the chapter's Fig. 6 shows subjects 49, 51 and 15);
                exactly one of ``subject`` and ``subject_rank``.
            eye: ``"right"`` or ``"left"``.
            eccentricity_deg: horizontal position x (degrees, −40..40; positive is the visual field's right
                of the fovea, as the data), or ``(x, y)`` / ``(N, 2)`` positions with y = 0: the data hold the
                horizontal meridian only (ISETBio computes off-meridian positions at y = 0 with a warning; pass
                ``(x, 0)`` to do the same).
            subject_rank: rank by foveal PSF resolution, 1 = best (:func:`~retinatorch.datasets.zernike.
                subject_ranking`, per eye).
            subtract_central_refraction: None (default) follows ISETBio's list for this eye
                (:func:`~retinatorch.datasets.zernike.requires_central_refraction`); True / False forces it.
                Only the defocus c₄ at 0° is subtracted, from every position (ISETBio's
                ``subtractCentralRefraction``).

        Returns:
            ``(15,)`` µm (OSA j 0..14, over the 4 mm measurement pupil), or ``(N, 15)`` for ``(N, 2)``
            positions; float64.

        Raises:
            ValueError: subject 0 or out of range, both or neither of subject / subject_rank, an eye whose
                data hold NaN or zeros (ISETBio rejects it; the message names the subject), a position off
                the horizontal meridian or beyond ±40°.

        Example:
            >>> import retinatorch as rt
            >>> rt.WavefrontOptics.jaeken_artal_zernike(15, "right", 5.0).shape
            torch.Size([15])
            >>> rt.WavefrontOptics.jaeken_artal_zernike(subject_rank=10, eccentricity_deg=[(1.0, 0.0), (5.0, 0)]).shape
            torch.Size([2, 15])
        """
        s = zdata.resolve_subject("jaeken_artal", subject, subject_rank=subject_rank, eye=eye)
        sub = _central_refraction_choice(subtract_central_refraction, "jaeken_artal", s, eye)
        zmap = zdata.jaeken_artal_subject(s, eye).clone()  # (81, 15)
        grid = torch.tensor(zdata.JAEKEN_ARTAL_HORIZONTAL_ECC_DEG, dtype=torch.float64)
        ecc, single = _positions_deg(eccentricity_deg)
        if bool((ecc[:, 1].abs() > 1e-9).any()):
            raise ValueError(
                "eccentricity_deg must lie on the horizontal meridian (y = 0) for Jaeken & Artal (2012), who measured "
                f"it only; got y = {ecc[:, 1].tolist()} (ISETBio computes such positions at y = 0: pass (x, 0))"
            )
        x = ecc[:, 0]
        lo, hi = float(grid[0]), float(grid[-1])
        if bool(((x < lo) | (x > hi)).any()):
            raise ValueError(
                f"eccentricity_deg must lie in [{lo:g}, {hi:g}] deg horizontally (the Jaeken & Artal data), got "
                f"{x.tolist()}"
            )
        if sub:
            zmap[:, DEFOCUS_J] = zmap[:, DEFOCUS_J] - zmap[int(torch.nonzero(grid == 0)[0]), DEFOCUS_J]
        i0, t = _bracket(grid, x)
        z = zmap[i0] * (1 - t)[:, None] + zmap[i0 + 1] * t[:, None]
        z[:, :3] = 0.0
        return z[0] if single else z

    @classmethod
    def from_jaeken_artal(
        cls,
        subject: int | None = None,
        eye: str = "right",
        eccentricity_deg=0.0,
        *,
        subject_rank: int | None = None,
        wavelengths_nm,
        pixel_size_deg: float,
        pupil_diameter_mm: float = zdata.JAEKEN_ARTAL_PUPIL_MM,
        subtract_central_refraction: bool | None = None,
        **kwargs,
    ) -> WavefrontOptics:
        """A Jaeken & Artal (2012) eye at a horizontal-meridian position (:meth:`jaeken_artal_zernike`; 4 mm
        measurement pupil, in focus at 550 nm); ``(N, 2)`` positions give a batch of eyes. The other keywords
        go to the constructor (``image_center_deg`` places the image for the off-axis falloff: it is not
        taken from ``eccentricity_deg``).

        Example:
            >>> import retinatorch as rt
            >>> o = rt.WavefrontOptics.from_jaeken_artal(
            ...     49, "right", 1.0, wavelengths_nm=[550.0], pixel_size_deg=1 / 60, pupil_diameter_mm=3.0)
            >>> o.measured_pupil_diameter_mm
            4.0
        """
        z = cls.jaeken_artal_zernike(
            subject,
            eye,
            eccentricity_deg,
            subject_rank=subject_rank,
            subtract_central_refraction=subtract_central_refraction,
        )
        return cls(
            wavelengths_nm=wavelengths_nm,
            pixel_size_deg=pixel_size_deg,
            zernike_um=z,
            measured_pupil_diameter_mm=zdata.JAEKEN_ARTAL_PUPIL_MM,
            pupil_diameter_mm=pupil_diameter_mm,
            **kwargs,
        )

    @staticmethod
    def polans_zernike(
        subject: int | None = None,
        eccentricity_deg=(0.0, 0.0),
        *,
        eye: str = "right",
        subject_rank: int | None = None,
        subtract_central_refraction: bool | None = None,
    ) -> torch.Tensor:
        r"""Polans et al. (2015) coefficients at visual-field positions, as ISETBio's
        ``PolansOptics.oiForSubjectAtEccentricity`` prepares them.

        The subject's map (:func:`~retinatorch.datasets.zernike.polans_zernike_map`: ISETBio's outliers and
        all-zero entries refilled by linear scattered interpolation, every other node as measured) is
        interpolated bilinearly between the nodes, as ``interp2``:

        .. math:: c_j(x, y) = \sum_{a, b \in \{0, 1\}} (1 - |a - t_x|)(1 - |b - t_y|)\,
                  \tilde c_j(x_{i + a}, y_{k + b}), \qquad \tilde c_4 = c_4 - c_4(0, 0)

        (the central refraction, the defocus at (0, 0), subtracted where asked).

        Args:
            subject: published subject number, 1..10; exactly one of ``subject`` and ``subject_rank``.
            eccentricity_deg: ``(x, y)`` degrees (x horizontal −40..40, y vertical −25..25: the subject's data at
                horizontal x, vertical y, ISETBio's coordinates), ``(N, 2)`` positions, or a number x (y = 0).
            eye: ``"right"`` only (Polans et al. measured right eyes; ``"left"`` raises).
            subject_rank: rank by foveal PSF resolution, 1 = best: ISETBio's ``[6 9 2 10 8 4 3 5 1 7]``.
            subtract_central_refraction: None (default) follows ISETBio's list (every subject except 1, 2, 4, 7,
                :func:`~retinatorch.datasets.zernike.requires_central_refraction`); True / False forces it.

        Returns:
            ``(21,)`` µm (OSA j 0..20, j < 3 zero, over the 4 mm measurement pupil), or ``(N, 21)``; float64.

        Raises:
            ValueError: subject 0 or beyond 10, both or neither of subject / subject_rank, a left eye, a
                position beyond the measured grid.

        Example:
            >>> import retinatorch as rt
            >>> z = rt.WavefrontOptics.polans_zernike(subject_rank=1, eccentricity_deg=(5.0, -2.5))  # subject 6
            >>> z.shape
            torch.Size([21])
        """
        s = zdata.resolve_subject("polans", subject, subject_rank=subject_rank, eye=eye)
        sub = _central_refraction_choice(subtract_central_refraction, "polans", s, eye)
        m = zdata.polans_zernike_map(s)
        zmap, hs, vs = m["zcoeffs_um"], m["horizontal_ecc_deg"], m["vertical_ecc_deg"]  # (11, 81, 21)
        ecc, single = _positions_deg(eccentricity_deg)
        x, y = ecc[:, 0], ecc[:, 1]
        if bool(((x < hs[0]) | (x > hs[-1]) | (y < vs[0]) | (y > vs[-1])).any()):
            raise ValueError(
                f"eccentricity_deg must lie in horizontal [{float(hs[0]):g}, {float(hs[-1]):g}] and vertical "
                f"[{float(vs[0]):g}, {float(vs[-1]):g}] deg (the Polans data), got {ecc.tolist()}"
            )
        if sub:
            centre = zmap[int((vs == 0).nonzero()[0]), int((hs == 0).nonzero()[0]), DEFOCUS_J]
            zmap[..., DEFOCUS_J] = zmap[..., DEFOCUS_J] - centre
        ix, tx = _bracket(hs, x)
        iy, ty = _bracket(vs, y)
        tx, ty = tx[:, None], ty[:, None]
        z = (
            (1 - tx) * (1 - ty) * zmap[iy, ix]
            + tx * (1 - ty) * zmap[iy, ix + 1]
            + (1 - tx) * ty * zmap[iy + 1, ix]
            + tx * ty * zmap[iy + 1, ix + 1]
        )
        return z[0] if single else z

    @classmethod
    def from_polans(
        cls,
        subject: int | None = None,
        eccentricity_deg=(0.0, 0.0),
        *,
        eye: str = "right",
        subject_rank: int | None = None,
        wavelengths_nm,
        pixel_size_deg: float,
        pupil_diameter_mm: float = zdata.POLANS_PUPIL_MM,
        subtract_central_refraction: bool | None = None,
        **kwargs,
    ) -> WavefrontOptics:
        """A Polans et al. (2015) right eye at ``(x, y)`` (:meth:`polans_zernike`; 4 mm measurement pupil);
        ``(N, 2)`` positions give a batch of eyes. The other keywords go to the constructor.

        Example:
            >>> import retinatorch as rt
            >>> o = rt.WavefrontOptics.from_polans(
            ...     subject_rank=1, eccentricity_deg=(5.0, 0.0), wavelengths_nm=[550.0], pixel_size_deg=1 / 60)
            >>> o.zernike_um.shape
            torch.Size([21])
        """
        z = cls.polans_zernike(
            subject,
            eccentricity_deg,
            eye=eye,
            subject_rank=subject_rank,
            subtract_central_refraction=subtract_central_refraction,
        )
        return cls(
            wavelengths_nm=wavelengths_nm,
            pixel_size_deg=pixel_size_deg,
            zernike_um=z,
            measured_pupil_diameter_mm=zdata.POLANS_PUPIL_MM,
            pupil_diameter_mm=pupil_diameter_mm,
            **kwargs,
        )

    def extra_repr(self) -> str:
        return (
            f"L={self.wavelengths_nm.numel()}, pixel={self.pixel_size_deg * 60:.3g} arcmin, "
            f"pupil={self.pupil_diameter_mm} mm (measured {self.measured_pupil_diameter_mm}), "
            f"psf={self.psf_size_px} px x{self.oversampling}, learnable={self.learnable}"
        )
