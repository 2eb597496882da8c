r"""Cone photocurrent noise (Angueyra & Rieke 2013; ISETBio ``osAddNoise``).

Additive Gaussian noise, independent of the signal, with one-sided power spectral density

.. math:: S(f) = \sum_i \frac{a_i}{\big(1 + (f/f_i)^2\big)^{n_i}}\ \ \text{pA}^2/\text{Hz},
          \qquad (a, f, n) = (0.16, 55, 4),\ (0.045, 190, 2.5)

Sampling for any step Δt: white noise :math:`w_k \sim N(0, 1)` is shaped in the frequency domain,
:math:`x = \mathrm{IFFT}\big(\mathrm{FFT}(w)\sqrt{S(f)/(2\Delta t)}\big)`, so the one-sided
periodogram :math:`2\Delta t\,|X|^2/T` of the samples estimates :math:`S(f)` up to the Nyquist
frequency and the variance is :math:`\int_0^{1/(2\Delta t)} S\,df` (ISETBio's formula; older
ISETBio versions assumed Δt = 1 ms).

References:
    Angueyra & Rieke (2013) Origin and effect of phototransduction noise in primate cone
    photoreceptors. Nat. Neurosci. 16, 1692, doi:10.1038/nn.3534.
"""

from __future__ import annotations

import torch

from .. import _checks

__all__ = ["noise_psd_pa2_per_hz", "photocurrent_noise", "add_photocurrent_noise", "LORENTZ_TERMS"]

#: (amplitude pA²/Hz, corner frequency Hz, exponent) of each Lorentzian term.
LORENTZ_TERMS = ((0.16, 55.0, 4.0), (0.045, 190.0, 2.5))


def noise_psd_pa2_per_hz(frequency_hz) -> torch.Tensor:
    """One-sided noise PSD (pA²/Hz) at ``frequency_hz`` (module docstring)."""
    f = torch.as_tensor(frequency_hz, dtype=torch.float64)
    return sum(a / (1 + (f / fc) ** 2) ** n for a, fc, n in LORENTZ_TERMS)


def photocurrent_noise(
    shape, *, dt_s: float, generator: torch.Generator | None = None, dtype=torch.float64, device=None, time_dim: int = 1
) -> torch.Tensor:
    """Noise samples (pA) of ``shape`` along ``time_dim`` (e.g. ``(B, T, N)``), spaced ``dt_s``."""
    dt = _checks.check_positive_scalar(dt_s, "dt_s")
    shape = tuple(int(s) for s in shape)
    t = shape[time_dim]
    # drawn where the generator lives (the output's device without one), then moved to the output's device
    draw_device = generator.device if generator is not None else device
    w = torch.randn(shape, generator=generator, dtype=torch.float64, device=draw_device).to(device=device)
    f = torch.fft.rfftfreq(t, d=dt).to(device=device)
    gain = torch.sqrt(noise_psd_pa2_per_hz(f) / (2 * dt))
    view = [1] * len(shape)
    view[time_dim] = f.numel()
    spec = torch.fft.rfft(w, dim=time_dim) * gain.reshape(view)
    return torch.fft.irfft(spec, n=t, dim=time_dim).to(dtype)


def add_photocurrent_noise(
    current: torch.Tensor, *, dt_s: float, generator: torch.Generator | None = None, time_dim: int = 1
) -> torch.Tensor:
    """``current + noise`` (ISETBio ``osAddNoise``); ``current`` ``(B, T, N)`` pA."""
    _checks.check_tensor(current, "current")
    return current + photocurrent_noise(
        current.shape, dt_s=dt_s, generator=generator, dtype=current.dtype, device=current.device, time_dim=time_dim
    )
