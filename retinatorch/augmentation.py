r"""Training-time augmentations in kornia's style: probability ``p``, ``same_on_batch``, per-sample parameters
drawn in one batched call from a ``torch.Generator``, and the parameters returned for reproducibility.

``forward(x, *, generator=None, params=None, return_params=False)``: with ``params`` (from
:meth:`generate_parameters` or an earlier call) the same augmentation is replayed exactly; samples whose
``batch_prob`` is False pass through the augmentation's identity setting.

- :class:`RandomEye`: random virtual eyes (Thibos mean and covariance) plus defocus and astigmatism ranges
  -> per-sample PSFs in one batched call (:meth:`RandomEye.psf_for`: a coarser fine grid per wavelength with exact
  pixel integration by default, ``WavefrontOptics.psf_for`` with ``psf_spacing_ratio=None``), applied with
  ``WavefrontOptics.apply_psf``; radiance -> retinal irradiance.
- :class:`RandomDisplay`: a random calibrated display per sample; RGB -> radiance.
- :class:`RandomLuminance`: mean luminance log-uniform over a range; radiance -> radiance (photon noise at
  that level comes from a ``ConeMosaicSampling(noise="poisson")`` downstream).
- :class:`RandomFixation`: a random mosaic placement per sample (uniform in a disk), or fixational
  eye-movement paths for videos; irradiance -> cone excitations.
- :class:`RandomObserver`: a random individual observer per sample (lens, macular and photopigment densities and
  λmax shifts spread as Asano, Fairchild & Blondé 2016); irradiance -> cone excitations.

Each layer takes its defaults from a frozen dataclass (:class:`RandomEyeDefaults`, :class:`RandomDisplayDefaults`,
:class:`RandomLuminanceDefaults`, :class:`RandomFixationDefaults`) passed as the first argument ``params``;
a keyword argument left None comes from it, an explicit one overrides it.

Devices: every random parameter is drawn on the layer's device (that of its buffers, sub-layers included)
with the given generator, which must live on that device (``torch.Generator(device=...)``); the input must
be on the layer's device too. ``params`` given by the caller may be anywhere: they are moved to the input's
device.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch
from torch import nn

from . import _checks
from ._cache import DerivedCache, DerivedStateMixin
from .colorimetry import luminance_weights
from .datasets import zernike as zdata
from .mosaic import ConeMosaicSampling, FixationalEyeMovements
from .optics import WavefrontOptics, WavefrontOpticsDefaults, lens_transmittance, sample_thibos_zernike
from .optics.wavefront import area_integration_matrix, pupil_window, window_intensity
from .scene import Display, DisplayToSpectral

__all__ = [
    "RandomEye",
    "RandomDisplay",
    "RandomLuminance",
    "RandomFixation",
    "RandomEyeDefaults",
    "RandomDisplayDefaults",
    "RandomLuminanceDefaults",
    "RandomFixationDefaults",
    "RandomObserver",
    "RandomObserverDefaults",
    "FrontEndAugmentation",
    "noise_generator",
]


# ----- defaults (the only place they live) -----
@dataclass(frozen=True)
class RandomEyeDefaults:
    """Every default of :class:`RandomEye`, in one place (the arguments are described there).

    ``optics`` holds the defaults of the :class:`~retinatorch.WavefrontOptics` that carries the sampling plan;
    its pupil and defocus fields are set by :class:`RandomEye` from the fields below.
    """

    pupil_diameter_mm: float = 3.0
    pupil_range_mm: tuple | None = None
    defocus_range_diopters: tuple = (-0.5, 0.5)
    astigmatism_range_um: tuple = (-0.05, 0.05)
    coefficient_clip_sd: float = 3.0
    max_defocus_diopters: float | None = None
    psf_spacing_ratio: float | None = 0.6
    p: float = 1.0
    same_on_batch: bool = False
    optics: WavefrontOpticsDefaults = field(default_factory=WavefrontOpticsDefaults)


@dataclass(frozen=True)
class RandomDisplayDefaults:
    """Every default of :class:`RandomDisplay`, in one place (the arguments are described there)."""

    displays: tuple | None = None
    mean_luminance_cd_m2: float | None = None
    clip_negative: bool = True
    p: float = 1.0
    same_on_batch: bool = False


@dataclass(frozen=True)
class RandomLuminanceDefaults:
    """Every default of :class:`RandomLuminance`, in one place (the arguments are described there)."""

    log10_range_cd_m2: tuple = (0.0, 3.0)
    p: float = 1.0
    same_on_batch: bool = False


@dataclass(frozen=True)
class RandomFixationDefaults:
    """Every default of :class:`RandomFixation`, in one place (the arguments are described there)."""

    max_offset_deg: float = 0.1
    eye_movements: FixationalEyeMovements | None = None
    sample_time_s: float = 0.001
    p: float = 1.0
    same_on_batch: bool = False


@dataclass(frozen=True)
class RandomObserverDefaults:
    """Every default of :class:`RandomObserver`, in one place (the arguments are described there).

    The standard deviations are those of Asano, Fairchild & Blondé (2016), Table 5 (step 2: the literature's spread
    scaled to fit their colour matches): lens 18.7 %, macular pigment 36.5 %, L/M/S photopigment optical density
    9.0/9.0/7.4 %, λmax 2.0/1.5/1.3 nm.
    """

    lens_density_sd: float = 0.187
    macular_density_sd: float = 0.365
    photopigment_density_sd: tuple = (0.090, 0.090, 0.074)
    lambda_max_shift_sd_nm: tuple = (2.0, 1.5, 1.3)
    p: float = 1.0
    same_on_batch: bool = False


def _resolve(params, cls, **given):
    """``params`` (None: ``cls()``) with the keyword arguments that are not None put in; a wrong type raises."""
    if params is None:
        params = cls()
    if not isinstance(params, cls):
        raise TypeError(f"params must be a {cls.__name__} or None, got {type(params).__name__}")
    return dataclasses.replace(params, **{k: v for k, v in given.items() if v is not None})


def _same_device(a: torch.device, b: torch.device) -> bool:
    """Whether two devices are the same (an unindexed device matches any index of its type)."""
    a, b = torch.device(a), torch.device(b)
    return a.type == b.type and (a.index is None or b.index is None or a.index == b.index)


def _check_generator(generator, device, owner: str):
    """Raise unless ``generator`` is None or a ``torch.Generator`` on ``device`` (that of ``owner``)."""
    if generator is None:
        return generator
    if not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
    if not _same_device(generator.device, device):
        raise ValueError(
            f"generator is on {generator.device} but {owner} is on {device}: pass "
            f"torch.Generator(device={str(torch.device(device).type)!r})"
        )
    return generator


def _check_on(x: torch.Tensor, name: str, device, owner: str) -> torch.Tensor:
    """Raise unless tensor ``x`` is on ``device`` (that of ``owner``)."""
    if not _same_device(x.device, device):
        raise ValueError(
            f"{name} is on {x.device} but {owner} is on {device}: move the input or the layer "
            f"(.to(device)) so they share a device"
        )
    return x


def _param(params: dict, key: str, device, dtype=None) -> torch.Tensor:
    """``params[key]`` as a tensor on ``device`` (and ``dtype``), with a clear error when it is missing."""
    if key not in params:
        raise ValueError(f"params must hold {key!r}, got keys {sorted(params)}")
    return _checks.as_tensor(params[key], f"params[{key!r}]", dtype=dtype, device=device)


def _probability(p) -> float:
    """``p`` as a float in [0, 1]; strings, bools and non-numbers raise a TypeError naming ``p``."""
    if isinstance(p, (bool, str, bytes, complex)):
        raise TypeError(f"p must be a real number in [0, 1], got {p!r} ({type(p).__name__})")
    try:
        v = float(p)
    except (TypeError, ValueError, RuntimeError):
        raise TypeError(f"p must be a real number in [0, 1], got {p!r} ({type(p).__name__})") from None
    if not 0.0 <= v <= 1.0:  # (NaN too)
        raise ValueError(f"p must lie in [0, 1], got {p!r}")
    return v


def _batch_param(params: dict, key: str, batch_size: int, device, dtype=None) -> torch.Tensor:
    """``params[key]`` as a ``(B,)`` tensor (:func:`_param`), its shape checked against the input's batch."""
    t = _param(params, key, device, dtype)
    if t.shape != (batch_size,):
        raise ValueError(
            f"params[{key!r}] must be (B,) with B = {batch_size} (the input's), got shape {tuple(t.shape)}"
        )
    return t


class _Random(DerivedStateMixin, nn.Module):
    """Shared machinery: ``p``, ``same_on_batch``, the module's device, checked generators."""

    def __init__(self, p: float, same_on_batch: bool):
        super().__init__()
        self.p = _probability(p)
        if not isinstance(same_on_batch, bool):  # bool("no") is True
            raise TypeError(
                f"same_on_batch must be True or False, got {same_on_batch!r} ({type(same_on_batch).__name__})"
            )
        self.same_on_batch = same_on_batch

    def _device(self) -> torch.device:
        """The device of this layer's buffers (its sub-layers' included), else of its parameters, else the CPU."""
        for t in self.buffers():
            return t.device
        for t in self.parameters():
            return t.device
        return torch.device("cpu")

    def _generator_device(self, generator) -> torch.device:
        """This layer's device, after checking that ``generator`` lives there."""
        device = self._device()
        _check_generator(generator, device, type(self).__name__)
        return device

    def _draw(self, batch_size: int, fn):
        """Draw per-sample values with ``fn(n)`` (n = 1 and expanded when ``same_on_batch``)."""
        if self.same_on_batch:
            v = fn(1)
            return v.expand(batch_size, *v.shape[1:]).clone()
        return fn(batch_size)

    def _batch_prob(self, batch_size: int, generator, device) -> torch.Tensor:
        return self._draw(
            batch_size, lambda n: torch.rand(n, generator=generator, dtype=torch.float64, device=device) < self.p
        )

    def _check_input(self, x: torch.Tensor, name: str) -> torch.Tensor:
        _checks.check_tensor(x, name)
        return _check_on(x, name, self._device(), type(self).__name__)

    def generate_parameters(self, batch_size: int, generator=None) -> dict:  # pragma: no cover - abstract
        raise NotImplementedError

    def apply(self, x: torch.Tensor, params: dict) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    @_checks.full_precision
    def forward(
        self,
        x: torch.Tensor,
        *,
        generator: torch.Generator | None = None,
        params: dict | None = None,
        return_params: bool = False,
    ):
        self._check_input(x, "input")
        self._generator_device(generator)
        if params is None:
            params = self.generate_parameters(x.shape[0], generator)
        out = self.apply(x, params)
        return (out, params) if return_params else out


class RandomEye(_Random):
    r"""Random virtual eyes: radiance ``(B, L, H, W)`` -> retinal irradiance ``(B, L, H, W)``, one PSF per sample.

    Each eye's pixel-grid PSFs come from :meth:`psf_for` (one batched call on the sampling plan of :attr:`optics`)
    and are applied with :meth:`WavefrontOptics.apply_psf`, so the irradiance is

    .. math:: E_b = \frac{\pi}{1 + 4 N_b^2}\, T_\text{lens}(\lambda)\,(L_b \circledast \mathrm{PSF}_b),
              \qquad N_b = f / p_b.

    PSFs (issue #18): a pixel's PSF is the integral over the pixel of the fine PSF :math:`|\mathrm{FFT}(P)|^2`.
    :meth:`WavefrontOptics.psf_for` computes it on one fine grid for every wavelength, spaced at the PSF's Nyquist
    interval :math:`\le \lambda_\min / (2p)` (``s`` odd samples per pixel, ``s·K`` per side), and sums the
    ``s×s`` samples of each pixel (a Riemann sum). By default (``psf_spacing_ratio`` = ``u``) each wavelength gets
    its own, coarser grid instead, spaced :math:`\Delta\theta_\lambda \le u\,\lambda/p` (``N_λ`` samples per side
    over the same field, :meth:`psf_fine_samples`; the pupil samples are the same), and its samples are integrated
    over pixels exactly for a band-limited PSF (:func:`~retinatorch.optics.wavefront.area_integration_matrix`): the
    pixel PSF is :math:`A\,|F|^2 A^T`. At :math:`u \le 1/2` this is the exact pixel integral; above, only the PSF's
    frequencies beyond the grid's Nyquist frequency alias. The dense pupil window
    (:func:`~retinatorch.optics.wavefront.window_intensity`) replaces the N×N scatter and has a real-valued backward.
    In ``examples/06_train_through_front_end.py`` (7 wavelengths, 2 arcmin pixels, 35-px support, 3 mm) the default
    ``u = 0.6`` cuts the fine grids from 315² at every wavelength to 245²-175² and the training step about 4x
    (``benchmarks/training_step.py``). Its excitations are within 0.042 Poisson SD (0.32 % of the image's mean) of
    the exact pixel integral's (``u = 0.5``) on the benchmark images; the block sums of ``psf_spacing_ratio=None``
    are up to 0.68 SD (6 %) from it, which is also how far the default is from them
    (``benchmarks/results/training_step.md``). Eyes stopped down below the layer's pupil alias less (their
    cut-off :math:`p_b/\lambda` is lower).

    Args:
        params: a :class:`RandomEyeDefaults` (None: the defaults) holding the defaults of the arguments below.
        wavelengths_nm, pixel_size_deg: as :class:`WavefrontOptics`.
        pupil_diameter_mm: a Thibos measurement pupil (3.0, 4.5, 6.0 or 7.5 mm), over which the virtual
            eyes' coefficients are defined.
        pupil_range_mm: ``(low, high)`` (``high <= pupil_diameter_mm``): each eye's calculation pupil is drawn
            uniformly in it; the PSF is stopped down on one shared grid and the retinal irradiance scales
            with the pupil area (π/(1 + 4N²), N = f/p). None: every eye at ``pupil_diameter_mm``.
        defocus_range_diopters: ``(low, high)`` uniform extra defocus, diopters.
        astigmatism_range_um: ``(low, high)`` uniform offsets of both astigmatism terms (OSA j = 3 and 5), µm.
        coefficient_clip_sd: virtual-eye coefficients are clipped to the mean ± this many s.d., which
            bounds the blur the sampling plan was sized for.
        max_defocus_diopters: the largest |defocus| the sampling plan must hold (None: the range's); raise it
            when a learnable defocus offset is added to the drawn ``defocus_diopters`` (see
            ``examples/06_train_through_front_end.py``).
        psf_spacing_ratio: the fine PSF grid's spacing at each wavelength in units of λ/p (p the largest pupil),
            in (0, 1): the fast PSF path (see above; default 0.6; 0.5 and below give the exact pixel integral).
            None (in the ``params`` dataclass: ``RandomEyeDefaults(psf_spacing_ratio=None)``):
            :meth:`WavefrontOptics.psf_for`'s block sums on the plan's grid, the path before issue #18.
            ``psf_sampling="point"`` optics always take that path.
        p, same_on_batch: as kornia. The identity eye is the Thibos mean (ISETBio's standard human at
            3 mm) without extra defocus, at the largest pupil (``pupil_range_mm[1]``, else
            ``pupil_diameter_mm``).
        **optics_kwargs: passed to the :class:`WavefrontOptics` that holds the sampling plan
            (``psf_radius_factor`` trades support for speed, ``allow_negative_radiance``, ...); they override
            ``params.optics``.

    Parameters (returned with ``return_params``): ``zernike_um (B, J)``, ``defocus_diopters (B,)``,
    ``pupil_diameter_mm (B,)``, ``batch_prob (B,)``, float64 (bool) on this layer's device.

    Shape:
        ``(B, L, H, W)`` photons/(s·sr·m²·nm) -> ``(B, L, H, W)`` photons/(s·m²·nm).

    Raises:
        TypeError: ``params`` is not a :class:`RandomEyeDefaults`.
        ValueError: a pupil that is not a Thibos pupil, a bad pupil range or ``max_defocus_diopters``; in
            ``forward``, a generator or input on another device than the layer.

    Example:
        >>> import torch, retinatorch as rt
        >>> eye = RandomEye(wavelengths_nm=rt.wavelengths_nm(450, 650, 100), pixel_size_deg=2 / 60)
        >>> x = torch.ones(2, 3, 16, 16, dtype=torch.float64)
        >>> y, params = eye(x, generator=torch.Generator().manual_seed(0), return_params=True)
        >>> y.shape, params["zernike_um"].shape
        (torch.Size([2, 3, 16, 16]), torch.Size([2, 15]))
        >>> eye.psf_fine_samples(), eye.optics.num_fine_samples  # per wavelength, against the plan's one grid
        ((441, 378, 315), 567)
    """

    #: batch elements times fine samples per PSF computation: the batch is split above this (bounds memory)
    _FINE_BLOCK_ELEMENTS = 1 << 25

    def __init__(
        self,
        params: RandomEyeDefaults | None = None,
        *,
        wavelengths_nm,
        pixel_size_deg: float,
        pupil_diameter_mm: float | None = None,
        pupil_range_mm=None,
        defocus_range_diopters=None,
        astigmatism_range_um=None,
        coefficient_clip_sd: float | None = None,
        max_defocus_diopters: float | None = None,
        psf_spacing_ratio: float | None = None,
        p: float | None = None,
        same_on_batch: bool | None = None,
        **optics_kwargs,
    ):
        params = _resolve(
            params,
            RandomEyeDefaults,
            pupil_diameter_mm=pupil_diameter_mm,
            pupil_range_mm=pupil_range_mm,
            defocus_range_diopters=defocus_range_diopters,
            astigmatism_range_um=astigmatism_range_um,
            coefficient_clip_sd=coefficient_clip_sd,
            max_defocus_diopters=max_defocus_diopters,
            psf_spacing_ratio=psf_spacing_ratio,
            p=p,
            same_on_batch=same_on_batch,
        )
        super().__init__(params.p, params.same_on_batch)
        self.params = params
        ratio = params.psf_spacing_ratio
        if ratio is not None:
            if isinstance(ratio, (bool, str)) or not isinstance(ratio, (int, float)):
                raise TypeError(f"psf_spacing_ratio must be a number in (0, 1) or None, got {ratio!r}")
            if not 0 < float(ratio) < 1:
                raise ValueError(f"psf_spacing_ratio must lie in (0, 1) (units of λ/p), got {ratio!r}")
            ratio = float(ratio)
        #: the fast PSF path's fine spacing in units of λ/p (None: WavefrontOptics.psf_for), :meth:`psf_for`
        self.psf_spacing_ratio = ratio
        self._derived = DerivedCache()  # the fast path's pupil windows and integration matrices
        pupil = float(params.pupil_diameter_mm)
        if pupil not in zdata.THIBOS_PUPILS_MM:
            raise ValueError(
                f"pupil_diameter_mm must be a Thibos measurement pupil {zdata.THIBOS_PUPILS_MM}, "
                f"got {params.pupil_diameter_mm}"
            )
        if params.pupil_range_mm is None:
            self.pupil_range = None
            calc = pupil
        else:
            lo, hi = (float(v) for v in params.pupil_range_mm)
            if not (math.isfinite(lo) and 0 < lo <= hi <= pupil):
                raise ValueError(
                    f"pupil_range_mm must be (low, high) with 0 < low <= high <= pupil_diameter_mm "
                    f"({pupil}), got {params.pupil_range_mm}"
                )
            self.pupil_range = (lo, hi)
            calc = hi
        self.defocus_range = _range(params.defocus_range_diopters, "defocus_range_diopters")
        self.astigmatism_range = _range(params.astigmatism_range_um, "astigmatism_range_um")
        clip_sd = float(params.coefficient_clip_sd)
        if not (math.isfinite(clip_sd) and clip_sd >= 0):
            raise ValueError(f"coefficient_clip_sd must be finite and >= 0, got {params.coefficient_clip_sd}")
        mean, sd = zdata.thibos_mean(pupil), zdata.thibos_covariance(pupil).diagonal().sqrt()
        self.register_buffer("mean_um", mean)
        self.register_buffer("clip_lo", mean - clip_sd * sd)
        self.register_buffer("clip_hi", mean + clip_sd * sd)
        # the sampling plan is sized for the worst eye the ranges and the clip allow: the largest pupil's
        # geometric blur plus the smallest pupil's diffraction margin (the radius factor is in λ/p of the
        # layer's own, largest, pupil)
        worst = mean + clip_sd * sd
        worst[[3, 5]] += max(abs(v) for v in self.astigmatism_range)
        max_defocus = max(abs(v) for v in self.defocus_range)
        if params.max_defocus_diopters is not None:
            m = float(params.max_defocus_diopters)
            if not math.isfinite(m) or m < max_defocus:
                raise ValueError(
                    f"max_defocus_diopters must be >= the defocus range's largest magnitude "
                    f"({max_defocus}), got {params.max_defocus_diopters}"
                )
            max_defocus = m
        factor = optics_kwargs.pop("psf_radius_factor", None)
        factor = params.optics.psf_radius_factor if factor is None else float(factor)
        if self.pupil_range is not None:
            factor = factor * self.pupil_range[1] / self.pupil_range[0]
        #: the optics holding the sampling plan (built for the worst eye allowed); its buffers set the device
        self.optics = WavefrontOptics(
            params.optics,
            wavelengths_nm=wavelengths_nm,
            pixel_size_deg=pixel_size_deg,
            zernike_um=worst,
            measured_pupil_diameter_mm=pupil,
            pupil_diameter_mm=calc,
            defocus_diopters=max_defocus,
            psf_radius_factor=factor,
            **optics_kwargs,
        )

    def generate_parameters(self, batch_size: int, generator: torch.Generator | None = None) -> dict:
        """Per-sample eyes, drawn on this layer's device with ``generator`` (which must live there).

        Returns:
            ``{"zernike_um": (B, J), "defocus_diopters": (B,), "pupil_diameter_mm": (B,), "batch_prob": (B,)}``.
        """
        dev = self._generator_device(generator)
        f64 = dict(dtype=torch.float64, device=dev)
        pupil = self.optics.measured_pupil_diameter_mm
        z = self._draw(batch_size, lambda n: sample_thibos_zernike(n, pupil, generator=generator, device=dev))
        z = torch.maximum(torch.minimum(z, self.clip_hi.to(torch.float64)), self.clip_lo.to(torch.float64))
        lo, hi = self.astigmatism_range
        astig = self._draw(batch_size, lambda n: lo + (hi - lo) * torch.rand(n, 2, generator=generator, **f64))
        z[:, 3] += astig[:, 0]
        z[:, 5] += astig[:, 1]
        lo, hi = self.defocus_range
        d = self._draw(batch_size, lambda n: lo + (hi - lo) * torch.rand(n, generator=generator, **f64))
        calc = self.optics.pupil_diameter_mm
        if self.pupil_range is None:
            pupils = torch.full((batch_size,), calc, **f64)
        else:
            lo, hi = self.pupil_range
            pupils = self._draw(batch_size, lambda n: lo + (hi - lo) * torch.rand(n, generator=generator, **f64))
        keep = self._batch_prob(batch_size, generator, dev)
        z = torch.where(keep[:, None], z, self.mean_um.to(torch.float64)[None])
        d = torch.where(keep, d, torch.zeros_like(d))
        pupils = torch.where(keep, pupils, torch.full_like(pupils, calc))
        return {"zernike_um": z, "defocus_diopters": d, "pupil_diameter_mm": pupils, "batch_prob": keep}

    def _fast_psf(self) -> bool:
        return self.psf_spacing_ratio is not None and self.optics.psf_sampling == "area"

    def psf_fine_samples(self) -> tuple | None:
        r"""The fast path's fine grid per wavelength, ``(N_λ, ...)`` samples per side (None on the exact path, whose
        one grid is ``optics.num_fine_samples``).

        :math:`N_\lambda = s_\lambda K` for the PSF support of ``K`` pixels of pitch ``a``, with :math:`s_\lambda` the
        smallest whole number of samples per pixel at which the spacing :math:`a / s_\lambda` is at most
        :math:`u\,\lambda/p` and the pupil's ``W`` samples fit (raised by up to two where that makes ``N`` a fast FFT
        length, no prime factor above 7). A whole number per pixel keeps the aliased frequencies on the pixel grid's
        own frequencies (a fractional one would move them and could make pixels negative).
        """
        if not self._fast_psf():
            return None
        o = self.optics
        k = o.psf_size_px
        pix_rad = math.radians(o.pixel_size_deg)
        p = o.pupil_diameter_mm
        out = []
        for lam in o.wavelengths_nm.detach().cpu().tolist():
            dx = lam * 1e-6 / (k * pix_rad)  # mm per pupil sample: the exact plan's, whatever N
            span = 2 * math.floor(p / (2 * dx)) + 1
            s = max(math.ceil(pix_rad * p / (self.psf_spacing_ratio * lam * 1e-6) - 1e-9), math.ceil(span / k))
            s = max(s, math.ceil(8 / k))  # (pupil_window takes N >= 8)
            s = next((t for t in range(s, s + 3) if _is_smooth(t * k)), s)
            out.append(s * k)
        return tuple(out)

    def _fast_psf_tables(self, dtype, device) -> list:
        """``[(wavelength slice, PupilWindow, (K, N) integration matrix)]`` per run of wavelengths sharing a grid, in
        ``dtype`` on ``device``; rebuilt when the optics' wavelengths or plan change."""
        o = self.optics

        def build():
            sizes = self.psf_fine_samples()
            k = o.psf_size_px
            field_arcmin = k * o.pixel_size_deg * 60
            wl = o.wavelengths_nm.detach().cpu()
            groups, start = [], 0
            for i in range(1, len(sizes) + 1):
                if i == len(sizes) or sizes[i] != sizes[start]:
                    n = sizes[start]
                    window = pupil_window(
                        o.zernike_um.shape[-1],
                        wavelengths_nm=wl[start:i],
                        num_samples=n,
                        sample_spacing_arcmin=field_arcmin / n,
                        measured_pupil_diameter_mm=o.measured_pupil_diameter_mm,
                        pupil_diameter_mm=o.pupil_diameter_mm,
                    )
                    matrix = area_integration_matrix(n, k, dtype).to(device)
                    groups.append((slice(start, i), window.to(device, dtype), matrix))
                    start = i
            return groups

        key = (
            self.psf_spacing_ratio,
            o.psf_size_px,
            o.pixel_size_deg,
            o.pupil_diameter_mm,
            o.measured_pupil_diameter_mm,
            o.zernike_um.shape[-1],
            dtype,
            torch.device(device),
        )
        return self._derived.get("fast_psf", (o.wavelengths_nm,), build, key=key)

    def psf_for(
        self, zernike_um: torch.Tensor, *, defocus_diopters=None, pupil_diameter_mm=None, dtype=torch.float64
    ) -> torch.Tensor:
        r"""Pixel-grid PSFs ``(B, L, K, K)`` (each summing to 1) of eyes ``(B, J)`` on the sampling plan of
        :attr:`optics`: what :meth:`apply` convolves with.

        With ``psf_spacing_ratio`` None (or ``psf_sampling="point"`` optics) this is
        :meth:`WavefrontOptics.psf_for`. Otherwise (the default) each wavelength's PSF is computed on its own grid
        (:meth:`psf_fine_samples`, spacing :math:`\Delta\theta_\lambda = K a / N_\lambda`) from the same pupil samples
        and integrated over pixels exactly,

        .. math:: \mathrm{PSF}_{b,\lambda} = \frac{A_\lambda\, G_{b,\lambda}\, A_\lambda^T}
                  {\sum A_\lambda G_{b,\lambda} A_\lambda^T}, \qquad
                  G_{b,\lambda} = |\mathrm{FFT}_{N_\lambda}(P_{b,\lambda})|^2

        (:func:`~retinatorch.optics.wavefront.area_integration_matrix`,
        :func:`~retinatorch.optics.wavefront.window_intensity`), differentiable in ``zernike_um`` and
        ``defocus_diopters`` (first order).

        Args:
            zernike_um: ``(B, J)`` OSA coefficients, µm, over the measured pupil.
            defocus_diopters: scalar or ``(B,)`` extra defocus (None: the optics' own).
            pupil_diameter_mm: scalar or ``(B,)`` calculation pupils, each <= ``optics.pupil_diameter_mm``
                (None: that pupil).
            dtype: the PSFs' floating dtype (float32 computes in float32).

        Raises:
            ValueError: non-finite or mis-shaped coefficients, pupils above the layer's, an eye whose blur does not
                fit the support (the pupil-sampling error).
        """
        o = self.optics
        if not self._fast_psf():
            return o.psf_for(
                zernike_um, defocus_diopters=defocus_diopters, pupil_diameter_mm=pupil_diameter_mm, dtype=dtype
            )
        dev = o.wavelengths_nm.device
        z, d, aperture = o.psf_arguments(zernike_um, defocus_diopters, pupil_diameter_mm, dtype)
        b = z.shape[0]
        d = d.reshape(-1).expand(b) if d.ndim else d
        aperture = None if aperture is None else aperture.expand(b)
        checks = _checks.input_checks_enabled()
        out = []
        for _, window, matrix in self._fast_psf_tables(dtype, dev):
            n_wl = window.wavelengths_nm.numel()
            step = max(1, self._FINE_BLOCK_ELEMENTS // (n_wl * window.num_samples**2))
            parts = []
            for i in range(0, b, step):
                sl = slice(i, min(b, i + step))
                fine = window_intensity(
                    z[sl],
                    window,
                    measured_wavelength_nm=o.measured_wavelength_nm,
                    measured_pupil_diameter_mm=o.measured_pupil_diameter_mm,
                    lca=o.lca,
                    defocus_diopters=d[sl] if d.ndim else d,
                    stiles_crawford_rho_per_mm2=o.stiles_crawford_rho,
                    aperture_diameter_mm=None if aperture is None else aperture[sl],
                    check_sampling=checks,
                )
                # (b, L, K, K) pixel means; above u = 1/2 the aliased frequencies can leave a pixel slightly below 0
                # (at most ~1e-4 of the PSF's sum at u = 0.7): clipped, so that a PSF stays a PSF
                pix = (matrix @ fine @ matrix.transpose(-1, -2)).clamp(min=0)
                parts.append(pix / pix.sum(dim=(-2, -1), keepdim=True))
            out.append(parts[0] if len(parts) == 1 else torch.cat(parts, dim=0))
        return out[0] if len(out) == 1 else torch.cat(out, dim=1)

    def apply(self, radiance: torch.Tensor, params: dict) -> torch.Tensor:
        """Retinal irradiance of ``radiance`` through the eyes in ``params`` (from :meth:`generate_parameters`).

        Equal to ``optics.apply_psf(radiance, self.psf_for(zernike_um, defocus_diopters=...,
        pupil_diameter_mm=...), pupil_diameter_mm=...)`` (the pupils are left out when none is below the
        layer's calculation pupil; with ``psf_spacing_ratio=None`` and the identity eye this is then the plain
        :class:`WavefrontOptics` forward).
        """
        self._check_input(radiance, "radiance")
        _checks.check_ndim(radiance, "radiance", 4, "(B, L, H, W)")
        o = self.optics
        dev = radiance.device
        z = _param(params, "zernike_um", dev, torch.float64)
        d = _param(params, "defocus_diopters", dev, torch.float64)
        if z.ndim != 2 or z.shape[0] != radiance.shape[0]:
            raise ValueError(
                f"params['zernike_um'] must be (B, J) with B = {radiance.shape[0]} (the radiance batch), "
                f"got shape {tuple(z.shape)}"
            )
        pupils = params.get("pupil_diameter_mm")
        if pupils is not None:
            pupils = _param(params, "pupil_diameter_mm", dev, torch.float64)
            if not bool((pupils < o.pupil_diameter_mm).any()):
                pupils = None
        if radiance.shape[0] == 0:  # an empty batch: no PSF to compute (psf_for takes no empty batch)
            k = o.psf_size_px
            psf = radiance.new_zeros((0, radiance.shape[1], k, k))
            return o.apply_psf(radiance, psf, pupil_diameter_mm=pupils)
        psf = self.psf_for(z, defocus_diopters=d, pupil_diameter_mm=pupils, dtype=radiance.dtype)
        return o.apply_psf(radiance, psf, pupil_diameter_mm=pupils)


def _is_smooth(n: int) -> bool:
    """Whether ``n`` has no prime factor above 7 (a fast FFT length)."""
    for q in (2, 3, 5, 7):
        while n % q == 0:
            n //= q
    return n == 1


def _display_names(value):
    """``displays`` as a tuple of names (one string: that display), or None; anything else raises a TypeError."""
    if value is None:
        return None
    if isinstance(value, str):  # one name (it was iterated letter by letter: "unknown display 'L'")
        return (value,)
    try:
        names = tuple(value)
    except TypeError:
        raise TypeError(f"displays must be a display name or a list of names, got {value!r}") from None
    bad = [n for n in names if not isinstance(n, str)]
    if bad:
        raise TypeError(f"displays must be a display name or a list of names, got {value!r} (not names: {bad!r})")
    return names


#: The largest mean luminance :class:`RandomLuminance` scales to, cd/m²: 1e11, a hundred times the sun's disk (the
#: same limit as ``DisplayToSpectral``'s ``mean_luminance_cd_m2``); its photon radiances (~1e26) stay inside float32.
MAX_MEAN_LUMINANCE_CD_M2 = 1e11
#: log10 bounds of :class:`RandomLuminance`'s range, cd/m²: 1e-10 (far below the scotopic threshold) to 1e11.
LOG10_LUMINANCE_LIMITS = (-10.0, math.log10(MAX_MEAN_LUMINANCE_CD_M2))


def _range(value, name: str) -> tuple:
    """``(low, high)`` floats, finite with low <= high."""
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name} must be (low, high) numbers, got {value!r}") from e
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ValueError(f"{name} must be (low, high) with low <= high, got {value!r}")
    return lo, hi


class RandomDisplay(_Random):
    """A random calibrated display per sample: RGB ``(B, 3, H, W)`` -> radiance ``(B, L, H, W)``.

    Args:
        params: a :class:`RandomDisplayDefaults` (None: the defaults) holding the defaults of the arguments below.
        wavelengths_nm: output grid (inside every display's range: 400–700 nm suits all).
        displays: names to draw from, a list (or one name: that display alone; None: every 3-primary display
            shipped, and ``"natural"``); the first is the identity display.
        mean_luminance_cd_m2: scale each image to this mean luminance (None: the display's own levels).
        clip_negative: clip the displays' negative spectra (the natural display's exact spectra go negative),
            so the radiance is physical and every downstream layer takes it with its defaults (issue #15: the
            default display list fed :class:`RandomEye` negative radiance). False keeps the exact linear
            spectra: then build the optics with ``allow_negative_radiance=True`` and the sampler with
            ``allow_negative_irradiance=True`` (the front end's augmentation does).
        p, same_on_batch: as kornia.

    Parameters (returned with ``return_params``): ``display_index (B,)`` (int64) into ``displays``,
    ``batch_prob (B,)``, on this layer's device.

    Shape:
        ``(B, 3, H, W)`` digital values in [0, 1] -> ``(B, L, H, W)`` photons/(s·sr·m²·nm).

    Example:
        >>> import torch, retinatorch as rt
        >>> aug = RandomDisplay(wavelengths_nm=rt.wavelengths_nm(400, 700, 50), displays=["LCD-Apple", "OLED-Sony"])
        >>> aug(torch.rand(2, 3, 8, 8), generator=torch.Generator().manual_seed(0)).shape
        torch.Size([2, 7, 8, 8])
    """

    def __init__(
        self,
        params: RandomDisplayDefaults | None = None,
        *,
        wavelengths_nm,
        displays=None,
        mean_luminance_cd_m2: float | None = None,
        clip_negative: bool | None = None,
        p: float | None = None,
        same_on_batch: bool | None = None,
    ):
        params = _resolve(
            params,
            RandomDisplayDefaults,
            displays=_display_names(displays),
            mean_luminance_cd_m2=mean_luminance_cd_m2,
            clip_negative=clip_negative,
            p=p,
            same_on_batch=same_on_batch,
        )
        super().__init__(params.p, params.same_on_batch)
        params = dataclasses.replace(params, displays=_display_names(params.displays))
        self.params = params
        displays = params.displays
        if displays is None:
            displays = ["natural"] + [
                n for n in Display.available() if n != "natural" and Display.load(n).n_primaries == 3
            ]
        self.displays = list(displays)
        if not self.displays:
            raise ValueError("displays must name at least one display")
        self.layers = nn.ModuleList(
            [
                DisplayToSpectral(
                    n,
                    wavelengths_nm=wavelengths_nm,
                    mean_luminance_cd_m2=params.mean_luminance_cd_m2,
                    clip_negative=bool(params.clip_negative),
                )
                for n in self.displays
            ]
        )
        for name, layer in zip(self.displays, self.layers):
            if layer.n_primaries != 3:
                raise ValueError(f"display {name!r} has {layer.n_primaries} primaries; RandomDisplay takes RGB")

    def generate_parameters(self, batch_size: int, generator: torch.Generator | None = None) -> dict:
        """Per-sample display indices, drawn on this layer's device with ``generator`` (which must live there)."""
        dev = self._generator_device(generator)
        idx = self._draw(batch_size, lambda n: torch.randint(len(self.displays), (n,), generator=generator, device=dev))
        keep = self._batch_prob(batch_size, generator, dev)
        return {"display_index": torch.where(keep, idx, torch.zeros_like(idx)), "batch_prob": keep}

    def apply(self, rgb: torch.Tensor, params: dict) -> torch.Tensor:
        """Radiance of each image on its display ``params["display_index"]``."""
        self._check_input(rgb, "rgb")
        if "display_index" not in params:
            raise ValueError(f"params must hold 'display_index', got keys {sorted(params)}")
        raw = params["display_index"]
        try:
            raw = raw if isinstance(raw, torch.Tensor) else torch.as_tensor(raw)
        except (TypeError, ValueError, RuntimeError):
            raise TypeError(f"params['display_index'] must hold integers, got {type(raw).__name__}") from None
        if raw.is_floating_point() or raw.is_complex() or raw.dtype == torch.bool:  # 0.5 ran as display 0
            raise TypeError(
                f"params['display_index'] must hold integers (indices into displays), got dtype {raw.dtype}"
            )
        idx = raw.to(device=rgb.device, dtype=torch.long)
        if idx.shape != rgb.shape[:1]:
            raise ValueError(
                f"params['display_index'] must be (B,) with B = {rgb.shape[0]}, got shape {tuple(idx.shape)}"
            )
        if rgb.shape[0] == 0:  # an empty batch: the identity display's (empty) radiance
            return self.layers[0](rgb)
        out = None
        for k in torch.unique(idx).tolist():
            if not 0 <= k < len(self.layers):
                raise ValueError(f"params['display_index'] must lie in 0..{len(self.layers) - 1}, got {k}")
            sel = torch.nonzero(idx == k).flatten()
            rad = self.layers[k](rgb[sel])
            if out is None:
                out = rad.new_zeros((rgb.shape[0],) + rad.shape[1:])
            out = out.index_copy(0, sel, rad)
        return out


class RandomLuminance(_Random):
    r"""Mean luminance drawn log-uniformly: radiance ``(B, L, H, W)`` rescaled per image.

    .. math:: \log_{10} Y_b \sim U(\text{low}, \text{high}), \qquad
              x_b \mapsto x_b\, Y_b / \overline{Y}(x_b), \qquad Y(x) = \sum_\lambda w(\lambda)\, x(\lambda)

    with the luminance weights :math:`w` of :func:`retinatorch.colorimetry.luminance_weights` (buffer
    ``luminance_weights``, cd/m² per photons/(s·sr·m²·nm)).

    Args:
        params: a :class:`RandomLuminanceDefaults` (None: the defaults) holding the defaults of the arguments
            below.
        wavelengths_nm: ``(L,)`` wavelengths of the radiance, nm (360–830 nm).
        log10_range_cd_m2: ``(low, high)`` of log10 of the mean luminance, cd/m², inside [-10, 11] (1e11 cd/m²,
            a hundred times the sun's disk, is the largest mean luminance the displays take).
        p, same_on_batch: as kornia (the identity leaves the image as it is).

    Parameters (returned with ``return_params``): ``mean_luminance_cd_m2 (B,)`` (NaN where not applied),
    ``batch_prob (B,)``, on this layer's device. Replayed values must be finite, > 0 and <= 1e11 cd/m² where
    ``batch_prob`` is True.

    Raises:
        ValueError: a range outside [-10, 11]; in ``forward``, radiance that is not finite, not ``(B, L, H, W)``
            with this layer's L, or whose mean luminance is <= 0 (or too small for its dtype) where the
            augmentation applies; replayed parameters of the wrong shape or values.

    Shape:
        ``(B, L, H, W)`` photons/(s·sr·m²·nm) -> same.

    Example:
        >>> import torch, retinatorch as rt
        >>> aug = RandomLuminance(wavelengths_nm=rt.wavelengths_nm(400, 700, 50), log10_range_cd_m2=(2.0, 2.0))
        >>> y = aug(torch.full((1, 7, 4, 4), 1e15, dtype=torch.float64))
        >>> round(float(rt.luminance_cd_m2(y, aug.wavelengths_nm).mean()), 6)
        100.0
    """

    def __init__(
        self,
        params: RandomLuminanceDefaults | None = None,
        *,
        wavelengths_nm,
        log10_range_cd_m2=None,
        p: float | None = None,
        same_on_batch: bool | None = None,
    ):
        params = _resolve(
            params, RandomLuminanceDefaults, log10_range_cd_m2=log10_range_cd_m2, p=p, same_on_batch=same_on_batch
        )
        super().__init__(params.p, params.same_on_batch)
        self.params = params
        wl = _checks.as_tensor(wavelengths_nm, "wavelengths_nm", dtype=torch.float64).clone()  # never the caller's
        self.register_buffer("wavelengths_nm", wl)
        self.register_buffer("luminance_weights", luminance_weights(wl))
        self.log10_range = _range(params.log10_range_cd_m2, "log10_range_cd_m2")
        lo, hi = self.log10_range
        if not (LOG10_LUMINANCE_LIMITS[0] <= lo and hi <= LOG10_LUMINANCE_LIMITS[1]):
            raise ValueError(
                f"log10_range_cd_m2 must lie in [{LOG10_LUMINANCE_LIMITS[0]:g}, {LOG10_LUMINANCE_LIMITS[1]:g}] "
                f"(1e-10 to 1e11 cd/m²: the largest is a hundred times the sun's disk), "
                f"got {params.log10_range_cd_m2!r}"
            )

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # retinatorch 0.1 kept no luminance weights: they follow from the saved wavelengths
        key = prefix + "luminance_weights"
        if key not in state_dict and prefix + "wavelengths_nm" in state_dict:
            state_dict[key] = luminance_weights(state_dict[prefix + "wavelengths_nm"].to(torch.float64))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def generate_parameters(self, batch_size: int, generator: torch.Generator | None = None) -> dict:
        """Per-sample mean luminances, drawn on this layer's device with ``generator`` (which must live there)."""
        dev = self._generator_device(generator)
        lo, hi = self.log10_range
        u = self._draw(
            batch_size, lambda n: lo + (hi - lo) * torch.rand(n, generator=generator, dtype=torch.float64, device=dev)
        )
        keep = self._batch_prob(batch_size, generator, dev)
        return {
            "mean_luminance_cd_m2": torch.where(keep, 10.0**u, torch.full_like(u, float("nan"))),
            "batch_prob": keep,
        }

    def apply(self, radiance: torch.Tensor, params: dict) -> torch.Tensor:
        """``radiance`` scaled per image to ``params["mean_luminance_cd_m2"]`` where ``params["batch_prob"]``."""
        self._check_input(radiance, "radiance")
        n_wl = self.luminance_weights.numel()
        _checks.check_ndim(radiance, "radiance", 4, f"(B, {n_wl}, H, W)")
        if radiance.shape[1] != n_wl:
            raise ValueError(
                f"radiance must have {n_wl} wavelength bands (wavelengths_nm) on dim 1, (B, {n_wl}, H, W), got "
                f"{radiance.shape[1]} (shape {tuple(radiance.shape)})"
            )
        dev, dt, b = radiance.device, radiance.dtype, radiance.shape[0]
        target = _batch_param(params, "mean_luminance_cd_m2", b, dev, torch.float64)
        keep = _batch_param(params, "batch_prob", b, dev, torch.bool)
        # the scale in float64 (a float32 mean luminance of ~1e-34 cd/m² would give an infinite scale); NaN
        # targets where not applied are replaced before the division, so they give no NaN gradient either
        w = self.luminance_weights.to(device=dev, dtype=torch.float64)
        mean_y = torch.tensordot(radiance.mean(dim=(-2, -1)).to(torch.float64), w, dims=([1], [0]))  # (B,) cd/m²
        target = torch.where(keep, target, torch.ones_like(target))
        safe_y = torch.where(keep, mean_y.clamp(min=torch.finfo(torch.float64).tiny), torch.ones_like(mean_y))
        scale = torch.where(keep, target / safe_y, torch.ones_like(mean_y))
        if _checks.input_checks_enabled():
            self._check_scale(radiance, mean_y, target, keep, scale)
        return radiance * scale.to(dt).reshape(-1, 1, 1, 1)

    @staticmethod
    def _check_scale(radiance, mean_y, target, keep, scale) -> None:
        """Raise for non-finite radiance, bad replayed targets, non-positive mean luminances or a scale that
        overflows the radiance's dtype (the values checked are ``(B,)``: one pass, one synchronisation)."""
        if not bool(torch.isfinite(mean_y).all()):
            _checks.check_finite(radiance, "radiance")  # names the NaN and inf counts
            raise ValueError(
                f"radiance's mean luminance overflows {radiance.dtype} (radiance up to "
                f"{float(radiance.abs().max()):.3g}): pass it in float64"
            )
        bad = keep & ~(torch.isfinite(target) & (target > 0) & (target <= MAX_MEAN_LUMINANCE_CD_M2))
        if bool(bad.any()):
            raise ValueError(
                f"params['mean_luminance_cd_m2'] must be finite, > 0 and <= {MAX_MEAN_LUMINANCE_CD_M2:g} cd/m² where "
                f"batch_prob is True, got {target[bad].tolist()} at {torch.nonzero(bad).flatten().tolist()}"
            )
        dark = keep & (mean_y <= 0)
        if bool(dark.any()):
            raise ValueError(
                f"radiance: images {torch.nonzero(dark).flatten().tolist()} have non-positive mean luminance (min "
                f"{float(mean_y[dark].min()):.6g} cd/m²): they cannot be scaled to a mean luminance (pass p=0 for "
                "them, or positive radiance)"
            )
        big = keep & ~(scale.abs() <= torch.finfo(radiance.dtype).max)
        if bool(big.any()):
            i = torch.nonzero(big).flatten().tolist()
            raise ValueError(
                f"radiance: images {i} (mean luminance {float(mean_y[big].min()):.3g} cd/m²) are too dark to scale to "
                f"{float(target[big].max()):.3g} cd/m² in {radiance.dtype}: pass them in float64"
            )


def noise_generator(generator, sampler: ConeMosaicSampling):
    """The generator of ``sampler``'s photon noise: seeded by one draw from ``generator`` before any parameter is
    drawn, so one seed gives one output, noise included, and a replay with the same seed and the returned
    parameters is exact. None stays None; a noise-free sampler gets ``generator`` itself (nothing is drawn)."""
    if generator is None or sampler.noise == "none":
        return generator
    seed = int(torch.randint(0, 2**62, (1,), generator=generator, device=generator.device))
    return torch.Generator(device=generator.device).manual_seed(seed)


class RandomFixation(_Random):
    """Random mosaic placement: irradiance ``(B, L, H, W)`` -> excitations ``(B, N)`` with a per-sample offset
    uniform in a disk of ``max_offset_deg``; videos ``(B, T, L, H, W)`` with ``eye_movements`` (a
    :class:`FixationalEyeMovements`) get a drift/microsaccade path per sample at ``sample_time_s`` steps,
    offset like a still image.

    Args:
        sampler: the :class:`ConeMosaicSampling` that samples the irradiance (its buffers set the device).
        params: a :class:`RandomFixationDefaults` (None: the defaults) holding the defaults of the arguments
            below.
        max_offset_deg: radius of the disk of offsets, degrees.
        eye_movements: paths for videos (None: videos are offset only).
        sample_time_s: time between video frames, s (a whole number of ``eye_movements.step_s``).
        p, same_on_batch: as kornia (the identity is the sampler at its own placement).

    Noise: a noisy sampler (``noise != "none"``) draws its noise from a generator seeded by the first draw
    from ``generator`` (before the parameters), so one seed gives one output, noise included, and
    ``forward(x, params=p, generator=<same seed>)`` replays ``p``'s output exactly. Without a generator the
    noise comes from torch's default generator.

    Parameters (returned with ``return_params``): ``offset_deg (B, 2)``, ``path_deg (B, T, 2)`` for videos,
    ``batch_prob (B,)``, float64 (bool) on the sampler's device.

    Shape:
        ``(B, L, H, W)`` -> ``(B, N)``; ``(B, T, L, H, W)`` -> ``(B, T, N)``.

    Example:
        >>> import torch, retinatorch as rt
        >>> wl = rt.wavelengths_nm(400, 700, 100)
        >>> m = rt.ConeMosaic.generate(size_deg=0.1, center_deg=(1.0, 0.0))
        >>> s = rt.ConeMosaicSampling(m, wavelengths_nm=wl, pixel_size_deg=1 / 60, image_size=(20, 20))
        >>> aug = RandomFixation(s, max_offset_deg=0.05)
        >>> aug(torch.ones(2, 4, 20, 20), generator=torch.Generator().manual_seed(0)).shape == (2, m.n_cones)
        True
    """

    def __init__(
        self,
        sampler: ConeMosaicSampling,
        params: RandomFixationDefaults | None = None,
        *,
        max_offset_deg: float | None = None,
        eye_movements: FixationalEyeMovements | None = None,
        sample_time_s: float | None = None,
        p: float | None = None,
        same_on_batch: bool | None = None,
    ):
        params = _resolve(
            params,
            RandomFixationDefaults,
            max_offset_deg=max_offset_deg,
            eye_movements=eye_movements,
            sample_time_s=sample_time_s,
            p=p,
            same_on_batch=same_on_batch,
        )
        super().__init__(params.p, params.same_on_batch)
        if not isinstance(sampler, ConeMosaicSampling):
            raise TypeError(f"sampler must be a ConeMosaicSampling, got {type(sampler).__name__}")
        if params.eye_movements is not None and not isinstance(params.eye_movements, FixationalEyeMovements):
            raise TypeError(
                f"eye_movements must be a FixationalEyeMovements or None, got {type(params.eye_movements).__name__}"
            )
        self.params = params
        self.sampler = sampler
        self.max_offset_deg = float(params.max_offset_deg)
        if not (self.max_offset_deg >= 0 and math.isfinite(self.max_offset_deg)):
            raise ValueError(f"max_offset_deg must be finite and >= 0, got {params.max_offset_deg}")
        self.eye_movements = params.eye_movements
        self.sample_time_s = _checks.check_positive_scalar(params.sample_time_s, "sample_time_s")

    def generate_parameters(
        self, batch_size: int, generator: torch.Generator | None = None, frames: int | None = None
    ) -> dict:
        """Per-sample offsets (and paths for ``frames`` video frames), drawn on the sampler's device with
        ``generator`` (which must live there)."""
        dev = self._generator_device(generator)
        f64 = dict(dtype=torch.float64, device=dev)

        def disk(n):
            r = self.max_offset_deg * torch.rand(n, generator=generator, **f64).sqrt()
            a = 2 * math.pi * torch.rand(n, generator=generator, **f64)
            return torch.stack([r * torch.cos(a), r * torch.sin(a)], 1)

        offset = self._draw(batch_size, disk)
        keep = self._batch_prob(batch_size, generator, dev)
        offset = torch.where(keep[:, None], offset, torch.zeros_like(offset))
        params = {"offset_deg": offset, "batch_prob": keep}
        if frames is not None:
            em = self.eye_movements
            if em is None or frames == 0:  # (a T = 0 video has no path to draw)
                path = torch.zeros(batch_size, frames, 2, **f64)
            else:
                path = self._draw(
                    batch_size,
                    lambda n: em.sample(
                        n,
                        duration_s=frames * self.sample_time_s,
                        sample_time_s=self.sample_time_s,
                        generator=generator,
                        device=dev,
                    ),
                )
            params["path_deg"] = torch.where(keep[:, None, None], path, torch.zeros_like(path)) + offset[:, None]
        return params

    @_checks.full_precision
    def forward(
        self, x, *, generator: torch.Generator | None = None, params: dict | None = None, return_params: bool = False
    ):
        self._check_input(x, "irradiance")
        self._generator_device(generator)
        noise_gen = noise_generator(generator, self.sampler)  # drawn first: a replay with the same seed is exact
        if params is None:
            params = self.generate_parameters(x.shape[0], generator, frames=x.shape[1] if x.ndim == 5 else None)
        out = self.apply(x, params, generator=noise_gen)
        return (out, params) if return_params else out

    def apply(
        self, irradiance: torch.Tensor, params: dict, *, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Excitations at the placements in ``params``; a noisy sampler draws its noise with ``generator``."""
        self._check_input(irradiance, "irradiance")
        _check_generator(generator, irradiance.device, type(self).__name__)
        key = "path_deg" if irradiance.ndim == 5 else "offset_deg"
        eye = _param(params, key, irradiance.device, irradiance.dtype)
        return self.sampler(irradiance, eye_positions_deg=eye, generator=generator)


def _sd(value, name: str, size: int | None) -> tuple | float:
    """A standard deviation (``size`` None) or ``size`` of them: finite, >= 0."""
    try:
        items = (float(value),) if size is None else tuple(float(v) for v in value)
    except (TypeError, ValueError):
        what = "a number" if size is None else f"{size} numbers (L, M, S)"
        raise TypeError(f"{name} must be {what}, got {value!r}") from None
    if (size is not None and len(items) != size) or not all(math.isfinite(v) and v >= 0 for v in items):
        what = "a finite number >= 0" if size is None else f"{size} finite numbers >= 0 (L, M, S)"
        raise ValueError(f"{name} must be {what}, got {value!r}")
    return items[0] if size is None else items


class RandomObserver(_Random):
    r"""A random individual observer per sample: retinal irradiance ``(B, L, H, W)`` -> cone excitations ``(B, N)``
    of observers with their own lens, macular pigment and photopigments (Asano, Fairchild & Blondé 2016).

    Each observer ``b`` scales the lens (ocular media) density by :math:`s_{	ext{lens},b}`, the macular peak
    density by :math:`s_{	ext{mac},b}` and the L, M, S peak optical densities by :math:`s_{c,b}`, and shifts the
    L, M, S absorbances along the wavelength axis by :math:`\Delta\lambda_{c,b}` (:mod:`retinatorch.observer`),
    with :math:`s = \max(0, 1 + \sigma z)` and :math:`\Delta\lambda = \sigma_\lambda z`, :math:`z \sim N(0, 1)`
    independent (Asano et al.'s Monte-Carlo observers; a density is clipped at -100 %, as theirs):

    .. math:: n_{b,k} = t A_k \sum_\lambda ig(T(\lambda)^{s_{	ext{lens},b} - 1} E_{b,\lambda} * \Pi_kig)(x_k)\,
              q_{b,k}(\lambda)\,\Delta\lambda

    with :math:`T` the lens transmittance the irradiance came through (``optics``' or, without one, the standard
    lens of density 1) and :math:`q_{b,k}` cone k's quantal efficiency with observer b's macular and photopigments
    (:meth:`~retinatorch.ConeMosaicSampling.observer_qe_factors`: per observer, low rank to the sampler's
    ``qe_rank_tolerance``). The lens is a spectral factor, so it commutes with the PSF: applying it here equals
    building the optics with ``lens_density = s_lens`` (tested).

    In the front end (``FrontEndAugmentation(observer=RandomObserverDefaults())``) the same observers enter the
    low-rank path's per-image kernels and coefficients, with the front end's own lens.

    Args:
        sampler: the :class:`ConeMosaicSampling` whose mosaic and pigments the observers vary (its buffers set the
            device); its own pigments are the identity observer's.
        params: a :class:`RandomObserverDefaults` (None: the defaults) holding the defaults of the arguments below.
        optics: the :class:`~retinatorch.WavefrontOptics` that made the irradiance (its lens is scaled); None: the
            standard lens (density 1 on the Stockman, Sharpe & Fach table).
        lens_density_sd: relative standard deviation of the lens density (0.187 = 18.7 %).
        macular_density_sd: relative standard deviation of the macular peak density.
        photopigment_density_sd: relative standard deviations of the L, M, S peak optical densities.
        lambda_max_shift_sd_nm: standard deviations of the L, M, S λmax shifts, nm.
        p, same_on_batch: as kornia (the identity observer is the sampler's own).

    Noise: as :class:`RandomFixation` (a noisy sampler's noise generator is seeded by the first draw from
    ``generator``).

    Parameters (returned with ``return_params``): ``lens_density_scale (B,)``, ``macular_density_scale (B,)``,
    ``photopigment_density_scale (B, 3)``, ``lambda_max_shift_nm (B, 3)``, ``batch_prob (B,)``, float64 (bool) on
    the sampler's device; scales 1 and shifts 0 where not applied.

    Shape:
        ``(B, L, H, W)`` photons/(s·m²·nm) -> ``(B, N)`` R* per integration time; ``(B, T, L, H, W)`` ->
        ``(B, T, N)`` (one observer per video).

    References:
        Asano, Fairchild & Blondé (2016) Individual colorimetric observer model. PLoS ONE 11(2), e0145671,
        doi:10.1371/journal.pone.0145671.

    Example:
        >>> import torch, retinatorch as rt
        >>> wl = rt.wavelengths_nm(400, 700, 20)
        >>> m = rt.ConeMosaic.generate(size_deg=0.1, center_deg=(1.0, 0.0))
        >>> s = rt.ConeMosaicSampling(m, wavelengths_nm=wl, pixel_size_deg=1 / 60, image_size=(20, 20))
        >>> aug = RandomObserver(s)
        >>> g = torch.Generator().manual_seed(0)
        >>> y, params = aug(torch.full((2, 16, 20, 20), 1e15), generator=g, return_params=True)
        >>> y.shape == (2, m.n_cones), params["lambda_max_shift_nm"].shape
        (True, torch.Size([2, 3]))
    """

    PARAMETERS = ("lens_density_scale", "macular_density_scale", "photopigment_density_scale", "lambda_max_shift_nm")

    def __init__(
        self,
        sampler: ConeMosaicSampling,
        params: RandomObserverDefaults | None = None,
        *,
        optics: WavefrontOptics | None = None,
        lens_density_sd: float | None = None,
        macular_density_sd: float | None = None,
        photopigment_density_sd=None,
        lambda_max_shift_sd_nm=None,
        p: float | None = None,
        same_on_batch: bool | None = None,
    ):
        params = _resolve(
            params,
            RandomObserverDefaults,
            lens_density_sd=lens_density_sd,
            macular_density_sd=macular_density_sd,
            photopigment_density_sd=photopigment_density_sd,
            lambda_max_shift_sd_nm=lambda_max_shift_sd_nm,
            p=p,
            same_on_batch=same_on_batch,
        )
        super().__init__(params.p, params.same_on_batch)
        if not isinstance(sampler, ConeMosaicSampling):
            raise TypeError(f"sampler must be a ConeMosaicSampling, got {type(sampler).__name__}")
        if optics is not None:
            if not isinstance(optics, WavefrontOptics):
                raise TypeError(f"optics must be a WavefrontOptics or None, got {type(optics).__name__}")
            wl = sampler.wavelengths_nm
            if optics.wavelengths_nm.shape != wl.shape or not torch.allclose(optics.wavelengths_nm, wl, atol=1e-9):
                raise ValueError("optics and sampler must share their wavelength grid")
        self.params = params
        self.sampler = sampler
        self.optics = optics
        self.lens_density_sd = _sd(params.lens_density_sd, "lens_density_sd", None)
        self.macular_density_sd = _sd(params.macular_density_sd, "macular_density_sd", None)
        self.photopigment_density_sd = _sd(params.photopigment_density_sd, "photopigment_density_sd", 3)
        self.lambda_max_shift_sd_nm = _sd(params.lambda_max_shift_sd_nm, "lambda_max_shift_sd_nm", 3)

    def generate_parameters(self, batch_size: int, generator: torch.Generator | None = None) -> dict:
        """Per-sample observers, drawn on the sampler's device with ``generator`` (which must live there)."""
        dev = self._generator_device(generator)
        f64 = dict(dtype=torch.float64, device=dev)
        sd = torch.tensor(
            [
                self.lens_density_sd,
                self.macular_density_sd,
                *self.photopigment_density_sd,
                *self.lambda_max_shift_sd_nm,
            ],
            **f64,
        )
        z = self._draw(batch_size, lambda n: torch.randn(n, 8, generator=generator, **f64)) * sd
        keep = self._batch_prob(batch_size, generator, dev)
        scales = torch.where(keep[:, None], (1 + z[:, :5]).clamp(min=0), torch.ones_like(z[:, :5]))
        shifts = torch.where(keep[:, None], z[:, 5:], torch.zeros_like(z[:, 5:]))
        return {
            "lens_density_scale": scales[:, 0].contiguous(),
            "macular_density_scale": scales[:, 1].contiguous(),
            "photopigment_density_scale": scales[:, 2:5].contiguous(),
            "lambda_max_shift_nm": shifts.contiguous(),
            "batch_prob": keep,
        }

    def observer_pigments(self, params: dict, batch_size: int | None = None, device=None) -> dict:
        """The observers of ``params`` as the sampler's absolute pigments: ``peak_optical_density (B, 3)``,
        ``macular_peak_density (B,)``, ``lambda_max_shift_nm (B, 3)`` (the sampler's own scaled and shifted; they
        carry its gradient when its pigments are learnable) and ``lens_density_scale (B,)``.

        Raises:
            ValueError: a missing key, wrong shapes (B = ``batch_size`` when given), negative or non-finite values.
        """
        if not isinstance(params, dict):
            raise TypeError(f"params must be a dict from generate_parameters, got {type(params).__name__}")
        s = self.sampler
        dev = s.wavelengths_nm.device if device is None else device
        lens = _param(params, "lens_density_scale", dev, torch.float64)
        b = lens.shape[0] if lens.ndim == 1 else -1
        if batch_size is not None and b != batch_size:
            raise ValueError(
                f"params['lens_density_scale'] must be (B,) with B = {batch_size} (the input's), got shape "
                f"{tuple(lens.shape)}"
            )
        shapes = {
            "lens_density_scale": (b,),
            "macular_density_scale": (b,),
            "photopigment_density_scale": (b, 3),
            "lambda_max_shift_nm": (b, 3),
        }
        values = {}
        for key, shape in shapes.items():
            v = _param(params, key, dev, torch.float64)
            if b < 0 or tuple(v.shape) != shape:
                raise ValueError(f"params[{key!r}] must have shape {shape}, got {tuple(v.shape)}")
            if not bool(torch.isfinite(v).all()):
                raise ValueError(f"params[{key!r}] must be finite")
            if key != "lambda_max_shift_nm" and bool((v < 0).any()):
                raise ValueError(f"params[{key!r}] must be >= 0 (a density scale), got minimum {float(v.min()):g}")
            values[key] = v
        return {
            "peak_optical_density": (
                s.peak_optical_density.to(dev, torch.float64) * values["photopigment_density_scale"]
            ),
            "macular_peak_density": s.macular_peak_density.to(dev, torch.float64) * values["macular_density_scale"],
            "lambda_max_shift_nm": s.lambda_max_shift_nm.to(dev, torch.float64) + values["lambda_max_shift_nm"],
            "lens_density_scale": values["lens_density_scale"],
        }

    def reference_lens_transmittance(self) -> torch.Tensor:
        """``(L,)`` the lens transmittance the irradiance came through: ``optics``' or the standard lens."""
        if self.optics is not None:
            return self.optics.lens_transmittance()
        return lens_transmittance(self.sampler.wavelengths_nm.detach().cpu()).to(self.sampler.wavelengths_nm.device)

    @_checks.full_precision
    def forward(
        self, x, *, generator: torch.Generator | None = None, params: dict | None = None, return_params: bool = False
    ):
        self._check_input(x, "irradiance")
        self._generator_device(generator)
        noise_gen = noise_generator(generator, self.sampler)  # drawn first: a replay with the same seed is exact
        if params is None:
            params = self.generate_parameters(x.shape[0], generator)
        out = self.apply(x, params, generator=noise_gen)
        return (out, params) if return_params else out

    def apply(
        self, irradiance: torch.Tensor, params: dict, *, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Excitations of the observers in ``params``; a noisy sampler draws its noise with ``generator``."""
        self._check_input(irradiance, "irradiance")
        _check_generator(generator, irradiance.device, type(self).__name__)
        s = self.sampler
        _checks.check_compute_dtype(irradiance, "irradiance")
        n_wl = s.wavelengths_nm.numel()
        _checks.check_ndim(irradiance, "irradiance", (4, 5), f"(B, {n_wl}, H, W) or (B, T, {n_wl}, H, W)")
        if irradiance.shape[-3] != n_wl:
            raise ValueError(f"irradiance must have {n_wl} wavelength bands, got shape {tuple(irradiance.shape)}")
        _checks.check_finite(irradiance, "irradiance")
        video = irradiance.ndim == 5
        b = irradiance.shape[0]
        t = irradiance.shape[1] if video else 1
        dev, dt = irradiance.device, irradiance.dtype
        pig = self.observer_pigments(params, b, dev)
        if b == 0:
            empty = irradiance.new_zeros((b, t, s.n_cones) if video else (b, s.n_cones)) + irradiance.sum()
            return empty
        factors = s.observer_qe_factors(
            peak_optical_density=pig["peak_optical_density"],
            macular_peak_density=pig["macular_peak_density"],
            lambda_max_shift_nm=pig["lambda_max_shift_nm"],
        )
        lens = self.reference_lens_transmittance().to(device=dev, dtype=torch.float64)
        lens = lens.clamp(min=torch.finfo(torch.float64).tiny) ** (pig["lens_density_scale"][:, None] - 1)  # (B, L)
        weights = (factors.basis * s.delta_nm.to(dev)) * lens[:, None, None, :]  # (B, 3, R, L)
        x = irradiance.reshape(b * t, *irradiance.shape[-3:])
        if video:
            weights = weights.repeat_interleave(t, 0)
        reduced = torch.einsum("bcrl,blhw->bcrhw", weights.to(dt), x)
        mean = s.excitations_from_reduced(reduced, frames=(b, t) if video else None, coefficients=factors.coefficients)
        out = s.add_noise(mean, generator)
        return out.reshape(b, t, s.n_cones) if video else out


@dataclass(frozen=True)
class FrontEndAugmentation:
    """Which augmentations :meth:`retinatorch.FrontEnd.human` builds into the front end, each by its defaults
    dataclass (None: that augmentation is off). The default instance turns on all four with their defaults.

    The front end builds the layers on its own wavelength grid, pixel size and sampler (:class:`RandomEye` with
    ``allow_negative_radiance=True``, :class:`RandomDisplay` with ``clip_negative=False``: the front end's path
    is exact for the linear spectra) and applies them in its forward pass while it is in training mode
    (``fe.train()``; ``fe.eval()`` turns them off), on its low-rank path (see :class:`retinatorch.FrontEnd`).

    Attributes:
        display: a :class:`RandomDisplayDefaults`, or None.
        luminance: a :class:`RandomLuminanceDefaults`, or None.
        eye: a :class:`RandomEyeDefaults`, or None.
        fixation: a :class:`RandomFixationDefaults`, or None.
        observer: a :class:`RandomObserverDefaults`, or None (the default: off; its parameters are drawn after the
            other four's, so turning it on leaves their draws as they were).

    Example:
        >>> FrontEndAugmentation(display=None, fixation=None).eye.defocus_range_diopters
        (-0.5, 0.5)
    """

    display: RandomDisplayDefaults | None = field(default_factory=RandomDisplayDefaults)
    luminance: RandomLuminanceDefaults | None = field(default_factory=RandomLuminanceDefaults)
    eye: RandomEyeDefaults | None = field(default_factory=RandomEyeDefaults)
    fixation: RandomFixationDefaults | None = field(default_factory=RandomFixationDefaults)
    observer: RandomObserverDefaults | None = None

    def __post_init__(self):
        for name, cls in (
            ("display", RandomDisplayDefaults),
            ("luminance", RandomLuminanceDefaults),
            ("eye", RandomEyeDefaults),
            ("fixation", RandomFixationDefaults),
            ("observer", RandomObserverDefaults),
        ):
            value = getattr(self, name)
            if value is not None and not isinstance(value, cls):
                raise TypeError(f"FrontEndAugmentation.{name} must be a {cls.__name__} or None, got {value!r}")
