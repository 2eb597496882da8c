"""FieldOptics (issue #16): K zone optics measured at ISETBio's zone centres, and their merging weights.

References: the subjects' own coefficients at each zone centre (``WavefrontOptics.polans_zernike`` /
``jaeken_artal_zernike``, themselves tested against the published data), ISETBio's zone grid and weights
(``retinatorch.optics.zones``, tested by hand against ISETBio's rule).
"""

import pytest
import torch

import retinatorch as rt
from retinatorch.optics import zones

WL = rt.wavelengths_nm(500, 600, 50)
PIX = 1 / 20  # coarse pixels: small PSF plans (each zone builds one), the same 1.6 x 0.8 deg field
SIZE = (16, 32)


def polans(**kw):
    args = dict(wavelengths_nm=WL, pixel_size_deg=PIX, image_size=SIZE, image_center_deg=(5.0, 0.0))
    args.update(kw)
    return rt.FieldOptics.from_polans(**args)


@pytest.fixture(scope="module")
def fo6():
    return polans(subject=6, zone_spacing_deg=0.8)


def test_polans_zones_are_the_subject_at_each_centre(fo6):
    fo = fo6
    expected = zones.zone_grid_deg(0.8, (SIZE[1] * PIX, SIZE[0] * PIX), (5.0, 0.0))  # the image field, centred on it
    torch.testing.assert_close(fo.zone_centers_deg, expected)
    for k in range(fo.n_zones):
        z = rt.WavefrontOptics.polans_zernike(6, tuple(expected[k].tolist()))
        torch.testing.assert_close(fo.zone_optics(k).zernike_um, z, rtol=0, atol=0)
        assert fo.zone_optics(k).image_center_deg == (5.0, 0.0) and fo.zone_optics(k).pupil_diameter_mm == 3.0
    # rank 1 is subject 6 (ISETBio's ranking), and a region larger than the image gives more zones
    torch.testing.assert_close(
        polans(subject_rank=1, zone_spacing_deg=0.8).zone_optics(2).zernike_um, fo.zone_optics(2).zernike_um
    )
    assert polans(subject=6, zone_spacing_deg=0.8, zone_region_deg=(3.0, 2.0)).n_zones > fo.n_zones


def test_one_zone_is_todays_optics():
    fo = polans(subject=3, zone_spacing_deg=None)
    assert fo.n_zones == 1 and fo.zone_spacing_deg is None
    ref = rt.WavefrontOptics.from_polans(3, (5.0, 0.0), wavelengths_nm=WL, pixel_size_deg=PIX, pupil_diameter_mm=3.0)
    torch.testing.assert_close(fo.zone_optics(0).psf(), ref.psf(), rtol=0, atol=0)
    assert torch.equal(fo.merging_weights(torch.rand(7, 2) * 100), torch.ones(1, 7))  # everywhere, no spacing


def test_forward_is_each_zones_image_and_weights_follow_the_formula(fo6):
    fo = fo6
    x = torch.rand(2, 3, *SIZE, dtype=torch.float64)
    out = fo(x)
    assert out.shape == (2, fo.n_zones, 3, *SIZE)
    for k in (0, fo.n_zones - 1):
        torch.testing.assert_close(out[:, k], fo.zone_optics(k)(x), rtol=0, atol=0)
    p = torch.tensor([[5.0, 0.0], [4.4, 0.3], [5.7, -0.35]], dtype=torch.float64)
    torch.testing.assert_close(fo.merging_weights(p), zones.merging_weights(p, fo.zone_centers_deg, 0.8))
    g = rt.FieldOptics(list(fo.zones), fo.zone_centers_deg, zone_spacing_deg=0.8, weighting="Gaussian").merging_weights(
        p
    )
    torch.testing.assert_close(g, zones.merging_weights(p, fo.zone_centers_deg, 0.8, weighting="Gaussian"))


def test_jaeken_artal_uses_the_horizontal_data_off_the_meridian_and_says_so():
    with pytest.warns(UserWarning, match="off the horizontal meridian"):
        fo = rt.FieldOptics.from_jaeken_artal(
            15,
            "right",
            wavelengths_nm=WL,
            pixel_size_deg=PIX,
            image_size=(24, 48),
            image_center_deg=(5.0, 0.0),
            zone_spacing_deg=0.8,
        )
    for k in range(fo.n_zones):
        x = float(fo.zone_centers_deg[k, 0])
        z = rt.WavefrontOptics.jaeken_artal_zernike(15, "right", (x, 0.0))
        torch.testing.assert_close(fo.zone_optics(k).zernike_um[: z.shape[0]], z, rtol=0, atol=0)


def test_state_dict_from_a_differently_built_twin():
    a, b = polans(subject=6, zone_spacing_deg=None), polans(subject=2, zone_spacing_deg=None)
    x = torch.rand(1, 3, *SIZE, dtype=torch.float64)
    assert (a(x) - b(x)).abs().max() > 0
    a.load_state_dict(b.state_dict())
    torch.testing.assert_close(a(x), b(x), rtol=1e-12, atol=0)


def test_bad_input_is_a_clear_error(fo6):
    o = rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=PIX)
    with pytest.raises(ValueError, match="at least one zone"):
        rt.FieldOptics([], torch.zeros(0, 2))
    with pytest.raises(TypeError, match=r"zone_optics\[1\] must be a WavefrontOptics"):
        rt.FieldOptics([o, "optics"], torch.zeros(2, 2), zone_spacing_deg=1.0)
    with pytest.raises(ValueError, match="shape \\(2, 2\\)"):
        rt.FieldOptics([o, o], torch.zeros(3, 2), zone_spacing_deg=1.0)
    with pytest.raises(ValueError, match="zone_spacing_deg is required"):
        rt.FieldOptics([o, o], torch.zeros(2, 2))
    with pytest.raises(ValueError, match="zone_spacing_deg"):
        polans(subject=6, zone_spacing_deg=0.0)
    other = rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=PIX / 2)
    with pytest.raises(ValueError, match="pixel_size_deg"):
        rt.FieldOptics([o, other], torch.zeros(2, 2), zone_spacing_deg=1.0)
    with pytest.raises(ValueError, match="weighting"):
        rt.FieldOptics([o], torch.zeros(1, 2), weighting="cosine")
    with pytest.raises(ValueError, match="left"):  # Polans et al. measured right eyes only
        polans(subject=6, eye="left", zone_spacing_deg=0.8)
    with pytest.raises(ValueError, match="horizontal"):  # a zone beyond the data's 40 deg
        polans(subject=6, zone_spacing_deg=0.8, image_center_deg=(39.9, 0.0))
    with pytest.raises(ValueError, match="subject"):  # subject numbers are the published, 1-based ones
        polans(subject=0, zone_spacing_deg=0.8)
    fo = fo6
    with pytest.raises(ValueError, match="zone index"):
        fo.zone_optics(fo.n_zones)
    with pytest.raises(ValueError, match="reached by no zone"):
        fo.merging_weights(torch.tensor([[0.0, 0.0]]))


def test_receptor_positions_build_only_the_zones_that_reach_them(fo6, monkeypatch):
    # #27 §5: the zones of the grid that reach none of the receptors are left out before any optics is built.
    # Reference: fo6, the whole 5-zone grid built without receptors, and each centre's distance to its nearest
    # receptor by hand (a raised-cosine zone reaches the receptors within one spacing, 0.8 deg)
    p = torch.tensor([[5.6, 0.0], [5.7, -0.2], [5.8, 0.1]], dtype=torch.float64)
    reach = torch.cdist(fo6.zone_centers_deg, p).min(1).values < 0.8
    assert 1 < int(reach.sum()) < fo6.n_zones  # some zones kept, some left out
    built = []
    real = rt.WavefrontOptics.from_polans
    monkeypatch.setattr(
        rt.WavefrontOptics, "from_polans", classmethod(lambda cls, *a, **k: built.append(a[1]) or real(*a, **k))
    )
    fo = polans(subject=6, zone_spacing_deg=0.8, receptor_positions_deg=p)
    assert fo.n_zones == len(built) == int(reach.sum())  # one optics per kept zone, none for the others
    assert torch.equal(fo.zone_centers_deg, fo6.zone_centers_deg[reach])  # in the grid's order
    assert torch.equal(fo.left_out_centers_deg, fo6.zone_centers_deg[~reach])
    kept = torch.nonzero(reach).flatten().tolist()
    for k, j in enumerate(kept):
        torch.testing.assert_close(fo.zone_optics(k).zernike_um, fo6.zone_optics(j).zernike_um, rtol=0, atol=0)
    # the receptors' weights: the whole grid's rows for the kept zones, to the bit; the others' rows are zero
    w6 = fo6.merging_weights(p)
    assert torch.equal(fo.merging_weights(p), w6[reach]) and not bool(w6[~reach].any())
    # receptors that a left-out zone would reach (the mosaic moved): refused, not mixed without it
    with pytest.raises(ValueError, match="left out"):
        fo.merging_weights(torch.tensor([[4.3, 0.0]], dtype=torch.float64))
    # a mosaic that no zone reaches, and one that the zones reach only in part: clear errors before any optics
    built.clear()
    with pytest.raises(ValueError, match="no zone of the 5-zone grid"):
        polans(subject=6, zone_spacing_deg=0.8, receptor_positions_deg=torch.tensor([[15.0, 0.0]]))
    with pytest.raises(ValueError, match=r"reached by no zone.*\(7, 0\) deg"):
        polans(subject=6, zone_spacing_deg=0.8, receptor_positions_deg=torch.tensor([[5.0, 0.0], [7.0, 0.0]]))
    with pytest.raises(ValueError, match="no receptor"):
        polans(subject=6, zone_spacing_deg=0.8, receptor_positions_deg=torch.zeros(0, 2))
    with pytest.raises(ValueError, match=r"receptor_positions_deg must have shape \(N, 2\)"):
        polans(subject=6, zone_spacing_deg=0.8, receptor_positions_deg=torch.zeros(3))
    assert built == []
    with pytest.raises(ValueError, match="left_out_centers_deg"):
        rt.FieldOptics([fo.zone_optics(0)], torch.zeros(1, 2), left_out_centers_deg=torch.ones(1, 2))
