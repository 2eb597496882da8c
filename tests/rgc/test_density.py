"""Watson's (2014) midget RGC RF density against an independent hand computation of the paper's formula."""

import math

import numpy as np
import pytest
import torch

import retinatorch as rt
from retinatorch.rgc import watson_mrgc_density_at

# Watson (2014) J. Vis. 14(7):15, doi:10.1167/14.7.15, Table 1 (a_k, r_2,k, r_e,k), typed here from the paper
# independently of data/rgc/: the meridians of the right eye's visual field.
TABLE1 = {
    "temporal": (0.9851, 1.058, 22.14),
    "superior": (0.9935, 1.035, 16.35),
    "nasal": (0.9729, 1.084, 7.633),
    "inferior": (0.996, 0.9932, 12.13),
}
DC0 = 14804.6  # peak cone density, deg^-2 (Watson 2014, section 3)


def hand_density(r, meridian):
    """Eq. 8 written out: 2 d_c(0) (1 + r/41.03)^-1 [a (1 + r/r2)^-2 + (1 - a) exp(-r/re)], ON + OFF, per deg²."""
    a, r2, re = TABLE1[meridian]
    return 2 * DC0 / (1 + r / 41.03) * (a * (1 + r / r2) ** -2 + (1 - a) * math.exp(-r / re))


class TestWatsonDensity:
    @pytest.mark.parametrize("meridian", list(TABLE1))
    def test_formula_0_to_40_deg(self, meridian):
        ecc = np.linspace(0.0, 40.0, 81)
        got = rt.watson_mrgc_density(torch.as_tensor(ecc), meridian).numpy()
        want = np.array([hand_density(r, meridian) for r in ecc])
        np.testing.assert_allclose(got, want, rtol=1e-13)  # the same closed form: round-off only

    def test_published_peaks(self):
        # Watson (2014), his summary table: peak mRGCf density 29,609.2 deg^-2, the minimum ON-centre spacing
        # 0.5299 arcmin (to its 4 printed digits), the peak RGCf density 33,162.3 = 1.12 x 29,609.2
        assert float(rt.watson_mrgc_density(0.0)) == pytest.approx(29609.2, abs=1e-9)
        assert float(rt.watson_mrgc_spacing_deg(0.0, subtype="on")) * 60 == pytest.approx(0.5299, abs=5e-5)
        assert 1.12 * float(rt.watson_mrgc_density(0.0)) == pytest.approx(33162.3, abs=0.05)

    def test_on_off_halves(self):
        e = torch.tensor([0.0, 3.0, 17.5])
        both = rt.watson_mrgc_density(e, "superior")
        for sub in ("on", "off"):
            torch.testing.assert_close(rt.watson_mrgc_density(e, "superior", subtype=sub), both / 2)
            torch.testing.assert_close(
                rt.watson_mrgc_spacing_deg(e, "superior", subtype=sub),
                math.sqrt(2) * rt.watson_mrgc_spacing_deg(e, "superior"),
            )

    def test_spacing_is_hexagonal(self):
        d = rt.watson_mrgc_density(7.0, "nasal", subtype="on")
        s = rt.watson_mrgc_spacing_deg(7.0, "nasal", subtype="on")
        assert float(2 / (math.sqrt(3) * s**2)) == pytest.approx(float(d), rel=1e-12)

    def test_angles_match_meridians(self):
        e = torch.linspace(0.0, 30.0, 7, dtype=torch.float64)
        for k, name in enumerate(rt.rgc.MERIDIANS):
            torch.testing.assert_close(rt.watson_mrgc_density(e, 90.0 * k), rt.watson_mrgc_density(e, name))

    def test_elliptical_interpolation(self):
        # Watson's rule between meridians: s(x, y) = (1/r) sqrt(x² s_h² + y² s_v²), here at 30 deg polar angle
        # (temporal and superior), computed from the meridian spacings
        r, theta = 6.0, math.radians(30.0)
        s_h = float(rt.watson_mrgc_spacing_deg(r, "temporal"))
        s_v = float(rt.watson_mrgc_spacing_deg(r, "superior"))
        want = math.sqrt((r * math.cos(theta) * s_h) ** 2 + (r * math.sin(theta) * s_v) ** 2) / r
        assert float(rt.watson_mrgc_spacing_deg(r, 30.0)) == pytest.approx(want, rel=1e-12)
        # the quadrant picks the meridians: 210 deg lies between nasal and inferior
        s_h, s_v = (float(rt.watson_mrgc_spacing_deg(r, m)) for m in ("nasal", "inferior"))
        want = math.sqrt((math.cos(theta) * s_h) ** 2 + (math.sin(theta) * s_v) ** 2)
        assert float(rt.watson_mrgc_spacing_deg(r, 210.0)) == pytest.approx(want, rel=1e-12)

    def test_positions_and_eyes(self):
        # right eye: +x is the temporal field, +y superior; the left eye mirrors x
        r = 8.0
        for (x, y), name in (((r, 0), "temporal"), ((0, r), "superior"), ((-r, 0), "nasal"), ((0, -r), "inferior")):
            want = hand_density(r, name)
            assert float(watson_mrgc_density_at(x, y, "right")) == pytest.approx(want, rel=1e-12)
        assert float(watson_mrgc_density_at(-r, 0, "left")) == pytest.approx(hand_density(r, "temporal"), rel=1e-12)

    def test_dtype_follows_input(self):
        assert rt.watson_mrgc_density(torch.tensor([1.0], dtype=torch.float32)).dtype == torch.float32
        assert rt.watson_mrgc_density(2.0).dtype == torch.float64

    @pytest.mark.parametrize(
        "args, kwargs, match",
        [
            ((-1.0,), {}, "eccentricity_deg must be >= 0"),
            ((float("nan"),), {}, "eccentricity_deg must be finite"),
            ((1.0, "north"), {}, "meridian must be one of"),
            ((1.0,), {"subtype": "both"}, "subtype must be one of"),
        ],
    )
    def test_bad_inputs(self, args, kwargs, match):
        with pytest.raises(ValueError, match=match):
            rt.watson_mrgc_density(*args, **kwargs)
