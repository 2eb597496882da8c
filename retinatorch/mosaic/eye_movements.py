r"""Fixational eye movements: drift (Mergenthaler & Engbert 2007, ISETBio ``fixationalEM``) and microsaccades.

Drift, per axis, in 1 ms steps (ISETBio's defaults, from the paper):

.. math::

    f_t = \lambda \tanh(\epsilon\, w_{t-\tau}), \qquad
    w_{t+1} = (1-\gamma)\,w_t - f_t + \xi_t, \qquad
    x_{t+1} = x_t + w_{t+1} + \eta_t

with control gain γ = 0.25, feedback gain λ = 0.15, steepness ε = 1.1, delays τ = 70 ms (horizontal)
and 40 ms (vertical), control noise ξ ~ N(0, 0.075²), position noise η ~ N(0, 0.35²); positions are
scaled by 0.5 arcmin per model unit (ISETBio's ``scalarToArcMin``, matching the drift speeds of
Cherici et al. 2012). The first 2 s are discarded (the delayed loop settles) and paths start at 0.

Microsaccades (``microsaccade_type``, ISETBio's ``microSaccadeType``) start after inter-saccade intervals
Γ(shape 5, mean 0.45 s), rounded to whole model steps and counted from the end of the previous onset; each
one moves the eye at a speed drawn from N(39, 2²) deg/s, in equal steps over a duration of
round(amplitude / speed) model steps (at least 2 ms). Where it aims depends on the strategy:

- ``"heatmap/fixation based"`` (the default, as in ISETBio): the target is the node of a square grid
  (40 arcmin wide, 2 arcmin spacing; positions relative to the fixation point, the position one model step
  before the path's first sample) where

  .. math::

      L(\mathbf{r}) = w\,\bigl(1 - H(\mathbf{r}) / \max H\bigr)
          + (1 - w)\, e^{-\lVert \mathbf{r} \rVert^2 / (2\sigma_f^2)}

  is largest (ISETBio's ``posOfMaxLikelihood``; ties go to the first node in column-major order, as
  Matlab's ``max``), with w = 0.5 and σ_f = 15 arcmin (``computeMicrosaccadeTargetLikelihoodSpatialMap``).
  H is the heat map of recently visited positions (``updateHeatMap``): the positions since the end of the
  settling time are counted per grid node in 10 ms bins, each bin blurred by a 7 × 7 node Gaussian of
  s.d. 4 arcmin, and the last 49 completed bins summed with the weights

  .. math::

      v_a = \frac{e^{-a\,\Delta t/\tau} - e^{-48\,\Delta t/\tau}}{1 - e^{-48\,\Delta t/\tau}},
      \qquad a = 0 \text{ (newest)}, \dots, 48, \qquad \Delta t = 10\text{ ms},\ \tau = 0.5\text{ s}

  (while fewer than 49 bins exist, bin ``b`` counted from the first gets ``v_{48-b}``, as ISETBio's
  truncated kernel). The jump is ``target − position + j`` with one jitter ``j`` ~ Γ(shape 5, mean 0.3 arcmin)
  added to both components (ISETBio's ``positionJitter``), so the eye returns towards recently unvisited
  places near fixation and a fixating eye stays within a few arcmin of the fixation point.
  Deliberate differences from ISETBio: an empty heat map (no completed bin yet, or the eye off the grid for
  the whole memory) counts as zero, where ISETBio's 0/0 sends the eye to the grid's corner; ISETBio passes
  its ``heatMapKernelSpaceConstantArcMin`` = 2 to ``fspecial`` as pixels, i.e. an s.d. of 2 nodes = 4 arcmin,
  which is the value stored here (in arcmin) with the kernel's half-width of 3 nodes = 6 arcmin.
- ``"stats based"`` (retinatorch's default up to 0.1.0; a simplification of ISETBio's ``'stats based'``):
  amplitudes Γ(shape 4, mean 8 arcmin), duration = amplitude/speed; direction back towards the fixation
  point with 15° s.d. jitter when the eye has drifted more than half the amplitude away, else uniformly
  random; a microsaccade starts only after the previous one has ended. The paths wander like a random walk.
- ``"none"``: drift only (as ``microsaccades=False``).

Measured on 2 s paths (``benchmarks/eye_movements_stats.py``; ± one standard error): ISETBio's ``fixationalEM`` run
under Octave (150 paths) against this default (400 paths): drift speed, median of 1 ms steps, 3.67 ± 0.01 vs
3.66 deg/s; microsaccades 1.96 ± 0.04 vs 2.03 ± 0.02 per s, median amplitude 10.9 ± 0.1 vs 10.7 ± 0.1 arcmin;
distance from the start at 0.5 / 1 / 2 s, root mean square over paths, 6.9 / 7.1 / 7.3 (± 0.3) vs 7.0 / 7.6 / 6.8
(± 0.2) arcmin, where "stats based" wanders to 8.9 / 12.5 / 15.5 arcmin. The heat-map strategy costs about twice
the drift-only loop.

References:
    Mergenthaler & Engbert (2007) Phys. Rev. Lett. 98, 138104, doi:10.1103/PhysRevLett.98.138104.
    Martinez-Conde et al. (2009) Nat. Rev. Neurosci. 10, 333 (microsaccade statistics).
    Cherici, Kuang, Poletti & Rucci (2012) J. Vis. 12(6):31, doi:10.1167/12.6.31.
    ISETBio ``fixationalEM`` (Cottaris, Brainard et al.): ``checkForMicroSaccadeEpoch.m``, ``updateHeatMap.m``,
    ``computeMicrosaccadeTargetLikelihoodSpatialMap.m``, ``posOfMaxLikelihood.m``, ``setDefaultParams.m``,
    https://github.com/isetbio/isetbio (eyemovement/fixationalEyeMovements/@fixationalEM).
"""

from __future__ import annotations

import dataclasses
import math
import operator
from dataclasses import dataclass

import torch

from .. import _checks
from ..memory import check_memory

__all__ = ["FixationalEyeMovements", "FixationalEyeMovementsDefaults", "MICROSACCADE_TYPES"]

#: the microsaccade strategies (ISETBio's ``microSaccadeType`` strings; module docstring)
MICROSACCADE_TYPES = ("heatmap/fixation based", "stats based", "none")


def _interval_means(path: torch.Tensor, step_s: float, sample_time_s: float, t_out: int) -> torch.Tensor:
    """Means ``(B, t_out, 2)`` of a path held constant over each model step (``path`` ``(B, n, 2)``, step ``j``
    covering ``[j, j + 1)`` steps) over the intervals ``[k r, (k + 1) r)``, ``r = sample_time_s / step_s``: each
    step weighted by its overlap with the interval, in step units (so ``r = 1`` returns ``path`` itself, bit for
    bit, and a whole ``r`` the mean of its ``r`` steps), summed in float64."""
    b, n, _ = path.shape
    dev = path.device
    r = sample_time_s / step_s
    slots = math.ceil(r) + 1  # the most steps one interval can touch
    start = torch.arange(t_out, dtype=torch.float64, device=dev) * r  # (t_out,) in steps
    end = start + r
    j = start.floor()[:, None] + torch.arange(slots, dtype=torch.float64, device=dev)  # (t_out, slots)
    overlap = (torch.minimum(end[:, None], j + 1) - torch.maximum(start[:, None], j)).clamp(min=0.0)
    overlap = torch.where(j < n, overlap, 0.0)
    idx = j.long().clamp(max=n - 1)
    weighted = path.to(torch.float64)[:, idx] * overlap[None, :, :, None]  # (B, t_out, slots, 2)
    return (weighted.sum(2) / r).to(path.dtype)


@dataclass(frozen=True)
class FixationalEyeMovementsDefaults:
    """Every default of :class:`FixationalEyeMovements`, in one place (the model and ISETBio's values are in
    the module docstring).

    Attributes:
        control_gamma: drift control gain γ (per 1 ms step).
        control_noise_sd: control noise ξ s.d., model units.
        position_noise_sd: position noise η s.d., model units.
        feedback_gain: delayed-feedback gain λ.
        feedback_steepness: feedback steepness ε.
        feedback_delay_s: feedback delays τ ``(horizontal, vertical)``, s.
        arcmin_per_unit: arcmin per model unit (ISETBio's ``scalarToArcMin``).
        stabilization_s: settling time discarded before each path, s.
        microsaccades: whether microsaccades are added to the drift (False: as ``microsaccade_type="none"``).
        microsaccade_type: the strategy, one of :data:`MICROSACCADE_TYPES` (ISETBio's ``microSaccadeType``;
            module docstring): ``"heatmap/fixation based"`` (ISETBio's default), ``"stats based"`` (retinatorch's
            default up to 0.1.0) or ``"none"``.
        microsaccade_mean_interval_s: mean inter-saccade interval, s.
        microsaccade_interval_shape: Gamma shape of the inter-saccade intervals.
        microsaccade_mean_amplitude_arcmin: mean microsaccade amplitude, arcmin ("stats based" only).
        microsaccade_amplitude_shape: Gamma shape of the amplitudes ("stats based" only).
        microsaccade_speed_deg_s: mean microsaccade speed, deg/s.
        microsaccade_speed_sd_deg_s: s.d. of the microsaccade speed, deg/s.
        microsaccade_min_duration_s: shortest microsaccade, s.
        microsaccade_direction_jitter_deg: s.d. of the return direction's jitter, degrees ("stats based" only).
        microsaccade_target_jitter_arcmin: mean of the target jitter added to both components of each jump,
            arcmin (ISETBio's ``microSaccadeTargetJitterArcMin``; "heatmap/fixation based" only, as the fields below).
        microsaccade_target_jitter_shape: Gamma shape of the target jitter.
        fixation_map_sigma_arcmin: s.d. σ_f of the Gaussian around the fixation point, arcmin (ISETBio's
            ``fixationMapSpaceConstantArcMin``).
        heat_map_weight: weight w of the heat map against the fixation Gaussian, in [0, 1] (``heatMapWeight``).
        heat_map_width_arcmin: width of the square target grid, arcmin (``heatMapWidthArcMin``).
        heat_map_spacing_arcmin: spacing of its nodes, arcmin (``heatMapSpatialSampleArcMin``).
        heat_map_bin_s: time bin of the heat map, s (``heatMapTemporalSampleSeconds``).
        heat_map_time_constant_s: time constant τ of the heat map's memory, s (``heatMapKernelTimeConstantSeconds``).
        heat_map_kernel_sigma_arcmin: s.d. of the heat map's spatial blur, arcmin (ISETBio's effective value:
            module docstring).
        heat_map_kernel_half_width_arcmin: half-width of the blur kernel, arcmin (rounded to whole nodes).
        step_s: the model's time step, s (also the default ``sample_time_s`` of :meth:`FixationalEyeMovements.sample`).
    """

    control_gamma: float = 0.25
    control_noise_sd: float = 0.075
    position_noise_sd: float = 0.35
    feedback_gain: float = 0.15
    feedback_steepness: float = 1.1
    feedback_delay_s: tuple = (0.070, 0.040)
    arcmin_per_unit: float = 0.5
    stabilization_s: float = 2.0
    microsaccades: bool = True
    microsaccade_type: str = "heatmap/fixation based"
    microsaccade_mean_interval_s: float = 0.45
    microsaccade_interval_shape: float = 5.0
    microsaccade_mean_amplitude_arcmin: float = 8.0
    microsaccade_amplitude_shape: float = 4.0
    microsaccade_speed_deg_s: float = 39.0
    microsaccade_speed_sd_deg_s: float = 2.0
    microsaccade_min_duration_s: float = 0.002
    microsaccade_direction_jitter_deg: float = 15.0
    microsaccade_target_jitter_arcmin: float = 0.3
    microsaccade_target_jitter_shape: float = 5.0
    fixation_map_sigma_arcmin: float = 15.0
    heat_map_weight: float = 0.5
    heat_map_width_arcmin: float = 40.0
    heat_map_spacing_arcmin: float = 2.0
    heat_map_bin_s: float = 0.010
    heat_map_time_constant_s: float = 0.5
    heat_map_kernel_sigma_arcmin: float = 4.0
    heat_map_kernel_half_width_arcmin: float = 6.0
    step_s: float = 0.001


_FIELDS = tuple(f.name for f in dataclasses.fields(FixationalEyeMovementsDefaults))


class FixationalEyeMovements:
    """Generator of batched fixational eye-movement paths (module docstring for the model).

    Args:
        params: a :class:`FixationalEyeMovementsDefaults` (None: the defaults) holding every model constant.

    Every other keyword argument (``control_gamma``, ..., ``step_s``) is the field of
    :class:`FixationalEyeMovementsDefaults` of that name (None: from ``params``); an explicit value overrides
    ``params``. Each model constant is a read-only attribute of the same name; :attr:`params` holds them all (the
    keyword overrides applied). Instances compare equal and hash by :attr:`params`.

    Raises:
        TypeError: ``params`` is not a :class:`FixationalEyeMovementsDefaults`; ``microsaccade_type`` is not a string.
        ValueError: ``microsaccade_type`` is not one of :data:`MICROSACCADE_TYPES`; a heat-map setting out of range
            (checked for ``"heatmap/fixation based"`` only).

    Example:
        >>> em = FixationalEyeMovements()
        >>> em.sample(4, duration_s=0.5, sample_time_s=0.005, generator=torch.Generator().manual_seed(0)).shape
        torch.Size([4, 100, 2])
        >>> FixationalEyeMovements(FixationalEyeMovementsDefaults(microsaccades=False), step_s=0.002).params.step_s
        0.002
        >>> em.microsaccade_type, FixationalEyeMovements(microsaccade_type="stats based").microsaccade_type
        ('heatmap/fixation based', 'stats based')
    """

    __slots__ = ("params",)

    def __init__(
        self,
        params: FixationalEyeMovementsDefaults | None = None,
        *,
        control_gamma: float | None = None,
        control_noise_sd: float | None = None,
        position_noise_sd: float | None = None,
        feedback_gain: float | None = None,
        feedback_steepness: float | None = None,
        feedback_delay_s: tuple | None = None,
        arcmin_per_unit: float | None = None,
        stabilization_s: float | None = None,
        microsaccades: bool | None = None,
        microsaccade_type: str | None = None,
        microsaccade_mean_interval_s: float | None = None,
        microsaccade_interval_shape: float | None = None,
        microsaccade_mean_amplitude_arcmin: float | None = None,
        microsaccade_amplitude_shape: float | None = None,
        microsaccade_speed_deg_s: float | None = None,
        microsaccade_speed_sd_deg_s: float | None = None,
        microsaccade_min_duration_s: float | None = None,
        microsaccade_direction_jitter_deg: float | None = None,
        microsaccade_target_jitter_arcmin: float | None = None,
        microsaccade_target_jitter_shape: float | None = None,
        fixation_map_sigma_arcmin: float | None = None,
        heat_map_weight: float | None = None,
        heat_map_width_arcmin: float | None = None,
        heat_map_spacing_arcmin: float | None = None,
        heat_map_bin_s: float | None = None,
        heat_map_time_constant_s: float | None = None,
        heat_map_kernel_sigma_arcmin: float | None = None,
        heat_map_kernel_half_width_arcmin: float | None = None,
        step_s: float | None = None,
    ):
        if params is None:
            params = FixationalEyeMovementsDefaults()
        if not isinstance(params, FixationalEyeMovementsDefaults):
            raise TypeError(f"params must be a FixationalEyeMovementsDefaults or None, got {type(params).__name__}")
        given = dict(
            control_gamma=control_gamma,
            control_noise_sd=control_noise_sd,
            position_noise_sd=position_noise_sd,
            feedback_gain=feedback_gain,
            feedback_steepness=feedback_steepness,
            feedback_delay_s=feedback_delay_s,
            arcmin_per_unit=arcmin_per_unit,
            stabilization_s=stabilization_s,
            microsaccades=microsaccades,
            microsaccade_type=microsaccade_type,
            microsaccade_mean_interval_s=microsaccade_mean_interval_s,
            microsaccade_interval_shape=microsaccade_interval_shape,
            microsaccade_mean_amplitude_arcmin=microsaccade_mean_amplitude_arcmin,
            microsaccade_amplitude_shape=microsaccade_amplitude_shape,
            microsaccade_speed_deg_s=microsaccade_speed_deg_s,
            microsaccade_speed_sd_deg_s=microsaccade_speed_sd_deg_s,
            microsaccade_min_duration_s=microsaccade_min_duration_s,
            microsaccade_direction_jitter_deg=microsaccade_direction_jitter_deg,
            microsaccade_target_jitter_arcmin=microsaccade_target_jitter_arcmin,
            microsaccade_target_jitter_shape=microsaccade_target_jitter_shape,
            fixation_map_sigma_arcmin=fixation_map_sigma_arcmin,
            heat_map_weight=heat_map_weight,
            heat_map_width_arcmin=heat_map_width_arcmin,
            heat_map_spacing_arcmin=heat_map_spacing_arcmin,
            heat_map_bin_s=heat_map_bin_s,
            heat_map_time_constant_s=heat_map_time_constant_s,
            heat_map_kernel_sigma_arcmin=heat_map_kernel_sigma_arcmin,
            heat_map_kernel_half_width_arcmin=heat_map_kernel_half_width_arcmin,
            step_s=step_s,
        )
        params = dataclasses.replace(params, **{k: v for k, v in given.items() if v is not None})
        if len(tuple(params.feedback_delay_s)) != 2:
            raise ValueError(f"feedback_delay_s must be (horizontal, vertical) seconds, got {params.feedback_delay_s}")
        _checks.check_positive_scalar(params.step_s, "step_s")
        if not isinstance(params.microsaccade_type, str):
            raise TypeError(
                f"microsaccade_type must be one of {list(MICROSACCADE_TYPES)}, got {params.microsaccade_type!r} "
                f"({type(params.microsaccade_type).__name__})"
            )
        _checks.check_choice(params.microsaccade_type, "microsaccade_type", MICROSACCADE_TYPES)
        if params.microsaccade_type == "heatmap/fixation based":
            for name in (
                "microsaccade_target_jitter_arcmin",
                "fixation_map_sigma_arcmin",
                "heat_map_width_arcmin",
                "heat_map_spacing_arcmin",
                "heat_map_bin_s",
                "heat_map_time_constant_s",
                "heat_map_kernel_sigma_arcmin",
            ):
                _checks.check_positive_scalar(getattr(params, name), name)
            jitter_shape = _checks.check_positive_scalar(
                params.microsaccade_target_jitter_shape, "microsaccade_target_jitter_shape"
            )
            if jitter_shape < 1:  # the Gamma sampler's range
                raise ValueError(
                    f"microsaccade_target_jitter_shape must be >= 1, got {params.microsaccade_target_jitter_shape!r}"
                )
            w = params.heat_map_weight
            if isinstance(w, (bool, str)) or not (isinstance(w, (int, float)) and 0 <= w <= 1):
                raise ValueError(f"heat_map_weight must be a number in [0, 1], got {w!r}")
            if not (
                isinstance(params.heat_map_kernel_half_width_arcmin, (int, float))
                and params.heat_map_kernel_half_width_arcmin >= 0
            ):
                raise ValueError(
                    "heat_map_kernel_half_width_arcmin must be a number >= 0, got "
                    f"{params.heat_map_kernel_half_width_arcmin!r}"
                )
            _heat_map_geometry(params)  # a memory too short for ISETBio's kernel raises here
        object.__setattr__(self, "params", params)

    def __setattr__(self, name, value):
        raise AttributeError(f"FixationalEyeMovements is immutable: build a new one with {name}=... instead")

    def __eq__(self, other):
        return isinstance(other, FixationalEyeMovements) and self.params == other.params

    def __hash__(self):
        return hash(self.params)

    def __repr__(self):
        return f"FixationalEyeMovements({self.params!r})"

    def __reduce__(self):  # pickling and copying rebuild from params (no attribute setting)
        return (FixationalEyeMovements, (self.params,))

    def sample(
        self,
        batch_size: int,
        *,
        duration_s: float,
        sample_time_s: float | None = None,
        generator: torch.Generator | None = None,
        dtype=torch.float64,
        device=None,
    ) -> torch.Tensor:
        r"""Paths ``(B, T, 2)`` in degrees (x, y), T = round(duration / sample_time), starting at (0, 0).

        The model runs at ``step_s`` (1 ms), each position held for its step. Output sample :math:`k` is the exact
        mean of that piecewise-constant path over its interval,

        .. math:: \bar{\mathbf x}_k = \frac{1}{T_s}\int_{kT_s}^{(k+1)T_s} \mathbf x(t)\,dt,

        for any ``sample_time_s`` :math:`T_s`: a whole number of steps gives the mean of those steps, and video
        frame rates (24, 25, 30, 60 fps) weight the steps a frame boundary splits by their overlap. The integral
        is taken from the path's cumulative sum in float64.

        Args:
            batch_size: number of paths B, an integer >= 0 (0: an empty ``(0, T, 2)`` result).
            duration_s: length of each path, s.
            sample_time_s: output sampling interval, s, > 0, any value (None: ``step_s``); e.g. ``1 / 30`` for a
                30 fps video.
            generator: the random source (on ``device``); None: torch's default generator of ``device``.
            dtype: a floating-point dtype, of the computation and the result (float64 by default).
            device: where the paths are drawn and returned (None: the generator's device, else the CPU).

        Returns:
            ``(B, T, 2)`` degrees, ``dtype``, on ``device``.

        Raises:
            TypeError: a batch size that is not an integer (2.5, "2", True), a dtype that is not a floating-point
                ``torch.dtype``, a generator that is not a ``torch.Generator``.
            ValueError: a negative batch size, a bad duration or sampling interval, or a generator on another
                device than ``device``.
        """
        b = _check_batch_size(batch_size)
        if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise TypeError(f"dtype must be a floating-point torch.dtype (e.g. torch.float64), got {dtype!r}")
        device = _resolve_device(generator, device)
        duration_s = _checks.check_positive_scalar(duration_s, "duration_s")
        sample_time_s = self.step_s if sample_time_s is None else sample_time_s
        sample_time_s = _checks.check_positive_scalar(sample_time_s, "sample_time_s")
        t_out = int(round(duration_s / sample_time_s))
        if b == 0 or t_out == 0:  # nothing to draw (and no 2 s settling loop to run for it)
            return torch.zeros(b, t_out, 2, dtype=dtype, device=device)
        # the model steps that cover the t_out intervals (a step split by the last boundary counts; 1e-6 of a step
        # absorbs the round-off of t_out * sample_time_s for whole multiples)
        n_keep = max(1, math.ceil(t_out * sample_time_s / self.step_s - 1e-6))
        n_stab = int(round(self.stabilization_s / self.step_s))
        n = n_keep + n_stab
        kind = self.microsaccade_type if self.microsaccades else "none"
        heat = kind == "heatmap/fixation based"
        # the noise, drift and position paths at the model step, (n, B, 2) each, the output, and for the heat map
        # the grid node visited at each step after the settling time ((n - n_stab, B) int32)
        check_memory(
            torch.empty((), dtype=dtype).element_size() * b * 2 * (4 * (n + 1) + t_out)
            + (4 * b * n_keep if heat else 0),
            f"FixationalEyeMovements.sample ({b} paths x {n} model steps of {self.step_s * 1e3:g} ms)",
            "draw fewer paths, or shorter ones, at a time",
            device=device,
        )
        g = generator
        kw = dict(dtype=dtype, device=device)
        delays = [int(round(d / self.step_s)) for d in self.feedback_delay_s]
        xi = torch.randn(n, b, 2, generator=g, **kw) * self.control_noise_sd
        eta = torch.randn(n, b, 2, generator=g, **kw) * self.position_noise_sd
        w = torch.zeros(n + 1, b, 2, **kw)
        x = torch.zeros(n + 1, b, 2, **kw)
        ms_left = torch.zeros(b, dtype=torch.long, device=device)
        ms_step = torch.zeros(b, 2, **kw)
        if heat:
            grid = _HeatMapTargets(self, b, n - n_stab, dtype, device)
            next_ms = n_stab + self._intervals_isetbio(b, g, dtype, device)
        else:
            next_ms = n_stab + self._intervals(b, g, dtype, device)
        # the delayed feedback of a block of `block` steps needs only controls computed before the block, so its
        # tanh runs once per block (a tanh per step and axis cost ms each on a loaded multi-threaded CPU)
        block = max(1, min(delays))
        fb_block = torch.zeros(block, b, 2, **kw)
        for t in range(n):
            if t % block == 0:
                fb_block.zero_()
                t1 = min(n, t + block)
                for axis, d in enumerate(delays):
                    lo = max(t, d + 1)  # feedback from step d + 1 on
                    if lo < t1:
                        fb_block[lo - t : t1 - t, :, axis] = self.feedback_gain * torch.tanh(
                            self.feedback_steepness * w[lo - d : t1 - d, :, axis]
                        )
            fb = fb_block[t % block]
            w[t + 1] = (1 - self.control_gamma) * w[t] - fb + xi[t]
            step = w[t + 1] + eta[t]
            if heat:
                x[t + 1] = x[t] + step + ms_step * (ms_left > 0)[:, None]
                ms_left = (ms_left - 1).clamp(min=0)
                if t >= n_stab:
                    self._fixation_based_step(t, n_stab, x, grid, next_ms, ms_step, ms_left, g)
                continue
            if kind == "stats based" and t >= n_stab:
                start = (next_ms <= t) & (ms_left == 0)
                if bool(start.any()):
                    idx = torch.nonzero(start).flatten()
                    amp, dur = self._amplitude_duration(idx.numel(), g, dtype, device)
                    direction = self._direction(x[t, idx], amp, g, dtype, device)
                    ms_step[idx] = direction * (amp / dur)[:, None]
                    ms_left[idx] = dur.long()
                    next_ms[idx] = t + self._intervals(idx.numel(), g, dtype, device)
                moving = ms_left > 0
                step = step + ms_step * moving[:, None]
                ms_left = (ms_left - 1).clamp(min=0)
            x[t + 1] = x[t] + step
        path = x[n_stab + 1 : n_stab + 1 + n_keep].permute(1, 0, 2)  # (B, n_keep, 2) model units
        path = _interval_means(path, self.step_s, sample_time_s, t_out)
        path = path - path[:, :1]
        return path * (self.arcmin_per_unit / 60.0)

    def _fixation_based_step(self, t, n_stab, x, grid, next_ms, ms_step, ms_left, g):
        """ISETBio's ``updateHeatMap`` then ``checkForMicroSaccadeEpoch`` at model step ``t`` (in place).

        ``x[t + 1]`` holds the position after this step's drift (and any microsaccade under way); the fixation
        point is ``x[n_stab]``, the position one step before the path's first sample (ISETBio's
        ``emPosTimeSeries(:, stabilizationStepsNum)``). A microsaccade that starts now overrides one under way.
        """
        s = t - n_stab  # steps since the settling time
        grid.record(s, (x[t] - x[n_stab]) * self.arcmin_per_unit)
        start = next_ms <= t
        if not bool(start.any()):
            return
        idx = torch.nonzero(start).flatten()
        k = idx.numel()
        dtype, device = x.dtype, x.device
        current_arcmin = (x[t + 1, idx] - x[n_stab, idx]) * self.arcmin_per_unit
        target_arcmin = grid.targets(s, idx)
        jitter_shape = self.microsaccade_target_jitter_shape
        jitter_arcmin = _gamma(jitter_shape, k, g, dtype, device) * (
            self.microsaccade_target_jitter_arcmin / jitter_shape
        )
        jump_arcmin = target_arcmin - current_arcmin + jitter_arcmin[:, None]  # one jitter on both components
        speed_deg_s = self.microsaccade_speed_deg_s + self.microsaccade_speed_sd_deg_s * torch.randn(
            k, generator=g, dtype=dtype, device=device
        )
        steps = _round_half_away(jump_arcmin.norm(dim=1) / 60.0 / speed_deg_s.clamp(min=1.0) / self.step_s)
        steps = steps.clamp(min=round(self.microsaccade_min_duration_s / self.step_s)).clamp(min=1)
        ms_step[idx] = jump_arcmin / self.arcmin_per_unit / steps[:, None]
        x[t + 1, idx] += ms_step[idx]  # the first of its steps lands now
        ms_left[idx] = steps.long() - 1
        next_ms[idx] = t + 1 + self._intervals_isetbio(k, g, dtype, device)

    def _intervals_isetbio(self, n, g, dtype, device):
        """Inter-saccade intervals in model steps, Γ-distributed and rounded (ISETBio's ``initState``)."""
        shape = self.microsaccade_interval_shape
        scale = self.microsaccade_mean_interval_s / shape / self.step_s
        return _round_half_away(_gamma(shape, n, g, dtype, device) * scale).long()

    # microsaccade statistics, in model steps and model units
    def _intervals(self, n, g, dtype, device):
        shape = self.microsaccade_interval_shape
        scale = self.microsaccade_mean_interval_s / shape / self.step_s
        return torch.clamp(_gamma(shape, n, g, dtype, device) * scale, min=1).round().long()

    def _amplitude_duration(self, n, g, dtype, device):
        shape = self.microsaccade_amplitude_shape
        amp_arcmin = _gamma(shape, n, g, dtype, device) * (self.microsaccade_mean_amplitude_arcmin / shape)
        speed = self.microsaccade_speed_deg_s + self.microsaccade_speed_sd_deg_s * torch.randn(
            n, generator=g, dtype=dtype, device=device
        )
        dur_s = (amp_arcmin / 60.0) / speed.clamp(min=1.0)
        steps = torch.clamp((dur_s / self.step_s).round(), min=round(self.microsaccade_min_duration_s / self.step_s))
        return amp_arcmin / self.arcmin_per_unit, steps

    def _direction(self, pos, amp, g, dtype, device):
        n = pos.shape[0]
        random_angle = torch.rand(n, generator=g, dtype=dtype, device=device) * 2 * math.pi
        back = torch.atan2(-pos[:, 1], -pos[:, 0])
        jitter_rad = math.radians(self.microsaccade_direction_jitter_deg)
        jitter = torch.randn(n, generator=g, dtype=dtype, device=device) * jitter_rad
        far = pos.norm(dim=1) > 0.5 * amp
        angle = torch.where(far, back + jitter, random_angle)
        return torch.stack([torch.cos(angle), torch.sin(angle)], 1)


def _round_half_away(v: torch.Tensor) -> torch.Tensor:
    """Rounding half away from zero (Matlab's ``round``; torch rounds half to even)."""
    return torch.sign(v) * torch.floor(v.abs() + 0.5)


def _heat_map_geometry(p: FixationalEyeMovementsDefaults) -> dict:
    """The grid, kernels and bin lengths of the "heatmap/fixation based" strategy, as ISETBio builds them.

    Returns plain Python numbers and lists (the tensors are made per :meth:`FixationalEyeMovements.sample` call on
    its device and dtype): ``half`` (nodes each side of the centre), ``spacing_arcmin``, ``bin_steps`` (model steps
    per heat-map bin), ``weights`` (per bin, oldest first: ISETBio's flipped ``temporalKernelForHeatMap``),
    ``kernel_half`` (nodes) and ``kernel_sigma_nodes``.

    Raises:
        ValueError: a memory shorter than three heat-map bins (ISETBio's normalised kernel needs two).
    """
    spacing = float(p.heat_map_spacing_arcmin)
    nodes = math.ceil(p.heat_map_width_arcmin / spacing - 1e-9)  # spatialSupportForHeatMap: an odd count
    nodes += 1 - nodes % 2
    bin_steps = max(1, int(round(p.heat_map_bin_s / p.step_s)))
    bin_s = bin_steps * p.step_s
    length = int(round(p.heat_map_time_constant_s / bin_s))  # temporalKernelForHeatMap
    used = int(round((length - 1) * bin_s / p.heat_map_bin_s))
    if length < 3 or used < 2:
        raise ValueError(
            f"heat_map_time_constant_s must span at least 3 heat-map bins of {bin_s:g} s, got "
            f"{p.heat_map_time_constant_s!r}"
        )
    tau = max(p.heat_map_time_constant_s, p.step_s)
    k = [math.exp(-i * bin_s / tau) for i in range(min(used, length))]
    lo, hi = min(k), max(k)
    weights = [(v - lo) / (hi - lo) for v in reversed(k)]  # oldest bin first, newest weight 1, oldest 0
    return dict(
        half=(nodes - 1) // 2,
        spacing_arcmin=spacing,
        bin_steps=bin_steps,
        weights=weights,
        kernel_half=int(_round_half_away(torch.tensor(p.heat_map_kernel_half_width_arcmin / spacing)).item()),
        kernel_sigma_nodes=p.heat_map_kernel_sigma_arcmin / spacing,
    )


class _HeatMapTargets:
    """The visited grid nodes of B paths and the microsaccade targets they give (ISETBio's ``updateHeatMap``,
    ``computeMicrosaccadeTargetLikelihoodSpatialMap`` and ``posOfMaxLikelihood``, vectorised over paths).

    The nodes visited at each step are kept ((steps, B) int32, -1 off the grid); a target is computed only for the
    paths that start a microsaccade, from the bins of their last ``len(weights)`` completed heat-map bins.
    """

    def __init__(self, em: FixationalEyeMovements, batch: int, steps: int, dtype, device):
        geo = _heat_map_geometry(em.params)
        self.half, self.spacing, self.bin_steps = geo["half"], geo["spacing_arcmin"], geo["bin_steps"]
        self.nodes = 2 * self.half + 1
        self.weights = torch.tensor(geo["weights"], dtype=dtype, device=device)
        self.visited = torch.full((max(steps, 1), batch), -1, dtype=torch.int32, device=device)
        support = torch.arange(-self.half, self.half + 1, dtype=dtype, device=device) * self.spacing
        self.support_arcmin = support
        gauss = torch.exp(-0.5 * (support / em.fixation_map_sigma_arcmin) ** 2)
        fixation = gauss[:, None] * gauss[None, :]  # [row = y, column = x]
        self.fixation = fixation / fixation.max()
        # the (2r+1)² Gaussian blur with zero padding ("same"), separable: blur(M) = T M Tᵀ with T banded Toeplitz
        r = geo["kernel_half"]
        ii = torch.arange(self.nodes, dtype=dtype, device=device)
        lag = ii[:, None] - ii[None, :]
        band = torch.exp(-(lag**2) / (2 * geo["kernel_sigma_nodes"] ** 2)) * (lag.abs() <= r)
        norm = sum(math.exp(-(v**2) / (2 * geo["kernel_sigma_nodes"] ** 2)) for v in range(-r, r + 1))
        self.blur = band / norm
        self.weight = float(em.heat_map_weight)

    def record(self, s: int, pos_arcmin: torch.Tensor) -> None:
        """The node of each path's position (B, 2) arcmin from the fixation point at step ``s``."""
        col = self.half + _round_half_away(pos_arcmin[:, 0] / self.spacing)
        row = self.half + _round_half_away(pos_arcmin[:, 1] / self.spacing)
        on = (col >= 0) & (col < self.nodes) & (row >= 0) & (row < self.nodes)
        node = torch.where(on, row * self.nodes + col, torch.full_like(col, -1))
        self.visited[s] = node.to(torch.int32)

    def targets(self, s: int, idx: torch.Tensor) -> torch.Tensor:
        """Targets ``(len(idx), 2)`` arcmin (x, y) from the fixation point for paths ``idx`` at step ``s``."""
        n, k = self.nodes, idx.numel()
        newest = (s + 1) // self.bin_steps - 1  # the last completed bin (ISETBio's heatMapTimeSeries(s + 1))
        heat = torch.zeros(k, n, n, dtype=self.weights.dtype, device=idx.device)
        if newest >= 0:
            first = max(0, newest - self.weights.numel() + 1)
            lo, hi = first * self.bin_steps, (newest + 1) * self.bin_steps
            nodes = self.visited[lo:hi, idx].T.long()  # (k, steps)
            per_step = self.weights[: newest - first + 1].repeat_interleave(self.bin_steps)  # (steps,)
            counts = torch.zeros(k, n * n + 1, dtype=heat.dtype, device=idx.device)
            counts.scatter_add_(1, torch.where(nodes < 0, n * n, nodes), per_step.expand(k, -1).contiguous())
            heat = self.blur @ counts[:, : n * n].reshape(k, n, n) @ self.blur.T
        peak = heat.amax(dim=(1, 2), keepdim=True)
        heat = torch.where(peak > 0, heat / peak.clamp(min=torch.finfo(heat.dtype).tiny), heat)  # empty map: zero
        likelihood = self.weight * (1 - heat) + (1 - self.weight) * self.fixation
        best = likelihood.transpose(1, 2).reshape(k, -1).argmax(1)  # column-major: the first max as Matlab's max
        col, row = best // n, best % n
        return torch.stack([self.support_arcmin[col], self.support_arcmin[row]], 1)


def _gamma(shape: float, n: int, g, dtype, device) -> torch.Tensor:
    """Gamma(shape, 1) draws with a torch.Generator on ``device`` (Marsaglia–Tsang, shape >= 1)."""
    d = shape - 1.0 / 3.0
    c = 1.0 / math.sqrt(9 * d)
    out = torch.empty(n, dtype=dtype, device=device)
    filled = torch.zeros(n, dtype=torch.bool, device=device)
    while not bool(filled.all()):
        z = torch.randn(n, generator=g, dtype=dtype, device=device)
        u = torch.rand(n, generator=g, dtype=dtype, device=device)
        v = (1 + c * z) ** 3
        ok = (v > 0) & (torch.log(u.clamp(min=1e-300)) < 0.5 * z**2 + d - d * v + d * torch.log(v.clamp(min=1e-300)))
        take = ok & ~filled
        out[take] = (d * v)[take]
        filled |= take
    return out


def _field_property(name: str) -> property:
    return property(
        lambda self: getattr(self.params, name),
        doc=f"``params.{name}`` (:class:`FixationalEyeMovementsDefaults`), read-only.",
    )


for _name in _FIELDS:
    setattr(FixationalEyeMovements, _name, _field_property(_name))
del _name


def _check_batch_size(value) -> int:
    """``value`` as an int >= 0; floats (2.5 ran as 2), strings, bools and None raise a TypeError naming batch_size."""
    bad_kind = isinstance(value, (bool, float, str, bytes)) or (
        isinstance(value, torch.Tensor) and (value.dtype == torch.bool or value.is_floating_point())
    )
    try:
        if bad_kind:
            raise TypeError
        b = operator.index(value)
    except TypeError:
        raise TypeError(f"batch_size must be an integer >= 0, got {value!r} ({type(value).__name__})") from None
    if b < 0:
        raise ValueError(f"batch_size must be an integer >= 0, got {value!r}")
    return b


def _same_device(a: torch.device, b: torch.device) -> bool:
    """Whether two devices are the same (an unindexed device matches any index of its type)."""
    return a.type == b.type and (a.index is None or b.index is None or a.index == b.index)


def _resolve_device(generator, device) -> torch.device:
    """The device to draw on: ``device``, else the generator's, else the CPU; a generator elsewhere raises."""
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
    if device is None:
        return generator.device if generator is not None else torch.device("cpu")
    device = torch.device(device)
    if generator is not None and not _same_device(generator.device, device):
        raise ValueError(
            f"generator is on {generator.device} but device is {device}: pass "
            f"torch.Generator(device={str(device)!r}) or device={str(generator.device)!r}"
        )
    return device
