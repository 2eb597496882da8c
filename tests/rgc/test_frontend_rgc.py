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
