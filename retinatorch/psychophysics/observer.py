"""The ideal and learned observers: d′, 2AFC Monte Carlo and thresholds (:mod:`retinatorch.psychophysics`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, NamedTuple

import torch

from .. import _checks
from .models import _resolve
from .noise import NoiseModel, PoissonNoise, _flat

__all__ = [
    "dprime",
    "dprime_from_means",
    "dprime_to_percent_correct_2afc",
    "percent_correct_to_dprime_2afc",
    "percent_correct_2afc",
    "threshold",
    "Threshold",
    "TwoAFCResult",
    "SVMDefaults",
    "OBSERVERS",
    "AFFINE_RTOL",
]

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
    r"""The ideal observer's d′ between two stimuli whose mean responses it knows (:mod:`retinatorch.psychophysics`).

    Args:
        model: a :class:`~retinatorch.FrontEnd` (its cone excitations) or a response model
            (:mod:`retinatorch.psychophysics`).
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
        model: a :class:`~retinatorch.FrontEnd` or a response model (:mod:`retinatorch.psychophysics`).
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
            w = (nm.response_mean(mu_b[None]) - nm.response_mean(mu_a[None])).reshape(-1)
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
