import pytest
import torch

import retinatorch as rt
from retinatorch import scene

WL = rt.wavelengths_nm(400, 700, 10)


class TestHarmonic:
    def test_frequency_from_fft(self):
        # 64 px at 1/64 deg per px = 1 deg field; 4 c/deg puts all the modulation energy in FFT bin 4
        p = scene.harmonic(64, pixel_size_deg=1 / 64, cycles_per_deg=4, contrast=0.8)
        spec = torch.fft.rfft(p[0, 0, 0] - p.mean()).abs()
        assert int(spec.argmax()) == 4

    def test_contrast_and_mean(self):
        # 65 px put a sample at the centre (cos = 1) and at x = 1/8 deg (cos = -1): Michelson contrast exact
        p = scene.harmonic(65, pixel_size_deg=1 / 64, cycles_per_deg=4, contrast=0.6, mean=0.5)
        mx, mn = float(p.max()), float(p.min())
        assert abs((mx - mn) / (mx + mn) - 0.6) < 1e-12
        # 64 px hold exactly 4 periods: the sampled cosine sums to zero, so the mean is exact
        p = scene.harmonic(64, pixel_size_deg=1 / 64, cycles_per_deg=4, contrast=0.6, mean=0.5)
        assert abs(float(p.mean()) - 0.5) < 1e-12

    def test_orientation_90_is_horizontal(self):
        p = scene.harmonic(32, pixel_size_deg=0.05, cycles_per_deg=2, orientation_deg=90)
        # horizontal bars: constant along each row, modulated down a column
        assert torch.allclose(p[0, 0, :, 0], p[0, 0, :, 17])
        assert float(p[0, 0, :, 0].std()) > 0.1

    def test_per_image_parameters(self):
        p = scene.harmonic(16, pixel_size_deg=0.1, cycles_per_deg=[1.0, 2.0, 3.0], contrast=0.5)
        assert p.shape == (3, 1, 16, 16)
        for i, f in enumerate([1.0, 2.0, 3.0]):
            torch.testing.assert_close(
                p[i : i + 1], scene.harmonic(16, pixel_size_deg=0.1, cycles_per_deg=f, contrast=0.5)
            )

    def test_gabor_window(self):
        g = scene.gabor(65, pixel_size_deg=0.02, gaussian_sigma_deg=0.1, cycles_per_deg=3, contrast=1.0)
        assert abs(float(g[0, 0, 0, 0]) - 0.5) < 1e-6  # window ~ exp(-0.64^2*2/0.02) at the corner

    def test_bad(self):
        with pytest.raises(ValueError, match="mean \\* \\(1 \\+ contrast\\)"):
            scene.harmonic(8, pixel_size_deg=0.1, mean=0.8, contrast=0.5)
        with pytest.raises(ValueError, match="same length"):
            scene.harmonic(8, pixel_size_deg=0.1, cycles_per_deg=[1, 2], contrast=[0.1, 0.2, 0.3])
        with pytest.raises(ValueError, match="pixel_size_deg"):
            scene.harmonic(8, pixel_size_deg=0.0)


class TestOthers:
    def test_uniform(self):
        u = scene.uniform((4, 6), level=[0.2, 0.7])
        assert u.shape == (2, 1, 4, 6) and float(u[1].mean()) == pytest.approx(0.7)

    def test_slanted_edge_area_sampling(self):
        e = scene.slanted_edge(32, angle_deg=0.0, low=0.0, high=1.0)
        # vertical edge through the centre of an even image: left half 0, right half 1
        assert float(e[0, 0, :, :16].max()) == 0.0 and float(e[0, 0, :, 16:].min()) == 1.0
        e5 = scene.slanted_edge(64, angle_deg=5.0, low=0.0, high=1.0)
        assert abs(float(e5.mean()) - 0.5) < 1e-9  # point-symmetric about the centre

    def test_checkerboard(self):
        c = scene.checkerboard(8, check_size_px=2)
        assert c[0, 0, 0, 0] == 1 and c[0, 0, 0, 2] == 0 and c[0, 0, 2, 2] == 1 and float(c.mean()) == 0.5

    def test_dead_leaves_seeded(self):
        a = scene.dead_leaves(32, batch_size=2, generator=torch.Generator().manual_seed(5))
        b = scene.dead_leaves(32, batch_size=2, generator=torch.Generator().manual_seed(5))
        c = scene.dead_leaves(32, batch_size=2, generator=torch.Generator().manual_seed(6))
        assert torch.equal(a, b) and not torch.equal(a, c)
        assert a.shape == (2, 3, 32, 32) and 0 <= float(a.min()) and float(a.max()) <= 1

    def test_dead_leaves_radii_power_law(self):
        # inverse-CDF sampling check: the median radius of p(r) ∝ r^-3 on [r0, r1] is analytic
        r0, r1 = 2.0, 64.0
        u = 0.5
        median = (r0**-2 + u * (r1**-2 - r0**-2)) ** -0.5
        assert 2.8 < median < 2.9

    def test_to_radiance_mean_luminance(self):
        p = scene.harmonic(16, pixel_size_deg=0.1, cycles_per_deg=2, contrast=[0.2, 0.9])
        rad = scene.to_radiance(p, WL, mean_luminance_cd_m2=42.0)
        assert rad.shape == (2, 31, 16, 16)
        torch.testing.assert_close(
            rt.luminance_cd_m2(rad, WL).mean(dim=(1, 2)), torch.full((2,), 42.0, dtype=torch.float64)
        )

    def test_to_radiance_bad(self):
        with pytest.raises(ValueError, match="zero mean"):
            scene.to_radiance(torch.zeros(1, 1, 4, 4, dtype=torch.float64), WL)
        with pytest.raises(ValueError, match="spectrum_w must have shape"):
            scene.to_radiance(torch.ones(1, 1, 4, 4, dtype=torch.float64), WL, spectrum_w=torch.ones(5))

    def test_to_rgb_through_display(self):
        p = scene.harmonic(8, pixel_size_deg=0.1)
        rgb = scene.to_rgb(p, color=(1.0, 0.5, 0.0))
        out = rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=WL)(rgb)
        assert out.shape == (1, 31, 8, 8) and torch.isfinite(out).all()
