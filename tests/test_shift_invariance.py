"""The shift-invariance criterion (issue #16, §4): cone differences in Poisson standard deviations.

References: the definition z = (E_a - E_b)/sqrt(E_a) evaluated from each front end's own noise-free excitations,
and the radius found independently (the nearest cone whose |z| reaches the criterion).
"""

import pytest
import torch

import retinatorch as rt

SIZE = 24


@pytest.fixture(scope="module")
def pair():
    a = rt.FrontEnd.human(
        image_size=SIZE, field_of_view_deg=0.3, display="LCD-Apple", wavelengths_nm=rt.wavelengths_nm(450, 650, 50)
    )
    o = a.optics
    blurred = rt.WavefrontOptics.from_thibos(
        3.0,
        wavelengths_nm=o.wavelengths_nm,
        pixel_size_deg=o.pixel_size_deg,
        image_size=(SIZE, SIZE),
        defocus_diopters=0.5,
    )
    return a, rt.FrontEnd(a.display, blurred, a.sampler)


def test_z_is_the_definition(pair):
    a, b = pair
    rgb = torch.rand(2, 3, SIZE, SIZE, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    z = rt.shift_invariance_z(a, b, rgb)
    ea, eb = a.mean_excitations(rgb), b.mean_excitations(rgb)
    torch.testing.assert_close(z, (ea - eb) / ea.sqrt(), rtol=1e-12, atol=0)
    assert float(z.abs().max()) > 1  # half a diopter is visible in photon noise at these light levels
    assert torch.equal(rt.shift_invariance_z(a, a, rgb), torch.zeros_like(z))


def test_field_radius(pair):
    a, b = pair
    rgb = torch.rand(1, 3, SIZE, SIZE, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    z = rt.shift_invariance_z(a, b, rgb)[0].abs()
    crit = float(z.median())
    out = rt.shift_invariant_field_deg(b, a, rgb, center_deg=(0.0, 0.0), criterion=crit)
    p = a.sampler.positions_deg
    dist = torch.hypot(p[:, 0], p[:, 1])
    assert out["limited"] and out["radius_deg"] == pytest.approx(float(dist[z >= crit].min()), abs=1e-12)
    assert out["diameter_deg"] == pytest.approx(2 * out["radius_deg"])
    same = rt.shift_invariant_field_deg(a, a, rgb, center_deg=(0.0, 0.0))
    assert not same["limited"] and same["radius_deg"] == pytest.approx(float(dist.max()))  # a lower bound


def test_bad_input(pair):
    a, b = pair
    rgb = torch.rand(1, 3, SIZE, SIZE, dtype=torch.float64)
    other = rt.FrontEnd.human(
        image_size=SIZE,
        field_of_view_deg=0.3,
        display="LCD-Apple",
        seed=5,
        wavelengths_nm=rt.wavelengths_nm(450, 650, 50),
    )
    with pytest.raises(ValueError, match="share a cone mosaic"):
        rt.shift_invariance_z(a, other, rgb)
    with pytest.raises(TypeError, match="front_end_b must be a FrontEnd"):
        rt.shift_invariance_z(a, "optics", rgb)
    with pytest.raises(ValueError, match="criterion"):
        rt.shift_invariant_field_deg(b, a, rgb, center_deg=(0, 0), criterion=0.0)


def test_auto_zone_spacing_picks_the_coarsest_within_the_criterion():
    # issue #16 §4: "auto" = the coarsest spacing whose zoning error stays below the criterion against a dense
    # reference. Reference for the check: the z of each tried front end against the reference, computed here
    # directly, and the rule applied by hand
    wl = rt.wavelengths_nm(450, 650, 100)
    kw = dict(
        image_size=(12, 40),
        field_of_view_deg=1.6,
        wavelengths_nm=wl,
        mosaic_center_deg=(8.0, 0.0),
        subject=("polans", 6),
    )
    built = {}

    def make(spacing):
        if spacing not in built:
            built[spacing] = rt.FrontEnd.human(zone_spacing_deg=spacing, **kw)
        return built[spacing]

    fe = rt.FrontEnd.human(zone_spacing_deg="auto", **kw)
    choice = fe.zone_spacing_choice
    assert isinstance(choice, rt.ZoneSpacingChoice) and choice.reference_spacing_deg == 0.5
    spacings = [row[0] for row in choice.table]
    assert spacings == list(rt.frontend.DEFAULTS.auto_zone_spacings_deg[: len(spacings)])
    ref = built[0.5] = choice.reference
    assert ref.optics.zone_spacing_deg == 0.5 and ref.n_zones > 1
    built[choice.spacing_deg] = choice.front_end
    rgb = rt.scene.dead_leaves(40, batch_size=2, generator=torch.Generator().manual_seed(0))[..., :12, :40]
    for spacing, n_zones, z in choice.table:
        assert make(spacing).n_zones == n_zones
        assert z == pytest.approx(float(rt.shift_invariance_z(ref, make(spacing), rgb).abs().max()), rel=1e-9)
    within = [row for row in choice.table if row[2] < 1.0]
    assert (within and choice.spacing_deg == within[0][0]) or (not within and choice.spacing_deg == 0.5)
    assert all(row[2] >= 1.0 for row in choice.table[:-1])  # it stopped at the first spacing within
    assert fe.optics.zone_spacing_deg == choice.spacing_deg
    # extremes: a loose criterion takes the coarsest candidate, an impossible one the reference
    loose = rt.auto_zone_spacing(make, rgb, spacings_deg=(4.0, 1.0), reference_spacing_deg=0.5, criterion=1e9)
    assert loose.spacing_deg == 4.0 and len(loose.table) == 1
    tight = rt.auto_zone_spacing(make, rgb, spacings_deg=(1.0,), reference_spacing_deg=0.5, criterion=1e-12)
    assert tight.spacing_deg == 0.5 and tight.front_end is ref and tight.table[0][2] > 0
    with pytest.raises(ValueError, match="spacings_deg"):
        rt.auto_zone_spacing(make, rgb, spacings_deg=(1.0, 2.0), reference_spacing_deg=0.5)
    with pytest.raises(TypeError, match="spacings_deg"):  # not a string's characters
        rt.auto_zone_spacing(make, rgb, spacings_deg="421", reference_spacing_deg=0.5)
    with pytest.raises(ValueError, match="B >= 1"):  # no probe image is no evidence
        rt.auto_zone_spacing(make, rgb[:0], spacings_deg=(2.0,), reference_spacing_deg=0.5)
    with pytest.raises(TypeError, match="make_front_end"):
        rt.auto_zone_spacing(3, rgb, spacings_deg=(2.0,), reference_spacing_deg=0.5)
    with pytest.raises(ValueError, match="zone_spacing_deg"):
        rt.FrontEnd.human(zone_spacing_deg="dense", **kw)
