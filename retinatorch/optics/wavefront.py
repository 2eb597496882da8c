r"""Wavefront optics: pupil function and point-spread functions from Zernike coefficients (ISETBio ``wvf``).

Governing equations (ISETBio ``wvfComputePupilFunction`` / ``wvfComputePSF``):

.. math::

    W(x, y) = \sum_j c_j\, Z_j(\rho, \theta), \quad \rho = \frac{\sqrt{x^2+y^2}}{p_\text{meas}/2}

    c_4 \mathrel{+}= \texttt{defocus\_diopters\_to\_um}(-\mathrm{LCA}(\lambda) + D_\text{extra},\ p_\text{meas})

    P_\lambda(x, y) = A(x, y)\, \exp\!\big(-i 2\pi W(x, y)/\lambda\big)\ \text{for}\ \sqrt{x^2+y^2} \le p/2,
    \ 0 \text{ outside}

    \mathrm{PSF}_\lambda = \mathrm{fftshift}\,|\mathrm{FFT}_2(P_\lambda)|^2 \big/ \textstyle\sum |\cdot|^2

Coefficients are in µm over the *measured* pupil ``p_meas``; the aperture is cut at the calculation
pupil ``p <= p_meas``. The stiles–Crawford apodisation is :math:`A = 10^{-\rho_{sc} r^2}` (``r`` in mm).

Sampling: the PSF has ``N`` samples spaced ``Δθ`` (``sample_spacing_arcmin``) at *every*
wavelength; the pupil plane is then ``λ/Δθ`` wide (ISETBio scales its pupil plane with λ the same
way), sampled at ``dx = λ/(N Δθ)``. Two conditions keep the PSF free of aliasing, and are checked:

1. ``p <= λ/(2Δθ)``: the pupil fills at most half the plane, so the PSF's spectrum (the pupil's
   autocorrelation, support ``2p``) does not wrap: ``Δθ <= λ_min/(2p)``.
2. the wavefront changes by less than ``λ/2`` between neighbouring pupil samples; equivalently the
   geometric blur (the largest wavefront slope) fits inside the PSF's field ``N Δθ / 2``. Large
   defocus therefore needs large ``N``.

Orientation (ISETBio's): the pupil grid's row 0 is at +y (y points up), columns run along +x; the
PSF array is indexed like an image (row 0 = top of the visual field, column 0 = left), centred at
index ``N // 2``.

References:
    Goodman (2005) Introduction to Fourier Optics, 3rd ed., ch. 6.
    Thibos, Ye, Zhang & Bradley (1992) The chromatic eye. Appl. Opt. 31, 3594,
    doi:10.1364/AO.31.003594 (LCA).
    Berendschot, van de Kraats & van Norren (2001) J. Opt. Soc. Am. A 18, 1535 (Stiles–Crawford, ρ = 0.041 mm⁻²).
    Watson (2015) Computing human optical point spread functions. J. Vis. 15(2):26, doi:10.1167/15.2.26.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .. import _checks
from ..units import defocus_diopters_to_um
from .zernike import zernike_osa

__all__ = [
    "lca_diopters",
    "wavefront_psf",
    "ARCMIN_PER_RADIAN",
    "STILES_CRAWFORD_RHO_PER_MM2",
    "pupil_sampling",
    "psf_from_pupil",
    "PupilWindow",
    "pupil_window",
    "window_intensity",
    "check_window_phase",
    "area_integration_matrix",
]

ARCMIN_PER_RADIAN = 180.0 * 60.0 / math.pi
#: Stiles–Crawford apodisation coefficient at 550 nm, mm⁻² (Berendschot et al. 2001; ISETBio default).
STILES_CRAWFORD_RHO_PER_MM2 = 0.041
DEFOCUS_J = 4


def lca_diopters(wavelengths_nm, reference_nm: float = 550.0) -> torch.Tensor:
    r"""Longitudinal chromatic aberration relative to ``reference_nm`` (ISETBio ``wvfLCAFromWavelengthDifference``).

    .. math:: \mathrm{LCA}(\lambda) = f(\lambda) - f(\lambda_\text{ref}), \quad
              f(\lambda) = 1.8859 - \frac{0.63346}{0.001\,\lambda - 0.2141}

    (Thibos et al. 1992 chromatic eye; λ in nm). About −1.52 D at 400 nm for a 550 nm reference.
    """
    wl = _checks.check_finite(_checks.as_tensor(wavelengths_nm, "wavelengths_nm"), "wavelengths_nm")
    if not wl.is_floating_point():
        wl = wl.to(torch.float64)
    if bool((wl <= 214.1).any()) or reference_nm <= 214.1:
        raise ValueError("wavelengths_nm and reference_nm must be > 214.1 nm (pole of the LCA formula)")
    f = lambda w: 1.8859 - 0.63346 / (0.001 * w - 0.2141)  # noqa: E731
    return f(wl) - f(float(reference_nm))


@dataclass(frozen=True, eq=False)
class PupilSampling:
    """In-aperture pupil samples of every wavelength, padded to a common length ``M``.

    Attributes:
        num_samples: N (PSF and pupil grid size).
        index: ``(L, M)`` flat indices into the N×N grid (padding points to ``N*N``, a dummy slot).
        valid: ``(L, M)`` bool mask.
        basis: ``(L, J, M)`` float64 Zernike values (0 on padding).
        r2_mm2: ``(L, M)`` squared pupil radius, mm².
        dx_mm: ``(L,)`` pupil sample spacing, mm.
        wavelengths_nm: ``(L,)``.
    """

    num_samples: int
    index: torch.Tensor
    valid: torch.Tensor
    basis: torch.Tensor
    r2_mm2: torch.Tensor
    dx_mm: torch.Tensor
    wavelengths_nm: torch.Tensor


def _pupil_grid_arguments(
    num_samples, wavelengths_nm, sample_spacing_arcmin, measured_pupil_diameter_mm, pupil_diameter_mm
) -> tuple:
    """The checked arguments of :func:`pupil_sampling` and :func:`pupil_window`: ``(N, wavelengths (L,) float64,
    Δθ in radians, measured pupil mm, calculation pupil mm)``."""
    n = int(num_samples)
    if n < 8:
        raise ValueError(f"num_samples must be >= 8, got {num_samples}")
    wl = _checks.as_tensor(wavelengths_nm, "wavelengths_nm", dtype=torch.float64).flatten()
    _checks.check_finite(wl, "wavelengths_nm")
    if wl.numel() == 0 or bool((wl <= 0).any()):
        raise ValueError(f"wavelengths_nm must be > 0 (at least one), got {wl.tolist()}")
    dth = _checks.check_positive_scalar(sample_spacing_arcmin, "sample_spacing_arcmin") / ARCMIN_PER_RADIAN
    p_meas = _checks.check_positive_scalar(measured_pupil_diameter_mm, "measured_pupil_diameter_mm")
    p = _checks.check_positive_scalar(pupil_diameter_mm, "pupil_diameter_mm")
    if p > p_meas * (1 + 1e-12):
        raise ValueError(
            f"pupil_diameter_mm ({p}) must not exceed measured_pupil_diameter_mm ({p_meas}): "
            "Zernike coefficients do not extrapolate beyond the measured pupil"
        )
    return n, wl, dth, p_meas, p


def _aperture_diameters(aperture_diameter_mm, batch: int, device) -> torch.Tensor:
    """``aperture_diameter_mm`` of :func:`psf_from_pupil` / :func:`window_intensity` checked: ``(1 or B,)``
    float64 on ``device``, finite and > 0."""
    d = torch.as_tensor(aperture_diameter_mm, dtype=torch.float64).to(device).reshape(-1)
    if d.numel() not in (1, batch):
        raise ValueError(f"aperture_diameter_mm must be a scalar or ({batch},), got shape {tuple(d.shape)}")
    if not bool(torch.isfinite(d).all()) or bool((d <= 0).any()):
        raise ValueError(f"aperture_diameter_mm must be finite and > 0, got {d.tolist()}")
    return d


def pupil_sampling(
    n_coefficients: int,
    *,
    wavelengths_nm,
    num_samples: int,
    sample_spacing_arcmin: float,
    measured_pupil_diameter_mm: float,
    pupil_diameter_mm: float,
    check_nyquist: bool = True,
) -> PupilSampling:
    """Pupil grid and Zernike basis for :func:`psf_from_pupil` (see the module docstring)."""
    n, wl, dth, p_meas, p = _pupil_grid_arguments(
        num_samples, wavelengths_nm, sample_spacing_arcmin, measured_pupil_diameter_mm, pupil_diameter_mm
    )
    if check_nyquist:
        max_spacing = float(wl.min()) * 1e-6 / (2 * p) * ARCMIN_PER_RADIAN
        if sample_spacing_arcmin > max_spacing * (1 + 1e-9):
            raise ValueError(
                f"sample_spacing_arcmin={sample_spacing_arcmin:g} under-samples the PSF of a {p:g} mm pupil at "
                f"{float(wl.min()):g} nm: it must be <= λ/(2p) = {max_spacing:.4g} arcmin (else the OTF wraps)"
            )
    pos_index = torch.arange(n, dtype=torch.float64) - n // 2
    # two passes: the pupil's samples per wavelength first, then the basis written once into its final tensor
    # (for a 7.5 mm pupil the basis is several GB, so a per-wavelength copy would double the peak memory)
    points = []
    for lam in wl.tolist():
        dx = lam * 1e-6 / dth / n  # mm per pupil sample
        x = (pos_index * dx)[None, :].expand(n, n)
        y = (-pos_index * dx)[:, None].expand(n, n)  # row 0 = +y
        rho = torch.sqrt(x**2 + y**2) / (p_meas / 2)
        idx = torch.nonzero((rho <= p / p_meas).flatten()).flatten()
        th = torch.atan2(y.flatten()[idx], x.flatten()[idx])
        points.append((idx, rho.flatten()[idx], th, dx))
    counts = [t[0].numel() for t in points]
    if min(counts) < 4:
        raise ValueError(
            f"the pupil covers only {min(counts)} samples of the {n}x{n} grid: increase num_samples "
            "or sample_spacing_arcmin"
        )
    m = max(counts)
    L = wl.numel()
    index = torch.full((L, m), n * n, dtype=torch.long)
    valid = torch.zeros(L, m, dtype=torch.bool)
    basis = torch.empty(L, n_coefficients, m, dtype=torch.float64)
    r2 = torch.zeros(L, m, dtype=torch.float64)
    for i, (idx, r, th, _) in enumerate(points):
        k = idx.numel()
        index[i, :k] = idx
        valid[i, :k] = True
        for j in range(n_coefficients):
            basis[i, j, :k] = zernike_osa(j, r, th)
        basis[i, :, k:] = 0.0
        r2[i, :k] = (r * p_meas / 2) ** 2
    dx = torch.tensor([t[3] for t in points], dtype=torch.float64)
    return PupilSampling(n, index, valid, basis, r2, dx, wl)


def _coefficients_per_wavelength(
    zernike_um: torch.Tensor,
    n_coeff: int,
    wl: torch.Tensor,
    *,
    measured_wavelength_nm: float,
    measured_pupil_diameter_mm: float,
    lca: bool,
    defocus_diopters,
) -> torch.Tensor:
    """``(B, J)`` coefficients -> ``(B, L, J)`` with LCA and extra defocus added to ``c_4``."""
    b = zernike_um.shape[0]
    c = zernike_um[:, None, :].expand(b, wl.numel(), zernike_um.shape[1])
    if c.shape[-1] < n_coeff:
        c = torch.nn.functional.pad(c, (0, n_coeff - c.shape[-1]))
    diopters = torch.zeros(wl.numel(), dtype=zernike_um.dtype, device=zernike_um.device)
    if lca:
        diopters = diopters - lca_diopters(wl, measured_wavelength_nm).to(zernike_um.dtype).to(zernike_um.device)
    d_extra = torch.as_tensor(defocus_diopters, dtype=zernike_um.dtype, device=zernike_um.device)
    d_total = diopters[None, :] + (d_extra.reshape(-1, 1) if d_extra.ndim else d_extra)  # (B or 1, L)
    c4 = defocus_diopters_to_um(d_total, torch.tensor(measured_pupil_diameter_mm, dtype=zernike_um.dtype))
    add = torch.zeros(1, 1, n_coeff, dtype=zernike_um.dtype, device=zernike_um.device)
    add = add + torch.nn.functional.one_hot(torch.tensor(DEFOCUS_J), n_coeff).to(zernike_um) * c4[..., None]
    return c + add


def check_phase_sampling(wavefront_um: torch.Tensor, sampling: PupilSampling) -> None:
    """Raise if the wavefront changes by >= λ/2 between neighbouring pupil samples (condition 2).

    Works on the compact in-pupil samples: horizontal neighbours are consecutive flat indices, vertical
    ones are ``N`` apart (found by a sorted search), so no N×N grid is built.
    """
    n = sampling.num_samples
    with torch.no_grad():
        w = wavefront_um.detach()
        idx = sampling.index.to(w.device)  # (L, M), ascending, padding = N*N
        valid = sampling.valid.to(w.device)
        m = idx.shape[-1]
        h_ok = ((idx[:, 1:] - idx[:, :-1]) == 1) & valid[:, 1:] & valid[:, :-1]
        dh = ((w[..., 1:] - w[..., :-1]).abs() * h_ok).amax(-1) if m > 1 else w.new_zeros(w.shape[:-1])
        below = idx + n
        pos = torch.searchsorted(idx, below).clamp(max=m - 1)
        v_ok = (torch.gather(idx, 1, pos) == below) & valid & torch.gather(valid, 1, pos)
        dv = ((w - torch.gather(w, -1, pos.expand(w.shape))).abs() * v_ok).amax(-1)
    _check_waves_per_sample(torch.maximum(dh, dv), sampling.wavelengths_nm, n)


def _check_waves_per_sample(step_um: torch.Tensor, wavelengths_nm: torch.Tensor, num_samples: int) -> None:
    """Raise if the largest wavefront step ``(B, L)`` µm between neighbouring pupil samples is >= λ/2
    (condition 2; the step of :func:`check_phase_sampling` or :func:`check_window_phase`)."""
    waves = step_um.to(torch.float64) / (wavelengths_nm.to(step_um.device, torch.float64) * 1e-3)
    worst = float(waves.max())
    if worst >= 0.5:
        lam = float(wavelengths_nm[int(waves.amax(0).argmax())])
        raise ValueError(
            f"the pupil is under-sampled: the wavefront changes by {worst:.2f} waves between neighbouring pupil "
            f"samples at {lam:g} nm (must be < 0.5): the PSF (geometric blur) does not fit in its "
            f"{num_samples}-sample field; increase num_samples"
        )


def psf_from_pupil(
    zernike_um: torch.Tensor,
    sampling: PupilSampling,
    *,
    measured_wavelength_nm: float = 550.0,
    measured_pupil_diameter_mm: float,
    lca: bool = True,
    defocus_diopters=0.0,
    stiles_crawford_rho_per_mm2: float | None = None,
    check_sampling: bool = True,
    aperture_diameter_mm=None,
    normalize: bool = True,
) -> torch.Tensor:
    """PSFs ``(B, L, N, N)`` (each summing to 1) for coefficients ``(B, J)`` on a prepared :class:`PupilSampling`.

    ``aperture_diameter_mm`` (``(B,)``, each <= the sampling's calculation pupil) stops each eye down to its
    own pupil inside the prepared grid: the pupil function is cut to ``r <= d_b / 2``, which equals a
    sampling prepared for ``d_b`` on the same grid (the aliasing conditions hold a fortiori).
    ``normalize=False`` leaves the sum to the caller (who normalises after pixel integration).

    The centring (``fftshift``) is done by a linear phase on the pupil samples before the FFT: a shift of
    ``c = N//2`` output samples is the factor ``exp(2πi c (row + col) / N)`` on the input, reduced modulo
    2π in float64 so it costs no precision in float32.
    """
    n = sampling.num_samples
    dtype = zernike_um.dtype
    dev = zernike_um.device
    wl = sampling.wavelengths_nm
    J = sampling.basis.shape[1]
    if zernike_um.shape[-1] > J:
        raise ValueError(f"zernike_um has {zernike_um.shape[-1]} coefficients but the pupil basis holds {J}")
    c = _coefficients_per_wavelength(
        zernike_um,
        J,
        wl,
        measured_wavelength_nm=measured_wavelength_nm,
        measured_pupil_diameter_mm=measured_pupil_diameter_mm,
        lca=lca,
        defocus_diopters=defocus_diopters,
    )
    w = torch.einsum("blj,ljm->blm", c, sampling.basis.to(dtype=dtype, device=dev))  # µm
    if check_sampling:
        check_phase_sampling(w, sampling)
    phase = (-2 * math.pi) * w / (wl.to(dtype=dtype, device=dev)[None, :, None] * 1e-3)
    amp = torch.ones_like(phase)
    if stiles_crawford_rho_per_mm2:
        amp = amp * 10.0 ** (-float(stiles_crawford_rho_per_mm2) * sampling.r2_mm2.to(dtype=dtype, device=dev))
    if aperture_diameter_mm is not None:
        d = _aperture_diameters(aperture_diameter_mm, zernike_um.shape[0], dev)
        inside = sampling.r2_mm2.to(dev)[None] <= (d / 2).reshape(-1, 1, 1) ** 2 * (1 + 1e-12)  # (B, L, M)
        if bool((inside & sampling.valid.to(dev)[None]).sum(-1).min() < 4):
            raise ValueError(f"aperture_diameter_mm={d.min().item():g} covers fewer than 4 pupil samples")
        amp = amp * inside.to(dtype)
    # the pupil function on the N×N grid; padding entries land in the dummy slot N*N, which is dropped
    idx = sampling.index.to(dev)
    ramp = torch.remainder((2 * math.pi * (n // 2) / n) * (idx // n + idx % n).to(torch.float64), 2 * math.pi)
    pupil = torch.polar(amp, phase + ramp.to(dtype))
    b, L, m = pupil.shape
    grid = torch.zeros(b, L, n * n + 1, dtype=pupil.dtype, device=dev)
    grid = grid.scatter(2, idx[None].expand(b, L, m), pupil)[..., : n * n].reshape(b, L, n, n)
    field = torch.view_as_real(torch.fft.fft2(grid))
    psf = (field * field).sum(-1)
    if not normalize:
        return psf
    return psf / psf.sum(dim=(-2, -1), keepdim=True)


def wavefront_psf(
    zernike_um,
    *,
    wavelengths_nm,
    measured_pupil_diameter_mm: float,
    pupil_diameter_mm: float,
    measured_wavelength_nm: float = 550.0,
    num_samples: int,
    sample_spacing_arcmin: float,
    lca: bool = True,
    stiles_crawford=None,
    defocus_diopters=0.0,
    check_sampling: bool = True,
) -> torch.Tensor:
    """Point-spread functions from OSA Zernike coefficients (module docstring; ISETBio ``wvfCompute``).

    Args:
        zernike_um: ``(J,)`` or ``(B, J)`` OSA coefficients in µm (j from 0) over the measured pupil.
        wavelengths_nm: ``(L,)`` wavelengths, nm.
        measured_pupil_diameter_mm: pupil over which the coefficients are defined.
        pupil_diameter_mm: calculation pupil (<= measured).
        measured_wavelength_nm: wavelength the wavefront was measured at (in focus without LCA).
        num_samples: N, PSF samples per side.
        sample_spacing_arcmin: Δθ, the same at every wavelength.
        lca: add longitudinal chromatic aberration to defocus.
        stiles_crawford: None/False (off), True (ρ = 0.041 mm⁻²) or a ρ in mm⁻².
        defocus_diopters: extra defocus (scalar or ``(B,)``), added to ``c_4`` over the measured pupil.
        check_sampling: raise when either aliasing condition fails (False reproduces ISETBio, which
            does not check).

    Returns:
        ``(L, N, N)`` for ``(J,)`` input or ``(B, L, N, N)`` for ``(B, J)``; each PSF sums to 1.
        dtype follows ``zernike_um`` (float64 for non-float input).

    Example:
        >>> psf = wavefront_psf(torch.zeros(15), wavelengths_nm=[550.0], measured_pupil_diameter_mm=3,
        ...                     pupil_diameter_mm=3, num_samples=128, sample_spacing_arcmin=0.1)
        >>> psf.shape
        torch.Size([1, 128, 128])
    """
    z = _checks.as_tensor(zernike_um, "zernike_um")
    if not z.is_floating_point():
        z = z.to(torch.float64)
    _checks.check_finite(z, "zernike_um")
    _checks.check_ndim(z, "zernike_um", (1, 2), "(J,) or (B, J)")
    single = z.ndim == 1
    zb = z[None] if single else z
    if zb.shape[-1] < 1:
        raise ValueError("zernike_um must hold at least one coefficient")
    rho_sc = (
        STILES_CRAWFORD_RHO_PER_MM2
        if stiles_crawford is True
        else (float(stiles_crawford) if stiles_crawford else None)
    )
    sampling = pupil_sampling(
        max(zb.shape[-1], DEFOCUS_J + 1),
        wavelengths_nm=wavelengths_nm,
        num_samples=num_samples,
        sample_spacing_arcmin=sample_spacing_arcmin,
        measured_pupil_diameter_mm=measured_pupil_diameter_mm,
        pupil_diameter_mm=pupil_diameter_mm,
        check_nyquist=check_sampling,
    )
    psf = psf_from_pupil(
        zb,
        sampling,
        measured_wavelength_nm=measured_wavelength_nm,
        measured_pupil_diameter_mm=measured_pupil_diameter_mm,
        lca=lca,
        defocus_diopters=defocus_diopters,
        stiles_crawford_rho_per_mm2=rho_sc,
        check_sampling=check_sampling,
    )
    return psf[0] if single else psf


# ----- the fast pixel-PSF path (issue #18): a dense pupil window and exact pixel integration -----
@dataclass(frozen=True, eq=False)
class PupilWindow:
    """The pupil samples of wavelengths that share one FFT size, on the smallest square window that holds the
    pupil (:func:`pupil_window`), for :func:`window_intensity`.

    Attributes:
        num_samples: N, the FFT size (fine PSF samples per side).
        sample_spacing_arcmin: Δθ, the fine PSF spacing, arcmin.
        basis: ``(L, J, W, W)`` float64 Zernike values, 0 outside the calculation pupil.
        inside: ``(L, W, W)`` bool, inside the calculation pupil.
        r2_mm2: ``(L, W, W)`` squared pupil radius, mm².
        ramp: ``(W,)`` float64 centring phase of each window index, radians in [0, 2π).
        wavelengths_nm: ``(L,)``.
    """

    num_samples: int
    sample_spacing_arcmin: float
    basis: torch.Tensor
    inside: torch.Tensor
    r2_mm2: torch.Tensor
    ramp: torch.Tensor
    wavelengths_nm: torch.Tensor

    def to(self, device=None, dtype=None) -> PupilWindow:
        """A copy on ``device`` with the float tables (basis, r², ramp) in ``dtype`` (None: as they are)."""
        f = lambda t: t.to(device=device, dtype=dtype)  # noqa: E731
        return PupilWindow(
            self.num_samples,
            self.sample_spacing_arcmin,
            f(self.basis),
            self.inside.to(device),
            f(self.r2_mm2),
            f(self.ramp),
            self.wavelengths_nm.to(device),
        )


def pupil_window(
    n_coefficients: int,
    *,
    wavelengths_nm,
    num_samples: int,
    sample_spacing_arcmin: float,
    measured_pupil_diameter_mm: float,
    pupil_diameter_mm: float,
) -> PupilWindow:
    r"""The pupil of :func:`pupil_sampling` on a dense ``W×W`` window instead of an N×N grid (:class:`PupilWindow`).

    The pupil plane is sampled as in :func:`pupil_sampling` (spacing :math:`dx = \lambda / (N\,\Delta\theta)`, row 0
    at +y, the pupil centred on a sample), but only the ``W = 2h + 1`` samples per side that can lie inside the
    calculation pupil, :math:`h = \lfloor p / (2\,dx_\max) \rfloor`, are kept. The window's offset inside the N×N
    grid changes the field's phase only, not the PSF :math:`|\mathrm{FFT}|^2`; the centring on sample ``N // 2``
    is the linear phase ``ramp`` (as in :func:`psf_from_pupil`).

    Only the pupil function need be sampled without aliasing here: :math:`p \le \lambda/\Delta\theta` (the pupil
    fits in the plane, ``W <= N``), half of :func:`pupil_sampling`'s condition 1 (:math:`p \le \lambda/(2\Delta\theta)`,
    the PSF intensity at its Nyquist rate). The samples :math:`|F_j|^2` are then exact point samples of the PSF of
    the sampled pupil; :func:`area_integration_matrix` integrates them over pixels.

    Args:
        n_coefficients: J, Zernike terms of the basis.
        wavelengths_nm: ``(L,)`` wavelengths, nm.
        num_samples: N (>= 8), the FFT size.
        sample_spacing_arcmin: Δθ, the fine PSF spacing, arcmin (the same at every wavelength).
        measured_pupil_diameter_mm: pupil the coefficients are defined over, mm.
        pupil_diameter_mm: calculation pupil, mm (<= measured).

    Returns:
        :class:`PupilWindow` (float64 tables on the CPU).

    Raises:
        ValueError: N < 8, non-positive wavelengths or spacing, a calculation pupil above the measured one, a pupil
            that does not fit in the plane (``W > N``) or covers fewer than 4 samples.

    Example:
        >>> w = pupil_window(15, wavelengths_nm=[550.0], num_samples=64, sample_spacing_arcmin=0.5,
        ...                  measured_pupil_diameter_mm=3.0, pupil_diameter_mm=3.0)
        >>> w.basis.shape, int(w.inside.sum())
        (torch.Size([1, 15, 51, 51]), 2025)
    """
    n, wl, dth, p_meas, p = _pupil_grid_arguments(
        num_samples, wavelengths_nm, sample_spacing_arcmin, measured_pupil_diameter_mm, pupil_diameter_mm
    )
    spacing = float(sample_spacing_arcmin)  # (checked above)
    dx = wl * 1e-6 / dth / n  # (L,) mm per pupil sample
    h = int(math.floor(p / (2 * float(dx.min()))))
    w = 2 * h + 1
    if w > n:
        limit = float(wl.min()) * 1e-6 / p * ARCMIN_PER_RADIAN
        raise ValueError(
            f"the {p:g} mm pupil spans {w} samples of the {n}-sample plane at {float(wl.min()):g} nm: the pupil "
            f"function aliases; sample_spacing_arcmin must be <= λ/p = {limit:.4g}"
        )
    pos = torch.arange(w, dtype=torch.float64) - h
    x = (pos[None, None, :] * dx[:, None, None]).expand(-1, w, w)
    y = (-pos[None, :, None] * dx[:, None, None]).expand(-1, w, w)  # row 0 = +y
    rho = torch.sqrt(x**2 + y**2) / (p_meas / 2)
    inside = rho <= p / p_meas
    if int(inside.flatten(1).sum(1).min()) < 4:
        raise ValueError(f"the pupil covers fewer than 4 samples of the {n}x{n} grid: increase num_samples")
    theta = torch.atan2(y, x)
    if int(n_coefficients) > 0:
        basis = torch.stack([zernike_osa(j, rho, theta) * inside for j in range(int(n_coefficients))], dim=1)
    else:
        basis = torch.zeros(wl.numel(), 0, w, w, dtype=torch.float64)
    # centre on sample N // 2: the phase 2π c j / N per index (the window's offset in the grid is a phase of F only)
    c = n // 2
    ramp = torch.remainder((2 * math.pi * c / n) * torch.arange(w, dtype=torch.float64), 2 * math.pi)
    r2 = torch.where(inside, (rho * p_meas / 2) ** 2, torch.zeros_like(rho))
    return PupilWindow(n, spacing, basis, inside, r2, ramp, wl)


class _PupilIntensity(torch.autograd.Function):
    r"""``|fft2(a·exp(iφ), s=(N, N))|²`` with a real backward: the gradient reaches the phase φ alone (the amplitude
    ``a``, a fixed aperture, takes none), without the complex temporaries of autograd through ``polar`` and ``abs``.

    Backward, for :math:`I = |F|^2`, :math:`F = \mathcal{F}_N(P)`, :math:`P = a e^{i\varphi}`: the gradient of
    :math:`F` is :math:`2\,g_I F`, that of :math:`P` the adjoint transform :math:`N^2\,\mathcal{F}^{-1}_N(\cdot)`
    cropped to the window, and :math:`\partial/\partial\varphi = \operatorname{Im}(\bar P\, g_P)`.
    """

    @staticmethod
    def forward(ctx, phase, amp, n):
        pupil = torch.complex(torch.cos(phase) * amp, torch.sin(phase) * amp)  # (torch.polar is slower on the CPU)
        w = pupil.shape[-1]
        # padded first: on the CPU, fft2(x, s=...) takes 1.3x as long as the pad and fft2 (measured, N = 245)
        field = torch.fft.fft2(torch.nn.functional.pad(pupil, (0, n - w, 0, n - w)))
        ctx.save_for_backward(pupil, field)
        return (field * field.conj()).real.contiguous()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        pupil, field = ctx.saved_tensors
        w = pupil.shape[-1]
        g = torch.fft.ifft2(field * grad, norm="forward")[..., :w, :w]
        return 2 * (pupil.conj() * g).imag, None, None


def check_window_phase(wavefront_um: torch.Tensor, window: PupilWindow) -> None:
    """:func:`check_phase_sampling` (condition 2) on a window's dense wavefront ``(B, L, W, W)`` µm."""
    with torch.no_grad():
        w = wavefront_um.detach()
        inside = window.inside.to(w.device)
        dh = ((w[..., :, 1:] - w[..., :, :-1]).abs() * (inside[..., :, 1:] & inside[..., :, :-1])).amax((-2, -1))
        dv = ((w[..., 1:, :] - w[..., :-1, :]).abs() * (inside[..., 1:, :] & inside[..., :-1, :])).amax((-2, -1))
    _check_waves_per_sample(torch.maximum(dh, dv), window.wavelengths_nm, window.num_samples)


def window_intensity(
    zernike_um: torch.Tensor,
    window: PupilWindow,
    *,
    measured_wavelength_nm: float = 550.0,
    measured_pupil_diameter_mm: float,
    lca: bool = True,
    defocus_diopters=0.0,
    stiles_crawford_rho_per_mm2: float | None = None,
    aperture_diameter_mm=None,
    check_sampling: bool = True,
) -> torch.Tensor:
    r"""Fine PSFs ``(B, L, N, N)`` of coefficients ``(B, J)`` on a :class:`PupilWindow`, not normalised, centred on
    sample ``N // 2``: :func:`psf_from_pupil` with ``normalize=False`` on the same pupil samples (equal to round-off,
    tested), from the dense window (no N×N scatter) and with a real-valued backward (:class:`_PupilIntensity`).

    Arguments as :func:`psf_from_pupil`; ``window``'s tables are used in ``zernike_um``'s dtype on its device (cast
    on every call: pass a window already there, :meth:`PupilWindow.to`, to avoid it). ``check_sampling``: raise where
    the wavefront changes by half a wave or more between neighbouring samples (condition 2).

    Shape:
        ``(B, J)`` -> ``(B, L, N, N)``.
    """
    dtype, dev = zernike_um.dtype, zernike_um.device
    wl = window.wavelengths_nm.to(dev)
    n_wl, n_coeff, w = window.basis.shape[0], window.basis.shape[1], window.basis.shape[-1]
    if zernike_um.ndim != 2 or zernike_um.shape[-1] > n_coeff:
        raise ValueError(
            f"zernike_um must be (B, J) with J <= {n_coeff} (the window's basis), got shape {tuple(zernike_um.shape)}"
        )
    c = _coefficients_per_wavelength(
        zernike_um,
        n_coeff,
        wl,
        measured_wavelength_nm=measured_wavelength_nm,
        measured_pupil_diameter_mm=measured_pupil_diameter_mm,
        lca=lca,
        defocus_diopters=defocus_diopters,
    )  # (B, L, J)
    basis = window.basis.to(device=dev, dtype=dtype)
    front = torch.matmul(c.transpose(0, 1), basis.reshape(n_wl, n_coeff, w * w))  # (L, B, W²) µm
    wavefront = front.transpose(0, 1).reshape(-1, n_wl, w, w)
    if check_sampling:
        check_window_phase(wavefront, window)
    ramp = window.ramp.to(device=dev, dtype=dtype)
    phase = wavefront * ((-2 * math.pi) / (wl.to(dtype) * 1e-3)).reshape(1, -1, 1, 1) + (ramp[:, None] + ramp)
    inside = window.inside.to(dev)
    amp = inside.to(dtype)
    if stiles_crawford_rho_per_mm2:
        amp = amp * 10.0 ** (-float(stiles_crawford_rho_per_mm2) * window.r2_mm2.to(device=dev, dtype=dtype))
    amp = amp[None]
    if aperture_diameter_mm is not None:
        d = _aperture_diameters(aperture_diameter_mm, zernike_um.shape[0], dev)
        stop = window.r2_mm2.to(dev)[None] <= (d / 2).reshape(-1, 1, 1, 1) ** 2 * (1 + 1e-12)  # (B, L, W, W)
        stop = stop & inside
        if _checks.input_checks_enabled() and int(stop.flatten(2).sum(-1).min()) < 4:
            raise ValueError(f"aperture_diameter_mm={d.min().item():g} covers fewer than 4 pupil samples")
        amp = amp * stop.to(dtype)
    return _PupilIntensity.apply(phase, amp, window.num_samples)


def area_integration_matrix(num_samples: int, psf_size_px: int, dtype=torch.float64) -> torch.Tensor:
    r"""``(K, N)`` weights :math:`A` that integrate a fine PSF over pixels exactly: pixel PSF :math:`= A\,g\,A^T`.

    The fine samples :math:`g_j` (spacing :math:`\Delta\theta`, N of them over the field of K pixels, the PSF centred
    on sample ``N // 2`` as :func:`psf_from_pupil` puts it) are those of a periodic function band-limited to the
    grid's Nyquist frequency; its mean over pixel ``q`` (a square of side ``a = N Δθ / K`` centred at
    :math:`x_q = N//2 + (q - K//2)\,N/K` samples) is

    .. math:: \bar g_q = \sum_j A_{qj}\, g_j, \qquad
              A_{qj} = \frac{1}{N} \sum_{k} \operatorname{sinc}(k / K)\, \cos\!\big(2\pi k (x_q - j) / N\big)

    over the N frequency bins :math:`k \in (-N/2, N/2]` (cycles per field), with
    :math:`\operatorname{sinc}(k/K)` the transfer function of a pixel. Separable in x and y. It is exact for PSFs
    sampled at or above their Nyquist rate (spacing :math:`\le \lambda/(2p)`); below it (down to :math:`\lambda/p`,
    where the pupil still fits) only the PSF's frequencies above the grid's Nyquist frequency alias, with
    weight :math:`\operatorname{sinc}` at the aliased instead of the true frequency. The block sum of
    ``s×s`` samples (``psf_sampling="area"`` of :class:`~retinatorch.WavefrontOptics`) is the Riemann sum of the same
    integral, whose transfer function :math:`\sin(\pi f a)/(s \sin(\pi f a / s))` differs from the pixel's by
    :math:`O((f a / s)^2)` at every frequency.

    Args:
        num_samples: N, fine samples per side (any N >= K).
        psf_size_px: K, pixels per side (odd).
        dtype: floating dtype of the result.

    Returns:
        ``(K, N)``; each row sums to 1.

    Example:
        >>> a = area_integration_matrix(15, 3)  # 5 samples per pixel
        >>> g = torch.ones(15, 15, dtype=torch.float64)
        >>> (a @ g @ a.T).round(decimals=12)  # a uniform field: every pixel's mean is 1
        tensor([[1., 1., 1.],
                [1., 1., 1.],
                [1., 1., 1.]], dtype=torch.float64)
    """
    n, k = int(num_samples), int(psf_size_px)
    if k < 1 or k % 2 == 0 or n < k:
        raise ValueError(
            f"psf_size_px must be odd and num_samples >= psf_size_px, got K={psf_size_px}, N={num_samples}"
        )
    freq = torch.fft.fftfreq(n, d=1.0 / n, dtype=torch.float64)  # integer bins in FFT order
    x_q = n // 2 + (torch.arange(k, dtype=torch.float64) - k // 2) * (n / k)
    # row q: (1/N) Re Σ_k sinc(k/K) e^{2πi k x_q / N} e^{-2πi k j / N} = Re(fft over k) / N
    spec = torch.sinc(freq / k)[None, :] * torch.exp(2j * math.pi * freq[None, :] * x_q[:, None] / n)
    return (torch.fft.fft(spec, dim=-1).real / n).to(dtype)
