"""MidgetRGCMosaic: density against Watson (2014), wiring, convergence, Croner & Kaplan (1995) surrounds, I/O."""

import math

import numpy as np
import pytest
import torch

import retinatorch as rt
from retinatorch.rgc import OFF_CENTER, ON_CENTER, MidgetRGCMosaic, watson_mrgc_density_at

_CACHE = {}


def mosaics(center, size):
    """A cone mosaic and its mRGC mosaic (built once per module run)."""
    key = (center, size)
    if key not in _CACHE:
        cones = rt.ConeMosaic.generate(size_deg=size, center_deg=center)
        _CACHE[key] = cones, MidgetRGCMosaic.generate(cones)
    return _CACHE[key]


def inner(points, center, size, fraction=0.7):
    half = size * fraction / 2
    return (np.abs(points[:, 0] - center[0]) <= half) & (np.abs(points[:, 1] - center[1]) <= half), (2 * half) ** 2


def formula_mean(center, size, fraction=0.7, eye="right", subtype="onoff"):
    half = size * fraction / 2
    g = np.linspace(-half, half, 41)
    gx, gy = np.meshgrid(center[0] + g, center[1] + g)
    return float(watson_mrgc_density_at(gx, gy, eye, subtype=subtype).mean())


class TestDensity:
    # the bound: the generated density within 10-15 % of Watson's formula; 12 % here. The fovea's window
    # includes ISETBio's foveal correction (up to ~20 % more cells within 0.18 deg, so that each foveal cone has its
    # own ON and OFF cell), measured +7 %
    @pytest.mark.parametrize(
        "center, size", [((0.0, 0.0), 0.5), ((5.0, 0.0), 1.0), ((0.0, -10.0), 1.2), ((-20.0, 0.0), 2.0)]
    )
    def test_density_follows_watson(self, center, size):
        _, m = mosaics(center, size)
        pos = m.positions_deg.numpy()
        for pol in (ON_CENTER, OFF_CENTER):
            sel, area = inner(pos[m.polarity.numpy() == pol], center, size)
            got = sel.sum() / area
            want = formula_mean(center, size, subtype="on")
            assert got == pytest.approx(want, rel=0.12), (pol, got, want)


class TestWiring:
    @pytest.mark.parametrize("center, size", [((0.0, 0.0), 0.5), ((10.0, 0.0), 1.0)])
    def test_every_cone_feeds_one_on_and_one_off_centre(self, center, size):
        cones, m = mosaics(center, size)
        w = m.center_weights.to_dense()
        for pol in (ON_CENTER, OFF_CENTER):
            rows = w[m.polarity == pol]
            assert torch.equal((rows > 0).sum(0), torch.ones(cones.n_cones, dtype=torch.int64))
        torch.testing.assert_close(w.sum(1), torch.ones(m.n_cells, dtype=torch.float64))  # rows sum to 1

    def test_foveal_private_line(self):
        # at the fovea Watson's ratio is 2 mRGCs per cone (eq. 1), one ON and one OFF: within 0.1 deg nearly every
        # centre takes a single cone (the density ratio there is 1 at 0 deg and ~0.96 at 0.1 deg), none more than 3
        # (the relaxation leaves a few 2- and 3-cone centres where a seed was skipped)
        _, m = mosaics((0.0, 0.0), 0.5)
        near = m.eccentricity_deg < 0.1
        counts = m.center_cone_counts[near]
        assert counts.numel() > 200
        assert float((counts == 1).double().mean()) > 0.9
        assert int(counts.max()) <= 3

    @pytest.mark.parametrize("center, size", [((10.0, 0.0), 1.0), ((20.0, 0.0), 1.5)])
    def test_convergence_is_the_density_ratio(self, center, size):
        # cones per centre = cone density / per-polarity mRGC density (Curcio's cones, the mosaic's, over Watson's
        # cells); 12 % as the density test
        cones, m = mosaics(center, size)
        sel, _ = inner(m.positions_deg.numpy(), center, size)
        got = float(m.center_cone_counts.numpy()[sel].mean())
        half = size * 0.35
        g = np.linspace(-half, half, 41)
        gx, gy = np.meshgrid(center[0] + g, center[1] + g)
        ratio = rt.mosaic.cone_density_per_deg2(gx, gy) / watson_mrgc_density_at(gx, gy, subtype="on")
        assert got == pytest.approx(float(ratio.mean()), rel=0.12)
        assert got > (3 if center[0] == 10 else 5)  # convergent, unlike the fovea


class TestSurround:
    @pytest.mark.parametrize("center, size", [((2.0, 0.0), 0.4), ((10.0, 0.0), 1.0), ((20.0, 0.0), 1.5)])
    def test_integrated_sensitivity_within_croner_kaplan(self, center, size):
        # Croner & Kaplan (1995) Fig. 11: P cells' surround/centre integrated sensitivity, measured 0.12..0.85, fit
        # 0.466 + 0.007 E; a uniform field drives the centre with 1 and the surround with that ratio
        cones, m = mosaics(center, size)
        ones = torch.ones(cones.n_cones, dtype=torch.float64)
        c = m.center_weights @ ones
        s = m.surround_pool_weights @ (m.surround_node_weights @ ones)
        ratio = s / c
        assert float(ratio.min()) >= 0.12 and float(ratio.max()) <= 0.85
        torch.testing.assert_close(ratio, 0.466 + 0.007 * m.eccentricity_deg, rtol=1e-12, atol=0)

    def test_surround_radius_is_croner_kaplan(self):
        # the surround's spatial profile (weights per unit area) has the second moment of exp(-d²/Rs²) cut at
        # 2 Rs, (1 - 5e^-4)/(1 - e^-4) Rs² = 0.925 Rs², with Rs = 0.203 E^0.472 (C&K Fig. 4); 10 %: the nodes'
        # discretisation (spacing Rs/2); a 3 deg mosaic holds the 2 x 0.6 deg reach of the cells at its middle
        center, size = (10.0, 0.0), 3.0
        cones, m = mosaics(center, size)
        rows = torch.nonzero(torch.as_tensor(inner(m.positions_deg.numpy(), center, 0.2)[0])).flatten()
        pool = m.surround_pool_weights.to_dense()[rows]  # the cells near the middle: (R, P) @ (P, N)
        s = (pool @ m.surround_node_weights.to_dense()).to_sparse_csr()
        crow, col, val = s.crow_indices(), s.col_indices(), s.values()
        moment = []
        for r, i in enumerate(rows.tolist()):
            j, w = col[crow[r] : crow[r + 1]], val[crow[r] : crow[r + 1]]
            d2 = ((cones.positions_deg[j] - m.positions_deg[i]) ** 2).sum(1)
            moment.append(float((w * d2).sum() / w.sum()))
        moment = torch.tensor(moment, dtype=torch.float64)
        sel = rows
        rs = 0.203 * m.eccentricity_deg[sel] ** 0.472
        torch.testing.assert_close(moment / rs**2, torch.full_like(rs, 0.9254), rtol=0.1, atol=0)

    def test_cone_type_selectivity(self):
        cones = rt.ConeMosaic.generate(size_deg=0.4, center_deg=(3.0, 0.0))
        m = MidgetRGCMosaic.generate(cones, surround_cone_types=(0, 1))
        s = m.surround_weights.to_dense()
        torch.testing.assert_close(  # the (M, N) surround is exactly the product of its two factors
            s, m.surround_pool_weights.to_dense() @ m.surround_node_weights.to_dense(), rtol=1e-14, atol=1e-18
        )
        assert float(s[:, cones.cone_types == 2].abs().max()) == 0.0
        assert float(s[:, cones.cone_types != 2].sum()) > 0


class TestMosaicIO:
    def test_save_load_round_trip(self, tmp_path):
        _, m = mosaics((10.0, 0.0), 1.0)
        back = MidgetRGCMosaic.load(m.save(tmp_path / "mrgc"))
        for name in ("positions_deg", "polarity", "surround_radius_deg", "surround_to_center_ratio"):
            assert torch.equal(getattr(back, name), getattr(m, name))
        for name in ("center_weights", "surround_pool_weights", "surround_node_weights"):
            assert torch.equal(getattr(back, name).to_dense(), getattr(m, name).to_dense())
        assert (back.n_cones, back.eye, back.seed) == (m.n_cones, m.eye, m.seed)
        assert torch.equal(back.cone_types, m.cone_types)

    def test_load_rejects_other_files(self, tmp_path):
        np.savez(tmp_path / "x.npz", a=np.zeros(2))
        with pytest.raises(ValueError, match="not a mosaic written by MidgetRGCMosaic.save"):
            MidgetRGCMosaic.load(tmp_path / "x.npz")

    def test_deterministic_for_a_seed(self):
        cones, m = mosaics((10.0, 0.0), 1.0)
        again = MidgetRGCMosaic.generate(cones)
        assert torch.equal(again.positions_deg, m.positions_deg)
        other = MidgetRGCMosaic.generate(cones, seed=1)
        assert other.n_cells != m.n_cells or not torch.equal(other.positions_deg, m.positions_deg)

    def test_bad_arguments(self):
        cones, _ = mosaics((10.0, 0.0), 1.0)
        with pytest.raises(TypeError, match="cone_mosaic must be a retinatorch.ConeMosaic"):
            MidgetRGCMosaic.generate("cones")
        with pytest.raises(ValueError, match="seed must be an integer >= 0"):
            MidgetRGCMosaic.generate(cones, seed=-1)
        with pytest.raises(ValueError, match="surround_cone_types must be a non-empty subset"):
            MidgetRGCMosaic.generate(cones, surround_cone_types=(3,))
        with pytest.raises(ValueError, match="surround_truncation"):
            MidgetRGCMosaic.generate(cones, surround_truncation=0.0)

    def test_left_eye_mirrors(self):
        # Watson's temporal field is +x in the right eye and -x in the left: mirrored mosaics, mirrored counts
        right = MidgetRGCMosaic.generate(rt.ConeMosaic.generate(size_deg=1.0, center_deg=(8.0, 0.0)))
        left = MidgetRGCMosaic.generate(rt.ConeMosaic.generate(size_deg=1.0, center_deg=(-8.0, 0.0), eye="left"))
        assert left.n_cells == pytest.approx(right.n_cells, rel=0.05)
        assert math.isclose(float(left.positions_deg[:, 0].mean()), -8.0, abs_tol=0.1)
