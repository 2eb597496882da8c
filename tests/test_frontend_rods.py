"""FrontEnd.human(..., rods=True) (issue #17): cones and rods as ReceptorResponses, rods on the low-rank path.

References: the plain spectral path (display -> optics -> RodSampling) for the low-rank rods (same arithmetic in
another order: round-off), the front end without rods for the cones (bit for bit), and the rod stages alone.
"""

import pytest
import torch

import retinatorch as rt
from retinatorch.frontend import ReceptorResponses


@pytest.fixture(scope="module")
def plain():
    return rt.FrontEnd.human(image_size=(48, 48), field_of_view_deg=0.75, mosaic_center_deg=(10.0, 0.0))


@pytest.fixture(scope="module")
def fe():
    return rt.FrontEnd.human(image_size=(48, 48), field_of_view_deg=0.75, mosaic_center_deg=(10.0, 0.0), rods=True)


def test_outputs_tell_cones_and_rods_apart(fe, plain):
    x = torch.rand(2, 3, 48, 48, dtype=torch.float64)
    out = fe(x)
    assert isinstance(out, ReceptorResponses)
    cones, rods = out
    assert cones.shape == (2, fe.sampler.n_cones) and rods.shape == (2, fe.rod_sampler.n_rods)
    assert fe.rod_sampler.n_rods > 5 * fe.sampler.n_cones  # ~13 rods per cone at 10 deg (Curcio)
    assert torch.equal(plain(x), out.cones)  # rods=False output unchanged


def test_lowrank_rods_equal_the_spectral_path(fe):
    x = torch.rand(3, 3, 48, 48, dtype=torch.float64)
    low = fe(x).rods
    spectral = fe.rod_sampler(fe.optics(fe.display(x)))
    torch.testing.assert_close(low, spectral, rtol=1e-10, atol=0)
    torch.testing.assert_close(fe.forward_spectral(x).rods, spectral)
    assert fe.rod_effective_kernels().shape[:2] == (fe.rod_sampler.qe_rank, 3)
    # float32 within float32 round-off, batched == per sample
    torch.testing.assert_close(fe(x.float()).rods.double(), low, rtol=2e-5, atol=0)
    torch.testing.assert_close(torch.cat([fe(x[i : i + 1]).rods for i in range(3)]), low, rtol=1e-12, atol=0)


def test_rod_kernels_follow_an_edit(fe):
    x = torch.rand(1, 3, 48, 48, dtype=torch.float64)
    before = fe.rod_excitations(x)
    with torch.no_grad():
        fe.display.spd_quanta.mul_(2.0)
    try:
        torch.testing.assert_close(fe.rod_excitations(x), 2 * before)
    finally:
        with torch.no_grad():
            fe.display.spd_quanta.div_(2.0)
    # an ambient light (through the off-axis falloff and the PSF) agrees with the spectral path too
    assert fe.optics.off_axis_falloff
    saved = fe.display.ambient_quanta.clone()
    with torch.no_grad():
        fe.display.ambient_quanta.copy_(fe.display.spd_quanta.sum(0).abs() * 0.05)
    try:
        torch.testing.assert_close(fe.rod_excitations(x), fe.rod_sampler(fe.optics(fe.display(x))), rtol=1e-10, atol=0)
    finally:
        with torch.no_grad():
            fe.display.ambient_quanta.copy_(saved)


def test_video_photocurrents_and_gradients():
    fe = rt.FrontEnd.human(
        image_size=(24, 24), field_of_view_deg=0.3, mosaic_center_deg=(10.0, 0.0), rods=True, photocurrent="foveal"
    )
    assert fe.rod_photocurrent.params == rt.photocurrent.ROD
    v = torch.rand(1, 6, 3, 24, 24, dtype=torch.float64, requires_grad=True)
    out = fe(v, dt_s=0.01)
    assert out.cones.shape[:2] == (1, 6) and out.rods.shape == (1, 6, fe.rod_sampler.n_rods)
    # the currents follow the rods' own rates: each rod's current lies between the rod preset's steady states
    # (PhotocurrentODE.steady_state, an independent solve) at the rates of its brightest and dimmest frames (no slow
    # feedback in the preset: no overshoot), to round-off; and the display's mean luminance (about 380 scotopic td)
    # drives every rod past the preset's half-suppression rate (near 100 R*/s, tests/photocurrent)
    with torch.no_grad():
        rate = fe.rod_excitations(v[0].detach()) / fe.rod_sampler.integration_time_s  # (6, N) R*/s
        _, dimmest = fe.rod_photocurrent.steady_state(rate.min(0).values)
        _, brightest = fe.rod_photocurrent.steady_state(rate.max(0).values)
    current = out.rods.detach()[0].abs()
    assert bool((current <= dimmest.abs() + 1e-12).all()) and bool((current >= brightest.abs() - 1e-12).all())
    assert float(rate.min()) > 2e2
    (out.cones.sum() + out.rods.sum()).backward()
    assert torch.isfinite(v.grad).all()


def test_bad_input():
    with pytest.raises(TypeError, match="rods must be True or False"):
        rt.FrontEnd.human(image_size=(16, 16), field_of_view_deg=0.3, mosaic_center_deg=(10.0, 0.0), rods="yes")
    with pytest.raises(ValueError, match="rod-free zone"):
        rt.FrontEnd.human(image_size=(8, 8), field_of_view_deg=0.08, rods=True)


def test_no_rods_error(plain):
    with pytest.raises(ValueError, match="has no rods"):
        plain.rod_excitations(torch.rand(1, 3, 48, 48))
