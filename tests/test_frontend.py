from functools import partial

import pytest
import torch

import retinatorch as rt

#: the exact low-rank path: the quantal efficiency at the sampler's full rank (the default budget's truncation is
#: tested in tests/test_frontend_qe_budget.py), so the low-rank and spectral paths agree to round-off
human = partial(rt.FrontEnd.human, qe_error_budget_sd=0.0)


@pytest.fixture(scope="module")
def fe():
    return human(image_size=48, field_of_view_deg=0.8)


class TestLowRankPath:
    def test_equals_spectral_path(self, fe):
        # the exact low-rank path and the stage-by-stage path run the same linear algebra in a different
        # order: equal to float64 round-off (the issue asks for 1e-6)
        rgb = torch.rand(3, 3, 48, 48, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        a, b = fe(rgb), fe.forward_spectral(rgb)
        assert float(((a - b).abs() / b.abs()).max()) < 1e-10

    @pytest.mark.parametrize(
        "kw",
        [
            dict(display="LCD-Apple", mean_luminance_cd_m2=50.0),
            dict(display="LCD-Samsung-RGBW"),
            dict(mosaic_center_deg=(3.0, 1.0), defocus_diopters=1.0),
            dict(pupil_diameter_mm=6.0, eccentricity_varying=False),
        ],
    )
    def test_equals_spectral_path_configurations(self, kw):
        fe = human(image_size=40, field_of_view_deg=0.6, **kw)
        p = fe.display.n_primaries
        rgb = torch.rand(2, p, 40, 40, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        a, b = fe(rgb), fe.forward_spectral(rgb)
        assert float(((a - b).abs() / b.abs()).max()) < 1e-10

    def test_precomputed_kernel_spectra_follow_the_stages(self):
        # the effective kernels' OTFs are made at construction; swapping a stage (as benchmarks/frontend.py does
        # with the reference optics) or making a parameter learnable must bypass them: the low-rank path then
        # still equals the spectral path of the new configuration
        fe = human(image_size=40, field_of_view_deg=0.6)
        assert len(fe._derived) > 0  # kernels made at construction
        rgb = torch.rand(2, 3, 40, 40, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
        before = fe(rgb)
        fe.optics = rt.WavefrontOptics(
            wavelengths_nm=fe.display.wavelengths_nm,
            pixel_size_deg=0.6 / 40,
            defocus_diopters=1.5,
            image_size=(40, 40),
            allow_negative_radiance=True,
        )
        a, b = fe(rgb), fe.forward_spectral(rgb)
        assert float(((a - b).abs() / b.abs()).max()) < 1e-10
        assert float(((a - before).abs() / before.abs()).max()) > 1e-3
        learn = human(image_size=40, field_of_view_deg=0.6)
        learn.optics = rt.WavefrontOptics(
            wavelengths_nm=fe.display.wavelengths_nm,
            pixel_size_deg=0.6 / 40,
            learnable=("defocus_diopters",),
            allow_negative_radiance=True,
        )
        with torch.no_grad():
            learn.optics.defocus_diopters.fill_(0.3)
            a, b = learn(rgb), learn.forward_spectral(rgb)
        assert float(((a - b).abs() / b.abs()).max()) < 1e-10

    def test_natural_display_xyz_scale(self, fe):
        # uniform sRGB white at 100 cd/m² on the natural display: excitations equal the analytic integral
        rgb = torch.ones(1, 3, 48, 48, dtype=torch.float64)
        rad = fe.display(rgb)
        irr = fe.optics.irradiance_factor() * rt.lens_transmittance(fe.display.wavelengths_nm) * rad[0, :, 0, 0]
        s = fe.sampler
        ref = s.integration_time_s * s.aperture_area_m2 * (s.quantal_efficiency * irr * s.delta_nm).sum(1)
        # ISETBio's off-axis falloff, on by default: cos⁴ of each cone's field angle, (1 + tan²x + tan²y)⁻² (a pixel at
        # (x, y) deg lies at (f tan x, f tan y) on the image plane; the blur of this smooth factor is below 1e-8)
        x, y = torch.deg2rad(s.positions_deg).unbind(-1)
        ref = ref * (1 + torch.tan(x) ** 2 + torch.tan(y) ** 2) ** -2
        # the sampler's rank-limited quantal efficiency (tolerance 1e-6) bounds the agreement away from the edges;
        # within a PSF of them the falloff image is mean-padded before the blur (3e-5 at the corners, measured)
        out = fe(rgb)[0]
        inner = s.positions_deg.abs().amax(1) < 0.2
        torch.testing.assert_close(out[inner], ref[inner], rtol=1e-5, atol=0)
        torch.testing.assert_close(out, ref, rtol=5e-5, atol=0)

    def test_float32_vs_float64(self, fe):
        rgb = torch.rand(2, 3, 48, 48, dtype=torch.float64)
        a = fe(rgb)
        b = fe.to(torch.float32)(rgb.float())
        fe.to(torch.float64)
        assert b.dtype == torch.float32
        assert float(((a - b.double()).abs() / a.abs()).max()) < 1e-3

    def test_batched_equals_per_sample_and_batch_sizes(self, fe):
        rgb = torch.rand(4, 3, 48, 48, dtype=torch.float64)
        out = fe(rgb)
        for i in range(4):
            torch.testing.assert_close(out[i : i + 1], fe(rgb[i : i + 1]), rtol=1e-12, atol=0)
        big = fe(torch.rand(64, 3, 48, 48, dtype=torch.float64))
        assert big.shape == (64, fe.sampler.n_cones) and torch.isfinite(big).all()

    def test_gradients(self, fe):
        rgb = torch.rand(2, 3, 48, 48, dtype=torch.float64, requires_grad=True)
        fe(rgb).sum().backward()
        assert torch.isfinite(rgb.grad).all() and float(rgb.grad.abs().sum()) > 0


SPARSE_WL = rt.wavelengths_nm(400, 700, 50)


class TestExtremes:
    @pytest.mark.parametrize(
        "kw,rgb_value",
        [
            (dict(), 0.0),  # black
            (dict(display="LCD-Apple", mean_luminance_cd_m2=1e5), 1.0),  # white at 1e5 cd/m²
            (dict(pupil_diameter_mm=1.0, zernike_um=torch.zeros(15)), 0.5),
            # the large blurs need PSF grids of ~1300² fine samples (5 GB of Zernike basis at 31 λ for the
            # 7.5 mm pupil); what is extreme is the blur, not the wavelength count, so these run on 7 λ
            (dict(pupil_diameter_mm=7.5, wavelengths_nm=SPARSE_WL), 0.5),  # largest Thibos pupil
            (dict(pupil_diameter_mm=8.0, zernike_um=torch.zeros(15), wavelengths_nm=SPARSE_WL), 0.5),
            (dict(defocus_diopters=10.0, wavelengths_nm=SPARSE_WL), 0.5),
            (dict(defocus_diopters=-10.0, wavelengths_nm=SPARSE_WL), 0.5),
            (dict(mosaic_center_deg=(20.0, 0.0)), 0.5),
            (dict(mosaic_center_deg=(40.0, 0.0)), 0.5),
        ],
    )
    def test_finite_outputs_and_gradients(self, kw, rgb_value):
        # the default front end, as a user builds it (its rank budget: per-type ranks on the plane path)
        fe = rt.FrontEnd.human(image_size=32, field_of_view_deg=1.0, **kw)
        for dtype in (torch.float64, torch.float32):
            m = fe.to(dtype)
            rgb = torch.full((1, 3, 32, 32), rgb_value, dtype=dtype)
            rgb[..., :16] *= 0.5
            rgb.requires_grad_(True)
            out = m(rgb)
            assert torch.isfinite(out).all()
            out.sum().backward()
            assert torch.isfinite(rgb.grad).all()


class TestVideoAndNoise:
    def test_video_to_photocurrent(self):
        fe = human(image_size=32, field_of_view_deg=0.5, photocurrent="foveal")
        video = torch.full((1, 20, 3, 32, 32), 0.5, dtype=torch.float64)
        video[:, 10:] = 0.9
        cur = fe(video, dt_s=1e-3)
        assert cur.shape == (1, 20, fe.sampler.n_cones)
        assert float(cur[:, 15].mean()) > float(cur[:, 5].mean())  # brighter -> less dark current
        with pytest.raises(ValueError, match="dt_s is required"):
            fe(video)

    def test_human_takes_a_built_photocurrent_stage(self):
        # issue #31 §7: the module itself, used as it is (FrontEnd takes one too); a preset name gives equal currents
        stage = rt.PhotocurrentODE(params="foveal")
        fe = human(image_size=16, field_of_view_deg=0.25, photocurrent=stage)
        assert fe.photocurrent is stage
        named = human(image_size=16, field_of_view_deg=0.25, photocurrent="foveal")
        video = torch.full((1, 5, 3, 16, 16), 0.5, dtype=torch.float64)
        torch.testing.assert_close(fe(video, dt_s=1e-3), named(video, dt_s=1e-3), rtol=0, atol=0)
        with pytest.raises(TypeError, match="photocurrent must be None, 'foveal', 'peripheral'.*got int"):
            human(image_size=16, field_of_view_deg=0.25, photocurrent=3)

    def test_video_without_photocurrent_is_per_frame(self, fe):
        video = torch.rand(2, 3, 3, 48, 48, dtype=torch.float64)
        out = fe(video)
        torch.testing.assert_close(out[1, 2], fe(video[1, 2][None])[0])

    def test_poisson_seeded(self):
        fe = human(image_size=32, field_of_view_deg=0.5, noise="poisson")
        rgb = torch.full((2, 3, 32, 32), 0.5, dtype=torch.float64)
        a = fe(rgb, generator=torch.Generator().manual_seed(3))
        b = fe(rgb, generator=torch.Generator().manual_seed(3))
        assert torch.equal(a, b) and torch.equal(a, a.round())


class TestConstruction:
    def test_mismatch_errors(self):
        wl = rt.wavelengths_nm(400, 700, 10)
        m = rt.ConeMosaic.generate(size_deg=0.3)
        d = rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=wl)
        o = rt.WavefrontOptics(wavelengths_nm=wl, pixel_size_deg=1 / 60)
        s_wl = rt.ConeMosaicSampling(m, wavelengths_nm=rt.wavelengths_nm(400, 700, 20), pixel_size_deg=1 / 60)
        with pytest.raises(ValueError, match="wavelengths differ"):
            rt.FrontEnd(d, o, s_wl)
        s_px = rt.ConeMosaicSampling(m, wavelengths_nm=wl, pixel_size_deg=0.5 / 60)
        with pytest.raises(ValueError, match="pixel sizes differ"):
            rt.FrontEnd(d, o, s_px)
        with pytest.raises(TypeError, match="optics must be a WavefrontOptics"):
            rt.FrontEnd(d, "optics", s_px)

    def test_human_geometry(self, fe):
        assert abs(fe.optics.pixel_size_deg - 0.8 / 48) < 1e-15
        p = fe.sampler.positions_deg
        assert float(p.abs().max()) < 0.4
        with pytest.raises(ValueError, match="48x48 pixels"):
            fe(torch.rand(1, 3, 40, 40, dtype=torch.float64))

    def test_tolerance_table(self):
        fe = human(image_size=32, field_of_view_deg=0.5, tolerance=0.02)
        assert fe.display.wavelengths_nm.numel() == 61  # 5 nm (TOLERANCE_TABLE, benchmarks/tolerance.py)
        with pytest.raises(ValueError, match="below the smallest measured error"):
            human(image_size=32, field_of_view_deg=0.5, tolerance=1e-6)

    def test_compile_lowrank(self):
        # torch.compile on the low-rank path (documented in the README); the cached kernels are looked up eagerly
        # on every compiled call, so an in-place edit after compilation takes effect there too
        fe = human(image_size=48, field_of_view_deg=0.8)
        rgb = torch.rand(1, 3, 48, 48, dtype=torch.float64)
        compiled = torch.compile(fe.excitations)
        torch.testing.assert_close(compiled(rgb), fe(rgb), rtol=1e-9, atol=0)
        before = compiled(rgb)
        with torch.no_grad():
            fe.optics.defocus_diopters.fill_(1.0)
        after = compiled(rgb)
        assert _rel(after, fe.forward_spectral(rgb)) < 1e-9 and _rel(after, before) > 1e-3

    def test_compile_captures_the_hot_path_in_one_graph(self):
        # issue #15: torch.compile(fe) puts the whole compute (padding, FFTs: the inverse in two steps,
        # irfft2_cropped; the per-kernel products, the sparse sampling as the opaque op retinatorch::csr_matmul, the
        # quantal-efficiency contraction) in ONE graph; the
        # derived-state look-ups run eagerly in front of it (a graph break each, by design: module _cache).
        fe = human(image_size=32, field_of_view_deg=0.5, seed=0).eval()
        rgb = torch.rand(2, 3, 32, 32)
        with torch.no_grad(), rt.input_checks(False):
            explain = torch._dynamo.explain(fe)(rgb)
        torch._dynamo.reset()

        def ops(g):
            return {str(n.target) for n in g.graph.nodes if n.op == "call_function"}

        hot = [g for g in explain.graphs if any("fft" in o for o in ops(g))]
        assert len(hot) == 1, [sorted(ops(g)) for g in explain.graphs]
        names = ops(hot[0])
        assert any("irfft" in o for o in names) and any("csr_matmul" in o for o in names), sorted(names)
        # every break is a derived-state look-up (the eager, version-checked cache), none inside the compute
        for reason in explain.break_reasons:
            assert any(f.name in _LOOKUPS for f in reason.user_stack), reason

    def test_compiled_front_end_equals_eager_and_is_not_stale(self):
        # compiled (whole module, training mode, with gradients) equals eager to round-off in float64, the
        # gradient too, and an in-place edit after compilation takes effect (the look-ups are not traced)
        fe = human(image_size=32, field_of_view_deg=0.5, seed=0)
        rgb = torch.rand(2, 3, 32, 32, dtype=torch.float64, requires_grad=True)
        compiled = torch.compile(fe)
        out_c = compiled(rgb)
        (g_c,) = torch.autograd.grad(out_c.sum(), rgb)
        out_e = fe(rgb)
        (g_e,) = torch.autograd.grad(out_e.sum(), rgb)
        torch.testing.assert_close(out_c, out_e, rtol=1e-10, atol=0)  # float64 round-off of reordered sums
        torch.testing.assert_close(g_c, g_e, rtol=1e-10, atol=1e-12 * float(g_e.abs().max()))
        with torch.no_grad():
            fe.optics.defocus_diopters.fill_(1.0)
        with torch.no_grad():
            after = compiled(rgb)
            assert _rel(after, fe.forward_spectral(rgb)) < 1e-9 and _rel(after, out_e) > 1e-3
        torch._dynamo.reset()


class TestPhotocurrentChoice:
    def test_low_contrast_video_uses_linear_model_within_tolerance(self):
        # a 5% flicker: 0.5·c² = 1.25e-3 <= 5e-3, so the linear model runs; its currents match the ODE's
        # within the tolerance (fraction of the dark current)
        fe = human(image_size=24, field_of_view_deg=0.3, photocurrent="foveal", tolerance=5e-3)
        video = torch.full((1, 60, 3, 24, 24), 0.5, dtype=torch.float64)
        video[:, 20:40] = 0.5 * 1.05 ** (1 / 2.4)  # ~5% luminance step through the sRGB decoding
        rate = fe(video.reshape(60, 3, 24, 24)).reshape(1, 60, -1) / fe.sampler.integration_time_s
        assert fe.photocurrent_path(rate) == "linear"
        ode = fe.photocurrent(rate, dt_s=1e-3)
        lin = fe(video, dt_s=1e-3)
        assert float((lin - ode).abs().max()) < 5e-3 * 86.15
        # a high-contrast video goes through the ODE
        video[:, 20:40] = 1.0
        rate = fe(video.reshape(60, 3, 24, 24)).reshape(1, 60, -1) / fe.sampler.integration_time_s
        assert fe.photocurrent_path(rate) == "ode"
        assert fe.photocurrent.max_pde_change is None  # tolerance >= 2e-3: one fixed step per ms


_LOOKUPS = ("lowrank_tables", "static_sampling_tables")  # the eager look-ups in front of the compute


def _rel(a, b):
    return float(((a - b).abs() / b.abs().clamp(min=1e-300)).max())


class TestDerivedState:
    """The front end's cached kernels follow its stages' state (issue #13)."""

    def test_load_state_dict_from_a_differently_built_twin(self):
        # before the fix the kernels, keyed on the stages' id(), kept the old optics after a load
        a = human(image_size=32, field_of_view_deg=0.5)
        b = human(
            image_size=32,
            field_of_view_deg=0.5,
            defocus_diopters=0.75,
            zernike_um=rt.sample_thibos_zernike(1, 3.0, torch.Generator().manual_seed(2))[0],
        )
        rgb = torch.rand(2, 3, 32, 32, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        before = a(rgb)
        a.load_state_dict(b.state_dict())
        assert _rel(a(rgb), b(rgb)) < 1e-12
        assert _rel(a(rgb), a.forward_spectral(rgb)) < 1e-10
        assert _rel(a(rgb), before) > 1e-3

    def test_display_twin(self):
        # two displays with the same table sizes: the loaded primaries and gamma take effect on both paths
        a = human(image_size=32, field_of_view_deg=0.5, display="LCD-Dell")
        b = human(image_size=32, field_of_view_deg=0.5, display="CRT-Dell", mean_luminance_cd_m2=40.0)
        a.display.mean_luminance_cd_m2 = 40.0
        rgb = torch.rand(2, 3, 32, 32, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        a(rgb)
        a.load_state_dict(b.state_dict())
        assert _rel(a(rgb), b(rgb)) < 1e-12 and _rel(a.forward_spectral(rgb), b(rgb)) < 1e-10

    def test_in_place_edits_take_effect(self):
        fe = human(image_size=32, field_of_view_deg=0.5, display="LCD-Apple")
        rgb = torch.rand(1, 3, 32, 32, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
        before = fe(rgb)
        for edit in (
            lambda: fe.optics.defocus_diopters.fill_(0.5),
            lambda: fe.optics.lens_density.mul_(1.5),
            lambda: fe.display.spd_quanta.mul_(2.0),
            lambda: fe.display.gamma.pow_(1.2),
        ):
            with torch.no_grad():
                edit()
            assert _rel(fe(rgb), fe.forward_spectral(rgb)) < 1e-10
        assert _rel(fe(rgb), before) > 1e-2

    def test_deepcopy_and_pickle(self):
        import copy
        import pickle

        fe = human(image_size=32, field_of_view_deg=0.5)
        rgb = torch.rand(1, 3, 32, 32, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
        ref = fe(rgb)
        for other in (copy.deepcopy(fe), pickle.loads(pickle.dumps(fe))):
            assert _rel(other(rgb), ref) < 1e-12
        c = copy.deepcopy(fe)
        with torch.no_grad():
            c.optics.defocus_diopters.fill_(1.0)
        assert _rel(c(rgb), ref) > 1e-3 and _rel(fe(rgb), ref) == 0.0

    def test_device(self, device):
        fe = human(image_size=32, field_of_view_deg=0.5)
        rgb = torch.rand(2, 3, 32, 32, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
        ref = fe(rgb)
        moved = fe.to(device)
        out = moved(rgb.to(device))
        assert out.device.type == device.type
        assert _rel(out.cpu(), ref) < 1e-10
        assert _rel(moved.forward_spectral(rgb.to(device)).cpu(), ref) < 1e-10

    def test_input_checks_switch(self):
        fe = human(image_size=32, field_of_view_deg=0.5)
        bad = torch.full((1, 3, 32, 32), 2.0, dtype=torch.float64)
        with pytest.raises(ValueError, match="rgb must lie in"):
            fe(bad)
        with rt.input_checks(False):
            assert fe(bad).shape == (1, fe.sampler.n_cones)  # no data-dependent check, no sync
        with pytest.raises(ValueError, match="rgb must lie in"):
            fe(bad)


class TestExactOrRefused:
    def test_clip_negative_natural_display_is_refused(self):
        # the low-rank path assumes a linear display: clipping the natural display's negative spectra made
        # fe(rgb) differ from forward_spectral by ~14% without a word; now it says why and what to use
        fe = human(image_size=32, field_of_view_deg=0.5)
        clipped = rt.DisplayToSpectral("natural", wavelengths_nm=fe.display.wavelengths_nm, clip_negative=True)
        fe2 = rt.FrontEnd(clipped, fe.optics, fe.sampler)
        rgb = torch.rand(1, 3, 32, 32, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
        with pytest.raises(ValueError, match="forward_spectral"):
            fe2(rgb)
        assert torch.isfinite(fe2.forward_spectral(rgb)).all()
        # clipping a display whose spectra are non-negative is the identity: the low-rank path stays exact
        lcd = human(image_size=32, field_of_view_deg=0.5, display="LCD-Apple")
        lcd_clip = rt.FrontEnd(
            rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=lcd.display.wavelengths_nm, clip_negative=True),
            lcd.optics,
            lcd.sampler,
        )
        assert _rel(lcd_clip(rgb), lcd_clip.forward_spectral(rgb)) < 1e-10

    def test_negative_display_needs_negative_aware_stages(self):
        wl = rt.wavelengths_nm(400, 700, 10)
        m = rt.ConeMosaic.generate(size_deg=0.3)
        d = rt.DisplayToSpectral("natural", wavelengths_nm=wl)
        o = rt.WavefrontOptics(wavelengths_nm=wl, pixel_size_deg=1 / 60)
        s = rt.ConeMosaicSampling(m, wavelengths_nm=wl, pixel_size_deg=1 / 60)
        with pytest.raises(ValueError, match="allow_negative_radiance=True"):
            rt.FrontEnd(d, o, s)


class TestPropertyLowRankEqualsSpectral:
    """Over random valid configurations the exact low-rank path equals the stage-by-stage path (noise off)."""

    from hypothesis import HealthCheck, given, settings, strategies as st

    @settings(max_examples=12, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
    @given(
        display=st.sampled_from(["natural", "LCD-Apple", "OLED-Sony", "CRT-Dell", "LCD-Samsung-RGBW"]),
        pupil=st.sampled_from([2.0, 3.0, 4.5]),
        defocus=st.floats(-1.0, 1.0),
        dtype=st.sampled_from([torch.float64, torch.float32]),
        center=st.tuples(st.floats(-8.0, 8.0), st.floats(-8.0, 8.0)),
        mean_lum=st.one_of(st.none(), st.floats(1.0, 500.0)),
        varying=st.booleans(),
        seed=st.integers(0, 99),
    )
    def test_equal(self, display, pupil, defocus, dtype, center, mean_lum, varying, seed):
        fe = human(
            image_size=24,
            field_of_view_deg=0.4,
            display=display,
            pupil_diameter_mm=pupil,
            defocus_diopters=defocus,
            mosaic_center_deg=center,
            mean_luminance_cd_m2=mean_lum,
            eccentricity_varying=varying,
            seed=seed,
        ).to(dtype)
        rgb = torch.rand(2, fe.display.n_primaries, 24, 24, dtype=dtype, generator=torch.Generator().manual_seed(seed))
        a, b = fe(rgb), fe.forward_spectral(rgb)
        # the two paths sum the same terms in another order: float64 round-off, or float32 round-off
        # amplified by the mean-subtracted convolution (relative to each excitation's size)
        tol = 1e-10 if dtype == torch.float64 else 2e-4
        assert _rel(a.double(), b.double()) < tol


@pytest.mark.parametrize("size", [0, 1, (32,), (32, 0), 2.5])
def test_human_rejects_bad_image_sizes(size):
    with pytest.raises(ValueError, match="image_size must be"):
        human(image_size=size, field_of_view_deg=0.5)


@pytest.mark.parametrize("module", ["retinatorch.frontend", "retinatorch.evaluate"])
def test_composition_reads_no_private_member_of_a_stage(module):
    # FrontEnd read optics._batched_eye, optics._otf_size, sampler._csr_size and imported _padded_size (issue #13)
    import importlib
    from pathlib import Path

    from .private_access import private_accesses

    mod = importlib.import_module(module)
    assert private_accesses(Path(mod.__file__).read_text(), mod.__package__) == []
    old = "from .optics.wavefront_optics import _padded_size\nx = optics._otf_size\n"
    assert len(private_accesses(old, "retinatorch")) == 2


def test_input_checks_context_is_per_thread():
    # overlapping blocks in two threads must not leave the checks off, nor switch them off in other threads
    import threading

    seen = {}
    inside = threading.Event()
    leave = threading.Event()

    def worker():
        with rt.input_checks(False):
            seen["worker"] = rt.input_checks_enabled()
            inside.set()
            leave.wait(5)

    t = threading.Thread(target=worker)
    t.start()
    inside.wait(5)
    seen["main_while_worker_inside"] = rt.input_checks_enabled()
    with rt.input_checks(False):
        leave.set()
        t.join(5)
    assert seen == {"worker": False, "main_while_worker_inside": True}
    assert rt.input_checks_enabled()


@pytest.mark.parametrize("convert", ["half", "bfloat16"])
def test_half_precision_is_a_clear_error_not_nan(convert):
    # fe.half() used to return NaN silently (the photon tables overflow float16)
    fe = human(image_size=16, field_of_view_deg=0.25)
    rgb = torch.rand(1, 3, 16, 16)
    with pytest.raises(TypeError, match="float32 or float64"):
        getattr(fe, convert)()(rgb)
    fe.float()
    # half/bfloat16 *images* (mixed-precision data loaders) are computed in float32 (issue #15): the result of
    # the float32 copy of the same values, exactly
    low = getattr(rgb, convert)()
    out = fe(low)
    assert out.dtype == torch.float32
    assert torch.equal(out, fe(low.float()))


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_autocast_runs_in_full_precision(dtype):
    # issue #15: under torch.autocast("cpu", bfloat16) the sparse sampling crashed ("addmm_out_sparse_csr_impl_mkl
    # not implemented for BFloat16"). Every layer runs with autocast off and returns its input's dtype: the result
    # equals the one without autocast, bit for bit, on every path and stage
    fe = human(image_size=16, field_of_view_deg=0.5, seed=0, photocurrent="foveal")
    rgb = torch.rand(2, 3, 16, 16)
    video = rgb[:, None].expand(2, 3, 3, 16, 16).contiguous()
    calls = {
        "lowrank": lambda: fe(rgb),
        "spectral": lambda: fe.forward_spectral(rgb),
        "video": lambda: fe(video, dt_s=1e-3),
        "stages": lambda: fe.sampler(fe.optics(fe.display(rgb))),
    }
    ref = {k: f() for k, f in calls.items()}
    with torch.autocast("cpu", dtype=dtype):
        for k, f in calls.items():
            out = f()
            assert out.dtype == torch.float32, k
            assert torch.equal(out, ref[k]), k
