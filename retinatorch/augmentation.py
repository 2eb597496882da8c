r"""Training-time augmentations in kornia's style: probability ``p``, ``same_on_batch``, per-sample parameters
drawn in one batched call from a ``torch.Generator``, and the parameters returned for reproducibility.

``forward(x, *, generator=None, params=None, return_params=False)``: with ``params`` (from
:meth:`generate_parameters` or an earlier call) the same augmentation is replayed exactly; samples whose
``batch_prob`` is False pass through the augmentation's identity setting.

- :class:`RandomEye`: random virtual eyes (Thibos mean and covariance) plus defocus and astigmatism ranges
  -> per-sample PSFs in one batched call (``WavefrontOptics.psf_for``); radiance -> retinal irradiance.
- :class:`RandomDisplay`: a random calibrated display per sample; RGB -> radiance.
- :class:`RandomLuminance`: mean luminance log-uniform over a range; radiance -> radiance (photon noise at
  that level comes from a ``ConeMosaicSampling(noise="poisson")`` downstream).
- :class:`RandomFixation`: a random mosaic placement per sample (uniform in a disk), or fixational
  eye-movement paths for videos; irradiance -> cone excitations.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from . import _checks
from .datasets import zernike as zdata
from .mosaic import ConeMosaicSampling, FixationalEyeMovements
from .optics import WavefrontOptics, sample_thibos_zernike
from .optics.wavefront_optics import DEFAULTS as OPTICS_DEFAULTS, convolve_psf
from .scene import Display, DisplayToSpectral
from .spectral import luminance_cd_m2

__all__ = ["RandomEye", "RandomDisplay", "RandomLuminance", "RandomFixation"]


class _Random(nn.Module):
    def __init__(self, *, p: float = 1.0, same_on_batch: bool = False):
        super().__init__()
        p = float(p)
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p must lie in [0, 1], got {p}")
        self.p = p
        self.same_on_batch = bool(same_on_batch)

    def _draw(self, batch_size: int, generator, fn):
        """Draw per-sample values with ``fn(n)`` (n = 1 and expanded when ``same_on_batch``)."""
        if self.same_on_batch:
            v = fn(1)
            return v.expand(batch_size, *v.shape[1:]).clone()
        return fn(batch_size)

    def _batch_prob(self, batch_size: int, generator) -> torch.Tensor:
        return self._draw(batch_size, generator,
                          lambda n: torch.rand(n, generator=generator, dtype=torch.float64) < self.p)

    def generate_parameters(self, batch_size: int, generator=None) -> dict:  # pragma: no cover - abstract
        raise NotImplementedError

    def apply(self, x: torch.Tensor, params: dict) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def forward(self, x: torch.Tensor, *, generator: torch.Generator | None = None, params: dict | None = None,
                return_params: bool = False):
        _checks.check_tensor(x, "input")
        if params is None:
            params = self.generate_parameters(x.shape[0], generator)
        out = self.apply(x, params)
        return (out, params) if return_params else out


class RandomEye(_Random):
    """Random virtual eyes: radiance ``(B, L, H, W)`` -> retinal irradiance ``(B, L, H, W)``, one PSF per sample.

    Args:
        wavelengths_nm, pixel_size_deg: as :class:`WavefrontOptics`.
        pupil_diameter_mm: a Thibos measurement pupil (3.0, 4.5, 6.0 or 7.5 mm), over which the virtual
            eyes' coefficients are defined.
        pupil_range_mm: ``(low, high)`` (``high <= pupil_diameter_mm``): each eye's calculation pupil is drawn
            uniformly in it; the PSF is stopped down on one shared grid and the retinal irradiance scales
            with the pupil area (π/(1 + 4N²), N = f/p). None: every eye at ``pupil_diameter_mm``.
        defocus_range_diopters: uniform extra defocus.
        astigmatism_range_um: uniform offsets of both astigmatism terms (OSA j = 3 and 5), µm.
        coefficient_clip_sd: virtual-eye coefficients are clipped to the mean ± this many s.d., which
            bounds the blur the sampling plan was sized for.
        max_defocus_diopters: the largest |defocus| the sampling plan must hold (default: the range's); raise it
            when a learnable defocus offset is added to the drawn ``defocus_diopters`` (see
            ``examples/06_train_through_front_end.py``).
        optics_kwargs: passed to the :class:`WavefrontOptics` that holds the sampling plan
            (``psf_radius_factor`` trades support for speed, ``allow_negative_radiance``, ...).
        p, same_on_batch: as kornia. The identity eye is the Thibos mean (ISETBio's standard human at
            3 mm) without extra defocus, at the largest pupil (``pupil_range_mm[1]``, else
            ``pupil_diameter_mm``).

    Parameters: ``zernike_um (B, J)``, ``defocus_diopters (B,)``, ``pupil_diameter_mm (B,)``, ``batch_prob (B,)``.
    """

    def __init__(self, *, wavelengths_nm, pixel_size_deg: float, pupil_diameter_mm: float = 3.0,
                 pupil_range_mm=None, defocus_range_diopters=(-0.5, 0.5), astigmatism_range_um=(-0.05, 0.05),
                 coefficient_clip_sd: float = 3.0, max_defocus_diopters: float | None = None, p: float = 1.0,
                 same_on_batch: bool = False, **optics_kwargs):
        super().__init__(p=p, same_on_batch=same_on_batch)
        pupil = float(pupil_diameter_mm)
        if pupil not in zdata.THIBOS_PUPILS_MM:
            raise ValueError(f"pupil_diameter_mm must be a Thibos measurement pupil {zdata.THIBOS_PUPILS_MM}, "
                             f"got {pupil_diameter_mm}")
        if pupil_range_mm is None:
            self.pupil_range = None
            calc = pupil
        else:
            lo, hi = (float(v) for v in pupil_range_mm)
            if not (math.isfinite(lo) and 0 < lo <= hi <= pupil):
                raise ValueError(f"pupil_range_mm must be (low, high) with 0 < low <= high <= pupil_diameter_mm "
                                 f"({pupil}), got {pupil_range_mm}")
            self.pupil_range = (lo, hi)
            calc = hi
        self.defocus_range = tuple(float(v) for v in defocus_range_diopters)
        self.astigmatism_range = tuple(float(v) for v in astigmatism_range_um)
        mean, sd = zdata.thibos_mean(pupil), zdata.thibos_covariance(pupil).diagonal().sqrt()
        self.register_buffer("mean_um", mean)
        self.register_buffer("clip_lo", mean - coefficient_clip_sd * sd)
        self.register_buffer("clip_hi", mean + coefficient_clip_sd * sd)
        # the sampling plan is sized for the worst eye the ranges and the clip allow: the largest pupil's
        # geometric blur plus the smallest pupil's diffraction margin (the radius factor is in λ/p of the
        # layer's own, largest, pupil)
        worst = mean + coefficient_clip_sd * sd
        worst[[3, 5]] += max(abs(v) for v in self.astigmatism_range)
        max_defocus = max(abs(v) for v in self.defocus_range)
        if max_defocus_diopters is not None:
            if not math.isfinite(float(max_defocus_diopters)) or float(max_defocus_diopters) < max_defocus:
                raise ValueError(f"max_defocus_diopters must be >= the defocus range's largest magnitude "
                                 f"({max_defocus}), got {max_defocus_diopters}")
            max_defocus = float(max_defocus_diopters)
        factor = optics_kwargs.pop("psf_radius_factor", OPTICS_DEFAULTS.psf_radius_factor)
        if self.pupil_range is not None:
            factor = factor * self.pupil_range[1] / self.pupil_range[0]
        self.optics = WavefrontOptics(wavelengths_nm=wavelengths_nm, pixel_size_deg=pixel_size_deg, zernike_um=worst,
                                      measured_pupil_diameter_mm=pupil, pupil_diameter_mm=calc,
                                      defocus_diopters=max_defocus,
                                      psf_radius_factor=factor, **optics_kwargs)

    def generate_parameters(self, batch_size: int, generator=None) -> dict:
        pupil = self.optics.measured_pupil_diameter_mm
        z = self._draw(batch_size, generator, lambda n: sample_thibos_zernike(n, pupil, generator=generator))
        z = torch.maximum(torch.minimum(z, self.clip_hi), self.clip_lo)
        lo, hi = self.astigmatism_range
        astig = self._draw(batch_size, generator,
                           lambda n: lo + (hi - lo) * torch.rand(n, 2, generator=generator, dtype=torch.float64))
        z[:, 3] += astig[:, 0]
        z[:, 5] += astig[:, 1]
        lo, hi = self.defocus_range
        d = self._draw(batch_size, generator,
                       lambda n: lo + (hi - lo) * torch.rand(n, generator=generator, dtype=torch.float64))
        calc = self.optics.pupil_diameter_mm
        if self.pupil_range is None:
            pupils = torch.full((batch_size,), calc, dtype=torch.float64)
        else:
            lo, hi = self.pupil_range
            pupils = self._draw(batch_size, generator,
                                lambda n: lo + (hi - lo) * torch.rand(n, generator=generator, dtype=torch.float64))
        keep = self._batch_prob(batch_size, generator)
        z = torch.where(keep[:, None], z, self.mean_um[None])
        d = torch.where(keep, d, torch.zeros_like(d))
        pupils = torch.where(keep, pupils, torch.full_like(pupils, calc))
        return {"zernike_um": z, "defocus_diopters": d, "pupil_diameter_mm": pupils, "batch_prob": keep}

    def apply(self, radiance: torch.Tensor, params: dict) -> torch.Tensor:
        o = self.optics
        o._check_input(radiance)
        pupils = params.get("pupil_diameter_mm")
        stop_down = pupils is not None and bool((pupils < o.pupil_diameter_mm).any())
        psf = o.psf_for(params["zernike_um"], defocus_diopters=params["defocus_diopters"],
                        pupil_diameter_mm=pupils if stop_down else None, dtype=radiance.dtype)
        out = convolve_psf(radiance, psf, padding=o.padding)
        factor = o.irradiance_factor(pupils if stop_down else None)
        scale = (torch.as_tensor(factor, dtype=torch.float64).reshape(-1, 1) * o.lens_transmittance()[None])
        return out * scale.to(device=radiance.device, dtype=radiance.dtype)[..., None, None]


class RandomDisplay(_Random):
    """A random calibrated display per sample: RGB ``(B, 3, H, W)`` -> radiance ``(B, L, H, W)``.

    Args:
        wavelengths_nm: output grid (inside every display's range: 400–700 nm suits all).
        displays: names to draw from (default: every 3-primary display shipped, and ``"natural"``); the
            first is the identity display.
        mean_luminance_cd_m2: scale each image to this mean luminance (None: the display's own levels).

    Parameters: ``display_index (B,)`` into ``displays``, ``batch_prob (B,)``.
    """

    def __init__(self, *, wavelengths_nm, displays=None, mean_luminance_cd_m2: float | None = None,
                 p: float = 1.0, same_on_batch: bool = False):
        super().__init__(p=p, same_on_batch=same_on_batch)
        if displays is None:
            displays = ["natural"] + [n for n in Display.available()
                                      if n != "natural" and Display.load(n).n_primaries == 3]
        self.displays = list(displays)
        if not self.displays:
            raise ValueError("displays must name at least one display")
        self.layers = nn.ModuleList([DisplayToSpectral(n, wavelengths_nm=wavelengths_nm,
                                                       mean_luminance_cd_m2=mean_luminance_cd_m2)
                                     for n in self.displays])
        for name, layer in zip(self.displays, self.layers):
            if layer.n_primaries != 3:
                raise ValueError(f"display {name!r} has {layer.n_primaries} primaries; RandomDisplay takes RGB")

    def generate_parameters(self, batch_size: int, generator=None) -> dict:
        idx = self._draw(batch_size, generator, lambda n: torch.randint(len(self.displays), (n,), generator=generator))
        keep = self._batch_prob(batch_size, generator)
        return {"display_index": torch.where(keep, idx, torch.zeros_like(idx)), "batch_prob": keep}

    def apply(self, rgb: torch.Tensor, params: dict) -> torch.Tensor:
        idx = params["display_index"]
        out = None
        for k in torch.unique(idx).tolist():
            sel = torch.nonzero(idx == k).flatten()
            rad = self.layers[k](rgb[sel])
            if out is None:
                out = rgb.new_zeros((rgb.shape[0],) + rad.shape[1:])
            out = out.index_copy(0, sel.to(out.device), rad)
        return out


class RandomLuminance(_Random):
    """Mean luminance drawn log-uniformly: radiance ``(B, L, H, W)`` rescaled per image.

    Parameters: ``mean_luminance_cd_m2 (B,)`` (NaN where not applied), ``batch_prob (B,)``.
    """

    def __init__(self, *, wavelengths_nm, log10_range_cd_m2=(0.0, 3.0), p: float = 1.0, same_on_batch: bool = False):
        super().__init__(p=p, same_on_batch=same_on_batch)
        self.register_buffer("wavelengths_nm", _checks.as_tensor(wavelengths_nm, "wavelengths_nm", dtype=torch.float64))
        lo, hi = (float(v) for v in log10_range_cd_m2)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ValueError(f"log10_range_cd_m2 must be (low, high) with low <= high, got {log10_range_cd_m2}")
        self.log10_range = (lo, hi)

    def generate_parameters(self, batch_size: int, generator=None) -> dict:
        lo, hi = self.log10_range
        u = self._draw(batch_size, generator,
                       lambda n: lo + (hi - lo) * torch.rand(n, generator=generator, dtype=torch.float64))
        keep = self._batch_prob(batch_size, generator)
        return {"mean_luminance_cd_m2": torch.where(keep, 10.0 ** u, torch.full_like(u, float("nan"))),
                "batch_prob": keep}

    def apply(self, radiance: torch.Tensor, params: dict) -> torch.Tensor:
        target = params["mean_luminance_cd_m2"].to(radiance.dtype)
        mean_y = luminance_cd_m2(radiance, self.wavelengths_nm).mean(dim=(-2, -1))
        keep = params["batch_prob"].to(radiance.device)
        if bool(((mean_y <= 0) & keep).any()):
            raise ValueError("images with zero mean luminance cannot be scaled to a mean luminance")
        scale = torch.where(keep, target / mean_y.clamp(min=torch.finfo(radiance.dtype).tiny),
                            torch.ones_like(mean_y))
        return radiance * scale.reshape(-1, 1, 1, 1)


class RandomFixation(_Random):
    """Random mosaic placement: irradiance ``(B, L, H, W)`` -> excitations ``(B, N)`` with a per-sample offset
    uniform in a disk of ``max_offset_deg``; videos ``(B, T, L, H, W)`` with ``eye_movements`` (a
    :class:`FixationalEyeMovements`) get a drift/microsaccade path per sample at ``sample_time_s`` steps,
    offset like a still image.

    Parameters: ``offset_deg (B, 2)``, ``path_deg (B, T, 2)`` for videos, ``batch_prob (B,)``.
    """

    def __init__(self, sampler: ConeMosaicSampling, *, max_offset_deg: float = 0.1,
                 eye_movements: FixationalEyeMovements | None = None, sample_time_s: float = 0.001,
                 p: float = 1.0, same_on_batch: bool = False):
        super().__init__(p=p, same_on_batch=same_on_batch)
        if not isinstance(sampler, ConeMosaicSampling):
            raise TypeError(f"sampler must be a ConeMosaicSampling, got {type(sampler).__name__}")
        self.sampler = sampler
        self.max_offset_deg = float(max_offset_deg)
        if self.max_offset_deg < 0:
            raise ValueError(f"max_offset_deg must be >= 0, got {max_offset_deg}")
        self.eye_movements = eye_movements
        self.sample_time_s = _checks.check_positive_scalar(sample_time_s, "sample_time_s")

    def generate_parameters(self, batch_size: int, generator=None, frames: int | None = None) -> dict:
        def disk(n):
            r = self.max_offset_deg * torch.rand(n, generator=generator, dtype=torch.float64).sqrt()
            a = 2 * math.pi * torch.rand(n, generator=generator, dtype=torch.float64)
            return torch.stack([r * torch.cos(a), r * torch.sin(a)], 1)

        offset = self._draw(batch_size, generator, disk)
        keep = self._batch_prob(batch_size, generator)
        offset = torch.where(keep[:, None], offset, torch.zeros_like(offset))
        params = {"offset_deg": offset, "batch_prob": keep}
        if frames is not None:
            em = self.eye_movements
            if em is None:
                path = torch.zeros(batch_size, frames, 2, dtype=torch.float64)
            else:
                path = self._draw(batch_size, generator, lambda n: em.sample(
                    n, duration_s=frames * self.sample_time_s, sample_time_s=self.sample_time_s, generator=generator))
            params["path_deg"] = torch.where(keep[:, None, None], path, torch.zeros_like(path)) + offset[:, None]
        return params

    def forward(self, x, *, generator=None, params=None, return_params=False):
        _checks.check_tensor(x, "irradiance")
        if params is None:
            params = self.generate_parameters(x.shape[0], generator, frames=x.shape[1] if x.ndim == 5 else None)
        out = self.apply(x, params)
        return (out, params) if return_params else out

    def apply(self, irradiance: torch.Tensor, params: dict) -> torch.Tensor:
        eye = params["path_deg"] if irradiance.ndim == 5 else params["offset_deg"]
        return self.sampler(irradiance, eye_positions_deg=eye.to(irradiance.dtype))
