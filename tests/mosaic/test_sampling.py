import pytest
import torch

import retinatorch as rt

WL = rt.wavelengths_nm(400, 700, 20)
PIX = 1.0 / 60


@pytest.fixture(scope="module")
def mosaic():
    return rt.ConeMosaic.generate(size_deg=(0.6, 0.4), center_deg=(1.0, 0.5), seed=2)


def sampler(mosaic, **kw):
    kw.setdefault("image_size", (40, 50))
    return rt.ConeMosaicSampling(mosaic, wavelengths_nm=WL, pixel_size_deg=PIX, **kw)


class TestExcitations:
    def test_uniform_field_analytic(self, mosaic):
        # n = t · A · Σ_λ q(λ) E Δλ: the aperture weights integrate to 1 (rank tolerance 1e-12 here)
        s = sampler(mosaic, qe_rank_tolerance=1e-12)
        spectrum = torch.linspace(1, 2, WL.numel(), dtype=torch.float64) * 1e17
        img = spectrum.reshape(1, -1, 1, 1).expand(2, -1, 40, 50)
        ref = s.integration_time_s * s.aperture_area_m2 * (s.quantal_efficiency * spectrum * s.delta_nm).sum(1)
        torch.testing.assert_close(s(img), ref[None].expand(2, -1), rtol=1e-8, atol=0)

    def test_linear_ramp_reads_cone_centre(self, mosaic):
        # bilinear interpolation reproduces a linear image exactly and a pillbox is symmetric, so each cone
        # reads the ramp at its own position: this pins the image geometry (centre, y up, pixel pitch)
        s = sampler(mosaic, image_center_deg=(1.02, 0.48), qe_rank_tolerance=1e-12)
        h, w = 40, 50
        xs = 1.02 + (torch.arange(w, dtype=torch.float64) - (w - 1) / 2) * PIX
        ys = 0.48 + ((h - 1) / 2 - torch.arange(h, dtype=torch.float64)) * PIX
        ramp = 1.0 + 0.3 * xs[None, :] - 0.7 * ys[:, None]  # > 0 over the image
        img = (ramp[None, None] * 1e16).expand(1, WL.numel(), h, w)
        p = mosaic.positions_deg
        at_cone = 1.0 + 0.3 * p[:, 0] - 0.7 * p[:, 1]
        unit = s.integration_time_s * s.aperture_area_m2 * (s.quantal_efficiency * 1e16 * s.delta_nm).sum(1)
        torch.testing.assert_close(s(img)[0], unit * at_cone, rtol=1e-8, atol=0)

    def test_gaussian_aperture_uniform(self, mosaic):
        s = sampler(mosaic, aperture="gaussian", qe_rank_tolerance=1e-12)
        img = torch.full((1, WL.numel(), 40, 50), 1e17, dtype=torch.float64)
        ref = s.integration_time_s * s.aperture_area_m2 * (s.quantal_efficiency * 1e17 * s.delta_nm).sum(1)
        torch.testing.assert_close(s(img)[0], ref, rtol=1e-8, atol=0)

    def test_lowrank_quantal_efficiency(self, mosaic):
        s = sampler(mosaic)
        # the default tolerance 1e-6 bounds the reconstructed relative residual of every type
        assert max(s.qe_lowrank_relative_error) <= 1e-6
        exactish = sampler(mosaic, qe_rank_tolerance=1e-12)
        assert max(exactish.qe_lowrank_relative_error) < 1e-8  # float64 SVD floor ~1e-9
        flat = sampler(mosaic, eccentricity_varying=False)
        assert flat.qe_rank == 1

    def test_csr_path_equals_lazy_and_moving(self, mosaic):
        img = torch.rand(2, WL.numel(), 40, 50, dtype=torch.float64) * 1e16
        a = sampler(mosaic)(img)
        b = sampler(mosaic, image_size=None)(img)
        c = sampler(mosaic)(img, eye_positions_deg=torch.zeros(2, 2, dtype=torch.float64))
        torch.testing.assert_close(a, b, rtol=1e-12, atol=0)
        torch.testing.assert_close(a, c, rtol=1e-10, atol=0)

    def test_eye_movement_shift(self, mosaic):
        # the eye 3 pixels to the right: each cone reads the image 3 pixels further right, i.e. the
        # same as a static eye viewing the image cropped 3 pixels further right
        s = sampler(mosaic)
        img = torch.rand(1, WL.numel(), 40, 56, dtype=torch.float64) * 1e16
        moved = s(img[..., 3:53], eye_positions_deg=torch.tensor([[3 * PIX, 0.0]], dtype=torch.float64))
        torch.testing.assert_close(moved, s(img[..., 6:56]), rtol=1e-10, atol=0)
        up = s(img[..., 3:43, 3:53], eye_positions_deg=torch.tensor([[0.0, -2 * PIX]], dtype=torch.float64))
        # y points up: an eye 2 pixels lower reads rows 2 further down
        big = torch.rand(1, WL.numel(), 46, 56, dtype=torch.float64) * 1e16
        up = s(big[..., 3:43, 3:53], eye_positions_deg=torch.tensor([[0.0, -2 * PIX]], dtype=torch.float64))
        torch.testing.assert_close(up, s(big[..., 5:45, 3:53]), rtol=1e-10, atol=0)

    def test_video(self, mosaic):
        s = sampler(mosaic)
        vid = torch.rand(2, 3, WL.numel(), 40, 50, dtype=torch.float64) * 1e16
        out = s(vid)
        assert out.shape == (2, 3, mosaic.n_cones)
        torch.testing.assert_close(out[1, 2], s(vid[1, 2][None])[0])
        path = torch.zeros(2, 3, 2, dtype=torch.float64)
        torch.testing.assert_close(s(vid, eye_positions_deg=path), out, rtol=1e-10, atol=0)

    def test_batched_equals_per_sample(self, mosaic):
        s = sampler(mosaic)
        img = torch.rand(3, WL.numel(), 40, 50, dtype=torch.float64) * 1e16
        out = s(img)
        for i in range(3):
            torch.testing.assert_close(out[i : i + 1], s(img[i : i + 1]), rtol=1e-13, atol=0)

    def test_float32(self, mosaic):
        s = sampler(mosaic)
        img = torch.rand(2, WL.numel(), 40, 50, dtype=torch.float64) * 1e16
        a, b = s(img), s(img.float())
        assert b.dtype == torch.float32
        torch.testing.assert_close(b.double(), a, rtol=1e-5, atol=0)


class TestNoise:
    def test_poisson_mean_equals_variance(self, mosaic):
        # many cones of (nearly) one mean: over 400 draws the count mean and variance agree
        s = sampler(mosaic, noise="poisson")
        img = torch.full((400, WL.numel(), 40, 50), 1e13, dtype=torch.float64)
        g = torch.Generator().manual_seed(0)
        counts = s(img, generator=g)
        assert torch.equal(counts, counts.round()) and bool((counts >= 0).all())
        mean = s.mean_excitations(img[:1])[0]
        m, v = counts.mean(0), counts.var(0)
        # per-cone sample mean within 5 s.e.; variance/mean ratio ~1 (pooled over cones: 2%)
        assert bool(((m - mean).abs() < 5 * torch.sqrt(mean / 400)).all())
        assert abs(float((v / mean).mean()) - 1) < 0.02
        assert 5 < float(mean.mean()) < 500

    def test_seeded(self, mosaic):
        s = sampler(mosaic, noise="poisson")
        img = torch.full((2, WL.numel(), 40, 50), 1e13, dtype=torch.float64)
        a = s(img, generator=torch.Generator().manual_seed(1))
        b = s(img, generator=torch.Generator().manual_seed(1))
        assert torch.equal(a, b)

    def test_gradients(self, mosaic):
        img = (torch.rand(1, WL.numel(), 40, 50, dtype=torch.float64) * 1e13).requires_grad_(True)
        for noise in ("poisson", "gaussian"):
            s = sampler(mosaic, noise=noise)
            img.grad = None
            s(img, generator=torch.Generator().manual_seed(0)).sum().backward()
            assert torch.isfinite(img.grad).all() and float(img.grad.abs().sum()) > 0

    def test_darkness(self, mosaic):
        s = sampler(mosaic, noise="poisson")
        out = s(torch.zeros(1, WL.numel(), 40, 50, dtype=torch.float64), generator=torch.Generator().manual_seed(0))
        assert float(out.abs().max()) == 0


class TestGradcheck:
    def test_gradcheck(self):
        m = rt.ConeMosaic.generate(size_deg=0.08, center_deg=(3.0, 0.0), seed=0)
        s = rt.ConeMosaicSampling(
            m, wavelengths_nm=torch.tensor([500.0, 600.0]), pixel_size_deg=0.02, image_size=(7, 7)
        )
        x = torch.rand(1, 2, 7, 7, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda e: s(e) * 1e-3, (x,))


class TestBad:
    def test_outside_image(self, mosaic):
        with pytest.raises(ValueError, match="fall outside the 20x20 image"):
            sampler(mosaic, image_size=(20, 20))
        s = sampler(mosaic)
        with pytest.raises(ValueError, match="fall outside"):
            s(torch.ones(1, WL.numel(), 40, 50), eye_positions_deg=torch.tensor([[0.5, 0.0]]))

    def test_inputs(self, mosaic):
        s = sampler(mosaic)
        with pytest.raises(ValueError, match="wavelength bands"):
            s(torch.ones(1, 3, 40, 50))
        with pytest.raises(ValueError, match=">= 0"):
            s(-torch.ones(1, WL.numel(), 40, 50))
        with pytest.raises(ValueError, match="finite"):
            s(torch.full((1, WL.numel(), 40, 50), float("nan")))
        with pytest.raises(ValueError, match="eye_positions_deg must have shape"):
            s(torch.ones(2, WL.numel(), 40, 50), eye_positions_deg=torch.zeros(3, 2))
        with pytest.raises(ValueError, match="noise must be one of"):
            sampler(mosaic, noise="shot")
        with pytest.raises(TypeError, match="ConeMosaic"):
            rt.ConeMosaicSampling("mosaic", wavelengths_nm=WL, pixel_size_deg=PIX)


class TestDerivedState:
    """Quantal-efficiency factors, aperture points and CSR matrices follow the sampler's buffers (issue #13)."""

    @staticmethod
    def _shifted(mosaic, dx_deg):
        import dataclasses

        return dataclasses.replace(
            mosaic, positions_deg=mosaic.positions_deg + torch.tensor([dx_deg, 0.0], dtype=torch.float64)
        )

    def test_load_state_dict_from_a_differently_placed_twin(self, mosaic):
        a = sampler(mosaic)
        b = sampler(self._shifted(mosaic, 0.03), image_center_deg=mosaic.center_deg)
        x = torch.rand(1, WL.numel(), 40, 50, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        before = a(x)
        a.load_state_dict(b.state_dict())
        torch.testing.assert_close(a(x), b(x), rtol=1e-12, atol=0)
        assert float((a(x) - before).abs().max()) > 1e-3 * float(before.abs().max())

    def test_in_place_edits_take_effect(self, mosaic):
        a = sampler(mosaic)
        b = sampler(self._shifted(mosaic, 0.03), image_center_deg=mosaic.center_deg)
        x = torch.rand(1, WL.numel(), 40, 50, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        a(x)
        with torch.no_grad():
            a.positions_deg[:, 0] += 0.03
        torch.testing.assert_close(a(x), b(x), rtol=1e-12, atol=0)
        with torch.no_grad():
            a.aperture_diameter_um.mul_(1.2)  # larger apertures: areas and points follow
        ref = rt.ConeMosaicSampling(
            self._scaled(self._shifted(mosaic, 0.03), 1.2),
            wavelengths_nm=WL,
            pixel_size_deg=PIX,
            image_center_deg=mosaic.center_deg,
        )
        torch.testing.assert_close(a(x), ref(x), rtol=1e-12, atol=0)

    @staticmethod
    def _scaled(mosaic, f):
        import dataclasses

        return dataclasses.replace(mosaic, aperture_diameter_um=mosaic.aperture_diameter_um * f)

    def test_legacy_state_dict_loads(self, mosaic):
        # retinatorch 0.1 saved the derived tables too; such files still load
        a = sampler(mosaic)
        sd = a.state_dict()
        sd.update(
            {
                "delta_nm": a.delta_nm,
                "aperture_area_m2": a.aperture_area_m2,
                "qe_coefficients": a.qe_coefficients,
                "qe_basis": a.qe_basis,
            }
        )
        a.load_state_dict(sd)

    def test_deepcopy_and_pickle(self, mosaic):
        import copy
        import pickle

        a = sampler(mosaic)
        x = torch.rand(1, WL.numel(), 40, 50, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
        ref = a(x)
        for other in (copy.deepcopy(a), pickle.loads(pickle.dumps(a))):
            torch.testing.assert_close(other(x), ref, rtol=1e-12, atol=0)

    def test_device(self, mosaic, device):
        a = sampler(mosaic)
        x = torch.rand(2, WL.numel(), 40, 50, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
        ref = a(x)
        moved = sampler(mosaic).to(device)
        torch.testing.assert_close(moved(x.to(device)).cpu(), ref, rtol=1e-10, atol=0)
        eye = torch.zeros(2, 2, dtype=torch.float64, device=device)
        torch.testing.assert_close(moved(x.to(device), eye_positions_deg=eye).cpu(), ref, rtol=1e-10, atol=0)

    def test_defaults_dataclass(self, mosaic):
        params = rt.mosaic.ConeMosaicSamplingDefaults(integration_time_s=0.01, noise="poisson")
        s = rt.ConeMosaicSampling(mosaic, params, wavelengths_nm=WL, pixel_size_deg=PIX)
        assert s.integration_time_s == 0.01 and s.noise == "poisson"
        assert (
            rt.ConeMosaicSampling(mosaic, params, wavelengths_nm=WL, pixel_size_deg=PIX, noise="none").noise == "none"
        )


class TestPoissonBeyondInt64:
    def test_huge_means_stay_finite_and_poisson_like(self, mosaic):
        # torch.poisson returned -9.22e18 for means above ~9.2e18 (issue #14); beyond 1e12 the counts are N(μ, μ)
        # rounded: mean and variance within sampling error (4000 draws: ~5% on the variance)
        s = sampler(mosaic, noise="poisson")
        g = torch.Generator().manual_seed(0)
        mean = torch.full((4000,), 1e20, dtype=torch.float64)
        counts = s.add_noise(mean, g)
        assert torch.isfinite(counts).all() and bool((counts >= 0).all())
        assert abs(float(counts.mean()) / 1e20 - 1) < 1e-9
        assert abs(float(counts.var()) / 1e20 - 1) < 0.1
        mixed = torch.tensor([3.0, 1e20], dtype=torch.float64)
        out = s.add_noise(mixed, torch.Generator().manual_seed(1))
        assert float(out[0]) == round(float(out[0])) and abs(float(out[1]) / 1e20 - 1) < 1e-8

    def test_ordinary_means_unchanged(self, mosaic):
        s = sampler(mosaic, noise="poisson")
        mean = torch.rand(100, dtype=torch.float64) * 1e3
        expected = torch.poisson(mean, generator=torch.Generator().manual_seed(2))
        assert torch.equal(s.add_noise(mean, torch.Generator().manual_seed(2)), expected)


class TestWindowSamplingTables:
    """``window_sampling_tables``: a subset of the cones read from the crop of their pixels' bounding box
    (the zoned front end's windows, issue #16 §3). Reference: the full tables on the whole image."""

    def test_crop_equals_the_whole_image(self, mosaic):
        s = sampler(mosaic, qe_rank_tolerance=1e-3)
        full = s.static_sampling_tables(40, 50)
        reduced = torch.rand(2, 3, full.rank, 40, 50, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        ref = s.excitations_from_reduced(reduced, tables=full)
        # the cones left of x = 1.0 deg: a box narrower than the image
        cones = torch.nonzero(s.positions_deg[:, 0] < 1.0).flatten()
        win, (r0, r1, c0, c1) = rt.mosaic.sampling.window_sampling_tables(full, cones)
        assert win.image_size == (r1 - r0, c1 - c0) and win.n_cones == cones.numel()
        assert 0 <= c0 < c1 < 50 and r1 - r0 <= 40  # the right part of the image is not read
        crop = reduced[..., r0:r1, c0:c1].contiguous()
        # the same sums over the same pixels in another layout: round-off only
        torch.testing.assert_close(s.excitations_from_reduced(crop, tables=win), ref[:, cones], rtol=1e-13, atol=0)

    def test_empty_and_bad_input(self, mosaic):
        s = sampler(mosaic)
        full = s.static_sampling_tables(40, 50)
        with pytest.raises(ValueError, match="cones"):
            rt.mosaic.sampling.window_sampling_tables(full, torch.tensor([], dtype=torch.long))
        with pytest.raises(ValueError, match="cones"):
            rt.mosaic.sampling.window_sampling_tables(full, torch.tensor([s.n_cones]))
        with pytest.raises(TypeError, match="cones"):
            rt.mosaic.sampling.window_sampling_tables(full, torch.tensor([0.5]))
        with pytest.raises(ValueError, match="distinct"):  # a repeat would silently lose a row
            rt.mosaic.sampling.window_sampling_tables(full, torch.tensor([3, 3, 7]))


class TestStaticSamplingFastPath:
    """The static sampling combines each type's samples with its cached ``type_weights`` before putting the cones
    in order (issue #18); the reference is the generic path through explicit per-image coefficients, which
    gathers ``(B, N, R)`` samples first. Same sums in another order: agreement to round-off (1e-12)."""

    @pytest.mark.parametrize("batch", [1, 5])  # 1·R and 5·R planes: both ways of copying the pixel-major operand
    def test_equals_the_generic_path(self, mosaic, batch):
        s = sampler(mosaic, qe_rank_tolerance=1e-12)
        t = s.static_sampling_tables(40, 50)
        assert t.type_weights is not None and t.type_order is not None
        red = torch.rand(batch, 3, s.qe_rank, 40, 50, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
        fast = s.excitations_from_reduced(red, tables=t)
        generic = s.excitations_from_reduced(red, tables=t, coefficients=s.qe_coefficients[None].expand(batch, -1, -1))
        torch.testing.assert_close(fast, generic, rtol=1e-12, atol=0)
        plain = rt.mosaic.sampling.StaticSamplingTables(*t[:7])  # no cached weights or order: formed per call
        assert plain.type_weights is None and plain.type_order is None
        torch.testing.assert_close(s.excitations_from_reduced(red, tables=plain), fast, rtol=1e-12, atol=0)

    def test_cached_weights_follow_the_integration_time_and_apertures(self, mosaic):
        s = sampler(mosaic)
        x = torch.rand(2, WL.numel(), 40, 50, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
        before = s(x)
        s.integration_time_s = 2 * s.integration_time_s
        torch.testing.assert_close(s(x), 2 * before, rtol=1e-12, atol=0)
        with torch.no_grad():
            s.aperture_diameter_um.mul_(1.1)
        ref = rt.ConeMosaicSampling(
            TestDerivedState._scaled(mosaic, 1.1),
            wavelengths_nm=WL,
            pixel_size_deg=PIX,
            image_size=(40, 50),
            integration_time_s=s.integration_time_s,
        )
        torch.testing.assert_close(s(x), ref(x), rtol=1e-12, atol=0)

    def test_gradients_reach_the_images(self, mosaic):
        s = sampler(mosaic)
        red = torch.rand(2, 3, s.qe_rank, 40, 50, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda r: s.excitations_from_reduced(r)[:, :40], (red,), fast_mode=True)
