import csv
import math

import numpy as np
import pytest
import torch

import retinatorch as rt
from retinatorch.scene.display import gamma_lookup

WL = rt.wavelengths_nm(400, 700, 10)


def _read_csv(path):
    with open(path) as f:
        rows = list(csv.reader(f))
    return rows[0], np.array(rows[1:], dtype=np.float64)


class TestDisplayData:
    def test_available(self):
        names = rt.Display.available()
        assert len(names) == 17 and "natural" in names
        for n in ("LCD-Apple", "OLED-Sony", "CRT-Dell", "LCD-Samsung-RGBW"):
            assert n in names

    def test_rgbw_has_four_primaries(self):
        d = rt.Display.load("LCD-Samsung-RGBW")
        assert d.spd_w_sr_m2_nm.shape == (4, 101) and d.gamma.shape == (1024, 4)

    def test_fields(self):
        d = rt.Display.load("LCD-Apple")
        assert d.wavelengths_nm.dtype == torch.float64 and d.dpi == 96 and d.viewing_distance_m == 0.5
        assert d.ambient_w_sr_m2_nm.shape == (101,)
        # pixel size: atan((0.0254/96)/0.5) in degrees = 0.030319 deg
        assert abs(d.pixel_size_deg - math.degrees(math.atan(0.0254 / 96 / 0.5))) < 1e-15

    def test_unknown_display(self):
        with pytest.raises(ValueError, match="known displays.*LCD-Apple"):
            rt.Display.load("LCD-Banana")

    def test_user_display_validation(self):
        with pytest.raises(ValueError, match=r"spd_w_sr_m2_nm must have shape \(P, 3\)"):
            rt.Display(
                name="x", wavelengths_nm=[400, 500, 600], spd_w_sr_m2_nm=torch.ones(3, 4), gamma=torch.linspace(0, 1, 8)
            )
        with pytest.raises(ValueError, match="gamma must lie in"):
            rt.Display(
                name="x", wavelengths_nm=[400, 500, 600], spd_w_sr_m2_nm=torch.ones(3, 3), gamma=torch.linspace(0, 2, 8)
            )

    def test_matches_shared_export(self, shared_isetbio):
        # The converted tables carry the ISETBio numbers unchanged.
        for name in ("LCD-Apple", "OLED-Sony", "CRT-Sony-HorwitzLab", "LCD-Samsung-RGBW"):
            cols, spd = _read_csv(shared_isetbio / "displays" / f"{name}_spd.csv")
            _, gam = _read_csv(shared_isetbio / "displays" / f"{name}_gamma.csv")
            d = rt.Display.load(name)
            np.testing.assert_array_equal(d.wavelengths_nm.numpy(), spd[:, 0])
            np.testing.assert_array_equal(d.spd_w_sr_m2_nm.numpy(), spd[:, 1:-1].T)
            np.testing.assert_array_equal(d.gamma.numpy(), gam[:, 2:])


def isetbio_scene_from_file(rgb_hwc, spd_csv, gamma_csv, mean_luminance=None, vlambda_csv=None):
    """Independent numpy re-statement of ISETBio vcReadImage + sceneAdjustLuminance for a [0,1] image:
    DAC = round(v (N-1)); linear = gTable(DAC + 1); energy = linear * spd'; photons = energy * λ / (h c)."""
    _, spd = _read_csv(spd_csv)
    _, gam = _read_csv(gamma_csv)
    wave, prim = spd[:, 0], spd[:, 1:-1]
    g = gam[:, 2:]
    n = g.shape[0]
    dac = np.round(rgb_hwc * (n - 1)).astype(int)
    lin = np.stack([g[dac[..., k], k] for k in range(g.shape[1])], -1)
    energy = lin @ prim.T
    photons = energy * wave / (6.62607015e-34 * 299792458.0 * 1e9)
    if mean_luminance is not None:
        _, v = _read_csv(vlambda_csv)
        vl = np.interp(wave, v[:, 0], v[:, 1])
        lum = 683 * (energy * vl).sum(-1) * (wave[1] - wave[0])
        photons = photons * mean_luminance / lum.mean()
    return wave, photons


class TestDisplayToSpectral:
    @pytest.mark.parametrize("name", ["LCD-Apple", "OLED-Sony", "CRT-Dell"])
    def test_reproduces_isetbio_scene_from_file(self, name, shared_isetbio):
        # Against ISETBio's algorithm re-stated from its vcReadImage/sceneAdjustLuminance on the raw
        # export (float64, same DAC rounding): agreement to round-off (1e-12 relative).
        g = torch.Generator().manual_seed(1)
        rgb = torch.rand(1, 3, 6, 5, generator=g, dtype=torch.float64)
        wave, ref = isetbio_scene_from_file(
            rgb[0].permute(1, 2, 0).numpy(),
            shared_isetbio / "displays" / f"{name}_spd.csv",
            shared_isetbio / "displays" / f"{name}_gamma.csv",
            mean_luminance=50.0,
            vlambda_csv=shared_isetbio / "luminosity_Vlambda_energy.csv",
        )
        layer = rt.DisplayToSpectral(
            name, wavelengths_nm=torch.as_tensor(wave), dac_quantization=True, mean_luminance_cd_m2=50.0
        )
        out = layer(rgb)[0].permute(1, 2, 0).numpy()
        # ISETBio's V(λ) (luminosity.mat) and colour-science's CIE 1924 V(λ) differ by up to 6e-5
        # relative (547 nm), which moves the mean-luminance scale factor by ~2e-5: rtol 1e-4.
        np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-9 * ref.max())
        # without the luminance scaling the two agree to round-off
        _, ref0 = isetbio_scene_from_file(
            rgb[0].permute(1, 2, 0).numpy(),
            shared_isetbio / "displays" / f"{name}_spd.csv",
            shared_isetbio / "displays" / f"{name}_gamma.csv",
        )
        layer0 = rt.DisplayToSpectral(name, wavelengths_nm=torch.as_tensor(wave), dac_quantization=True)
        np.testing.assert_allclose(layer0(rgb)[0].permute(1, 2, 0).numpy(), ref0, rtol=1e-12, atol=1e-12 * ref0.max())

    def test_without_quantization_close_to_isetbio(self, shared_isetbio):
        # Interpolating the gamma table instead of rounding moves values by < one table step.
        rgb = torch.rand(1, 3, 4, 4, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
        wave, ref = isetbio_scene_from_file(
            rgb[0].permute(1, 2, 0).numpy(),
            shared_isetbio / "displays" / "LCD-Apple_spd.csv",
            shared_isetbio / "displays" / "LCD-Apple_gamma.csv",
        )
        out = rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=torch.as_tensor(wave))(rgb)
        np.testing.assert_allclose(out[0].permute(1, 2, 0).numpy(), ref, rtol=5e-3, atol=1e-3 * ref.max())

    def test_white_luminance_two_ways(self):
        # (1) our layer + luminance_cd_m2 on a 1 nm grid; (2) colour-science's sd_to_XYZ (k = 683) on the
        # calibration's own 4 nm samples (colour interpolates them to 1 nm with its own scheme).
        # Different grids and interpolators: agree to 0.2%.
        import colour

        d = rt.Display.load("LCD-Apple")
        wl = rt.wavelengths_nm(380, 780, 1)
        rad = rt.DisplayToSpectral(d, wavelengths_nm=wl)(torch.ones(1, 3, 1, 1, dtype=torch.float64))
        y1 = float(rt.luminance_cd_m2(rad, wl))
        white = d.spd_w_sr_m2_nm.sum(0).numpy()
        sd = colour.SpectralDistribution(dict(zip(d.wavelengths_nm.numpy(), white)))
        y2 = colour.sd_to_XYZ(sd, k=683, method="Integration")[1]
        assert abs(y1 - y2) / y2 < 2e-3
        assert abs(y1 - d.white_luminance_cd_m2()) / y1 < 2e-3

    def test_mean_luminance(self):
        layer = rt.DisplayToSpectral("OLED-Sony", wavelengths_nm=WL, mean_luminance_cd_m2=30.0)
        rgb = torch.rand(3, 3, 8, 8, dtype=torch.float64)
        lum = rt.luminance_cd_m2(layer(rgb), WL).mean(dim=(1, 2))
        torch.testing.assert_close(lum, torch.full((3,), 30.0, dtype=torch.float64))

    def test_black_with_mean_luminance(self):
        layer = rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=WL, mean_luminance_cd_m2=10.0)
        with pytest.raises(ValueError, match="zero mean luminance"):
            layer(torch.zeros(2, 3, 4, 4))

    def test_rgbw(self):
        layer = rt.DisplayToSpectral("LCD-Samsung-RGBW", wavelengths_nm=WL)
        assert layer(torch.rand(2, 4, 3, 3)).shape == (2, 31, 3, 3)
        with pytest.raises(ValueError, match="4 channels"):
            layer(torch.rand(2, 3, 3, 3))

    def test_batched_equals_per_sample(self):
        layer = rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=WL, mean_luminance_cd_m2=20.0)
        rgb = torch.rand(4, 3, 5, 6, dtype=torch.float64)
        out = layer(rgb)
        for i in range(4):
            torch.testing.assert_close(out[i : i + 1], layer(rgb[i : i + 1]), rtol=1e-14, atol=0)

    def test_float32_vs_float64(self):
        layer = rt.DisplayToSpectral("OLED-Sony", wavelengths_nm=WL, mean_luminance_cd_m2=100.0)
        rgb = torch.rand(2, 3, 8, 8, dtype=torch.float64)
        o64 = layer(rgb)
        o32 = layer(rgb.float())
        assert o32.dtype == torch.float32
        # float32 round-off through a few multiplies and a sum over 31 bands: 1e-5 relative
        torch.testing.assert_close(o32.double(), o64, rtol=1e-5, atol=1e-5 * float(o64.max()))

    @pytest.mark.parametrize("name", ["LCD-Apple", "natural"])
    def test_gradients_finite_at_0_and_1(self, name):
        layer = rt.DisplayToSpectral(name, wavelengths_nm=WL)
        rgb = torch.tensor([0.0, 1.0, 0.5]).double().reshape(1, 3, 1, 1).expand(1, 3, 2, 2).clone()
        rgb[0, :, 1, 1] = torch.tensor([1.0, 0.0, 0.0])
        rgb.requires_grad_(True)
        layer(rgb).sum().backward()
        assert torch.isfinite(rgb.grad).all() and (rgb.grad.abs() > 0).all()

    def test_gradcheck(self):
        layer = rt.DisplayToSpectral("CRT-Dell", wavelengths_nm=WL, mean_luminance_cd_m2=10.0)
        # keep away from table knots so the finite difference stays inside one linear segment
        rgb = ((torch.randint(1, 250, (1, 3, 2, 2)) + 0.5) / 255).double().requires_grad_(True)
        assert torch.autograd.gradcheck(lambda x: layer(x) / 1e16, (rgb,), eps=1e-7)

    def test_dac_quantization_straight_through(self):
        layer = rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=WL, dac_quantization=True)
        rgb = torch.full((1, 3, 2, 2), 0.3, dtype=torch.float64, requires_grad=True)
        layer(rgb).sum().backward()
        assert (rgb.grad > 0).all()

    def test_state_dict_and_to(self):
        layer = rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=WL)
        assert {"wavelengths_nm", "spd_quanta", "gamma", "ambient_quanta"} <= set(layer.state_dict())
        assert layer.to(torch.float32).spd_quanta.dtype == torch.float32

    @pytest.mark.parametrize(
        "bad,match",
        [
            (torch.full((1, 3, 2, 2), float("nan")), "finite"),
            (torch.full((1, 3, 2, 2), 1.5), r"lie in \[0.0, 1.0\]"),
            (torch.full((1, 3, 2, 2), -0.1), r"lie in \[0.0, 1.0\]"),
            (torch.rand(3, 2, 2), "4 dims"),
            (torch.rand(1, 2, 2, 2), "3 channels"),
        ],
    )
    def test_bad_input(self, bad, match):
        layer = rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=WL)
        with pytest.raises(ValueError, match=match):
            layer(bad)

    def test_integer_input_rejected(self):
        layer = rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=WL)
        with pytest.raises(TypeError, match="floating-point"):
            layer(torch.zeros(1, 3, 2, 2, dtype=torch.uint8))

    def test_wavelengths_outside_display(self):
        with pytest.raises(ValueError, match="inside display 'LCD-Apple'"):
            rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=rt.wavelengths_nm(350, 700, 10))
        with pytest.raises(ValueError, match="inside display 'natural'|table's range"):
            rt.DisplayToSpectral("natural", wavelengths_nm=rt.wavelengths_nm(380, 780, 10))


class TestNaturalDisplay:
    @pytest.mark.parametrize("step", [1, 5, 10])
    def test_xyz_equals_srgb(self, step):
        # colour-science's sRGB -> XYZ (IEC 61966-2-1 decoding and matrix) is the independent reference:
        # the construction makes them equal up to float64 round-off, at any grid it is built on.
        import colour

        wl = rt.wavelengths_nm(400, 700, step)
        layer = rt.DisplayToSpectral("natural", wavelengths_nm=wl)
        rgb = torch.rand(2, 3, 5, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
        rgb[0, :, 0, 0] = 1.0
        rgb[0, :, 0, 1] = 0.0
        xyz = rt.radiance_to_xyz(layer(rgb), wl).permute(0, 2, 3, 1).numpy()
        ref = colour.sRGB_to_XYZ(rgb.permute(0, 2, 3, 1).numpy(), apply_cctf_decoding=True) * 100.0
        np.testing.assert_allclose(xyz, ref, rtol=1e-10, atol=1e-10)

    def test_peak_white(self):
        d = rt.Display.natural(peak_white_cd_m2=250.0)
        assert abs(d.white_luminance_cd_m2() - 250.0) < 1e-9

    def test_negativity_report(self):
        r = rt.natural_display_negativity()
        # The white (sum of primaries) is a positive spectrum; saturated colours are not.
        assert r["white_is_nonnegative"]
        assert r["negative_wavelengths_nm"].numel() > 0
        assert -1.0 < r["worst_relative_to_white_peak"] < 0

    def test_clip_negative(self):
        layer = rt.DisplayToSpectral("natural", wavelengths_nm=WL, clip_negative=True)
        assert (layer(torch.eye(3).reshape(3, 3, 1, 1).double()) >= 0).all()


class TestGammaLookup:
    def test_knots_exact(self):
        g = torch.rand(16, 3, dtype=torch.float64).sort(0).values
        v = (torch.arange(16, dtype=torch.float64) / 15).reshape(1, 1, 4, 4).expand(1, 3, 4, 4)
        out = gamma_lookup(v, g)
        for k in range(3):
            torch.testing.assert_close(out[0, k].flatten(), g[:, k])


class TestDerivedState:
    def test_load_state_dict_from_another_display(self):
        # CRT-Dell and LCD-Dell share table sizes: after the load a is CRT-Dell on every output
        a = rt.DisplayToSpectral("LCD-Dell", wavelengths_nm=WL, mean_luminance_cd_m2=30.0)
        b = rt.DisplayToSpectral("CRT-Dell", wavelengths_nm=WL, mean_luminance_cd_m2=30.0)
        rgb = torch.rand(2, 3, 8, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        a(rgb)
        a.load_state_dict(b.state_dict())
        torch.testing.assert_close(a(rgb), b(rgb), rtol=1e-13, atol=0)

    def test_srgb_decoding_travels_with_the_state(self):
        # the natural display decodes with the sRGB curve: loading its state into a table display (same gamma
        # length) makes that layer decode the same way
        nat = rt.DisplayToSpectral("natural", wavelengths_nm=WL)
        apple = rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=WL)
        assert nat.gamma.shape == apple.gamma.shape
        rgb = torch.rand(1, 3, 8, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        apple.load_state_dict(nat.state_dict())
        torch.testing.assert_close(apple(rgb), nat(rgb), rtol=1e-13, atol=0)

    def test_legacy_state_dict_without_extra_state(self):
        a = rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=WL)
        sd = {k: v for k, v in a.state_dict().items() if k != "_extra_state"}
        a.load_state_dict(sd)  # strict: still loads

    def test_in_place_edit_and_mean_luminance(self):
        a = rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=WL, mean_luminance_cd_m2=50.0)
        rgb = torch.rand(1, 3, 8, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
        a(rgb)
        with torch.no_grad():
            a.spd_quanta[0].mul_(3.0)  # a brighter red primary
        out = a(rgb)
        # the mean-luminance scaling follows the edited primaries: still 50 cd/m² (CIE V(λ) via colour-science)
        torch.testing.assert_close(
            rt.luminance_cd_m2(out, WL).mean(), torch.tensor(50.0, dtype=torch.float64), rtol=1e-12, atol=0
        )

    def test_luminance_scale_equals_functional_path(self):
        a = rt.DisplayToSpectral("OLED-Sony", wavelengths_nm=WL, mean_luminance_cd_m2=80.0)
        rgb = torch.rand(3, 3, 8, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
        ref = rt.scene.display_to_spectral(
            rgb, a.spd_quanta, a.gamma, a.ambient_quanta, mean_luminance_cd_m2=80.0, wavelengths_nm=WL
        )
        torch.testing.assert_close(a(rgb), ref, rtol=1e-12, atol=0)

    def test_deepcopy_pickle_device(self, device):
        import copy
        import pickle

        a = rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=WL, mean_luminance_cd_m2=50.0)
        rgb = torch.rand(1, 3, 8, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
        ref = a(rgb)
        for other in (copy.deepcopy(a), pickle.loads(pickle.dumps(a))):
            torch.testing.assert_close(other(rgb), ref, rtol=1e-13, atol=0)
        torch.testing.assert_close(a.to(device)(rgb.to(device)).cpu(), ref, rtol=1e-12, atol=0)

    def test_defaults_dataclass(self):
        params = rt.scene.DisplayToSpectralDefaults(mean_luminance_cd_m2=20.0)
        assert rt.DisplayToSpectral("LCD-Apple", params, wavelengths_nm=WL).mean_luminance_cd_m2 == 20.0
        with pytest.raises(TypeError, match="params must be a DisplayToSpectralDefaults"):
            rt.DisplayToSpectral("LCD-Apple", 20.0, wavelengths_nm=WL)
