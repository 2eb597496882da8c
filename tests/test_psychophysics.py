"""The computational observer (rt.psychophysics, issue #29): d', 2AFC Monte Carlo, thresholds, CSFs."""

import math

import pytest
import torch

import retinatorch as rt
from retinatorch import psychophysics as ps

#: few wavelengths and small images keep each front end cheap (the observer does not depend on the grid)
WL = rt.wavelengths_nm(400, 700, 50)


def make_fe(pupil_diameter_mm=3.0, image_size=32):
    return rt.FrontEnd.human(
        image_size=image_size,
        field_of_view_deg=0.5,
        wavelengths_nm=WL,
        mean_luminance_cd_m2=40.0,
        integration_time_s=0.1,
        eccentricity_varying=False,
        pupil_diameter_mm=pupil_diameter_mm,
    )


@pytest.fixture(scope="module")
def fe():
    return make_fe()


def gen(seed):
    return torch.Generator().manual_seed(seed)


class TestDprime:
    def test_equals_analytic_forms(self, fe):
        # independent: the means from fe.mean_excitations and the three published formulas written out here
        a = ps.grating(fe, 8.0, 0.0)
        b = ps.grating(fe, 8.0, 0.02)
        mu_a, mu_b = fe.mean_excitations(a)[0], fe.mean_excitations(b)[0]
        gauss = torch.sqrt(((mu_b - mu_a) ** 2 / ((mu_a + mu_b) / 2)).sum())
        lr = torch.log(mu_b / mu_a)
        geisler = ((mu_b - mu_a) * lr).sum() / torch.sqrt(0.5 * ((mu_a + mu_b) * lr**2).sum())
        jdiv = torch.sqrt(((mu_b - mu_a) * lr).sum())
        for form, ref in (("gaussian-limit", gauss), ("likelihood-ratio", geisler), ("j-divergence", jdiv)):
            torch.testing.assert_close(ps.dprime(fe, a, b, form=form)[0], ref, rtol=1e-12, atol=0)
        # at a 2% contrast the forms agree to second order (module docstring): J exceeds by ~δ²/3 relative
        assert abs(float(geisler / gauss) - 1) < 1e-6 and abs(float(jdiv / gauss) - 1) < 1e-3

    def test_batched_equals_per_pair_and_broadcast(self, fe):
        a = ps.grating(fe, [4.0, 16.0], [0.0, 0.0])
        b = ps.grating(fe, [4.0, 16.0], [0.01, 0.03])
        d = ps.dprime(fe, a, b)
        for i in range(2):
            torch.testing.assert_close(d[i : i + 1], ps.dprime(fe, a[i : i + 1], b[i : i + 1]), rtol=1e-12, atol=0)
        torch.testing.assert_close(ps.dprime(fe, a[:1], b), d, rtol=1e-12, atol=0)  # a uniform null broadcasts

    def test_float32_vs_float64(self, fe):
        # float32 stimuli give float32 d' within float32 round-off of the excitations (~1e-6 relative; the d' of a
        # 1% grating is a difference of means ~100x smaller than them, so 1e-4)
        a, b = ps.grating(fe, 8.0, 0.0), ps.grating(fe, 8.0, 0.01)
        d64, d32 = ps.dprime(fe, a, b), ps.dprime(fe, a.float(), b.float())
        assert d32.dtype == torch.float32
        torch.testing.assert_close(d32.double(), d64, rtol=1e-4, atol=0)

    def test_gradcheck_float64(self, fe):
        # d' as a function of the stimulus (a grey field plus four coefficients of fixed random images) and of the
        # grating contrast; float64 finite differences against autograd
        basis = 0.02 * torch.randn(4, 3, 32, 32, dtype=torch.float64, generator=gen(0))
        grey = torch.full((1, 3, 32, 32), 0.5, dtype=torch.float64)

        def f(coef):
            return ps.dprime(fe, grey, grey + (coef[:, None, None, None] * basis).sum(0, keepdim=True))

        coef = torch.tensor([0.3, -0.2, 0.5, 0.1], dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(f, (coef,), eps=1e-6, atol=1e-7, rtol=1e-5)
        c = torch.tensor([0.01, 0.03], dtype=torch.float64, requires_grad=True)
        null = ps.grating(fe, 8.0, 0.0)
        assert torch.autograd.gradcheck(lambda c: ps.dprime(fe, null, ps.grating(fe, 8.0, c)), (c,), eps=1e-7)

    def test_differentiable_in_learnable_parameters(self):
        # the observer's macular density as a parameter: d' has a finite, nonzero gradient equal to finite differences
        fe = rt.FrontEnd.human(
            image_size=16,
            field_of_view_deg=0.25,
            wavelengths_nm=WL,
            eccentricity_varying=False,
            observer=rt.Observer(learnable=("macular_peak_density",)),
        )
        p = fe.sampler.macular_peak_density
        a, b = ps.grating(fe, 8.0, 0.0), ps.grating(fe, 8.0, 0.05)
        d = ps.dprime(fe, a, b)[0]
        (g,) = torch.autograd.grad(d, p)
        h = 1e-4
        with torch.no_grad():
            p += h
            up = ps.dprime(fe, a, b)[0]
            p -= 2 * h
            down = ps.dprime(fe, a, b)[0]
            p += h
        fd = (up - down) / (2 * h)
        assert float(g.abs().sum()) > 0
        torch.testing.assert_close(g.sum().to(fd.dtype), fd, rtol=1e-4, atol=0)  # central differences, O(h²)

    def test_gaussian_noise_response_model(self, fe):
        # a ResponseModel with fixed sigma (ISETBio's nreNoisyInstancesGaussian): d' = |Δμ| / σ exactly
        model = ps.ResponseModel(fe.mean_excitations, ps.GaussianNoise(sigma=5.0), front_end=fe)
        a, b = ps.grating(fe, 8.0, 0.0), ps.grating(fe, 8.0, 0.02)
        ref = (fe.mean_excitations(b) - fe.mean_excitations(a)).norm() / 5.0
        torch.testing.assert_close(ps.dprime(model, a, b)[0], ref, rtol=1e-12, atol=0)
        # the front end's Gaussian surrogate (variance = mean) has the Poisson Gaussian-limit d'
        torch.testing.assert_close(ps.dprime(fe, a, b, noise="gaussian"), ps.dprime(fe, a, b), rtol=1e-12, atol=0)

    def test_layer_on_the_excitations_plugs_in(self, fe):
        # a (B, N) -> (B, M) layer on the excitations (here a fixed random linear pooling, standing in for an mRGC
        # layer) with additive Gaussian noise: d' = |W Δμ| / σ exactly, and the CSF machinery runs on it
        n = fe.sampler.n_cones
        w = torch.rand(40, n, dtype=torch.float64, generator=gen(8)) / n
        model = ps.ResponseModel(lambda x: fe.mean_excitations(x) @ w.T, ps.GaussianNoise(sigma=0.05), front_end=fe)
        a, b = ps.grating(fe, 4.0, 0.0), ps.grating(fe, 4.0, 0.05)
        ref = ((fe.mean_excitations(b) - fe.mean_excitations(a)) @ w.T).norm() / 0.05
        torch.testing.assert_close(ps.dprime(model, a, b)[0], ref, rtol=1e-12, atol=0)
        c = ps.csf(model, [2.0, 8.0])
        assert bool(torch.isfinite(c.threshold_contrast).all()) and "Gaussian (sigma 0.05)" == c.noise


class TestTwoAFC:
    def test_ideal_at_dprime_one(self, fe):
        # d' = 1 -> Phi(1/sqrt 2) = 76.02% (Gaussian decision variables: ~470 R* per cone here, so the Poisson
        # likelihood ratio is Gaussian to well below the Monte Carlo error); 6000 trials: binomial SE 0.55%, 3 SE
        t = ps.threshold(fe, lambda c: ps.grating(fe, 8.0, c.expand(1)))
        assert bool(t.found.all())
        a, b = ps.grating(fe, 8.0, 0.0), ps.grating(fe, 8.0, t.value)
        r = ps.percent_correct_2afc(fe, a, b, trials=6000, generator=gen(1))
        expected = 100 * 0.5 * math.erfc(-1 / 2)
        assert abs(expected - 76.025) < 1e-3
        se = 100 * math.sqrt(0.76 * 0.24 / 6000)
        assert abs(r.percent_correct - expected) < 3 * se
        assert "ideal" in r.observer and "Poisson" in r.noise and "2AFC" in r.task

    def test_exact_poisson_at_few_counts(self):
        # one cone, means 1 and 2 R*: the ideal observer picks the larger count (ties: a coin), so its exact 2AFC
        # percent correct is sum_j P_b(j) P_a(< j) + P(tie)/2 = 71.156% (Poisson pmfs summed here), below the
        # Gaussian forms' Phi(d'/sqrt 2) = 71.815% (Gaussian limit and likelihood ratio alike); 40000 trials: SE 0.23%
        def pmf(mu, n):
            return math.exp(-mu) * mu**n / math.factorial(n)

        exact = sum(pmf(2.0, j) * sum(pmf(1.0, i) for i in range(j)) for j in range(60))
        exact = 100 * (exact + 0.5 * sum(pmf(1.0, i) * pmf(2.0, i) for i in range(60)))
        assert abs(exact - 71.156) < 1e-3
        model = ps.ResponseModel(lambda x: x.reshape(x.shape[0], -1), ps.PoissonNoise())
        a, b = torch.full((1, 1, 1, 1), 1.0, dtype=torch.float64), torch.full((1, 1, 1, 1), 2.0, dtype=torch.float64)
        for form in ("gaussian-limit", "likelihood-ratio"):
            gauss = float(ps.dprime_to_percent_correct_2afc(ps.dprime(model, a, b, form=form)))
            assert abs(gauss - 71.815) < 1e-3
        r = ps.percent_correct_2afc(model, a, b, trials=40000, generator=gen(7))
        assert abs(r.percent_correct - exact) < 3 * r.standard_error

    def test_ideal_above_learned(self, fe):
        # at d' = 1.5 (84.5% ideal): the template and learned observers, trained on 200 draws per stimulus against
        # 2273 responses, fall below the ideal; each difference over 3 binomial SEs of 1500 trials (0.93% each)
        c = ps.threshold(fe, lambda c: ps.grating(fe, 8.0, c.expand(1)), criterion_dprime=1.5).value
        a, b = ps.grating(fe, 8.0, 0.0), ps.grating(fe, 8.0, c)
        kw = dict(trials=1500, generator=gen(2), train_trials=200)
        ideal = ps.percent_correct_2afc(fe, a, b, **kw).percent_correct
        for obs in ("learned-template", "svm"):
            r = ps.percent_correct_2afc(fe, a, b, observer=obs, **kw)
            assert ideal - r.percent_correct > 3 * math.hypot(r.standard_error, 0.93), (obs, ideal, r)
            assert r.percent_correct > 50 + 3 * r.standard_error  # and above chance
        # the template of the known means is near-ideal here (Poisson variances vary little across cones)
        tmpl = ps.percent_correct_2afc(fe, a, b, observer="template", **kw).percent_correct
        assert tmpl <= ideal + 2.5 and tmpl > ideal - 3


class TestThreshold:
    def test_methods_agree_and_batched(self, fe):
        f = torch.tensor([2.0, 8.0, 24.0], dtype=torch.float64)

        def make(c):
            return ps.grating(fe, f, c)

        runs = {m: ps.threshold(fe, make, n_stimuli=3, method=m) for m in ("newton", "bisection", "affine", "auto")}
        for m, r in runs.items():
            assert bool(r.found.all()), m
            torch.testing.assert_close(r.dprime, torch.ones(3, dtype=torch.float64), rtol=1e-4, atol=0)
            # each meets d' within rtol 1e-4; d' is ~linear in c, so the contrasts agree to ~1e-4
            torch.testing.assert_close(r.value, runs["newton"].value, rtol=3e-4, atol=0)
        assert runs["newton"].model_calls < runs["bisection"].model_calls
        # a sine-phase grating keeps the background's mean: its excitations are affine in the contrast, one call
        assert runs["auto"].method == "affine" and runs["auto"].model_calls == 1
        one = ps.threshold(fe, lambda c: ps.grating(fe, f[1:2], c), method="newton")
        torch.testing.assert_close(one.value, runs["newton"].value[1:2], rtol=3e-4, atol=0)

    def test_auto_falls_back_where_not_affine(self, fe):
        # a cosine-phase grating under a Gaussian envelope changes the image's mean, which the display's
        # mean-luminance scaling divides out: not affine in the contrast; "auto" must then search on the model
        stim = ps.GratingStimulus(spatial_phase_deg=0.0, envelope="gaussian", envelope_radius_deg=0.1)

        def make(c):
            return ps.grating(fe, 2.0, c, stimulus=stim)

        auto = ps.threshold(fe, make, criterion_dprime=3.0)
        newton = ps.threshold(fe, make, criterion_dprime=3.0, method="newton")
        assert auto.method == "newton"
        torch.testing.assert_close(auto.value, newton.value, rtol=1e-12, atol=0)
        with pytest.raises(ValueError, match="affine"):
            ps.threshold(fe, make, criterion_dprime=3.0, method="affine")

    def test_scales_as_inverse_sqrt_time_and_luminance(self, fe):
        # Poisson: d'^2 = sum c^2 p^2 mu0 / (1 + O(c^2)) with mu0 ∝ t L, so the threshold ∝ (t L)^-1/2: 4x the time or
        # the luminance halves it (to O(c^2) ~ 1e-5 at these thresholds, and the search's rtol 1e-6)
        freqs = [4.0, 16.0]
        base = ps.csf(fe, freqs, rtol=1e-6).threshold_contrast
        s = fe.sampler
        t0 = s.integration_time_s
        try:
            s.integration_time_s = 4 * t0
            longer = ps.csf(fe, freqs, rtol=1e-6).threshold_contrast
        finally:
            s.integration_time_s = t0
        lum0 = fe.display.mean_luminance_cd_m2
        try:
            fe.display.mean_luminance_cd_m2 = 4 * lum0
            brighter = ps.csf(fe, freqs, rtol=1e-6).threshold_contrast
        finally:
            fe.display.mean_luminance_cd_m2 = lum0
        torch.testing.assert_close(longer / base, torch.full_like(base, 0.5), rtol=1e-4, atol=0)
        torch.testing.assert_close(brighter / base, torch.full_like(base, 0.5), rtol=1e-4, atol=0)

    def test_criterion_percent_correct(self, fe):
        # ISETBioCSFGenerator's 81.606% correct is d' = sqrt(2) Phi^-1(0.81606) = 1.2734
        t = ps.threshold(fe, lambda c: ps.grating(fe, 8.0, c.expand(1)), criterion_percent_correct=81.606)
        assert abs(t.criterion_dprime - 1.2734) < 1e-4
        torch.testing.assert_close(t.dprime, torch.full_like(t.dprime, t.criterion_dprime), rtol=1e-4, atol=0)

    def test_unreachable_is_inf(self, fe):
        # a contrast ceiling of 1e-5 cannot reach d' = 1: threshold inf, sensitivity 0, found False
        c = ps.csf(fe, [8.0], stimulus=ps.GratingStimulus(max_contrast=1e-4), criterion_dprime=50.0)
        assert math.isinf(float(c.threshold_contrast[0])) and float(c.sensitivity[0]) == 0.0


class TestCSF:
    def test_falls_with_mtf_and_rises_with_pupil(self):
        # the ideal observer's sensitivity to a full-field grating is proportional to the optics' MTF at f times the
        # square root of the retinal illuminance; so between a 4 mm and a 2 mm pupil its ratio is
        # sqrt(F4 / F2) * MTF4(f) / MTF2(f) (F the irradiance factors), the MTF polychromatic, weighted by a cone type's
        # absorptions of the grey background (the apertures, the same mosaic, cancel). L and M cones carry almost all of
        # d'; the measured ratio must lie between the two types' predictions (3% for their mix and the grid)
        freqs = [2.0, 16.0, 30.0]
        fes = {p: make_fe(p) for p in (2.0, 4.0)}
        sens = {p: ps.csf(fe, freqs).sensitivity for p, fe in fes.items()}
        for p in fes:
            assert bool((sens[p].diff() < 0).all())  # falls at high frequencies
        assert bool((sens[4.0] > sens[2.0]).all())  # rises with the pupil
        for i, f in enumerate(freqs):
            m = {p: _mtf_per_type(fe, f) for p, fe in fes.items()}
            scale = math.sqrt(fes[4.0].optics.irradiance_factor() / fes[2.0].optics.irradiance_factor())
            pred = [scale * m[4.0][c] / m[2.0][c] for c in (0, 1)]
            got = float(sens[4.0][i] / sens[2.0][i])
            assert min(pred) * 0.97 < got < max(pred) * 1.03, (f, got, pred)

    def test_result_fields(self, fe):
        c = ps.csf(fe, [4.0, 8.0])
        assert c.frequencies_cpd.tolist() == [4.0, 8.0] and c.stimulus == ps.GratingStimulus()
        torch.testing.assert_close(c.sensitivity, 1 / c.threshold_contrast)
        assert c.criterion_dprime == 1.0 and "2AFC" in c.task and c.noise == "Poisson" and "ideal" in c.observer


def _mtf_per_type(fe, f):
    """|sum_λ w_λ OTF_λ(f)| / sum_λ w_λ along x, w the L, M, S cones' absorptions of the grey background."""
    psf = fe.optics.psf(torch.float64)
    k = psf.shape[-1]
    x = (torch.arange(k, dtype=torch.float64) - k // 2) * fe.optics.pixel_size_deg
    otf = (psf * torch.exp(-2j * math.pi * f * x)[None, None, :]).sum((-2, -1))
    grey = fe.display(torch.full((1, 3, 2, 2), 0.5, dtype=torch.float64))[0, :, 0, 0]
    s = fe.sampler
    out = []
    for c in range(3):
        w = s.quantal_efficiency[s.cone_types == c].mean(0) * fe.optics.lens_transmittance() * grey
        out.append(float((w * otf).sum().abs() / w.sum()))
    return out


class TestPhotocurrents:
    def test_dprime_without_additive_noise_equals_excitations(self, fe):
        # the linear filter loses nothing: without the transduction noise the photocurrents' d' is the excitations'
        # over the stimulus duration at the background's variance, sum (ΔX T_on)^2 / (X0 T_on) (computed here from
        # fe.mean_excitations); the circulant model makes it exact up to round-off
        a, b = ps.grating(fe, 8.0, 0.0), ps.grating(fe, 8.0, 0.02)
        kw = dict(dt_s=2e-3, window_s=0.3, stimulus_duration_s=0.1)
        pc = ps.PhotocurrentResponses(fe, a, additive_noise=False, **kw)
        t = fe.sampler.integration_time_s
        x0, x1 = fe.mean_excitations(a)[0] / t, fe.mean_excitations(b)[0] / t
        ref = torch.sqrt((((x1 - x0) * 0.1) ** 2 / (x0 * 0.1)).sum())
        torch.testing.assert_close(ps.dprime(pc, a, b)[0], ref, rtol=1e-6, atol=0)
        noisy = ps.PhotocurrentResponses(fe, a, **kw)
        assert float(ps.dprime(noisy, a, b)[0]) < 0.9 * float(ref)  # the transduction noise costs d'
        shape = noisy.mean_responses(b).shape
        assert shape == (1, 150, fe.sampler.n_cones)

    def test_monte_carlo_and_csf(self, fe):
        # the stationary Gaussian noise's ideal observer at d' = 1 (its own Gaussian law: exact): 76.0%, 3 SE of 2000
        # trials; a small mosaic and a coarse time grid keep the (trials, T, N) draws small. Its CSF lies below the
        # excitations' over the same 0.1 s (the transduction noise)
        small = rt.FrontEnd.human(
            image_size=12, field_of_view_deg=0.2, wavelengths_nm=WL, eccentricity_varying=False, integration_time_s=0.1
        )
        a = ps.grating(small, 8.0, 0.0)
        pc = ps.PhotocurrentResponses(small, a, dt_s=1e-2, window_s=0.2)
        t = ps.threshold(pc, lambda c: ps.grating(small, 8.0, c.expand(1)))
        r = ps.percent_correct_2afc(pc, a, ps.grating(small, 8.0, t.value), trials=2000, generator=gen(3))
        assert abs(r.percent_correct - 76.02) < 3 * 100 * math.sqrt(0.76 * 0.24 / 2000)
        c_pc, c_exc = ps.csf(pc, [8.0]), ps.csf(small, [8.0])
        assert float(c_pc.sensitivity[0]) < float(c_exc.sensitivity[0])


class TestStimuli:
    @pytest.mark.parametrize("name", ["natural", "LCD-Apple"])
    def test_encode_round_trip(self, name):
        # the display decodes the encoded intensities back (sRGB exactly; the gamma table's inverse interpolation)
        disp = rt.DisplayToSpectral(name, wavelengths_nm=WL)
        lin = torch.rand(2, disp.n_primaries, 5, 5, dtype=torch.float64, generator=gen(4)) * 0.9 + 0.05
        back = disp.linear_intensities(ps.encode_linear(disp, lin))
        torch.testing.assert_close(back, lin, rtol=1e-9, atol=1e-12)

    def test_grating_contrast_and_mean(self, fe):
        # sine phase on the symmetric pixel grid: the mean is the background's; the extremes ±c about it
        g = fe.display.linear_intensities(ps.grating(fe, 4.0, 0.3))
        torch.testing.assert_close(g.mean(), torch.tensor(0.5, dtype=torch.float64), rtol=1e-12, atol=0)
        assert 0.5 * 1.28 < float(g.max()) <= 0.5 * 1.3 + 1e-12


class TestBadInput:
    def test_errors(self, fe):
        a = ps.grating(fe, 8.0, 0.0)
        with pytest.raises(ValueError, match="same"):
            ps.dprime(fe, a, a[..., :16])
        with pytest.raises(ValueError, match="criterion_dprime"):
            ps.threshold(fe, lambda c: ps.grating(fe, 8.0, c.expand(1)), criterion_dprime=-1.0)
        with pytest.raises(ValueError, match="criterion_dprime"):
            ps.csf(fe, [8.0], criterion_dprime=0.0)
        with pytest.raises(ValueError, match="cycles per degree"):
            ps.csf(fe, [4.0, -2.0])
        with pytest.raises(ValueError, match="cycles per degree"):
            ps.csf(fe, [0.0])
        with pytest.raises(ValueError, match="Nyquist"):
            ps.csf(fe, [100.0])
        with pytest.raises(ValueError, match="form"):
            ps.dprime(fe, a, a, form="exact")
        with pytest.raises(ValueError, match="noise"):
            ps.dprime(fe, a, a, noise="laplace")
        with pytest.raises(ValueError, match="observer"):
            ps.percent_correct_2afc(fe, a, a, trials=10, observer="human")
        with pytest.raises(ValueError, match="trials"):
            ps.percent_correct_2afc(fe, a, a, trials=0)
        with pytest.raises(ValueError, match="gamut"):
            ps.grating(fe, 8.0, 1.5)
        with pytest.raises(ValueError, match="low"):
            ps.threshold(fe, lambda c: ps.grating(fe, 8.0, c.expand(1)), low=0.5, high=0.1)
        with pytest.raises(TypeError, match="model"):
            ps.dprime(object(), a, a)
        with pytest.raises(ValueError, match="percent_correct"):
            ps.percent_correct_to_dprime_2afc(40.0)


def make_rgc_fe(center_deg, field_of_view_deg):
    """A small front end with the midget RGC layer: at the fovea (one cone per centre: an injective ON + OFF map)
    or at 3° (57 cones, 70 cells whose centres converge: not injective)."""
    return rt.FrontEnd.human(
        image_size=24,
        field_of_view_deg=field_of_view_deg,
        wavelengths_nm=WL,
        mosaic_center_deg=center_deg,
        eccentricity_varying=False,
        rgc="midget",
    )


@pytest.fixture(scope="module")
def rgc_fovea():
    return make_rgc_fe((0.0, 0.0), 0.15)


@pytest.fixture(scope="module")
def rgc_periphery():
    return make_rgc_fe((3.0, 0.0), 0.25)


def cones_only(fe):
    """The same display, optics and cones without the layer (the constructor's public arguments)."""
    return rt.FrontEnd(fe.display, fe.optics, fe.sampler, fe.photocurrent, qe_error_budget_sd=fe.qe_error_budget_sd)


def layer_matrix(fe):
    """W (M, N) from the layer's forward on each cone alone (the public layer, not the noise model's path)."""
    with torch.no_grad():
        return fe.rgc(torch.eye(fe.sampler.n_cones, dtype=torch.float64)).T


def dense_dprime(w, mu_a, mu_b, sigma):
    """The Gaussian-limit d' of r = W n + σ ε written out on the M-side: Δr^T (W diag(μ̄) W^T + σ² I)^+ Δr."""
    cov = w @ torch.diag((mu_a + mu_b) / 2) @ w.T + sigma**2 * torch.eye(w.shape[0], dtype=w.dtype)
    dr = w @ (mu_b - mu_a)
    return torch.sqrt(dr @ (torch.linalg.solve(cov, dr) if sigma > 0 else torch.linalg.pinv(cov, hermitian=True) @ dr))


class TestMidgetRGC:
    def test_additive_noise_only(self, rgc_fovea):
        # Poisson off: d' = |Δr| / σ with Δr the layer's responses to the two stimuli's excitations (analytic)
        fe, plain = rgc_fovea, cones_only(rgc_fovea)
        a, b = ps.grating(fe, 8.0, 0.0), ps.grating(fe, 8.0, 0.02)
        model = ps.MidgetRGCResponses(fe, noise_sd=2.0, poisson=False)
        ref = (fe.rgc(plain.mean_excitations(b)) - fe.rgc(plain.mean_excitations(a))).norm() / 2.0
        torch.testing.assert_close(ps.dprime(model, a, b)[0], ref, rtol=1e-10, atol=0)

    def test_data_processing_equality_and_added_noise(self, rgc_fovea):
        # the fovea's map (one cone per ON and per OFF centre) is injective: without added noise the ideal observer of
        # the mRGCs is the cones' (independent reference: rt.dprime on the same front end without the layer), to
        # round-off; with σ > 0 it is strictly lower, and equals the dense M-side formula (pinv of the M×M covariance,
        # where the code solves on the N side by the push-through identity)
        fe, plain = rgc_fovea, cones_only(rgc_fovea)
        assert ps.MidgetRGCResponses(fe).noise_model("poisson").injective()
        a = ps.grating(fe, [4.0, 16.0], [0.0, 0.0])
        b = ps.grating(fe, [4.0, 16.0], [0.01, 0.03])
        d_cones = ps.dprime(plain, a, b)
        torch.testing.assert_close(ps.dprime(fe, a, b), d_cones, rtol=1e-10, atol=0)
        noisy = ps.MidgetRGCResponses(fe, noise_sd=3.0)
        d_noisy = ps.dprime(noisy, a, b)
        assert bool((d_noisy < d_cones * (1 - 1e-4)).all())
        w = layer_matrix(fe)
        mu_a, mu_b = plain.mean_excitations(a), plain.mean_excitations(b)
        ref = torch.stack([dense_dprime(w, mu_a[i], mu_b[i], 3.0) for i in range(2)])
        torch.testing.assert_close(d_noisy, ref, rtol=1e-8, atol=0)

    def test_not_injective_is_lower(self, rgc_periphery):
        # at 3° the centres converge (57 cones, 70 cells, rank < 57): d' is below the cones' and equals the dense
        # pseudo-inverse of the (singular) M×M covariance; σ > 0 lowers it further
        fe, plain = rgc_periphery, cones_only(rgc_periphery)
        assert not ps.MidgetRGCResponses(fe).noise_model("poisson").injective()
        a, b = ps.grating(fe, 4.0, 0.0), ps.grating(fe, 4.0, 0.05)
        d = ps.dprime(fe, a, b)[0]
        ref = dense_dprime(layer_matrix(fe), plain.mean_excitations(a)[0], plain.mean_excitations(b)[0], 0.0)
        torch.testing.assert_close(d, ref, rtol=1e-7, atol=0)
        assert float(d) < 0.999 * float(ps.dprime(plain, a, b)[0])
        assert float(ps.dprime(ps.MidgetRGCResponses(fe, noise_sd=2.0), a, b)[0]) < float(d)

    def test_gradcheck_float64(self):
        # the three solution paths (σ > 0 on each side, σ = 0 injective, σ = 0 not injective) are smooth in the means
        w_tall = torch.randn(7, 4, dtype=torch.float64, generator=gen(20))  # M > N, injective
        w_wide = torch.randn(3, 5, dtype=torch.float64, generator=gen(21))  # M < N
        mu_a = 50 + 10 * torch.rand(2, 4, dtype=torch.float64, generator=gen(22))
        for w, sigma in ((w_tall, 0.0), (w_tall, 2.0), (w_wide, 0.0), (w_wide, 2.0)):
            nm = ps.LinearPoissonNoise(w, sigma=sigma)
            a = mu_a if w.shape[1] == 4 else 50 + 10 * torch.rand(2, 5, dtype=torch.float64, generator=gen(23))
            a = a.clone().requires_grad_(True)
            b = (a.detach() * 1.05).requires_grad_(True)
            assert torch.autograd.gradcheck(nm.dprime, (a, b))

    def test_monte_carlo_ideal_and_csf(self, rgc_periphery):
        # 2AFC with exact Poisson counts through W plus the layer's noise, the Gaussian ideal observer (the linear
        # discriminant) at the d' = 1 contrast: Φ(1/√2) = 76.02%; ~700 R* per cone, so the discriminant's decision
        # variable is Gaussian well below the Monte Carlo error; 6000 trials: binomial SE 0.55%, 3 SE
        fe = rgc_periphery
        model = ps.MidgetRGCResponses(fe, noise_sd=5.0)
        t = ps.threshold(model, lambda c: ps.grating(fe, 8.0, c.expand(1)))
        assert bool(t.found.all())
        a, b = ps.grating(fe, 8.0, 0.0), ps.grating(fe, 8.0, t.value)
        r = ps.percent_correct_2afc(model, a, b, trials=6000, generator=gen(30))
        se = 100 * math.sqrt(0.76 * 0.24 / 6000)
        assert abs(r.percent_correct - 100 * 0.5 * math.erfc(-1 / 2)) < 3 * se
        assert "through the linear layer" in r.noise and "additive Gaussian (sigma 5)" in r.noise
        # the template observer sees the mRGCs' noise-free means W μ; it cannot beat the ideal (3 SE margin)
        r_t = ps.percent_correct_2afc(model, a, b, trials=6000, observer="template", generator=gen(31))
        assert 50 < r_t.percent_correct < r.percent_correct + 3 * se
        c = ps.csf(fe, [2.0, 8.0])
        assert bool(torch.isfinite(c.threshold_contrast).all()) and "through the linear layer" in c.noise

    def test_bad_input(self, rgc_periphery, fe):
        a = ps.grating(rgc_periphery, 4.0, 0.0)
        with pytest.raises(ValueError, match="layer pools 57 cones"):
            ps.MidgetRGCResponses(fe, rgc_periphery.rgc)
        with pytest.raises(ValueError, match="noise_sd must be a finite number >= 0"):
            ps.MidgetRGCResponses(rgc_periphery, noise_sd=-1.0)
        with pytest.raises(ValueError, match="sigma must be a finite number >= 0"):
            ps.LinearPoissonNoise(torch.eye(3, dtype=torch.float64), sigma=-0.5)
        with pytest.raises(ValueError, match="poisson=False needs noise_sd > 0"):
            ps.MidgetRGCResponses(rgc_periphery, poisson=False)
        with pytest.raises(ValueError, match="fe has no rgc layer"):
            ps.MidgetRGCResponses(fe)
        relu = rt.MidgetRGCLayer(rgc_periphery.rgc.mosaic, nonlinearity="relu")
        with pytest.raises(ValueError, match="linear layer"):
            ps.MidgetRGCResponses(rgc_periphery, relu)
        with pytest.raises(ValueError, match="LinearPoissonNoise"):
            ps.dprime(rgc_periphery, a, a, noise=ps.GaussianNoise(sigma=1.0))
        with pytest.raises(ValueError, match=r"cones' rates \(B, N\) = \(B, 3\)"):
            ps.LinearPoissonNoise(torch.eye(3, dtype=torch.float64)).dprime(torch.ones(1, 4), torch.ones(1, 4))
        with pytest.raises(ValueError, match="LINEAR_NOISE_MAX_RESPONSES"):
            ps.LinearPoissonNoise(torch.zeros(ps.LINEAR_NOISE_MAX_RESPONSES + 1, 1))
