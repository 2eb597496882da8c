"""Noise models of the computational observer: d′ between two mean responses, samples, the ideal decision
variable (:mod:`retinatorch.psychophysics`)."""

from __future__ import annotations

import math
from typing import Callable

import torch

from .. import _checks

__all__ = [
    "NoiseModel",
    "PoissonNoise",
    "GaussianNoise",
    "StationaryGaussianNoise",
    "LinearPoissonNoise",
    "POISSON_FORMS",
    "LINEAR_NOISE_MAX_RESPONSES",
]

#: The d′ forms under Poisson noise (:mod:`retinatorch.psychophysics`).
POISSON_FORMS = ("gaussian-limit", "likelihood-ratio", "j-divergence")


class NoiseModel:
    """The noise of a response model: d′ between two mean responses, samples, and the ideal decision variable.

    Subclasses implement :meth:`dprime` ``(mu_a, mu_b) -> (B,)``, :meth:`sample` ``(mu, generator) -> mu``'s
    shape and :meth:`log_likelihood_ratio` ``(x, mu_a, mu_b) -> (S,)`` (the log likelihood ratio of ``b`` over
    ``a`` of samples ``x`` ``(S, ...)``, ``mu`` of the response shape). ``name`` says which noise it is.
    :meth:`response_mean` maps the means the observer knows to the mean of the noisy responses it sees: the means
    themselves for every noise but :class:`LinearPoissonNoise`, whose means are the cones' rates.
    """

    name = "noise"

    def response_mean(self, mu: torch.Tensor) -> torch.Tensor:
        """The mean of the noisy responses (``sample``'s) of means ``mu``: ``mu`` itself."""
        return mu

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


#: The most responses (M) or cones (N) :class:`LinearPoissonNoise` handles: it works with the dense (M, N) weights and
#: one min(M, N)² covariance per stimulus pair (8192: 512 MiB per float64 matrix).
LINEAR_NOISE_MAX_RESPONSES = 8192


class LinearPoissonNoise(NoiseModel):
    r"""The cones' Poisson noise carried through a linear layer, plus optional additive Gaussian noise.

    The observer sees :math:`r = W n + \sigma\varepsilon`, :math:`n_k \sim \text{Poisson}(\mu_k)` the cones' counts,
    :math:`W` ``(M, N)`` the layer's linear map (e.g. the midget RGCs' centre minus surround,
    :class:`~retinatorch.psychophysics.MidgetRGCResponses`), :math:`\varepsilon \sim N(0, I_M)`. The means this
    noise takes (``mu_a``, ``mu_b``, ``(B, N)``) are the **cones'** rates, the parameters of the responses' law;
    :meth:`response_mean` gives the responses' mean :math:`W\mu` ``(B, M)``. The covariance is
    :math:`\Sigma = W\,\mathrm{diag}(\mu)\,W^\top + \sigma^2 I`, and d′ is the Gaussian-limit form of the cones'
    (:class:`PoissonNoise`) with the covariance at the pair's mean :math:`\bar\mu = (\mu_a + \mu_b)/2`:

    .. math:: d'^2 = \Delta r^\top \bar\Sigma^{+} \Delta r, \qquad \Delta r = W(\mu_b - \mu_a),
              \quad \bar\Sigma = W\,\mathrm{diag}(\bar\mu)\,W^\top + \sigma^2 I.

    With :math:`A = W\,\mathrm{diag}(\bar\mu)^{1/2}` and :math:`z = \mathrm{diag}(\bar\mu)^{-1/2}\,\Delta\mu` (0 where
    :math:`\bar\mu = 0`: such a cone carries nothing), :math:`\Delta r = Az` and
    :math:`d'^2 = z^\top A^\top(AA^\top + \sigma^2 I)^{+}Az`. Computed on the smaller side (Cholesky):

    * :math:`\sigma > 0`: :math:`\bar\Sigma` is positive definite; :math:`d'^2 = \Delta r^\top\bar\Sigma^{-1}\Delta r`
      (:math:`M \le N`) or, by the push-through identity, :math:`z^\top (A^\top A + \sigma^2 I)^{-1} A^\top A z`
      (:math:`M > N`): the same number.
    * :math:`\sigma = 0` and :math:`W` injective (rank N; checked once per instance from the eigenvalues of
      :math:`W^\top W`): :math:`A^\top(AA^\top)^{+}A` is the identity, so :math:`d'^2 = \|z\|^2 = \sum_k
      \Delta\mu_k^2/\bar\mu_k`, **the cones' d′ exactly**: a linear, injective map loses nothing, and the
      ideal observer of its outputs is the cones' (the data-processing inequality, met with equality). The ON and
      OFF midget mosaics of the fovea (one cone per centre, M = 2N) are such a map; :math:`\bar\Sigma` is then
      singular (rank N), and the pseudo-inverse on its column space is what this computes.
    * :math:`\sigma = 0` and :math:`W` not injective (e.g. fewer cells than cones, where centres converge): the
      pseudo-inverse, from the eigendecomposition of the smaller Gram matrix (eigenvalues below
      :math:`\max(M, N)\,\epsilon\,\lambda_\max` dropped): :math:`d'` is then at most the cones'. Its gradient
      is not defined where the retained eigenvalues are repeated: give ``sigma > 0`` to train on it.

    Adding :math:`\sigma > 0` lowers d′ strictly below the :math:`\sigma = 0` value (wherever that is > 0).
    ``poisson=False`` drops the cones' noise: :math:`\bar\Sigma = \sigma^2 I`, :math:`d' = \|W\Delta\mu\|/\sigma`
    (ISETBio's ``nreNoisyInstancesGaussian`` on the layer's outputs), exact.

    The ideal observer of :func:`~retinatorch.psychophysics.percent_correct_2afc` (``log_likelihood_ratio``) is
    the Gaussian one, the linear discriminant :math:`(x - W\bar\mu)^\top \bar\Sigma^{+} \Delta r` (the exact
    likelihood of :math:`Wn + \sigma\varepsilon` has no closed form); with many counts per cone its 2AFC percent
    correct is :math:`\Phi(d'/\sqrt2)`. ``sample`` draws exact Poisson counts through :math:`W`.

    Args:
        weights: ``(M, N)`` the linear map :math:`W` (response units per R*), or a callable ``() -> (M, N)`` called
            on every use (so that gradients reach learnable weights each time); cast to the means' dtype and
            device. Both M and N at most :data:`LINEAR_NOISE_MAX_RESPONSES` (the dense computation's limit).
        sigma: the additive Gaussian noise's standard deviation, response units (>= 0).
        poisson: carry the cones' Poisson noise through :math:`W` (default); False needs ``sigma > 0``.
        name: the description (None: built from the settings).

    Shape:
        means ``(B, N)``; samples and :meth:`response_mean` ``(B, M)``; d′ ``(B,)``.

    Example:
        >>> w = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]], dtype=torch.float64)  # ON, OFF
        >>> a = torch.tensor([[100.0, 100.0]], dtype=torch.float64)
        >>> b = torch.tensor([[110.0, 100.0]], dtype=torch.float64)
        >>> round(float(LinearPoissonNoise(w).dprime(a, b)), 4)  # the cones': 10 / sqrt(105)
        0.9759
        >>> round(float(LinearPoissonNoise(w, sigma=10.0).dprime(a, b)), 4)  # 10 / sqrt(105 + 10² / 2): ON, OFF average
        0.8032
    """

    def __init__(self, weights, *, sigma: float = 0.0, poisson: bool = True, name: str | None = None):
        if not isinstance(poisson, bool):
            raise TypeError(f"poisson must be True or False, got {poisson!r}")
        self.sigma = _checks.check_nonnegative_scalar(sigma, "sigma")
        if not math.isfinite(self.sigma):
            raise ValueError(f"sigma must be finite, got {sigma!r}")
        if not poisson and self.sigma == 0:
            raise ValueError("poisson=False needs sigma > 0 (otherwise the responses have no noise)")
        self.poisson = poisson
        self._weights_fn = weights if callable(weights) and not isinstance(weights, torch.Tensor) else None
        if self._weights_fn is None:
            self._check_weights(weights)
            self._fixed = weights
        self.n_responses, self.n_cones = (self._fixed if self._weights_fn is None else self._weights()).shape
        self._injective = None
        self._grams = {}
        parts = []
        if poisson:
            parts.append("cone Poisson noise through the linear layer (W diag(mu) W^T)")
        if self.sigma > 0:
            parts.append(f"additive Gaussian (sigma {self.sigma:g})")
        self.name = name if name is not None else " + ".join(parts)

    @staticmethod
    def _check_weights(w):
        w = _checks.check_tensor(w, "weights")
        if w.ndim != 2:
            raise ValueError(f"weights must be an (M, N) matrix (responses x cones), got shape {tuple(w.shape)}")
        if max(w.shape) > LINEAR_NOISE_MAX_RESPONSES:
            raise ValueError(
                f"LinearPoissonNoise computes densely with at most LINEAR_NOISE_MAX_RESPONSES = "
                f"{LINEAR_NOISE_MAX_RESPONSES} responses and cones, got weights of shape {tuple(w.shape)}: use a "
                "smaller field"
            )
        if not bool(torch.isfinite(w).all()):
            raise ValueError("weights must be finite")
        return w

    def _weights(self) -> torch.Tensor:
        return self._fixed if self._weights_fn is None else self._check_weights(self._weights_fn())

    def _check_means(self, mu: torch.Tensor, name: str) -> None:
        if mu.ndim != 2 or mu.shape[1] != self.n_cones:
            raise ValueError(
                f"{name} must be the cones' rates (B, N) = (B, {self.n_cones}) (the layer's inputs), got "
                f"{tuple(mu.shape)}"
            )
        if self.poisson and _checks.input_checks_enabled() and bool((mu < 0).any()):
            raise ValueError(f"{name}: Poisson noise needs rates >= 0 (counts), got a negative rate")

    def _gram(self, w: torch.Tensor) -> torch.Tensor:
        """``W^T W`` ``(N, N)`` in ``w``'s dtype, kept per dtype for fixed weights that need no gradient."""
        if self._weights_fn is not None or w.requires_grad:
            return w.T @ w
        key = (w.dtype, w.device)
        if key not in self._grams:
            self._grams[key] = w.T @ w
        return self._grams[key]

    def injective(self) -> bool:
        """Whether :math:`W` has rank N (the eigenvalues of :math:`W^\\top W` above :math:`N\\epsilon\\lambda_\\max`),
        computed once per instance in float64."""
        if self._injective is None:
            m, n = self.n_responses, self.n_cones
            if m < n:
                self._injective = False
            else:
                w = self._weights().detach().to(torch.float64)
                ev = torch.linalg.eigvalsh(self._gram(w))
                self._injective = bool(ev[0] > n * torch.finfo(torch.float64).eps * ev[-1].clamp(min=0))
        return self._injective

    def response_mean(self, mu):
        return mu @ self._weights().to(mu).T

    def _solve_template(self, mu_a, mu_b, need_template: bool = True):
        """``(d'² (B,), t (B, M) or None)`` with :math:`t = \\bar\\Sigma^{+}\\Delta r` (class docstring), rows in
        chunks of at most 2**25 covariance elements."""
        w = self._weights().to(mu_a)
        diff = mu_b - mu_a
        dr = diff @ w.T
        s2 = self.sigma**2
        if not self.poisson:
            return (dr * dr).sum(1) / s2, dr / s2
        mbar = (mu_a + mu_b) / 2
        pos = mbar > 0
        root = torch.where(pos, torch.sqrt(mbar.clamp(min=torch.finfo(mbar.dtype).tiny)), torch.zeros_like(mbar))
        z = torch.where(pos, diff / torch.where(pos, root, torch.ones_like(root)), torch.zeros_like(diff))
        m, n = w.shape
        injective = s2 == 0 and self.injective()
        if injective and not need_template:
            # A^T (A A^T)^+ A = I (W injective, A = W diag(root)): d'² = |z|², the cones' Gaussian-limit d'²
            return (z * z).sum(1), None
        m_side = m <= n and not injective
        gram_w = None if m_side else self._gram(w)
        k = m if m_side else n
        rows = max(1, 2**25 // (k * k))
        d2s, ts = [], []
        for i in range(0, mu_a.shape[0], rows):
            sl = slice(i, i + rows)
            if m_side:  # Σ = W diag(μ̄) W^T + σ² I  (M × M)
                cov = (w[None] * mbar[sl, None, :]) @ w.T
            else:  # A^T A = diag(root) W^T W diag(root)  (N × N)
                cov = root[sl, :, None] * gram_w[None] * root[sl, None, :]
            if s2 > 0:
                eye = torch.eye(k, dtype=cov.dtype, device=cov.device)
                chol = torch.linalg.cholesky(cov + s2 * eye)
                if m_side:
                    t = torch.cholesky_solve(dr[sl, :, None], chol)[..., 0]
                else:  # push-through: (A A^T + σ² I)^-1 A z = A (A^T A + σ² I)^-1 z
                    u = torch.cholesky_solve(z[sl, :, None], chol)[..., 0]
                    t = (root[sl] * u) @ w.T
            elif m_side:
                t = self._pinv_apply(cov, dr[sl])
            else:  # t = A (A^T A)^+ z; injective: (A^T A)^+ is singular only at cones whose mean is 0 (z = 0 there)
                t = (root[sl] * self._pinv_apply(cov, z[sl])) @ w.T
            ts.append(t)
            d2s.append((dr[sl] * t).sum(1))
        d2 = (z * z).sum(1) if injective else torch.cat(d2s)
        return d2, torch.cat(ts)

    @staticmethod
    def _pinv_apply(gram, v):
        """``gram⁺ v`` by the eigendecomposition, eigenvalues below max(dim) eps λmax dropped."""
        ev, vec = torch.linalg.eigh(gram)
        tol = gram.shape[-1] * torch.finfo(gram.dtype).eps * ev[..., -1:].clamp(min=0)
        inv = torch.where(ev > tol, 1.0 / torch.where(ev > tol, ev, torch.ones_like(ev)), torch.zeros_like(ev))
        return (vec @ (inv[..., None] * (vec.transpose(-1, -2) @ v[..., None])))[..., 0]

    def dprime(self, mu_a, mu_b, *, form: str = "gaussian-limit") -> torch.Tensor:
        _checks.check_choice(form, "form", ("gaussian-limit",))
        self._check_means(mu_a, "mu_a")
        self._check_means(mu_b, "mu_b")
        d2 = self._solve_template(mu_a, mu_b, need_template=False)[0]
        return torch.sqrt(d2.clamp(min=0))

    def sample(self, mu, generator=None) -> torch.Tensor:
        mu = mu.detach()
        self._check_means(mu, "mu")
        w = self._weights().detach().to(mu)
        counts = torch.poisson(mu.clamp(min=0), generator=generator) if self.poisson else mu
        r = counts @ w.T
        if self.sigma > 0:
            r = r + self.sigma * torch.randn(r.shape, generator=generator, dtype=r.dtype, device=r.device)
        return r

    def log_likelihood_ratio(self, x, mu_a, mu_b) -> torch.Tensor:
        a, b = mu_a.reshape(1, -1), mu_b.reshape(1, -1)
        self._check_means(a, "mu_a")
        _, t = self._solve_template(a, b)
        w = self._weights().to(a)
        centre = ((a + b) / 2) @ w.T
        return (_flat(x) - centre) @ t[0]
