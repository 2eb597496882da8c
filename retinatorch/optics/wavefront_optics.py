r"""The :class:`WavefrontOptics` layer: scene radiance -> retinal spectral irradiance.

.. math::

    E(\lambda, x) = \frac{\pi}{1 + 4 N^2 (1 + |m|)^2}\; T_\text{lens}(\lambda)\;
                    \big(L_\lambda \circledast \mathrm{PSF}_\lambda\big)(x),
    \qquad N = f / p

with radiance :math:`L` in photons/(s·sr·m²·nm), irradiance :math:`E` in photons/(s·m²·nm), ``f``
the focal length, ``p`` the calculation pupil and ``m`` the magnification (0 for a distant scene;
:math:`|m| = f/(d - f)` for an object distance ``d``). ISETBio ``oiCalculateIrradiance`` and
``oiCompute`` with wavefront optics.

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
  size of at least ``H + K//2``, which is enough for nothing to wrap around (:func:`_padded_size`);
  the output keeps ``H×W``.

References:
    Goodman (2005) Introduction to Fourier Optics, 3rd ed.
    Thibos et al. (2002) doi:10.1364/JOSAA.19.002329; Jaeken & Artal (2012) doi:10.1167/iovs.11-8993;
    Polans et al. (2015) doi:10.1364/OPTICA.2.000124.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from .. import _checks
from ..datasets import zernike as zdata
from ..datasets.pigments import lens_unit_density
from .wavefront import (ARCMIN_PER_RADIAN, DEFOCUS_J, STILES_CRAWFORD_RHO_PER_MM2, _coefficients_per_wavelength,
                        psf_from_pupil, pupil_sampling)
from .zernike import zernike_osa

__all__ = ["WavefrontOptics", "WavefrontOpticsDefaults", "convolve_psf", "sample_thibos_zernike",
           "max_wavefront_slope_mrad"]


@dataclass(frozen=True)
class WavefrontOpticsDefaults:
    """Every default of :class:`WavefrontOptics`, in one place."""

    measured_pupil_diameter_mm: float = 3.0
    pupil_diameter_mm: float = 3.0
    measured_wavelength_nm: float = 550.0
    lca: bool = True
    defocus_diopters: float = 0.0
    lens_density: float = 1.0
    focal_length_mm: float = 17.1883          # ISETBio human optics (59.94 D)
    stiles_crawford: bool = False
    psf_radius_factor: float = 32.0           # PSF radius beyond the geometric blur, in λ_max/p
    max_fine_samples: int = 2048
    psf_sampling: str = "area"
    padding: str = "mean"


DEFAULTS = WavefrontOpticsDefaults()
LEARNABLE = ("zernike_um", "defocus_diopters", "lens_density")


def _fast_size(n: int) -> int:
    """Smallest m >= n whose prime factors are 2, 3, 5 (fast FFT sizes)."""
    m = max(1, int(n))
    while not _is_smooth(m, (2, 3, 5)):
        m += 1
    return m


def _padded_size(n: int, k: int) -> int:
    """FFT length for an exact linear convolution of ``n`` samples with a centred kernel of odd size ``k``.

    The signal sits at ``[0, n)`` with zeros after it and the kernel is rolled so its centre is at 0; the
    circular result on ``[0, n)`` has no wrap-around when the length is >= ``n + k//2`` (an offset ``d``
    with ``|d| <= n - 1`` only aliases with ``d ± N``, outside the kernel's ``[-k//2, k//2]``): half the
    padding of a symmetric ``k//2`` on each side.
    """
    return _fast_size(max(n + k // 2, k))


def _is_smooth(n: int, primes=(2, 3, 5, 7)) -> bool:
    """True when n has no prime factor beyond ``primes``."""
    for p in primes:
        while n % p == 0:
            n //= p
    return n == 1


def max_wavefront_slope_mrad(coefficients_um: torch.Tensor, *, measured_pupil_diameter_mm: float,
                             pupil_diameter_mm: float, n_rings: int = 24, n_angles: int = 48) -> float:
    """Largest |∇W| (µm/mm = mrad) over the calculation pupil for coefficients ``(..., J)``."""
    c = coefficients_um.detach().to(torch.float64).reshape(-1, coefficients_um.shape[-1])
    r_max = pupil_diameter_mm / measured_pupil_diameter_mm
    rho = torch.linspace(0, r_max, n_rings, dtype=torch.float64)[:, None]
    th = torch.linspace(0, 2 * math.pi, n_angles + 1, dtype=torch.float64)[None, :-1]
    x = (rho * torch.cos(th)).flatten()
    y = (rho * torch.sin(th)).flatten()
    h = 1e-5

    def w_at(xx, yy):
        r = torch.sqrt(xx ** 2 + yy ** 2)
        t = torch.atan2(yy, xx)
        basis = torch.stack([zernike_osa(j, r, t) for j in range(c.shape[-1])])     # (J, P)
        return c @ basis                                                             # (C, P)

    gx = (w_at(x + h, y) - w_at(x - h, y)) / (2 * h)
    gy = (w_at(x, y + h) - w_at(x, y - h)) / (2 * h)
    slope = torch.sqrt(gx ** 2 + gy ** 2) / (measured_pupil_diameter_mm / 2)         # µm per mm
    return float(slope.max())


def convolve_psf(radiance: torch.Tensor, psf: torch.Tensor, *, padding: str = "mean",
                 otf: torch.Tensor | None = None) -> torch.Tensor:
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


def sample_thibos_zernike(n: int, pupil_diameter_mm: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Random virtual eyes: ``(n, J)`` OSA coefficients (µm) ~ N(Thibos mean, Thibos covariance).

    ``pupil_diameter_mm`` must be one of the measured pupils (3.0, 4.5, 6.0, 7.5 mm); the coefficients
    are defined over that pupil (pass it as ``measured_pupil_diameter_mm``; any calculation pupil up
    to it may be used). The covariance is factorised by its eigen-decomposition (negative round-off
    eigenvalues clipped to 0). Thibos data: research use only.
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
    z = torch.randn(n, mean.numel(), generator=generator, dtype=torch.float64)
    return mean + z @ factor.T


class WavefrontOptics(nn.Module):
    """Zernike wavefront optics: radiance ``(B, L, H, W)`` -> retinal irradiance ``(B, L, H, W)``.

    Args:
        wavelengths_nm: ``(L,)`` wavelengths of the radiance, nm (the lens table covers 390–830 nm;
            set ``lens_density=0`` to go below 390 nm).
        pixel_size_deg: pixel pitch of the input image, degrees.
        zernike_um: ``(J,)`` or ``(B, J)`` OSA coefficients (µm) over the measured pupil; None is
            ISETBio's standard human ("wvf human": the Thibos 3 mm sample mean).
        measured_pupil_diameter_mm, pupil_diameter_mm, measured_wavelength_nm, lca: as
            :func:`retinatorch.wavefront_psf`.
        defocus_diopters: extra defocus, added to ``c_4`` over the measured pupil.
        lens_density: lens optical density multiplier (1 = ISETBio default).
        focal_length_mm: posterior focal length (17.1883 mm, ISETBio).
        stiles_crawford: apodise with ρ = 0.041 mm⁻² (or a float ρ).
        learnable: names among ``("zernike_um", "defocus_diopters", "lens_density")`` to make
            ``nn.Parameter`` s (the PSF is then rebuilt in every forward, differentiably).
        psf_size_px: PSF support K in pixels (odd); default from the blur estimate.
        psf_sampling: ``"area"`` or ``"point"`` (module docstring).
        padding: ``"mean"`` or ``"zero"``.
        object_distance_m: object distance for the magnification term (None: at infinity).
        image_size: ``(H, W)`` to precompute the OTF for (optional speed-up).
        allow_negative_radiance: accept negative radiance (the natural display's exact linear spectra).

    Shape:
        ``(B, L, H, W)`` photons/(s·sr·m²·nm) -> ``(B, L, H, W)`` photons/(s·m²·nm).

    Example:
        >>> optics = WavefrontOptics(wavelengths_nm=wavelengths_nm(400, 700, 10), pixel_size_deg=1 / 60)
        >>> optics(torch.ones(1, 31, 32, 32)).shape
        torch.Size([1, 31, 32, 32])
    """

    def __init__(self, *, wavelengths_nm, pixel_size_deg: float, zernike_um=None,
                 measured_pupil_diameter_mm: float = DEFAULTS.measured_pupil_diameter_mm,
                 pupil_diameter_mm: float = DEFAULTS.pupil_diameter_mm,
                 measured_wavelength_nm: float = DEFAULTS.measured_wavelength_nm,
                 lca: bool = DEFAULTS.lca, defocus_diopters: float = DEFAULTS.defocus_diopters,
                 lens_density: float = DEFAULTS.lens_density, focal_length_mm: float = DEFAULTS.focal_length_mm,
                 stiles_crawford=DEFAULTS.stiles_crawford, learnable=(), psf_size_px: int | None = None,
                 psf_sampling: str = DEFAULTS.psf_sampling, padding: str = DEFAULTS.padding,
                 psf_radius_factor: float = DEFAULTS.psf_radius_factor,
                 max_fine_samples: int = DEFAULTS.max_fine_samples, object_distance_m: float | None = None,
                 image_size=None, allow_negative_radiance: bool = False):
        super().__init__()
        wl = _checks.as_tensor(wavelengths_nm, "wavelengths_nm", dtype=torch.float64).flatten()
        _checks.check_finite(wl, "wavelengths_nm")
        self.pixel_size_deg = _checks.check_positive_scalar(pixel_size_deg, "pixel_size_deg")
        self.measured_pupil_diameter_mm = _checks.check_positive_scalar(measured_pupil_diameter_mm,
                                                                        "measured_pupil_diameter_mm")
        self.pupil_diameter_mm = _checks.check_positive_scalar(pupil_diameter_mm, "pupil_diameter_mm")
        if self.pupil_diameter_mm > self.measured_pupil_diameter_mm * (1 + 1e-12):
            raise ValueError(f"pupil_diameter_mm ({pupil_diameter_mm}) must not exceed measured_pupil_diameter_mm "
                             f"({measured_pupil_diameter_mm})")
        self.measured_wavelength_nm = _checks.check_positive_scalar(measured_wavelength_nm, "measured_wavelength_nm")
        self.focal_length_mm = _checks.check_positive_scalar(focal_length_mm, "focal_length_mm")
        self.lca = bool(lca)
        self.psf_sampling = _checks.check_choice(psf_sampling, "psf_sampling", ("area", "point"))
        self.padding = _checks.check_choice(padding, "padding", ("mean", "zero"))
        self.allow_negative_radiance = bool(allow_negative_radiance)
        self.stiles_crawford_rho = (STILES_CRAWFORD_RHO_PER_MM2 if stiles_crawford is True else
                                    (float(stiles_crawford) if stiles_crawford else None))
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
                raise ValueError("zernike_um=None is ISETBio's standard human (Thibos 3 mm mean): it needs "
                                 f"measured_pupil_diameter_mm=3.0, got {measured_pupil_diameter_mm}")
            z = zdata.thibos_mean(3.0)
        else:
            z = _checks.as_tensor(zernike_um, "zernike_um", dtype=torch.float64)
        _checks.check_ndim(z, "zernike_um", (1, 2), "(J,) or (B, J)")
        _checks.check_finite(z, "zernike_um")
        self._batched_eye = z.ndim == 2
        n_coeff = max(z.shape[-1], DEFOCUS_J + 1)
        z = nn.functional.pad(z, (0, n_coeff - z.shape[-1]))
        defocus = torch.as_tensor(float(defocus_diopters), dtype=torch.float64)
        lens = torch.as_tensor(float(lens_density), dtype=torch.float64)
        if not math.isfinite(float(defocus)):
            raise ValueError(f"defocus_diopters must be finite, got {defocus_diopters}")
        if float(lens) < 0 or not math.isfinite(float(lens)):
            raise ValueError(f"lens_density must be finite and >= 0, got {lens_density}")
        for name, t in (("zernike_um", z), ("defocus_diopters", defocus), ("lens_density", lens)):
            if name in learnable:
                setattr(self, name, nn.Parameter(t.clone()))
            else:
                self.register_buffer(name, t.clone())
        self.register_buffer("wavelengths_nm", wl)
        if float(lens) > 0 or "lens_density" in learnable:
            unit = lens_unit_density(wl)
        else:
            unit = torch.zeros_like(wl)
        self.register_buffer("lens_unit_density", unit)

        # --- sampling plan (module docstring) ---
        pix_rad = math.radians(self.pixel_size_deg)
        lam_min_mm, lam_max_mm = float(wl.min()) * 1e-6, float(wl.max()) * 1e-6
        p = self.pupil_diameter_mm
        s = max(1, math.ceil(2 * p * pix_rad / lam_min_mm - 1e-9))
        s += (s % 2 == 0)
        coeffs = _coefficients_per_wavelength(z.reshape(-1, n_coeff), n_coeff, wl,
                                              measured_wavelength_nm=self.measured_wavelength_nm,
                                              measured_pupil_diameter_mm=self.measured_pupil_diameter_mm,
                                              lca=self.lca, defocus_diopters=defocus)
        geom_rad = 1e-3 * max_wavefront_slope_mrad(coeffs, measured_pupil_diameter_mm=self.measured_pupil_diameter_mm,
                                                   pupil_diameter_mm=p)
        radius_rad = 1.25 * geom_rad + float(psf_radius_factor) * lam_max_mm / p
        if psf_size_px is None:
            if pix_rad > radius_rad:
                raise ValueError(
                    f"pixels of {self.pixel_size_deg:g} deg are coarser than the whole PSF support "
                    f"({math.degrees(radius_rad):.3g} deg): the optics cannot be represented at this sampling; "
                    "use finer pixels or leave the optics out")
            k = 2 * math.ceil(radius_rad / pix_rad) + 1
            # widen the support (by at most a few pixels) so the fine grid s·K has only small prime factors:
            # the pupil FFT of an N with a large prime factor is 2-3x slower (e.g. N = 261 = 9·29)
            bumped = k
            while not _is_smooth(s * bumped) and bumped < k + 16:
                bumped += 2
            if _is_smooth(s * bumped) and s * bumped <= int(max_fine_samples):
                k = bumped
        else:
            k = int(psf_size_px)
            if k < 1 or k % 2 == 0:
                raise ValueError(f"psf_size_px must be a positive odd integer, got {psf_size_px}")
        n_fine = s * k
        if n_fine > int(max_fine_samples):
            raise ValueError(
                f"this optics needs {n_fine} PSF samples per side ({k} px x oversampling {s}; geometric blur "
                f"{math.degrees(geom_rad) * 60:.1f} arcmin) > max_fine_samples={max_fine_samples}: reduce the pupil, "
                "the defocus or the pixel size, or raise max_fine_samples")
        self.psf_size_px = k
        self.oversampling = s
        self.num_fine_samples = n_fine
        self.fine_spacing_arcmin = pix_rad / s * ARCMIN_PER_RADIAN
        sampling = pupil_sampling(n_coeff, wavelengths_nm=wl, num_samples=n_fine,
                                  sample_spacing_arcmin=self.fine_spacing_arcmin,
                                  measured_pupil_diameter_mm=self.measured_pupil_diameter_mm,
                                  pupil_diameter_mm=p)
        self._num_samples = n_fine
        for name in ("index", "valid", "basis", "r2_mm2", "dx_mm"):
            self.register_buffer(f"pupil_{name}", getattr(sampling, name), persistent=False)
        self.register_buffer("_psf_cache", None, persistent=False)
        self.register_buffer("_otf_cache", None, persistent=False)
        self._otf_size = None
        if not self._psf_depends_on_parameters():
            with torch.no_grad():
                self._psf_cache = self._compute_psf(torch.float64)
            if image_size is not None:
                h, w = (int(v) for v in image_size)
                self._otf_size = (h, w)
                # stored as real (…, 2) so Module.to(float32) casts it instead of dropping the imaginary part
                self._otf_cache = torch.view_as_real(self._otf_for(self._psf_cache, (h, w)))

    # ----- PSF -----
    def _psf_depends_on_parameters(self) -> bool:
        return "zernike_um" in self.learnable or "defocus_diopters" in self.learnable

    def _sampling(self):
        from .wavefront import PupilSampling
        return PupilSampling(self._num_samples, self.pupil_index, self.pupil_valid, self.pupil_basis,
                             self.pupil_r2_mm2, self.pupil_dx_mm, self.wavelengths_nm)

    def _fine_psf(self, dtype) -> torch.Tensor:
        """``(B or 1, L, sK, sK)`` PSFs at the fine spacing, from the current parameters."""
        z = self.zernike_um.to(dtype)
        return psf_from_pupil(z if z.ndim == 2 else z[None], self._sampling(),
                              measured_wavelength_nm=self.measured_wavelength_nm,
                              measured_pupil_diameter_mm=self.measured_pupil_diameter_mm, lca=self.lca,
                              defocus_diopters=self.defocus_diopters.to(dtype),
                              stiles_crawford_rho_per_mm2=self.stiles_crawford_rho)

    #: fine-grid complex samples per block of wavelengths (bounds the memory of a PSF computation: a 301-λ,
    #: 1215² plan would otherwise hold several 7 GB arrays at once)
    _FINE_BLOCK_ELEMENTS = 1 << 25

    def _blocked_pixel_psf(self, z: torch.Tensor, defocus, aperture=None) -> torch.Tensor:
        """Pixel-grid PSFs ``(B, L, K, K)`` for ``(B, J)`` coefficients, computed a block of wavelengths at a
        time (each block's fine PSFs are integrated to pixels before the next is made)."""
        full = self._sampling()
        L = full.wavelengths_nm.numel()
        step = max(1, self._FINE_BLOCK_ELEMENTS // max(1, z.shape[0] * self._num_samples ** 2))
        blocks = []
        for start in range(0, L, step):
            sl = slice(start, min(L, start + step))
            sampling = full if (start == 0 and sl.stop == L) else type(full)(
                full.num_samples, full.index[sl], full.valid[sl], full.basis[sl], full.r2_mm2[sl], full.dx_mm[sl],
                full.wavelengths_nm[sl])
            fine = psf_from_pupil(z, sampling, measured_wavelength_nm=self.measured_wavelength_nm,
                                  measured_pupil_diameter_mm=self.measured_pupil_diameter_mm, lca=self.lca,
                                  defocus_diopters=defocus, stiles_crawford_rho_per_mm2=self.stiles_crawford_rho,
                                  aperture_diameter_mm=aperture, normalize=False)
            blocks.append(self._pixel_psf(fine))
        return blocks[0] if len(blocks) == 1 else torch.cat(blocks, dim=1)

    def psf_for(self, zernike_um: torch.Tensor, *, defocus_diopters=None, pupil_diameter_mm=None,
                dtype=torch.float64) -> torch.Tensor:
        """Pixel-grid PSFs ``(B, L, K, K)`` for other eyes ``(B, J)`` on this layer's sampling plan (pupil,
        wavelengths, pixel size, support): the batched path of random-eye augmentation.

        ``defocus_diopters`` (scalar or ``(B,)``) replaces the layer's own extra defocus.
        ``pupil_diameter_mm`` (scalar or ``(B,)``, each <= this layer's ``pupil_diameter_mm``) stops each eye
        down to its own calculation pupil on the same grid (the coefficients stay defined over
        ``measured_pupil_diameter_mm``); the support must then have been sized for the smallest pupil's
        diffraction (``psf_size_px``). Eyes whose blur exceeds the support the layer was built for raise the
        pupil-sampling error.
        """
        z = _checks.check_finite(_checks.as_tensor(zernike_um, "zernike_um", dtype=dtype), "zernike_um")
        _checks.check_ndim(z, "zernike_um", 2, "(B, J)")
        n_coeff = self.pupil_basis.shape[1]
        if z.shape[1] > n_coeff:
            raise ValueError(f"zernike_um has {z.shape[1]} coefficients; this layer's pupil basis holds {n_coeff}")
        z = nn.functional.pad(z, (0, n_coeff - z.shape[1]))
        d = self.defocus_diopters.to(dtype) if defocus_diopters is None else torch.as_tensor(defocus_diopters,
                                                                                             dtype=dtype)
        aperture = None
        if pupil_diameter_mm is not None:
            aperture = torch.as_tensor(pupil_diameter_mm, dtype=torch.float64).reshape(-1)
            if bool((aperture > self.pupil_diameter_mm * (1 + 1e-12)).any()):
                raise ValueError(f"pupil_diameter_mm must be <= this layer's pupil ({self.pupil_diameter_mm:g} mm), "
                                 f"got max {float(aperture.max()):g}")
        return self._blocked_pixel_psf(z, d, aperture)

    def _compute_psf(self, dtype) -> torch.Tensor:
        z = self.zernike_um.to(dtype)
        psf = self._blocked_pixel_psf(z if z.ndim == 2 else z[None], self.defocus_diopters.to(dtype))
        return psf if self._batched_eye else psf[0]

    def _pixel_psf(self, fine: torch.Tensor) -> torch.Tensor:
        """Fine ``(B, L, sK, sK)`` PSFs (any normalisation) -> pixel-grid ``(B, L, K, K)`` summing to 1 (area
        or point sampling)."""
        k, s = self.psf_size_px, self.oversampling
        if self.psf_sampling == "area":
            psf = fine.reshape(*fine.shape[:-2], k, s, k, s).sum(dim=(-3, -1))
            psf = psf / psf.sum(dim=(-2, -1), keepdim=True)
        else:
            spec = torch.fft.fftshift(torch.fft.fft2(torch.fft.ifftshift(fine, dim=(-2, -1))), dim=(-2, -1))
            c = self.num_fine_samples // 2
            block = spec[..., c - k // 2:c + k // 2 + 1, c - k // 2:c + k // 2 + 1]
            psf = torch.fft.fftshift(torch.fft.ifft2(torch.fft.ifftshift(block, dim=(-2, -1))), dim=(-2, -1)).real
            psf = psf / psf.sum(dim=(-2, -1), keepdim=True)
        return psf

    def psf(self, dtype=torch.float64) -> torch.Tensor:
        """The pixel-grid PSFs forward uses: ``(L, K, K)`` (or ``(B, L, K, K)``), each summing to 1."""
        if self._psf_cache is not None and not self._psf_depends_on_parameters():
            return self._psf_cache.to(dtype)
        return self._compute_psf(dtype)

    def psf_fine(self, dtype=torch.float64) -> torch.Tensor:
        """The PSFs at the fine spacing ``fine_spacing_arcmin`` before pixel integration, ``(L, sK, sK)``."""
        fine = self._fine_psf(dtype)
        return fine if self._batched_eye else fine[0]

    def _otf_for(self, psf: torch.Tensor, image_size) -> torch.Tensor:
        h, w = image_size
        k = psf.shape[-1]
        half = k // 2
        hp, wp = _padded_size(h, k), _padded_size(w, k)
        kern = nn.functional.pad(psf, (0, wp - k, 0, hp - k))
        return torch.fft.rfft2(torch.roll(kern, shifts=(-half, -half), dims=(-2, -1)))

    def otf(self, image_size=None, dtype=torch.float64) -> torch.Tensor:
        """OTF of :meth:`psf`. Without ``image_size``: ``fft2`` on the K×K grid, DC at the centre (``(L, K, K)``
        complex; frequencies ``(k - K//2) / (K · pixel_size_deg)`` cycles/deg). With ``image_size``: the
        ``rfft2`` OTF on the padded grid forward multiplies by."""
        psf = self.psf(dtype)
        if image_size is None:
            return torch.fft.fftshift(torch.fft.fft2(torch.fft.ifftshift(psf, dim=(-2, -1))), dim=(-2, -1))
        return self._otf_for(psf, tuple(int(v) for v in image_size))

    # ----- forward -----
    def irradiance_factor(self, pupil_diameter_mm=None):
        """π / (1 + 4 N² (1 + |m|)²) with N = focal length / pupil diameter (sr): a float for this layer's
        pupil, or a float64 tensor for a tensor of pupils ``pupil_diameter_mm``."""
        if pupil_diameter_mm is None:
            n = self.focal_length_mm / self.pupil_diameter_mm
            return math.pi / (1 + 4 * n ** 2 * (1 + abs(self.magnification)) ** 2)
        n = self.focal_length_mm / torch.as_tensor(pupil_diameter_mm, dtype=torch.float64)
        return math.pi / (1 + 4 * n ** 2 * (1 + abs(self.magnification)) ** 2)

    def lens_transmittance(self) -> torch.Tensor:
        return 10.0 ** (-self.lens_density * self.lens_unit_density)

    def _check_input(self, radiance):
        _checks.check_tensor(radiance, "radiance")
        _checks.check_ndim(radiance, "radiance", 4, f"(B, {self.wavelengths_nm.numel()}, H, W)")
        if radiance.shape[1] != self.wavelengths_nm.numel():
            raise ValueError(f"radiance must have {self.wavelengths_nm.numel()} wavelength bands, got shape "
                             f"{tuple(radiance.shape)}")
        _checks.check_finite(radiance, "radiance")
        if not self.allow_negative_radiance:
            _checks.check_nonnegative(radiance.detach(), "radiance")
        if self._batched_eye and radiance.shape[0] != self.zernike_um.shape[0]:
            raise ValueError(f"radiance batch ({radiance.shape[0]}) must match the {self.zernike_um.shape[0]} "
                             "eyes in zernike_um")

    def forward(self, radiance: torch.Tensor) -> torch.Tensor:
        self._check_input(radiance)
        dtype = radiance.dtype
        h, w = radiance.shape[-2:]
        otf = None
        if self._otf_cache is not None and self._otf_size == (h, w) and not self._psf_depends_on_parameters():
            otf = torch.view_as_complex(self._otf_cache.to(dtype).contiguous())
            psf = self._psf_cache
        else:
            psf = self.psf(dtype)
        blurred = convolve_psf(radiance, psf.to(dtype), padding=self.padding, otf=otf)
        scale = (self.irradiance_factor() * self.lens_transmittance()).to(dtype)
        return blurred * scale.reshape(1, -1, 1, 1)

    # ----- constructors -----
    @classmethod
    def diffraction_limited(cls, *, wavelengths_nm, pixel_size_deg: float, pupil_diameter_mm: float = 3.0,
                            lca: bool = False, **kwargs) -> "WavefrontOptics":
        """Aberration-free optics (no LCA by default), calculation pupil = measured pupil."""
        kwargs.setdefault("measured_pupil_diameter_mm", pupil_diameter_mm)
        return cls(wavelengths_nm=wavelengths_nm, pixel_size_deg=pixel_size_deg, zernike_um=torch.zeros(15),
                   pupil_diameter_mm=pupil_diameter_mm, lca=lca, **kwargs)

    @classmethod
    def from_thibos(cls, pupil_diameter_mm: float, subject=None, *, wavelengths_nm, pixel_size_deg: float,
                    eye: str = "right", **kwargs) -> "WavefrontOptics":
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
                raise ValueError(f"subject must be in 0..{subjects.shape[0] - 1} for the {meas} mm Thibos data, "
                                 f"got {subject}")
            z = subjects[i]
        return cls(wavelengths_nm=wavelengths_nm, pixel_size_deg=pixel_size_deg, zernike_um=z,
                   measured_pupil_diameter_mm=meas, pupil_diameter_mm=p, **kwargs)

    @staticmethod
    def jaeken_artal_zernike(subject: int, eye: str, eccentricity_deg: float, *,
                             subtract_central_refraction: bool = True) -> torch.Tensor:
        """Jaeken & Artal (2012) coefficients ``(15,)`` at a horizontal eccentricity (linear interpolation in
        1° steps); piston and tilt zeroed (they only shift the PSF); with ``subtract_central_refraction``
        the subject's foveal defocus is removed (ISETBio's ``subtractCentralRefraction``)."""
        data = zdata.jaeken_artal()
        zc, ecc = data["zcoeffs_um"], data["horizontal_ecc_deg"]
        s = int(subject)
        if not 0 <= s < zc.shape[0]:
            raise ValueError(f"subject must be in 0..{zc.shape[0] - 1}, got {subject}")
        e_idx = _checks.check_choice(eye, "eye", zdata.EYES) and zdata.EYES.index(eye)
        e = float(eccentricity_deg)
        if not float(ecc[0]) <= e <= float(ecc[-1]):
            raise ValueError(f"eccentricity_deg must lie in [{float(ecc[0]):g}, {float(ecc[-1]):g}], got {e}")
        i0 = min(int(math.floor(e - float(ecc[0]))), ecc.numel() - 2)
        t = e - float(ecc[i0])
        z = zc[s, e_idx, i0] * (1 - t) + zc[s, e_idx, i0 + 1] * t
        if bool(torch.isnan(z).any()):
            raise ValueError(f"Jaeken & Artal subject {s} ({eye} eye) has no measurement at {e:g} deg")
        z = z.clone()
        z[:3] = 0.0
        if subtract_central_refraction:
            centre = zc[s, e_idx, int(round(-float(ecc[0])))]
            if bool(torch.isnan(centre[DEFOCUS_J])):
                raise ValueError(f"Jaeken & Artal subject {s} ({eye} eye) has no foveal measurement")
            z[DEFOCUS_J] -= centre[DEFOCUS_J]
        return z

    @classmethod
    def from_jaeken_artal(cls, subject: int, eye: str, eccentricity_deg: float, *, wavelengths_nm,
                          pixel_size_deg: float, pupil_diameter_mm: float = 4.0,
                          subtract_central_refraction: bool = True, **kwargs) -> "WavefrontOptics":
        """Jaeken & Artal (2012) eye at a horizontal eccentricity (4 mm measurement pupil, in focus at 550 nm)."""
        z = cls.jaeken_artal_zernike(subject, eye, eccentricity_deg,
                                     subtract_central_refraction=subtract_central_refraction)
        return cls(wavelengths_nm=wavelengths_nm, pixel_size_deg=pixel_size_deg, zernike_um=z,
                   measured_pupil_diameter_mm=zdata.JAEKEN_ARTAL_PUPIL_MM, pupil_diameter_mm=pupil_diameter_mm,
                   **kwargs)

    @staticmethod
    def polans_zernike(subject: int, eccentricity_deg, *, subtract_central_refraction: bool = True) -> torch.Tensor:
        """Polans et al. (2015) coefficients ``(21,)`` at ``(horizontal, vertical)`` eccentricity (bilinear on
        the 1°×5° grid)."""
        data = zdata.polans()
        zc = data["zcoeffs_um"]
        s = int(subject)
        if not 0 <= s < zc.shape[0]:
            raise ValueError(f"subject must be in 0..{zc.shape[0] - 1}, got {subject}")
        ecc = torch.as_tensor(eccentricity_deg, dtype=torch.float64).flatten()
        if ecc.numel() == 1:
            ecc = torch.cat([ecc, torch.zeros(1, dtype=torch.float64)])
        if ecc.numel() != 2:
            raise ValueError(f"eccentricity_deg must be (horizontal, vertical) degrees, got {eccentricity_deg}")
        hx, vy = float(ecc[0]), float(ecc[1])
        hs = torch.unique(data["horizontal_ecc_deg"][s])
        vs = torch.unique(data["vertical_ecc_deg"][s])
        if not (float(hs[0]) <= hx <= float(hs[-1]) and float(vs[0]) <= vy <= float(vs[-1])):
            raise ValueError(f"eccentricity_deg must lie in horizontal [{float(hs[0]):g}, {float(hs[-1]):g}] and "
                             f"vertical [{float(vs[0]):g}, {float(vs[-1]):g}] deg, got {(hx, vy)}")

        def at(hh, vv):
            m = (data["horizontal_ecc_deg"][s] == hh) & (data["vertical_ecc_deg"][s] == vv)
            return zc[s][m][0]

        def bracket(grid, x):
            i = int(torch.searchsorted(grid, torch.tensor(x, dtype=torch.float64), right=True)) - 1
            i = min(max(i, 0), grid.numel() - 2)
            a, b = float(grid[i]), float(grid[i + 1])
            return a, b, (x - a) / (b - a)

        h0, h1, th = bracket(hs, hx)
        v0, v1, tv = bracket(vs, vy)
        z = ((1 - th) * (1 - tv) * at(h0, v0) + th * (1 - tv) * at(h1, v0)
             + (1 - th) * tv * at(h0, v1) + th * tv * at(h1, v1))
        if subtract_central_refraction:
            z = z.clone()
            z[DEFOCUS_J] -= at(0.0, 0.0)[DEFOCUS_J]
        return z

    @classmethod
    def from_polans(cls, subject: int, eccentricity_deg, *, wavelengths_nm, pixel_size_deg: float,
                    pupil_diameter_mm: float = 4.0, subtract_central_refraction: bool = True,
                    **kwargs) -> "WavefrontOptics":
        """Polans et al. (2015) right eye at ``(horizontal, vertical)`` eccentricity (4 mm measurement pupil)."""
        z = cls.polans_zernike(subject, eccentricity_deg, subtract_central_refraction=subtract_central_refraction)
        return cls(wavelengths_nm=wavelengths_nm, pixel_size_deg=pixel_size_deg, zernike_um=z,
                   measured_pupil_diameter_mm=zdata.POLANS_PUPIL_MM, pupil_diameter_mm=pupil_diameter_mm, **kwargs)

    def extra_repr(self) -> str:
        return (f"L={self.wavelengths_nm.numel()}, pixel={self.pixel_size_deg * 60:.3g} arcmin, "
                f"pupil={self.pupil_diameter_mm} mm (measured {self.measured_pupil_diameter_mm}), "
                f"psf={self.psf_size_px} px x{self.oversampling}, learnable={self.learnable}")
