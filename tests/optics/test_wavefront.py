import math

import numpy as np
import pytest
import torch

import retinatorch as rt
from retinatorch.optics.wavefront import ARCMIN_PER_RADIAN

WL550 = torch.tensor([550.0], dtype=torch.float64)


def radial_profile(psf, spacing):
    n = psf.shape[-1]
    c = n // 2
    yy, xx = np.mgrid[:n, :n]
    r = np.hypot(yy - c, xx - c) * spacing
    return r, psf


def dl_psf(p_mm=3.0, n=512, spacing=0.05, wl=WL550):
    return rt.wavefront_psf(
        torch.zeros(15, dtype=torch.float64),
        wavelengths_nm=wl,
        measured_pupil_diameter_mm=p_mm,
        pupil_diameter_mm=p_mm,
        num_samples=n,
        sample_spacing_arcmin=spacing,
        lca=False,
    )


class TestAiry:
    def test_first_zero_and_encircled_energy(self):
        # Airy pattern: first zero at 1.22 λ/D; 83.8% of the energy inside it (Born & Wolf §8.5.2).
        spacing = 0.04
        psf = dl_psf(3.0, 512, spacing)[0].numpy()
        first_zero = 1.22 * 550e-6 / 3.0 * ARCMIN_PER_RADIAN  # 0.769 arcmin
        c = psf.shape[0] // 2
        row = psf[c, c:]
        i_min = int(np.argmin(row[: int(1.5 * first_zero / spacing)]))
        assert abs(i_min * spacing - first_zero) <= spacing  # sampled: within one sample
        r, _ = radial_profile(psf, spacing)
        ee = psf[r <= first_zero].sum()
        # pixel discretisation of the disk boundary (±half a sample in radius): ±1%
        assert abs(ee - 0.838) < 0.01

    def test_profile_vs_bessel(self):
        # [2 J1(x)/x]^2, x = π D θ / λ: compare along a row inside the first ring (1% of the peak)
        special = pytest.importorskip("scipy.special")
        spacing = 0.04
        psf = dl_psf(3.0, 512, spacing)[0].numpy()
        c = psf.shape[0] // 2
        theta = np.arange(1, 40) * spacing / ARCMIN_PER_RADIAN
        x = np.pi * 3.0 * theta / 550e-6
        airy = (2 * special.j1(x) / x) ** 2
        np.testing.assert_allclose(psf[c, c + 1 : c + 40] / psf[c, c], airy, atol=0.01)

    def test_mtf_vs_analytic(self):
        # diffraction-limited MTF: (2/π)(acos ν − ν√(1−ν²)), ν = f λ / D (Goodman eq. 6-32)
        spacing, n = 0.05, 512
        psf = dl_psf(3.0, n, spacing)[0]
        otf = torch.fft.fft2(torch.fft.ifftshift(psf)).abs()
        f_cpr = torch.arange(n // 2) / (n * spacing / ARCMIN_PER_RADIAN)  # cycles per radian
        nu = (f_cpr * 550e-6 / 3.0).numpy()
        ours = otf[0, : n // 2].numpy()
        keep = nu < 0.98
        ref = (2 / np.pi) * (np.arccos(nu[keep]) - nu[keep] * np.sqrt(1 - nu[keep] ** 2))
        # pupil sampled on a square grid (about 70 samples across): 1% absolute
        np.testing.assert_allclose(ours[keep], ref, atol=0.01)
        assert ours[nu > 1.02].max() < 1e-6  # cut-off at D/λ

    def test_energy_and_dtype(self):
        psf = dl_psf(2.0, 128, 0.1, wl=torch.tensor([450.0, 650.0], dtype=torch.float32))
        assert psf.dtype == torch.float64  # coefficients were float64
        torch.testing.assert_close(psf.sum(dim=(-2, -1)), torch.ones(2, dtype=torch.float64))
        psf32 = rt.wavefront_psf(
            torch.zeros(6),
            wavelengths_nm=[550.0],
            measured_pupil_diameter_mm=3,
            pupil_diameter_mm=3,
            num_samples=64,
            sample_spacing_arcmin=0.2,
        )
        assert psf32.dtype == torch.float32 and abs(float(psf32.sum()) - 1) < 1e-5


class TestAberrations:
    def test_marechal(self):
        # Maréchal: Strehl ≈ exp(−(2πσ/λ)²) for small RMS σ (unit-RMS Zernikes: σ = |c|);
        # the next term is O((2πσ/λ)^4) ≈ 1e-3 here.
        spacing, n = 0.05, 256
        ref = dl_psf(3.0, n, spacing)[0].max()
        for j, c in ((7, 0.02), (12, 0.015), (5, 0.02)):
            z = torch.zeros(15, dtype=torch.float64)
            z[j] = c
            psf = rt.wavefront_psf(
                z,
                wavelengths_nm=WL550,
                measured_pupil_diameter_mm=3,
                pupil_diameter_mm=3,
                num_samples=n,
                sample_spacing_arcmin=spacing,
                lca=False,
            )
            strehl = float(psf.max() / ref)
            phi2 = (2 * math.pi * c / 0.55) ** 2
            assert abs(strehl - math.exp(-phi2)) < 0.6 * phi2**2 + 2e-3, (j, strehl, math.exp(-phi2))

    def test_lca_equals_defocus(self):
        # LCA at 450 nm is exactly defocus of −LCA(450) diopters added to c4 (over the measured pupil)
        kw = dict(measured_pupil_diameter_mm=3, pupil_diameter_mm=3, num_samples=128, sample_spacing_arcmin=0.15)
        with_lca = rt.wavefront_psf(torch.zeros(15), wavelengths_nm=[450.0], lca=True, **kw)
        d = -float(rt.lca_diopters(torch.tensor([450.0])))
        manual = rt.wavefront_psf(torch.zeros(15), wavelengths_nm=[450.0], lca=False, defocus_diopters=d, **kw)
        torch.testing.assert_close(with_lca, manual, rtol=1e-5, atol=1e-9)

    def test_defocus_sign_symmetric_psf(self):
        # pure defocus gives a rotationally symmetric PSF whose shape does not depend on the sign
        kw = dict(
            wavelengths_nm=WL550,
            measured_pupil_diameter_mm=3,
            pupil_diameter_mm=3,
            num_samples=129,
            sample_spacing_arcmin=0.2,
            lca=False,
        )
        a = rt.wavefront_psf(torch.zeros(5, dtype=torch.float64), defocus_diopters=0.5, **kw)
        b = rt.wavefront_psf(torch.zeros(5, dtype=torch.float64), defocus_diopters=-0.5, **kw)
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-12)
        torch.testing.assert_close(a, a.transpose(-1, -2), rtol=1e-8, atol=1e-12)

    def test_calc_pupil_smaller(self):
        # a 2 mm calculation pupil inside 6 mm measured data: broader core than the 6 mm pupil
        z = torch.zeros(15)
        kw = dict(
            wavelengths_nm=WL550, measured_pupil_diameter_mm=6, num_samples=256, sample_spacing_arcmin=0.05, lca=False
        )
        p2 = rt.wavefront_psf(z, pupil_diameter_mm=2, **kw)
        p6 = rt.wavefront_psf(z, pupil_diameter_mm=6, **kw)
        assert float(p6.max()) > 5 * float(p2.max())

    def test_stiles_crawford_broadens(self):
        kw = dict(
            wavelengths_nm=WL550,
            measured_pupil_diameter_mm=7.5,
            pupil_diameter_mm=7.5,
            num_samples=256,
            sample_spacing_arcmin=0.03,
            lca=False,
        )
        plain = rt.wavefront_psf(torch.zeros(15), **kw)
        sc = rt.wavefront_psf(torch.zeros(15), stiles_crawford=True, **kw)
        assert float(sc.max()) < float(plain.max())  # apodisation lowers the peak of a perfect PSF

    def test_vs_hcipy_psf(self):
        # peer library: hcipy Fraunhofer propagation of a circular pupil with defocus + spherical
        # aberration (rotationally symmetric: no orientation convention involved); ±2% of the peak.
        hcipy = pytest.importorskip("hcipy")
        c4, c12, lam_um, d_mm = 0.08, 0.05, 0.55, 3.0
        q, n_airy = 4, 12
        pupil_grid = hcipy.make_pupil_grid(256, 1.0)
        aperture = hcipy.evaluate_supersampled(hcipy.make_circular_aperture(1.0), pupil_grid, 4)
        r = np.hypot(pupil_grid.x, pupil_grid.y) / 0.5
        wfe = c4 * np.sqrt(3) * (2 * r**2 - 1) + c12 * np.sqrt(5) * (6 * r**4 - 6 * r**2 + 1)
        field = hcipy.Field(aperture * np.exp(-2j * np.pi * wfe / lam_um), pupil_grid)
        n_ref = 2 * q * n_airy + 1  # odd: a sample at the optical axis
        focal_grid = hcipy.make_uniform_grid([n_ref, n_ref], n_ref / q)  # in λ/D (D = 1, λ = 1)
        prop = hcipy.FraunhoferPropagator(pupil_grid, focal_grid)
        ref = np.asarray(prop(hcipy.Wavefront(field, 1.0)).power).reshape(focal_grid.shape)
        spacing = lam_um * 1e-3 / d_mm / q * ARCMIN_PER_RADIAN  # λ/(qD) in arcmin
        z = torch.zeros(13, dtype=torch.float64)
        z[4], z[12] = c4, c12
        ours = rt.wavefront_psf(
            z,
            wavelengths_nm=WL550,
            measured_pupil_diameter_mm=d_mm,
            pupil_diameter_mm=d_mm,
            num_samples=512,
            sample_spacing_arcmin=spacing,
            lca=False,
        )[0].numpy()
        c = ours.shape[0] // 2
        crop = ours[c - n_ref // 2 : c + n_ref // 2 + 1, c - n_ref // 2 : c + n_ref // 2 + 1]
        # both sample the pupil differently (hcipy 256 px with 4x supersampled edge, ours ~100 px with a
        # hard edge): agreement to 1% of the peak
        assert np.abs(crop / crop.max() - ref / ref.max()).max() < 0.01


class TestIsetbioConvention:
    def test_matches_isetbio_restatement(self):
        # Independent numpy re-statement of ISETBio's wvfComputePupilFunction + wvfComputePSF with its
        # defaults (201 samples, 16.212 mm pupil plane at the 550 nm measurement wavelength, meshgrid +
        # flipped y, aperture cut at the calc pupil, LCA added to c4): float64 round-off agreement.
        n, plane_mm, meas = 201, 16.212, 550.0
        z = np.zeros(15)
        z[3], z[6], z[7], z[4] = 0.05, 0.04, -0.03, 0.1  # oblique astig, trefoil, coma, defocus
        wave = np.array([450.0, 550.0, 650.0])
        f = lambda w: 1.8859 - 0.63346 / (0.001 * w - 0.2141)  # noqa: E731
        ref = []
        for lam in wave:
            size = plane_mm * lam / meas
            pos = (np.arange(1, n + 1) - (n // 2 + 1)) * (size / n)
            xpos, ypos = np.meshgrid(pos, pos)
            ypos = ypos[::-1, :]
            rho = np.hypot(xpos, ypos) / 1.5
            th = np.arctan2(ypos, xpos)
            c = z.copy()
            c[4] += -(f(lam) - f(meas)) * 9 / (16 * np.sqrt(3))
            w = (
                c[3] * np.sqrt(6) * rho**2 * np.sin(2 * th)
                + c[4] * np.sqrt(3) * (2 * rho**2 - 1)
                + c[6] * np.sqrt(8) * rho**3 * np.sin(3 * th)
                + c[7] * np.sqrt(8) * (3 * rho**3 - 2 * rho) * np.sin(th)
            )
            pf = np.exp(-1j * 2 * np.pi * w / (lam / 1000))
            pf[rho > 1] = 0
            amp = np.fft.fft2(pf)
            psf = np.real(np.fft.fftshift(amp * np.conj(amp)))
            ref.append(psf / psf.sum())
        spacing = meas * 1e-6 / plane_mm * ARCMIN_PER_RADIAN
        ours = rt.wavefront_psf(
            torch.as_tensor(z),
            wavelengths_nm=torch.as_tensor(wave),
            measured_pupil_diameter_mm=3,
            pupil_diameter_mm=3,
            num_samples=n,
            sample_spacing_arcmin=spacing,
            lca=True,
            check_sampling=False,
        )
        np.testing.assert_allclose(ours.numpy(), np.stack(ref), rtol=1e-9, atol=1e-14)


class TestSamplingChecks:
    def test_nyquist_error(self):
        with pytest.raises(ValueError, match=r"must be <= λ/\(2p\)"):
            rt.wavefront_psf(
                torch.zeros(15),
                wavelengths_nm=[400.0],
                measured_pupil_diameter_mm=8,
                pupil_diameter_mm=8,
                num_samples=256,
                sample_spacing_arcmin=0.2,
            )

    def test_undersampled_defocus_error(self):
        with pytest.raises(ValueError, match="pupil is under-sampled.*increase num_samples"):
            rt.wavefront_psf(
                torch.zeros(15),
                wavelengths_nm=[550.0],
                measured_pupil_diameter_mm=8,
                pupil_diameter_mm=8,
                num_samples=256,
                sample_spacing_arcmin=0.05,
                defocus_diopters=10,
            )

    def test_calc_pupil_larger_than_measured(self):
        with pytest.raises(ValueError, match="must not exceed measured_pupil_diameter_mm"):
            rt.wavefront_psf(
                torch.zeros(15),
                wavelengths_nm=[550.0],
                measured_pupil_diameter_mm=3,
                pupil_diameter_mm=4,
                num_samples=64,
                sample_spacing_arcmin=0.1,
            )

    def test_bad_coefficients(self):
        with pytest.raises(ValueError, match="finite"):
            rt.wavefront_psf(
                torch.tensor([0.0, float("nan")]),
                wavelengths_nm=[550.0],
                measured_pupil_diameter_mm=3,
                pupil_diameter_mm=3,
                num_samples=64,
                sample_spacing_arcmin=0.1,
            )
        with pytest.raises(ValueError, match=r"\(J,\) or \(B, J\)"):
            rt.wavefront_psf(
                torch.zeros(2, 2, 2),
                wavelengths_nm=[550.0],
                measured_pupil_diameter_mm=3,
                pupil_diameter_mm=3,
                num_samples=64,
                sample_spacing_arcmin=0.1,
            )


class TestBatchAndGradients:
    def test_batched_equals_per_sample(self):
        g = torch.Generator().manual_seed(0)
        z = 0.05 * torch.randn(3, 10, generator=g, dtype=torch.float64)
        kw = dict(
            wavelengths_nm=[500.0, 600.0],
            measured_pupil_diameter_mm=3,
            pupil_diameter_mm=2.5,
            num_samples=96,
            sample_spacing_arcmin=0.25,
        )
        batch = rt.wavefront_psf(z, **kw)
        assert batch.shape == (3, 2, 96, 96)
        for i in range(3):
            torch.testing.assert_close(batch[i], rt.wavefront_psf(z[i], **kw), rtol=1e-12, atol=1e-15)

    def test_float32_vs_float64(self):
        z = torch.zeros(15, dtype=torch.float64)
        z[4], z[7] = 0.1, 0.05
        kw = dict(
            wavelengths_nm=[450.0, 650.0],
            measured_pupil_diameter_mm=3,
            pupil_diameter_mm=3,
            num_samples=128,
            sample_spacing_arcmin=0.2,
        )
        a = rt.wavefront_psf(z, **kw)
        b = rt.wavefront_psf(z.float(), **kw)
        # float32 phases of a few radians and a 128² FFT: 1e-5 of the peak
        assert float((a - b.double()).abs().max()) < 1e-5 * float(a.max())

    def test_gradcheck(self):
        z = (0.05 * torch.randn(6, dtype=torch.float64)).requires_grad_(True)
        f = lambda c: rt.wavefront_psf(  # noqa: E731
            c,
            wavelengths_nm=[550.0],
            measured_pupil_diameter_mm=3,
            pupil_diameter_mm=3,
            num_samples=16,
            sample_spacing_arcmin=0.3,
            lca=False,
        )
        assert torch.autograd.gradcheck(f, (z,))

    @pytest.mark.parametrize(
        "pupil,defocus,wl,n,spacing",
        [
            (1.0, 10.0, 380.0, 96, 0.6),
            (1.0, -10.0, 780.0, 96, 0.6),
            (8.0, 0.0, 380.0, 800, 0.08),
            (3.0, 10.0, 380.0, 1024, 0.2),
        ],
    )
    def test_extremes_float32(self, pupil, defocus, wl, n, spacing):
        z = torch.zeros(15, dtype=torch.float32, requires_grad=True)
        psf = rt.wavefront_psf(
            z,
            wavelengths_nm=[wl],
            measured_pupil_diameter_mm=pupil,
            pupil_diameter_mm=pupil,
            num_samples=n,
            sample_spacing_arcmin=spacing,
            defocus_diopters=defocus,
        )
        assert torch.isfinite(psf).all() and abs(float(psf.detach().sum()) - 1) < 1e-4
        (psf**2).sum().backward()
        assert torch.isfinite(z.grad).all()

    def test_8mm_10d_needs_and_gets_many_samples(self):
        # 10 D over 8 mm blurs over ±137 arcmin; at 780 nm Δθ <= 0.168 arcmin: N = 1800 suffices
        psf = rt.wavefront_psf(
            torch.zeros(15),
            wavelengths_nm=[780.0],
            measured_pupil_diameter_mm=8,
            pupil_diameter_mm=8,
            num_samples=1800,
            sample_spacing_arcmin=0.165,
            defocus_diopters=10.0,
            lca=False,
        )
        assert torch.isfinite(psf).all()
        # geometric blur disk radius p·D/2 = 0.04 rad = 137.5 arcmin holds nearly all the energy
        n = psf.shape[-1]
        yy, xx = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
        r = torch.hypot((yy - n // 2).double(), (xx - n // 2).double()) * 0.165
        assert float(psf[0][r <= 145].sum()) > 0.97
