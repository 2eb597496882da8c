"""The front end with field optics (issue #16): ISETBio's optics ensemble on the exact low-rank path.

References: the definition itself, ISETBio's ``computeForOIensemble`` (K full retinal images through the
spectral path, each cone's K excitations mixed with ``computeMergingWeights``'s weights), computed here by
``forward_spectral``; today's single-PSF front end for one zone.
"""

import copy
import math

import numpy as np
import pytest
import torch

import retinatorch as rt

WL = rt.wavelengths_nm(450, 650, 50)
PIX = 1 / 20
SIZE = (16, 32)  # 0.8 x 1.6 deg around (5, 0): 5 zones at 0.8 deg spacing


def build(spacing=0.8, subject=6, **kw):
    fo = rt.FieldOptics.from_polans(
        subject,
        wavelengths_nm=WL,
        pixel_size_deg=PIX,
        image_size=SIZE,
        image_center_deg=(5.0, 0.0),
        zone_spacing_deg=spacing,
        **kw,
    )
    mosaic = rt.ConeMosaic.generate(size_deg=(1.2, 0.5), center_deg=(5.0, 0.0), seed=1)
    sampler = rt.ConeMosaicSampling(mosaic, wavelengths_nm=WL, pixel_size_deg=PIX, image_size=SIZE)
    return rt.FrontEnd(rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=WL), fo, sampler)


@pytest.fixture(scope="module")
def fe():
    return build()


def test_lowrank_equals_the_k_pass_definition(fe):
    # the bound is 1e-6 relative in float64; both run the same linear algebra in another order
    assert fe.field_optics and fe.n_zones == 5
    rgb = torch.rand(2, 3, *SIZE, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    a, b = fe(rgb), fe.forward_spectral(rgb)
    assert float(((a - b).abs() / b.abs()).max()) < 1e-10
    # each zone matters: the mix differs from any single zone's excitations
    w = fe.merging_weights()
    assert w.shape == (5, fe.sampler.n_cones) and torch.allclose(w.sum(0), torch.ones_like(w[0]))
    zone0 = rt.FrontEnd(fe.display, fe.zone_optics(0), fe.sampler)
    assert float(((zone0(rgb) - a).abs() / a).max()) > 1e-4


def test_batched_equals_per_sample_and_float32(fe):
    rgb = torch.rand(3, 3, *SIZE, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    out = fe(rgb)
    for i in range(3):
        torch.testing.assert_close(fe(rgb[i : i + 1])[0], out[i], rtol=1e-12, atol=0)
    out32 = fe(rgb.float())
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out32.double(), out, rtol=2e-5, atol=0)  # float32 FFT round-off, relative


def test_one_zone_is_todays_front_end():
    one = build(spacing=None)
    assert one.field_optics and one.n_zones == 1
    plain = rt.FrontEnd(one.display, one.zone_optics(0), one.sampler)
    rgb = torch.rand(2, 3, *SIZE, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(one(rgb), plain(rgb), rtol=0, atol=0)


def test_gradients_flow_through_every_zone():
    fe = build(learnable=("defocus_diopters",))
    rgb = torch.rand(1, 3, *SIZE, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    fe(rgb).sum().backward()
    grads = [fe.zone_optics(k).defocus_diopters.grad for k in range(fe.n_zones)]
    assert all(g is not None and float(g.abs()) > 0 for g in grads)


def test_state_is_never_stale(fe):
    rgb = torch.rand(1, 3, *SIZE, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    twin = build(subject=2)
    before, ref = fe(rgb), twin(rgb)
    saved = copy.deepcopy(fe.state_dict())
    fe.load_state_dict(twin.state_dict())
    torch.testing.assert_close(fe(rgb), ref, rtol=1e-12, atol=0)
    fe.load_state_dict(saved)
    torch.testing.assert_close(fe(rgb), before, rtol=1e-12, atol=0)
    with torch.no_grad():  # moving the zone centres moves the weights
        fe.optics.zone_centers_deg[0, 0] += 0.2
    moved = fe(rgb)
    assert float((moved - before).abs().max()) > 0
    torch.testing.assert_close(moved, fe.forward_spectral(rgb), rtol=1e-10, atol=0)
    with torch.no_grad():
        fe.optics.zone_centers_deg[0, 0] -= 0.2
        fe.optics.zone_centers_deg[0, 0] = float("nan")  # a non-finite centre: a clear error, never NaN
    with pytest.raises(ValueError, match="zone_centers_deg"):
        fe(rgb)
    with pytest.raises(ValueError, match="zone_centers_deg"):
        fe.forward_spectral(rgb)
    with torch.no_grad():
        fe.optics.zone_centers_deg.copy_(twin.optics.zone_centers_deg)
    with pytest.raises(ValueError, match=r"\(h, w\)"):
        fe.zone_windows(16.0, 32)


def test_human_builds_it_and_bad_input_is_clear():
    fe = rt.FrontEnd.human(
        image_size=SIZE,
        field_of_view_deg=SIZE[1] * PIX,
        wavelengths_nm=WL,
        mosaic_center_deg=(5.0, 0.0),
        subject=("polans", 6),
        zone_spacing_deg=0.8,
    )
    assert fe.n_zones == 5
    single = rt.FrontEnd.human(
        image_size=SIZE,
        field_of_view_deg=SIZE[1] * PIX,
        wavelengths_nm=WL,
        mosaic_center_deg=(5.0, 0.0),
        subject=("polans", 6),
    )
    assert not single.field_optics  # None: one eye measured at the mosaic centre, today's behaviour
    # the zone region and the central refraction reach the subject's optics (reference: FieldOptics built directly)
    kw = dict(image_size=SIZE, field_of_view_deg=SIZE[1] * PIX, wavelengths_nm=WL, mosaic_center_deg=(5.0, 0.0))
    region = rt.FrontEnd.human(subject=("polans", 6), zone_spacing_deg=0.8, zone_region_deg=(1.2, 0.4), **kw)
    direct = rt.FieldOptics.from_polans(
        6,
        wavelengths_nm=WL,
        pixel_size_deg=PIX,
        image_size=SIZE,
        image_center_deg=(5.0, 0.0),
        zone_spacing_deg=0.8,
        zone_region_deg=(1.2, 0.4),
    )
    torch.testing.assert_close(region.optics.zone_centers_deg, direct.zone_centers_deg, rtol=0, atol=0)
    assert region.n_zones == 2 != fe.n_zones  # the image's region holds 5
    raw = rt.FrontEnd.human(subject=("polans", 6), subtract_central_refraction=False, **kw)
    torch.testing.assert_close(
        raw.optics.zernike_um, rt.WavefrontOptics.polans_zernike(6, (5.0, 0.0), subtract_central_refraction=False)
    )
    assert not torch.allclose(raw.optics.zernike_um, single.optics.zernike_um)  # subject 6 is on ISETBio's list
    with pytest.raises(ValueError, match="max_zones"):  # refused before millions of zones are built
        rt.FrontEnd.human(subject=("polans", 6), zone_spacing_deg=1e-3, **kw)
    with pytest.raises(ValueError, match="max_zones"):
        rt.FrontEnd.human(subject=("polans", 6), zone_spacing_deg=0.8, zone_region_deg=(100, 100), **kw)
    with pytest.raises(ValueError, match="zone_region_deg needs zones"):
        rt.FrontEnd.human(subject=("polans", 6), zone_region_deg=(0.8, 0.4), **kw)
    with pytest.raises(ValueError, match="need a measured subject"):
        rt.FrontEnd.human(subtract_central_refraction=False, **kw)
    torch.testing.assert_close(single.optics.zernike_um, rt.WavefrontOptics.polans_zernike(6, (5.0, 0.0)))
    with pytest.raises(ValueError, match="subject must be"):
        rt.FrontEnd.human(image_size=SIZE, field_of_view_deg=1.6, subject=("thibos", 1))
    with pytest.raises(ValueError, match="needs a measured subject"):
        rt.FrontEnd.human(image_size=SIZE, field_of_view_deg=1.6, zone_spacing_deg=0.5)
    with pytest.raises(ValueError, match="zone_spacing_deg"):
        rt.FrontEnd.human(image_size=SIZE, field_of_view_deg=1.6, subject=("polans", 6), zone_spacing_deg=-1.0)
    # a cone that no zone reaches (the zones cover only a small region): an error at construction
    fo = rt.FieldOptics.from_polans(
        6,
        wavelengths_nm=WL,
        pixel_size_deg=PIX,
        image_size=SIZE,
        image_center_deg=(5.0, 0.0),
        zone_spacing_deg=0.2,
        zone_region_deg=(0.2, 0.2),
    )
    mosaic = rt.ConeMosaic.generate(size_deg=(1.2, 0.5), center_deg=(5.0, 0.0), seed=1)
    sampler = rt.ConeMosaicSampling(mosaic, wavelengths_nm=WL, pixel_size_deg=PIX, image_size=SIZE)
    with pytest.raises(ValueError, match="reached by no zone"):
        rt.FrontEnd(rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=WL), fo, sampler)


def test_windows_are_exact_and_smaller_than_the_image():
    # issue #16 §3: each zone is convolved over its cones' window (+ its PSF half-width) alone. Reference: K
    # low-rank passes over the whole image through the public per-zone tables, mixed with the merging weights
    # (the definition), and the K spectral passes; the windows hold every pixel whose light reaches the zone's
    # cones, so only round-off differs (float64)
    size = (16, 112)  # 0.8 x 5.6 deg around (5, 0)
    fo = rt.FieldOptics.from_polans(
        6, wavelengths_nm=WL, pixel_size_deg=PIX, image_size=size, image_center_deg=(5.0, 0.0), zone_spacing_deg=1.2
    )
    mosaic = rt.ConeMosaic.generate(size_deg=(5.2, 0.5), center_deg=(5.0, 0.0), seed=1)
    sampler = rt.ConeMosaicSampling(mosaic, wavelengths_nm=WL, pixel_size_deg=PIX, image_size=size)
    fe = rt.FrontEnd(rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=WL), fo, sampler)
    assert sampler.qe_rank > 1  # the eccentricity-varying cones' quantal efficiency: several ranks per type
    windows = fe.zone_windows(*size)
    assert len(windows) == fe.n_zones == 5
    for win in windows:  # a zone's cones lie within one spacing of its centre: 2 spacings + an aperture wide
        (_, _, c0, c1), (_, _, j0, j1) = win.output_box, win.input_box
        assert c1 - c0 <= 2 * 1.2 / PIX + 3 and j1 - j0 <= c1 - c0 + fo.zone_optics(win.zone).psf_size_px - 1
        assert j1 - j0 < 0.7 * size[1]  # so no zone reads the whole image
    rgb = torch.rand(2, 3, *size, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    out = fe(rgb)
    w = fe.merging_weights()
    ref = 0
    for k in range(fe.n_zones):
        t = fe.lowrank_tables(*size, torch.float64, "cpu", zone=k)
        ref = ref + w[k] * sampler.excitations_from_reduced(fe.reduced_images_lowrank(rgb, tables=t), tables=t.sampling)
    torch.testing.assert_close(out, ref, rtol=1e-11, atol=0)
    torch.testing.assert_close(out, fe.forward_spectral(rgb), rtol=1e-10, atol=0)
    # a memory budget of one zone and one image at a time (zones batched one by one, images in chunks of one):
    # the same numbers (the budget only splits the same sums)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(rt.frontend, "_ZONE_BATCH_BYTES", 1)
        torch.testing.assert_close(fe(rgb), out, rtol=1e-12, atol=0)
    # gradients to the image through the windows equal the whole-image passes' (the crops are exact)
    x = rgb[:1].clone().requires_grad_(True)
    (fe(x) * torch.linspace(0, 1, sampler.n_cones, dtype=torch.float64)).sum().backward()
    g = x.grad.clone()
    x.grad = None
    ref1 = sum(
        w[k]
        * sampler.excitations_from_reduced(
            fe.reduced_images_lowrank(x, tables=fe.lowrank_tables(*size, torch.float64, "cpu", zone=k)),
            tables=fe.lowrank_tables(*size, torch.float64, "cpu", zone=k).sampling,
        )
        for k in range(fe.n_zones)
    )
    (ref1 * torch.linspace(0, 1, sampler.n_cones, dtype=torch.float64)).sum().backward()
    torch.testing.assert_close(g, x.grad, rtol=1e-10, atol=1e-30)


def test_pruned_zones_change_no_excitation(fe):
    # #27 §5: a mosaic over the image's right part reaches 3 of the 5 zones. Reference: the same mosaic through the
    # whole 5-zone grid (fe's optics, built without receptors). The left-out zones weigh exactly zero on every cone
    # and the kept zones' weights are the same bits, so the same windows, batches and sums follow: equal to the bit,
    # on the zoned low-rank path and on the K-pass definition, with the off-axis falloff's ambient term included
    mosaic = rt.ConeMosaic.generate(size_deg=(0.25, 0.25), center_deg=(5.58, 0.0), seed=1)
    sampler = rt.ConeMosaicSampling(
        mosaic, wavelengths_nm=WL, pixel_size_deg=PIX, image_size=SIZE, image_center_deg=(5.0, 0.0)
    )
    full = rt.FrontEnd(fe.display, fe.optics, sampler)
    pruned_optics = rt.FieldOptics.from_polans(
        6,
        wavelengths_nm=WL,
        pixel_size_deg=PIX,
        image_size=SIZE,
        image_center_deg=(5.0, 0.0),
        zone_spacing_deg=0.8,
        receptor_positions_deg=sampler.positions_deg,
    )
    pruned = rt.FrontEnd(fe.display, pruned_optics, sampler)
    reach = (full.merging_weights() > 0).any(1)
    assert pruned.n_zones == int(reach.sum()) == 3 and full.n_zones == 5 and pruned.optics.off_axis_falloff
    assert torch.equal(pruned.merging_weights(), full.merging_weights()[reach])
    rgb = torch.rand(2, 3, *SIZE, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    assert torch.equal(pruned(rgb), full(rgb))
    assert torch.equal(pruned.forward_spectral(rgb), full.forward_spectral(rgb))
    # a front end whose cones move onto a left-out zone is refused, not mixed without it
    with torch.no_grad():
        sampler.positions_deg[:, 0] -= 1.2
    with pytest.raises(ValueError, match="left out"):
        pruned(rgb)


def test_human_builds_only_the_zones_over_the_mosaic(monkeypatch):
    # the case: zone_region_deg=(20, 20) at 1 deg spacing over a 2 deg image (here at (5, 0), 20x20 px, two
    # wavelengths: the counts do not depend on them), 492 zones on the grid. The zone optics are counted, and stood
    # in for by one optics (the counts need no PSFs; the numbers are tested above). Reference, independent of the
    # library's pruning: ISETBio's hexagonal grid written out here (its rule, as in tests/optics/test_zones.py), and
    # each node's nearest cone by brute force; a raised-cosine zone reaches the cones within one spacing
    built, stand_in = [], []
    real = rt.WavefrontOptics.from_polans

    def counted(cls, subject, center_deg, **kw):
        built.append(center_deg)
        if not stand_in:
            stand_in.append(real(subject, center_deg, **kw))
        return stand_in[0]

    monkeypatch.setattr(rt.WavefrontOptics, "from_polans", classmethod(counted))
    kw = dict(
        image_size=(20, 20),
        field_of_view_deg=2.0,
        display="LCD-Apple",
        wavelengths_nm=rt.wavelengths_nm(500, 600, 100),
        mosaic_center_deg=(5.0, 0.0),
        subject=("polans", 6),
        zone_spacing_deg=1.0,
        zone_region_deg=(20, 20),
        eccentricity_varying=False,
    )
    fe = rt.FrontEnd.human(**kw)
    s, dy = 1.0, math.sqrt(3) / 2
    nodes = np.array(
        [
            (j * s + (i % 2) * s / 2, i * dy)
            for i in range(math.ceil(20 / dy) + 2)
            for j in range(math.ceil(20 / s) + 2)
            if j * s + (i % 2) * s / 2 <= 20 and i * dy <= 20
        ]
    )
    nodes += np.array([5.0, 0.0]) - nodes.mean(0)
    assert len(nodes) == 492
    cones = fe.sampler.positions_deg.numpy()
    nearest = np.sqrt(((nodes[:, None] - cones[None]) ** 2).sum(-1)).min(1)
    expected = nodes[nearest < s]
    assert fe.n_zones == len(built) == len(expected) < 30  # (the rest of the 492 reach no cone)
    key = np.lexsort(expected.T)
    np.testing.assert_allclose(np.array(built)[np.lexsort(np.array(built).T)], expected[key], rtol=0, atol=1e-12)
    # every kept zone lies within one spacing of the mosaic's bounding box
    lo, hi = cones.min(0) - s, cones.max(0) + s
    assert bool(((np.array(built) > lo) & (np.array(built) < hi)).all())
    # prune_zones=False builds the whole grid (the 492 optics)
    built.clear()
    assert rt.FrontEnd.human(prune_zones=False, **kw).n_zones == len(built) == 492
    # a zone region smaller than the mosaic: the cones it misses are an error before any optics is built
    built.clear()
    with pytest.raises(ValueError, match="reached by no zone"):
        rt.FrontEnd.human(**{**kw, "zone_spacing_deg": 0.2, "zone_region_deg": (0.4, 0.4)})
    assert built == []
    with pytest.raises(TypeError, match="prune_zones"):
        rt.FrontEnd.human(prune_zones="yes", **kw)
