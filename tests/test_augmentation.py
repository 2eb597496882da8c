import pytest
import torch

import retinatorch as rt
from retinatorch.augmentation import RandomDisplay, RandomEye, RandomFixation, RandomLuminance

WL = rt.wavelengths_nm(400, 700, 30)


@pytest.fixture(scope="module")
def eye():
    return RandomEye(wavelengths_nm=WL, pixel_size_deg=2 / 60)


def rad(b=3, size=24):
    return torch.rand(b, WL.numel(), size, size, dtype=torch.float64, generator=torch.Generator().manual_seed(9)) * 1e15


class TestRandomEye:
    def test_seeded_and_replayable(self, eye):
        x = rad()
        a, pa = eye(x, generator=torch.Generator().manual_seed(1), return_params=True)
        b = eye(x, generator=torch.Generator().manual_seed(1))
        c = eye(x, params=pa)
        assert torch.equal(a, b) and torch.equal(a, c)
        assert pa["zernike_um"].shape == (3, 15) and pa["defocus_diopters"].shape == (3,) and pa["batch_prob"].shape == (3,)
        d = eye(x, generator=torch.Generator().manual_seed(2))
        assert not torch.equal(a, d)

    def test_p0_is_the_standard_human(self, eye):
        # p = 0: every sample gets the Thibos mean eye without extra defocus, i.e. WavefrontOptics's
        # standard human on the same sampling plan
        x = rad(2)
        off = RandomEye(wavelengths_nm=WL, pixel_size_deg=2 / 60, p=0.0)
        ref = rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=2 / 60, psf_size_px=off.optics.psf_size_px)
        torch.testing.assert_close(off(x, generator=torch.Generator().manual_seed(0)), ref(x), rtol=1e-9, atol=0)

    def test_same_on_batch(self):
        e = RandomEye(wavelengths_nm=WL, pixel_size_deg=2 / 60, same_on_batch=True)
        p = e.generate_parameters(4, torch.Generator().manual_seed(3))
        assert torch.equal(p["zernike_um"], p["zernike_um"][:1].expand(4, -1))
        out = e(rad(1).expand(4, -1, -1, -1).contiguous(), params=p)
        torch.testing.assert_close(out, out[:1].expand_as(out))

    def test_energy_and_gradients(self, eye):
        x = torch.full((2, WL.numel(), 24, 24), 1e15, dtype=torch.float64, requires_grad=True)
        y = eye(x, generator=torch.Generator().manual_seed(4))
        # a uniform field stays uniform whatever the eye (PSFs sum to 1)
        expected = eye.optics.irradiance_factor() * rt.lens_transmittance(WL) * 1e15
        torch.testing.assert_close(y[0, :, 5, 5], expected, rtol=1e-9, atol=0)
        y.sum().backward()
        assert torch.isfinite(x.grad).all()

    def test_pupil_range_matches_a_layer_built_for_each_pupil(self):
        # Independent reference: wavefront_psf prepares its own pupil grid for each calculation pupil
        # (same fine spacing and sample count as the augmentation's shared grid), so the stopped-down PSF
        # must equal it to round-off; the uniform-field irradiance scales with pi / (1 + 4 N^2), N = f/p.
        aug = RandomEye(wavelengths_nm=WL, pixel_size_deg=2 / 60, pupil_diameter_mm=4.5, pupil_range_mm=(2.0, 4.0))
        params = aug.generate_parameters(3, torch.Generator().manual_seed(5))
        pupils = params["pupil_diameter_mm"]
        assert pupils.shape == (3,) and bool(((pupils >= 2.0) & (pupils <= 4.0)).all())
        o = aug.optics
        assert o.pupil_diameter_mm == 4.0 and o.measured_pupil_diameter_mm == 4.5
        psf = o.psf_for(params["zernike_um"], defocus_diopters=params["defocus_diopters"], pupil_diameter_mm=pupils)
        for b in range(3):
            fine = rt.wavefront_psf(params["zernike_um"][b], wavelengths_nm=WL, measured_pupil_diameter_mm=4.5,
                                    pupil_diameter_mm=float(pupils[b]), num_samples=o.num_fine_samples,
                                    sample_spacing_arcmin=o.fine_spacing_arcmin,
                                    defocus_diopters=float(params["defocus_diopters"][b]))
            k, s = o.psf_size_px, o.oversampling
            ref = fine.reshape(WL.numel(), k, s, k, s).sum(dim=(-3, -1))
            torch.testing.assert_close(psf[b], ref, rtol=1e-9, atol=1e-15)
        x = torch.full((3, WL.numel(), 24, 24), 1e15, dtype=torch.float64)
        y = aug(x, params=params)
        f = 17.1883 / pupils
        expected = (torch.pi / (1 + 4 * f ** 2))[:, None] * rt.lens_transmittance(WL)[None] * 1e15
        torch.testing.assert_close(y[:, :, 5, 5], expected, rtol=1e-9, atol=0)
        # the smallest pupil's diffraction sets the support: wider than a layer built at the largest pupil
        fixed = RandomEye(wavelengths_nm=WL, pixel_size_deg=2 / 60, pupil_diameter_mm=4.5, pupil_range_mm=(4.0, 4.0))
        assert o.psf_size_px > fixed.optics.psf_size_px

    def test_pupil_range_bad_arguments(self):
        with pytest.raises(ValueError, match="pupil_range_mm"):
            RandomEye(wavelengths_nm=WL, pixel_size_deg=2 / 60, pupil_diameter_mm=3.0, pupil_range_mm=(2.0, 4.0))
        with pytest.raises(ValueError, match="pupil_range_mm"):
            RandomEye(wavelengths_nm=WL, pixel_size_deg=2 / 60, pupil_range_mm=(0.0, 2.0))
        with pytest.raises(ValueError, match="pupil_diameter_mm must be <="):
            rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=2 / 60).psf_for(
                torch.zeros(1, 15, dtype=torch.float64), pupil_diameter_mm=3.5)


class TestRandomDisplay:
    def test_p0_and_choices(self):
        rgb = torch.rand(4, 3, 8, 8, dtype=torch.float64)
        off = RandomDisplay(wavelengths_nm=WL, p=0.0)
        torch.testing.assert_close(off(rgb), rt.DisplayToSpectral("natural", wavelengths_nm=WL)(rgb))
        aug = RandomDisplay(wavelengths_nm=WL, displays=["LCD-Apple", "OLED-Sony"])
        out, p = aug(rgb, generator=torch.Generator().manual_seed(0), return_params=True)
        for i in range(4):
            name = aug.displays[int(p["display_index"][i])]
            torch.testing.assert_close(out[i:i + 1], rt.DisplayToSpectral(name, wavelengths_nm=WL)(rgb[i:i + 1]))
        assert "LCD-Samsung-RGBW" not in RandomDisplay(wavelengths_nm=WL).displays
        with pytest.raises(ValueError, match="primaries"):
            RandomDisplay(wavelengths_nm=WL, displays=["LCD-Samsung-RGBW"])


class TestRandomLuminance:
    def test_range_and_identity(self):
        x = rad(6)
        aug = RandomLuminance(wavelengths_nm=WL, log10_range_cd_m2=(0.0, 2.0))
        out, p = aug(x, generator=torch.Generator().manual_seed(1), return_params=True)
        y = rt.luminance_cd_m2(out, WL).mean(dim=(-2, -1))
        torch.testing.assert_close(y, p["mean_luminance_cd_m2"])
        assert bool(((y >= 1.0) & (y <= 100.0)).all())
        assert torch.equal(RandomLuminance(wavelengths_nm=WL, p=0.0)(x), x)
        with pytest.raises(ValueError, match="p must lie"):
            RandomLuminance(wavelengths_nm=WL, p=1.5)


class TestRandomFixation:
    def test_offsets_and_identity(self):
        m = rt.ConeMosaic.generate(size_deg=0.3, center_deg=(1.0, 0.0), seed=0)
        s = rt.ConeMosaicSampling(m, wavelengths_nm=WL, pixel_size_deg=1 / 60, image_size=(40, 40))
        x = rad(3, 40)
        off = RandomFixation(s, max_offset_deg=0.05, p=0.0)
        torch.testing.assert_close(off(x, generator=torch.Generator().manual_seed(0)), s(x), rtol=1e-10, atol=0)
        aug = RandomFixation(s, max_offset_deg=0.05)
        out, p = aug(x, generator=torch.Generator().manual_seed(0), return_params=True)
        assert out.shape == (3, m.n_cones) and bool((p["offset_deg"].norm(dim=1) <= 0.05).all())
        torch.testing.assert_close(out, s(x, eye_positions_deg=p["offset_deg"]))

    def test_video_paths(self):
        m = rt.ConeMosaic.generate(size_deg=0.3, center_deg=(1.0, 0.0), seed=0)
        s = rt.ConeMosaicSampling(m, wavelengths_nm=WL, pixel_size_deg=1 / 60, image_size=(40, 40))
        aug = RandomFixation(s, max_offset_deg=0.02, eye_movements=rt.FixationalEyeMovements(), sample_time_s=0.005)
        vid = torch.rand(2, 4, WL.numel(), 40, 40, dtype=torch.float64) * 1e15
        out, p = aug(vid, generator=torch.Generator().manual_seed(5), return_params=True)
        assert out.shape == (2, 4, m.n_cones) and p["path_deg"].shape == (2, 4, 2)
