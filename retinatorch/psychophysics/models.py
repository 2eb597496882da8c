"""Response models of the computational observer: the front end's excitations, its photocurrents, any callable
(:mod:`retinatorch.psychophysics`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch

from .. import _checks
from ..frontend import FrontEnd
from ..photocurrent import PhotocurrentLinear
from ..photocurrent.noise import noise_psd_pa2_per_hz
from ..rgc import MidgetRGCLayer
from .noise import GaussianNoise, LinearPoissonNoise, NoiseModel, PoissonNoise, StationaryGaussianNoise

__all__ = ["ResponseModel", "PhotocurrentResponses", "PhotocurrentResponsesDefaults", "MidgetRGCResponses"]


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
        m = _FrontEndModel(model) if model.rgc is None else MidgetRGCResponses(model)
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


class MidgetRGCResponses:
    r"""The midget RGCs' responses to images, with the cones' Poisson noise carried through the layer
    (:class:`LinearPoissonNoise`) and, optionally, the layer's own additive Gaussian noise.

    The layer (:class:`~retinatorch.MidgetRGCLayer`, linear: no nonlinearity, no ``input_contrast``) maps the cones'
    counts :math:`n` ``(N,)`` to :math:`r = Wn + \sigma\varepsilon` ``(M,)``, :math:`W` its centre-minus-surround
    matrix (:meth:`~retinatorch.MidgetRGCLayer.linear_response` of the identity), :math:`n_k \sim
    \text{Poisson}(\mu_k)` with :math:`\mu` the front end's :meth:`~retinatorch.FrontEnd.mean_excitations`. The
    observer knows :math:`\mu`, so ``mean_responses`` returns the **cones'** rates ``(B, N)``, the parameters of the
    responses' law; the mRGCs' mean responses are ``noise_model().response_mean(mu)`` :math:`= W\mu` ``(B, M)``
    (``fe(x)`` without noise). d′ is :class:`LinearPoissonNoise`'s Gaussian-limit form, :math:`d'^2 = \Delta
    r^\top (W\,\mathrm{diag}(\bar\mu)\,W^\top + \sigma^2 I)^{+}\Delta r`. Without added noise and with :math:`W`
    injective (the fovea's one cone per ON and per OFF centre) it equals the cones' d′ exactly: the ideal observer
    of a linear, injective map's outputs is the inputs' (data processing); with ``noise_sd`` > 0, or where centres
    converge so that there are fewer cells than cones, it is lower. :func:`~retinatorch.psychophysics.dprime` of a
    front end built with ``FrontEnd.human(..., rgc="midget")`` uses this model.

    The layer's weights are read each time a noise model is made (once per call of
    :func:`~retinatorch.psychophysics.dprime`, :func:`~retinatorch.psychophysics.threshold`, ...; gradients reach
    learnable ones); a nonlinear layer is refused (its noise is not Gaussian-linear). The dense computation takes
    at most :data:`~retinatorch.psychophysics.LINEAR_NOISE_MAX_RESPONSES` cells and cones.

    Args:
        fe: the :class:`~retinatorch.FrontEnd` the stimuli are shown through (its cones feed the layer).
        layer: a :class:`~retinatorch.MidgetRGCLayer` over ``fe``'s cones (None: ``fe.rgc``).
        noise_sd: the additive Gaussian noise's standard deviation, response units (None: the layer's ``noise_sd``).
        poisson: carry the cones' Poisson noise through the layer (False: only the additive noise; needs
            ``noise_sd`` > 0).

    Shape:
        ``mean_responses(stimuli)``: ``(B, P, H, W)`` -> ``(B, N)`` cone rates (R* per integration time); the noisy
        responses ``(B, M)``.

    Example:
        >>> import torch, retinatorch as rt
        >>> wl = rt.wavelengths_nm(400, 700, 50)
        >>> fe = rt.FrontEnd.human(image_size=16, field_of_view_deg=0.25, wavelengths_nm=wl, rgc="midget",
        ...                        eccentricity_varying=False)
        >>> grey = torch.full((1, 3, 16, 16), 0.5, dtype=torch.float64)
        >>> plain = rt.FrontEnd(fe.display, fe.optics, fe.sampler, qe_error_budget_sd=fe.qe_error_budget_sd)  # no layer
        >>> d_rgc, d_cones = rt.dprime(fe, grey, grey * 1.01), rt.dprime(plain, grey, grey * 1.01)
        >>> bool(torch.allclose(d_rgc, d_cones, rtol=1e-9))  # the fovea's ON + OFF map is injective
        True
        >>> model = rt.MidgetRGCResponses(fe, noise_sd=1.0)
        >>> bool(rt.dprime(model, grey, grey * 1.01) < d_cones)
        True
    """

    def __init__(self, fe: FrontEnd, layer: MidgetRGCLayer | None = None, *, noise_sd=None, poisson: bool = True):
        if not isinstance(fe, FrontEnd):
            raise TypeError(f"fe must be a FrontEnd, got {type(fe).__name__}")
        layer = fe.rgc if layer is None else layer
        if layer is None:
            raise ValueError("fe has no rgc layer: pass layer= (a MidgetRGCLayer over its cones)")
        if not isinstance(layer, MidgetRGCLayer):
            raise TypeError(f"layer must be a MidgetRGCLayer, got {type(layer).__name__}")
        n = fe.sampler.n_cones
        if layer.n_cones != n:
            raise ValueError(f"layer pools {layer.n_cones} cones, but the front end's mosaic has {n}")
        if layer.nonlinearity is not None or layer.input_contrast:
            raise ValueError(
                "MidgetRGCResponses needs a linear layer (nonlinearity=None, input_contrast=False): the noise is "
                f"carried through W linearly; got nonlinearity={layer.nonlinearity!r}, "
                f"input_contrast={layer.input_contrast}"
            )
        sd = layer.noise_sd if noise_sd is None else noise_sd
        self.noise_sd = _checks.check_nonnegative_scalar(sd, "noise_sd")
        if not isinstance(poisson, bool):
            raise TypeError(f"poisson must be True or False, got {poisson!r}")
        if not poisson and self.noise_sd == 0:
            raise ValueError("poisson=False needs noise_sd > 0 (otherwise the responses have no noise)")
        self.front_end, self.layer, self.poisson = fe, layer, poisson
        self.name = f"midget RGC responses ({layer.n_cells} cells, linear centre - surround of {n} cones)"

    def weights(self) -> torch.Tensor:
        """``(M, N)`` the layer's linear map :math:`W`, float64 (its response to each cone alone)."""
        eye = torch.eye(self.layer.n_cones, dtype=torch.float64, device=self.layer.polarity.device)
        return self.layer.linear_response(eye).T

    def mean_responses(self, stimuli: torch.Tensor) -> torch.Tensor:
        """The cones' mean rates ``(B, N)`` (what the observer knows; the mRGCs' means are ``W`` times them)."""
        return self.front_end.mean_excitations(stimuli)

    def noise_model(self, noise) -> NoiseModel:
        """``"poisson"`` (default): :class:`LinearPoissonNoise` through the layer with ``noise_sd``; or a
        :class:`LinearPoissonNoise`."""
        if isinstance(noise, LinearPoissonNoise):
            return noise
        if isinstance(noise, NoiseModel):
            raise ValueError(
                "the mRGC responses' means are the cones' rates carried through the layer: noise must be 'poisson' "
                "or a LinearPoissonNoise; for another noise on the layer's outputs wrap it as "
                "ResponseModel(lambda x: layer(fe.mean_excitations(x)), noise, front_end=fe)"
            )
        _checks.check_choice(noise, "noise", ("poisson",))
        return LinearPoissonNoise(self.weights(), sigma=self.noise_sd, poisson=self.poisson)
