"""Grating stimuli with ISETBioCSFGenerator's defaults and the contrast sensitivity function
(:mod:`retinatorch.psychophysics`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

from .. import _checks
from ..frontend import FrontEnd
from ..spectral import srgb_encode
from .models import _resolve
from .observer import _criterion, threshold

__all__ = ["GratingStimulus", "grating", "encode_linear", "csf", "CSF"]


@dataclass(frozen=True)
class GratingStimulus:
    r"""The grating stimuli of :func:`csf` and :func:`grating`: ISETBioCSFGenerator's ``t_spatialCSF`` defaults.

    Linear intensities :math:`r(\mathbf x) = r_0\,[1 + c\, E(\mathbf x) \cos(2\pi f\,(-x\sin\theta + y\cos\theta)
    + \phi)]` of every primary (an achromatic modulation: each cone's contrast, less the display's ambient, is
    :math:`c` times the pattern), :math:`\mathbf x` the pixel centres in degrees from the image centre (x right,
    y up), then encoded for the display (:func:`encode_linear`).

    ISETBioCSFGenerator's ``t_spatialCSF`` (with ``createGratingScene`` and ``sceGrating``) shows a 0.5° x 0.5°
    scene of 128 pixels, a vertical grating (orientation 90°) in sine phase (90°, so the mean stays that of the
    background at every frequency), a hard disk envelope of radius 1° (``createGratingScene``'s default, so the
    grating fills the 0.5° field), for one 0.1 s frame with a 0.1 s cone integration time, on a 40 cd/m² background
    of chromaticity (0.30, 0.32) on an LCD-Apple display scaled to a 2.1x brighter peak, in the luminance direction
    (L, M, S contrasts equal, its vector normalised to an RMS 0.1), Poisson noise, the ideal observer
    (``rcePoisson``) at 81.606% correct in 2AFC (d′ = 1.2734), frequencies 4, 8, 16 and 32 c/deg. The field, pixel
    count, luminance and integration time are the front end's (``FrontEnd.human(image_size=128,
    field_of_view_deg=0.5, mean_luminance_cd_m2=40.0, integration_time_s=0.1)``); the rest are these fields.
    ``t_spatialCSF``'s contrast is the length of the LMS contrast vector, :math:`\sqrt3\,c` in these terms.

    Attributes:
        background_linear: :math:`r_0`, the background's linear intensity of every primary (0.5: mid grey, at
            which a contrast of 1 stays in gamut; ISETBio's 1/2.1 = 0.476).
        orientation_deg: :math:`\theta` (90: vertical bars, the luminance varying along x).
        spatial_phase_deg: :math:`\phi` (90: sine phase).
        envelope: ``"disk"`` (1 inside ``envelope_radius_deg``, 0 outside), ``"gaussian"`` (ISETBio's ``"soft"``,
            :math:`e^{-(x^2 + y^2)/2\sigma^2}` with :math:`\sigma` = ``envelope_radius_deg``) or ``"none"``.
        envelope_radius_deg: the envelope's radius (disk) or standard deviation (gaussian), degrees.
        max_contrast: the largest contrast the threshold search tries (1: in gamut at the default background).
    """

    background_linear: float = 0.5
    orientation_deg: float = 90.0
    spatial_phase_deg: float = 90.0
    envelope: str = "disk"
    envelope_radius_deg: float = 1.0
    max_contrast: float = 1.0

    def __post_init__(self):
        b = _checks._real_scalar(self.background_linear, "background_linear")
        if not 0 < b < 1:
            raise ValueError(f"background_linear must lie in (0, 1), got {self.background_linear!r}")
        _checks.check_choice(self.envelope, "envelope", ("disk", "gaussian", "none"))
        _checks.check_positive_scalar(self.envelope_radius_deg, "envelope_radius_deg")
        _checks.check_positive_scalar(self.max_contrast, "max_contrast")
        _checks._real_scalar(self.orientation_deg, "orientation_deg")
        _checks._real_scalar(self.spatial_phase_deg, "spatial_phase_deg")


STIMULUS = GratingStimulus()


def encode_linear(display, linear: torch.Tensor) -> torch.Tensor:
    """Linear primary intensities ``(B, P, H, W)`` in [0, 1] -> the digital values a display decodes to them.

    The inverse of :meth:`~retinatorch.DisplayToSpectral.linear_intensities`: the sRGB encoding for the natural
    display (``srgb_transfer``), else the inverse of the piecewise-linear gamma table, per primary (differentiable
    in the intensities; exact up to round-off where the table is strictly increasing).

    Raises:
        ValueError: intensities outside [0, 1] (out of the display's gamut), or a display that rounds to its DAC
            levels (``dac_quantization``), whose contrast is not continuous.
    """
    _checks.check_tensor(linear, "linear")
    if _checks.input_checks_enabled() and linear.numel():
        lo, hi = float(linear.detach().min()), float(linear.detach().max())
        if lo < 0 or hi > 1:
            raise ValueError(
                f"linear intensities must lie in [0, 1] (the display's gamut), got [{lo:.4g}, {hi:.4g}]: lower the "
                "contrast or move the background"
            )
    if display.dac_quantization:
        raise ValueError("the display rounds to its DAC levels (dac_quantization=True): contrast is not continuous")
    if display.srgb_transfer:
        return srgb_encode(linear)
    g = display.gamma.to(dtype=linear.dtype, device=linear.device)  # (N, P) level -> intensity
    n = g.shape[0]
    out = []
    for p in range(linear.shape[1]):
        table = g[:, p].contiguous()
        x = linear[:, p].contiguous()
        i = torch.searchsorted(table, x.detach()).clamp(1, n - 1)
        g0, g1 = table[i - 1], table[i]
        frac = (x - g0) / (g1 - g0).clamp(min=torch.finfo(x.dtype).tiny)
        out.append(((i - 1).to(x.dtype) + frac.clamp(0, 1)) / (n - 1))
    return torch.stack(out, 1)


def _geometry(fe: FrontEnd):
    s = fe.sampler
    if fe.image_size is None:
        raise ValueError("the front end has no fixed image size: build it with image_size= (FrontEnd.human does)")
    return tuple(fe.image_size), float(s.pixel_size_deg)


def grating(fe: FrontEnd, spatial_frequency_cpd, contrast, *, stimulus: GratingStimulus | None = None) -> torch.Tensor:
    r"""Gratings on ``fe``'s display and pixel grid (:class:`GratingStimulus`), one per (frequency, contrast) pair.

    Args:
        fe: the front end (its display, image size and pixel size).
        spatial_frequency_cpd: ``(K,)`` (or scalar) cycles per degree, >= 0 and at most the pixel grid's Nyquist
            frequency :math:`1/(2a)`.
        contrast: ``(K,)`` (or scalar) Michelson contrast of the linear intensities (0: the background), a
            tensor for gradients.
        stimulus: the settings (None: :class:`GratingStimulus`).

    Returns:
        ``(K, P, H, W)`` digital values, in ``contrast``'s dtype (float64 for non-tensors).

    Example:
        >>> import retinatorch as rt
        >>> wl = rt.wavelengths_nm(400, 700, 50)
        >>> fe = rt.FrontEnd.human(image_size=16, field_of_view_deg=0.25, wavelengths_nm=wl, eccentricity_varying=False)
        >>> grating(fe, [4.0, 8.0], [0.0, 0.1]).shape
        torch.Size([2, 3, 16, 16])
    """
    stimulus = STIMULUS if stimulus is None else stimulus
    if not isinstance(stimulus, GratingStimulus):
        raise TypeError(f"stimulus must be a GratingStimulus or None, got {type(stimulus).__name__}")
    if not isinstance(fe, FrontEnd):
        raise TypeError(f"fe must be a FrontEnd, got {type(fe).__name__}")
    c = contrast if isinstance(contrast, torch.Tensor) else torch.as_tensor(contrast, dtype=torch.float64)
    dtype = c.dtype if c.is_floating_point() else torch.float64
    f = torch.as_tensor(spatial_frequency_cpd, dtype=dtype).reshape(-1)
    c = c.to(dtype).reshape(-1)
    (h, w), a = _geometry(fe)
    _check_frequencies(f, a, "spatial_frequency_cpd", allow_zero=True)
    if c.numel() != f.numel() and 1 not in (c.numel(), f.numel()):
        raise ValueError(f"spatial_frequency_cpd ({f.numel()}) and contrast ({c.numel()}) must have equal sizes or 1")
    k = max(c.numel(), f.numel())
    f, c = f.expand(k), c.expand(k)
    dev = fe.display.spd_quanta.device
    x = (torch.arange(w, dtype=dtype, device=dev) - (w - 1) / 2) * a
    y = ((h - 1) / 2 - torch.arange(h, dtype=dtype, device=dev)) * a
    yy, xx = torch.meshgrid(y, x, indexing="ij")
    th, ph = math.radians(stimulus.orientation_deg), math.radians(stimulus.spatial_phase_deg)
    u = -xx * math.sin(th) + yy * math.cos(th)
    pattern = torch.cos(2 * math.pi * f.to(dev)[:, None, None] * u + ph)  # (K, H, W)
    r2 = xx * xx + yy * yy
    if stimulus.envelope == "disk":
        env = (r2.sqrt() < stimulus.envelope_radius_deg).to(dtype)
    elif stimulus.envelope == "gaussian":
        env = torch.exp(-r2 / (2 * stimulus.envelope_radius_deg**2))
    else:
        env = torch.ones_like(r2)
    lin = stimulus.background_linear * (1 + c.to(dev)[:, None, None] * pattern * env)
    lin = lin[:, None].expand(k, fe.display.n_primaries, h, w)
    return encode_linear(fe.display, lin)


def _check_frequencies(f: torch.Tensor, pixel_deg: float, name: str, allow_zero: bool = False) -> None:
    if f.ndim != 1 or not bool(torch.isfinite(f).all()):
        raise ValueError(f"{name} must be a 1-D sequence of finite frequencies (c/deg), got {f.tolist()}")
    low = (f < 0) if allow_zero else (f <= 0)
    if bool(low.any()):
        raise ValueError(f"{name} must be {'>= 0' if allow_zero else '> 0'} cycles per degree, got {f[low].tolist()}")
    nyquist = 1 / (2 * pixel_deg)
    if bool((f > nyquist * (1 + 1e-9)).any()):
        raise ValueError(
            f"{name} {f[f > nyquist].tolist()} c/deg lie above the pixel grid's Nyquist frequency {nyquist:.4g} "
            "c/deg: use smaller pixels (ISETBio keeps at least 10 pixels per cycle)"
        )


class CSF(NamedTuple):
    """:func:`csf`'s result.

    Attributes:
        sensitivity: ``(F,)`` 1 / threshold contrast (0 where no contrast up to ``max_contrast`` reaches the
            criterion).
        threshold_contrast: ``(F,)`` the grating's Michelson contrast (:class:`GratingStimulus`) at the criterion
            d′ against the uniform background (inf where not reached).
        frequencies_cpd: ``(F,)`` c/deg.
        stimulus: the :class:`GratingStimulus`.
        criterion_dprime: the criterion.
        dprime: ``(F,)`` d′ at the thresholds.
        task, noise, observer: descriptions of what the numbers are.
    """

    sensitivity: torch.Tensor
    threshold_contrast: torch.Tensor
    frequencies_cpd: torch.Tensor
    stimulus: GratingStimulus
    criterion_dprime: float
    dprime: torch.Tensor
    task: str
    noise: str
    observer: str


def csf(
    model,
    spatial_frequencies_cpd,
    *,
    stimulus: GratingStimulus | None = None,
    criterion_dprime: float = 1.0,
    criterion_percent_correct: float | None = None,
    noise="poisson",
    form: str = "gaussian-limit",
    method: str = "auto",
    rtol: float = 1e-4,
) -> CSF:
    r"""The ideal observer's contrast sensitivity function: grating detection thresholds at each frequency.

    At each frequency the threshold is the Michelson contrast :math:`c` of a :class:`GratingStimulus` at which d′
    against the uniform background (:math:`c = 0`) reaches the criterion (:func:`threshold`, all frequencies in
    one batch per step); the sensitivity is :math:`1/c`. The task is 2AFC detection, signal known exactly, of the
    ideal observer of the model's responses and noise.

    Args:
        model: a :class:`~retinatorch.FrontEnd`, or a response model with a ``front_end`` (e.g.
            :class:`PhotocurrentResponses`) whose display and pixel grid the gratings are drawn on.
        spatial_frequencies_cpd: ``(F,)`` c/deg, > 0 and at most the pixel grid's Nyquist frequency.
        stimulus: the grating settings (None: :class:`GratingStimulus`, ISETBioCSFGenerator's defaults).
        criterion_dprime: the criterion d′ (> 0; ISETBioCSFGenerator's 81.606% correct in 2AFC is d′ = 1.2734,
            or pass ``criterion_percent_correct=81.606``).
        criterion_percent_correct: instead of ``criterion_dprime``.
        noise, form: as :func:`dprime`.
        method, rtol: as :func:`threshold`.

    Returns:
        :class:`CSF`.

    Raises:
        ValueError: frequencies that are negative, zero, not 1-D or above the Nyquist frequency; a criterion <= 0.
    """
    stimulus = STIMULUS if stimulus is None else stimulus
    if not isinstance(stimulus, GratingStimulus):
        raise TypeError(f"stimulus must be a GratingStimulus or None, got {type(stimulus).__name__}")
    crit = _criterion(criterion_dprime, criterion_percent_correct)
    _, nm, fe, what = _resolve(model, noise)
    if fe is None:
        raise ValueError(
            "csf needs the front end the gratings are shown on: pass a FrontEnd, or a model with front_end"
        )
    f = torch.as_tensor(spatial_frequencies_cpd, dtype=torch.float64)
    f = f.reshape(-1) if f.ndim == 0 else f
    _check_frequencies(f, _geometry(fe)[1], "spatial_frequencies_cpd")

    def make(c):
        return grating(fe, f, c, stimulus=stimulus)

    t = threshold(
        model,
        make,
        criterion_dprime=crit,
        n_stimuli=f.numel(),
        high=stimulus.max_contrast,
        noise=noise,
        form=form,
        method=method,
        rtol=rtol,
    )
    c = t.value
    sens = torch.where(torch.isfinite(c), 1 / c, torch.zeros_like(c))
    return CSF(
        sens,
        c,
        f,
        stimulus,
        crit,
        t.dprime,
        f"2AFC grating detection against the uniform background, signal known exactly, {what}",
        nm.name,
        f"ideal ({form} d')",
    )
