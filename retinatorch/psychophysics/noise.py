"""Noise models of the computational observer: d′ between two mean responses, samples, the ideal decision
variable (:mod:`retinatorch.psychophysics`)."""

from __future__ import annotations

from typing import Callable

import torch

from .. import _checks

__all__ = ["NoiseModel", "PoissonNoise", "GaussianNoise", "StationaryGaussianNoise", "POISSON_FORMS"]

#: The d′ forms under Poisson noise (:mod:`retinatorch.psychophysics`).
POISSON_FORMS = ("gaussian-limit", "likelihood-ratio", "j-divergence")


class NoiseModel:
    """The noise of a response model: d′ between two mean responses, samples, and the ideal decision variable.

    Subclasses implement :meth:`dprime` ``(mu_a, mu_b) -> (B,)``, :meth:`sample` ``(mu, generator) -> mu``'s
    shape and :meth:`log_likelihood_ratio` ``(x, mu_a, mu_b) -> (S,)`` (the log likelihood ratio of ``b`` over
    ``a`` of samples ``x`` ``(S, ...)``, ``mu`` of the response shape). ``name`` says which noise it is.
    """

    name = "noise"

    def dprime(self, mu_a: torch.Tensor, mu_b: torch.Tensor, *, form: str = "gaussian-limit") -> torch.Tensor:
        raise NotImplementedError

    def sample(self, mu: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        raise NotImplementedError

    def log_likelihood_ratio(self, x: torch.Tensor, mu_a: torch.Tensor, mu_b: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


def _flat(t: torch.Tensor) -> torch.Tensor:
    return t.reshape(t.shape[0], -1)


class PoissonNoise(NoiseModel):
    """Independent Poisson counts with the mean responses as rates (photon noise of excitations).

    ``dprime`` takes ``form`` in :data:`POISSON_FORMS` (:mod:`retinatorch.psychophysics`); ``log_likelihood_ratio``
    is the exact :math:`\\sum_k n_k \\ln(\\mu_{b,k}/\\mu_{a,k}) - (\\mu_{b,k} - \\mu_{a,k})`.
    """

    name = "Poisson"

    def dprime(self, mu_a, mu_b, *, form: str = "gaussian-limit") -> torch.Tensor:
        _checks.check_choice(form, "form", POISSON_FORMS)
        a, b = _flat(mu_a), _flat(mu_b)
        if _checks.input_checks_enabled() and bool(((a < 0) | (b < 0)).any()):
            raise ValueError("Poisson noise needs mean responses >= 0 (counts), got a negative mean")
        diff = b - a
        if form == "gaussian-limit":
            var = (a + b) / 2
            # a response that is 0 in both stimuli carries no information (0/0 taken as 0)
            return torch.sqrt(torch.where(var > 0, diff * diff / var.clamp(min=torch.finfo(var.dtype).tiny), 0).sum(1))
        tiny = torch.finfo(a.dtype).tiny
        log_ratio = torch.log(b.clamp(min=tiny)) - torch.log(a.clamp(min=tiny))
        j = (diff * log_ratio).sum(1)
        if form == "j-divergence":
            return torch.sqrt(j.clamp(min=0))
        var = 0.5 * ((a + b) * log_ratio * log_ratio).sum(1)
        return torch.where(var > 0, j / torch.sqrt(var.clamp(min=tiny)), torch.zeros_like(j))

    def sample(self, mu, generator=None) -> torch.Tensor:
        return torch.poisson(mu.detach().clamp(min=0), generator=generator)

    def log_likelihood_ratio(self, x, mu_a, mu_b) -> torch.Tensor:
        tiny = torch.finfo(mu_a.dtype).tiny
        w = (torch.log(mu_b.clamp(min=tiny)) - torch.log(mu_a.clamp(min=tiny))).reshape(-1)
        return _flat(x) @ w - (mu_b - mu_a).sum()


class GaussianNoise(NoiseModel):
    r"""Independent Gaussian noise: a fixed standard deviation ``sigma`` (ISETBio's ``nreNoisyInstancesGaussian``)
    or a ``variance`` function of the mean (e.g. ``lambda m: m``: the front end's Gaussian photon-noise surrogate).

    d′ is the Gaussian-limit form with the mean of the two variances,
    :math:`d'^2 = \sum_k (\mu_{b,k} - \mu_{a,k})^2 / \big((\sigma^2_{a,k} + \sigma^2_{b,k})/2\big)`, exact for a
    fixed ``sigma``; ``log_likelihood_ratio`` is the exact Gaussian one (quadratic where the variances differ).

    Args:
        sigma: the standard deviation, in the responses' units (scalar or broadcasting to a response).
        variance: a function ``mean -> variance`` (same shape), instead of ``sigma``.
    """

    def __init__(self, *, sigma=None, variance: Callable | None = None):
        if (sigma is None) == (variance is None):
            raise ValueError(
                "GaussianNoise takes exactly one of sigma= (a standard deviation) or variance= (a function)"
            )
        if sigma is not None:
            s = torch.as_tensor(sigma, dtype=torch.float64)
            if not bool(torch.isfinite(s).all()) or bool((s <= 0).any()):
                raise ValueError(f"sigma must be positive and finite, got {sigma!r}")
        elif not callable(variance):
            raise TypeError(f"variance must be a function of the mean, got {type(variance).__name__}")
        self.sigma, self.variance = sigma, variance
        self.name = f"Gaussian (sigma {sigma})" if sigma is not None else "Gaussian (variance of the mean)"

    def _var(self, mu: torch.Tensor) -> torch.Tensor:
        if self.sigma is not None:
            s = torch.as_tensor(self.sigma, dtype=mu.dtype, device=mu.device)
            return (s * s).expand_as(mu) if s.ndim == 0 else (s * s).broadcast_to(mu.shape)
        v = self.variance(mu)
        if not isinstance(v, torch.Tensor) or v.shape != mu.shape:
            raise ValueError(f"variance(mean) must return a tensor of the mean's shape {tuple(mu.shape)}")
        return v

    def dprime(self, mu_a, mu_b, *, form: str = "gaussian-limit") -> torch.Tensor:
        _checks.check_choice(form, "form", ("gaussian-limit",))
        var = (_flat(self._var(mu_a)) + _flat(self._var(mu_b))) / 2
        diff = _flat(mu_b) - _flat(mu_a)
        return torch.sqrt(torch.where(var > 0, diff * diff / var.clamp(min=torch.finfo(var.dtype).tiny), 0).sum(1))

    def sample(self, mu, generator=None) -> torch.Tensor:
        mu = mu.detach()
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        return mu + self._var(mu).clamp(min=0).sqrt() * eps

    def log_likelihood_ratio(self, x, mu_a, mu_b) -> torch.Tensor:
        va, vb = self._var(mu_a).reshape(-1), self._var(mu_b).reshape(-1)
        xa, xb = _flat(x) - mu_a.reshape(-1), _flat(x) - mu_b.reshape(-1)
        return (xa * xa / (2 * va) - xb * xb / (2 * vb)).sum(1) + 0.5 * torch.log(va / vb).sum()


class StationaryGaussianNoise(NoiseModel):
    r"""Gaussian noise stationary in time, independent across responses: time series ``(B, T, N)`` whose noise
    along T (circular) has covariance eigenvalues ``eigenvalues`` ``(T//2 + 1, N)`` at the ``rfft`` frequencies.

    .. math:: d'^2 = \sum_n \frac1T \sum_{j=0}^{T-1} \frac{|\Delta\tilde\mu_{j,n}|^2}{\lambda_{j,n}}

    (:math:`\Delta\tilde\mu` the DFT of :math:`\mu_b - \mu_a` along time), the exact d′ of a circulant Gaussian;
    the ideal decision variable is the whitened template :math:`(x - \bar\mu)^\top C^{-1} (\mu_b - \mu_a)`.
    :class:`PhotocurrentResponses` builds one for the photocurrents.
    """

    name = "stationary Gaussian"

    def __init__(self, eigenvalues: torch.Tensor, n_time: int, name: str | None = None):
        ev = _checks.check_tensor(eigenvalues, "eigenvalues")
        if ev.ndim != 2 or ev.shape[0] != n_time // 2 + 1:
            raise ValueError(f"eigenvalues must be (T//2 + 1, N) = ({n_time // 2 + 1}, N), got {tuple(ev.shape)}")
        if not bool(torch.isfinite(ev).all()) or bool((ev <= 0).any()):
            raise ValueError("eigenvalues must be positive and finite")
        self.eigenvalues, self.n_time = ev, int(n_time)
        if name is not None:
            self.name = name

    def _weights(self, dtype, device) -> torch.Tensor:
        t = self.n_time
        w = torch.full((t // 2 + 1,), 2.0, dtype=dtype, device=device)
        w[0] = 1.0
        if t % 2 == 0:
            w[-1] = 1.0
        return w[:, None] / (t * self.eigenvalues.to(dtype=dtype, device=device))

    def _check(self, mu: torch.Tensor, name: str) -> None:
        if mu.shape[-2:] != (self.n_time, self.eigenvalues.shape[1]):
            raise ValueError(
                f"{name} must be (B, T, N) = (B, {self.n_time}, {self.eigenvalues.shape[1]}) time series, got "
                f"{tuple(mu.shape)}"
            )

    def dprime(self, mu_a, mu_b, *, form: str = "gaussian-limit") -> torch.Tensor:
        _checks.check_choice(form, "form", ("gaussian-limit",))
        self._check(mu_a, "mu_a")
        self._check(mu_b, "mu_b")
        spec = torch.fft.rfft(mu_b - mu_a, dim=-2)
        d2 = ((spec.real**2 + spec.imag**2) * self._weights(mu_a.dtype, mu_a.device)).sum((-2, -1))
        return torch.sqrt(d2)

    def sample(self, mu, generator=None) -> torch.Tensor:
        self._check(mu, "mu")
        mu = mu.detach()
        draw = generator.device if generator is not None else mu.device
        w = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=draw).to(mu.device)
        gain = self.eigenvalues.to(dtype=mu.dtype, device=mu.device).sqrt()
        return mu + torch.fft.irfft(torch.fft.rfft(w, dim=-2) * gain, n=self.n_time, dim=-2)

    def log_likelihood_ratio(self, x, mu_a, mu_b) -> torch.Tensor:
        self._check(x, "x")
        dspec = torch.fft.rfft((mu_b - mu_a).reshape(self.n_time, -1), dim=0)
        xspec = torch.fft.rfft(x - (mu_a + mu_b).reshape(1, self.n_time, -1) / 2, dim=-2)
        prod = xspec.real * dspec.real + xspec.imag * dspec.imag
        return (prod * self._weights(x.dtype, x.device)).sum((-2, -1))
