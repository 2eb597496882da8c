"""RandomObserver: per-sample lens, macular and photopigment densities and λmax shifts (Asano et al. 2016)."""

import pytest
import torch

import retinatorch as rt
from retinatorch.augmentation import FrontEndAugmentation, RandomObserver, RandomObserverDefaults

WL = rt.wavelengths_nm(400, 700, 50)
PIX = 1.0 / 60


@pytest.fixture(scope="module")
def sampler():
    m = rt.ConeMosaic.generate(size_deg=0.2, center_deg=(1.0, 0.0), seed=1)
    return rt.ConeMosaicSampling(m, wavelengths_nm=WL, pixel_size_deg=PIX, image_size=(16, 16))


def _irradiance(b, seed=0):
    return torch.rand(b, WL.numel(), 16, 16, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * 1e16


class TestRandomObserver:
    def test_replay_and_seed(self, sampler):
        aug = RandomObserver(sampler)
        x = _irradiance(3)
        y, p = aug(x, generator=torch.Generator().manual_seed(5), return_params=True)
        assert torch.equal(aug(x, params=p), y)
        assert torch.equal(aug(x, generator=torch.Generator().manual_seed(5)), y)
        assert set(p) == set(RandomObserver.PARAMETERS) | {"batch_prob"}
        assert p["photopigment_density_scale"].shape == (3, 3) and p["lens_density_scale"].dtype == torch.float64

    def test_p0_is_the_identity(self, sampler):
        aug = RandomObserver(sampler, p=0.0)
        x = _irradiance(2)
        y, p = aug(x, generator=torch.Generator().manual_seed(0), return_params=True)
        # the sampler's own factors: the same sums, in another order (the plain static sampling combines each
        # type's samples with its coefficients x scale before the reorder, the per-observer path after), so
        # equal to float64 round-off
        torch.testing.assert_close(y, sampler(x), rtol=1e-13, atol=0)
        assert bool((p["lens_density_scale"] == 1).all()) and bool((p["lambda_max_shift_nm"] == 0).all())

    def test_batch_equals_per_sample(self, sampler):
        # each observer keeps its own rank, so a batch gives each sample what it gives alone (to round-off); a mixed
        # batch (batch_prob False for some) too
        aug = RandomObserver(sampler, p=0.6)
        x = _irradiance(4, seed=1)
        y, p = aug(x, generator=torch.Generator().manual_seed(2), return_params=True)
        assert 0 < int(p["batch_prob"].sum()) < 4
        for i in range(4):
            one = {k: v[i : i + 1] for k, v in p.items()}
            torch.testing.assert_close(aug(x[i : i + 1], params=one)[0], y[i], rtol=1e-10, atol=0)

    def test_equals_the_explicit_observer(self, sampler):
        # a drawn observer = a sampler built with its pigments, fed the irradiance through its lens (T^s = T·T^(s-1))
        aug = RandomObserver(sampler)
        x = _irradiance(2, seed=3)
        y, p = aug(x, generator=torch.Generator().manual_seed(4), return_params=True)
        lens = rt.lens_transmittance(WL)
        for i in range(2):
            s_i = rt.ConeMosaicSampling(
                sampler.mosaic,
                wavelengths_nm=WL,
                pixel_size_deg=PIX,
                image_size=(16, 16),
                peak_optical_density=torch.tensor([0.5, 0.5, 0.4], dtype=torch.float64)
                * p["photopigment_density_scale"][i],
                macular_peak_density=0.35 * p["macular_density_scale"][i],
                lambda_max_shift_nm=p["lambda_max_shift_nm"][i],
            )
            ref = s_i(x[i : i + 1] * (lens ** (p["lens_density_scale"][i] - 1))[None, :, None, None])[0]
            torch.testing.assert_close(y[i], ref, rtol=5e-6, atol=0)  # two bases at the 1e-6 rank tolerance

    def test_asano_spread(self, sampler):
        # the drawn scales have Asano, Fairchild & Blondé's (2016, Table 5 step 2) standard deviations (4000 draws:
        # the sample SD is within 4 % of the true one with probability > 0.99)
        aug = RandomObserver(sampler)
        p = aug.generate_parameters(4000, torch.Generator().manual_seed(0))
        sd = torch.cat(
            [
                p["lens_density_scale"][:, None],
                p["macular_density_scale"][:, None],
                p["photopigment_density_scale"],
                p["lambda_max_shift_nm"],
            ],
            1,
        ).std(0)
        expected = torch.tensor([0.187, 0.365, 0.09, 0.09, 0.074, 2.0, 1.5, 1.3], dtype=torch.float64)
        torch.testing.assert_close(sd, expected, rtol=0.04, atol=0)
        assert bool((p["macular_density_scale"] >= 0).all())  # clipped at -100 %, as Asano's draws

    def test_video_and_float32(self, sampler):
        aug = RandomObserver(sampler)
        x = _irradiance(2, seed=6)
        video = x[:, None].expand(2, 3, -1, -1, -1)
        y, p = aug(x, generator=torch.Generator().manual_seed(7), return_params=True)
        yv = aug(video, params=p)
        assert yv.shape == (2, 3, sampler.n_cones)
        torch.testing.assert_close(yv, y[:, None].expand(2, 3, -1), rtol=1e-12, atol=0)
        torch.testing.assert_close(aug(x.float(), params=p).double(), y, rtol=2e-5, atol=0)

    def test_bad_input(self, sampler):
        with pytest.raises(TypeError, match="sampler"):
            RandomObserver("not a sampler")
        with pytest.raises(ValueError, match="lens_density_sd"):
            RandomObserver(sampler, lens_density_sd=-0.1)
        with pytest.raises(ValueError, match="photopigment_density_sd"):
            RandomObserver(sampler, photopigment_density_sd=(0.1, 0.1))
        with pytest.raises(ValueError, match=r"p must lie"):
            RandomObserver(sampler, p=1.5)
        aug = RandomObserver(sampler)
        x = _irradiance(2)
        p = aug.generate_parameters(2, torch.Generator().manual_seed(0))
        with pytest.raises(ValueError, match="macular_density_scale"):
            aug(x, params={**p, "macular_density_scale": torch.tensor([1.0, -0.2], dtype=torch.float64)})
        with pytest.raises(ValueError, match="lambda_max_shift_nm"):
            aug(x, params={**p, "lambda_max_shift_nm": torch.zeros(2, 2, dtype=torch.float64)})
        with pytest.raises(ValueError, match="lens_density_scale"):
            aug(x[:1], params=p)
        with pytest.raises(ValueError, match="photopigment_density_scale"):
            aug(x, params={k: v for k, v in p.items() if k != "photopigment_density_scale"})


class TestInTheFrontEnd:
    KW = dict(
        image_size=(16, 16),
        field_of_view_deg=0.25,
        mosaic_center_deg=(1.0, 0.0),
        wavelengths_nm=WL,
        tolerance=2e-2,
        qe_error_budget_sd=0.0,  # the eval path at the sampler's rank, as the augmented path (round-off comparisons)
    )

    @pytest.fixture(scope="class")
    def fe(self):
        aug = FrontEndAugmentation(
            display=None, luminance=None, eye=None, fixation=None, observer=RandomObserverDefaults()
        )
        return rt.FrontEnd.human(augment=aug, **self.KW).train()

    def test_equals_the_observer_front_end(self, fe):
        # a drawn observer on the low-rank path = FrontEnd.human(observer=...) for that observer, evaluated plainly
        rgb = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        y, p = fe(rgb, generator=torch.Generator().manual_seed(1), return_params=True)
        assert torch.equal(fe(rgb, params=p), y)
        po = p["observer"]
        s = fe.sampler
        for i in range(2):
            # the observer's front end: the same display and optics (its lens density set, the PSF does not depend on
            # it) and a sampler with the observer's pigments (FrontEnd.human(observer=...) builds the same stages)
            s_i = rt.ConeMosaicSampling(
                s.mosaic,
                wavelengths_nm=WL,
                pixel_size_deg=s.pixel_size_deg,
                image_center_deg=s.image_center_deg,
                image_size=(16, 16),
                allow_negative_irradiance=True,
                peak_optical_density=s.peak_optical_density * po["photopigment_density_scale"][i],
                macular_peak_density=s.macular_peak_density * po["macular_density_scale"][i],
                lambda_max_shift_nm=po["lambda_max_shift_nm"][i],
            )
            with torch.no_grad():
                fe.optics.lens_density.fill_(float(po["lens_density_scale"][i]))
            try:
                ref = rt.FrontEnd(fe.display, fe.optics, s_i)(rgb[i : i + 1])[0]
            finally:
                with torch.no_grad():
                    fe.optics.lens_density.fill_(1.0)
            torch.testing.assert_close(y[i], ref, rtol=5e-6, atol=0)  # two bases at the 1e-6 rank tolerance

    def test_p0_and_per_sample(self, fe):
        rgb = torch.rand(3, 3, 16, 16, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
        y, p = fe(rgb, generator=torch.Generator().manual_seed(3), return_params=True)
        for i in range(3):
            one = {"observer": {k: v[i : i + 1] for k, v in p["observer"].items()}}
            torch.testing.assert_close(fe(rgb[i : i + 1], params=one)[0], y[i], rtol=1e-10, atol=0)
        same = {"observer": {**p["observer"], "batch_prob": torch.zeros(3, dtype=torch.bool)}}
        for k in ("lens_density_scale", "macular_density_scale", "photopigment_density_scale"):
            same["observer"][k] = torch.ones_like(p["observer"][k])
        same["observer"]["lambda_max_shift_nm"] = torch.zeros_like(p["observer"]["lambda_max_shift_nm"])
        torch.testing.assert_close(fe(rgb, params=same), fe.eval()(rgb), rtol=1e-10, atol=0)
        fe.train()

    def test_with_every_augmentation_and_gradients(self):
        aug = FrontEndAugmentation(observer=RandomObserverDefaults(), eye=None, fixation=None)
        fe = rt.FrontEnd.human(augment=aug, **self.KW).train()
        rgb = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
        rgb.requires_grad_()
        y, p = fe(rgb, generator=torch.Generator().manual_seed(5), return_params=True)
        assert list(p) == ["display", "luminance", "observer"]
        assert torch.equal(fe(rgb, params=p), y)
        y.sum().backward()
        assert rgb.grad is not None and bool(torch.isfinite(rgb.grad).all())

    def test_wrong_sampler(self, fe):
        other = rt.FrontEnd.human(**self.KW)
        with pytest.raises(ValueError, match="observer"):
            rt.FrontEnd(other.display, other.optics, other.sampler, augment={"observer": RandomObserver(fe.sampler)})
