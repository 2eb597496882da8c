"""The optics zones across the field (issue #16): ISETBio's hexagonal zone grid and merging weights.

References: ISETBio's ``oiSamplingGridFromStruct`` and ``computeMergingWeights`` (isetbio/isetbio,
``cones/cmosaic/@cMosaic/oiEnsembleGenerate.m``), worked by hand below for its own demo's settings, and the weight
formulas evaluated independently (NumPy, element by element).
"""

import math

import numpy as np
import pytest
import torch

from retinatorch.optics import zones

R3 = math.sqrt(3)


def test_isetbio_demo_grid_by_hand():
    # ISETBio's large-field demos (a 4x18 deg mosaic at (5.5, 0); oiSamplingGridStruct widthDegs 3, heightDegs 16,
    # spacingDegs 2): dx = 2, dy = sqrt(3); 4 columns, 12 rows are tried; even rows keep x = 0, 2 and odd rows
    # x = 1, 3 (x <= 3), rows 0..9 keep y <= 16 (9·sqrt3 = 15.6, 10·sqrt3 = 17.3): 10 rows x 2 = 20 zones, whose mean
    # (1.5, 4.5·sqrt3) moves to (5.5, 0)
    c = zones.zone_grid_deg(2.0, (3.0, 16.0), (5.5, 0.0))
    assert c.shape == (20, 2) and c.dtype == torch.float64
    expected = sorted(
        (5.5 + x - 1.5, (row - 4.5) * R3) for row in range(10) for x in ((0.0, 2.0) if row % 2 == 0 else (1.0, 3.0))
    )
    assert np.allclose(sorted(map(tuple, c.tolist())), expected, atol=1e-12)
    # sorted by distance from the fovea: (4, -sqrt3/2) d²=16.75, then (4, 1.5·sqrt3) d²=22.75, (5, sqrt3/2) d²=25.75
    torch.testing.assert_close(
        c[:3], torch.tensor([[4.0, -R3 / 2], [4.0, 1.5 * R3], [5.0, R3 / 2]], dtype=torch.float64)
    )
    assert bool((torch.diff((c**2).sum(1)) >= -1e-12).all())


@pytest.mark.parametrize(
    ("spacing", "size", "count"),
    [
        (1.0, (0.0, 0.0), 1),  # one node at the centre: today's single-PSF front end
        (0.5, (1.0, 0.0), 3),  # one row: x = 0, 0.5, 1
        (1.0, (1.0, 1.0), 3),  # row 0: x = 0, 1; row 1 (y = 0.866): x = 0.5 (1.5 > 1)
        (2.0, (8.0, 2.0), 9),  # row 0: 0,2,4,6,8 (5); row 1 (y = 1.73): 1,3,5,7 (4)
    ],
)
def test_zone_counts_follow_the_rule(spacing, size, count):
    c = zones.zone_grid_deg(spacing, size, (3.0, -1.0))
    assert c.shape[0] == count
    torch.testing.assert_close(c.mean(0), torch.tensor([3.0, -1.0], dtype=torch.float64))  # centred on the region


def _weights_by_hand(p, z, s, kind):
    raw = np.zeros((len(z), len(p)))
    for k in range(len(z)):
        for n in range(len(p)):
            d = max(0.01, math.hypot(p[n][0] - z[k][0], p[n][1] - z[k][1]))
            raw[k, n] = (
                0.5 * (1 + math.cos(math.pi * min(1.0, d / s)))
                if kind == "raised cosine"
                else math.exp(-0.5 * (d / (s / 2)) ** 2)
            )
    return raw / raw.sum(0)


@pytest.mark.parametrize("kind", zones.WEIGHTINGS)
def test_weights_equal_the_formula(kind):
    g = torch.Generator().manual_seed(0)
    z = zones.zone_grid_deg(1.0, (3.0, 2.0), (2.0, 0.5))
    p = torch.rand(200, 2, generator=g, dtype=torch.float64) * torch.tensor([3.0, 2.0]) + torch.tensor([0.5, -0.5])
    w = zones.merging_weights(p, z, 1.0, weighting=kind)
    ref = _weights_by_hand(p.tolist(), z.tolist(), 1.0, kind)
    np.testing.assert_allclose(w.numpy(), ref, rtol=1e-12, atol=1e-15)  # the same double arithmetic
    torch.testing.assert_close(w.sum(0), torch.ones(200, dtype=torch.float64), rtol=0, atol=1e-14)
    if kind == "raised cosine":  # compact support: zero beyond one spacing
        d = torch.cdist(z, p)
        assert bool((w[d >= 1.0] == 0).all())


def test_distance_floor_and_single_zone():
    z = torch.tensor([[0.0, 0.0], [0.005, 0.0]], dtype=torch.float64)
    w = zones.merging_weights(torch.zeros(1, 2, dtype=torch.float64), z, 1.0)
    torch.testing.assert_close(w[:, 0], torch.tensor([0.5, 0.5], dtype=torch.float64))  # both floored at 0.01 deg
    one = zones.merging_weights(torch.rand(5, 2, dtype=torch.float64) * 0.5, z[:1], 1.0)
    assert torch.equal(one, torch.ones(1, 5, dtype=torch.float64))


def test_gradients_float32_and_extremes():
    z = zones.zone_grid_deg(1.0, (2.0, 1.0), (0.0, 0.0))
    p = (torch.rand(6, 2, dtype=torch.float64) - 0.5).requires_grad_()
    for kind in zones.WEIGHTINGS:
        assert torch.autograd.gradcheck(lambda q, kind=kind: zones.merging_weights(q, z, 1.0, weighting=kind), (p,))
        w32 = zones.merging_weights(p.detach().float(), z, 1.0, weighting=kind)
        assert w32.dtype == torch.float32
        torch.testing.assert_close(
            w32.double(), zones.merging_weights(p.detach(), z, 1.0, weighting=kind), atol=1e-6, rtol=0
        )
    # a very fine or very coarse grid stays finite and normalised
    for s in (0.02, 1e3):
        w = zones.merging_weights(
            torch.zeros(3, 2, dtype=torch.float64), zones.zone_grid_deg(s, (0.01, 0.01), (0, 0)), s
        )
        assert bool(torch.isfinite(w).all()) and torch.allclose(w.sum(0), torch.ones(3, dtype=torch.float64))


def test_bad_input_is_a_clear_error():
    z = zones.zone_grid_deg(1.0, (1.0, 1.0), (0.0, 0.0))
    with pytest.raises(ValueError, match="zone_spacing_deg"):
        zones.zone_grid_deg(0.0, (1.0, 1.0), (0.0, 0.0))
    with pytest.raises(ValueError, match="zone_spacing_deg"):
        zones.merging_weights(torch.zeros(1, 2), z, -1.0)
    with pytest.raises(ValueError, match="distance floor"):  # below ISETBio's 0.01 deg floor no zone reaches anything
        zones.merging_weights(torch.zeros(1, 2), z, 0.005)
    with pytest.raises(ValueError, match="region_size_deg"):
        zones.zone_grid_deg(1.0, (-1.0, 1.0), (0.0, 0.0))
    with pytest.raises(ValueError, match="weighting"):
        zones.merging_weights(torch.zeros(1, 2), z, 1.0, weighting="gaussian")  # ISETBio's name is 'Gaussian'
    with pytest.raises(ValueError, match="positions_deg must have shape"):
        zones.merging_weights(torch.zeros(3), z, 1.0)
    # a cone beyond one spacing of every raised-cosine zone: ISETBio divides by zero; here an error that says where
    with pytest.raises(ValueError, match=r"reached by no zone.*\(5, 0\) deg"):
        zones.merging_weights(torch.tensor([[0.0, 0.0], [5.0, 0.0]]), z, 1.0)
    with pytest.raises(ValueError, match="reached by no zone"):  # the Gaussian underflows far away
        zones.merging_weights(torch.tensor([[500.0, 0.0]], dtype=torch.float64), z, 1.0, weighting="Gaussian")


def test_reach_is_where_the_raw_weight_becomes_zero():
    # two zones, one on the receptor (raw weight 1) and one at distance d: w = raw(d) / (1 + raw(d)) is zero exactly
    # when raw(d) is. Raised cosine: 1 + cos(pi) = 0 from one spacing on. Gaussian (sigma = s/2): exp(-x) underflows
    # to 0 in float64 past x = 745.13 (IEEE 754: the least subnormal is 4.9e-324 = exp(-744.44)), so the reach is
    # sigma sqrt(2 * 746); just inside it the weight is a subnormal, still > 0
    assert zones.zone_reach_deg(0.7) == 0.7
    assert zones.zone_reach_deg(1.0, weighting="Gaussian") == pytest.approx(0.5 * math.sqrt(1492), rel=1e-15)
    for kind in zones.WEIGHTINGS:
        r = zones.zone_reach_deg(1.0, weighting=kind)
        for d, positive in ((r * (1 + 1e-9), False), (r * 1.5, False), (r * 0.999, True)):
            w = zones.merging_weights(
                torch.zeros(1, 2, dtype=torch.float64),
                torch.tensor([[0.0, 0.0], [d, 0.0]], dtype=torch.float64),
                1.0,
                weighting=kind,
            )
            assert (float(w[1, 0]) > 0) == positive, (kind, d)


@pytest.mark.parametrize("kind", zones.WEIGHTINGS)
def test_zones_reaching_leaves_out_exactly_the_zones_that_weigh_nothing(kind):
    # reference: each centre's nearest receptor by brute force (NumPy, every pair) against the reach above
    s = 0.5 if kind == "raised cosine" else 0.1  # (the Gaussian reaches 19.3 spacings)
    centers = zones.zone_grid_deg(s, (8.0, 6.0), (1.0, 0.0))
    p = np.random.default_rng(0).uniform([-0.5, -0.4], [0.7, 0.3], size=(300, 2))
    nearest = np.sqrt(((centers.numpy()[:, None] - p[None]) ** 2).sum(-1)).min(1)
    reach = s if kind == "raised cosine" else 0.5 * s * math.sqrt(2 * 746)
    keep = zones.zones_reaching(torch.as_tensor(p), centers, s, weighting=kind)
    assert keep.dtype == torch.bool and keep.shape == (len(centers),)
    np.testing.assert_array_equal(keep.numpy(), nearest < reach + 1e-6)
    assert 0 < int(keep.sum()) < len(centers) // 2
    # the whole grid's weights are zero on the left-out rows, and the kept zones alone give the kept rows' very bits
    # (each distance computed on its own, the zones summed one after another: a zero adds nothing)
    w = zones.merging_weights(torch.as_tensor(p), centers, s, weighting=kind)
    assert torch.equal(w[~keep], torch.zeros_like(w[~keep]))
    assert torch.equal(zones.merging_weights(torch.as_tensor(p), centers[keep], s, weighting=kind), w[keep])
    # a receptor far from every zone: no zone reaches it
    assert not bool(zones.zones_reaching(torch.tensor([[50.0, 0.0]]), centers, s, weighting=kind).any())


def test_zones_reaching_bad_input_is_a_clear_error():
    z = zones.zone_grid_deg(1.0, (1.0, 1.0), (0.0, 0.0))
    with pytest.raises(ValueError, match="no receptor"):
        zones.zones_reaching(torch.zeros(0, 2), z, 1.0)
    with pytest.raises(ValueError, match="positions_deg must have shape"):
        zones.zones_reaching(torch.zeros(3), z, 1.0)
    with pytest.raises(ValueError, match="zone_spacing_deg"):
        zones.zones_reaching(torch.zeros(1, 2), z, 0.0)
    with pytest.raises(ValueError, match="weighting"):
        zones.zones_reaching(torch.zeros(1, 2), z, 1.0, weighting="gaussian")
    with pytest.raises(ValueError, match="positions_deg"):
        zones.zones_reaching(torch.tensor([[float("nan"), 0.0]]), z, 1.0)
