r"""A computational observer on the front end's noisy responses: d′, 2AFC percent correct, thresholds, CSFs.

The task throughout is two-alternative forced choice (2AFC) between two stimuli :math:`a` and :math:`b` whose
noise-free mean responses :math:`\mu_a, \mu_b` are known exactly to the observer (signal known exactly), as in
ISETBio's ISETBioCSFGenerator. The responses are any response model's (section *Response models* below): the
cone excitations of a :class:`~retinatorch.FrontEnd` with their Poisson photon noise (the default), the cones'
photocurrents with photon and transduction noise (:class:`PhotocurrentResponses`), the midget RGCs with the cones'
Poisson noise carried through the linear layer (:class:`MidgetRGCResponses`, :class:`LinearPoissonNoise`), or any
callable of the stimuli with a stated :class:`GaussianNoise`.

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
* a :class:`~retinatorch.FrontEnd` with a midget RGC layer (``FrontEnd.human(..., rgc="midget")``): its mRGCs,
  :class:`MidgetRGCResponses` (the cones' Poisson noise through the layer, plus the layer's ``noise_sd``); without
  added noise and with the fovea's injective ON + OFF map, d′ is the cones' exactly (data processing);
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

from .gratings import CSF, GratingStimulus, csf, encode_linear, grating
from .models import MidgetRGCResponses, PhotocurrentResponses, PhotocurrentResponsesDefaults, ResponseModel
from .noise import (
    LINEAR_NOISE_MAX_RESPONSES,
    POISSON_FORMS,
    GaussianNoise,
    LinearPoissonNoise,
    NoiseModel,
    PoissonNoise,
    StationaryGaussianNoise,
)
from .observer import (
    AFFINE_RTOL,
    OBSERVERS,
    SVMDefaults,
    Threshold,
    TwoAFCResult,
    dprime,
    dprime_from_means,
    dprime_to_percent_correct_2afc,
    percent_correct_2afc,
    percent_correct_to_dprime_2afc,
    threshold,
)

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
    "LinearPoissonNoise",
    "ResponseModel",
    "PhotocurrentResponses",
    "PhotocurrentResponsesDefaults",
    "MidgetRGCResponses",
    "SVMDefaults",
    "POISSON_FORMS",
    "LINEAR_NOISE_MAX_RESPONSES",
    "OBSERVERS",
    "AFFINE_RTOL",
]
