r"""A computational observer on the front end's noisy responses: d′, 2AFC percent correct, thresholds, CSFs.

The task throughout is two-alternative forced choice (2AFC) between two stimuli :math:`a` and :math:`b` whose
noise-free mean responses :math:`\mu_a, \mu_b` are known exactly to the observer (signal known exactly), as in
ISETBio's ISETBioCSFGenerator. The responses are any response model's (module section *Response models*): the
cone excitations of a :class:`~retinatorch.FrontEnd` with their Poisson photon noise (the default), the cones'
photocurrents with photon and transduction noise (:class:`PhotocurrentResponses`), or any callable of the
stimuli (e.g. a midget RGC layer on the excitations) with a stated :class:`GaussianNoise`.

**d′ under Poisson noise** (independent cones :math:`k`), the issue's Gaussian-limit form:

.. math:: d'^2 = \sum_k \frac{(\mu_{b,k} - \mu_{a,k})^2}{(\mu_{a,k} + \mu_{b,k})/2}

The exact ideal observer of Poisson counts :math:`n_k` is the likelihood ratio; its decision variable is the
template :math:`\lambda(n) = \sum_k n_k \ln(\mu_{b,k}/\mu_{a,k})`. Its d′ (``form="likelihood-ratio"``, Geisler
1984, eq. 6 of Banks, Geisler & Bennett 1987) is the mean difference of :math:`\lambda` under :math:`b` and
:math:`a` over the root mean of its two variances:

.. math:: d'_\text{LR} = \frac{\sum_k (\mu_{b,k} - \mu_{a,k}) \ln(\mu_{b,k}/\mu_{a,k})}
          {\big[\tfrac12 \sum_k (\mu_{a,k} + \mu_{b,k}) \ln^2(\mu_{b,k}/\mu_{a,k})\big]^{1/2}}

and ``form="j-divergence"`` is :math:`\sqrt J`, :math:`J = \sum_k (\mu_{b,k}-\mu_{a,k})\ln(\mu_{b,k}/\mu_{a,k})`
the symmetrised Kullback-Leibler divergence of the two Poisson laws. With :math:`\mu_{a,b} = m(1 \mp \delta)` all
three agree to second order in the contrast :math:`\delta`: :math:`J` exceeds the Gaussian-limit :math:`d'^2` by
the factor :math:`1 + \delta^2/3`, and :math:`d'_\text{LR}` equals the Gaussian limit to fourth order. They part
at large contrasts (a flash on a dark field) and, for every form, where the counts are few: the Gaussian laws the
three assume then misstate the discrete likelihood ratio, whose exact 2AFC percent correct
:func:`percent_correct_2afc` (``observer="ideal"``) measures by Monte Carlo (one cone at means 1 and 2 R*: exactly
71.16% correct, against the Gaussian forms' 71.82%; a test). Where the Gaussian forms hold, an
unbiased 2AFC observer is correct with probability :math:`\Phi(d'/\sqrt2)` (0.760 at d′ = 1;
:func:`dprime_to_percent_correct_2afc`).

**Differentiable**: :func:`dprime` is a smooth function of the mean responses, which are differentiable in the
stimuli and in the front end's learnable parameters (e.g. ``Observer(learnable=...)``, learnable defocus), so
:func:`threshold` can take Newton steps on it, and a model can be trained on its d′.

**Response models**: :func:`dprime`, :func:`percent_correct_2afc`, :func:`threshold` and :func:`csf` take as
``model``:

* a :class:`~retinatorch.FrontEnd`: its :meth:`~retinatorch.FrontEnd.mean_excitations` ``(B, N)`` R* per
  integration time, with ``noise="poisson"`` (its photon noise; the sampler's ``noise`` setting is not read),
  ``"gaussian"`` (its differentiable surrogate :math:`\mu + \sqrt\mu\,\varepsilon`, the same d′) or a
  :class:`NoiseModel`;
* any object with ``mean_responses(stimuli) -> (B, ...)`` and ``noise_model(noise) -> NoiseModel``, such as
  :class:`PhotocurrentResponses` (the cones' photocurrents ``(B, T, N)`` pA) and :class:`ResponseModel`, which
  wraps any callable: a midget RGC layer on the excitations plugs in as
  ``ResponseModel(lambda x: rgc(fe.mean_excitations(x)), GaussianNoise(sigma=...), front_end=fe)`` (ISETBio's
  ``nreNoisyInstancesGaussian`` on mRGC outputs), or with ``GaussianNoise(variance=fn)`` for a variance that
  follows the mean.

References:
    Geisler (1984) Physical limits of acuity and hyperacuity. J. Opt. Soc. Am. A 1, 775, doi:10.1364/JOSAA.1.000775.
    Banks, Geisler & Bennett (1987) The physical limits of grating visibility. Vision Res. 27(11), 1915-1924.
    Cottaris, Jiang, Ding, Wandell & Brainard (2019) A computational-observer model of spatial contrast
    sensitivity: effects of wave-front-based optics, cone-mosaic structure, and inference engine. J. Vis. 19(4):8,
    doi:10.1167/19.4.8.
    Cottaris, Wandell, Rieke & Brainard (2020) A computational observer model of spatial contrast sensitivity:
    effects of photocurrent encoding, fixational eye movements, and inference engine. J. Vis. 20(7):17,
    doi:10.1167/jov.20.7.17.
    ISETBioCSFGenerator (github.com/isetbio/ISETBioCSFGenerator): ``t_spatialCSF``, ``createGratingScene``,
    ``sceGrating``, ``rcePoisson``, ``rceTemplateDistance``, ``rcePcaSVM``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, NamedTuple

import torch

from . import _checks
from .frontend import FrontEnd
from .spectral import srgb_encode

__all__ = [
    "dprime",
    "dprime_from_means",
    "dprime_to_percent_correct_2afc",
    "percent_correct_to_dprime_2afc",
    "percent_correct_2afc",
    "threshold",
    "csf",
    "grating",
    "encode_linear",
    "GratingStimulus",
    "CSF",
    "Threshold",
    "TwoAFCResult",
    "NoiseModel",
    "PoissonNoise",
    "GaussianNoise",
    "StationaryGaussianNoise",
    "ResponseModel",
    "PhotocurrentResponses",
    "PhotocurrentResponsesDefaults",
    "SVMDefaults",
    "POISSON_FORMS",
    "OBSERVERS",
]

#: The d′ forms under Poisson noise (module docstring).
POISSON_FORMS = ("gaussian-limit", "likelihood-ratio", "j-divergence")
#: The relative tolerance (of the largest mean response) within which :func:`threshold` takes the mean responses at the
#: midpoint of its bracket for the mean of the ends', i.e. the responses for affine in the parameter.
AFFINE_RTOL = 1e-9
#: The 2AFC observers of :func:`percent_correct_2afc`.
OBSERVERS = ("ideal", "template", "learned-template", "svm")


def dprime_to_percent_correct_2afc(dprime) -> torch.Tensor:
    r"""2AFC percent correct of an unbiased observer with Gaussian decision variables: :math:`100\,\Phi(d'/\sqrt2)`.

    Example:
        >>> round(float(dprime_to_percent_correct_2afc(1.0)), 2)
        76.02
    """
    d = torch.as_tensor(dprime, dtype=torch.float64) if not isinstance(dprime, torch.Tensor) else dprime
    return 100.0 * 0.5 * torch.erfc(-d / 2.0)


def percent_correct_to_dprime_2afc(percent_correct) -> torch.Tensor:
    r"""Inverse of :func:`dprime_to_percent_correct_2afc`: :math:`d' = \sqrt2\,\Phi^{-1}(P_c/100)`.

    ISETBioCSFGenerator's threshold criterion, 81.606% correct (its Weibull's), is d′ = 1.2734.

    Example:
        >>> round(float(percent_correct_to_dprime_2afc(81.606)), 4)
        1.2734
    """
    p = torch.as_tensor(percent_correct, dtype=torch.float64)
    if bool(((p <= 50) | (p >= 100) | ~torch.isfinite(p)).any()):
        raise ValueError(f"percent_correct must lie in (50, 100), got {percent_correct!r}")
    return 2.0 * torch.special.ndtri(p / 100.0) / math.sqrt(2.0)


# ---------------------------------------------------------------------------------------------------- noise models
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

    ``dprime`` takes ``form`` in :data:`POISSON_FORMS` (module docstring); ``log_likelihood_ratio`` is the exact
    :math:`\\sum_k n_k \\ln(\\mu_{b,k}/\\mu_{a,k}) - (\\mu_{b,k} - \\mu_{a,k})`.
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


# ------------------------------------------------------------------------------------------------- response models
class ResponseModel:
    """Any response model: ``mean_responses(stimuli)`` from a callable, with a stated :class:`NoiseModel`.

    Args:
        mean_fn: stimuli ``(B, P, H, W)`` -> noise-free mean responses ``(B, ...)``, differentiable where the
            gradients are wanted (e.g. ``lambda x: rgc(fe.mean_excitations(x))``).
        noise: the :class:`NoiseModel` of those responses.
        front_end: the :class:`~retinatorch.FrontEnd` the stimuli are shown through (needed by :func:`csf`, which
            builds gratings on its display and pixel grid), or None.
        name: what the responses are, for the results' descriptions.
    """

    def __init__(self, mean_fn: Callable, noise: NoiseModel, *, front_end: FrontEnd | None = None, name: str = ""):
        if not callable(mean_fn):
            raise TypeError(f"mean_fn must be callable, got {type(mean_fn).__name__}")
        if not isinstance(noise, NoiseModel):
            raise TypeError(
                f"noise must be a NoiseModel (PoissonNoise, GaussianNoise, ...), got {type(noise).__name__}"
            )
        if front_end is not None and not isinstance(front_end, FrontEnd):
            raise TypeError(f"front_end must be a FrontEnd or None, got {type(front_end).__name__}")
        self.mean_fn, self.noise, self.front_end, self.name = mean_fn, noise, front_end, name or "responses"

    def mean_responses(self, stimuli: torch.Tensor) -> torch.Tensor:
        return self.mean_fn(stimuli)

    def noise_model(self, noise) -> NoiseModel:
        """Its own noise: ``noise`` must be the default ``"poisson"`` (meaning: this model's noise) or the same
        :class:`NoiseModel`."""
        if isinstance(noise, NoiseModel):
            return noise
        if noise != "poisson":
            raise ValueError(f"a ResponseModel carries its noise ({self.noise.name}); noise must be left default")
        return self.noise


class _FrontEndModel:
    def __init__(self, fe: FrontEnd):
        self.front_end, self.name = fe, "cone excitations (R* per integration time)"

    def mean_responses(self, stimuli):
        return self.front_end.mean_excitations(stimuli)

    def noise_model(self, noise):
        if isinstance(noise, NoiseModel):
            return noise
        _checks.check_choice(noise, "noise", ("poisson", "gaussian"))
        if noise == "poisson":
            return PoissonNoise()
        g = GaussianNoise(variance=lambda m: m.clamp(min=0))
        g.name = "Gaussian (variance = mean, the Poisson surrogate)"
        return g


def _resolve(model, noise):
    """``(mean_fn, NoiseModel, front end or None, description)`` of a model argument."""
    if isinstance(model, FrontEnd):
        m = _FrontEndModel(model)
    elif hasattr(model, "mean_responses") and hasattr(model, "noise_model"):
        m = model
    else:
        raise TypeError(
            "model must be a FrontEnd, or an object with mean_responses(stimuli) and noise_model(noise) (e.g. "
            f"ResponseModel, PhotocurrentResponses), got {type(model).__name__}"
        )
    nm = m.noise_model(noise)
    if not isinstance(nm, NoiseModel):
        raise TypeError(f"{type(m).__name__}.noise_model returned {type(nm).__name__}, not a NoiseModel")
    return m.mean_responses, nm, getattr(m, "front_end", None), getattr(m, "name", "responses")


def _check_stimuli(a, b, name_a="stimulus_a", name_b="stimulus_b"):
    a, b = _checks.check_tensor(a, name_a), _checks.check_tensor(b, name_b)
    if a.ndim == 3:
        a = a[None]
    if b.ndim == 3:
        b = b[None]
    _checks.check_ndim(a, name_a, 4, "(B, P, H, W) or (P, H, W)")
    _checks.check_ndim(b, name_b, 4, "(B, P, H, W) or (P, H, W)")
    if a.shape[1:] != b.shape[1:] or (a.shape[0] != b.shape[0] and 1 not in (a.shape[0], b.shape[0])):
        raise ValueError(
            f"{name_a} and {name_b} must have the same (P, H, W) and batch sizes that are equal or 1, got "
            f"{tuple(a.shape)} and {tuple(b.shape)}"
        )
    return a, b


def _broadcast_batch(x: torch.Tensor, n: int) -> torch.Tensor:
    return x.expand(n, *x.shape[1:]) if x.shape[0] == 1 and n != 1 else x


def dprime_from_means(mu_a, mu_b, *, noise: NoiseModel | None = None, form: str = "gaussian-limit") -> torch.Tensor:
    """d′ between mean responses ``(B, ...)`` under ``noise`` (None: :class:`PoissonNoise`), per row ``(B,)``.

    Example:
        >>> a, b = torch.full((1, 100), 100.0), torch.full((1, 100), 101.0)
        >>> round(float(dprime_from_means(a, b)), 4)   # sqrt(100 * 1 / 100.5)
        0.9975
    """
    noise = PoissonNoise() if noise is None else noise
    if not isinstance(noise, NoiseModel):
        raise TypeError(f"noise must be a NoiseModel or None, got {type(noise).__name__}")
    if mu_a.shape[1:] != mu_b.shape[1:]:
        raise ValueError(
            f"mu_a and mu_b must have the same response shape, got {tuple(mu_a.shape)}, {tuple(mu_b.shape)}"
        )
    n = max(mu_a.shape[0], mu_b.shape[0])
    return noise.dprime(_broadcast_batch(mu_a, n), _broadcast_batch(mu_b, n), form=form)


def dprime(model, stimulus_a, stimulus_b, *, noise="poisson", form: str = "gaussian-limit") -> torch.Tensor:
    r"""The ideal observer's d′ between two stimuli whose mean responses it knows (module docstring).

    Args:
        model: a :class:`~retinatorch.FrontEnd` (its cone excitations) or a response model (module docstring).
        stimulus_a, stimulus_b: ``(B, P, H, W)`` (or ``(P, H, W)``) images as ``model`` takes them (for a front
            end: digital values on its display, e.g. from :func:`grating`); batch sizes equal or 1 (broadcast).
        noise: ``"poisson"`` (the photon noise; for a response model, its own noise), ``"gaussian"`` (a front
            end's Gaussian surrogate) or a :class:`NoiseModel`.
        form: :data:`POISSON_FORMS` under Poisson noise: ``"gaussian-limit"`` (default, the issue's
            :math:`d'^2 = \sum_k (\mu_b-\mu_a)^2/((\mu_a+\mu_b)/2)`), ``"likelihood-ratio"`` (Geisler 1984) or
            ``"j-divergence"``; other noises take ``"gaussian-limit"``.

    Returns:
        ``(B,)`` d′, dimensionless, in the stimuli's dtype; differentiable in the stimuli and the model's
        parameters.

    Raises:
        ValueError: stimuli of different shapes, an unknown noise or form.

    Example:
        >>> import retinatorch as rt
        >>> wl = rt.wavelengths_nm(400, 700, 50)
        >>> fe = rt.FrontEnd.human(image_size=16, field_of_view_deg=0.25, wavelengths_nm=wl, eccentricity_varying=False)
        >>> grey = torch.full((1, 3, 16, 16), 0.5, dtype=torch.float64)
        >>> bool(dprime(fe, grey, grey * 1.01) > 0)
        True
    """
    a, b = _check_stimuli(stimulus_a, stimulus_b)
    mean_fn, nm, _, _ = _resolve(model, noise)
    return dprime_from_means(mean_fn(a), mean_fn(b), noise=nm, form=form)


# ------------------------------------------------------------------------------------------------------------ 2AFC
@dataclass(frozen=True)
class SVMDefaults:
    """The linear SVM observer's settings (:func:`percent_correct_2afc`, ``observer="svm"``).

    The responses of the training trials (both stimuli, labels ±1) are centred and scaled by their pooled standard
    deviation per response, optionally projected on their first ``pca_components`` principal components
    (ISETBioCSFGenerator's ``rcePcaSVM`` uses 2, then a linear SVM with 10-fold cross-validation), and a linear
    SVM is fitted by L-BFGS on the squared hinge loss plus :math:`\\lVert w\\rVert^2/(2 C n)`.

    Attributes:
        c: the SVM's C (inverse regularisation).
        pca_components: the number of principal components kept, or None for all responses.
        max_iterations: L-BFGS iterations.
    """

    c: float = 1.0
    pca_components: int | None = None
    max_iterations: int = 100


class TwoAFCResult(NamedTuple):
    """:func:`percent_correct_2afc`'s result: the number and what it was measured on.

    Attributes:
        percent_correct: percent of test trials correct (ties count one half).
        standard_error: its binomial standard error, percent.
        trials: the number of test trials.
        observer, noise, task: descriptions.
    """

    percent_correct: float
    standard_error: float
    trials: int
    observer: str
    noise: str
    task: str


def _fit_linear_svm(x: torch.Tensor, y: torch.Tensor, params: SVMDefaults):
    """A linear SVM ``(w, b)`` on features ``x`` ``(n, d)`` with labels ``y`` ±1 (squared hinge, L-BFGS)."""
    n, d = x.shape
    w = torch.zeros(d + 1, dtype=x.dtype, device=x.device, requires_grad=True)
    opt = torch.optim.LBFGS([w], max_iter=params.max_iterations, line_search_fn="strong_wolfe")
    lam = 1.0 / (params.c * n)

    def closure():
        opt.zero_grad()
        margin = 1 - y * (x @ w[:d] + w[d])
        loss = (margin.clamp(min=0) ** 2).mean() + 0.5 * lam * (w[:d] @ w[:d])
        loss.backward()
        return loss

    with torch.enable_grad():
        opt.step(closure)
    return w.detach()[:d], w.detach()[d]


def percent_correct_2afc(
    model,
    a,
    b,
    *,
    trials: int,
    generator: torch.Generator | None = None,
    observer: str = "ideal",
    noise="poisson",
    train_trials: int | None = None,
    svm: SVMDefaults | None = None,
) -> TwoAFCResult:
    r"""Monte Carlo 2AFC between stimuli ``a`` and ``b`` with the model's own noise.

    Each trial shows ``a`` in one interval and ``b`` in the other, a noisy response to each (drawn from the
    noise model: exact Poisson counts for a front end); the observer computes a decision variable :math:`D` of
    each interval's response and says ``b`` was where :math:`D` is larger (ties: half a trial).

    Observers (:data:`OBSERVERS`):

    * ``"ideal"``: the exact log likelihood ratio of the noise model (Poisson:
      :math:`\sum_k n_k \ln(\mu_{b,k}/\mu_{a,k})`); it knows the means.
    * ``"template"``: ISETBio's ``rceTemplateDistance``, the nearer noise-free template in L2, i.e.
      :math:`D = x^\top(\mu_b - \mu_a)`; it knows the means.
    * ``"learned-template"``: the template :math:`\bar x_b - \bar x_a` estimated from ``train_trials`` noisy
      responses to each stimulus.
    * ``"svm"``: a linear SVM (:class:`SVMDefaults`) trained on ``train_trials`` noisy responses to each stimulus.

    The learned observers train on draws independent of the test trials (a train/test split).

    Args:
        model: a :class:`~retinatorch.FrontEnd` or a response model (module docstring).
        a, b: one stimulus each, ``(1, P, H, W)`` or ``(P, H, W)``.
        trials: test trials (> 0).
        generator: draws the noise (and nothing else).
        observer: one of :data:`OBSERVERS`.
        noise: as :func:`dprime`.
        train_trials: noisy responses per stimulus the learned observers train on (None: ``trials``).
        svm: the SVM's settings (None: :class:`SVMDefaults`).

    Returns:
        :class:`TwoAFCResult`: percent correct with its binomial standard error
        :math:`100\sqrt{p(1-p)/\text{trials}}`, and the observer, noise and task.
    """
    _checks.check_choice(observer, "observer", OBSERVERS)
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise ValueError(f"trials must be a positive integer, got {trials!r}")
    n_train = trials if train_trials is None else train_trials
    if isinstance(n_train, bool) or not isinstance(n_train, int) or n_train < 2:
        raise ValueError(f"train_trials must be an integer >= 2 or None, got {train_trials!r}")
    svm = SVMDefaults() if svm is None else svm
    if not isinstance(svm, SVMDefaults):
        raise TypeError(f"svm must be an SVMDefaults or None, got {type(svm).__name__}")
    a, b = _check_stimuli(a, b, "a", "b")
    if a.shape[0] != 1 or b.shape[0] != 1:
        raise ValueError(f"a and b must be one stimulus each, got batches of {a.shape[0]} and {b.shape[0]}")
    mean_fn, nm, _, what = _resolve(model, noise)
    with torch.no_grad():
        mu_a, mu_b = mean_fn(a)[0], mean_fn(b)[0]

        def draw(mu, n):
            return nm.sample(mu[None].expand(n, *mu.shape), generator)

        xa, xb = draw(mu_a, trials), draw(mu_b, trials)
        if observer == "ideal":
            da, db = nm.log_likelihood_ratio(xa, mu_a, mu_b), nm.log_likelihood_ratio(xb, mu_a, mu_b)
        elif observer == "template":
            w = (mu_b - mu_a).reshape(-1)
            da, db = _flat(xa) @ w, _flat(xb) @ w
        else:
            ta, tb = _flat(draw(mu_a, n_train)), _flat(draw(mu_b, n_train))
            if observer == "learned-template":
                w = tb.mean(0) - ta.mean(0)
                da, db = _flat(xa) @ w, _flat(xb) @ w
            else:
                train = torch.cat([ta, tb])
                centre = train.mean(0)
                scale = torch.cat([ta - ta.mean(0), tb - tb.mean(0)]).std(0).clamp(min=torch.finfo(train.dtype).eps)
                z = (train - centre) / scale
                proj = None
                if svm.pca_components is not None:
                    k = min(int(svm.pca_components), *z.shape)
                    proj = torch.linalg.svd(z - z.mean(0), full_matrices=False).Vh[:k].T  # (d, k)
                    z = z @ proj
                y = torch.ones(2 * n_train, dtype=z.dtype, device=z.device)
                y[:n_train] = -1
                w, bias = _fit_linear_svm(z, y, svm)

                def decide(x):
                    zz = (_flat(x) - centre) / scale
                    return (zz @ proj if proj is not None else zz) @ w + bias

                da, db = decide(xa), decide(xb)
        correct = (db > da).to(torch.float64) + 0.5 * (db == da).to(torch.float64)
        p = float(correct.mean())
    names = {
        "ideal": f"ideal ({nm.name} likelihood ratio, means known)",
        "template": "template distance (noise-free means known; ISETBio rceTemplateDistance)",
        "learned-template": f"learned template (mean difference of {n_train} training draws per stimulus)",
        "svm": f"linear SVM (C={svm.c}, PCA={svm.pca_components}; {n_train} training draws per stimulus)",
    }
    return TwoAFCResult(
        100.0 * p,
        100.0 * math.sqrt(max(p * (1 - p), 0.0) / trials),
        trials,
        names[observer],
        nm.name,
        f"2AFC, {what}, {trials} Monte Carlo test trials",
    )


# ------------------------------------------------------------------------------------------------------- threshold
class Threshold(NamedTuple):
    """:func:`threshold`'s result.

    Attributes:
        value: ``(K,)`` the parameter at which d′ reaches the criterion (inf where even ``high`` stays below it).
        dprime: ``(K,)`` d′ there.
        found: ``(K,)`` bool, whether the criterion was bracketed and met within the tolerance.
        iterations: the number of d′ evaluations of the K stimuli (the bracket's two included).
        criterion_dprime: the criterion.
        model_calls: the number of calls of the model (each on all K stimuli at once, or more).
        method: the method used (``"auto"`` resolved to ``"affine"`` or ``"newton"``).
    """

    value: torch.Tensor
    dprime: torch.Tensor
    found: torch.Tensor
    iterations: int
    criterion_dprime: float
    model_calls: int
    method: str


def _criterion(criterion_dprime, criterion_percent_correct) -> float:
    if criterion_percent_correct is not None:
        return float(percent_correct_to_dprime_2afc(criterion_percent_correct))
    c = _checks._real_scalar(criterion_dprime, "criterion_dprime")
    if not (c > 0) or not math.isfinite(c):
        raise ValueError(f"criterion_dprime must be a positive finite number, got {criterion_dprime!r}")
    return c


def threshold(
    model,
    make_stimulus: Callable,
    *,
    criterion_dprime: float = 1.0,
    criterion_percent_correct: float | None = None,
    n_stimuli: int = 1,
    low: float = 1e-5,
    high: float = 1.0,
    reference=None,
    noise="poisson",
    form: str = "gaussian-limit",
    method: str = "auto",
    rtol: float = 1e-4,
    max_iterations: int = 60,
) -> Threshold:
    r"""The parameter of ``make_stimulus`` at which d′ against ``reference`` reaches the criterion, K at once.

    ``make_stimulus(values)`` takes ``(K,)`` parameter values (e.g. contrasts) and returns ``(K, P, H, W)``
    stimuli, stimulus ``k`` depending on ``values[k]`` only; d′ (:func:`dprime`) must rise with the parameter on
    ``[low, high]``. The search brackets the criterion between ``low`` and ``high`` and then takes safeguarded
    Newton steps on the differentiable d′ (the derivative by autograd, a bisection step wherever Newton would leave
    the bracket) or bisects (``method="bisection"``; geometric midpoints for positive brackets). It stops when every
    :math:`|d' - d'_\text{crit}| \le` ``rtol`` :math:`\cdot d'_\text{crit}`.

    Every model call takes all K stimuli at once. ``method="newton"`` calls the model (forward and backward) once per
    step. Where the mean responses are affine in the parameter, one call settles the search: the front end's
    excitations are affine in the display's linear intensities (every stage is linear), so a grating's are affine in
    its contrast while its mean luminance stays the background's (:func:`grating` in sine phase), and so are
    :class:`PhotocurrentResponses`' currents. ``method="affine"`` then evaluates the reference and the stimuli at
    ``low``, ``high`` and their midpoint in one call, checks that the midpoint's means are the ends' mean (within
    :data:`AFFINE_RTOL` of the largest), and takes the Newton steps on :math:`\mu(v) = \mu(\text{low}) +
    \frac{v - \text{low}}{\text{high} - \text{low}} (\mu(\text{high}) - \mu(\text{low}))`, the same d′ to
    round-off. ``method="auto"`` (default) does that where the check passes and Newton on the model elsewhere (a
    ValueError for ``"affine"``).

    Args:
        model: a :class:`~retinatorch.FrontEnd` or a response model.
        make_stimulus: ``(K,)`` -> ``(K, P, H, W)``, differentiable in the values for ``method="newton"`` (the
            model's mean responses of stimuli from several calls are concatenated into one batch).
        criterion_dprime: the criterion d′ (> 0).
        criterion_percent_correct: instead, a 2AFC percent correct, converted by
            :func:`percent_correct_to_dprime_2afc` (e.g. 81.606, ISETBioCSFGenerator's).
        n_stimuli: K.
        low, high: the bracket (``low < high``).
        reference: ``(K or 1, P, H, W)`` the other stimulus (None: ``make_stimulus`` of zeros, the null stimulus).
        noise, form: as :func:`dprime`.
        method: ``"auto"``, ``"affine"``, ``"newton"`` or ``"bisection"``.
        rtol: the relative tolerance on d′.
        max_iterations: the most batched evaluations after the bracket's.

    Returns:
        :class:`Threshold`.

    Raises:
        ValueError: a criterion <= 0, a bad bracket, stimuli of the wrong shape.
    """
    crit = _criterion(criterion_dprime, criterion_percent_correct)
    _checks.check_choice(method, "method", ("auto", "affine", "newton", "bisection"))
    if isinstance(n_stimuli, bool) or not isinstance(n_stimuli, int) or n_stimuli < 1:
        raise ValueError(f"n_stimuli must be a positive integer, got {n_stimuli!r}")
    lo_v, hi_v = _checks._real_scalar(low, "low"), _checks._real_scalar(high, "high")
    if not (math.isfinite(lo_v) and math.isfinite(hi_v) and lo_v < hi_v):
        raise ValueError(f"low and high must be finite with low < high, got low={low!r}, high={high!r}")
    rtol = _checks.check_positive_scalar(rtol, "rtol")
    mean_fn, nm, _, _ = _resolve(model, noise)
    k = n_stimuli
    probe = make_stimulus(torch.full((k,), hi_v, dtype=torch.float64))
    _checks.check_tensor(probe, "make_stimulus(values)")
    if probe.ndim != 4 or probe.shape[0] != k:
        raise ValueError(f"make_stimulus must return (K={k}, P, H, W) stimuli, got {tuple(probe.shape)}")
    dtype, dev = probe.dtype, probe.device
    calls = 0
    with torch.no_grad():
        ref = make_stimulus(torch.zeros(k, dtype=dtype, device=dev)) if reference is None else reference
        ref, _ = _check_stimuli(ref, probe, "reference", "make_stimulus(values)")
        nref = ref.shape[0]
        if method in ("auto", "affine"):
            # one call: the reference, the stimuli at low and high, and at their midpoint to test affinity
            mid_v = (lo_v + hi_v) / 2
            lows = make_stimulus(torch.full((k,), lo_v, dtype=dtype, device=dev))
            mids = make_stimulus(torch.full((k,), mid_v, dtype=dtype, device=dev))
            out = mean_fn(torch.cat([ref.to(dtype=dtype, device=dev), lows, probe, mids]))
            calls += 1
            mu_ref = _broadcast_batch(out[:nref], k)
            mu_lo, mu_hi, mu_mid = out[nref : nref + k], out[nref + k : nref + 2 * k], out[nref + 2 * k :]
            scale = torch.maximum(mu_lo.abs().amax(), mu_hi.abs().amax())
            affine = bool(((mu_mid - (mu_lo + mu_hi) / 2).abs() <= AFFINE_RTOL * scale).all())
            if not affine and method == "affine":
                raise ValueError(
                    "method='affine' needs mean responses affine in the parameter, but the midpoint's differ from "
                    "the mean of the ends (e.g. a stimulus whose mean luminance changes with the parameter, which "
                    "the display's mean-luminance scaling makes non-linear): use method='newton'"
                )
            method = "affine" if affine else "newton"
        else:
            mu_ref = _broadcast_batch(mean_fn(ref), k)
            calls += 1

    def evaluate(values: torch.Tensor, grad: bool):
        nonlocal calls
        v = values.detach().clone().requires_grad_(grad)
        with torch.enable_grad() if grad else torch.no_grad():
            if method == "affine":  # mu(v) = mu(lo) + (v - lo) / (hi - lo) (mu(hi) - mu(lo)), no model call
                w = ((v - lo_v) / (hi_v - lo_v)).reshape(-1, *([1] * (mu_lo.ndim - 1)))
                mu = mu_lo + w * (mu_hi - mu_lo)
            else:
                mu = mean_fn(make_stimulus(v))
                calls += 1
            d = nm.dprime(mu_ref, mu, form=form)
            g = torch.autograd.grad(d.sum(), v)[0] if grad else None
        return d.detach(), g

    lo = torch.full((k,), lo_v, dtype=dtype, device=dev)
    hi = torch.full((k,), hi_v, dtype=dtype, device=dev)
    with torch.no_grad():
        d_lo = evaluate(lo, False)[0]
        d_hi = evaluate(hi, False)[0]
    iterations = 2
    if bool((d_lo >= crit).any()):
        bad = torch.nonzero(d_lo >= crit).flatten().tolist()
        raise ValueError(
            f"d' already reaches the criterion {crit:.4g} at low={lo_v:g} for stimuli {bad[:8]} (d' "
            f"{[round(float(x), 4) for x in d_lo[bad[:8]]]}): pass a smaller low"
        )
    bracketed = d_hi >= crit
    x = torch.where(bracketed, torch.sqrt(lo * hi) if lo_v > 0 else (lo + hi) / 2, hi)
    d = torch.where(bracketed, torch.zeros_like(d_hi), d_hi)
    done = ~bracketed | (bracketed & ((d_hi - crit).abs() <= rtol * crit))
    x = torch.where(bracketed & done, hi, x)
    d = torch.where(bracketed & done, d_hi, d)
    for _ in range(max_iterations):
        if bool(done.all()):
            break
        d_x, g = evaluate(x, method in ("newton", "affine"))
        iterations += 1
        d = torch.where(done, d, d_x)
        met = (d_x - crit).abs() <= rtol * crit
        below = d_x < crit
        lo = torch.where(~done & below, x, lo)
        hi = torch.where(~done & ~below, x, hi)
        done = done | met
        mid = torch.sqrt(lo * hi) if lo_v > 0 else (lo + hi) / 2
        if g is not None:
            step = x - (d_x - crit) / torch.where(g > 0, g, torch.ones_like(g))
            ok = (g > 0) & (step > lo) & (step < hi)
            nxt = torch.where(ok, step, mid)
        else:
            nxt = mid
        x = torch.where(done, x, nxt)
    value = torch.where(bracketed, x, torch.full_like(x, math.inf))
    found = bracketed & ((d - crit).abs() <= rtol * crit)
    return Threshold(value, d, found, iterations, crit, calls, method)


# ------------------------------------------------------------------------------------------------------- gratings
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


# --------------------------------------------------------------------------------------------------- photocurrents
@dataclass(frozen=True)
class PhotocurrentResponsesDefaults:
    """Every default of :class:`PhotocurrentResponses`.

    Attributes:
        stimulus_duration_s: how long the stimulus replaces the background (ISETBio's 0.1 s frame).
        window_s: the photocurrent time series the observer sees, from stimulus onset (s).
        dt_s: its time step (s).
        params: the biophysical cone parameters (``"foveal"``, ``"peripheral"`` or a ``PhotocurrentParams``; None:
            the front end's photocurrent stage's, else ``"foveal"``).
        additive_noise: include the transduction noise (Angueyra & Rieke 2013) besides the photon noise.
        rate_bin_relative: cones whose background rates agree to this relative step share one impulse response.
    """

    stimulus_duration_s: float = 0.1
    window_s: float = 0.4
    dt_s: float = 1e-3
    params: object = None
    additive_noise: bool = True
    rate_bin_relative: float = 1e-3


class PhotocurrentResponses:
    r"""The cones' photocurrents to a flashed stimulus, linearised at an adapting background, with their noise.

    The cones are adapted to ``background`` (rates :math:`X_0 = \mu_0 / t_\text{int}` R*/s from
    :meth:`~retinatorch.FrontEnd.mean_excitations`); a stimulus with rates :math:`X` replaces it for
    ``stimulus_duration_s``. Each cone's current over the window of :math:`T` steps is the linear model
    (:class:`~retinatorch.PhotocurrentLinear`, ISETBio's ``osLinear`` idea) at its background,

    .. math:: I_n(t) = I_\text{ss}(X_{0,n}) + (X_n - X_{0,n})\,(K_n \circledast s)(t)

    with :math:`K_n` its impulse response (pA per R*/s for one step) and :math:`s` the stimulus's time course,
    convolved circularly over the window. The noise is Gaussian and stationary
    (:class:`StationaryGaussianNoise`): the photon noise at the background, white rates of variance
    :math:`X_{0,n}/\Delta t` through :math:`K_n`, plus the transduction noise of
    :mod:`retinatorch.photocurrent.noise`, so the covariance eigenvalues are
    :math:`\lambda_{j,n} = |\tilde K_{j,n}|^2 X_{0,n}/\Delta t + S(f_j)/(2\Delta t)`. Without the additive noise the
    photocurrents' d′ equals the excitations' over the stimulus duration at the background's variance (the filter
    loses nothing); the additive noise lowers it. The circular convolution and the background's variance are this
    model's approximations: a window long against the kernel (~0.3 s to decay to 1%) and small contrasts keep
    them small. Gradients flow through the stimulus's rates; the kernels and noise are the background's (fixed).
    They are a snapshot of the front end at construction: build the model again after changing the front end (a
    changed integration time is refused; other changes are not detected).

    Args:
        fe: the :class:`~retinatorch.FrontEnd` (its excitations and integration time).
        background: ``(1, P, H, W)`` the adapting stimulus (e.g. the uniform background of :func:`grating` at
            contrast 0).
        params: a :class:`PhotocurrentResponsesDefaults`; keyword arguments override its fields.

    Shape:
        ``mean_responses(stimuli)``: ``(B, P, H, W)`` -> ``(B, T, N)`` pA, :math:`T` = ``round(window_s / dt_s)``.
    """

    def __init__(self, fe: FrontEnd, background, *, params: PhotocurrentResponsesDefaults | None = None, **overrides):
        from .photocurrent import PhotocurrentLinear
        from .photocurrent.noise import noise_psd_pa2_per_hz

        if not isinstance(fe, FrontEnd):
            raise TypeError(f"fe must be a FrontEnd, got {type(fe).__name__}")
        params = PhotocurrentResponsesDefaults() if params is None else params
        if not isinstance(params, PhotocurrentResponsesDefaults):
            raise TypeError(f"params must be a PhotocurrentResponsesDefaults or None, got {type(params).__name__}")
        unknown = set(overrides) - set(PhotocurrentResponsesDefaults.__dataclass_fields__)
        if unknown:
            raise TypeError(f"unknown arguments {sorted(unknown)}")
        p = PhotocurrentResponsesDefaults(**{**params.__dict__, **overrides})
        dt = _checks.check_positive_scalar(p.dt_s, "dt_s")
        on = _checks.check_positive_scalar(p.stimulus_duration_s, "stimulus_duration_s")
        win = _checks.check_positive_scalar(p.window_s, "window_s")
        if on > win:
            raise ValueError(f"stimulus_duration_s ({on}) must not exceed window_s ({win})")
        self.front_end, self.settings = fe, p
        self.n_time, self.n_on = int(round(win / dt)), int(round(on / dt))
        bg = _checks.check_tensor(background, "background")
        bg = bg[None] if bg.ndim == 3 else bg
        if bg.ndim != 4 or bg.shape[0] != 1:
            raise ValueError(f"background must be one stimulus (1, P, H, W), got {tuple(bg.shape)}")
        t_int = fe.sampler.integration_time_s
        with torch.no_grad():
            rate = (fe.mean_excitations(bg)[0] / t_int).to("cpu", torch.float64)  # (N,) R*/s, its tables on the CPU
        if bool((rate <= 0).any()):
            raise ValueError("the background must excite every cone (rates > 0) for the linear photocurrent model")
        # one impulse response per background rate, binned to rate_bin_relative (its error is linear in the step)
        step = math.log1p(_checks.check_positive_scalar(p.rate_bin_relative, "rate_bin_relative"))
        key = torch.round(torch.log(rate) / step)
        uniq, inverse = torch.unique(key, return_inverse=True)
        pc_params = p.params
        if pc_params is None:
            pc_params = fe.photocurrent.params if fe.photocurrent is not None else "foveal"
        lin = PhotocurrentLinear(pc_params, torch.exp(uniq * step))
        kernel = lin.impulse_response(dt, self.n_time)[inverse]  # (N, T) pA per R*/s held one step
        self.steady_current_pa = lin.steady_current[inverse]  # (N,)
        self.background_rate = rate
        self._integration_time_s = t_int
        s = torch.zeros(self.n_time, dtype=torch.float64)
        s[: self.n_on] = 1.0
        kspec = torch.fft.rfft(kernel, dim=1)  # (N, F)
        #: (T, N) the current per R*/s of the stimulus's rate change, over the window (circular)
        self.step_response = torch.fft.irfft(kspec * torch.fft.rfft(s), n=self.n_time, dim=1).T.contiguous()
        ev = (kspec.real**2 + kspec.imag**2).T * (rate / dt)  # (F, N) photon noise through the kernels
        add = noise_psd_pa2_per_hz(torch.fft.rfftfreq(self.n_time, d=dt)) / (2 * dt)  # (F,)
        self._photon_ev, self._additive_ev = ev, add
        self.name = (
            f"cone photocurrents (pA, linearised at the background; {on * 1e3:g} ms stimulus, {win * 1e3:g} ms "
            f"window at {dt * 1e3:g} ms)"
        )

    def mean_responses(self, stimuli: torch.Tensor) -> torch.Tensor:
        t_int = self.front_end.sampler.integration_time_s
        if t_int != self._integration_time_s:
            raise ValueError(
                f"the front end's integration time changed ({self._integration_time_s} -> {t_int} s) since this "
                "PhotocurrentResponses was built at its background: build it again"
            )
        rate = self.front_end.mean_excitations(stimuli) / t_int  # (B, N)
        dx = rate - self.background_rate.to(rate)
        g = self.step_response.to(rate)
        return self.steady_current_pa.to(rate) + dx[:, None, :] * g[None]

    def noise_model(self, noise) -> NoiseModel:
        """``"poisson"`` (default): photon noise (Gaussian, at the background) plus, with ``additive_noise``, the
        transduction noise; or a :class:`NoiseModel` of ``(B, T, N)`` series."""
        if isinstance(noise, NoiseModel):
            return noise
        _checks.check_choice(noise, "noise", ("poisson",))
        ev = self._photon_ev
        name = "photon (Gaussian at the background)"
        if self.settings.additive_noise:
            ev = ev + self._additive_ev[:, None]
            name += " + transduction (Angueyra & Rieke 2013)"
        return StationaryGaussianNoise(ev, self.n_time, name=name)
