import numpy as np
import pytest
import torch

import retinatorch as rt
from retinatorch.mosaic import cone_density_per_deg2, visual_field_to_retinal_angle


def _watson_inverse(mm):
    """deg such that deg_to_mm(deg) == mm (bisection on the forward formula)."""
    lo, hi = 0.0, 120.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if float(rt.deg_to_mm(mid)) < mm:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


class TestWatson:
    def test_formulas(self):
        # Watson (2014) Appendix 6 polynomials, evaluated by hand at 10 deg and 2 mm
        assert abs(float(rt.deg_to_mm(10.0)) - (2.68 + 0.03427 - 0.0083309)) < 1e-12
        assert abs(float(rt.mm_to_deg(2.0)) - (7.112 + 0.23972 - 0.058864 + 0.0048432)) < 1e-12

    def test_approximate_inverses(self):
        # the two fits are independent, not exact inverses: near the fovea their slopes are 0.268 mm/deg
        # and 3.556 deg/mm (1/0.268 = 3.731), 4.7% apart; beyond 10 deg they agree to 1%
        d = torch.linspace(0.5, 40, 50, dtype=torch.float64)
        ratio = rt.mm_to_deg(rt.deg_to_mm(d)) / d - 1
        assert float(ratio.abs().max()) < 0.05 and float(ratio[d > 10].abs().max()) < 0.01

    def test_sign(self):
        assert float(rt.deg_to_mm(-5.0)) == -float(rt.deg_to_mm(5.0))


class TestCurcio:
    def test_table_values(self, shared_isetbio):
        # at the table's own eccentricities (mapped to degrees with the Watson formula) the density is
        # the tabulated value (ISETBio coneDensityReadData), on every meridian
        rows = np.genfromtxt(
            shared_isetbio / "cone_density_Curcio1990.csv", delimiter=",", dtype=None, names=True, encoding=None
        )
        angle = {"temporal": 0.0, "superior": 90.0, "nasal": 180.0, "inferior": 270.0}
        for name, mm, dens in rows[rows["ecc_mm"] < 17][::5]:
            deg = _watson_inverse(float(mm))
            ours = float(rt.cone_density_per_mm2(deg, angle[name], "right"))
            assert abs(ours - dens) / dens < 1e-9, (name, mm)

    def test_angle_interpolation(self):
        e = torch.tensor([1.0, 5.0, 12.0], dtype=torch.float64)
        t = rt.cone_density_per_mm2(e, 0.0)
        s = rt.cone_density_per_mm2(e, 90.0)
        torch.testing.assert_close(rt.cone_density_per_mm2(e, 45.0), 0.5 * (t + s))
        torch.testing.assert_close(rt.cone_density_per_mm2(e, 360.0), t)

    def test_left_eye_mirrored(self):
        e = torch.tensor([2.0, 8.0], dtype=torch.float64)
        torch.testing.assert_close(rt.cone_density_per_mm2(e, 0.0, "left"), rt.cone_density_per_mm2(e, 180.0, "right"))
        torch.testing.assert_close(rt.cone_density_per_mm2(e, 90.0, "left"), rt.cone_density_per_mm2(e, 90.0, "right"))

    def test_nasal_denser_than_temporal(self):
        # Curcio et al. (1990): density is higher on the nasal than the temporal meridian at 5-15 deg
        e = torch.tensor([5.0, 10.0, 15.0], dtype=torch.float64)
        assert bool((rt.cone_density_per_mm2(e, 180.0) > rt.cone_density_per_mm2(e, 0.0)).all())

    def test_foveal_peak(self):
        assert float(rt.cone_density_per_mm2(0.0)) == 250000.0

    def test_visual_field_mapping(self):
        # right visual field -> nasal retina of the right eye (180°); upper field -> inferior (270°)
        assert visual_field_to_retinal_angle(1.0, 0.0) == pytest.approx(180.0)
        assert visual_field_to_retinal_angle(0.0, 1.0) == pytest.approx(270.0)
        d = cone_density_per_deg2([8.0], [0.0])
        nasal = float(rt.cone_density_per_mm2(8.0, 180.0))
        mag = (0.268 + 2 * 0.0003427 * 8 - 3 * 8.3309e-6 * 64) * float(rt.deg_to_mm(8.0)) / 8.0
        assert d[0] == pytest.approx(nasal * mag, rel=1e-12)

    def test_bad(self):
        with pytest.raises(ValueError, match=">= 0"):
            rt.cone_density_per_mm2(-1.0)
        with pytest.raises(ValueError, match="eye must be one of"):
            rt.cone_density_per_mm2(1.0, eye="middle")
        with pytest.raises(ValueError, match="Curcio table ends"):
            rt.cone_density_per_mm2(100.0)
