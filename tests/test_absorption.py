"""retinatorch.absorption: Beer–Lambert written once (issue #26 §2).

References are analytic: 1 - 10^(-D A) and 10^(-d delta) at hand-picked values, the thin-layer limit
alpha ~ ln(10) D A, and the identity absorptance = 1 - transmittance of the same layer.
"""

import math

import torch

import retinatorch as rt
from retinatorch.absorption import absorptance, transmittance


class TestBeerLambert:
    def test_values(self):
        one = torch.tensor(1.0, dtype=torch.float64)
        assert abs(float(absorptance(one, one)) - 0.9) < 1e-16  # 1 - 10^-1
        assert abs(float(transmittance(0.35 * one, one)) - 10 ** (-0.35)) < 1e-16

    def test_thin_layer_limit(self):
        # alpha = 1 - exp(-ln10 D A) = ln10 D A (1 - ln10 D A / 2 + ...): at D A = 1e-6 the relative gap is 1.2e-6
        a = float(absorptance(torch.tensor(1e-6, dtype=torch.float64), torch.tensor(1.0, dtype=torch.float64)))
        assert abs(a / (math.log(10) * 1e-6) - 1) < 2e-6

    def test_complement_and_broadcast(self):
        d = torch.tensor([[0.1], [0.5]], dtype=torch.float64)
        spectrum = torch.linspace(0, 1, 5, dtype=torch.float64)
        assert torch.allclose(absorptance(d, spectrum), 1 - transmittance(d, spectrum), rtol=0, atol=1e-15)
        assert absorptance(d, spectrum).shape == (2, 5)

    def test_dtype_follows(self):
        a = absorptance(torch.tensor(0.3, dtype=torch.float32), torch.ones(3, dtype=torch.float32))
        assert a.dtype == torch.float32

    def test_gradcheck(self):
        d = torch.tensor([0.2, 0.4], dtype=torch.float64, requires_grad=True)
        s = torch.tensor([0.9, 0.3], dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(absorptance, (d, s)) and torch.autograd.gradcheck(transmittance, (d, s))

    def test_lens_uses_it(self):
        wl = rt.wavelengths_nm(400, 700, 50)
        unit = rt.datasets.pigments.lens_unit_density(wl)
        assert torch.equal(
            rt.optics.pigments.lens_transmittance(wl, 1.3), transmittance(torch.tensor(1.3, dtype=torch.float64), unit)
        )
