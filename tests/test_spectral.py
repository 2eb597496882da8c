import numpy as np
import pytest
import torch

import retinatorch as rt
from retinatorch.constants import HC_J_NM

K_B = 1.380649e-23  # Boltzmann constant, J/K (exact, SI 2019)
H = 6.62607015e-34
C = 299792458.0


def planck_energy(wl_nm, t_k):
    """Planck's law, spectral radiance W/(sr m^2 nm)."""
    lam = wl_nm * 1e-9
    return 2 * H * C**2 / lam**5 / (np.exp(H * C / (lam * K_B * t_k)) - 1) * 1e-9


def planck_quanta(wl_nm, t_k):
    """Planck's law in photons/(s sr m^2 nm): 2c/λ^4 / (exp(hc/λkT) - 1)."""
    lam = wl_nm * 1e-9
    return 2 * C / lam**4 / (np.exp(H * C / (lam * K_B * t_k)) - 1) * 1e-9


class TestGrid:
    def test_inclusive(self):
        wl = rt.wavelengths_nm(400, 700, 10)
        assert wl.dtype == torch.float64 and wl.numel() == 31 and wl[-1] == 700

    def test_non_divisible_stop(self):
        assert rt.wavelengths_nm(400, 705, 10)[-1] == 700

    def test_bad(self):
        with pytest.raises(ValueError, match="step"):
            rt.wavelengths_nm(400, 700, 0)
        with pytest.raises(ValueError, match="stop"):
            rt.wavelengths_nm(700, 400, 10)

    def test_weights(self):
        assert torch.allclose(rt.wavelength_weights_nm(rt.wavelengths_nm(400, 700, 5)), torch.tensor(5.0).double())
        w = rt.wavelength_weights_nm(torch.tensor([400.0, 410.0, 430.0]))
        assert w.tolist() == [10.0, 15.0, 20.0]


class TestQuanta:
    def test_planck_round_trip(self):
        # Planck's law in energy and photon form are independent closed forms; the conversion links them.
        wl = rt.wavelengths_nm(380, 780, 1)
        e = torch.as_tensor(planck_energy(wl.numpy(), 5500.0))
        q = rt.energy_to_quanta(e, wl, dim=0)
        np.testing.assert_allclose(q.numpy(), planck_quanta(wl.numpy(), 5500.0), rtol=1e-12)
        torch.testing.assert_close(rt.quanta_to_energy(q, wl, dim=0), e, rtol=1e-14, atol=0)

    def test_planck_vs_colour(self):
        # colour-science's planckian radiator (peer library), compared in shape: its absolute scale
        # follows its own unit convention, and it uses the ITS-90 c2 = 1.4388e-2 m K instead of the
        # exact hc/k = 1.438777e-2 m K, a 1.6e-5 relative change of the exponent: rtol 1e-4.
        import colour

        sd = colour.sd_blackbody(5000, colour.SpectralShape(400, 700, 10))
        ours = planck_energy(sd.wavelengths, 5000.0)
        np.testing.assert_allclose(ours / ours.max(), sd.values / sd.values.max(), rtol=1e-4)

    def test_hc(self):
        assert abs(HC_J_NM - 1.98644586e-16) < 1e-24

    def test_dim_mismatch(self):
        with pytest.raises(ValueError, match="spectral axis"):
            rt.energy_to_quanta(torch.ones(2, 5, 3, 3), rt.wavelengths_nm(400, 700, 10))


class TestResample:
    def test_linear_exact(self):
        # a linear function is reproduced exactly by linear interpolation
        src = rt.wavelengths_nm(380, 780, 4)
        dst = rt.wavelengths_nm(400, 700, 1)
        out = rt.resample_spectra(2 * src + 1, src, dst)
        torch.testing.assert_close(out, 2 * dst + 1, rtol=1e-14, atol=1e-12)

    def test_matches_numpy(self):
        src = rt.wavelengths_nm(380, 780, 4)
        vals = torch.rand(3, src.numel(), dtype=torch.float64)
        dst = torch.tensor([390.5, 451.25, 779.0], dtype=torch.float64)
        out = rt.resample_spectra(vals, src, dst, dim=1)
        for i in range(3):
            np.testing.assert_allclose(out[i].numpy(), np.interp(dst.numpy(), src.numpy(), vals[i].numpy()), rtol=1e-13)

    def test_out_of_range(self):
        with pytest.raises(ValueError, match=r"inside the table's range \[400, 700\]"):
            rt.resample_spectra(torch.ones(31), rt.wavelengths_nm(400, 700, 10), rt.wavelengths_nm(380, 700, 10))

    def test_gradient(self):
        src = rt.wavelengths_nm(400, 700, 50)
        vals = torch.rand(src.numel(), dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda v: rt.resample_spectra(v, src, rt.wavelengths_nm(410, 690, 7)), (vals,))


class TestPhotometry:
    def test_monochromatic_555(self):
        # 1 W/(sr m^2) at 555 nm is 683 cd/m^2 by definition of the candela (V(555) = 1).
        wl = torch.tensor([554.0, 555.0, 556.0], dtype=torch.float64)
        e = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)  # Δλ = 1 nm
        q = rt.energy_to_quanta(e, wl, dim=0)
        assert abs(float(rt.luminance_cd_m2(q, wl, dim=0)) - 683.0) < 1e-9

    def test_xyz_vs_colour(self):
        # colour-science's sd_to_XYZ (integration, k = 683) on a 1 nm grid is the peer reference.
        import colour

        wl = rt.wavelengths_nm(360, 830, 1)  # the CMF table's full range: colour does not extrapolate then
        e = torch.as_tensor(planck_energy(wl.numpy(), 6500.0)) * 1e-3
        sd = colour.SpectralDistribution(dict(zip(wl.numpy(), e.numpy())))
        ref = colour.sd_to_XYZ(sd, k=683, method="Integration")
        q = rt.energy_to_quanta(e, wl, dim=0).reshape(1, -1, 1, 1)
        xyz = rt.radiance_to_xyz(q, wl).flatten()
        # colour's "Integration" differs from our Riemann sum by ~3e-6 (its own treatment of the
        # table ends); a wrong 683, Δλ or CMF would be off by far more than 1e-5.
        np.testing.assert_allclose(xyz.numpy(), ref, rtol=1e-5)
        assert abs(float(rt.luminance_cd_m2(q, wl).flatten()) - ref[1]) / ref[1] < 1e-5

    def test_srgb_transfer_vs_colour(self):
        import colour

        v = torch.linspace(0, 1, 257, dtype=torch.float64)
        np.testing.assert_allclose(rt.srgb_decode(v).numpy(), colour.models.eotf_sRGB(v.numpy()), atol=1e-12)
        torch.testing.assert_close(rt.srgb_encode(rt.srgb_decode(v)), v, rtol=0, atol=1e-12)


class TestDeviceAndDtype:
    """Results follow the data argument's dtype and device; the (small) grids may live anywhere."""

    @pytest.mark.parametrize("where", ["values", "grids", "both"])
    def test_resample_across_devices(self, device, where):
        # np.interp on the CPU is the reference (float64 summation order only: rtol 1e-13).
        src = rt.wavelengths_nm(380, 780, 4)
        dst = torch.tensor([390.5, 451.25, 600.0, 779.0], dtype=torch.float64)
        vals = torch.rand(3, src.numel(), dtype=torch.float64)
        v_dev = device if where in ("values", "both") else torch.device("cpu")
        g_dev = device if where in ("grids", "both") else torch.device("cpu")
        out = rt.resample_spectra(vals.to(v_dev), src.to(g_dev), dst.to(g_dev), dim=1)
        assert out.device.type == v_dev.type and out.dtype == torch.float64
        for i in range(3):
            np.testing.assert_allclose(
                out[i].cpu().numpy(), np.interp(dst.numpy(), src.numpy(), vals[i].numpy()), rtol=1e-13
            )

    @pytest.mark.parametrize("dtype", [torch.float16, torch.float32, torch.float64])
    def test_resample_follows_values_dtype(self, device, dtype):
        src = rt.wavelengths_nm(400, 700, 10)
        dst = torch.tensor([405.5, 512.25, 690.0], dtype=torch.float32)  # a float32 grid: exact in float32
        vals = torch.rand(2, src.numel(), dtype=torch.float64)
        out = rt.resample_spectra(vals.to(device, dtype), src, dst, dim=-1)
        assert out.dtype == dtype and out.device.type == device.type
        ref = np.stack([np.interp(dst.double().numpy(), src.numpy(), v) for v in vals.to(dtype).double().numpy()])
        # the result is rounded once or twice to the values' precision
        tol = {torch.float16: 2e-3, torch.float32: 1e-6, torch.float64: 1e-13}[dtype]
        np.testing.assert_allclose(out.double().cpu().numpy(), ref, rtol=tol, atol=tol)

    def test_resample_single_sample_table(self, device):
        out = rt.resample_spectra(
            torch.tensor([[2.0], [3.0]], device=device),
            torch.tensor([500.0]),
            torch.tensor([500.0, 500.0 + 1e-7], dtype=torch.float64),
            dim=1,
        )
        assert out.device.type == device.type and out.tolist() == [[2.0, 2.0], [3.0, 3.0]]

    def test_resample_errors(self):
        src = rt.wavelengths_nm(400, 700, 10)
        with pytest.raises(TypeError, match="values must be a floating-point tensor"):
            rt.resample_spectra(torch.ones(31, dtype=torch.int64), src, src)
        with pytest.raises(ValueError, match="dim must be in"):
            rt.resample_spectra(torch.ones(31), src, src, dim=1)
        with pytest.raises(ValueError, match="strictly increasing"):
            rt.resample_spectra(torch.ones(31), src.flip(0), src)
        with pytest.raises(ValueError, match="must have 31 samples along dim -1"):
            rt.resample_spectra(torch.ones(30), src, src)

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_quanta_follow_input(self, device, dtype):
        # λ/(hc) is formed in float64 and cast: float32 results are within one float32 rounding (rtol 2e-7).
        wl = rt.wavelengths_nm(400, 700, 10)
        e = torch.rand(2, wl.numel(), 3, 3, dtype=torch.float64)
        q = rt.energy_to_quanta(e.to(device, dtype), wl)
        assert q.dtype == dtype and q.device.type == device.type
        ref = e * (wl / HC_J_NM).reshape(1, -1, 1, 1)
        tol = 2e-7 if dtype == torch.float32 else 1e-15
        torch.testing.assert_close(q.cpu().double(), ref, rtol=tol, atol=0)
        back = rt.quanta_to_energy(q, wl.to(device))
        assert back.dtype == dtype and back.device.type == device.type
        torch.testing.assert_close(back.cpu().double(), e, rtol=2 * tol + 1e-15, atol=0)
        with pytest.raises(TypeError, match="x must be a floating-point tensor"):
            rt.energy_to_quanta(torch.ones(2, wl.numel(), 1, 1, dtype=torch.int64), wl)
