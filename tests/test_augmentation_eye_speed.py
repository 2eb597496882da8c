"""The fast PSF path of RandomEye (issue #18 §3): exact pixel integration on coarser per-wavelength grids.

References used below: analytic pixel means of cosines (the integral of cos over a pixel is cos times sinc); the
existing, tested PSF code (``psf_from_pupil``, ``wavefront_psf``, ``WavefrontOptics.psf_for``); an independent
spectral implementation of the exact pixel integral (FFT of the Nyquist-sampled PSF times the pixel's sinc transfer
function, sampled at the pixel centres); the example's configuration for the accuracy in Poisson SDs.
"""

import importlib.util
import math
from pathlib import Path

import pytest
import torch

import retinatorch as rt
from retinatorch.augmentation import RandomEye, RandomEyeDefaults
from retinatorch.optics.wavefront import (
    area_integration_matrix,
    psf_from_pupil,
    pupil_sampling,
    pupil_window,
    window_intensity,
)

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "06_train_through_front_end.py"
F64 = torch.float64


def tiny_eye(**kw):
    """Two wavelengths, 7-px support, 42- and 35-sample fast grids: small enough for gradcheck."""
    kw = {
        "wavelengths_nm": [500.0, 600.0],
        "pixel_size_deg": 2 / 60,
        "psf_radius_factor": 1.0,
        "coefficient_clip_sd": 0.3,
        "defocus_range_diopters": (-0.1, 0.1),
        "astigmatism_range_um": (0.0, 0.0),
        **kw,
    }
    return RandomEye(**kw)


def spectral_area_psf(fine: torch.Tensor, k: int, s: int) -> torch.Tensor:
    """The exact pixel integral of Nyquist-sampled fine PSFs ``(..., sK, sK)`` (s odd): the fine spectrum times the
    pixel's transfer function sinc(f a) in each axis, back to space, sampled at the pixel centres; normalised."""
    n = fine.shape[-1]
    h = torch.sinc(torch.fft.fftfreq(n, d=1.0 / s, dtype=F64))  # f in cycles per pixel
    y = torch.fft.ifft2(torch.fft.fft2(fine) * h[:, None] * h[None, :]).real[..., (s - 1) // 2 :: s, (s - 1) // 2 :: s]
    return y / y.sum(dim=(-2, -1), keepdim=True)


class TestBuildingBlocks:
    @pytest.mark.parametrize("n", [64, 63])
    def test_window_intensity_is_psf_from_pupil(self, n):
        # the dense window holds the same pupil samples as pupil_sampling's N×N grid (odd and even N); the window's
        # offset in the grid is a phase of the field only: float64 round-off (measured 3e-15)
        g = torch.Generator().manual_seed(0)
        z = 0.01 * torch.randn(3, 15, generator=g, dtype=F64)
        d = torch.tensor([0.1, -0.2, 0.3], dtype=F64)
        pupils = torch.tensor([2.5, 3.0, 2.0], dtype=F64)
        kw = dict(wavelengths_nm=[450.0, 600.0], num_samples=n, sample_spacing_arcmin=0.5)
        kw.update(measured_pupil_diameter_mm=3.0, pupil_diameter_mm=3.0)
        grid = pupil_sampling(15, check_nyquist=False, **kw)
        window = pupil_window(15, **kw)
        common = dict(measured_pupil_diameter_mm=3.0, defocus_diopters=d, stiles_crawford_rho_per_mm2=0.041)
        ref = psf_from_pupil(z, grid, normalize=False, aperture_diameter_mm=pupils, **common)
        got = window_intensity(z, window, aperture_diameter_mm=pupils, **common)
        torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12 * float(ref.max()))

    @pytest.mark.parametrize("n, k", [(45, 9), (36, 9), (50, 9), (21, 7)])
    def test_area_integration_is_exact_for_band_limited_fields(self, n, k):
        # analytic: the mean over a pixel of side a (centred at x) of cos(2π f t) is cos(2π f x) sinc(f a); any
        # cosine below the grid's Nyquist frequency, whole samples per pixel (odd, even) or not
        a = n / k  # pixel side in samples
        x = n // 2 + (torch.arange(k, dtype=F64) - k // 2) * a  # pixel centres, PSF centre on sample N // 2
        j = torch.arange(n, dtype=F64)
        m = area_integration_matrix(n, k)
        for fx, fy, phase in ((0, 0, 0.0), (3, 1, 0.3), (n // 2 - 1, 5, 1.1), (7, n // 2 - 2, -0.4)):
            g = torch.cos(2 * math.pi * fy * j / n + phase)[:, None] * torch.cos(2 * math.pi * fx * j / n)[None, :]
            ref = (torch.cos(2 * math.pi * fy * x / n + phase) * torch.sinc(torch.tensor(fy * a / n, dtype=F64)))[
                :, None
            ] * (torch.cos(2 * math.pi * fx * x / n) * torch.sinc(torch.tensor(fx * a / n, dtype=F64)))[None, :]
            torch.testing.assert_close(m @ g @ m.T, ref, rtol=0, atol=1e-12)  # float64 round-off

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="psf_size_px must be odd"):
            area_integration_matrix(40, 8)
        with pytest.raises(ValueError, match="aliases"):  # the pupil does not fit in the pupil plane
            pupil_window(
                15,
                wavelengths_nm=[500.0],
                num_samples=12,
                sample_spacing_arcmin=1.0,
                measured_pupil_diameter_mm=3.0,
                pupil_diameter_mm=3.0,
            )


class TestFastPSF:
    def test_exact_pixel_integral_at_the_nyquist_rate(self):
        # psf_spacing_ratio = 0.5 samples each wavelength at or above its Nyquist rate: its pixel PSFs are the exact
        # pixel integrals, whatever the grid. Independent reference: wavefront_psf on the optics' plan, integrated
        # spectrally (spectral_area_psf). float64 round-off over the FFTs (measured 1e-15 of the peak).
        eye = RandomEye(
            RandomEyeDefaults(psf_spacing_ratio=0.5),
            wavelengths_nm=[450.0, 550.0, 650.0],
            pixel_size_deg=2 / 60,
            psf_radius_factor=2.0,
        )
        o = eye.optics
        z = eye.mean_um[None].clone()
        got = eye.psf_for(z, defocus_diopters=0.2)
        assert eye.psf_fine_samples() != (o.num_fine_samples,) * 3  # its own grids, not the plan's
        k, s = o.psf_size_px, o.oversampling
        kw = dict(wavelengths_nm=o.wavelengths_nm, measured_pupil_diameter_mm=3.0, pupil_diameter_mm=3.0)

        def fine(s):
            return rt.wavefront_psf(
                z[0], num_samples=s * k, sample_spacing_arcmin=o.pixel_size_deg * 60 / s, defocus_diopters=0.2, **kw
            )

        exact = spectral_area_psf(fine(s), k, s)
        torch.testing.assert_close(got[0], exact, rtol=0, atol=1e-12)
        eye.psf_spacing_ratio = 0.4  # a finer grid: the same integrals
        torch.testing.assert_close(eye.psf_for(z, defocus_diopters=0.2), got, rtol=0, atol=1e-12)
        # the block sums of the path before (psf_spacing_ratio None = WavefrontOptics.psf_for) are a Riemann sum of
        # the same integral: their error falls as 1/s² (9 per tripling of s; > 4 asserted)
        block = lambda s: fine(s).reshape(3, k, s, k, s).sum(dim=(-3, -1))  # noqa: E731
        torch.testing.assert_close(block(s), o.psf_for(z, defocus_diopters=0.2)[0], rtol=1e-12, atol=1e-15)
        e1, e3 = ((block(t) - exact).abs().max() for t in (s, 3 * s))
        assert float(e1 / e3) > 4

    def test_none_is_the_path_before(self):
        # psf_spacing_ratio None (or point-sampling optics): WavefrontOptics.psf_for, bit for bit
        p = tiny_eye().generate_parameters(3, torch.Generator().manual_seed(1))
        args = (p["zernike_um"],)
        kw = dict(defocus_diopters=p["defocus_diopters"], pupil_diameter_mm=torch.tensor([2.5, 3.0, 2.8], dtype=F64))
        exact = tiny_eye(params=RandomEyeDefaults(psf_spacing_ratio=None))
        assert exact.psf_fine_samples() is None
        assert torch.equal(exact.psf_for(*args, **kw), exact.optics.psf_for(*args, **kw))
        point = tiny_eye(psf_sampling="point")
        assert point.psf_fine_samples() is None
        assert torch.equal(point.psf_for(*args, **kw), point.optics.psf_for(*args, **kw))
        fast = tiny_eye()
        assert fast.psf_spacing_ratio == RandomEyeDefaults().psf_spacing_ratio == 0.6

    def test_gradcheck(self):
        # first derivatives in float64 (the custom backward of window_intensity included) against finite differences
        eye = tiny_eye()
        z = eye.mean_um[None].clone().requires_grad_(True)
        d = torch.tensor([0.05], dtype=F64, requires_grad=True)
        pupil = torch.tensor([2.6], dtype=F64)
        f = lambda z, d: eye.psf_for(z, defocus_diopters=d, pupil_diameter_mm=pupil)  # noqa: E731
        assert torch.autograd.gradcheck(f, (z, d), eps=1e-6, atol=1e-7, rtol=1e-4)

    def test_batched_equals_per_sample_and_float32(self):
        eye = tiny_eye(pupil_range_mm=(2.0, 3.0))
        p = eye.generate_parameters(4, torch.Generator().manual_seed(2))
        kw = lambda sl: dict(defocus_diopters=p["defocus_diopters"][sl], pupil_diameter_mm=p["pupil_diameter_mm"][sl])  # noqa: E731
        batch = eye.psf_for(p["zernike_um"], **kw(slice(None)))
        for i in range(4):
            one = eye.psf_for(p["zernike_um"][i : i + 1], **kw(slice(i, i + 1)))
            torch.testing.assert_close(one[0], batch[i], rtol=0, atol=1e-15)  # float64 round-off
        f32 = eye.psf_for(p["zernike_um"], dtype=torch.float32, **kw(slice(None)))
        assert f32.dtype == torch.float32
        # float32 FFTs and matrix products: ~1e-6 of the peak (measured 2e-7)
        torch.testing.assert_close(f32.double(), batch, rtol=0, atol=1e-5 * float(batch.max()))
        assert bool((batch >= 0).all()) and torch.allclose(batch.sum(dim=(-2, -1)), torch.ones(4, 2, dtype=F64))

    def test_gradient_reaches_a_learnable_defocus(self):
        # as in examples/06: a learnable offset added to the drawn defocus; its gradient through the fast PSFs
        # agrees with the path before's (both differentiate a pixel integral of the same PSF; the gradients differ by
        # the quadrature error, about 1% here, 5% allowed)
        x = torch.rand(2, 2, 12, 12, generator=torch.Generator().manual_seed(3), dtype=F64) * 1e15
        grads = []
        for ratio in (0.6, None):
            eye = tiny_eye(params=RandomEyeDefaults(psf_spacing_ratio=ratio))
            p = eye.generate_parameters(2, torch.Generator().manual_seed(4))
            offset = torch.tensor(0.3, dtype=F64, requires_grad=True)
            p["defocus_diopters"] = p["defocus_diopters"] + offset
            (eye(x, params=p) * x).sum().backward()
            grads.append(offset.grad)
        assert bool(torch.isfinite(grads[0])) and float(grads[0].abs()) > 0
        torch.testing.assert_close(grads[0], grads[1], rtol=5e-2, atol=0)

    def test_an_eye_too_blurred_for_the_support_raises(self):
        eye = tiny_eye()
        with pytest.raises(ValueError, match="under-sampled"):
            eye.psf_for(eye.mean_um[None], defocus_diopters=8.0)
        with pytest.raises(ValueError, match="pupil_diameter_mm must be <="):
            eye.psf_for(eye.mean_um[None], pupil_diameter_mm=3.5)

    @pytest.mark.parametrize("bad", [0.0, 1.0, -0.2, 1.5, float("nan")])
    def test_bad_ratio(self, bad):
        with pytest.raises(ValueError, match="psf_spacing_ratio"):
            tiny_eye(psf_spacing_ratio=bad)

    @pytest.mark.parametrize("bad", ["0.5", True, [0.5]])
    def test_bad_ratio_type(self, bad):
        with pytest.raises(TypeError, match="psf_spacing_ratio"):
            tiny_eye(psf_spacing_ratio=bad)


class TestDerivedState:
    def test_load_state_dict_from_a_twin_and_an_in_place_edit(self):
        # the fast path's windows and matrices derive from the optics' wavelengths (and plan): rebuilt after a load
        # from a twin on another grid, and after an in-place edit
        z = tiny_eye().mean_um[None].clone()
        a = tiny_eye()
        a.psf_for(z)  # the tables are built (and cached) for 500, 600 nm
        twin = tiny_eye(wavelengths_nm=[520.0, 640.0])
        a.load_state_dict(twin.state_dict())
        torch.testing.assert_close(a.psf_for(z), twin.psf_for(z), rtol=0, atol=0)
        with torch.no_grad():
            a.optics.wavelengths_nm.copy_(torch.tensor([500.0, 600.0], dtype=F64))
        torch.testing.assert_close(a.psf_for(z), tiny_eye().psf_for(z), rtol=0, atol=0)


class TestAccuracyInTheExample:
    def test_excitations_in_poisson_sds(self):
        # the example's configuration (7 wavelengths, 2 arcmin pixels, 35-px support, pupils 2-3 mm, ~250 R* per L
        # cone): on dead leaves, a black/white slanted edge and a fine checkerboard, the default's excitations are
        # within 0.05 Poisson SD of the exact pixel integral's (benchmarks/training_step.py: at most 0.042 SD over 61
        # images and 16 eyes), closer to it than the path before's (whose own error is a Riemann sum's)
        spec = importlib.util.spec_from_file_location("train_example", EXAMPLE)
        ex = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(ex)
        # the example's stages, built here without its MosaicToImage (4 s to build): its own eye arguments
        wl = torch.tensor(ex.WAVELENGTHS_NM, dtype=F64)
        display = rt.DisplayToSpectral("natural", wavelengths_nm=wl, mean_luminance_cd_m2=ex.MEAN_LUMINANCE_CD_M2)
        eye = RandomEye(wavelengths_nm=wl, pixel_size_deg=ex.PIXEL_DEG, **ex.EYE_KWARGS)
        size = ex.IMAGE_PX
        mosaic = rt.ConeMosaic.generate(size_deg=0.85 * size * ex.PIXEL_DEG, seed=0)
        sampler = rt.ConeMosaicSampling(
            mosaic,
            wavelengths_nm=wl,
            pixel_size_deg=ex.PIXEL_DEG,
            image_size=(size, size),
            integration_time_s=ex.INTEGRATION_TIME_S,
            allow_negative_irradiance=True,
        )
        optics = eye.optics
        assert optics.psf_size_px == 35 and optics.num_fine_samples == 315  # the example's plan
        images = torch.cat(
            [
                rt.scene.dead_leaves(size, batch_size=2, generator=torch.Generator().manual_seed(5)),
                rt.scene.to_rgb(rt.scene.slanted_edge(size, low=0.0, high=1.0)),
                rt.scene.to_rgb(rt.scene.checkerboard(size, check_size_px=2)),
            ]
        )
        rad = display(images)
        n = rad.shape[0]
        p = eye.generate_parameters(2, torch.Generator().manual_seed(6))
        p["pupil_diameter_mm"][0] = 3.0  # the largest pupil, whose highest frequencies alias at 0.6 (smaller ones not)
        worst = {}
        for e in range(2):
            for extra in (0.0, 0.6):
                pupil = p["pupil_diameter_mm"][e : e + 1]
                kw = dict(defocus_diopters=p["defocus_diopters"][e : e + 1] + extra, pupil_diameter_mm=pupil)
                exc = {}
                for ratio in (0.5, 0.6, None):
                    eye.psf_spacing_ratio = ratio
                    psf = eye.psf_for(p["zernike_um"][e : e + 1], **kw).expand(n, -1, -1, -1)
                    exc[ratio] = sampler.mean_excitations(optics.apply_psf(rad, psf, pupil_diameter_mm=pupil.expand(n)))
                for ratio in (0.6, None):
                    z = rt.excitation_errors(exc[ratio], exc[0.5], sampler.cone_types).z
                    worst[ratio] = torch.maximum(worst.get(ratio, z), z)
        assert float(worst[0.6].max()) < 0.05  # measured 0.0085 (the path before: 0.100)
        assert float(worst[0.6].max()) < float(worst[None].max())
