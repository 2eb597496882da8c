import dataclasses
import inspect
import math
import pickle

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.signal import convolve2d

import retinatorch as rt
from retinatorch.mosaic import eye_movements as em_module
from retinatorch.mosaic.eye_movements import FixationalEyeMovementsDefaults


def test_shape_seed_start():
    em = rt.FixationalEyeMovements()
    a = em.sample(3, duration_s=0.3, sample_time_s=0.002, generator=torch.Generator().manual_seed(4))
    b = em.sample(3, duration_s=0.3, sample_time_s=0.002, generator=torch.Generator().manual_seed(4))
    assert a.shape == (3, 150, 2) and torch.equal(a, b)
    assert float(a[:, 0].abs().max()) == 0.0


def test_drift_speed_in_cherici_range():
    # ISETBio scales the Mergenthaler & Engbert model (0.5 arcmin/unit) to the middle of the drift
    # speeds of Cherici et al. (2012), ~30-90 arcmin/s measured over 41 ms windows
    em = rt.FixationalEyeMovements(microsaccades=False)
    p = em.sample(16, duration_s=1.0, generator=torch.Generator().manual_seed(0))
    speed = (p[:, 41:] - p[:, :-41]).norm(dim=-1) * 60 / 0.041
    assert 30 < float(speed.mean()) < 90
    # no saccadic speeds without microsaccades (5 ms windows: drift stays well under 10 deg/s)
    step_speed = (p[:, 5:] - p[:, :-5]).norm(dim=-1) / 0.005
    assert float(step_speed.max()) < 10


def test_microsaccade_rate():
    # Γ(5, mean 0.45 s) intervals: about 2.2 microsaccades per second; count fast onsets (> 10 deg/s)
    em = rt.FixationalEyeMovements()
    p = em.sample(20, duration_s=2.0, generator=torch.Generator().manual_seed(1))
    fast = (p[:, 5:] - p[:, :-5]).norm(dim=-1) / 0.005 > 10  # deg/s over 5 ms windows
    onsets = (fast[:, 1:] & ~fast[:, :-1]).sum()
    rate = float(onsets) / (20 * 2.0)
    assert 1.4 < rate < 3.0


def test_bad():
    em = rt.FixationalEyeMovements()
    with pytest.raises(ValueError, match="batch_size must be an integer >= 0, got -1"):
        em.sample(-1, duration_s=0.1)
    for bad in (0.0, -1 / 30, float("nan")):
        with pytest.raises(ValueError, match="sample_time_s"):
            em.sample(1, duration_s=0.1, sample_time_s=bad)


# ---------------------------------------------------------------- any frame rate (issue #31 §5)
# The model runs at 1 ms steps, each position held for its step; an output sample is the exact mean of that
# piecewise-constant path over its interval [k T, (k + 1) T). Reference: the same path drawn at 1 ms (same seed,
# so the same model steps), averaged by hand with each step's overlap with the interval.


def _mean_by_overlap(fine, dt, t_sample, t_out):
    out = torch.zeros(fine.shape[0], t_out, 2, dtype=torch.float64)
    for k in range(t_out):
        a, b = k * t_sample, (k + 1) * t_sample
        for j in range(fine.shape[1]):
            overlap = min(b, (j + 1) * dt) - max(a, j * dt)
            if overlap > 0:
                out[:, k] += fine[:, j] * overlap
        out[:, k] /= t_sample
    return out - out[:, :1]


@pytest.mark.parametrize("fps", [24, 25, 30, 60, 1500])
def test_any_frame_rate_is_the_interval_mean(fps):
    em = rt.FixationalEyeMovements()
    t_sample, duration = 1.0 / fps, 0.2
    t_out = round(duration * fps)
    path = em.sample(2, duration_s=duration, sample_time_s=t_sample, generator=torch.Generator().manual_seed(3))
    assert path.shape == (2, t_out, 2)
    n_fine = math.ceil(t_out * t_sample / em.step_s - 1e-6)
    fine = em.sample(2, duration_s=n_fine * em.step_s, generator=torch.Generator().manual_seed(3))
    # the 1 ms path is re-zeroed at its first step; the interval means are affine in it, so re-zeroing the result
    # at its first sample removes the offset either way. Tolerance: float64 round-off of a cumulative sum
    torch.testing.assert_close(path, _mean_by_overlap(fine, em.step_s, t_sample, t_out), rtol=0, atol=1e-12)


def test_whole_multiples_keep_their_block_means():
    em = rt.FixationalEyeMovements()
    g = torch.Generator().manual_seed(5)
    fine = em.sample(3, duration_s=0.1, generator=g)
    coarse = em.sample(3, duration_s=0.1, sample_time_s=0.004, generator=torch.Generator().manual_seed(5))
    blocks = fine.reshape(3, 25, 4, 2).mean(2)
    torch.testing.assert_close(coarse, blocks - blocks[:, :1], rtol=0, atol=1e-13)
    assert em.sample(1, duration_s=0.01, sample_time_s=0.004, dtype=torch.float32).dtype == torch.float32


@pytest.mark.parametrize("bad", [2.5, 2.0, "2", True, None, torch.tensor(2.0)])
def test_batch_size_must_be_an_integer(bad):
    # 2.5 ran as 2 paths and "2" as 2: int() truncated and parsed them
    with pytest.raises(TypeError, match=r"batch_size must be an integer >= 0, got"):
        rt.FixationalEyeMovements().sample(bad, duration_s=0.01)


def test_integer_like_batch_sizes_and_an_empty_batch():
    import numpy as np

    em = rt.FixationalEyeMovements()
    assert em.sample(np.int64(2), duration_s=0.005).shape == (2, 5, 2)
    assert em.sample(torch.tensor(1), duration_s=0.005).shape == (1, 5, 2)
    # an empty batch: an empty (0, T, 2) result of the asked dtype, as torch's own ops give for B = 0
    out = em.sample(0, duration_s=0.01, sample_time_s=0.002, dtype=torch.float32)
    assert out.shape == (0, 5, 2) and out.dtype == torch.float32


@pytest.mark.parametrize("bad", [torch.long, torch.int32, torch.bool, torch.complex64, "float64", float])
def test_dtype_must_be_a_floating_torch_dtype(bad):
    with pytest.raises(TypeError, match=r"dtype must be a floating-point torch.dtype"):
        rt.FixationalEyeMovements().sample(2, duration_s=0.01, dtype=bad)


# ----- defaults dataclass, public names, devices (issue #13) -----

QUICK = FixationalEyeMovementsDefaults(stabilization_s=0.05)  # a short settling time keeps these fast


def test_defaults_dataclass_is_the_only_place_of_the_defaults():
    assert dataclasses.is_dataclass(FixationalEyeMovementsDefaults)
    assert FixationalEyeMovementsDefaults.__dataclass_params__.frozen
    assert "FixationalEyeMovementsDefaults" in em_module.__all__
    sig = inspect.signature(rt.FixationalEyeMovements.__init__)
    fields = [f.name for f in dataclasses.fields(FixationalEyeMovementsDefaults)]
    assert list(sig.parameters)[1:] == ["params"] + fields
    for name, par in sig.parameters.items():
        assert par.default in (inspect.Parameter.empty, None), f"{name}={par.default!r}"
    # the old public names (the dataclass fields of 0.1) still read, with the published values
    em = rt.FixationalEyeMovements()
    assert em.params == FixationalEyeMovementsDefaults()
    assert (em.control_gamma, em.feedback_delay_s, em.arcmin_per_unit, em.step_s) == (0.25, (0.070, 0.040), 0.5, 0.001)


def test_modified_defaults_change_the_paths_and_keywords_win():
    g = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    drift = rt.FixationalEyeMovements(dataclasses.replace(QUICK, microsaccades=False))
    double = rt.FixationalEyeMovements(dataclasses.replace(QUICK, microsaccades=False, arcmin_per_unit=1.0))
    a = drift.sample(2, duration_s=0.05, generator=g())
    b = double.sample(2, duration_s=0.05, generator=g())
    # the same model path scaled by 1.0 vs 0.5 arcmin per unit: a power-of-two factor, exact in binary
    torch.testing.assert_close(b, 2 * a, rtol=0, atol=0)
    over = rt.FixationalEyeMovements(
        dataclasses.replace(QUICK, microsaccades=False),
        microsaccades=True,
        arcmin_per_unit=1.0,
        microsaccade_mean_interval_s=0.01,
    )
    assert over.microsaccades is True and over.arcmin_per_unit == 1.0 and over.stabilization_s == 0.05
    # microsaccades every ~10 ms: saccadic speeds (> 10 deg/s over 5 ms) appear in 50 ms
    c = over.sample(2, duration_s=0.05, generator=g())
    assert float(((c[:, 5:] - c[:, :-5]).norm(dim=-1) / 0.005).max()) > 10
    assert float(((b[:, 5:] - b[:, :-5]).norm(dim=-1) / 0.005).max()) < 10
    # the default sampling interval is the model step
    assert rt.FixationalEyeMovements(QUICK, step_s=0.002).sample(1, duration_s=0.01).shape == (1, 5, 2)
    with pytest.raises(TypeError, match="params must be a FixationalEyeMovementsDefaults"):
        rt.FixationalEyeMovements(0.25)


def test_immutable_comparable_picklable():
    em = rt.FixationalEyeMovements(QUICK)
    with pytest.raises(AttributeError):
        em.control_gamma = 0.3
    assert em == rt.FixationalEyeMovements(stabilization_s=0.05) and hash(em) == hash(rt.FixationalEyeMovements(QUICK))
    assert em != rt.FixationalEyeMovements()
    assert pickle.loads(pickle.dumps(em)) == em


def test_sample_device_argument():
    em = rt.FixationalEyeMovements(QUICK)
    a = em.sample(2, duration_s=0.02, generator=torch.Generator().manual_seed(1))
    b = em.sample(2, duration_s=0.02, generator=torch.Generator().manual_seed(1), device="cpu")
    assert a.device.type == "cpu" and a.dtype == torch.float64 and torch.equal(a, b)
    # a generator on another device than the one asked for is refused before anything is drawn
    with pytest.raises(
        ValueError,
        match=r"generator is on cpu but device is cuda: pass "
        r"torch.Generator\(device='cuda'\) or device='cpu'",
    ):
        em.sample(1, duration_s=0.01, generator=torch.Generator(), device="cuda")
    with pytest.raises(TypeError, match="generator must be a torch.Generator"):
        em.sample(1, duration_s=0.01, generator=0)


def test_sample_on_device(device):
    em = rt.FixationalEyeMovements(QUICK)
    a = em.sample(3, duration_s=0.03, generator=torch.Generator(device=device).manual_seed(2))
    b = em.sample(3, duration_s=0.03, generator=torch.Generator(device=device).manual_seed(2), device=device)
    assert a.device.type == device.type and a.dtype == torch.float64 and torch.equal(a, b)
    assert float(a[:, 0].abs().max()) == 0.0
    assert em.sample(1, duration_s=0.01, device=device).device.type == device.type


# ----- microsaccade strategies: ISETBio's 'heatmap/fixation based' default (issue #18) -----

HEAT = "heatmap/fixation based"


def _matlab_round(v):
    return float(np.sign(v) * np.floor(abs(v) + 0.5))


def _isetbio_literal_path(em, duration_s, g):
    """One path of ISETBio's fixationalEM with 'heatmap/fixation based' microsaccades, ported line by line from
    computeSingleTrial.m, updateHeatMap.m, checkForMicroSaccadeEpoch.m, temporalKernelForHeatMap.m and
    posOfMaxLikelihood.m with Matlab's data structures (a heat-map time series, the per-bin accumulation map, a
    residual saccade path shifted each step, conv2 'same', column-major max), not vectorised. The random numbers come
    from ``g`` in the order ``sample`` draws them for one path; the drift is retinatorch's (unchanged by #18).
    The one deliberate change from ISETBio: an empty heat map counts as zero (ISETBio's 0/0)."""
    dt = em.step_s
    stab, nkeep = round(em.stabilization_s / dt), round(duration_s / dt)
    n = nkeep + stab
    xi = (torch.randn(n, 1, 2, generator=g, dtype=torch.float64) * em.control_noise_sd)[:, 0].numpy()
    eta = (torch.randn(n, 1, 2, generator=g, dtype=torch.float64) * em.position_noise_sd)[:, 0].numpy()
    s2a = em.arcmin_per_unit

    def interval():
        shape = em.microsaccade_interval_shape
        draw = float(em_module._gamma(shape, 1, g, torch.float64, "cpu")[0])
        return _matlab_round(draw * em.microsaccade_mean_interval_s / shape / dt)

    nodes = math.ceil(em.heat_map_width_arcmin / em.heat_map_spacing_arcmin)  # spatialSupportForHeatMap
    nodes += 1 if nodes % 2 == 0 else 0
    node0 = (nodes - 1) // 2
    support = (np.arange(nodes) - node0) * em.heat_map_spacing_arcmin
    xx, yy = np.meshgrid(support, support)
    fixmap = np.exp(-0.5 * (xx / em.fixation_map_sigma_arcmin) ** 2) * np.exp(
        -0.5 * (yy / em.fixation_map_sigma_arcmin) ** 2
    )
    fixmap /= fixmap.max()
    # spatialKernelForHeatMap: fspecial('gaussian', 7, 2) (sigma in pixels)
    h = int(_matlab_round(em.heat_map_kernel_half_width_arcmin / em.heat_map_spacing_arcmin))
    ii = np.arange(-h, h + 1)
    sigma_px = em.heat_map_kernel_sigma_arcmin / em.heat_map_spacing_arcmin
    kern = np.exp(-(ii[:, None] ** 2 + ii[None, :] ** 2) / (2 * sigma_px**2))
    kern /= kern.sum()
    per_bin = round(em.heat_map_bin_s / dt)  # temporalKernelForHeatMap
    length = round(em.heat_map_time_constant_s / (per_bin * dt))
    ksupport = np.arange(length) * per_bin * dt
    k = np.exp(-ksupport / em.heat_map_time_constant_s)[: round(ksupport[-1] / em.heat_map_bin_s)]
    tkern = ((k - k.min()) / (k.max() - k.min()))[::-1]
    w, x = np.zeros((n + 1, 2)), np.zeros((n + 1, 2))
    delays = [round(d / dt) for d in em.feedback_delay_s]
    residual = np.zeros((2, 1))
    heat_ts, intermediate, accum = {}, [], None
    last, intervals, onsets = stab, [interval()], 0
    for t in range(n):
        fb = np.zeros(2)
        for a, d in enumerate(delays):
            if t > d:
                fb[a] = em.feedback_gain * math.tanh(em.feedback_steepness * w[t - d, a])
        w[t + 1] = (1 - em.control_gamma) * w[t] - fb + xi[t]
        x[t + 1] = x[t] + w[t + 1] + eta[t] + residual[:, 0]
        residual = np.roll(residual, -1, axis=1)
        residual[:, -1] = 0
        if t < stab:
            continue
        pss = 1 + t - stab  # updateHeatMap(tStep)
        xp, yp = s2a * (x[t] - x[stab])
        col = node0 + int(np.sign(xp) * _matlab_round(abs(xp) / em.heat_map_spacing_arcmin))
        row = node0 + int(np.sign(yp) * _matlab_round(abs(yp) / em.heat_map_spacing_arcmin))
        if (pss - 1) % per_bin == 0:
            accum = np.zeros((nodes, nodes))
        if 0 <= col < nodes and 0 <= row < nodes:
            accum[row, col] += 1
        if (pss - 1) % per_bin == per_bin - 1:
            intermediate.append(convolve2d(accum, kern, mode="same"))
            bins = intermediate[max(0, len(intermediate) - len(tkern)) :]
            instantaneous = sum(weight * m for weight, m in zip(tkern[: len(bins)], bins))
            for j in range(per_bin):
                heat_ts[pss + j] = instantaneous
        if t - last != intervals[onsets]:  # checkForMicroSaccadeEpoch(tStep)
            continue
        current = x[t + 1] - x[stab]
        shape = em.microsaccade_target_jitter_shape
        jitter = (
            float(em_module._gamma(shape, 1, g, torch.float64, "cpu")[0]) * em.microsaccade_target_jitter_arcmin / shape
        )
        heat = heat_ts.get(pss, np.zeros((nodes, nodes)))
        heat = heat / heat.max() if heat.max() > 0 else heat
        likelihood = em.heat_map_weight * (1 - heat) + (1 - em.heat_map_weight) * fixmap
        best = int(np.argmax(likelihood.T.reshape(-1)))  # Matlab's max over (:) is column-major
        target = np.array([support[best // nodes], support[best % nodes]]) / s2a
        jump_arcmin = (target - current) * s2a + jitter
        speed = em.microsaccade_speed_deg_s + em.microsaccade_speed_sd_deg_s * float(
            torch.randn(1, generator=g, dtype=torch.float64)[0]
        )
        duration = int(
            max(em.microsaccade_min_duration_s / dt, _matlab_round(np.linalg.norm(jump_arcmin) / (speed * 60 * dt)))
        )
        residual = np.tile((jump_arcmin / s2a / duration)[:, None], (1, duration))
        x[t + 1] += residual[:, 0]
        residual = np.roll(residual, -1, axis=1)
        residual[:, -1] = 0
        onsets += 1
        last = t + 1
        intervals.append(interval())
    path = x[stab + 1 : stab + 1 + nkeep]
    return (path - path[0]) * s2a / 60.0, onsets


def test_default_is_isetbios_heatmap_fixation_strategy():
    # ISETBio's setDefaultParams: microSaccadeType 'heatmap/fixation based', heatMapWeight 0.5,
    # fixationMapSpaceConstantArcMin 15, heatMapWidthArcMin 40, heatMapSpatialSampleArcMin 2,
    # heatMapTemporalSampleSeconds 0.01, heatMapKernelTimeConstantSeconds 0.5; setMicroSaccadeStats:
    # microSaccadeTargetJitterArcMin 0.3 (Gamma shape 5 in checkForMicroSaccadeEpoch)
    d = FixationalEyeMovementsDefaults()
    assert em_module.MICROSACCADE_TYPES == ("heatmap/fixation based", "stats based", "none")
    assert rt.FixationalEyeMovements().microsaccade_type == HEAT == d.microsaccade_type
    assert (d.heat_map_weight, d.fixation_map_sigma_arcmin, d.heat_map_width_arcmin, d.heat_map_spacing_arcmin) == (
        0.5,
        15.0,
        40.0,
        2.0,
    )
    assert (d.heat_map_bin_s, d.heat_map_time_constant_s, d.microsaccade_target_jitter_arcmin) == (0.010, 0.5, 0.3)
    # fspecial('gaussian', 2*round(2.5*2/2)+1, 2) on the 2 arcmin grid: s.d. 2 nodes = 4 arcmin, half-width 3 nodes
    assert (d.heat_map_kernel_sigma_arcmin, d.heat_map_kernel_half_width_arcmin) == (4.0, 6.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fixation_based_equals_a_literal_port_of_isetbio(seed):
    # the vectorised heat map (visited nodes kept per step, weighted counts and a separable blur only for the paths
    # that start a microsaccade) against the line-by-line port above, on the same random numbers; 1.5 s paths hold
    # 2-5 microsaccades. Equal to rounding: the two sum the same terms in different orders (1e-12 deg = 6e-11 arcmin)
    em = rt.FixationalEyeMovements()
    ref, onsets = _isetbio_literal_path(em, 1.5, torch.Generator().manual_seed(seed))
    got = em.sample(1, duration_s=1.5, generator=torch.Generator().manual_seed(seed))[0]
    assert onsets >= 2
    np.testing.assert_allclose(got.numpy(), ref, rtol=0, atol=1e-12)


STAT_PATHS = 300  # x 2 s at ISETBio's 1 ms step


def _path_statistics(paths_deg, window=5, threshold_deg_s=10.0):
    """Drift speed (median 1 ms speed outside microsaccades), microsaccades (runs of > 10 deg/s over 5 ms windows:
    rate, median amplitude = displacement over the run), RMS and median distance from the start at 0.5/1/2 s."""
    p = paths_deg * 60.0
    b, t, _ = p.shape
    step_speed = (p[:, 1:] - p[:, :-1]).norm(dim=-1) / 0.001 / 60.0
    fast = (p[:, window:] - p[:, :-window]).norm(dim=-1) / (window * 0.001) / 60.0 > threshold_deg_s
    pooled = F.max_pool1d(F.pad(fast.double(), (window - 1, 0))[:, None], window, 1)[:, 0]
    in_saccade = F.pad(pooled, (0, step_speed.shape[1] - pooled.shape[1])) > 0
    edges = torch.diff(F.pad(fast.int(), (1, 1)), dim=1)
    on, off = torch.nonzero(edges == 1), torch.nonzero(edges == -1)
    amplitude = (p[off[:, 0], off[:, 1] - 1 + window] - p[on[:, 0], on[:, 1]]).norm(dim=-1)
    dist = [p[:, min(round(s / 0.001), t - 1)].norm(dim=-1) for s in (0.5, 1.0, 2.0)]
    return dict(
        drift=float(step_speed[~in_saccade].median()),
        rate=on.shape[0] / (b * t * 0.001),
        amplitude=float(amplitude.median()),
        rms=[float(d.pow(2).mean().sqrt()) for d in dist],  # root mean square over paths
        median=[float(d.median()) for d in dist],
    )


@pytest.fixture(scope="module")
def path_stats():
    out = {}
    for kind in (HEAT, "stats based"):
        em = rt.FixationalEyeMovements(microsaccade_type=kind)
        out[kind] = _path_statistics(em.sample(STAT_PATHS, duration_s=2.0, generator=torch.Generator().manual_seed(0)))
    return out


#: ISETBio's own fixationalEM (github.com/isetbio/isetbio at 4e5ab41, defaults, 'heatmap/fixation based') run under
#: Octave 7.3 for 150 paths of 2 s at 1 ms (seeds 11 and 12, 75 trials each; sgolayfilt stubbed, as only the positions
#: are used), measured with _path_statistics: value and bootstrap standard error (200 resamples of the paths)
ISETBIO_MEASURED = dict(
    drift=(3.669, 0.005),
    rate=(1.963, 0.040),
    amplitude=(10.93, 0.11),
    median=((5.83, 0.39), (5.52, 0.41), (5.76, 0.23)),
    rms=((6.89, 0.25), (7.06, 0.27), (7.30, 0.35)),
)
#: the standard errors of our estimates at STAT_PATHS = 300: the spread of 8 independent 300-path runs
OURS_SE = dict(drift=0.004, rate=0.027, amplitude=0.075, median=(0.16, 0.30, 0.26), rms=(0.19, 0.24, 0.22))


def _within(got, want, se_want, se_got, n_se=3.0):
    """|got - want| within n_se combined standard errors (two independent estimates)."""
    return abs(got - want) < n_se * math.hypot(se_want, se_got)


def test_fixation_based_statistics_match_isetbio(path_stats):
    # against ISETBio's own code (ISETBIO_MEASURED above), each within 3 combined SEs (ours at 300 paths, ISETBio's at
    # 150): drift speed ±0.019 deg/s, rate ±0.15/s, median amplitude ±0.40 arcmin, distance from the start
    # (median over paths) ±1.3 / 1.5 / 1.0 arcmin and (root mean square) ±0.94 / 1.1 / 1.2 arcmin at 0.5 / 1 / 2 s.
    # 2400 of our paths read 3.664 deg/s, 2.03/s, 10.76 arcmin, medians 6.30 / 6.06 / 6.05, RMS 7.19 / 7.38 / 7.19.
    s, ref = path_stats[HEAT], ISETBIO_MEASURED
    for key in ("drift", "rate", "amplitude"):
        assert _within(s[key], *ref[key], OURS_SE[key]), (key, s[key], ref[key])
    for key in ("median", "rms"):
        for i, (got, (want, se)) in enumerate(zip(s[key], ref[key])):
            assert _within(got, want, se, OURS_SE[key][i]), (key, i, got, want)
    # issue #18's own ISETBio figures, stated without a path count or a measure: drift 3.66 deg/s, 1.87/s,
    # 10.6 arcmin, 6.9 / 6.3 / 5.7 arcmin. The first and third agree with the measurement above (ours: within 3 SE)
    assert abs(s["drift"] - 3.66) < 3 * OURS_SE["drift"] + 0.005  # + 0.005: the rounding
    assert abs(s["amplitude"] - 10.6) < 3 * math.hypot(OURS_SE["amplitude"], 0.11) + 0.05  # its SE as ISETBio's above
    # the rate: ISETBio's Γ(5, mean 0.45 s) intervals counted from the end of the settling time (a renewal process,
    # its expected count over 2 s computed independently here from 200 000 numpy draws: 2.02/s); every heat-map
    # microsaccade is large enough to be detected (the detected count equals the drawn one). Our SE at 300 paths,
    # var N(t) ~ t sd²/mean³ per path, is 0.027/s; seed 0 draws 2.10/s, 3.1 SE high, so 4 SE here
    rng = np.random.default_rng(0)
    onsets_ms = np.cumsum(np.floor(rng.gamma(5.0, 90.0, size=(200_000, 16)) + 0.5) + 1, axis=1) - 1
    expected_rate = float((onsets_ms < 2000).sum(1).mean()) / 2.0
    assert abs(expected_rate - 2.02) < 0.01
    assert abs(s["rate"] - expected_rate) < 4 * 0.027
    # a fixating eye stays near fixation: no growth from 1 s to 2 s (the old strategy grows, below)
    assert s["rms"][2] < s["rms"][1] + 3 * math.hypot(OURS_SE["rms"][1], OURS_SE["rms"][2])


def test_stats_based_reproduces_the_old_default_and_its_statistics(path_stats):
    # the old default's numbers in issue #18 ("retinatorch today"): drift 3.65 deg/s, distance from the start
    # 8.9 / 12.6 / 15.7 arcmin, which is the root mean square over paths (the medians read 7.1 / 10.6 / 12.3).
    # SEs at 300 paths (bootstrap at 400 x sqrt(4/3)): RMS 0.31 / 0.36 / 0.43. (Its "median amplitude 8.0 arcmin" is
    # the Γ(4) amplitudes' mean; the detected median is 7.4-7.9 arcmin, between their median 7.34 and the mean.)
    s = path_stats["stats based"]
    assert abs(s["drift"] - 3.65) < 3 * OURS_SE["drift"] + 0.005 + 0.01  # + 0.01: ISETBio's 3.66, the same drift
    assert 7.34 - 0.1 < s["amplitude"] < 8.0 + 3 * 0.16  # detection misses saccades < 3 arcmin and adds drift
    for got, want, se in zip(s["rms"], (8.9, 12.6, 15.7), (0.31, 0.36, 0.43)):
        assert abs(got - want) < 3 * se + 0.05
    # and it wanders (further at 2 s than at 1 s), twice as far as the default at 2 s (15.5 vs 7.2 arcmin at 2400
    # paths; 5 arcmin is > 10 combined SEs)
    assert s["rms"][2] > s["rms"][1] and s["rms"][2] > path_stats[HEAT]["rms"][2] + 5


def test_stats_based_is_the_old_default_bit_for_bit():
    # values of retinatorch 0.1.0's default FixationalEyeMovements (before issue #18) for this seed and these settings
    em = rt.FixationalEyeMovements(
        stabilization_s=0.05, microsaccade_mean_interval_s=0.05, microsaccade_type="stats based"
    )
    p = em.sample(3, duration_s=0.4, generator=torch.Generator().manual_seed(7))
    want_last = [
        [-0.04352865156183987, -0.10005872573334101],
        [-0.03575220243688981, -0.018142758740931804],
        [-0.04762886218419804, -0.014296730900931861],
    ]
    torch.testing.assert_close(p[:, -1], torch.tensor(want_last, dtype=torch.float64), rtol=0, atol=1e-15)
    assert abs(float(p.abs().sum()) - 148.7294561505945) < 1e-9


def test_drift_is_unchanged_by_the_strategy():
    # the drift draws come first and are shared: 'none' is microsaccades=False, and a fixation-based path whose first
    # microsaccade lies beyond its end is the drift path itself, bit for bit
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    drift = rt.FixationalEyeMovements(QUICK, microsaccade_type="none").sample(4, duration_s=0.3, generator=g())
    off = rt.FixationalEyeMovements(QUICK, microsaccades=False).sample(4, duration_s=0.3, generator=g())
    late = rt.FixationalEyeMovements(QUICK, microsaccade_mean_interval_s=100.0).sample(4, duration_s=0.3, generator=g())
    assert torch.equal(drift, off) and torch.equal(drift, late)
    assert (
        rt.FixationalEyeMovements(QUICK, microsaccades=False, microsaccade_type=HEAT)
        .sample(4, duration_s=0.3, generator=g())
        .equal(drift)
    )


def test_fixation_map_alone_returns_to_the_fixation_point():
    # heat_map_weight = 0: the target is the Gaussian's peak, the fixation point, so each microsaccade ends at
    # (j, j) arcmin from it, j ~ Γ(5, mean 0.3 arcmin), plus the drift during the saccade (a few ms: < 0.6 arcmin
    # at 3.7 deg/s... of noise-dominated steps) and the one-step offset between fixation point and path start
    em = rt.FixationalEyeMovements(QUICK, heat_map_weight=0.0, microsaccade_mean_interval_s=0.1)
    p = em.sample(8, duration_s=0.6, generator=torch.Generator().manual_seed(2)) * 60  # arcmin
    speed = (p[:, 5:] - p[:, :-5]).norm(dim=-1) / 0.005 / 60  # deg/s over 5 ms
    fast = speed > 10
    ends = torch.nonzero(fast[:, :-1] & ~fast[:, 1:])  # last fast window: the saccade ends within it
    assert ends.shape[0] >= 8
    landing = p[ends[:, 0], ends[:, 1] + 5]
    assert float(landing.norm(dim=-1).max()) < 2.5  # 0.42 + 4 x 0.19 (Γ jitter tail) + drift over <= 5 ms + 1 step


def test_fixation_based_extremes():
    em = rt.FixationalEyeMovements(QUICK)
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    # very short paths: one sample, fewer samples than a heat-map bin
    assert em.sample(2, duration_s=0.001, generator=g()).abs().max() == 0
    assert em.sample(2, duration_s=0.005, generator=g()).shape == (2, 5, 2)
    # microsaccades every ~2 ms: the first ones start before any heat-map bin is complete (an empty map, which
    # counts as zero: the target is the fixation point; ISETBio's 0/0 would send the eye to the grid's corner)
    busy = rt.FixationalEyeMovements(QUICK, microsaccade_mean_interval_s=0.002)
    p = busy.sample(3, duration_s=0.2, generator=g())
    assert torch.isfinite(p).all() and float(p.abs().max()) * 60 < 25  # within the grid's 20 arcmin (+ drift)
    # float32, like float64 statistically (and the same shapes); a generator reproduces the paths
    p32 = em.sample(3, duration_s=0.1, dtype=torch.float32, generator=g())
    assert p32.dtype == torch.float32 and torch.isfinite(p32).all()
    assert torch.equal(em.sample(3, duration_s=0.1, generator=g()), em.sample(3, duration_s=0.1, generator=g()))


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        (dict(microsaccade_type="heatmap"), ValueError, r"microsaccade_type must be one of \['heatmap/fixation"),
        (dict(microsaccade_type="Stats Based"), ValueError, r"microsaccade_type must be one of .*got 'Stats Based'"),
        (dict(microsaccade_type=None), None, None),  # None: the default
        (dict(microsaccade_type=1), TypeError, r"microsaccade_type must be one of .*got 1 \(int\)"),
        (dict(heat_map_weight=1.5), ValueError, r"heat_map_weight must be a number in \[0, 1\], got 1.5"),
        (dict(fixation_map_sigma_arcmin=0.0), ValueError, r"fixation_map_sigma_arcmin must be a positive finite"),
        (dict(heat_map_time_constant_s=0.02), ValueError, r"heat_map_time_constant_s must span at least 3"),
    ],
)
def test_bad_strategy_arguments(kwargs, error, match):
    if error is None:
        assert rt.FixationalEyeMovements(**kwargs).microsaccade_type == HEAT
        return
    with pytest.raises(error, match=match):
        rt.FixationalEyeMovements(**kwargs)
    # the heat-map settings are checked only where they are used
    if "microsaccade_type" not in kwargs:
        rt.FixationalEyeMovements(microsaccade_type="stats based", **kwargs)
