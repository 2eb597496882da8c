import math

import numpy as np
import pytest
import torch

import retinatorch as rt
from retinatorch.datasets import zernike as zdata
from retinatorch.optics.wavefront_optics import convolve_psf, irfft2_cropped

WL = rt.wavelengths_nm(400, 700, 30)  # 11 bands keep construction fast
PIX = 1.0 / 60


@pytest.fixture(scope="module")
def human():
    return rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=PIX)


class TestForward:
    def test_uniform_field_energy(self):
        # a uniform field stays uniform: E = π/(1+4N²) · T_lens · L exactly (PSF sums to 1, mean padding), without
        # the off-axis (cos⁴) falloff, which is tested in test_off_axis.py
        human = rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=PIX, off_axis_falloff=False)
        rad = torch.full((2, WL.numel(), 40, 40), 1e15, dtype=torch.float64)
        out = human(rad)
        expected = human.irradiance_factor() * rt.lens_transmittance(WL) * 1e15
        torch.testing.assert_close(out, expected.reshape(1, -1, 1, 1).expand_as(out), rtol=1e-10, atol=0)

    def test_point_source_energy(self):
        # an impulse far from the borders keeps its total energy (zero padding, PSF inside the image)
        o = rt.WavefrontOptics.diffraction_limited(
            wavelengths_nm=WL, pixel_size_deg=PIX, padding="zero", lens_density=0.0
        )
        k = o.psf_size_px
        rad = torch.zeros(1, WL.numel(), k + 20, k + 20, dtype=torch.float64)
        rad[..., (k + 20) // 2, (k + 20) // 2] = 1.0
        out = o(rad)
        torch.testing.assert_close(
            out.sum(dim=(-2, -1)),
            torch.full((1, WL.numel()), o.irradiance_factor(), dtype=torch.float64),
            rtol=1e-10,
            atol=0,
        )

    @pytest.mark.parametrize("size,k", [((20, 27), 9), ((12, 10), 31)])
    def test_convolution_equals_direct_linear_convolution(self, size, k):
        # Reference: a direct (non-FFT) linear convolution with the image extended by its band mean
        # (ISETBio's padding), computed by scipy; the FFT grid is only H + K//2 long, so any wrap-around
        # would show. Includes a kernel larger than the image. Round-off tolerance.
        from scipy.signal import convolve2d

        g = torch.Generator().manual_seed(11)
        h, w = size
        img = torch.rand(2, 3, h, w, dtype=torch.float64, generator=g)
        psf = torch.rand(3, k, k, dtype=torch.float64, generator=g)
        psf = psf / psf.sum(dim=(-2, -1), keepdim=True)
        out = convolve_psf(img, psf)
        half = k // 2
        for b in range(2):
            for band in range(3):
                mu = float(img[b, band].mean())
                padded = torch.nn.functional.pad(img[b, band] - mu, (half, half, half, half)).numpy()
                ref = convolve2d(padded, psf[band].numpy(), mode="same")[half : half + h, half : half + w] + mu
                np.testing.assert_allclose(out[b, band].numpy(), ref, rtol=0, atol=1e-12)

    def test_psf_in_wavelength_blocks_equals_one_block(self, human):
        # memory bound: computing the fine PSFs a few wavelengths at a time must not change them
        whole = human.psf()
        human._FINE_BLOCK_ELEMENTS = 3 * human.num_fine_samples**2  # 3 wavelengths per block
        try:
            torch.testing.assert_close(human._compute_psf(torch.float64), whole, rtol=0, atol=1e-15)
        finally:
            del human._FINE_BLOCK_ELEMENTS

    def test_point_source_image_is_the_psf(self):
        o = rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=PIX, padding="zero", lens_density=0.0)
        k = o.psf_size_px
        rad = torch.zeros(1, WL.numel(), k, k, dtype=torch.float64)
        rad[..., k // 2, k // 2] = 1.0
        torch.testing.assert_close(o(rad)[0] / o.irradiance_factor(), o.psf(), rtol=1e-8, atol=1e-14)

    def test_irradiance_factor_camera_equation(self, human):
        # for N = f/p >> 1 the factor tends to the camera equation π/(4N²): 0.2% apart at N = 5.7
        n = human.focal_length_mm / human.pupil_diameter_mm
        assert abs(human.irradiance_factor() / (math.pi / (4 * n**2)) - 1) < 0.01

    def test_diffraction_limited_otf_times_pixel(self):
        # area sampling = diffraction OTF × the pixel's sinc (pixel-box blur), sampled at the pixel
        # pitch: its DFT is that product aliased by the sampling rate fs (sum over k, l shifts of fs)
        o = rt.WavefrontOptics.diffraction_limited(
            wavelengths_nm=torch.tensor([550.0]),
            pixel_size_deg=0.5 / 60,
            pupil_diameter_mm=3.0,
            lens_density=0.0,
            psf_radius_factor=80,
        )
        otf = o.otf()[0].real
        k = o.psf_size_px
        a = o.pixel_size_deg
        fx = ((torch.arange(k) - k // 2) / (k * a)).numpy()  # cycles/deg
        fs = 1 / a

        def dl_otf(fxx, fyy):
            nu = np.hypot(fxx, fyy) * 180 / np.pi * 550e-6 / 3.0
            nu = np.minimum(nu, 1.0)
            return (2 / np.pi) * (np.arccos(nu) - nu * np.sqrt(1 - nu**2))

        expected = sum(
            dl_otf(fx + i * fs, j * fs) * np.sinc((fx + i * fs) * a) * np.sinc(j * fs * a)
            for i in range(-2, 3)
            for j in range(-2, 3)
        )
        # the square-grid pupil's ~1% MTF error (see test_wavefront.py) enters once per aliased copy:
        # 1.5% absolute, 2% near Nyquist where two copies meet; a missing sinc or wrong pixel pitch
        # would be off by 10-30% at these frequencies
        low = np.abs(fx) < 40
        np.testing.assert_allclose(otf[k // 2].numpy()[low], expected[low], atol=0.015)
        np.testing.assert_allclose(otf[k // 2].numpy(), expected, atol=0.02)

    def test_point_sampling_close_to_area(self):
        kw = dict(wavelengths_nm=torch.tensor([550.0]), pixel_size_deg=0.25 / 60)
        a = rt.WavefrontOptics(psf_sampling="area", **kw).psf()
        p = rt.WavefrontOptics(psf_sampling="point", **kw).psf()
        assert abs(float(p.sum()) - 1) < 1e-12
        # at a quarter-arcmin pixel the pixel box barely matters: 5% of the peak
        assert float((a - p).abs().max()) < 0.05 * float(a.max())

    def test_otf_cache_equals_on_the_fly(self):
        kw = dict(wavelengths_nm=WL, pixel_size_deg=PIX)
        cached = rt.WavefrontOptics(image_size=(32, 48), **kw)
        fresh = rt.WavefrontOptics(**kw)
        x = torch.rand(2, WL.numel(), 32, 48, dtype=torch.float64)
        torch.testing.assert_close(cached(x), fresh(x), rtol=1e-12, atol=0)

    def test_otf_cache_survives_to_float32(self):
        # Module.to(float32) must not drop the OTF's imaginary part (an asymmetric PSF needs it)
        z = torch.zeros(15, dtype=torch.float64)
        z[7] = 0.15  # coma: asymmetric PSF
        kw = dict(wavelengths_nm=WL, pixel_size_deg=PIX, zernike_um=z)
        cached = rt.WavefrontOptics(image_size=(32, 32), **kw).to(torch.float32)
        x = torch.rand(1, WL.numel(), 32, 32, dtype=torch.float64)
        ref = rt.WavefrontOptics(**kw)(x)
        assert float((cached(x.float()).double() - ref).abs().max()) < 1e-5 * float(ref.max())

    def test_batched_equals_per_sample(self, human):
        x = torch.rand(3, WL.numel(), 24, 20, dtype=torch.float64)
        out = human(x)
        for i in range(3):
            torch.testing.assert_close(out[i : i + 1], human(x[i : i + 1]), rtol=1e-12, atol=0)

    def test_batched_eyes(self):
        z = rt.sample_thibos_zernike(2, 3.0, generator=torch.Generator().manual_seed(1))
        both = rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=PIX, zernike_um=z, psf_size_px=41)
        x = torch.rand(2, WL.numel(), 16, 16, dtype=torch.float64)
        out = both(x)
        for i in range(2):
            one = rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=PIX, zernike_um=z[i], psf_size_px=41)
            torch.testing.assert_close(out[i : i + 1], one(x[i : i + 1]), rtol=1e-10, atol=0)
        with pytest.raises(ValueError, match="must match the 2 eyes"):
            both(x[:1])

    def test_float32_vs_float64(self, human):
        x = torch.rand(2, WL.numel(), 32, 32, dtype=torch.float64) * 1e15
        a = human(x)
        b = human(x.float())
        assert b.dtype == torch.float32
        # FFT convolution in float32 (complex64): 1e-5 of the image level
        assert float((a - b.double()).abs().max()) < 1e-5 * float(a.abs().max())

    def test_state_dict_and_to(self, human):
        sd = human.state_dict()
        assert {"zernike_um", "wavelengths_nm", "defocus_diopters", "lens_density"} <= set(sd)
        o32 = rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=PIX).to(torch.float32)
        assert torch.isfinite(o32(torch.rand(1, WL.numel(), 16, 16))).all()


class TestLearnable:
    def test_zernike_gradient(self):
        o = rt.WavefrontOptics(wavelengths_nm=torch.tensor([550.0]), pixel_size_deg=PIX, learnable=("zernike_um",))
        assert isinstance(o.zernike_um, torch.nn.Parameter)
        x = torch.rand(1, 1, 24, 24, dtype=torch.float64)
        o(x).pow(2).sum().backward()
        assert torch.isfinite(o.zernike_um.grad).all() and o.zernike_um.grad.abs().sum() > 0

    def test_fit_defocus_by_gradient_descent(self):
        # recover 0.4 D of defocus from the image of an edge: the loss falls and the estimate moves to it
        kw = dict(
            wavelengths_nm=torch.tensor([550.0]),
            pixel_size_deg=0.5 / 60,
            zernike_um=torch.zeros(15),
            lca=False,
            psf_size_px=41,
        )
        target = rt.WavefrontOptics(defocus_diopters=0.4, **kw)
        x = rt.scene.slanted_edge(48, angle_deg=3.0, low=0.1, high=0.9)
        y = target(x)
        model = rt.WavefrontOptics(defocus_diopters=0.15, learnable=("defocus_diopters",), **kw)
        opt = torch.optim.Adam(model.parameters(), lr=0.03)
        losses = []
        for _ in range(25):
            opt.zero_grad()
            loss = ((model(x) - y) / y.mean()).pow(2).mean()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        assert losses[-1] < 0.1 * losses[0]
        assert abs(float(model.defocus_diopters) - 0.4) < 0.1

    def test_gradcheck_input(self):
        o = rt.WavefrontOptics(wavelengths_nm=torch.tensor([550.0]), pixel_size_deg=2 / 60, psf_size_px=5)
        x = torch.rand(1, 1, 6, 6, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(o, (x,))

    def test_unknown_learnable(self):
        with pytest.raises(ValueError, match="learnable must be one of"):
            rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=PIX, learnable=("focal_length_mm",))


class TestExtremes:
    @pytest.mark.parametrize(
        "kw",
        [
            dict(pupil_diameter_mm=1.0, zernike_um=torch.zeros(15), measured_pupil_diameter_mm=1.0),
            dict(pupil_diameter_mm=8.0, zernike_um=torch.zeros(15), measured_pupil_diameter_mm=8.0),
            dict(defocus_diopters=10.0),
            dict(defocus_diopters=-10.0),
        ],
    )
    def test_finite_float32_with_gradients(self, kw):
        wl = torch.tensor([380.0, 550.0, 780.0])
        o = rt.WavefrontOptics(wavelengths_nm=wl, pixel_size_deg=2 / 60, lens_density=0.0, **kw).to(torch.float32)
        x = (torch.rand(1, 3, 48, 48) * 1e16).requires_grad_(True)
        y = o(x)
        assert torch.isfinite(y).all() and (y >= -1e-3 * float(y.max())).all()
        y.sum().backward()
        assert torch.isfinite(x.grad).all()

    def test_8mm_10d_too_many_samples(self):
        with pytest.raises(ValueError, match="max_fine_samples"):
            rt.WavefrontOptics(
                wavelengths_nm=WL,
                pixel_size_deg=PIX,
                zernike_um=torch.zeros(15),
                measured_pupil_diameter_mm=8,
                pupil_diameter_mm=8,
                defocus_diopters=10,
            )

    def test_pixels_coarser_than_psf(self):
        with pytest.raises(ValueError, match="coarser than the whole PSF support"):
            rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=1.0)


class TestBadInput:
    def test_forward(self, human):
        with pytest.raises(ValueError, match=">= 0"):
            human(-torch.ones(1, WL.numel(), 8, 8))
        with pytest.raises(ValueError, match="finite"):
            human(torch.full((1, WL.numel(), 8, 8), float("inf")))
        with pytest.raises(ValueError, match="wavelength bands"):
            human(torch.ones(1, 3, 8, 8))
        with pytest.raises(ValueError, match="4 dims"):
            human(torch.ones(WL.numel(), 8, 8))

    def test_construction(self):
        with pytest.raises(ValueError, match="must not exceed measured"):
            rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=PIX, pupil_diameter_mm=4.0)
        with pytest.raises(ValueError, match="needs measured_pupil_diameter_mm=3.0"):
            rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=PIX, measured_pupil_diameter_mm=6.0)
        with pytest.raises(ValueError, match="table's range"):
            rt.WavefrontOptics(wavelengths_nm=rt.wavelengths_nm(380, 700, 40), pixel_size_deg=PIX)
        with pytest.raises(ValueError, match="odd"):
            rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=PIX, psf_size_px=10)


class TestSubjects:
    def test_standard_human_is_isetbio_wvf_human(self, shared_isetbio, human):
        ref = np.loadtxt(
            shared_isetbio / "zernike" / "default_human_zcoeffs_wvfhuman_3mm.csv", delimiter=",", skiprows=1
        )[:, 1]
        np.testing.assert_array_equal(human.zernike_um.numpy(), ref)

    def test_from_thibos(self):
        o = rt.WavefrontOptics.from_thibos(5.0, subject=3, wavelengths_nm=WL, pixel_size_deg=PIX)
        assert o.measured_pupil_diameter_mm == 6.0
        torch.testing.assert_close(o.zernike_um, zdata.thibos_subjects(6.0)[3])
        with pytest.raises(ValueError, match="subject must be in 0..69"):
            rt.WavefrontOptics.from_thibos(7.5, subject=80, wavelengths_nm=WL, pixel_size_deg=PIX)

    def test_jaeken_artal(self):
        # published 1-based subject numbers (subject 1 = data row 0); subject 1's right eye is not in ISETBio's
        # central-refraction list, so its defocus stays unless forced (tests/optics/test_subject_data.py has more)
        data = zdata.jaeken_artal()["zcoeffs_um"]
        z = rt.WavefrontOptics.jaeken_artal_zernike(1, "right", 10.0, subtract_central_refraction=True)
        ref = data[0, 0, 50].clone()
        ref[:3] = 0
        ref[4] -= data[0, 0, 40, 4]
        torch.testing.assert_close(z, ref)
        mid = rt.WavefrontOptics.jaeken_artal_zernike(1, "left", -10.5, subtract_central_refraction=False)
        expect = 0.5 * (data[0, 1, 29] + data[0, 1, 30])
        expect[:3] = 0
        torch.testing.assert_close(mid, expect)
        o = rt.WavefrontOptics.from_jaeken_artal(
            1, "right", 20.0, wavelengths_nm=WL, pixel_size_deg=PIX, pupil_diameter_mm=3.0
        )
        assert o.measured_pupil_diameter_mm == 4.0 and torch.isfinite(o.psf()).all()
        with pytest.raises(ValueError, match="subject 3 \\(right eye\\) has NaN"):
            rt.WavefrontOptics.jaeken_artal_zernike(3, "right", 8.0)  # gaps in subject 3's data: ISETBio rejects it

    def test_polans(self):
        # published subject 2 = data row 1 (not in ISETBio's central-refraction list); (-10, 5) is a good node
        d = zdata.polans()
        z = rt.WavefrontOptics.polans_zernike(2, (-10.0, 5.0), subtract_central_refraction=False)
        m = (d["horizontal_ecc_deg"][1] == -10) & (d["vertical_ecc_deg"][1] == 5)
        torch.testing.assert_close(z, d["zcoeffs_um"][1][m][0])
        o = rt.WavefrontOptics.from_polans(2, (15.0, 0.0), wavelengths_nm=WL, pixel_size_deg=PIX, pupil_diameter_mm=3.0)
        assert torch.isfinite(o.psf()).all()
        with pytest.raises(ValueError, match="eccentricity_deg must lie"):
            rt.WavefrontOptics.polans_zernike(2, (0.0, 40.0))

    def test_sample_thibos_moments(self):
        # 20000 draws: sample mean within 4 standard errors, covariance within 5% of its diagonal
        z = rt.sample_thibos_zernike(20000, 3.0, generator=torch.Generator().manual_seed(0))
        mean, cov = zdata.thibos_mean(3.0), zdata.thibos_covariance(3.0)
        se = cov.diagonal().sqrt() / math.sqrt(20000)
        assert ((z.mean(0) - mean).abs() < 4 * se).all()
        emp = torch.cov(z.T)
        assert ((emp - cov).abs() < 0.05 * cov.diagonal().max()).all()
        with pytest.raises(ValueError, match="Thibos measurement pupil"):
            rt.sample_thibos_zernike(3, 5.0)

    def test_watson_2013_band(self):
        # Watson (2013, doi:10.1167/13.6.18) mean MTF of best-corrected eyes (from the Thibos 200 eyes)
        # at 3 mm / 555 nm; virtual eyes drawn from the Thibos 3 mm statistics with defocus removed:
        # their mean radial MTF lies between Watson's formula and the diffraction limit, and within
        # a factor 2.2 of Watson's up to 30 c/deg (the formula is an empirical fit, not a bound).
        z = rt.sample_thibos_zernike(40, 3.0, generator=torch.Generator().manual_seed(0))
        z[:, [0, 1, 2, 4]] = 0
        n, sp = 256, 0.1
        psf = rt.wavefront_psf(
            z,
            wavelengths_nm=[555.0],
            measured_pupil_diameter_mm=3,
            pupil_diameter_mm=3,
            num_samples=n,
            sample_spacing_arcmin=sp,
            lca=False,
        )
        mtf = torch.fft.fft2(torch.fft.ifftshift(psf, dim=(-2, -1))).abs()[:, 0].mean(0)
        fy = torch.fft.fftfreq(n, d=sp / 60)
        fr = torch.hypot(*torch.meshgrid(fy, fy, indexing="ij"))
        u1 = 21.95 - 5.512 * 3 + 0.3922 * 9
        u0 = 3 * math.pi * 1e6 / (555 * 180)
        for f in (5, 10, 20, 30):
            ours = float(mtf[(fr - f).abs() < 0.3].mean())
            s = f / u0
            dl = 2 / math.pi * (math.acos(s) - s * math.sqrt(1 - s * s))
            watson = (1 + (f / u1) ** 2) ** -0.62 * dl
            assert watson * 0.95 < ours <= dl * 1.001 and ours < 2.2 * watson, (f, ours, watson, dl)


class TestDerivedState:
    """The PSF, OTF, sampling plan and lens transmittance follow the buffers they derive from (issue #13)."""

    KW = dict(wavelengths_nm=WL, pixel_size_deg=PIX, image_size=(24, 24))

    def _twins(self):
        a = rt.WavefrontOptics(**self.KW)
        z = zdata.thibos_mean(3.0).clone()
        z[7] = 0.1  # coma: a different, asymmetric PSF
        b = rt.WavefrontOptics(zernike_um=z, defocus_diopters=0.5, lens_density=0.5, **self.KW)
        return a, b

    def test_load_state_dict_from_a_differently_built_twin(self):
        # before the fix a kept its construction-time PSF/OTF: the loaded module returned its old output
        a, b = self._twins()
        x = torch.rand(2, WL.numel(), 24, 24, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
        before = a(x)
        a.load_state_dict(b.state_dict())
        assert a.psf_size_px == b.psf_size_px  # the plan follows the larger blur
        torch.testing.assert_close(a(x), b(x), rtol=1e-12, atol=0)
        torch.testing.assert_close(a.psf(), b.psf(), rtol=0, atol=1e-15)
        assert float((a(x) - before).abs().max()) > 1e-3 * float(before.abs().max())

    def test_in_place_edits_take_effect(self):
        a, b = self._twins()
        x = torch.rand(1, WL.numel(), 24, 24, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
        a(x)  # fills the caches
        with torch.no_grad():
            a.zernike_um.copy_(b.zernike_um)
            a.defocus_diopters.fill_(0.5)
            a.lens_density.fill_(0.5)
        torch.testing.assert_close(a(x), b(x), rtol=1e-12, atol=0)

    def test_replaced_buffer_takes_effect(self):
        a, b = self._twins()
        x = torch.rand(1, WL.numel(), 24, 24, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
        a(x)
        a.zernike_um = b.zernike_um.clone()
        a.defocus_diopters = b.defocus_diopters.clone()
        a.lens_density = b.lens_density.clone()
        torch.testing.assert_close(a(x), b(x), rtol=1e-12, atol=0)

    def test_legacy_state_dict_with_lens_table_loads(self):
        # retinatorch 0.1 saved the lens table (now derived from wavelengths_nm); such files still load
        a, b = self._twins()
        sd = b.state_dict()
        sd["lens_unit_density"] = torch.zeros(WL.numel(), dtype=torch.float64)
        a.load_state_dict(sd)
        torch.testing.assert_close(a.lens_transmittance(), b.lens_transmittance(), rtol=1e-15, atol=0)

    def test_deepcopy_and_pickle(self, tmp_path):
        import copy
        import pickle

        _, b = self._twins()
        x = torch.rand(1, WL.numel(), 24, 24, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
        ref = b(x)
        c = copy.deepcopy(b)
        torch.testing.assert_close(c(x), ref, rtol=1e-12, atol=0)
        with torch.no_grad():
            c.defocus_diopters.fill_(1.0)  # the copy's caches are its own
        assert float((c(x) - ref).abs().max()) > 1e-3 * float(ref.abs().max())
        torch.testing.assert_close(b(x), ref, rtol=0, atol=0)
        d = pickle.loads(pickle.dumps(b))
        torch.testing.assert_close(d(x), ref, rtol=1e-12, atol=0)
        torch.save(b, tmp_path / "optics.pt")
        e = torch.load(tmp_path / "optics.pt", weights_only=False)
        torch.testing.assert_close(e(x), ref, rtol=1e-12, atol=0)

    def test_learnable_psf_follows_an_optimizer_step(self):
        o = rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=PIX, learnable=("defocus_diopters",))
        with torch.no_grad():
            before = o.psf()  # cached under no_grad
            o.defocus_diopters.add_(0.5)
            after = o.psf()
        ref = rt.WavefrontOptics(
            wavelengths_nm=WL, pixel_size_deg=PIX, defocus_diopters=0.5, psf_size_px=o.psf_size_px
        ).psf()
        torch.testing.assert_close(after, ref, rtol=0, atol=1e-14)
        assert float((after - before).abs().max()) > 1e-4

    def test_device(self, device):
        # buffers, plan and caches follow .to(device); the output equals the CPU result
        cpu = rt.WavefrontOptics(**self.KW)
        x = torch.rand(1, WL.numel(), 24, 24, dtype=torch.float64, generator=torch.Generator().manual_seed(7))
        moved = rt.WavefrontOptics(**self.KW).to(device)
        out = moved(x.to(device))
        assert out.device.type == device.type
        torch.testing.assert_close(out.cpu(), cpu(x), rtol=1e-10, atol=0)
        z = rt.sample_thibos_zernike(2, 3.0, generator=torch.Generator().manual_seed(1))
        assert moved.psf_for(z).device.type == device.type


class TestPublicComposition:
    def test_apply_psf_equals_forward(self, human):
        x = torch.rand(2, WL.numel(), 20, 20, dtype=torch.float64, generator=torch.Generator().manual_seed(8))
        torch.testing.assert_close(human.apply_psf(x, human.psf()), human(x), rtol=1e-12, atol=0)
        z = human.zernike_um[None].expand(2, -1)
        torch.testing.assert_close(
            human.apply_psf(x, human.psf_for(z), pupil_diameter_mm=torch.tensor([3.0, 3.0])),
            human(x),
            rtol=1e-12,
            atol=0,
        )

    def test_kernel_spectrum_is_the_otf(self, human):
        torch.testing.assert_close(
            human.kernel_spectrum(human.psf(), (20, 30)), human.otf((20, 30)), rtol=0, atol=1e-15
        )
        assert human.fft_shape((20, 30)) == (
            rt.optics.padded_fft_size(20, human.psf_size_px),
            rt.optics.padded_fft_size(30, human.psf_size_px),
        )

    def test_defaults_dataclass(self):
        # the layer takes its defaults dataclass; keyword arguments override it
        params = rt.optics.WavefrontOpticsDefaults(pupil_diameter_mm=2.0, lens_density=0.0)
        o = rt.WavefrontOptics(params, wavelengths_nm=WL, pixel_size_deg=PIX)
        assert o.pupil_diameter_mm == 2.0 and float(o.lens_density) == 0.0
        assert rt.WavefrontOptics(params, wavelengths_nm=WL, pixel_size_deg=PIX, lens_density=1.0).lens_density == 1
        with pytest.raises(TypeError, match="params must be a WavefrontOpticsDefaults"):
            rt.WavefrontOptics({"pupil_diameter_mm": 2.0}, wavelengths_nm=WL, pixel_size_deg=PIX)


class TestApplyPsfBadInput:
    @pytest.mark.parametrize("psf_shape", [(WL.numel(), 9, 7), (3, WL.numel(), 9, 9), (WL.numel(), 8, 8), (9, 9)])
    def test_psf_shapes(self, human, psf_shape):
        x = torch.rand(2, WL.numel(), 16, 16, dtype=torch.float64)
        with pytest.raises(ValueError, match="psf must be"):
            human.apply_psf(x, torch.ones(psf_shape, dtype=torch.float64))

    @pytest.mark.parametrize("pupils,match", [([3.0, 3.0, 3.0], "one per image"), ([3.0, -1.0], "pupil_diameter_mm")])
    def test_pupils(self, human, pupils, match):
        x = torch.rand(2, WL.numel(), 16, 16, dtype=torch.float64)
        with pytest.raises(ValueError, match=match):
            human.apply_psf(x, human.psf(), pupil_diameter_mm=torch.tensor(pupils))

    @pytest.mark.parametrize("size", [(32,), (-1, 32), (0, 4), 32])
    def test_fft_shape(self, human, size):
        with pytest.raises(ValueError, match="image_size must be"):
            human.fft_shape(size)


def test_edits_below_float32_resolution_and_dtype_round_trips_take_effect():
    # an edit far below float32 resolution still rebuilds the PSF (nothing is compared at reduced precision)
    o = rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=PIX)
    before = o.psf()
    with torch.no_grad():
        o.wavelengths_nm.add_(1e-5)
    fresh = rt.WavefrontOptics(wavelengths_nm=WL + 1e-5, pixel_size_deg=PIX).psf()
    torch.testing.assert_close(o.psf(), fresh, rtol=0, atol=1e-15)
    assert float((o.psf() - before).abs().max()) > 0


def test_to_empties_the_cache_and_data_edits_need_clear_derived_state():
    o = rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=PIX)
    o.psf()
    o.to(torch.float32)
    assert len(o._derived) == 0  # no old-device tensors kept alive
    o.to(torch.float64)
    o.psf()
    o.defocus_diopters.data.fill_(0.5)  # invisible to the version counter
    rt.clear_derived_state(o)
    ref = rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=PIX, defocus_diopters=0.5).psf()
    torch.testing.assert_close(o.psf(), ref, rtol=0, atol=1e-7)
    with pytest.raises(TypeError, match="module must be a torch.nn.Module"):
        rt.clear_derived_state("optics")


class TestConstructorArguments:
    # issue #14: constructor arguments that passed silently or failed later with an unclear message
    @pytest.mark.parametrize(
        "kwargs, error, match",
        [
            ({"stiles_crawford": -0.05}, ValueError, "stiles_crawford must be True, False or a finite rho >= 0"),
            ({"stiles_crawford": float("nan")}, ValueError, "stiles_crawford must be True, False or a finite rho"),
            ({"stiles_crawford": float("inf")}, ValueError, "stiles_crawford must be True, False or a finite rho"),
            ({"stiles_crawford": "yes"}, TypeError, "stiles_crawford must be True, False or a finite rho"),
            ({"psf_size_px": 1}, ValueError, "psf_size_px must be an odd integer >= 3 or None, got 1"),
            ({"psf_size_px": -3}, ValueError, "psf_size_px must be an odd integer >= 3"),
            ({"psf_size_px": 10}, ValueError, "psf_size_px must be an odd integer >= 3"),
            ({"psf_size_px": 41.5}, TypeError, "psf_size_px must be an odd integer >= 3"),
            ({"psf_size_px": True}, TypeError, "psf_size_px must be an odd integer >= 3"),
            ({"wavelengths_nm": [550.0, 500.0]}, ValueError, "wavelengths_nm must be strictly increasing"),
            ({"wavelengths_nm": [500.0, 500.0, 550.0]}, ValueError, "wavelengths_nm must be strictly increasing"),
            ({"wavelengths_nm": [-500.0, 550.0]}, ValueError, "wavelengths_nm must be finite and > 0"),
            ({"wavelengths_nm": [0.0, 550.0]}, ValueError, "wavelengths_nm must be finite and > 0"),
            ({"wavelengths_nm": []}, ValueError, "wavelengths_nm must hold at least one wavelength"),
        ],
    )
    def test_bad(self, kwargs, error, match):
        args = {"wavelengths_nm": WL, "pixel_size_deg": PIX, "lens_density": 0.0, **kwargs}
        with pytest.raises(error, match=match):
            rt.WavefrontOptics(**args)

    def test_non_finite_wavelengths_rejected_with_input_checks_off(self):
        with rt.input_checks(False), pytest.raises(ValueError, match="wavelengths_nm must be finite and > 0"):
            rt.WavefrontOptics(wavelengths_nm=[500.0, float("nan")], pixel_size_deg=PIX, lens_density=0.0)

    def test_good_values(self):
        for sc, rho in ((False, None), (0.0, None), (0, None), (0.05, 0.05), (np.float64(0.05), 0.05)):
            o = rt.WavefrontOptics(wavelengths_nm=[550.0], pixel_size_deg=2 / 60, psf_size_px=3, stiles_crawford=sc)
            assert o.stiles_crawford_rho == rho and o.fixed_psf_size_px == 3
        on = rt.WavefrontOptics(wavelengths_nm=[550.0], pixel_size_deg=2 / 60, psf_size_px=5, stiles_crawford=True)
        assert on.stiles_crawford_rho == rt.optics.wavefront_optics.STILES_CRAWFORD_RHO_PER_MM2
        assert rt.WavefrontOptics(wavelengths_nm=[550.0], pixel_size_deg=2 / 60, psf_size_px=np.int64(5)).psf_size_px


class TestCroppedInverse:
    """``irfft2_cropped``: the inverse 2-D real FFT of the part the caller keeps (the reference is torch's own
    ``irfft2`` cropped; the DC shift is the analytic result that a constant ``c·Hp·Wp`` at frequency 0 adds ``c``)."""

    @pytest.mark.parametrize("shape,keep", [((7, 12), (5, 9)), ((8, 9), (8, 9)), ((6, 10), (1, 1))])
    def test_equals_the_cropped_full_inverse(self, shape, keep):
        g = torch.Generator().manual_seed(0)
        x = torch.randn(2, 3, *shape, generator=g, dtype=torch.float64)
        spec = torch.fft.rfft2(x)
        ref = torch.fft.irfft2(spec, s=shape)[..., : keep[0], : keep[1]]
        got = irfft2_cropped(spec, shape, keep)
        assert got.shape == ref.shape
        assert torch.allclose(got, ref, atol=1e-13)  # float64 round-off of two transforms

    def test_constant_added_at_frequency_zero(self):
        g = torch.Generator().manual_seed(1)
        x = torch.randn(2, 4, 6, 8, generator=g, dtype=torch.float64)
        c = torch.tensor([[1.5, -2.0, 0.0, 3.0], [0.5, 0.25, -1.0, 7.0]], dtype=torch.float64)
        got = irfft2_cropped(torch.fft.rfft2(x), (6, 8), (5, 7), constant=c)
        assert torch.allclose(got, x[..., :5, :7] + c[..., None, None], atol=1e-13)

    def test_gradcheck(self):
        x = torch.randn(1, 2, 5, 6, dtype=torch.float64, requires_grad=True)
        c = torch.randn(1, 2, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(
            lambda a, b: irfft2_cropped(torch.fft.rfft2(a), (5, 6), (4, 3), constant=b), (x, c)
        )

    def test_bad_sizes(self):
        spec = torch.fft.rfft2(torch.zeros(1, 6, 8))
        with pytest.raises(ValueError, match="out_size"):
            irfft2_cropped(spec, (6, 8), (7, 8))
        with pytest.raises(ValueError, match="padded_size"):
            irfft2_cropped(spec, (5, 8), (5, 8))


def test_psf_arguments_checked_for_every_psf_path(human):
    # WavefrontOptics.psf_for and RandomEye.psf_for share these checks (psf_arguments): clear errors naming the
    # argument, and the normal form (zero-padded coefficients, the layer's own defocus when None)
    z = torch.zeros(2, 6, dtype=torch.float64)
    zz, d, pupils = human.psf_arguments(z)
    assert zz.shape == (2, human.zernike_um.shape[-1]) and bool((zz == 0).all()) and pupils is None
    assert torch.equal(d, human.defocus_diopters)
    with pytest.raises(ValueError, match="defocus_diopters must be a scalar or"):
        human.psf_for(z, defocus_diopters=torch.zeros(3))
    with pytest.raises(ValueError, match="pupil_diameter_mm must be a scalar or"):
        human.psf_for(z, pupil_diameter_mm=torch.full((3,), 2.0))
    with pytest.raises(ValueError, match="pupil_diameter_mm must be <="):
        human.psf_for(z, pupil_diameter_mm=human.pupil_diameter_mm + 1.0)
    with pytest.raises(ValueError, match="coefficients"):
        human.psf_for(torch.zeros(2, 200, dtype=torch.float64))
