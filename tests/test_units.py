"""retinatorch.units: the Watson (2014) map's magnifications, written once (issue #26 §2).

The references are independent of the code under test: a central finite difference of the Watson polynomial, and
the paper's Appendix 6 coefficients typed out here.
"""

import numpy as np
import pytest
import torch

import retinatorch as rt
from retinatorch import units


def _watson_by_hand(d):
    # Watson (2014) J. Vis. 14(7):15, Appendix 6: r = 0.268 d + 0.0003427 d^2 - 8.3309e-6 d^3 (mm, deg)
    return 0.268 * d + 0.0003427 * d**2 - 8.3309e-6 * d**3


class TestMagnification:
    def test_radial_is_the_derivative(self):
        # a central difference of step 1e-4 deg on a cubic has truncation error c3 h^2 ~ 1e-13 and round-off
        # ~ 1e-16 / 1e-4 = 1e-12: 1e-9 is far above both and far below any wrong coefficient (>= 1e-6)
        d = torch.linspace(0.1, 60.0, 40, dtype=torch.float64)
        h = 1e-4
        fd = (_watson_by_hand(d + h) - _watson_by_hand(d - h)) / (2 * h)
        assert torch.allclose(units.mm_per_deg(d), fd, rtol=0, atol=1e-9)

    def test_area_is_radial_times_tangential(self):
        d = np.linspace(0.5, 60.0, 25)
        expected = (0.268 + 2 * 0.0003427 * d - 3 * 8.3309e-6 * d**2) * _watson_by_hand(d) / d
        np.testing.assert_allclose(units.area_magnification_mm2_per_deg2(d), expected, rtol=1e-14)

    def test_fovea_limit(self):
        # r(d)/d -> 0.268 mm/deg as d -> 0, so the area factor -> 0.268^2 (exact at 0, continuous beside it)
        assert float(units.area_magnification_mm2_per_deg2(0.0)) == pytest.approx(0.268**2, rel=1e-15)
        assert float(units.area_magnification_mm2_per_deg2(1e-6)) == pytest.approx(0.268**2, rel=1e-5)

    def test_numpy_and_tensor_agree_and_dtype_follows(self):
        d = np.linspace(0.0, 30.0, 7)
        t64 = units.area_magnification_mm2_per_deg2(torch.as_tensor(d))
        np.testing.assert_allclose(t64.numpy(), units.area_magnification_mm2_per_deg2(d), rtol=1e-15)
        t32 = units.area_magnification_mm2_per_deg2(torch.as_tensor(d, dtype=torch.float32))
        assert t32.dtype == torch.float32
        assert units.mm_per_deg(torch.tensor([1.0], dtype=torch.float32)).dtype == torch.float32

    def test_symmetric_in_sign(self):
        assert float(units.mm_per_deg(-7.0)) == float(units.mm_per_deg(7.0))
        assert float(units.area_magnification_mm2_per_deg2(-7.0)) == float(units.area_magnification_mm2_per_deg2(7.0))

    def test_gradcheck(self):
        d = torch.tensor([0.5, 3.0, 20.0], dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(units.area_magnification_mm2_per_deg2, (d,))
        assert torch.autograd.gradcheck(units.mm_per_deg, (d,))

    def test_bad_input(self):
        with pytest.raises(ValueError, match="eccentricity_deg"):
            units.mm_per_deg(float("nan"))
        with pytest.raises(ValueError, match="eccentricity_deg"):
            units.area_magnification_mm2_per_deg2(torch.tensor([float("inf")]))
        with pytest.raises(ValueError, match="eccentricity_deg"):
            units.area_magnification_mm2_per_deg2(np.array([1.0, np.nan]))

    def test_density_uses_the_map(self):
        # the cone density per deg^2 is the per-mm^2 density times the area magnification (Curcio x Watson)
        x = np.array([0.0, 2.0, 9.0])
        per_deg2 = rt.mosaic.cone_density_per_deg2(x, np.zeros_like(x))
        angle = rt.mosaic.visual_field_to_retinal_angle(x, np.zeros_like(x))
        per_mm2 = rt.mosaic.cone_density_per_mm2(torch.as_tensor(x), torch.as_tensor(angle)).numpy()
        np.testing.assert_allclose(per_deg2, per_mm2 * units.area_magnification_mm2_per_deg2(x), rtol=1e-14)
