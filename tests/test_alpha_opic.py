"""CIE S 026 α-opic quantities (retinatorch.alpha_opic) and the action-spectra loader (datasets.cie_s026)."""

from pathlib import Path

import numpy as np
import pytest
import torch

import retinatorch as rt
from retinatorch import alpha_opic
from retinatorch.datasets import cie_s026

from .private_access import private_accesses

REFERENCE_CSV = (
    Path(__file__).resolve().parents[2] / "shared" / "reference-data" / "cie_s026" / "alpha_opic_action_spectra.csv"
)
WL_1NM = torch.arange(380.0, 781.0, 1.0, dtype=torch.float64)
#: CIE S 026:2018: α-opic efficacy of luminous radiation of D65, mW/lm (s, m, l, rh, mel)
K_STANDARD_MW_LM = (0.8173, 1.4558, 1.6289, 1.4497, 1.3262)


@pytest.fixture(scope="module")
def colour_d65():
    """colour-science's CIE D65 (relative W/(m²·nm)) and CIE 1924 V(λ) at 1 nm, 380–780 nm."""
    colour = pytest.importorskip("colour")
    wl = WL_1NM.numpy()
    d65 = colour.SDS_ILLUMINANTS["D65"]
    v = colour.colorimetry.SDS_LEFS_PHOTOPIC["CIE 1924 Photopic Standard Observer"]
    return torch.as_tensor(np.asarray(d65[wl], dtype=np.float64)), torch.as_tensor(np.asarray(v[wl], dtype=np.float64))


def _illuminance_lux(e_w_m2_nm, v, wl):
    return 683.0 * (v * e_w_m2_nm * rt.wavelength_weights_nm(wl)).sum(-1)


class TestStandardValues:
    def test_d65_efficacies_equal_the_standard(self, colour_d65):
        # K_α = E_α / E_v for D65 (colour-science D65 and V(λ) at 1 nm, K_m = 683 lm/W). The standard prints the
        # efficacies to 4 decimals, so they agree to half a unit in the last place (5e-5 mW/lm; measured <= 3.0e-5)
        d65, v = colour_d65
        k_mw_lm = rt.alpha_opic_irradiance(d65, WL_1NM, units="energy") / _illuminance_lux(d65, v, WL_1NM) * 1e3
        np.testing.assert_allclose(k_mw_lm.numpy(), K_STANDARD_MW_LM, rtol=0, atol=5e-5)
        assert alpha_opic.D65_EFFICACY_MW_PER_LM == K_STANDARD_MW_LM

    def test_d65_edi_equals_its_illuminance_for_all_five(self, colour_d65):
        # scaled to 250 lx: every α-opic EDI is 250 lx to the efficacies' rounding (5e-5/K relative, <= 6.2e-5)
        d65, v = colour_d65
        e = d65 * (250.0 / _illuminance_lux(d65, v, WL_1NM))
        edi = rt.alpha_opic_edi_lux(e, WL_1NM, units="energy")
        bound = 5e-5 / torch.tensor(K_STANDARD_MW_LM, dtype=torch.float64)
        assert bool(((edi / 250.0 - 1).abs() <= bound).all()), edi

    def test_d65_radiance_in_photons_gives_edl_equal_to_luminance(self, colour_d65):
        # the same through the library's native units: a photon radiance (photons/(s·sr·m²·nm)) of D65 at
        # 100 cd/m² (rt.luminance_cd_m2, CIE V(λ)) has α-opic EDL 100 cd/m² for every α (radiance linearity)
        d65, _ = colour_d65
        q = rt.energy_to_quanta(d65, WL_1NM, dim=-1)
        q = q * (100.0 / rt.luminance_cd_m2(q, WL_1NM, dim=-1))
        edl = rt.alpha_opic_edi_lux(q, WL_1NM)  # units="quanta", the default
        bound = 5e-5 / torch.tensor(K_STANDARD_MW_LM, dtype=torch.float64)
        assert bool(((edl / 100.0 - 1).abs() <= bound).all()), edl

    def test_coarse_grids_within_the_documented_error(self, colour_d65):
        # module docstring: D65 on a 5 nm grid within 0.031 %, on 10 nm within 0.40 % (s-cone; mel 0.20 %) of 1 nm
        d65, _ = colour_d65
        ref = rt.alpha_opic_irradiance(d65, WL_1NM, units="energy")
        for step, worst, mel in ((5, 3.2e-4, 1.3e-4), (10, 4.0e-3, 2.0e-3)):
            idx = torch.arange(0, 401, step)
            e = rt.alpha_opic_irradiance(d65[idx], WL_1NM[idx], units="energy")
            rel = (e / ref - 1).abs()
            assert float(rel.max()) <= worst and float(rel[4]) <= mel, (step, rel)


class TestDefinition:
    def test_monochromatic_energy_is_the_action_spectrum(self):
        # a band 1 nm wide at 490 nm of 1 W/(m²·nm) (bandwidth_nm=1: a line of 1 W/m²): E_α = s_α(490 nm) W/m²
        # (CIE S 026, eq. of the module docstring); 2.5 nm wide gives 2.5 times that
        table_wl, table = cie_s026.alpha_opic_table()
        one, wl = torch.ones(1, dtype=torch.float64), torch.tensor([490.0])
        e = rt.alpha_opic_irradiance(one, wl, units="energy", bandwidth_nm=1.0)
        torch.testing.assert_close(e, table[table_wl == 490.0][0], rtol=1e-15, atol=0)
        wide = rt.alpha_opic_irradiance(one, wl, units="energy", bandwidth_nm=2.5)
        torch.testing.assert_close(wide, 2.5 * table[table_wl == 490.0][0], rtol=1e-15, atol=0)
        # EDI of that line: E_α / K_α,v^D65 (Table 2's mW/lm)
        edi = rt.alpha_opic_edi_lux(one, wl, units="energy", bandwidth_nm=1.0)
        torch.testing.assert_close(edi, e / torch.tensor(K_STANDARD_MW_LM, dtype=torch.float64) * 1e3)
        w = alpha_opic.alpha_opic_weights(wl, units="energy", bandwidth_nm=1.0)
        torch.testing.assert_close(w[0], table[table_wl == 490.0][0], rtol=1e-15, atol=0)

    def test_energy_and_quanta_agree(self):
        g = torch.Generator().manual_seed(0)
        wl = rt.wavelengths_nm(380, 780, 4)
        energy = torch.rand(3, wl.numel(), dtype=torch.float64, generator=g)
        photons = rt.energy_to_quanta(energy, wl, dim=-1)
        torch.testing.assert_close(
            rt.alpha_opic_irradiance(photons, wl, units="quanta"),
            rt.alpha_opic_irradiance(energy, wl, units="energy"),
            rtol=1e-12,
            atol=0,
        )

    def test_linear(self):
        # radiance or irradiance: the sums are linear (no solid angle), so scaling/adding spectra scales/adds them
        g = torch.Generator().manual_seed(1)
        wl = rt.wavelengths_nm(390, 780, 10)
        x, y = (torch.rand(wl.numel(), dtype=torch.float64, generator=g) * 1e17 for _ in range(2))
        f = rt.alpha_opic_irradiance
        torch.testing.assert_close(f(3 * x + 0.5 * y, wl), 3 * f(x, wl) + 0.5 * f(y, wl), rtol=1e-12, atol=0)

    def test_zero_sensitivity_outside_380_780(self):
        # light at 300-379 and 781-830 nm adds nothing: the standard's range
        wl = rt.wavelengths_nm(300, 830, 1)
        inside = ((wl >= 380) & (wl <= 780)).double()
        x = torch.rand(wl.numel(), dtype=torch.float64, generator=torch.Generator().manual_seed(2)) * 1e16
        torch.testing.assert_close(rt.alpha_opic_irradiance(x, wl), rt.alpha_opic_irradiance(x * inside, wl))
        assert float(rt.alpha_opic_irradiance(x * (1 - inside), wl).abs().max()) == 0.0
        torch.testing.assert_close(
            rt.alpha_opic_irradiance(x[80:481], wl[80:481]), rt.alpha_opic_irradiance(x, wl), rtol=1e-14, atol=0
        )

    def test_loader_zero_outside_and_interpolates_inside(self):
        s = cie_s026.alpha_opic_action_spectra(torch.tensor([379.5, 490.5, 780.5]))
        table_wl, table = cie_s026.alpha_opic_table()
        mid = 0.5 * (table[table_wl == 490.0][0] + table[table_wl == 491.0][0])
        torch.testing.assert_close(s[1], mid, rtol=1e-15, atol=0)
        assert float(s[0].abs().max()) == 0 and float(s[2].abs().max()) == 0

    def test_table_as_published(self):
        # the shipped table is the reference file's numbers, columns renamed; each spectrum peaks at 1 (table
        # rounding: >= 0.99994) at the standard's peaks (s 448, m 541, l 569, rh 506, mel 490 nm)
        wl, s = cie_s026.alpha_opic_table()
        assert tuple(s.shape) == (401, 5) and float(wl[0]) == 380 and float(wl[-1]) == 780
        assert [float(wl[i]) for i in s.argmax(0)] == [448.0, 541.0, 569.0, 506.0, 490.0]
        assert bool((s.max(0).values >= 0.99994).all())
        if REFERENCE_CSV.is_file():
            ref = np.loadtxt(REFERENCE_CSV, delimiter=",", comments="#", skiprows=6)
            np.testing.assert_array_equal(ref[:, 0], wl.numpy())
            np.testing.assert_array_equal(ref[:, 1:], s.numpy())


class TestTensorBehaviour:
    def test_batched_equals_per_sample_and_dim(self):
        g = torch.Generator().manual_seed(3)
        wl = rt.wavelengths_nm(400, 700, 10)
        img = torch.rand(2, wl.numel(), 3, 4, dtype=torch.float64, generator=g) * 1e17  # (B, L, H, W)
        out = rt.alpha_opic_irradiance(img, wl, dim=1)
        assert tuple(out.shape) == (2, 3, 4, 5)
        for b in range(2):
            for i in range(3):
                for j in range(4):
                    torch.testing.assert_close(out[b, i, j], rt.alpha_opic_irradiance(img[b, :, i, j], wl))
        torch.testing.assert_close(rt.alpha_opic_irradiance(img, wl, dim=-3), out, rtol=0, atol=0)
        torch.testing.assert_close(rt.alpha_opic_edi_lux(img, wl, dim=1), out / torch.tensor(K_STANDARD_MW_LM) * 1e3)

    def test_float32_agrees_with_float64(self):
        wl = rt.wavelengths_nm(380, 780, 5)
        x = torch.rand(4, wl.numel(), dtype=torch.float64, generator=torch.Generator().manual_seed(4)) * 1e17
        a = rt.alpha_opic_edi_lux(x, wl)
        b = rt.alpha_opic_edi_lux(x.float(), wl)
        assert b.dtype == torch.float32
        torch.testing.assert_close(b.double(), a, rtol=1e-5, atol=0)  # float32 sums of ~80 terms

    def test_gradcheck(self):
        wl = torch.tensor([450.0, 500.0, 560.0])
        x = torch.rand(2, 3, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda s: rt.alpha_opic_edi_lux(s, wl, units="energy"), (x,))

    def test_device(self, device):
        wl = rt.wavelengths_nm(400, 700, 10)
        x = torch.rand(2, wl.numel(), dtype=torch.float64) * 1e16
        torch.testing.assert_close(rt.alpha_opic_irradiance(x.to(device), wl).cpu(), rt.alpha_opic_irradiance(x, wl))

    def test_empty_batch(self):
        wl = rt.wavelengths_nm(400, 700, 10)
        assert tuple(rt.alpha_opic_irradiance(torch.zeros(0, wl.numel()), wl).shape) == (0, 5)


class TestBadInput:
    WL = rt.wavelengths_nm(400, 700, 10)

    def test_units(self):
        x = torch.ones(self.WL.numel(), dtype=torch.float64)
        for bad in ("photons", "Energy", None, 1):
            with pytest.raises(ValueError, match=r"units must be one of \['quanta', 'energy'\]"):
                rt.alpha_opic_irradiance(x, self.WL, units=bad)
        with pytest.raises(ValueError, match="units must be one of"):
            rt.alpha_opic_edi_lux(x, self.WL, units="watts")

    def test_wavelengths(self):
        x = torch.ones(self.WL.numel(), dtype=torch.float64)
        with pytest.raises(ValueError, match=r"wavelengths_nm must have shape \(L,\)"):
            rt.alpha_opic_irradiance(x, self.WL[None])
        with pytest.raises(ValueError, match="31 samples along dim -1"):
            rt.alpha_opic_irradiance(torch.ones(30, dtype=torch.float64), self.WL)
        with pytest.raises(ValueError, match="strictly increasing"):
            rt.alpha_opic_irradiance(x, self.WL.flip(0))
        with pytest.raises(ValueError, match="finite"):
            rt.alpha_opic_irradiance(x, torch.full((31,), float("nan")))

    def test_single_wavelength_needs_its_bandwidth(self):
        # issue #27 §6: one sample has no spacing, so the sum over it had an implied Δλ of 1 nm
        one, wl = torch.ones(1, dtype=torch.float64), torch.tensor([490.0])
        for f in (rt.alpha_opic_irradiance, rt.alpha_opic_edi_lux):
            with pytest.raises(ValueError, match="wavelengths_nm holds a single wavelength.*pass bandwidth_nm="):
                f(one, wl)
        with pytest.raises(ValueError, match="wavelengths_nm holds a single wavelength"):
            alpha_opic.alpha_opic_weights(wl)
        for bad, err in ((0.0, ValueError), (-1.0, ValueError), (float("nan"), ValueError), ("1 nm", TypeError)):
            with pytest.raises(err, match="bandwidth_nm must be"):
                rt.alpha_opic_irradiance(one, wl, bandwidth_nm=bad)
        x = torch.ones(self.WL.numel(), dtype=torch.float64)
        with pytest.raises(ValueError, match="bandwidth_nm is only for a single-wavelength grid.*31 wavelengths"):
            rt.alpha_opic_irradiance(x, self.WL, bandwidth_nm=10.0)

    def test_spectrum_values(self):
        x = torch.ones(self.WL.numel(), dtype=torch.float64)
        with pytest.raises(ValueError, match="spectrum must be finite, got 1 NaN"):
            rt.alpha_opic_irradiance(torch.where(torch.arange(31) == 3, float("nan"), x), self.WL)
        with pytest.raises(ValueError, match="spectrum must be >= 0, got minimum -1"):
            rt.alpha_opic_irradiance(-x, self.WL)
        with pytest.raises(ValueError, match="infinite"):
            rt.alpha_opic_edi_lux(x * float("inf"), self.WL)

    def test_spectrum_types_and_dim(self):
        with pytest.raises(TypeError, match="spectrum must be a torch.Tensor"):
            rt.alpha_opic_irradiance([1.0] * 31, self.WL)
        with pytest.raises(TypeError, match="floating-point"):
            rt.alpha_opic_irradiance(torch.ones(31, dtype=torch.int64), self.WL)
        with pytest.raises(TypeError, match="float32 or float64"):
            rt.alpha_opic_irradiance(torch.ones(31, dtype=torch.float16), self.WL)
        with pytest.raises(ValueError, match=r"dim must be in \[-2, 2\)"):
            rt.alpha_opic_irradiance(torch.ones(2, 31), self.WL, dim=2)
        with pytest.raises(TypeError, match="dim must be an int"):
            rt.alpha_opic_irradiance(torch.ones(31), self.WL, dim=True)


def test_public_interfaces_only():
    for mod in (alpha_opic, cie_s026):
        assert private_accesses(Path(mod.__file__).read_text(), mod.__package__) == []
