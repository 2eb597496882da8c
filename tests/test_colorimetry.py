"""Tests for :mod:`retinatorch.colorimetry` and for :mod:`retinatorch.spectral` being a leaf module."""

import ast
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import retinatorch
from retinatorch import colorimetry as C, spectral as S
from retinatorch.constants import HC_J_NM
from retinatorch.datasets import cie

PKG_DIR = Path(retinatorch.__file__).resolve().parent

# ``import retinatorch.spectral`` runs the package's ``__init__`` first, which imports every stage
# (``datasets`` included), so the check loads ``spectral`` under an empty stand-in parent package:
# what is measured is what spectral.py itself pulls in.
_ISOLATED_IMPORT = r"""
import sys, types
pkg = types.ModuleType("retinatorch")
pkg.__path__ = [{pkg_dir!r}]
sys.modules["retinatorch"] = pkg
import torch
import retinatorch.spectral as s
wl = s.wavelengths_nm(400, 700, 10)
s.resample_spectra(torch.ones(31), wl, wl[1:-1])
s.quanta_to_energy(s.energy_to_quanta(torch.ones(31), wl, dim=0), wl, dim=0)
s.srgb_encode(s.srgb_decode(torch.rand(3)))
s.wavelength_weights_nm(wl)
print(sorted(m for m in sys.modules
             if m == "colour" or m.startswith(("colour.", "retinatorch.datasets", "retinatorch.colorimetry"))))
"""


class TestSpectralIsALeaf:
    def test_import_pulls_in_no_datasets_or_colour(self):
        code = _ISOLATED_IMPORT.format(pkg_dir=str(PKG_DIR))
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        assert out.stdout.strip() == "[]", out.stdout + out.stderr

    def test_source_imports_only_torch_checks_constants(self):
        # Every import statement in spectral.py, at any depth: only torch, _checks and constants, plus
        # the lazy, deprecated forwarding of the moved names to colorimetry (and its warning) inside the module
        # ``__getattr__``.
        tree = ast.parse((PKG_DIR / "spectral.py").read_text())
        enclosing = {}
        for fn in (n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))):
            for node in ast.walk(fn):
                enclosing.setdefault(node, fn.name)  # ast.walk is breadth-first: outermost function wins
        found = []
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = "." * node.level + (node.module or "")
                mods = [base + a.name for a in node.names] if base == "." else [base]
            else:
                continue
            where = enclosing.get(node, "<module>")
            for m in mods:
                ok = (
                    m.split(".")[0] in {"__future__", "torch"}
                    or m in {"._checks", ".constants"}
                    or (where == "__getattr__" and m in (".colorimetry", "warnings"))
                )
                if not ok:
                    found.append((where, m))
        assert not found, f"spectral.py imports outside torch/_checks/constants: {sorted(set(found))}"

    def test_moved_names_forward_lazily_in_isolation(self):
        # Under the same stand-in parent, the old names still resolve from spectral (loading colorimetry).
        code = _ISOLATED_IMPORT.format(pkg_dir=str(PKG_DIR)) + (
            "import retinatorch.colorimetry as c\n"
            "assert all(getattr(s, n) is getattr(c, n) for n in "
            "('luminance_cd_m2', 'radiance_to_xyz', 'xyz_to_linear_srgb', 'radiance_to_srgb'))\n"
            "print('forwarded')\n"
        )
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert out.returncode == 0 and out.stdout.split() == ["[]", "forwarded"], out.stdout + out.stderr


class TestBackwardCompatibility:
    NAMES = ("luminance_cd_m2", "radiance_to_xyz", "xyz_to_linear_srgb", "radiance_to_srgb")

    @pytest.mark.parametrize("name", NAMES)
    def test_old_names_are_the_colorimetry_functions(self, name):
        # deprecated since issue #26 §5 (the forward is the one edge of an import circle; removed in 0.3): the old
        # import path still gives the colorimetry function, with a DeprecationWarning naming the new place, and dir()
        # no longer lists the name
        with pytest.warns(DeprecationWarning, match=rf"spectral\.{name} is deprecated.*retinatorch\.colorimetry"):
            exec(f"from retinatorch.spectral import {name} as f", ns := {})
        assert ns["f"] is getattr(C, name) is getattr(retinatorch, name)
        assert name not in dir(S)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the new places do not warn
            assert getattr(C, name) is getattr(retinatorch, name)

    def test_unknown_attribute(self):
        with pytest.raises(AttributeError, match="no attribute 'nonexistent'"):
            S.nonexistent  # noqa: B018


# --------------------------------------------------------------------------------------------------
# Independent references: the raw colour-science tables (1 nm, 360–830 nm) read with numpy, without our
# resampling, weights or contraction; published CIE 15:2018 / IEC 61966-2-1 numbers.


def _raw_v():
    from colour.colorimetry import SDS_LEFS_PHOTOPIC

    sd = SDS_LEFS_PHOTOPIC["CIE 1924 Photopic Standard Observer"]
    return np.asarray(sd.wavelengths, float), np.asarray(sd.values, float)


def _raw_cmfs():
    import colour

    m = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"]
    return np.asarray(m.wavelengths, float), np.asarray(m.values, float)


def planck_energy(wl_nm, t_k):
    """Planck's law, spectral radiance W/(sr m^2 nm)."""
    h, c, k = 6.62607015e-34, 299792458.0, 1.380649e-23
    lam = np.asarray(wl_nm) * 1e-9
    return 2 * h * c**2 / lam**5 / (np.exp(h * c / (lam * k * t_k)) - 1) * 1e-9


def _blackbody_radiance(wl, shape=(2, 3, 4), dtype=torch.float64, seed=0):
    """A ``(B, L, H, W)`` radiance: 6500 K spectra (≈ 1e16 photons/(s sr m² nm)) times random gains."""
    g = torch.Generator().manual_seed(seed)
    spec = S.energy_to_quanta(torch.as_tensor(planck_energy(wl.numpy(), 6500.0)) * 1e-3, wl, dim=0)
    gain = torch.rand(shape[0], 1, *shape[1:], generator=g, dtype=torch.float64) + 0.5
    return (spec.reshape(1, -1, 1, 1) * gain).to(dtype)


WL5 = S.wavelengths_nm(380, 780, 5)


class TestLuminanceWeights:
    def test_formula_on_raw_table(self):
        # On a 5 nm grid that subsamples the 1 nm table, no interpolation happens: w = 683 V hc/λ · 5 nm.
        lam, v = _raw_v()
        keep = np.isin(lam, WL5.numpy())
        ref = 683.0 * v[keep] * HC_J_NM / lam[keep] * 5.0
        np.testing.assert_allclose(C.luminance_weights(WL5).numpy(), ref, rtol=1e-14)  # float64 rounding

    def test_float64_and_dot_product(self):
        w = C.luminance_weights(WL5)
        assert w.dtype == torch.float64 and w.shape == (WL5.numel(),)
        q = _blackbody_radiance(WL5)
        torch.testing.assert_close(
            torch.tensordot(q, w, dims=([1], [0])), C.luminance_cd_m2(q, WL5), rtol=1e-15, atol=0
        )  # the same contraction

    def test_given_table(self):
        v = cie.photopic_luminosity(WL5)
        assert torch.equal(C.luminance_weights(WL5, luminosity=v), C.luminance_weights(WL5))
        torch.testing.assert_close(C.luminance_weights(WL5, luminosity=2 * v), 2 * C.luminance_weights(WL5))

    def test_xyz_weights_formula(self):
        lam, cmf = _raw_cmfs()
        keep = np.isin(lam, WL5.numpy())
        ref = 683.0 * cmf[keep] * (HC_J_NM / lam[keep] * 5.0)[:, None]
        w = C.xyz_weights(WL5)
        assert w.dtype == torch.float64 and w.shape == (WL5.numel(), 3)
        np.testing.assert_allclose(w.numpy(), ref, rtol=1e-14)


class TestLuminance:
    def test_equal_energy_spectrum(self):
        # 1 mW/(sr m² nm) at every wavelength of the table's 1 nm grid: Y = 683 · 1e-3 · Σ V(λ) · 1 nm, with
        # the sum over the raw table (float64 summation order only: rtol 1e-12).
        lam, v = _raw_v()
        wl = torch.as_tensor(lam)
        q = S.energy_to_quanta(torch.full((lam.size,), 1e-3, dtype=torch.float64), wl, dim=0)
        np.testing.assert_allclose(float(C.luminance_cd_m2(q, wl, dim=0)), 683e-3 * v.sum(), rtol=1e-12)

    def test_monochromatic_555(self):
        # 1 W/(sr m²) at 555 nm is 683 cd/m² (definition of the candela, V(555) = 1), given-table path too.
        wl = torch.tensor([554.0, 555.0, 556.0], dtype=torch.float64)
        q = S.energy_to_quanta(torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), wl, dim=0)
        assert abs(float(C.luminance_cd_m2(q, wl, dim=0)) - 683.0) < 1e-9
        assert abs(float(C.luminance_cd_m2(q, wl, dim=0, luminosity=torch.ones(3))) - 683.0) < 1e-9

    def test_given_table_equals_default(self):
        q = _blackbody_radiance(WL5)
        v = cie.photopic_luminosity(WL5)
        assert torch.equal(C.luminance_cd_m2(q, WL5, luminosity=v), C.luminance_cd_m2(q, WL5))

    def test_given_table_reads_nothing(self, monkeypatch):
        def no_read(*a, **k):
            raise AssertionError("a CIE table was read although one was given")

        for name in ("photopic_luminosity", "cie1931_cmfs", "srgb_rgb_to_xyz_matrix"):
            monkeypatch.setattr(cie, name, no_read)
        q = _blackbody_radiance(WL5)
        ones = torch.ones(WL5.numel())
        C.luminance_cd_m2(q, WL5, luminosity=ones)
        C.radiance_to_xyz(q, WL5, cmfs=torch.ones(WL5.numel(), 3))
        C.xyz_to_linear_srgb(torch.rand(2, 3, 4, 4), matrix=torch.eye(3))
        C.radiance_to_srgb(q, WL5, cmfs=torch.ones(WL5.numel(), 3), matrix=torch.eye(3))
        with pytest.raises(AssertionError, match="was read"):
            C.luminance_cd_m2(q, WL5)

    def test_float32_matches_float64(self):
        # float32 relative rounding (6e-8) accumulated over 81 samples: rtol 1e-5.
        q = _blackbody_radiance(WL5)
        y32 = C.luminance_cd_m2(q.float(), WL5)
        assert y32.dtype == torch.float32
        torch.testing.assert_close(y32.double(), C.luminance_cd_m2(q, WL5), rtol=1e-5, atol=0)

    def test_batched_equals_per_sample(self):
        q = _blackbody_radiance(WL5, shape=(3, 2, 5))
        y = C.luminance_cd_m2(q, WL5)
        assert y.shape == (3, 2, 5)
        for b in range(3):
            torch.testing.assert_close(y[b], C.luminance_cd_m2(q[b : b + 1], WL5)[0], rtol=1e-14, atol=0)

    def test_dim(self):
        q = _blackbody_radiance(WL5)  # (B, L, H, W)
        ref = C.luminance_cd_m2(q, WL5)
        torch.testing.assert_close(C.luminance_cd_m2(q.movedim(1, -1), WL5, dim=-1), ref, rtol=1e-14, atol=0)
        torch.testing.assert_close(C.luminance_cd_m2(q[0, :, 0, 0], WL5, dim=0), ref[0, 0, 0], rtol=1e-14, atol=0)

    def test_gradcheck(self):
        wl = S.wavelengths_nm(400, 700, 50)
        x = torch.rand(2, wl.numel(), 2, 2, dtype=torch.float64, requires_grad=True)
        v = cie.photopic_luminosity(wl).requires_grad_()
        assert torch.autograd.gradcheck(lambda x, v: C.luminance_cd_m2(x, wl, luminosity=v) * 1e15, (x, v))

    def test_errors(self):
        q = _blackbody_radiance(WL5)
        with pytest.raises(ValueError, match=r"spectral axis of radiance \(dim -3\) must have 81"):
            C.luminance_cd_m2(q[:, :-1], WL5)
        with pytest.raises(ValueError, match=r"luminosity must have shape \(L,\) = \(81,\).*got shape \(80,\)"):
            C.luminance_cd_m2(q, WL5, luminosity=torch.ones(80))
        with pytest.raises(TypeError, match="luminosity must be a real floating-point tensor"):
            C.luminance_cd_m2(q, WL5, luminosity=torch.ones(81, dtype=torch.int64))
        with pytest.raises(TypeError, match="radiance must be a floating-point tensor"):
            C.luminance_cd_m2(q.long(), WL5)
        with pytest.raises(ValueError, match="dim must be in"):
            C.luminance_cd_m2(q, WL5, dim=4)
        with pytest.raises(ValueError, match="inside the table's range"):
            C.luminance_cd_m2(torch.ones(3), torch.tensor([340.0, 350.0, 360.0]), dim=0)

    @pytest.mark.parametrize("grid_on_device", [False, True])
    def test_device(self, device, grid_on_device):
        # Result on the radiance's device; same numbers as on the CPU (float64 summation order: rtol 1e-12).
        q = _blackbody_radiance(WL5)
        wl = WL5.to(device) if grid_on_device else WL5
        for lum in (None, cie.photopic_luminosity(WL5).to(device)):
            y = C.luminance_cd_m2(q.to(device), wl, luminosity=lum)
            assert y.device.type == device.type
            torch.testing.assert_close(y.cpu(), C.luminance_cd_m2(q, WL5), rtol=1e-12, atol=0)
        w = C.luminance_weights(wl)
        assert w.dtype == torch.float64 and w.device == wl.device


class TestXYZ:
    def test_d65_chromaticity_published(self):
        # CIE 15:2018 gives D65 (2° observer) x = 0.31272, y = 0.32903, computed from the 5 nm tables over
        # 380–780 nm, the grid used here: the tolerance 1e-5 covers the 5-decimal rounding (5e-6) only.
        q = S.energy_to_quanta(cie.d65(WL5), WL5, dim=0)
        xyz = C.radiance_to_xyz(q, WL5, dim=0)
        x, y = (xyz[:2] / xyz.sum()).tolist()
        assert abs(x - 0.31272) < 1e-5 and abs(y - 0.32903) < 1e-5

    def test_vs_colour_sd_to_xyz(self):
        # colour-science's own integration (k = 683) of a blackbody on the 1 nm table grid; it treats the
        # table ends its own way (~3e-6): rtol 1e-5, far below a wrong 683, Δλ or CMF.
        import colour

        wl = S.wavelengths_nm(360, 830, 1)
        e = torch.as_tensor(planck_energy(wl.numpy(), 5000.0)) * 1e-3
        sd = colour.SpectralDistribution(dict(zip(wl.numpy(), e.numpy())))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # colour's notice that it aligns the shapes
            ref = colour.sd_to_XYZ(sd, k=683, method="Integration")
        xyz = C.radiance_to_xyz(S.energy_to_quanta(e, wl, dim=0), wl, dim=0)
        np.testing.assert_allclose(xyz.numpy(), ref, rtol=1e-5)

    def test_y_is_luminance(self):
        # ȳ (CIE 1931) and V(λ) (CIE 1924) are one function; colour's two tables differ by ≤ 5e-13.
        q = _blackbody_radiance(WL5)
        torch.testing.assert_close(C.radiance_to_xyz(q, WL5)[:, 1], C.luminance_cd_m2(q, WL5), rtol=1e-10, atol=0)

    def test_given_table_equals_default(self):
        q = _blackbody_radiance(WL5)
        cmf = cie.cie1931_cmfs(WL5)
        assert torch.equal(C.radiance_to_xyz(q, WL5, cmfs=cmf), C.radiance_to_xyz(q, WL5))
        xyz = C.radiance_to_xyz(q, WL5, cmfs=cmf[:, [2, 0, 1]])  # the table is what is used
        torch.testing.assert_close(xyz, C.radiance_to_xyz(q, WL5)[:, [2, 0, 1]], rtol=1e-14, atol=0)

    def test_shapes_float32_batched(self):
        q = _blackbody_radiance(WL5, shape=(3, 2, 5))
        xyz = C.radiance_to_xyz(q, WL5)
        assert xyz.shape == (3, 3, 2, 5)
        for b in range(3):
            torch.testing.assert_close(xyz[b], C.radiance_to_xyz(q[b : b + 1], WL5)[0], rtol=1e-14, atol=0)
        x32 = C.radiance_to_xyz(q.float(), WL5)
        assert x32.dtype == torch.float32
        torch.testing.assert_close(x32.double(), xyz, rtol=1e-5, atol=0)  # float32 rounding over 81 sums
        torch.testing.assert_close(
            C.radiance_to_xyz(q.movedim(1, -1), WL5, dim=-1), xyz.movedim(1, -1), rtol=1e-14, atol=0
        )

    def test_gradcheck(self):
        wl = S.wavelengths_nm(400, 700, 50)
        x = torch.rand(2, wl.numel(), 2, 2, dtype=torch.float64, requires_grad=True)
        cmf = cie.cie1931_cmfs(wl).requires_grad_()
        assert torch.autograd.gradcheck(lambda x, c: C.radiance_to_xyz(x, wl, cmfs=c) * 1e15, (x, cmf))

    def test_errors(self):
        q = _blackbody_radiance(WL5)
        with pytest.raises(ValueError, match=r"cmfs must have shape \(L, 3\) = \(81, 3\)"):
            C.radiance_to_xyz(q, WL5, cmfs=torch.ones(81))
        with pytest.raises(ValueError, match="cmfs must be finite"):
            C.radiance_to_xyz(q, WL5, cmfs=torch.full((81, 3), float("nan")))

    @pytest.mark.parametrize("grid_on_device", [False, True])
    def test_device(self, device, grid_on_device):
        q = _blackbody_radiance(WL5)
        wl = WL5.to(device) if grid_on_device else WL5
        xyz = C.radiance_to_xyz(q.to(device), wl)
        assert xyz.device.type == device.type
        torch.testing.assert_close(xyz.cpu(), C.radiance_to_xyz(q, WL5), rtol=1e-12, atol=0)
        x32 = C.radiance_to_xyz(q.to(device, torch.float32), wl, cmfs=cie.cie1931_cmfs(WL5))
        assert x32.dtype == torch.float32 and x32.device.type == device.type


# IEC 61966-2-1:1999's published XYZ -> linear sRGB matrix (4 decimals).
IEC_XYZ_TO_SRGB = [[3.2406, -1.5372, -0.4986], [-0.9689, 1.8758, 0.0415], [0.0557, -0.2040, 1.0570]]


class TestSRGB:
    def test_matrix_vs_iec(self):
        # Our matrix inverts the standard's 4-decimal RGB -> XYZ matrix; the standard rounds its own inverse
        # to 4 decimals too: they agree to 1e-4 (measured 4.4e-5).
        m = C.xyz_to_linear_srgb_matrix()
        assert m.dtype == torch.float64 and m.shape == (3, 3)
        np.testing.assert_allclose(m.numpy(), IEC_XYZ_TO_SRGB, atol=1e-4)

    def test_white_and_given_matrix(self):
        # The D65 white of the standard, x = 0.3127, y = 0.3290, Y = 1 -> R = G = B = 1 (4-decimal xy: 2e-4).
        x, y = 0.3127, 0.3290
        white = torch.tensor([x / y, 1.0, (1 - x - y) / y], dtype=torch.float64).reshape(1, 3, 1, 1)
        np.testing.assert_allclose(C.xyz_to_linear_srgb(white).flatten().numpy(), 1.0, atol=2e-4)
        xyz = torch.rand(2, 3, 4, 5, dtype=torch.float64)
        torch.testing.assert_close(C.xyz_to_linear_srgb(xyz, matrix=torch.eye(3)), xyz, rtol=0, atol=0)
        assert torch.equal(C.xyz_to_linear_srgb(xyz, matrix=C.xyz_to_linear_srgb_matrix()), C.xyz_to_linear_srgb(xyz))
        torch.testing.assert_close(
            C.xyz_to_linear_srgb(xyz.movedim(1, -1), dim=-1),
            C.xyz_to_linear_srgb(xyz).movedim(1, -1),
            rtol=1e-15,
            atol=1e-15,
        )

    def test_d65_radiance_renders_white(self):
        # D65's spectral chromaticity (0.312726, 0.329023 on this 1 nm grid) is within 3e-5 of the sRGB
        # white's 4-decimal one; through the matrix (entries ≤ 3.3) that is ≤ 5e-4 in linear RGB.
        wl = S.wavelengths_nm(360, 780, 1)
        q = S.energy_to_quanta(cie.d65(wl), wl, dim=0).reshape(1, -1, 1, 1)
        y = float(C.luminance_cd_m2(q, wl))
        lin = C.xyz_to_linear_srgb(C.radiance_to_xyz(q, wl) / y)
        np.testing.assert_allclose(lin.flatten().numpy(), 1.0, atol=5e-4)
        srgb = C.radiance_to_srgb(q, wl, white_luminance_cd_m2=y)
        np.testing.assert_allclose(srgb.flatten().numpy(), 1.0, atol=5e-4)  # clipped at 1 and slope < 1 there
        torch.testing.assert_close(C.radiance_to_srgb(q, wl), srgb, rtol=1e-12, atol=0)  # default white = max Y

    def test_radiance_to_srgb_tables_and_batches(self):
        q = _blackbody_radiance(WL5, shape=(3, 2, 5))
        ref = C.radiance_to_srgb(q, WL5)
        assert ref.shape == (3, 3, 2, 5) and float(ref.min()) >= 0 and float(ref.max()) <= 1
        same = C.radiance_to_srgb(q, WL5, cmfs=cie.cie1931_cmfs(WL5), matrix=C.xyz_to_linear_srgb_matrix())
        assert torch.equal(same, ref)
        for b in range(3):  # the default white is per image
            torch.testing.assert_close(ref[b], C.radiance_to_srgb(q[b : b + 1], WL5)[0], rtol=1e-13, atol=1e-15)
        r32 = C.radiance_to_srgb(q.float(), WL5)
        assert r32.dtype == torch.float32
        torch.testing.assert_close(r32.double(), ref, rtol=0, atol=1e-5)  # float32 rounding, values ≤ 1

    def test_gradcheck(self):
        wl = S.wavelengths_nm(400, 700, 50)
        g = torch.Generator().manual_seed(1)
        x = (torch.rand(1, wl.numel(), 2, 2, generator=g, dtype=torch.float64) + 0.5).requires_grad_()
        white = float(C.luminance_cd_m2(x.detach() * 1e16, wl).max()) * 2  # interior of the gamut curve
        assert torch.autograd.gradcheck(lambda x: C.radiance_to_srgb(x * 1e16, wl, white_luminance_cd_m2=white), (x,))
        xyz = torch.rand(2, 3, 2, dtype=torch.float64, requires_grad=True)
        m = C.xyz_to_linear_srgb_matrix().requires_grad_()
        assert torch.autograd.gradcheck(lambda a, m: C.xyz_to_linear_srgb(a, dim=1, matrix=m), (xyz, m))

    def test_errors(self):
        with pytest.raises(ValueError, match=r"radiance must have shape \(B, L, H, W\)"):
            C.radiance_to_srgb(torch.ones(81, 2, 2), WL5)
        with pytest.raises(ValueError, match="xyz must have X, Y, Z"):
            C.xyz_to_linear_srgb(torch.ones(2, 4, 2, 2))
        with pytest.raises(ValueError, match=r"matrix must have shape \(3, 3\)"):
            C.xyz_to_linear_srgb(torch.ones(2, 3, 2, 2), matrix=torch.eye(4))
        with pytest.raises(ValueError, match="white_luminance_cd_m2 must be a positive"):
            C.radiance_to_srgb(_blackbody_radiance(WL5), WL5, white_luminance_cd_m2=0)

    def test_device(self, device):
        q = _blackbody_radiance(WL5)
        out = C.radiance_to_srgb(q.to(device), WL5, matrix=C.xyz_to_linear_srgb_matrix().to(device))
        assert out.device.type == device.type
        torch.testing.assert_close(out.cpu(), C.radiance_to_srgb(q, WL5), rtol=0, atol=1e-12)
