"""RodMosaic and RodSampling (issue #17, section 2).

References: the Curcio et al. (1990) rod table (data/rods, read back independently here with numpy), the
rod-free zone of 0.35 mm (Curcio et al.), the overlap rule of the module docstring checked against every cone with
a KD tree, colour-science's CIE 1951 V'(lambda), and the analytic excitations of a uniform field.
"""

import math
import warnings

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

import retinatorch as rt
from retinatorch.datasets.cie_s026 import alpha_opic_action_spectra
from retinatorch.mosaic import rods as rodmod
from retinatorch.mosaic.rod_sampling import ROD_PIGMENT, rod_corneal_sensitivity

WL = rt.wavelengths_nm(400, 700, 10)
SCOTOPIC_WL = torch.arange(400.0, 701.0, dtype=torch.float64)


def _v_prime(wl):
    """colour-science's CIE 1951 scotopic V'(lambda) on ``wl`` (1 nm table, integer wavelengths)."""
    import colour

    return torch.as_tensor(colour.colorimetry.SDS_LEFS_SCOTOPIC["CIE 1951 Scotopic Standard Observer"][wl.numpy()])


@pytest.fixture(scope="module")
def patch():
    cones = rt.ConeMosaic.generate(size_deg=0.6, center_deg=(10.0, 0.0))
    return cones, rt.RodMosaic.generate(cones)


def _table_density_per_deg2(x, y, eye="right"):
    """Independent read of the shipped table: np.interp per meridian, linear in angle, Watson magnification."""
    lines = [ln for ln in open(rt.datasets.data_dir() / "rods/rod_density_curcio1990.csv") if not ln.startswith("#")]
    rows = [ln.strip().split(",") for ln in lines[1:] if ln.strip()]
    tab = {
        m: np.array([[float(r[1]), float(r[2])] for r in rows if r[0] == m])
        for m in ("temporal", "superior", "nasal", "inferior")
    }
    ecc = np.hypot(x, y)
    mm = 0.268 * ecc + 0.0003427 * ecc**2 - 8.3309e-6 * ecc**3
    ang = np.mod(np.degrees(np.arctan2(y, x)) + 180.0, 360.0)  # right eye: 0 temporal, 90 superior, 180 nasal
    vals = [np.interp(mm, tab[m][:, 0], tab[m][:, 1]) for m in ("temporal", "superior", "nasal", "inferior")]
    k = (ang // 90).astype(int) % 4
    t = (ang % 90) / 90
    dens = np.choose(k, vals) * (1 - t) + np.choose((k + 1) % 4, vals) * t
    dens = np.where(mm < 0.175, 0.0, dens)
    radial = 0.268 + 2 * 0.0003427 * ecc - 3 * 8.3309e-6 * ecc**2
    return dens * radial * mm / ecc


# (centre eccentricity deg, patch side deg): 0.3 deg near the fovea, larger farther out (about 50-6,400 rods each)
PATCHES = ((1.0, 0.3), (2.0, 0.3), (3.0, 0.3), (5.0, 0.4), (7.0, 0.4), (10.0, 0.5), (20.0, 0.6))


@pytest.fixture(scope="module")
def patches():
    out = {}
    for ecc, side in PATCHES:
        cones = rt.ConeMosaic.generate(size_deg=side, center_deg=(ecc, 0.0))
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the default rod sizes leave room everywhere: no shortfall warning
            out[ecc] = (side, cones, rt.RodMosaic.generate(cones))
    return out


def _expected_count(ecc, side, n=201):
    gx, gy = np.meshgrid(np.linspace(ecc - side / 2, ecc + side / 2, n), np.linspace(-side / 2, side / 2, n))
    return _table_density_per_deg2(gx, gy).mean() * side * side


def _overlaps(cones, rods):
    """Every (rod, cone) pair whose inner-segment discs intersect (module docstring's rule), all cones in reach."""
    cpos = cones.positions_deg.numpy()
    umpd = rt.mosaic.density.mm_per_deg(cones.eccentricity_deg.numpy()) * 1e3
    disc = cones.aperture_diameter_um.numpy() * rodmod.rod_intrusion_factor(cones.eccentricity_deg.numpy())
    rpos, rd = rods.positions_deg.numpy(), rods.aperture_diameter_um.numpy()
    reach = float((disc.max() + rd.max()) / 2 / umpd.min())  # no overlapping cone can lie farther away
    bad, checked = 0, 0
    for k, near in enumerate(cKDTree(cpos).query_ball_point(rpos, reach)):
        near = np.asarray(near, dtype=int)
        d_um = np.hypot(*(cpos[near] - rpos[k]).T) * umpd[near]
        bad += int((d_um < (disc[near] + rd[k]) / 2).sum())
        checked += near.size
    return bad, checked


class TestRodMosaic:
    @pytest.mark.parametrize("ecc", [e for e, _ in PATCHES])
    def test_density_follows_the_table_within_counting_noise(self, patches, ecc):
        # expected count: the Curcio table (read back independently above) integrated over the patch; the rods'
        # count fluctuates less than Poisson (module docstring: s.d. 3-5 rods), so Poisson's 4 sigma bounds it.
        # Measured (seed 0): ratios 0.995, 0.958, 0.986, 1.005, 0.991, 0.999, 1.003 at 1-20 deg, all within 0.7 sigma;
        # the previous uniform 2.2 um rods placed 0.76, 0.64, 0.64 x the table at 1-3 deg and failed this bound
        side, _, rods = patches[ecc]
        expected = _expected_count(ecc, side)
        assert abs(rods.n_rods - expected) < 4 * math.sqrt(expected), (rods.n_rods, expected)
        assert rods.extra["density_shortfall"] == 0.0

    def test_density_locally_in_quadrants(self, patch):
        # the same bound in each quadrant of a 0.6 deg patch at 10 deg (about 1,300 rods each)
        cones, rods = patch
        p = rods.positions_deg.numpy()
        for sx in (-1, 1):
            for sy in (-1, 1):
                sel = (np.sign(p[:, 0] - 10.0) == sx) & (np.sign(p[:, 1]) == sy)
                qx, qy = np.meshgrid(np.linspace(10, 10 + 0.3 * sx, 101), np.linspace(0, 0.3 * sy, 101))
                e = _table_density_per_deg2(qx, qy).mean() * 0.09
                assert abs(sel.sum() - e) < 4 * math.sqrt(e), (sx, sy, sel.sum(), e)

    def test_constant_2p2_um_rods_fall_short_near_the_fovea(self, patches):
        # ISETBio's constant 2.2 um rods do not fit between the cone discs at 2 deg: the documented shortfall and
        # its warning (measured 36% fewer rods than the table, expected shortfall 35%)
        side, cones, _ = patches[2.0]
        with pytest.warns(UserWarning, match="fewer rods than the table"):
            rods = rt.RodMosaic.generate(cones, aperture_diameter_um=2.2)
        assert rods.aperture_diameter_um.unique().tolist() == [2.2]
        assert 0.2 < rods.extra["density_shortfall"] < 0.5
        assert rods.n_rods < 0.8 * _expected_count(2.0, side)
        assert _overlaps(cones, rods)[0] == 0

    def test_no_rods_in_the_rod_free_zone(self):
        cones = rt.ConeMosaic.generate(size_deg=1.6, center_deg=(0.0, 0.0))
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no shortfall warning here either
            rods = rt.RodMosaic.generate(cones)
        assert rods.n_rods > 0
        mm = rt.deg_to_mm(rods.eccentricity_deg)
        assert float(mm.min()) >= 0.175  # radius of the 0.35 mm rod-free zone (Curcio et al. 1990)
        assert float(rt.rod_density_per_mm2(rt.mm_to_deg(torch.tensor(0.17)))) == 0.0
        assert _overlaps(cones, rods)[0] == 0

    @pytest.mark.parametrize("ecc", [e for e, _ in PATCHES])
    def test_no_rod_overlaps_any_cone(self, patches, ecc):
        # overlap rule (module docstring): M(e_c) |x - x_c| < (d_c + d_r)/2, d_c = cone aperture x kappa, d_r the
        # rod's own aperture; checked against every cone within reach of every rod
        _, cones, rods = patches[ecc]
        bad, checked = _overlaps(cones, rods)
        assert bad == 0
        assert checked > 0  # rods do sit within reach of cones (next to them), so the check is not vacuous

    def test_kappa_and_rod_diameter(self):
        # the cone disc is smaller than the cone aperture away from the fovea (ISETBio's rod-intrusion ratio)
        assert 0.6 < rodmod.rod_intrusion_factor(10.0) < 0.8 and rodmod.rod_intrusion_factor(0.0) == 1.0
        # rod inner segments: 1.0 um at the rod-free zone's edge (Polyak 1941), 2.2 um from 15 deg (ISETBio, Curcio
        # 1993), linear in retinal mm between (independent: the Watson mm of 15 deg computed here)
        d = rodmod.rod_inner_segment_diameter_um
        assert float(d(float(rt.mm_to_deg(torch.tensor(0.175))))) == pytest.approx(1.0, abs=1e-9)
        assert float(d(15.0)) == pytest.approx(2.2, abs=1e-12) and float(d(40.0)) == 2.2
        mm15 = 0.268 * 15 + 0.0003427 * 15**2 - 8.3309e-6 * 15**3
        mm10 = 0.268 * 10 + 0.0003427 * 10**2 - 8.3309e-6 * 10**3
        assert float(d(10.0)) == pytest.approx(1.0 + 1.2 * (mm10 - 0.175) / (mm15 - 0.175), rel=1e-12)
        assert np.all(np.diff(d(np.linspace(0.7, 30, 50))) >= 0)

    def test_fields_and_seed(self, patch):
        cones, rods = patch
        assert rods.positions_deg.dtype == torch.float64 and rods.aperture_diameter_um.dtype == torch.float64
        torch.testing.assert_close(rods.eccentricity_deg, rods.positions_deg.norm(dim=1))
        torch.testing.assert_close(
            rods.aperture_diameter_um,
            torch.as_tensor(rodmod.rod_inner_segment_diameter_um(rods.eccentricity_deg.numpy())),
        )
        assert 1.7 < float(rods.aperture_diameter_um.min()) < float(rods.aperture_diameter_um.max()) < 1.9
        again = rt.RodMosaic.generate(cones, seed=0)
        assert torch.equal(again.positions_deg, rods.positions_deg)
        assert torch.equal(again.aperture_diameter_um, rods.aperture_diameter_um)
        other = rt.RodMosaic.generate(cones, seed=1)
        assert not torch.equal(other.positions_deg[:100], rods.positions_deg[:100])
        p = rods.positions_deg
        assert float(p[:, 0].min()) >= 9.7 and float(p[:, 0].max()) <= 10.3

    def test_memory_limit_and_max_rods(self, patch):
        cones, _ = patch
        with rt.memory_limit(10**5), pytest.raises(rt.MemoryLimitError, match="RodMosaic.generate"):
            rt.RodMosaic.generate(cones, seed=3)
        with pytest.raises(ValueError, match="max_rods"):
            rt.RodMosaic.generate(cones, max_rods=10)

    def test_bad_input(self, patch):
        cones, _ = patch
        with pytest.raises(TypeError, match="cone_mosaic must be a ConeMosaic"):
            rt.RodMosaic.generate("cones")
        with pytest.raises(ValueError, match="seed"):
            rt.RodMosaic.generate(cones, seed=-1)
        with pytest.raises(ValueError, match="aperture_diameter_um"):
            rt.RodMosaic.generate(cones, aperture_diameter_um=0.0)
        with pytest.raises(ValueError, match="eccentricity_deg must be >= 0"):
            rt.rod_density_per_mm2(-1.0)
        with pytest.raises(ValueError, match="Curcio rod table ends"):
            rt.rod_density_per_mm2(80.0)


@pytest.fixture(scope="module")
def sampler(patch):
    _, rods = patch
    return rt.RodSampling(rods, wavelengths_nm=WL, pixel_size_deg=0.64 / 64, image_size=(64, 64))


class TestRodSampling:
    def test_scotopic_agreement(self, patch):
        # #27 section 7. The layer's corneal sensitivity: its public per-rod quantal efficiency (vary_macular=False:
        # V'(lambda) is a peripheral function) x the CIE 170-1 lens of V''s young observers (30 years, the fit's
        # age; lens_density_cie2006) x lambda (energy units), peak 1, against colour-science's CIE 1951 V'(lambda).
        # The issue asks for 0.03 of peak over 420-620 nm; the physiology cannot reach it (next test), and the axial
        # density is held at Psychtoolbox's 0.333 (the absolute calibration), so the bound is the documented residual
        # of the fit of lambda_max and age with D held, 0.0760 at 466 and 545 nm (module docstring), to 1e-4.
        _, rods = patch
        few = rt.RodMosaic(rods.positions_deg[:64], rods.aperture_diameter_um[:64], rods.eccentricity_deg[:64])
        wl = SCOTOPIC_WL
        qe = rt.RodSampling(few, wavelengths_nm=wl, pixel_size_deg=0.01, vary_macular=False).quantal_efficiency
        assert torch.equal(qe, qe[:1].expand_as(qe))  # without the macular pigment every rod has one spectrum
        lens = 10.0 ** -rt.observer.lens_density_cie2006(wl, ROD_PIGMENT.scotopic_observer_age_years)
        corneal = qe[0] * lens * wl
        corneal = corneal / corneal.max()
        inner = (wl >= 420) & (wl <= 620)
        vp = _v_prime(wl)
        for reference in (vp, alpha_opic_action_spectra(wl)[:, 3]):  # V' and CIE S 026's rhodopic
            d = corneal - reference
            assert float(d[inner].abs().max()) < 0.0761 and float(d.abs().max()) < 0.0761
            assert float(d[inner].pow(2).mean().sqrt()) < 0.043  # RMS 0.0426
        # and no better than documented (0.0760): the bound above is the residual, not slack around it (before #27,
        # with 495 nm, D 0.333 and the 32-year lens, the same measure was 0.081 at 545 nm)
        assert 0.0759 < float((corneal - vp)[inner].abs().max())
        # the public check function is this quantity; age_years=32 puts it behind the optics' Stockman, Sharpe &
        # Fach (1999) lens, the one the front end's rods see; an age outside CIE 170-1's 20-80 years is refused
        torch.testing.assert_close(rod_corneal_sensitivity(wl), corneal, rtol=1e-12, atol=1e-15)
        behind_optics = qe[0] * rt.optics.lens_transmittance(wl) * wl
        torch.testing.assert_close(rod_corneal_sensitivity(wl, age_years=32), behind_optics / behind_optics.max())
        with pytest.raises(ValueError, match="age_years"):
            rod_corneal_sensitivity(wl, age_years=15)
        # in log10 (the measure before #27; the fit is linear over 420-620 nm): max 0.1894 over 400-700 nm (at 400,
        # where V''s young lens is clearest), RMS 0.0553; 0.0752 over 420-680 nm (at 680); bounds at the next digit
        dlog = torch.log10(corneal) - torch.log10(vp)
        assert float(dlog.abs().max()) < 0.190 and float(dlog.pow(2).mean().sqrt()) < 0.056
        assert float(dlog[(wl >= 420) & (wl <= 680)].abs().max()) < 0.076

    def test_scotopic_residual_is_the_physiology(self):
        # #27 section 7, why the residual stands: over the physiological box (lambda_max 493-507 nm, human rod
        # axial density 0.2-0.5, V''s observers' lens at 20-30 years) no choice reaches 0.03 of V'. A grid
        # (0.25 nm, 0.025, 1 year), independent of tools/fit_rod_scotopic.py's optimiser: its best max |d| over
        # 420-620 nm is above 0.05 (the residual moves by < 0.005 within a half step, so nothing between the grid
        # points reaches 0.03 either), at the box's D = 0.2 edge. The shipped defaults hold D at Psychtoolbox's 0.333
        # (a third more excitations than D = 0.2) and fit lambda_max and age: on the grid's D = 0.333 slice, its best
        # point lies within a step of the shipped lambda_max and of the age-30 edge, and the shipped defaults do at
        # least as well as every point of that slice (they are the optimum with D held, not an arbitrary point).
        wl = SCOTOPIC_WL
        inner = (wl >= 420) & (wl <= 620)
        vp = _v_prime(wl)
        lm = torch.arange(493.0, 507.01, 0.25, dtype=torch.float64)
        dens = torch.cat(
            [torch.arange(0.2, 0.5001, 0.025, dtype=torch.float64), torch.tensor([0.333], dtype=torch.float64)]
        )
        ages = torch.arange(20.0, 30.01, 1.0, dtype=torch.float64)
        a = torch.stack([rt.mosaic.govardovskii_a1_absorbance(wl, float(v)) for v in lm])  # (K, L)
        d1, d2 = rt.observer.ocular_density_components(wl)  # CIE 170-1: D_ocul(A) = D1 f(A) + D2
        f = torch.stack([rt.observer.lens_age_factor(float(v)) for v in ages])
        lens = 10.0 ** -(f[:, None] * d1 + d2)  # (A, L)
        s = (1 - 10.0 ** (-dens[None, :, None, None] * a[:, None, None, :])) * lens[None, None] * wl
        s = s / s.amax(-1, keepdim=True)
        worst = (s - vp)[..., inner].abs().amax(-1)  # (K, D, A)
        best = float(worst.min())
        k, j, i = np.unravel_index(int(worst.argmin()), tuple(worst.shape))
        assert best > 0.05
        assert float(dens[j]) == pytest.approx(0.2) and float(ages[i]) >= 29.0  # grid best: 496.25 nm, 29 y, 0.0565
        assert (ROD_PIGMENT.axial_density, ROD_PIGMENT.scotopic_observer_age_years) == (0.333, 30.0)
        held = worst[:, -1]  # (K, A), D = 0.333
        k, i = np.unravel_index(int(held.argmin()), tuple(held.shape))
        assert abs(float(lm[k]) - ROD_PIGMENT.lambda_max_nm) <= 0.25 and float(ages[i]) >= 29.0
        shipped = float((rod_corneal_sensitivity(wl) - vp)[inner].abs().max())
        assert shipped <= float(held.min()) + 1e-6
        # the trade: the shipped shape is 0.02 of peak worse than the box's best (module docstring's table)
        assert 0.015 < shipped - best < 0.025

    def test_uniform_field_analytic(self, sampler):
        # a uniform irradiance E(lambda): n_k = t A_k sum_l E q_k Dl exactly (the apertures' weights sum to 1)
        e = torch.linspace(1e16, 3e16, WL.numel(), dtype=torch.float64)
        img = e[None, :, None, None].expand(2, -1, 64, 64).contiguous()
        got = sampler(img)
        q = rt.mosaic.rod_quantal_efficiency(WL, sampler.eccentricity_deg)
        want = sampler.integration_time_s * sampler.aperture_area_m2 * (q * e * rt.wavelength_weights_nm(WL)).sum(-1)
        torch.testing.assert_close(got, want.expand(2, -1), rtol=1e-6, atol=0)  # rank-2 residual 7e-8
        assert sampler.qe_rank <= 3

    def test_noise(self, sampler):
        img = torch.full((1, WL.numel(), 64, 64), 1e14, dtype=torch.float64)
        mean = sampler.mean_excitations(img)
        sampler.noise = "poisson"
        try:
            g = torch.Generator().manual_seed(0)
            draws = torch.stack([sampler(img, generator=g) for _ in range(40)])
        finally:
            sampler.noise = "none"
        assert torch.equal(draws, draws.round())
        # Poisson: variance = mean; pooled over rods and 40 draws the ratio is within a few % (chi-square spread)
        ratio = float((draws.var(0) / mean).mean())
        assert 0.9 < ratio < 1.1

    def test_state_dict_and_in_place_edit(self, patch, sampler):
        cones, rods = patch
        img = torch.rand(1, WL.numel(), 64, 64, dtype=torch.float64) * 1e15
        fresh = rt.RodSampling(rods, wavelengths_nm=WL, pixel_size_deg=0.64 / 64)
        before = fresh(img)  # builds its derived state; an in-place edit must rebuild it
        with torch.no_grad():
            fresh.aperture_diameter_um.mul_(0.5)
        after = fresh(img)
        ref = rt.RodSampling(
            rt.RodMosaic(
                rods.positions_deg,
                rods.aperture_diameter_um * 0.5,
                rods.eccentricity_deg,
                rods.size_deg,
                rods.center_deg,
            ),
            wavelengths_nm=WL,
            pixel_size_deg=0.64 / 64,
        )(img)
        torch.testing.assert_close(after, ref)
        assert not torch.allclose(before, after)
        # load_state_dict from a differently built twin of the same size (shifted positions)
        moved = rt.RodMosaic(
            rods.positions_deg + 0.01,
            rods.aperture_diameter_um,
            (rods.positions_deg + 0.01).norm(dim=1),
            rods.size_deg,
            rods.center_deg,
        )
        other = rt.RodSampling(moved, wavelengths_nm=WL, pixel_size_deg=0.64 / 64, image_center_deg=rods.center_deg)
        fresh2 = rt.RodSampling(rods, wavelengths_nm=WL, pixel_size_deg=0.64 / 64)
        fresh2(img)
        fresh2.load_state_dict(other.state_dict())
        torch.testing.assert_close(fresh2(img), other(img))

    def test_gradcheck_and_dtypes_and_batching(self, sampler):
        small = rt.RodSampling(
            rt.RodMosaic.generate(rt.ConeMosaic.generate(size_deg=0.025, center_deg=(10.0, 0.0))),
            wavelengths_nm=WL[::10],
            pixel_size_deg=0.042 / 6,
        )
        x = ((torch.rand(1, WL[::10].numel(), 6, 6, dtype=torch.float64) + 1) * 1e15).requires_grad_()
        assert torch.autograd.gradcheck(lambda v: small(v) / 1e3, (x,), eps=1e12, atol=1e-6, rtol=1e-4)
        img = torch.rand(3, WL.numel(), 64, 64, dtype=torch.float64) * 1e15
        ref = sampler(img)
        torch.testing.assert_close(sampler(img.float()).double(), ref, rtol=1e-5, atol=0)  # float32 round-off
        per = torch.cat([sampler(img[i : i + 1]) for i in range(3)])
        torch.testing.assert_close(per, ref, rtol=1e-12, atol=0)
        video = sampler(img[None])
        torch.testing.assert_close(video[0], ref)

    def test_bad_input(self, patch, sampler):
        _, rods = patch
        with pytest.raises(ValueError, match="wavelength bands"):
            sampler(torch.zeros(1, 3, 64, 64, dtype=torch.float64))
        with pytest.raises(ValueError, match="irradiance must be >= 0"):
            sampler(-torch.ones(1, WL.numel(), 64, 64, dtype=torch.float64))
        with pytest.raises(ValueError, match="fall outside"):
            sampler(torch.ones(1, WL.numel(), 16, 16, dtype=torch.float64))
        with pytest.raises(TypeError, match="rod_mosaic must be a RodMosaic"):
            rt.RodSampling(object(), wavelengths_nm=WL, pixel_size_deg=0.01)
        with pytest.raises(ValueError, match="noise"):
            rt.RodSampling(rods, wavelengths_nm=WL, pixel_size_deg=0.01, noise="shot")
        with pytest.raises(TypeError):
            sampler(torch.ones(1, WL.numel(), 64, 64, dtype=torch.float16))


def test_scotopic_luminance_against_colour_science():
    # scotopic luminance of an equal-energy spectrum: 1700 lm/W x sum V' E dl (colour-science's V' and its
    # sd_to_XYZ-free integral at 1 nm); the quanta input goes through energy_to_quanta
    import colour

    wl = torch.arange(380.0, 781.0, dtype=torch.float64)
    energy = torch.full_like(wl, 0.01)  # W/(sr m^2 nm)
    vp = colour.colorimetry.SDS_LEFS_SCOTOPIC["CIE 1951 Scotopic Standard Observer"][wl.numpy()]
    want = 1700.0 * float((vp * 0.01).sum())
    q = rt.energy_to_quanta(energy, wl, dim=0)
    assert abs(float(rt.scotopic_luminance_cd_m2(q, wl, dim=0)) - want) < 1e-9 * want
    img = q[None, :, None, None].expand(2, -1, 3, 4)
    out = rt.scotopic_luminance_cd_m2(img, wl)
    assert out.shape == (2, 3, 4)
    with pytest.raises(ValueError, match="spectral axis"):
        rt.scotopic_luminance_cd_m2(img, wl[:-1])
