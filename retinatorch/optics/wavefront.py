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
    n = int(num_samples)
    if n < 8:
        raise ValueError(f"num_samples must be >= 8, got {num_samples}")
    wl = _checks.as_tensor(wavelengths_nm, "wavelengths_nm", dtype=torch.float64).flatten()
    _checks.check_finite(wl, "wavelengths_nm")
    if bool((wl <= 0).any()):
        raise ValueError(f"wavelengths_nm must be > 0, got {wl.tolist()}")
    dth = _checks.check_positive_scalar(sample_spacing_arcmin, "sample_spacing_arcmin") / ARCMIN_PER_RADIAN
    p_meas = _checks.check_positive_scalar(measured_pupil_diameter_mm, "measured_pupil_diameter_mm")
    p = _checks.check_positive_scalar(pupil_diameter_mm, "pupil_diameter_mm")
    if p > p_meas * (1 + 1e-12):
        raise ValueError(
            f"pupil_diameter_mm ({p}) must not exceed measured_pupil_diameter_mm ({p_meas}): "
            "Zernike coefficients do not extrapolate beyond the measured pupil"
        )
    if check_nyquist:
        max_spacing = float(wl.min()) * 1e-6 / (2 * p) * ARCMIN_PER_RADIAN
        if sample_spacing_arcmin > max_spacing * (1 + 1e-9):
            raise ValueError(
                f"sample_spacing_arcmin={sample_spacing_arcmin:g} under-samples the PSF of a {p:g} mm pupil at "
                f"{float(wl.min()):g} nm: it must be <= λ/(2p) = {max_spacing:.4g} arcmin (else the OTF wraps)"
            )
    pos_index = torch.arange(n, dtype=torch.float64) - n // 2
    lists, counts = [], []
    for lam in wl.tolist():
        dx = lam * 1e-6 / dth / n  # mm per pupil sample
        x = (pos_index * dx)[None, :].expand(n, n)
        y = (-pos_index * dx)[:, None].expand(n, n)  # row 0 = +y
        rho = torch.sqrt(x**2 + y**2) / (p_meas / 2)
        inside = (rho <= p / p_meas).flatten()
        idx = torch.nonzero(inside).flatten()
        r = rho.flatten()[idx]
        th = torch.atan2(y.flatten()[idx], x.flatten()[idx])
        basis = (
            torch.stack([zernike_osa(j, r, th) for j in range(n_coefficients)])
            if n_coefficients
            else torch.zeros(0, idx.numel(), dtype=torch.float64)
        )
        lists.append((idx, basis, (r * p_meas / 2) ** 2, dx))
        counts.append(idx.numel())
    if min(counts) < 4:
        raise ValueError(
            f"the pupil covers only {min(counts)} samples of the {n}x{n} grid: increase num_samples "
            "or sample_spacing_arcmin"
        )
    m = max(counts)
    L = wl.numel()
    index = torch.full((L, m), n * n, dtype=torch.long)
    valid = torch.zeros(L, m, dtype=torch.bool)
    basis = torch.zeros(L, n_coefficients, m, dtype=torch.float64)
    r2 = torch.zeros(L, m, dtype=torch.float64)
    for i, (idx, b, rr, _) in enumerate(lists):
        k = idx.numel()
        index[i, :k] = idx
        valid[i, :k] = True
        basis[i, :, :k] = b
        r2[i, :k] = rr
    dx = torch.tensor([t[3] for t in lists], dtype=torch.float64)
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
        step = torch.maximum(dh, dv).to(torch.float64)  # (B, L) µm
        waves = step / (sampling.wavelengths_nm.to(step) * 1e-3)
        worst = float(waves.max())
    if worst >= 0.5:
        L = int(waves.amax(0).argmax())
        raise ValueError(
            f"the pupil is under-sampled: the wavefront changes by {worst:.2f} waves between neighbouring pupil "
            f"samples at {float(sampling.wavelengths_nm[L]):g} nm (must be < 0.5): the PSF (geometric blur) "
            f"does not fit in its {n}-sample field; increase num_samples"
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
        d = torch.as_tensor(aperture_diameter_mm, dtype=torch.float64).to(dev).reshape(-1)
        if d.numel() not in (1, zernike_um.shape[0]):
            raise ValueError(
                f"aperture_diameter_mm must be a scalar or ({zernike_um.shape[0]},), got shape {tuple(d.shape)}"
            )
        if not bool(torch.isfinite(d).all()) or bool((d <= 0).any()):
            raise ValueError(f"aperture_diameter_mm must be finite and > 0, got {d.tolist()}")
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
