"""MidgetRGCLayer: centre minus surround against the dense weights, gradients, batching, filter, errors."""

import math
from pathlib import Path

import pytest
import torch

import retinatorch as rt
from retinatorch.rgc import MidgetRGCLayer, MidgetRGCLayerDefaults, MidgetRGCMosaic, temporal_impulse_response

from ..private_access import private_accesses

_BUILT = {}


def built(center=(5.0, 0.0), size=0.3):
    if (center, size) not in _BUILT:
        cones = rt.ConeMosaic.generate(size_deg=size, center_deg=center)
        _BUILT[center, size] = cones, MidgetRGCMosaic.generate(cones)
    return _BUILT[center, size]


def dense_reference(m, x):
    """polarity x (C x - S x) with the dense (M, N) weights: the equation, independently of the layer's CSR path."""
    c = m.center_weights.to_dense().to(x.dtype)
    s = m.surround_weights.to_dense().to(x.dtype)
    return m.polarity.to(x.dtype) * (x @ c.T - x @ s.T)


class TestLinear:
    def test_uniform_field(self):
        # a uniform field drives the centre with 1 and the surround with its integrated sensitivity ratio
        cones, m = built()
        r = MidgetRGCLayer(m)(torch.ones(1, cones.n_cones, dtype=torch.float64))[0]
        torch.testing.assert_close(r, m.polarity * (1 - m.surround_to_center_ratio), rtol=1e-12, atol=1e-15)

    def test_equals_dense_weights(self):
        cones, m = built()
        x = torch.rand(3, cones.n_cones, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        torch.testing.assert_close(MidgetRGCLayer(m)(x), dense_reference(m, x), rtol=1e-12, atol=1e-12)

    def test_batched_equals_per_sample(self):
        cones, m = built()
        layer = MidgetRGCLayer(m)
        x = torch.rand(4, 2, cones.n_cones, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        whole = layer(x)
        assert whole.shape == (4, 2, m.n_cells)
        for b in range(4):
            torch.testing.assert_close(whole[b], layer(x[b]), rtol=1e-14, atol=0)

    def test_float32_follows_float64(self):
        cones, m = built()
        layer = MidgetRGCLayer(m)
        x = torch.rand(2, cones.n_cones, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
        y32 = layer(x.float())
        assert y32.dtype == torch.float32
        torch.testing.assert_close(y32.double(), layer(x), rtol=1e-5, atol=1e-6)  # float32 round-off

    def test_gradcheck_inputs_and_learnable_weights(self):
        cones, m = built((10.0, 0.0), 0.12)  # a few dozen cones: gradcheck's cost grows with their number
        layer = MidgetRGCLayer(m, learnable=("center_weights", "surround_weights"))
        assert {n for n, _ in layer.named_parameters()} == {"center_weights_values", "surround_weights_values"}
        x = torch.rand(1, cones.n_cones, dtype=torch.float64, requires_grad=True)

        assert torch.autograd.gradcheck(lambda x: layer(x), (x,))
        # the weights' gradients against the dense reference's
        y = layer(x.detach())
        y.sum().backward()
        cw = m.center_weights.to_dense().clone().requires_grad_(True)
        ref = (m.polarity.double() * (x.detach() @ cw.T)).sum()
        ref.backward()
        mask = m.center_weights.to_dense() != 0
        torch.testing.assert_close(
            torch.sparse_csr_tensor(
                m.center_weights.crow_indices(),
                m.center_weights.col_indices(),
                layer.center_weights_values.grad,
                size=m.center_weights.shape,
                check_invariants=True,
            ).to_dense(),
            cw.grad * mask,
            rtol=1e-12,
            atol=1e-12,
        )
        assert layer.surround_weights_values.grad is not None and bool(
            layer.surround_weights_values.grad.abs().sum() > 0
        )

    def test_state_dict_from_a_twin(self):
        cones, m = built()
        a = MidgetRGCLayer(m, learnable="center_weights")
        b = MidgetRGCLayer(m, learnable="center_weights")
        with torch.no_grad():
            b.center_weights_values.mul_(2.0)
        a.load_state_dict(b.state_dict())
        x = torch.rand(1, cones.n_cones, dtype=torch.float64)
        torch.testing.assert_close(a(x), b(x))

    def test_in_place_edit_reaches_float32_inputs(self):
        # the float32 weights are kept between calls: an in-place edit of the float64 buffer must rebuild them
        cones, m = built()
        layer = MidgetRGCLayer(m)
        x = torch.rand(2, cones.n_cones, generator=torch.Generator().manual_seed(4))
        before = layer(x)
        with torch.no_grad():
            layer.surround_weights_values.zero_()
        center_only = m.polarity.double() * (x.double() @ m.center_weights.to_dense().T)
        torch.testing.assert_close(layer(x).double(), center_only, rtol=1e-5, atol=1e-6)
        assert not torch.allclose(before.double(), center_only, rtol=1e-3, atol=1e-3)


class TestStf:
    def test_band_pass(self):
        # the spatial transfer function of a centre minus a wider, weaker surround is band-pass: gratings sampled at
        # the cones (no optics), amplitude from a cosine and a sine phase, averaged over cells near 5 deg. At 0
        # c/deg the response is 1 - 0.5 (C&K's ratio); it rises where the surround averages the grating out and
        # falls where the centre does (its cones span ~0.05 deg)
        cones, m = built((5.0, 0.0), 0.8)
        layer = MidgetRGCLayer(m)
        pos = cones.positions_deg
        middle = (m.positions_deg - torch.tensor([5.0, 0.0], dtype=torch.float64)).norm(dim=1) < 0.1

        def amplitude(f):
            phase = 2 * math.pi * f * pos[:, 0]
            g = torch.stack([torch.cos(phase), torch.sin(phase)])
            return float(layer(g)[:, middle].norm(dim=0).mean())

        a0, mid, high = amplitude(0.0), max(amplitude(f) for f in (2.0, 4.0, 8.0)), amplitude(40.0)
        assert a0 == pytest.approx(1 - float(m.surround_to_center_ratio[middle].mean()), rel=1e-6)
        assert mid > 1.4 * a0
        assert high < 0.5 * mid


class TestOptions:
    def test_temporal_filter_impulse_response(self):
        cones, m = built()
        layer = MidgetRGCLayer(m, temporal_filter=True)
        dt, t = 0.002, 200
        x = torch.zeros(1, t, cones.n_cones, dtype=torch.float64)
        x[0, 0] = 1.0  # a unit impulse of a uniform field in the first frame
        y = layer(x, dt_s=dt)
        taps = temporal_impulse_response(dt)
        steady = MidgetRGCLayer(m)(torch.ones(1, cones.n_cones, dtype=torch.float64))[0]
        torch.testing.assert_close(y[0, : taps.numel()], taps[:, None] * steady, rtol=1e-12, atol=1e-15)
        # the documented form: peak near tau1 (30 ms), a negative lobe later, integral 1 - beta = 0.4
        assert abs(float(taps.argmax()) * dt - 0.030) < 0.004
        assert float(taps.min()) < 0
        assert float(taps.sum()) == pytest.approx(0.4, abs=2e-3)
        with pytest.raises(ValueError, match="dt_s"):
            layer(x)

    def test_relu_and_contrast(self):
        cones, m = built()
        layer = MidgetRGCLayer(m, nonlinearity="relu", input_contrast=True)
        x = 100 + torch.rand(2, cones.n_cones, dtype=torch.float64)
        y = layer(x)
        assert float(y.min()) >= 0
        ref = torch.stack([x[:, cones.cone_types == k].mean(1) for k in range(3)], 1)[:, cones.cone_types]
        linear = MidgetRGCLayer(m)(x / ref - 1)  # contrast about each type's mean
        torch.testing.assert_close(y, torch.relu(linear))
        # a uniform field is no contrast, whatever each type's level (the types' sensitivities): no response
        level = torch.tensor([7.0, 5.0, 0.5], dtype=torch.float64)[cones.cone_types][None]
        assert float(layer(level).abs().max()) < 1e-12
        assert float(MidgetRGCLayer(m)(level).abs().max()) > 0.1  # raw excitations mix the types

    def test_noise_seeded(self):
        cones, m = built()
        layer = MidgetRGCLayer(m, noise_sd=0.5)
        x = torch.zeros(64, cones.n_cones, dtype=torch.float64)
        a = layer(x, generator=torch.Generator().manual_seed(3))
        b = layer(x, generator=torch.Generator().manual_seed(3))
        assert torch.equal(a, b)
        assert float(a.std()) == pytest.approx(0.5, rel=0.05)

    def test_params_dataclass(self):
        _, m = built()
        layer = MidgetRGCLayer(m, MidgetRGCLayerDefaults(nonlinearity="softplus", noise_sd=0.1))
        assert layer.nonlinearity == "softplus" and layer.noise_sd == 0.1
        assert (
            MidgetRGCLayer(m, MidgetRGCLayerDefaults(nonlinearity="softplus"), nonlinearity="relu").nonlinearity
            == "relu"
        )


class TestErrors:
    def test_bad_inputs(self):
        cones, m = built()
        layer = MidgetRGCLayer(m)
        with pytest.raises(ValueError, match=f"x must have {cones.n_cones} cones"):
            layer(torch.zeros(1, cones.n_cones + 1))
        x = torch.zeros(1, cones.n_cones)
        x[0, 3] = float("nan")
        with pytest.raises(ValueError, match="x must be finite"):
            layer(x)
        with pytest.raises(ValueError, match=r"\(B, N\)"):
            layer(torch.zeros(cones.n_cones))
        with pytest.raises(TypeError, match="floating-point"):
            layer(torch.zeros(1, cones.n_cones, dtype=torch.int64))

    def test_bad_arguments(self):
        _, m = built()
        with pytest.raises(TypeError, match="mrgc_mosaic must be a MidgetRGCMosaic"):
            MidgetRGCLayer("m")
        with pytest.raises(ValueError, match="nonlinearity must be one of"):
            MidgetRGCLayer(m, nonlinearity="tanh")
        with pytest.raises(ValueError, match="learnable must be one of"):
            MidgetRGCLayer(m, learnable=("polarity",))
        with pytest.raises(ValueError, match="noise_sd"):
            MidgetRGCLayer(m, noise_sd=-1.0)

    def test_no_private_attribute_of_another_object(self):
        for mod in (rt.rgc.layer, rt.rgc.mosaic, rt.rgc.density):
            bad = private_accesses(Path(mod.__file__).read_text(), mod.__package__)
            assert not bad, "\n".join(bad)
