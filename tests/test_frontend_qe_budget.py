"""The quantal efficiency's rank from an error budget in photon-noise units (issue #18 §1, ``QERankChoice``).

The reference for every number is the same front end at the sampler's full rank (``qe_error_budget_sd=0``), whose
low-rank path equals the spectral path to float64 round-off (tests/test_frontend.py); the bound is the analytic
one of :class:`~retinatorch.frontend.QERankChoice`, recomputed here from the stages' public tables.
"""

import copy
import math

import pytest
import torch

import retinatorch as rt
import retinatorch.frontend as frontend_module

SIZE, FOV = 48, 1.6  # 2 arcmin pixels: a mosaic whose cones span 0.3-1.1 deg (their quantal efficiency varies)


def _front_end(budget=None, **kw):
    return rt.FrontEnd.human(
        image_size=SIZE, field_of_view_deg=FOV, mosaic_center_deg=(0.3, 0.0), qe_error_budget_sd=budget, **kw
    )


@pytest.fixture(scope="module")
def built():
    return _front_end()  # the default budget


@pytest.fixture
def pair(built):
    """(the default budget, the same stages at the full rank); copies, so a test may edit them."""
    fe = copy.deepcopy(built)
    return fe, _twin(fe, 0.0)


def _twin(fe, budget):
    return rt.FrontEnd(fe.display, fe.optics, fe.sampler, qe_error_budget_sd=budget)


def _images():
    """Dead leaves, each primary alone at full drive (the spectra farthest from the white's), white and black/white
    bars: the extremes of what the display shows."""
    g = torch.Generator().manual_seed(3)
    leaves = rt.scene.dead_leaves(SIZE, batch_size=2, generator=g).double()
    prim = torch.zeros(3, 3, SIZE, SIZE, dtype=torch.float64)
    for k in range(3):
        prim[k, k] = 1.0
    white = torch.ones(1, 3, SIZE, SIZE, dtype=torch.float64)
    bars = ((torch.arange(SIZE) // 3) % 2).double().expand(1, 3, SIZE, SIZE).contiguous()
    return torch.cat([leaves, prim, white, bars])


def _bound_per_cone(fe):
    """β_n(R_c) of QERankChoice's docstring from the public tables (R_c: the rank cone n's type uses)."""
    s, d, o = fe.sampler, fe.display, fe.optics
    q = s.quantal_efficiency
    r = fe.qe_rank
    used = torch.tensor(fe.qe_rank_choice.used_ranks)[s.cone_types]  # (N,)
    coeff = s.qe_coefficients[:, :r] * (torch.arange(r)[None] < used[:, None])  # each type's first R_c terms
    approx = torch.einsum("nr,nrl->nl", coeff, s.qe_basis[s.cone_types, :r])
    white = (d.spd_quanta.sum(0) + d.ambient_quanta) * o.lens_transmittance() * o.irradiance_factor()
    return s.integration_time_s * s.aperture_area_m2 * ((q - approx).abs() * white * s.delta_nm).sum(-1)


class TestBound:
    def test_error_of_every_cone_within_its_bound(self, pair):
        # the bound is rigorous for any image the display shows: checked on the extremes of its gamut
        fe, exact = pair
        assert fe.qe_rank < exact.qe_rank  # the budget truncates (else the test checks nothing)
        rgb = _images()
        err = (fe(rgb) - exact(rgb)).abs()
        bound = _bound_per_cone(fe)
        assert bool((err <= bound * (1 + 1e-9) + 1e-12).all())
        # and the bound is not vacuous: the primaries reach a good part of it somewhere
        assert float((err / bound).max()) > 0.1

    def test_error_in_poisson_sds_within_the_budget(self, pair):
        # the white field, in Poisson SDs at its own mean excitation per type: at most the reported bound_sd,
        # which is at most the budget
        fe, exact = pair
        choice = fe.qe_rank_choice
        white = torch.ones(1, 3, SIZE, SIZE, dtype=torch.float64)
        ref = exact(white)[0]
        err = (fe(white)[0] - ref).abs()
        for c in range(3):
            idx = fe.sampler.cone_types == c
            z = float(err[idx].max() / ref[idx].mean().sqrt())
            assert z <= choice.bound_sd[c] * 1.05 <= 0.1 * 1.05  # 5%: the off-axis falloff lowers the mean
            assert choice.mean_excitation[c] == pytest.approx(float(ref[idx].mean()), rel=0.05)

    def test_rank_is_the_smallest_within_the_budget(self, pair):
        fe, exact = pair
        choice = fe.qe_rank_choice
        assert choice.full_rank == exact.qe_rank == fe.sampler.qe_rank
        bounds = torch.tensor(choice.bounds_sd, dtype=torch.float64)  # (3, full rank)
        ok = (bounds <= 0.1).all(0)
        assert choice.rank == int(ok.nonzero()[0]) + 1
        assert choice.used_ranks == choice.type_ranks  # (every type has cones; the pigments are fixed)
        assert choice.bound_sd == tuple(float(bounds[c, choice.used_ranks[c] - 1]) for c in range(3))
        assert exact.qe_rank_choice.rank == choice.full_rank  # budget 0: the full rank
        assert _twin(fe, 1e9).qe_rank == 1

    def test_default_budget(self, pair):
        fe, _ = pair
        assert fe.qe_error_budget_sd == rt.FrontEndDefaults().qe_error_budget_sd == 0.1
        direct = rt.FrontEnd(fe.display, fe.optics, fe.sampler)
        assert direct.qe_error_budget_sd is None and direct.qe_rank == fe.sampler.qe_rank

    def test_learnable_pigments_keep_the_full_rank(self):
        fe = _front_end(0.1, observer=rt.Observer(learnable=("macular_peak_density",)))
        assert fe.qe_rank == fe.sampler.qe_rank
        assert fe.qe_rank_choice.used_ranks == (fe.sampler.qe_rank,) * 3


@pytest.fixture(scope="module")
def wide():
    """A 4 deg field, whose L and M cones need rank 3 and the S cones rank 2 at the default budget (the
    benchmark's field): the types then use different ranks."""
    fe = rt.FrontEnd.human(image_size=64, field_of_view_deg=4.0)
    assert fe.qe_rank_choice.type_ranks == (3, 3, 2)
    return fe


class TestPerTypeRanks:
    """Each type's cones use their own rank (issue #18 §1): the S cones' third coefficient is zero, and the static
    path computes the 8 reduced images the types use instead of 9 (``ConeMosaicSampling.excitations_from_planes``)."""

    def test_each_cone_within_the_bound_of_its_types_rank(self, wide):
        exact = _twin(wide, 0.0)
        assert wide.qe_rank_choice.used_ranks == (3, 3, 2)
        g = torch.Generator().manual_seed(7)
        rgb = torch.cat(
            [
                torch.eye(3, dtype=torch.float64)[:, :, None, None].expand(3, 3, 64, 64),
                rt.scene.dead_leaves(64, batch_size=2, generator=g).double(),
            ]
        )
        err = (wide(rgb) - exact(rgb)).abs()
        bound = _bound_per_cone(wide)
        assert bool((err <= bound * (1 + 1e-9) + 1e-12).all())
        s_cones = wide.sampler.cone_types == 2
        # the S cones really use rank 2: their error exceeds what rank 3 would allow somewhere (so this checks it)
        rank3 = _bound_per_cone(rt.FrontEnd(wide.display, wide.optics, wide.sampler, qe_error_budget_sd=0.012))
        assert float((err[:, s_cones] / rank3[s_cones]).max()) > 1.0
        z = float((err[:, s_cones].amax(0) / torch.tensor(wide.qe_rank_choice.mean_excitation[2]).sqrt()).max())
        assert z <= wide.qe_rank_choice.bound_sd[2] <= 0.1

    def test_static_path_equals_the_reduced_images_composition(self, wide):
        # the plane path (8 images) against the public composition of all 9 reduced images and the sampling
        # tables, whose S coefficients beyond rank 2 are zero: the same sums, float64 round-off
        rgb = rt.scene.dead_leaves(64, batch_size=3, generator=torch.Generator().manual_seed(8)).double()
        t = wide.lowrank_tables(64, 64, torch.float64, "cpu")
        s_rows = t.sampling.coefficients[wide.sampler.cone_types == 2]
        assert bool((s_rows[:, 2:] == 0).all()) and bool((s_rows[:, :2] != 0).any())
        ref = wide.sampler.excitations_from_reduced(wide.reduced_images_lowrank(rgb, tables=t), tables=t.sampling)
        torch.testing.assert_close(wide.mean_excitations(rgb), ref, rtol=1e-11, atol=0)
        still = wide.mean_excitations(rgb, eye_positions_deg=torch.zeros(3, 2, dtype=torch.float64))
        torch.testing.assert_close(still, ref, rtol=1e-9, atol=0)  # the moving path: the same truncation

    def test_float32_and_gradients(self, wide):
        rgb = rt.scene.dead_leaves(64, batch_size=2, generator=torch.Generator().manual_seed(9)).double()
        a = wide(rgb)
        b = copy.deepcopy(wide).float()(rgb.float())
        torch.testing.assert_close(b.double(), a, rtol=2e-4, atol=1e-3 * float(a.abs().max()))
        x = rgb[:1].clone().requires_grad_(True)
        probe = torch.randn(1, wide.sampler.n_cones, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        (wide(x) * probe).sum().backward()
        assert torch.isfinite(x.grad).all() and float(x.grad.abs().max()) > 0


class TestExcitationsFromPlanes:
    def test_bad_input(self, wide):
        s = wide.sampler
        t = s.static_sampling_tables(64, 64)
        planes = torch.zeros(1, 8, 64, 64, dtype=torch.float64)
        with pytest.raises(ValueError, match="type_ranks"):
            s.excitations_from_planes(planes, (3, 3), tables=t)
        with pytest.raises(ValueError, match="planes must be"):
            s.excitations_from_planes(planes, (3, 3, 3), tables=t)
        with pytest.raises(ValueError, match=r"type_ranks\[2\]"):
            s.excitations_from_planes(torch.zeros(1, 6, 64, 64, dtype=torch.float64), (3, 3, 0), tables=t)
        with pytest.raises(ValueError, match="tables are for"):
            s.excitations_from_planes(torch.zeros(1, 8, 32, 32, dtype=torch.float64), (3, 3, 2), tables=t)
        with pytest.raises(TypeError, match="planes"):
            s.excitations_from_planes(planes.numpy(), (3, 3, 2), tables=t)

    def test_equals_reduced_images_with_zero_coefficients(self, wide):
        # full-rank planes through excitations_from_planes at ranks (R, R, R) equal excitations_from_reduced
        s = wide.sampler
        r = s.qe_rank
        red = torch.rand(2, 3, r, 64, 64, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
        a = s.excitations_from_planes(red.reshape(2, 3 * r, 64, 64), (r, r, r))
        torch.testing.assert_close(a, s.excitations_from_reduced(red), rtol=1e-12, atol=0)
        assert s.excitations_from_planes(red.reshape(2, 3 * r, 64, 64)[:0], (r, r, r)).shape == (0, s.n_cones)


class TestDerivedState:
    def test_brighter_display_needs_more_rank(self, pair):
        # the same relative error is more Poisson SDs at more photons: scaling the display's spectra in place
        # raises the rank, and the output follows the edit (the low-rank path against the spectral one)
        fe, _ = pair
        before = fe.qe_rank
        with torch.no_grad():
            fe.display.spd_quanta.mul_(1e4)
        assert fe.qe_rank > before
        rgb = _images()[:2]
        assert torch.allclose(fe(rgb), _twin(fe, 0.0)(rgb), rtol=1e-4)

    def test_load_state_dict_from_a_brighter_twin(self, built):
        a, b = copy.deepcopy(built), copy.deepcopy(built)
        a(_images()[:1])  # a's tables are built (and must not survive the load)
        with torch.no_grad():
            b.display.spd_quanta.mul_(1e4)
        a.load_state_dict(b.state_dict())
        assert a.qe_rank == b.qe_rank
        rgb = _images()[:2]
        assert torch.allclose(a(rgb), b(rgb), rtol=1e-12)

    def test_integration_time_and_budget_edits(self, pair):
        fe, _ = pair
        r0 = fe.qe_rank
        fe.sampler.integration_time_s = fe.sampler.integration_time_s * 1e4
        assert fe.qe_rank > r0
        fe.qe_error_budget_sd = 1e9
        assert fe.qe_rank == 1


class TestChunks:
    def test_chunked_batch_equals_per_image(self, pair, monkeypatch):
        # on the CPU the images go through in chunks (issue #18 speed); one image per chunk, the whole batch at once
        # and each image alone give the same numbers (float64 round-off)
        fe, _ = pair
        rgb = _images()[:4]
        whole = fe(rgb)
        monkeypatch.setattr(frontend_module, "_CPU_CHUNK_BYTES", 1)
        chunked = fe(rgb)
        alone = torch.cat([fe(rgb[i : i + 1]) for i in range(4)])
        assert torch.allclose(chunked, whole, rtol=1e-12, atol=0)
        assert torch.allclose(alone, whole, rtol=1e-12, atol=0)

    def test_gradcheck_through_the_truncated_path(self, pair, monkeypatch):
        # gradients to the images through chunks, the truncated kernels and the gather into cone order; the image
        # varies along 4 fixed patterns (4 inputs, so gradcheck stays cheap)
        fe, _ = pair
        monkeypatch.setattr(frontend_module, "_CPU_CHUNK_BYTES", 1)
        g = torch.Generator().manual_seed(5)
        base = 0.3 + 0.4 * torch.rand(2, 3, SIZE, SIZE, dtype=torch.float64, generator=g)
        patterns = 0.1 * torch.rand(4, 2, 3, SIZE, SIZE, dtype=torch.float64, generator=g)
        probe = torch.randn(2, fe.sampler.n_cones, dtype=torch.float64, generator=g)
        t = torch.zeros(4, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(
            lambda t: (fe(base + torch.einsum("k,kbchw->bchw", t, patterns)) * probe).sum(), (t,)
        )


class TestBadInput:
    @pytest.mark.parametrize("value,err", [(-0.1, ValueError), (math.inf, ValueError), ("0.1", TypeError)])
    def test_budget(self, pair, value, err):
        fe, _ = pair
        with pytest.raises(err, match="qe_error_budget_sd"):
            rt.FrontEnd(fe.display, fe.optics, fe.sampler, qe_error_budget_sd=value)
