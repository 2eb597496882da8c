"""Eye movements through the front end's low-rank path (issue #18): the retinal image moved across the cones as
phase ramps on its spectra.

References: the sampler's own eye-movement path (``ConeMosaicSampling.mean_excitations(..., eye_positions_deg=)``,
bilinear ``grid_sample`` of the spectral retinal image), exact for whole-pixel shifts and within its bilinear
interpolation error for sub-pixel ones; the phase ramp's exactness for band-limited images is tested in
``tests/optics/test_shift.py``.
"""

import math

import pytest
import torch

import retinatorch as rt

WL = rt.wavelengths_nm(450, 650, 50)
PIX = 1 / 60
SIZE = 48


def build(**kw):
    display = rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=WL)
    optics = rt.WavefrontOptics.from_thibos(3.0, wavelengths_nm=WL, pixel_size_deg=PIX, image_size=(SIZE, SIZE))
    mosaic = rt.ConeMosaic.generate(size_deg=0.35, seed=2)
    sampler = rt.ConeMosaicSampling(mosaic, wavelengths_nm=WL, pixel_size_deg=PIX, image_size=(SIZE, SIZE), **kw)
    return rt.FrontEnd(display, optics, sampler)


@pytest.fixture(scope="module")
def fe():
    return build()


def _rgb(b, seed=0):
    return torch.rand(b, 3, SIZE, SIZE, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))


def test_no_movement_is_the_static_path(fe):
    rgb = _rgb(2)
    moved = fe.mean_excitations(rgb, eye_positions_deg=torch.zeros(2, 2, dtype=torch.float64))
    torch.testing.assert_close(moved, fe.mean_excitations(rgb), rtol=1e-11, atol=0)  # another FFT grid: round-off


def test_auto_interpolation_is_linear_where_the_grid_aliases(fe):
    # 1 arcmin pixels do not resolve a 3 mm pupil's retinal image (cut-off 0.26 arcmin at 450 nm): "auto" is linear
    assert fe.eye_interpolation_for() == "linear"
    rgb, e = _rgb(1, 8), torch.tensor([[0.3 * PIX, -0.6 * PIX]], dtype=torch.float64)
    torch.testing.assert_close(
        fe.mean_excitations(rgb, eye_positions_deg=e),
        fe.mean_excitations(rgb, eye_positions_deg=e, eye_interpolation="linear"),
        rtol=0,
        atol=0,
    )


def test_whole_pixel_shifts_equal_the_samplers_path(fe):
    # a shift by whole pixels is exact both ways (a circular shift inside the padded grid; bilinear weights unchanged)
    rgb = _rgb(3, 1)
    e = torch.tensor([[3 * PIX, 0.0], [-2 * PIX, 5 * PIX], [7 * PIX, -4 * PIX]], dtype=torch.float64)
    ours = fe.mean_excitations(rgb, eye_positions_deg=e)
    ref = fe.sampler.mean_excitations(fe.retinal_image(rgb), eye_positions_deg=e)
    assert float(((ours - ref).abs() / ref.abs()).max()) < 1e-10


def test_sub_pixel_shifts_agree_with_the_bilinear_path_where_the_grid_resolves_the_image():
    # at 0.25 arcmin pixels the grid resolves the retinal image (Nyquist 120 c/deg > the 3 mm pupil's cut-off of
    # 95 c/deg at 550 nm): the phase ramp is its band-limited interpolation, exact for such an image (the shift_phase
    # tests), and the sampler's path interpolates bilinearly; on white-noise display images they differ by 0.25% at
    # most (measured: the bilinear path's interpolation error), bounded here at 0.5%
    pix, size = 1 / 240, 48
    display = rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=WL)
    optics = rt.WavefrontOptics.from_thibos(
        3.0, wavelengths_nm=WL, pixel_size_deg=pix, image_size=(size, size), psf_radius_factor=8
    )
    sampler = rt.ConeMosaicSampling(
        rt.ConeMosaic.generate(size_deg=0.1, seed=2), wavelengths_nm=WL, pixel_size_deg=pix, image_size=(size, size)
    )
    fe = rt.FrontEnd(display, optics, sampler)
    rgb = torch.rand(3, 3, size, size, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    e = torch.tensor([[0.25, 0.3], [-0.5, -1.5], [0.75, 2.0]], dtype=torch.float64) * pix
    bilinear = sampler.mean_excitations(fe.retinal_image(rgb), eye_positions_deg=e)
    ours = fe.mean_excitations(rgb, eye_positions_deg=e, eye_interpolation="band-limited")
    assert float(((ours - bilinear).abs() / bilinear).max()) < 5e-3
    # "auto" picks the band-limited shift on this grid (0.25 arcmin <= 450 nm / (2 x 3 mm) = 0.258 arcmin)
    assert fe.eye_interpolation_for() == "band-limited"
    torch.testing.assert_close(fe.mean_excitations(rgb, eye_positions_deg=e), ours, rtol=0, atol=0)
    # the Fourier form of linear interpolation adds a second interpolation to the sampler's bilinear one (a cone
    # then reads 3x3 pixels, not 2x2): 2.9% here (measured), bounded at 5%
    linear = fe.mean_excitations(rgb, eye_positions_deg=e, eye_interpolation="linear")
    assert float(((linear - bilinear).abs() / bilinear).max()) < 5e-2


def test_video_gradients_and_float32(fe):
    video = _rgb(6, 2).reshape(2, 3, 3, SIZE, SIZE)
    path = torch.tensor([[[0.0, 0.0], [0.01, 0.003], [0.02, -0.004]], [[0.0, 0.0], [-0.005, 0.0], [-0.012, 0.01]]])
    path = path.double()
    out = fe(video, eye_positions_deg=path)
    assert out.shape == (2, 3, fe.sampler.n_cones)
    per_frame = fe.mean_excitations(video[1, 2:3], eye_positions_deg=path[1, 2:3])
    torch.testing.assert_close(out[1, 2:3], per_frame, rtol=1e-12, atol=0)  # batched equals per-frame
    e = path[0, 1:].clone().requires_grad_()
    (g,) = torch.autograd.grad(fe.mean_excitations(video[0, 1:], eye_positions_deg=e).sum(), e)
    assert bool(torch.isfinite(g).all()) and float(g.abs().max()) > 0
    small = rt.FrontEnd(fe.display, fe.optics, build().sampler)
    e2 = (torch.tensor([[0.004, -0.003]], dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(
        lambda q: small.mean_excitations(video[0, :1], eye_positions_deg=q)[:, :5], (e2,), eps=1e-6, atol=1e-5
    )
    out32 = fe(video.float(), eye_positions_deg=path.float())
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out32.double(), out, rtol=1e-4, atol=0)


def test_photocurrents_of_a_fixating_eye_in_one_call():
    fe = build()
    fe.photocurrent = rt.PhotocurrentODE()
    dt = 1e-3
    paths = rt.FixationalEyeMovements().sample(
        1, duration_s=0.02, sample_time_s=dt, generator=torch.Generator().manual_seed(0)
    )
    t = paths.shape[1]
    video = _rgb(1, 3)[:, None].expand(1, t, 3, SIZE, SIZE)
    cur = fe(video, dt_s=dt, eye_positions_deg=paths.double())
    assert cur.shape == (1, t, fe.sampler.n_cones) and bool(torch.isfinite(cur).all()) and float(cur.max()) < 0


def test_bad_input_is_clear(fe):
    rgb = _rgb(2)
    with pytest.raises(ValueError, match=r"eye_positions_deg must have shape \(2, 2\)"):
        fe(rgb, eye_positions_deg=torch.zeros(2, 3))
    with pytest.raises(ValueError, match="off the 48x48 image"):  # beyond the image and its 0.5 deg room
        fe(rgb, eye_positions_deg=torch.tensor([[1.0, 0.0], [0.0, 0.0]]))
    with pytest.raises(ValueError, match="eye_positions_deg must be finite"):
        fe(rgb, eye_positions_deg=torch.tensor([[float("nan"), 0.0], [0.0, 0.0]]))


def test_chunked_frames_equal_the_whole_batch(fe, monkeypatch):
    # on the CPU the frames go through in chunks on one padded grid (issue #18 speed): one frame per chunk, the
    # whole batch at once and each frame alone give the same numbers (float64 round-off)
    import retinatorch.frontend as frontend_module

    rgb = _rgb(4, seed=3)
    eye = 0.02 * torch.randn(4, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    eye[0] = 0.05  # the largest shift sets every chunk's grid
    whole = fe.mean_excitations(rgb, eye_positions_deg=eye)
    monkeypatch.setattr(frontend_module, "_CPU_CHUNK_BYTES", 1)
    chunked = fe.mean_excitations(rgb, eye_positions_deg=eye)
    torch.testing.assert_close(chunked, whole, rtol=1e-12, atol=0)


# ---------------------------------------------------------------- the room beyond the image (issue #26 §4)
# ISETBio pads the optical image by 1/8 of the image's size on each side with its mean photons (oiPadParams:
# padSize = imSize/8, padValue 'mean photons'), so cones of a mosaic that fills the image can move into the pad.
# Reference: the same configuration on an image that is larger by the pad, whose pad pixels are the mean (in linear
# intensities) or black; whole-pixel shifts are exact both ways (the sampler's bilinear weights do not change).

FILL = 0.75  # deg: a mosaic that fills the 0.8 deg image but for its apertures


def _filling(size=SIZE, padding="mean", mosaic=None, **kw):
    display = rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=WL)
    # no off-axis falloff: with it, the pad is the mean of the image after the falloff (as ISETBio's oiPadValue pads
    # the irradiance after its cos^4 step), which a larger scene's pad pixels would not reproduce
    optics = rt.WavefrontOptics.from_thibos(
        3.0, wavelengths_nm=WL, pixel_size_deg=PIX, image_size=(size, size), padding=padding, off_axis_falloff=False
    )
    mosaic = rt.ConeMosaic.generate(size_deg=FILL, seed=4) if mosaic is None else mosaic
    sampler = rt.ConeMosaicSampling(mosaic, wavelengths_nm=WL, pixel_size_deg=PIX, image_size=(size, size))
    return rt.FrontEnd(display, optics, sampler, **kw)


def _level_of(display, linear):
    """The digital level (1, P, 1, 1) whose linear intensity is ``linear`` (1, P, 1, 1): bisection on the gamma."""
    lo, hi = torch.zeros_like(linear), torch.ones_like(linear)
    for _ in range(60):
        mid = (lo + hi) / 2
        below = display.linear_intensities(mid) < linear
        lo, hi = torch.where(below, mid, lo), torch.where(below, hi, mid)
    return (lo + hi) / 2


@pytest.mark.parametrize("padding", ["mean", "zero"])
def test_cones_move_into_the_pad_as_isetbio(padding):
    fe = _filling(padding=padding)
    m = SIZE // 8  # 6 px = 0.1 deg into the pad on each side (within the default room)
    rgb = _rgb(3, 11)
    e = torch.tensor([[m * PIX, 0.0], [-(m - 1) * PIX, m * PIX], [0.0, -m * PIX]], dtype=torch.float64)
    ours = fe.mean_excitations(rgb, eye_positions_deg=e)
    big = _filling(SIZE + 2 * m, padding=padding, mosaic=fe.sampler.mosaic)
    if padding == "mean":
        level = _level_of(fe.display, fe.display.linear_intensities(rgb).mean(dim=(-2, -1), keepdim=True))
    else:
        level = torch.zeros(3, 3, 1, 1, dtype=torch.float64)
    padded = level.expand(3, 3, SIZE + 2 * m, SIZE + 2 * m).clone()
    padded[..., m : m + SIZE, m : m + SIZE] = rgb
    ref = big.sampler.mean_excitations(big.retinal_image(padded), eye_positions_deg=e)
    # the cones that read the pad are many: the check is not only of the inside
    moved = fe.sampler.positions_deg[None] + e[:, None].float()
    assert int((moved.abs() > SIZE * PIX / 2).any(-1).sum()) > 50
    # exact to round-off (two FFT grids); 1e-9 leaves room for the bisection's 1e-18 level error
    assert float(((ours - ref).abs() / ref.abs()).max()) < 1e-9


def test_the_natural_call_takes_isetbio_fixational_paths():
    # seed 10's 1 s paths reach 0.30 deg, the most of seeds 0-11 (1/8 of this 0.5 deg image would be 0.06 deg)
    fe = rt.FrontEnd.human(image_size=32, field_of_view_deg=0.5, display="LCD-Apple")
    paths = rt.FixationalEyeMovements().sample(
        2, duration_s=1.0, sample_time_s=0.05, generator=torch.Generator().manual_seed(10)
    )
    assert float(paths.abs().max()) > 0.25
    video = torch.rand(2, paths.shape[1], 3, 32, 32, generator=torch.Generator().manual_seed(2))
    out = fe(video, eye_positions_deg=paths)
    assert out.shape == (2, paths.shape[1], fe.sampler.n_cones) and bool(torch.isfinite(out).all())


def test_a_path_beyond_the_room_is_refused_and_room_can_be_reserved():
    fe = _filling()
    rgb = _rgb(1, 3)
    # the default room: the larger of 1/8 of the image (6 px) and 0.5 deg (30 px at 1 arcmin pixels)
    assert fe.eye_room_px(SIZE, SIZE) == (30.0, 30.0)
    assert fe.eye_room_px(8000, 400) == (1000.0, 50.0)
    nine = torch.tensor([[9 * PIX, 0.0]], dtype=torch.float64)
    assert bool(torch.isfinite(fe.mean_excitations(rgb, eye_positions_deg=nine)).all())
    with pytest.raises(ValueError, match=r"off the 48x48 image and its room of 30 x 30 pixels.*eye_room_deg"):
        fe.mean_excitations(rgb, eye_positions_deg=torch.tensor([[0.0, 33 * PIX]], dtype=torch.float64))
    tight = _filling(eye_room_deg=0.1, mosaic=fe.sampler.mosaic)  # room on request: 6 px
    assert tight.eye_room_px(SIZE, SIZE) == pytest.approx((6.0, 6.0))
    with pytest.raises(ValueError, match=r"off the 48x48 image and its room of 6 x 6 pixels"):
        tight.mean_excitations(rgb, eye_positions_deg=nine)
    none = _filling(eye_room_deg=0.0, mosaic=fe.sampler.mosaic)  # no room: the cones stay on the image
    with pytest.raises(ValueError, match="off the 48x48 image"):
        none.mean_excitations(rgb, eye_positions_deg=torch.tensor([[PIX, 0.0]], dtype=torch.float64))
    for bad in (-0.1, float("nan"), "0.1"):
        with pytest.raises((ValueError, TypeError), match="eye_room_deg"):
            _filling(eye_room_deg=bad, mosaic=fe.sampler.mosaic)


@pytest.fixture(scope="module")
def fe_photocurrent():
    fe = build()
    fe.photocurrent = rt.PhotocurrentODE()
    return fe


@pytest.mark.parametrize("fps", [24, 30, 60])  # frame times that are not whole ms (25 fps, 40 ms, always ran)
def test_video_frame_rates_through_eye_movements_and_photocurrents(fps, fe_photocurrent):
    # issue #31 §5: paths at the video's frame time, photocurrents at its dt (each frame runs as internal steps of at
    # most max_step_s = 1 ms). Reference: the same stimulus on a finer clock, each frame and eye position held for m
    # steps of dt/m <= 1/3 ms, sampled at the shared times k dt (output[k] is at k dt). The bound: the integrator's
    # error at 1 ms steps, within 0.12% of the dark current (benchmarks/photocurrent.py), and 3x finer is converged
    fe = fe_photocurrent
    dt = 1.0 / fps
    paths = rt.FixationalEyeMovements(microsaccades=False).sample(
        1, duration_s=0.125, sample_time_s=dt, generator=torch.Generator().manual_seed(0)
    )
    t = paths.shape[1]
    assert t == round(0.125 * fps)
    video = _rgb(1, 3)[:, None].expand(1, t, 3, SIZE, SIZE)
    cur = fe(video, dt_s=dt, eye_positions_deg=paths.double())
    assert cur.shape == (1, t, fe.sampler.n_cones) and bool(torch.isfinite(cur).all()) and float(cur.max()) < 0
    m = math.ceil(dt * 3000)
    fine = fe(video.repeat_interleave(m, 1), dt_s=dt / m, eye_positions_deg=paths.double().repeat_interleave(m, 1))
    dark = float(cur[:, 0].abs().max())
    assert float((fine[:, 0::m] - cur).abs().max()) < 2e-3 * dark
