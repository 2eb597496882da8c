"""FrontEnd.human(rgc="midget"): the mRGC responses of every path are the layer applied to the cones' output."""

import pytest
import torch

import retinatorch as rt
from retinatorch.augmentation import FrontEndAugmentation

KW = dict(
    image_size=16, field_of_view_deg=0.25, mosaic_center_deg=(3.0, 0.0), wavelengths_nm=rt.wavelengths_nm(400, 700, 50)
)


def without_rgc(fe, **kw):
    """The same stages without the rgc layer (the constructor's public arguments)."""
    return rt.FrontEnd(
        fe.display, fe.optics, fe.sampler, fe.photocurrent, qe_error_budget_sd=fe.qe_error_budget_sd, **kw
    )


@pytest.fixture(scope="module")
def pair():
    fe = rt.FrontEnd.human(**KW, rgc="midget")
    return fe, without_rgc(fe)


class TestFrontEndRgc:
    def test_images_and_videos(self, pair):
        fe, plain = pair
        assert isinstance(fe.rgc, rt.MidgetRGCLayer) and plain.rgc is None
        x = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(0))
        y = fe(x)
        assert y.shape == (2, fe.rgc.n_cells)
        torch.testing.assert_close(y, fe.rgc(plain(x)), rtol=1e-6, atol=1e-6)
        v = torch.rand(1, 3, 3, 16, 16, generator=torch.Generator().manual_seed(1))  # (B, T, P, H, W)
        torch.testing.assert_close(fe(v, dt_s=0.01), fe.rgc(plain(v, dt_s=0.01)), rtol=1e-6, atol=1e-6)

    def test_augmentations_apply_before(self):
        aug = FrontEndAugmentation(eye=None, fixation=None)  # display and luminance: cheap to build
        fe = rt.FrontEnd.human(**KW, augment=aug, rgc="midget").train()
        plain = without_rgc(fe, augment=dict(fe.augment)).train()
        x = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(2))
        params = fe.augment_parameters(2, torch.Generator().manual_seed(3))
        torch.testing.assert_close(fe(x, params=params), fe.rgc(plain(x, params=params)), rtol=1e-6, atol=1e-6)

    def test_bad_arguments(self, pair):
        fe, _ = pair
        with pytest.raises(ValueError, match="rgc must be None or 'midget'"):
            rt.FrontEnd.human(**KW, rgc="parasol")
        with pytest.raises(TypeError, match="rgc must be a MidgetRGCLayer"):
            without_rgc(fe, rgc="midget")
        other = rt.MidgetRGCLayer(rt.MidgetRGCMosaic.generate(rt.ConeMosaic.generate(size_deg=0.1)))
        with pytest.raises(ValueError, match="the rgc layer pools"):
            without_rgc(fe, rgc=other)


@pytest.mark.slow
def test_stf_through_the_front_end_is_band_pass():
    # issue #28 §5: gratings through the display, the optics (Thibos mean eye, 3 mm), the cones and the mRGCs at 5 deg;
    # the amplitude of the ON cell at the centre (cone contrasts about the mean field, four phases: the Fourier
    # component of a drifting grating). Band-pass: the surround halves the response at 0.25 c/deg (C&K's integrated
    # ratio ~0.5), the centre and the optics cut it at high frequencies. benchmarks/mrgc.py measures 0.58 and fits Rc
    n, width, ecc, contrast = 120, 2.0, 5.0, 0.2
    fe = rt.FrontEnd.human(
        image_size=n,
        field_of_view_deg=width,
        mosaic_center_deg=(ecc, 0.0),
        rgc="midget",
        **{"wavelengths_nm": rt.wavelengths_nm(400, 700, 20)},
    )
    cones_only = without_rgc(fe)
    m = fe.rgc.mosaic
    on = torch.nonzero(m.polarity == rt.rgc.ON_CENTER).flatten()
    cell = int(on[(m.positions_deg[on] - torch.tensor([ecc, 0.0], dtype=torch.float64)).norm(dim=1).argmin()])
    x = ecc + (torch.arange(n, dtype=torch.float64) - (n - 1) / 2) * (width / n)
    freqs = [0.25, 1.0, 2.0, 4.0, 24.0]
    with torch.no_grad():
        background = cones_only(torch.full((1, 3, n, n), 0.5)).double()
        amp = []
        for f in freqs:
            phase = torch.tensor([0.0, 0.5, 1.0, 1.5], dtype=torch.float64)[:, None] * torch.pi
            g = 0.5 * (1 + contrast * torch.cos(2 * torch.pi * f * x[None] + phase))
            r = fe.rgc(cones_only(g[:, None, None, :].expand(4, 3, n, n).float()).double() / background - 1)[:, cell]
            amp.append(float(torch.hypot(r[0] - r[2], r[1] - r[3]) / 2 / contrast))
    peak = max(amp[1:4])
    assert amp[0] < 0.8 * peak
    assert amp[-1] < 0.5 * peak
