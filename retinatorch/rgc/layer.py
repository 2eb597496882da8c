r"""The midget RGC layer: cone excitations or photocurrents -> ON and OFF centre-surround responses.

For cell :math:`i` with polarity :math:`\pi_i = \pm1` (:data:`~retinatorch.rgc.ON_CENTER` / ``OFF_CENTER``), centre
weights :math:`C_{ij}` and surround weights :math:`S_{ij} = \sum_p P_{ip} H_{pj}` over the cones
(:class:`~retinatorch.rgc.MidgetRGCMosaic`), the linear response to the cones' signals :math:`x_j` is

.. math::

    g_i = \pi_i \Big(\sum_j C_{ij}\,x_j - \sum_p P_{ip} \sum_j H_{pj}\,x_j\Big),

two sparse products (CSR; :func:`retinatorch.mosaic.csr_matmul` semantics: differentiable in :math:`x` and, when
learnable, in the weights). Optionally, in this order:

* ``input_contrast``: the cones' signals are first taken as contrasts about each sample's (frame's) mean over the
  cones of their type, :math:`x_j \to x_j/\bar{x}_{c(j)} - 1` (L, M and S separately, from the mosaic's
  ``cone_types``; all cones together where it has none), so that a uniform field gives 0 whatever the types'
  sensitivities, and the rectifier sees increments and decrements symmetrically;
* ``temporal_filter`` (videos ``(B, T, N)`` only, ``dt_s`` required): a causal convolution over time with the
  difference of two gamma-shaped lobes (the form Chichilnisky & Kalmar 2002 fitted to primate RGC impulse responses),

  .. math::

      h(t) = \frac{g_1(t)}{\int g_1} - \beta\,\frac{g_2(t)}{\int g_2}, \qquad
      g_k(t) = (t/\tau_k)^n \exp\!\big(-n(t/\tau_k - 1)\big),

  each lobe peaking at :math:`t = \tau_k`, with :math:`\int h = 1 - \beta` (the sustained fraction). The defaults
  (:class:`MidgetRGCLayerDefaults`: :math:`\tau_1 = 30` ms, :math:`\tau_2 = 60` ms, :math:`n = 5`, :math:`\beta = 0.6`)
  are our choice of a biphasic, band-pass filter peaking near 30 ms, of the shape of midget cells' measured impulse
  responses, not fitted values; taps are the filter at the bin centres times ``dt_s``;
* ``nonlinearity``: ``"relu"`` (half-wave rectification, :math:`\max(g, 0)`) or ``"softplus"``; ``None`` keeps
  the linear response;
* ``noise_sd``: additive Gaussian noise of that standard deviation (response units), drawn from ``generator``.

``learnable=("center_weights", "surround_weights")`` makes the stored values of the centre weights :math:`C` and
of the surround's pooling weights :math:`P` ``nn.Parameter`` s (their sparsity pattern, the wiring, stays fixed);
otherwise they are buffers.

Shape:
    ``(B, N)`` -> ``(B, M)``; ``(B, T, N)`` -> ``(B, T, M)`` (N cones, M cells: ``mosaic.n_cones``, ``n_cells``).

References:
    Croner & Kaplan (1995) Vision Res. 35, 7, doi:10.1016/0042-6989(94)E0066-T. Watson (2014) J. Vis. 14(7):15,
    doi:10.1167/14.7.15. Chichilnisky & Kalmar (2002) Functional asymmetries in ON and OFF ganglion cells of primate
    retina. J. Neurosci. 22(7), 2737, doi:10.1523/JNEUROSCI.22-07-02737.2002.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from .. import _checks
from .._cache import DerivedCache, DerivedStateMixin
from ..mosaic.csr_ops import csr_matmul
from .mosaic import MidgetRGCMosaic

__all__ = ["MidgetRGCLayer", "MidgetRGCLayerDefaults", "temporal_impulse_response"]

LEARNABLE = ("center_weights", "surround_weights")
NONLINEARITIES = (None, "relu", "softplus")


@dataclass(frozen=True)
class MidgetRGCLayerDefaults:
    """Every default of :class:`MidgetRGCLayer`, in one place (module docstring)."""

    nonlinearity: str | None = None
    input_contrast: bool = False
    temporal_filter: bool = False
    tau1_s: float = 0.030
    tau2_s: float = 0.060
    filter_order: float = 5.0
    filter_beta: float = 0.6
    #: the filter's support, in multiples of tau2_s
    filter_duration: float = 5.0
    noise_sd: float = 0.0


DEFAULTS = MidgetRGCLayerDefaults()


def temporal_impulse_response(dt_s: float, params: MidgetRGCLayerDefaults | None = None, *, dtype=torch.float64):
    r"""The temporal filter's taps :math:`h((k + 1/2)\,\Delta t)\,\Delta t`, ``(K,)``, :math:`k = 0..K-1` covering
    ``filter_duration`` × ``tau2_s`` (module docstring); their sum approximates :math:`1 - \beta`.

    Example:
        >>> from retinatorch.rgc import temporal_impulse_response
        >>> round(float(temporal_impulse_response(1e-3).sum()), 3)  # 1 - beta
        0.4
    """
    p = DEFAULTS if params is None else params
    dt = _checks.check_positive_scalar(dt_s, "dt_s")
    k = max(1, int(math.ceil(p.filter_duration * p.tau2_s / dt)))
    t = (torch.arange(k, dtype=torch.float64) + 0.5) * dt
    n = float(p.filter_order)

    def lobe(tau):
        g = (t / tau) ** n * torch.exp(-n * (t / tau - 1.0))
        area = tau * math.exp(n) * math.gamma(n + 1.0) / n ** (n + 1.0)  # ∫ g dt
        return g / area

    return ((lobe(p.tau1_s) - p.filter_beta * lobe(p.tau2_s)) * dt).to(dtype)


class MidgetRGCLayer(DerivedStateMixin, nn.Module):
    """ON and OFF midget RGC responses from cone signals (module docstring).

    Args:
        mrgc_mosaic: a :class:`~retinatorch.rgc.MidgetRGCMosaic`.
        params: a :class:`MidgetRGCLayerDefaults` (None: the defaults); the keyword arguments below override it.
        nonlinearity: None (linear), ``"relu"`` or ``"softplus"``.
        input_contrast: take the inputs as contrasts about each sample's mean over the cones of their type.
        temporal_filter: filter videos over time (``forward(x, dt_s=...)``).
        noise_sd: additive Gaussian noise, standard deviation in response units (0: none).
        learnable: names among ``("center_weights", "surround_weights")`` to make ``nn.Parameter`` s.

    Shape:
        ``(B, N)`` -> ``(B, M)``; ``(B, T, N)`` -> ``(B, T, M)``.

    Example:
        >>> import torch, retinatorch as rt
        >>> cones = rt.ConeMosaic.generate(size_deg=0.2, center_deg=(3.0, 0.0))
        >>> layer = rt.MidgetRGCLayer(rt.MidgetRGCMosaic.generate(cones))
        >>> r = layer(torch.ones(2, cones.n_cones, dtype=torch.float64))  # a uniform field
        >>> bool(torch.allclose(r.abs(), 1 - layer.surround_to_center_ratio))  # centre 1 minus surround 0.47..
        True
    """

    def __init__(
        self,
        mrgc_mosaic: MidgetRGCMosaic,
        params: MidgetRGCLayerDefaults | None = None,
        *,
        nonlinearity: str | None = None,
        input_contrast: bool | None = None,
        temporal_filter: bool | None = None,
        noise_sd: float | None = None,
        learnable=(),
    ):
        super().__init__()
        if not isinstance(mrgc_mosaic, MidgetRGCMosaic):
            raise TypeError(f"mrgc_mosaic must be a MidgetRGCMosaic, got {type(mrgc_mosaic).__name__}")
        params, v = _checks.resolve_defaults(
            params,
            MidgetRGCLayerDefaults,
            nonlinearity=nonlinearity,
            input_contrast=input_contrast,
            temporal_filter=temporal_filter,
            noise_sd=noise_sd,
        )
        if v["nonlinearity"] not in NONLINEARITIES:
            raise ValueError(f"nonlinearity must be one of {list(NONLINEARITIES)}, got {v['nonlinearity']!r}")
        for name in ("input_contrast", "temporal_filter"):
            if not isinstance(v[name], bool):
                raise TypeError(f"{name} must be True or False, got {v[name]!r}")
        self.params = params
        self.nonlinearity = v["nonlinearity"]
        self.input_contrast = v["input_contrast"]
        self.temporal_filter = v["temporal_filter"]
        self.noise_sd = _checks.check_nonnegative_scalar(v["noise_sd"], "noise_sd")
        learnable = (learnable,) if isinstance(learnable, str) else tuple(learnable)
        for name in learnable:
            _checks.check_choice(name, "learnable", LEARNABLE)
        self.learnable = learnable
        #: the :class:`~retinatorch.rgc.MidgetRGCMosaic` the layer was built on (its positions, polarity, radii)
        self.mosaic = mrgc_mosaic
        self.n_cones, self.n_cells = mrgc_mosaic.n_cones, mrgc_mosaic.n_cells
        self.n_nodes = mrgc_mosaic.surround_node_positions_deg.shape[0]
        for prefix, t in (("center", mrgc_mosaic.center_weights), ("pool", mrgc_mosaic.surround_pool_weights)):
            self.register_buffer(f"{prefix}_crow", t.crow_indices().clone())
            self.register_buffer(f"{prefix}_col", t.col_indices().clone())
        node = mrgc_mosaic.surround_node_weights
        self.register_buffer("node_crow", node.crow_indices().clone())
        self.register_buffer("node_col", node.col_indices().clone())
        self.register_buffer("node_values", node.values().clone())
        for name, t in (
            ("center_weights", mrgc_mosaic.center_weights.values().clone()),
            ("surround_weights", mrgc_mosaic.surround_pool_weights.values().clone()),
        ):
            attr = f"{name}_values"
            if name in learnable:
                setattr(self, attr, nn.Parameter(t))
            else:
                self.register_buffer(attr, t)
        self.register_buffer("polarity", mrgc_mosaic.polarity.to(torch.float64))
        self.register_buffer("surround_to_center_ratio", mrgc_mosaic.surround_to_center_ratio.clone())
        types = mrgc_mosaic.cone_types
        self.register_buffer(
            "cone_types", torch.zeros(self.n_cones, dtype=torch.int64) if types is None else types.to(torch.int64)
        )
        # the weights cast to the input's dtype, kept until they change (not kept for learnable ones in grad mode)
        self._derived = DerivedCache()

    def _values(self, name: str, dtype) -> torch.Tensor:
        t = getattr(self, name)
        if t.dtype == dtype:
            return t
        return self._derived.get(name, (t,), lambda: t.to(dtype), key=dtype)

    def extra_repr(self) -> str:
        return (
            f"n_cones={self.n_cones}, n_cells={self.n_cells}, nonlinearity={self.nonlinearity}, "
            f"temporal_filter={self.temporal_filter}, learnable={self.learnable}"
        )

    def linear_response(self, x: torch.Tensor) -> torch.Tensor:
        """``(R, N)`` -> ``(R, M)``: :math:`\\pi(Cx - PHx)` (module docstring), in ``x``'s dtype."""
        xt = x.transpose(0, 1)  # (N, R)
        dt = x.dtype
        center = csr_matmul(
            self.center_crow, self.center_col, self._values("center_weights_values", dt), xt, self.n_cells
        )
        nodes = csr_matmul(self.node_crow, self.node_col, self._values("node_values", dt), xt, self.n_nodes)
        surround = csr_matmul(
            self.pool_crow, self.pool_col, self._values("surround_weights_values", dt), nodes, self.n_cells
        )
        return (self._values("polarity", dt)[:, None] * (center - surround)).transpose(0, 1)

    def forward(self, x: torch.Tensor, *, dt_s: float | None = None, generator=None) -> torch.Tensor:
        """Responses ``(B, M)`` of ``(B, N)`` signals, or ``(B, T, M)`` of ``(B, T, N)`` (``dt_s``, seconds, for the
        temporal filter)."""
        x = _checks.check_tensor(x, "x")
        _checks.check_ndim(x, "x", (2, 3), "(B, N) cone excitations or (B, T, N) photocurrents")
        if x.shape[-1] != self.n_cones:
            raise ValueError(
                f"x must have {self.n_cones} cones on its last axis (the mosaic's), got shape {tuple(x.shape)}"
            )
        _checks.check_finite(x, "x")
        lead = x.shape[:-1]
        flat = x.reshape(-1, self.n_cones)
        if self.input_contrast:
            onehot = nn.functional.one_hot(self.cone_types, 3).to(flat.dtype)  # (N, 3)
            means = (flat @ onehot) / onehot.sum(0).clamp(min=1)  # (R, 3): each type's mean per sample
            ref = means[:, self.cone_types]
            if _checks.input_checks_enabled() and bool((ref == 0).any()):
                raise ValueError(
                    "input_contrast needs a non-zero mean over each cone type's cones in every sample; got a zero mean"
                )
            flat = flat / ref - 1.0
        g = self.linear_response(flat).reshape(*lead, self.n_cells)
        if self.temporal_filter and x.ndim == 3:
            if dt_s is None:
                raise ValueError("dt_s (the frame interval, seconds) is required to filter a video over time")
            taps = temporal_impulse_response(dt_s, self.params, dtype=g.dtype).to(g.device)
            b, t, m = g.shape
            seq = g.permute(0, 2, 1).reshape(b * m, 1, t)
            seq = nn.functional.pad(seq, (taps.numel() - 1, 0))
            g = nn.functional.conv1d(seq, taps.flip(0)[None, None]).reshape(b, m, t).permute(0, 2, 1)
        if self.nonlinearity == "relu":
            g = torch.relu(g)
        elif self.nonlinearity == "softplus":
            g = nn.functional.softplus(g)
        if self.noise_sd > 0:
            g = g + self.noise_sd * torch.randn(g.shape, generator=generator, dtype=g.dtype, device=g.device)
        return g
