import math

import pytest
import torch

import retinatorch as rt


@pytest.fixture(scope="module")
def mosaic():
    return rt.ConeMosaic.generate(size_deg=1.0, center_deg=(2.0, 0.0), seed=4)


def smooth(x, y):
    return 2.0 + torch.sin(2 * math.pi * 1.5 * (x - 2.0)) * torch.cos(2 * math.pi * 1.0 * y)


def test_round_trip_smooth_field(mosaic):
    # a 1.5 c/deg field (range 1..3) sampled by the cones and rendered back: linear interpolation's error
    # grows as h²|f''|: ~1e-2 for all cones (spacing ~0.02 deg), more for the sparser L, M and S lattices
    p = mosaic.positions_deg
    values = smooth(p[:, 0], p[:, 1])[None]
    to_img = rt.MosaicToImage(mosaic, 64, mode="single")
    img = to_img(values)[0, 0]
    pix = 1.0 / 64
    xs = 2.0 + (torch.arange(64, dtype=torch.float64) - 31.5) * pix
    ys = (31.5 - torch.arange(64, dtype=torch.float64)) * pix
    ref = smooth(xs[None, :], ys[:, None])
    inner = slice(4, 60)
    assert float((img[inner, inner] - ref[inner, inner]).abs().max()) < 0.02

    # per-type planes each reproduce the same field (S cones are sparse: looser)
    lms = rt.MosaicToImage(mosaic, 64)(values)[0]
    for c, tol in ((0, 0.06), (1, 0.1)):
        assert float((lms[c][inner, inner] - ref[inner, inner]).abs().max()) < tol
    # S cones (10%, ~3x the spacing): only the mean error is small
    assert float((lms[2][inner, inner] - ref[inner, inner]).abs().mean()) < 0.05


def test_shapes_gradient_and_constant(mosaic):
    to_img = rt.MosaicToImage(mosaic, (20, 30))
    v = torch.full((3, mosaic.n_cones), 7.0, dtype=torch.float64, requires_grad=True)
    out = to_img(v)
    assert out.shape == (3, 3, 20, 30)
    torch.testing.assert_close(out, torch.full_like(out, 7.0))  # weights sum to 1
    out.sum().backward()
    assert torch.isfinite(v.grad).all()
    assert abs(float(v.grad.sum()) - 3 * 3 * 20 * 30) < 1e-9


def test_bad(mosaic):
    with pytest.raises(ValueError, match="mode must be one of"):
        rt.MosaicToImage(mosaic, 8, mode="rgb")
    with pytest.raises(ValueError, match="cones per row"):
        rt.MosaicToImage(mosaic, 8)(torch.zeros(1, 3))
