import math

import numpy as np
import pytest
import torch

import retinatorch as rt


def disk_quadrature(n_r=40, n_t=96):
    """Gauss–Legendre in ρ (weights ρ dρ) × uniform θ: exact for the polynomials used (degree <= 2·n_r)."""
    x, w = np.polynomial.legendre.leggauss(n_r)
    rho = 0.5 * (x + 1)
    wr = 0.5 * w * rho
    th = np.arange(n_t) * 2 * np.pi / n_t
    R, T = np.meshgrid(rho, th, indexing="ij")
    W = wr[:, None] * np.full(n_t, 2 * np.pi / n_t)[None, :] / np.pi  # normalised: area of unit disk = 1
    return torch.as_tensor(R), torch.as_tensor(T), torch.as_tensor(W)


class TestIndices:
    def test_round_trip(self):
        for j in range(66):
            n, m = rt.osa_to_nm(j)
            assert rt.nm_to_osa(n, m) == j and abs(m) <= n and (n - m) % 2 == 0

    def test_known(self):
        # ANSI Z80.28 table: j=0 piston, 1 (1,-1), 2 (1,1), 3 (2,-2), 4 (2,0), 5 (2,2), 12 (4,0)
        assert [rt.osa_to_nm(j) for j in (0, 1, 2, 3, 4, 5, 12)] == [
            (0, 0),
            (1, -1),
            (1, 1),
            (2, -2),
            (2, 0),
            (2, 2),
            (4, 0),
        ]

    def test_bad(self):
        with pytest.raises(ValueError, match="non-negative integer"):
            rt.osa_to_nm(-1)
        with pytest.raises(ValueError, match="n - m even"):
            rt.nm_to_osa(3, 0)


class TestPolynomials:
    def test_closed_forms(self):
        rho = torch.linspace(0, 1, 11, dtype=torch.float64)
        th = torch.full_like(rho, 0.7)
        torch.testing.assert_close(rt.zernike_osa(4, rho, th), math.sqrt(3) * (2 * rho**2 - 1))
        torch.testing.assert_close(rt.zernike_osa(3, rho, th), math.sqrt(6) * rho**2 * torch.sin(2 * th))
        torch.testing.assert_close(rt.zernike_osa(12, rho, th), math.sqrt(5) * (6 * rho**4 - 6 * rho**2 + 1))
        torch.testing.assert_close(rt.zernike_osa(1, rho, th), 2 * rho * torch.sin(th))

    def test_orthonormal_on_disk(self):
        # unit-RMS normalisation: the Gram matrix over the unit disk is the identity (quadrature exact)
        R, T, W = disk_quadrature()
        Z = torch.stack([rt.zernike_osa(j, R, T) for j in range(36)])
        gram = torch.einsum("iab,jab,ab->ij", Z, Z, W)
        torch.testing.assert_close(gram, torch.eye(36, dtype=torch.float64), atol=1e-10, rtol=0)

    def test_vs_hcipy(self):
        # peer library: hcipy's ANSI-indexed, RMS-normalised Zernike modes on a pupil grid
        hcipy = pytest.importorskip("hcipy")
        grid = hcipy.make_pupil_grid(48, 2.0)
        x, y = np.asarray(grid.x), np.asarray(grid.y)
        r, t = np.hypot(x, y), np.arctan2(y, x)
        inside = r <= 1
        for j in range(28):
            ref = np.asarray(hcipy.mode_basis.zernike_ansi(j, D=2.0, grid=grid))
            ours = rt.zernike_osa(j, torch.as_tensor(r), torch.as_tensor(t)).numpy()
            np.testing.assert_allclose(ours[inside], ref[inside], atol=1e-9, err_msg=f"j={j}")


class TestUnits:
    def test_defocus(self):
        # c4 = D p^2 / (16 sqrt 3): 1 D over 3 mm is 9/(16 sqrt 3) = 0.32476 µm
        assert abs(float(rt.defocus_diopters_to_um(1.0, 3.0)) - 9 / (16 * math.sqrt(3))) < 1e-15
        d = torch.linspace(-10, 10, 21, dtype=torch.float64)
        torch.testing.assert_close(rt.defocus_um_to_diopters(rt.defocus_diopters_to_um(d, 6.0), 6.0), d)

    def test_lca(self):
        wl = torch.tensor([400.0, 550.0, 700.0], dtype=torch.float64)
        lca = rt.lca_diopters(wl)
        # 1.8859 - 0.63346/(0.001λ - 0.2141), minus its value at 550 nm (~0)
        f = lambda w: 1.8859 - 0.63346 / (0.001 * w - 0.2141)  # noqa: E731
        assert abs(float(lca[0]) - (-1.5216)) < 1e-3 and abs(float(lca[1])) < 1e-12
        assert abs(float(lca[2]) - (f(700) - f(550))) < 1e-12
        assert float(rt.lca_diopters(torch.tensor([550.0]), reference_nm=450.0)) > 0
