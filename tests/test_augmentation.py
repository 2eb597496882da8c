import copy
import dataclasses
import inspect
from pathlib import Path

import pytest
import torch

import retinatorch as rt
from retinatorch import augmentation as aug_module
from retinatorch.augmentation import (
    RandomDisplay,
    RandomDisplayDefaults,
    RandomEye,
    RandomEyeDefaults,
    RandomFixation,
    RandomFixationDefaults,
    RandomLuminance,
    RandomLuminanceDefaults,
)

from .private_access import private_accesses

WL = rt.wavelengths_nm(400, 700, 30)
WL3 = rt.wavelengths_nm(450, 650, 100)


@pytest.fixture(scope="module")
def eye():
    return RandomEye(wavelengths_nm=WL, pixel_size_deg=2 / 60)


def rad(b=3, size=24):
    return torch.rand(b, WL.numel(), size, size, dtype=torch.float64, generator=torch.Generator().manual_seed(9)) * 1e15


class TestRandomEye:
    def test_seeded_and_replayable(self, eye):
        x = rad()
        a, pa = eye(x, generator=torch.Generator().manual_seed(1), return_params=True)
        b = eye(x, generator=torch.Generator().manual_seed(1))
        c = eye(x, params=pa)
        assert torch.equal(a, b) and torch.equal(a, c)
        assert pa["zernike_um"].shape == (3, 15) and pa["defocus_diopters"].shape == (3,)
        assert pa["batch_prob"].shape == (3,)
        d = eye(x, generator=torch.Generator().manual_seed(2))
        assert not torch.equal(a, d)

    def test_p0_is_the_standard_human(self, eye):
        # p = 0: every sample gets the Thibos mean eye without extra defocus, i.e. WavefrontOptics's
        # standard human on the same sampling plan
        x = rad(2)
        off = RandomEye(wavelengths_nm=WL, pixel_size_deg=2 / 60, p=0.0)
        ref = rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=2 / 60, psf_size_px=off.optics.psf_size_px)
        # the same public PSF computation on the same plan (psf_for vs psf), applied by apply_psf vs forward:
        # float64 round-off only
        torch.testing.assert_close(off(x, generator=torch.Generator().manual_seed(0)), ref(x), rtol=1e-10, atol=0)

    def test_same_on_batch(self):
        e = RandomEye(wavelengths_nm=WL, pixel_size_deg=2 / 60, same_on_batch=True)
        p = e.generate_parameters(4, torch.Generator().manual_seed(3))
        assert torch.equal(p["zernike_um"], p["zernike_um"][:1].expand(4, -1))
        out = e(rad(1).expand(4, -1, -1, -1).contiguous(), params=p)
        torch.testing.assert_close(out, out[:1].expand_as(out))

    def test_energy_and_gradients(self, eye):
        x = torch.full((2, WL.numel(), 24, 24), 1e15, dtype=torch.float64, requires_grad=True)
        y = eye(x, generator=torch.Generator().manual_seed(4))
        # a uniform field stays uniform whatever the eye (PSFs sum to 1)
        expected = eye.optics.irradiance_factor() * rt.lens_transmittance(WL) * 1e15
        torch.testing.assert_close(y[0, :, 5, 5], expected, rtol=1e-9, atol=0)
        y.sum().backward()
        assert torch.isfinite(x.grad).all()

    def test_pupil_range_matches_a_layer_built_for_each_pupil(self):
        # Independent reference: wavefront_psf prepares its own pupil grid for each calculation pupil
        # (same fine spacing and sample count as the augmentation's shared grid), so the stopped-down PSF
        # must equal it to round-off; the uniform-field irradiance scales with pi / (1 + 4 N^2), N = f/p.
        # Three wavelengths (WL3) keep this 4.5 mm test affordable; every wavelength is computed alike.
        aug = RandomEye(wavelengths_nm=WL3, pixel_size_deg=2 / 60, pupil_diameter_mm=4.5, pupil_range_mm=(2.0, 4.0))
        params = aug.generate_parameters(3, torch.Generator().manual_seed(5))
        pupils = params["pupil_diameter_mm"]
        assert pupils.shape == (3,) and bool(((pupils >= 2.0) & (pupils <= 4.0)).all())
        o = aug.optics
        assert o.pupil_diameter_mm == 4.0 and o.measured_pupil_diameter_mm == 4.5
        psf = o.psf_for(params["zernike_um"], defocus_diopters=params["defocus_diopters"], pupil_diameter_mm=pupils)
        for b in range(3):
            fine = rt.wavefront_psf(
                params["zernike_um"][b],
                wavelengths_nm=WL3,
                measured_pupil_diameter_mm=4.5,
                pupil_diameter_mm=float(pupils[b]),
                num_samples=o.num_fine_samples,
                sample_spacing_arcmin=o.fine_spacing_arcmin,
                defocus_diopters=float(params["defocus_diopters"][b]),
            )
            k, s = o.psf_size_px, o.oversampling
            ref = fine.reshape(WL3.numel(), k, s, k, s).sum(dim=(-3, -1))
            torch.testing.assert_close(psf[b], ref, rtol=1e-9, atol=1e-15)
        x = torch.full((3, WL3.numel(), 24, 24), 1e15, dtype=torch.float64)
        y = aug(x, params=params)
        f = 17.1883 / pupils
        expected = (torch.pi / (1 + 4 * f**2))[:, None] * rt.lens_transmittance(WL3)[None] * 1e15
        torch.testing.assert_close(y[:, :, 5, 5], expected, rtol=1e-9, atol=0)
        # the smallest pupil's diffraction sets the support: wider than a layer built at the largest pupil
        fixed = RandomEye(wavelengths_nm=WL3, pixel_size_deg=2 / 60, pupil_diameter_mm=4.5, pupil_range_mm=(4.0, 4.0))
        assert o.psf_size_px > fixed.optics.psf_size_px

    def test_pupil_range_bad_arguments(self):
        with pytest.raises(ValueError, match="pupil_range_mm"):
            RandomEye(wavelengths_nm=WL, pixel_size_deg=2 / 60, pupil_diameter_mm=3.0, pupil_range_mm=(2.0, 4.0))
        with pytest.raises(ValueError, match="pupil_range_mm"):
            RandomEye(wavelengths_nm=WL, pixel_size_deg=2 / 60, pupil_range_mm=(0.0, 2.0))
        with pytest.raises(ValueError, match="pupil_diameter_mm must be <="):
            rt.WavefrontOptics(wavelengths_nm=WL, pixel_size_deg=2 / 60).psf_for(
                torch.zeros(1, 15, dtype=torch.float64), pupil_diameter_mm=3.5
            )


class TestRandomDisplay:
    def test_p0_and_choices(self):
        rgb = torch.rand(4, 3, 8, 8, dtype=torch.float64)
        off = RandomDisplay(wavelengths_nm=WL, p=0.0)
        torch.testing.assert_close(off(rgb), rt.DisplayToSpectral("natural", wavelengths_nm=WL)(rgb))
        aug = RandomDisplay(wavelengths_nm=WL, displays=["LCD-Apple", "OLED-Sony"])
        out, p = aug(rgb, generator=torch.Generator().manual_seed(0), return_params=True)
        for i in range(4):
            name = aug.displays[int(p["display_index"][i])]
            torch.testing.assert_close(out[i : i + 1], rt.DisplayToSpectral(name, wavelengths_nm=WL)(rgb[i : i + 1]))
        assert "LCD-Samsung-RGBW" not in RandomDisplay(wavelengths_nm=WL).displays
        with pytest.raises(ValueError, match="primaries"):
            RandomDisplay(wavelengths_nm=WL, displays=["LCD-Samsung-RGBW"])


class TestRandomLuminance:
    def test_range_and_identity(self):
        x = rad(6)
        aug = RandomLuminance(wavelengths_nm=WL, log10_range_cd_m2=(0.0, 2.0))
        out, p = aug(x, generator=torch.Generator().manual_seed(1), return_params=True)
        y = rt.luminance_cd_m2(out, WL).mean(dim=(-2, -1))
        torch.testing.assert_close(y, p["mean_luminance_cd_m2"])
        assert bool(((y >= 1.0) & (y <= 100.0)).all())
        assert torch.equal(RandomLuminance(wavelengths_nm=WL, p=0.0)(x), x)
        with pytest.raises(ValueError, match="p must lie"):
            RandomLuminance(wavelengths_nm=WL, p=1.5)


class TestRandomFixation:
    def test_offsets_and_identity(self):
        m = rt.ConeMosaic.generate(size_deg=0.3, center_deg=(1.0, 0.0), seed=0)
        s = rt.ConeMosaicSampling(m, wavelengths_nm=WL, pixel_size_deg=1 / 60, image_size=(40, 40))
        x = rad(3, 40)
        off = RandomFixation(s, max_offset_deg=0.05, p=0.0)
        torch.testing.assert_close(off(x, generator=torch.Generator().manual_seed(0)), s(x), rtol=1e-10, atol=0)
        aug = RandomFixation(s, max_offset_deg=0.05)
        out, p = aug(x, generator=torch.Generator().manual_seed(0), return_params=True)
        assert out.shape == (3, m.n_cones) and bool((p["offset_deg"].norm(dim=1) <= 0.05).all())
        torch.testing.assert_close(out, s(x, eye_positions_deg=p["offset_deg"]))

    def test_video_paths(self):
        m = rt.ConeMosaic.generate(size_deg=0.3, center_deg=(1.0, 0.0), seed=0)
        s = rt.ConeMosaicSampling(m, wavelengths_nm=WL, pixel_size_deg=1 / 60, image_size=(40, 40))
        aug = RandomFixation(s, max_offset_deg=0.02, eye_movements=rt.FixationalEyeMovements(), sample_time_s=0.005)
        vid = torch.rand(2, 4, WL.numel(), 40, 40, dtype=torch.float64) * 1e15
        out, p = aug(vid, generator=torch.Generator().manual_seed(5), return_params=True)
        assert out.shape == (2, 4, m.n_cones) and p["path_deg"].shape == (2, 4, 2)


# ----------------------------------------------------------------------------------------------------------
# Devices, generators, public interfaces and defaults (issue #13). Small images and three wavelengths keep
# these fast; the CPU-vs-device comparisons replay the device's parameters on a CPU twin.
# ----------------------------------------------------------------------------------------------------------


def rad3(b=2, size=12, device="cpu"):
    g = torch.Generator().manual_seed(7)
    return (torch.rand(b, WL3.numel(), size, size, dtype=torch.float64, generator=g) * 1e15).to(device)


def on_device(params: dict, device) -> bool:
    return all(v.device.type == torch.device(device).type for v in params.values())


def to_cpu(params: dict) -> dict:
    return {k: v.cpu() for k, v in params.items()}


@pytest.fixture(scope="module")
def eye3():
    return RandomEye(wavelengths_nm=WL3, pixel_size_deg=2 / 60)


@pytest.fixture(scope="module")
def eye3_range():
    return RandomEye(wavelengths_nm=WL3, pixel_size_deg=2 / 60, pupil_range_mm=(2.0, 3.0))


@pytest.fixture(scope="module")
def sampler3():
    m = rt.ConeMosaic.generate(size_deg=0.15, center_deg=(1.0, 0.0), seed=0)
    return rt.ConeMosaicSampling(m, wavelengths_nm=WL3, pixel_size_deg=1 / 60, image_size=(24, 24))


class TestDevices:
    """Module, generator and input on ``device``: parameters and output there, equal to the CPU result."""

    def test_random_eye(self, eye3_range, device):
        x = rad3()
        cpu_eye = eye3_range
        dev_eye = cpu_eye if device.type == "cpu" else copy.deepcopy(cpu_eye).to(device)
        out, p = dev_eye(x.to(device), generator=torch.Generator(device=device).manual_seed(0), return_params=True)
        assert out.device.type == device.type and on_device(p, device)
        assert bool((p["pupil_diameter_mm"] < 3.0).all())  # the stopped-down path is exercised
        # float64 FFTs on another backend differ by round-off only (~1e-15 of the peak)
        ref = cpu_eye(x, params=to_cpu(p))
        torch.testing.assert_close(out.cpu(), ref, rtol=1e-10, atol=1e-10 * float(ref.abs().max()))
        # user parameters on the CPU are moved to the input's device
        torch.testing.assert_close(dev_eye(x.to(device), params=to_cpu(p)), out, rtol=0, atol=0)

    def test_random_display(self, device):
        rgb = torch.rand(3, 3, 6, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        make = lambda: RandomDisplay(wavelengths_nm=WL3, displays=["natural", "LCD-Apple", "OLED-Sony"])  # noqa: E731
        aug = make().to(device)
        out, p = aug(rgb.to(device), generator=torch.Generator(device=device).manual_seed(0), return_params=True)
        assert out.device.type == device.type and on_device(p, device)
        # the same matrix products on another backend: float64 round-off
        torch.testing.assert_close(out.cpu(), make()(rgb, params=to_cpu(p)), rtol=1e-12, atol=0)
        torch.testing.assert_close(aug(rgb.to(device), params=to_cpu(p)), out, rtol=0, atol=0)

    def test_random_luminance(self, device):
        x = rad3(3)
        aug = RandomLuminance(wavelengths_nm=WL3).to(device)
        out, p = aug(x.to(device), generator=torch.Generator(device=device).manual_seed(0), return_params=True)
        assert out.device.type == device.type and on_device(p, device)
        assert aug.luminance_weights.device.type == device.type
        # a dot product over 3 wavelengths on another backend: float64 round-off
        torch.testing.assert_close(
            out.cpu(), RandomLuminance(wavelengths_nm=WL3)(x, params=to_cpu(p)), rtol=1e-12, atol=0
        )
        # float32 input: luminance computed in the input's dtype; the scaled mean luminance is the target
        y = aug(x.to(device, torch.float32), params=to_cpu(p))
        assert y.dtype == torch.float32
        lum = rt.luminance_cd_m2(y.double().cpu(), WL3).mean(dim=(-2, -1))
        torch.testing.assert_close(lum, p["mean_luminance_cd_m2"].cpu(), rtol=1e-5, atol=0)  # float32 round-off

    def test_random_fixation(self, sampler3, device):
        em = rt.FixationalEyeMovements(stabilization_s=0.05)
        cpu_aug = RandomFixation(sampler3, max_offset_deg=0.02, eye_movements=em, sample_time_s=0.002)
        aug = RandomFixation(sampler3, max_offset_deg=0.02, eye_movements=em, sample_time_s=0.002)
        aug = aug.to(device)
        vid = (
            torch.rand(2, 3, WL3.numel(), 24, 24, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
            * 1e15
        )
        out, p = aug(vid.to(device), generator=torch.Generator(device=device).manual_seed(0), return_params=True)
        assert out.device.type == device.type and on_device(p, device) and p["path_deg"].shape == (2, 3, 2)
        # bilinear sampling on another backend: float64 round-off
        torch.testing.assert_close(out.cpu(), cpu_aug(vid, params=to_cpu(p)), rtol=1e-10, atol=0)
        still, q = aug(
            vid[:, 0].to(device), generator=torch.Generator(device=device).manual_seed(0), return_params=True
        )
        assert still.device.type == device.type and on_device(q, device)
        torch.testing.assert_close(still.cpu(), cpu_aug(vid[:, 0], params=to_cpu(q)), rtol=1e-10, atol=0)
        aug.to("cpu")  # the sampler fixture is shared

    def test_eye_movement_paths(self, device):
        em = rt.FixationalEyeMovements(stabilization_s=0.05)
        a = em.sample(2, duration_s=0.02, generator=torch.Generator(device=device).manual_seed(3))
        b = em.sample(2, duration_s=0.02, device=device, generator=torch.Generator(device=device).manual_seed(3))
        assert a.device.type == device.type and a.dtype == torch.float64 and torch.equal(a, b)
        assert em.sample(1, duration_s=0.01, device=device).device.type == device.type


class TestGeneratorDevice:
    def test_check_function(self):
        check = aug_module._check_generator
        g = torch.Generator()
        assert check(None, torch.device("cuda"), "RandomEye") is None
        assert check(g, torch.device("cpu"), "RandomEye") is g
        with pytest.raises(
            ValueError,
            match=r"generator is on cpu but RandomEye is on cuda(:0)?: pass "
            r"torch.Generator\(device='cuda'\)",
        ):
            check(g, torch.device("cuda:0"), "RandomEye")
        with pytest.raises(TypeError, match="generator must be a torch.Generator"):
            check(0, torch.device("cpu"), "RandomEye")

    def test_every_augmentation_checks_its_generator(self, eye3, sampler3, monkeypatch):
        # a layer that reports another device (as one moved to a GPU would) refuses a CPU generator before
        # drawing anything, and refuses an input on another device
        layers = [
            eye3,
            RandomDisplay(wavelengths_nm=WL3, displays=["natural"]),
            RandomLuminance(wavelengths_nm=WL3),
            RandomFixation(sampler3),
        ]
        for layer in layers:
            monkeypatch.setattr(layer, "_device", lambda: torch.device("cuda"))
            name = type(layer).__name__
            with pytest.raises(ValueError, match=f"generator is on cpu but {name} is on cuda"):
                layer.generate_parameters(2, torch.Generator())
            with pytest.raises(ValueError, match=f"is on cpu but {name} is on cuda"):
                layer(torch.ones(2, 3, 4, 4, dtype=torch.float64))
            monkeypatch.undo()

    @pytest.mark.gpu
    def test_cpu_generator_for_a_cuda_layer(self):
        if not torch.cuda.is_available():
            pytest.skip("needs a CUDA GPU (none present)")
        aug = RandomLuminance(wavelengths_nm=WL3).to("cuda")
        with pytest.raises(ValueError, match="generator is on cpu but RandomLuminance is on cuda"):
            aug(rad3(device="cuda"), generator=torch.Generator())
        with pytest.raises(ValueError, match="radiance is on cpu|input is on cpu"):
            aug(rad3(), generator=torch.Generator(device="cuda"))


class TestPublicInterfaces:
    def test_random_eye_apply_is_psf_for_and_apply_psf(self, eye3_range):
        eye = eye3_range
        x = rad3(3)
        p = eye.generate_parameters(3, torch.Generator().manual_seed(4))
        o = eye.optics
        psf = o.psf_for(
            p["zernike_um"], defocus_diopters=p["defocus_diopters"], pupil_diameter_mm=p["pupil_diameter_mm"]
        )
        ref = o.apply_psf(x, psf, pupil_diameter_mm=p["pupil_diameter_mm"])
        # the same public calls, so the same numbers (float64 round-off from the PSF's dtype cast at most)
        torch.testing.assert_close(eye.apply(x, p), ref, rtol=1e-14, atol=0)

    def test_no_private_attribute_of_another_object(self):
        """augmentation.py reads ``_name`` only on ``self``/``cls``/``super()``, and imports only public names
        (in the source module's ``__all__``, or a submodule; ``_checks`` is the package's shared checks)."""
        bad = private_accesses(Path(aug_module.__file__).read_text(), aug_module.__package__)
        assert not bad, "\n".join(bad)

    def test_the_ast_check_catches_the_old_code(self):
        # the check above fails on the pattern issue #13 reported (a guard that it can fail at all)
        old = "from .optics.wavefront_optics import DEFAULTS\ndef apply(self, x):\n    self.optics._check_input(x)\n"
        assert len(private_accesses(old, aug_module.__package__)) == 2


class TestRandomLuminanceState:
    def test_load_state_dict_from_a_twin_and_from_0_1(self):
        # the luminance weights travel with the wavelengths; a 0.1 state (wavelengths only) rebuilds them
        wl = WL3.clone()
        a = RandomLuminance(wavelengths_nm=wl)
        twin = RandomLuminance(wavelengths_nm=WL3 + 10.0)
        a.load_state_dict(twin.state_dict())
        assert torch.equal(a.luminance_weights, twin.luminance_weights)
        assert torch.equal(wl, WL3)  # the layer holds its own copy of the caller's grid
        b = RandomLuminance(wavelengths_nm=WL3)
        b.load_state_dict({"wavelengths_nm": WL3 + 10.0})
        assert torch.equal(b.luminance_weights, rt.colorimetry.luminance_weights(WL3 + 10.0))


class TestFixationNoise:
    def test_poisson_seeded_and_replayable(self):
        m = rt.ConeMosaic.generate(size_deg=0.15, center_deg=(1.0, 0.0), seed=0)
        s = rt.ConeMosaicSampling(m, wavelengths_nm=WL3, pixel_size_deg=1 / 60, image_size=(24, 24), noise="poisson")
        aug = RandomFixation(s, max_offset_deg=0.02)
        x = rad3(2, 24) * 1e-3
        a, p = aug(x, generator=torch.Generator().manual_seed(11), return_params=True)
        b = aug(x, generator=torch.Generator().manual_seed(11))
        c = aug(x, params=p, generator=torch.Generator().manual_seed(11))
        d = aug(x, params=p, generator=torch.Generator().manual_seed(12))
        assert torch.equal(a, b) and torch.equal(a, c)  # noise included
        assert not torch.equal(a, d)  # the noise does follow the generator
        assert torch.equal(a, a.round())  # Poisson counts


class TestDefaults:
    LAYERS = (
        (RandomEye, RandomEyeDefaults),
        (RandomDisplay, RandomDisplayDefaults),
        (RandomLuminance, RandomLuminanceDefaults),
        (RandomFixation, RandomFixationDefaults),
    )

    @pytest.mark.parametrize("layer, defaults", LAYERS)
    def test_signature_holds_no_literal_default(self, layer, defaults):
        sig = inspect.signature(layer.__init__)
        assert "params" in sig.parameters
        for name, par in sig.parameters.items():
            assert par.default in (inspect.Parameter.empty, None), f"{layer.__name__}({name}={par.default!r})"
        assert dataclasses.is_dataclass(defaults) and defaults.__dataclass_params__.frozen
        assert {"p", "same_on_batch"} <= {f.name for f in dataclasses.fields(defaults)}
        assert defaults.__name__ in aug_module.__all__

    def test_random_luminance(self):
        x = rad3(3)
        g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
        lum = lambda y: rt.luminance_cd_m2(y, WL3).mean(dim=(-2, -1))  # noqa: E731
        fixed = RandomLuminance(RandomLuminanceDefaults(log10_range_cd_m2=(2.0, 2.0)), wavelengths_nm=WL3)
        # 10^2 cd/m² exactly up to float64 round-off of the dot product and the mean
        torch.testing.assert_close(lum(fixed(x, generator=g())), torch.full((3,), 100.0, dtype=torch.float64))
        over = RandomLuminance(
            RandomLuminanceDefaults(log10_range_cd_m2=(2.0, 2.0)), wavelengths_nm=WL3, log10_range_cd_m2=(1.0, 1.0)
        )
        torch.testing.assert_close(lum(over(x, generator=g())), torch.full((3,), 10.0, dtype=torch.float64))
        assert over.params.log10_range_cd_m2 == (1.0, 1.0)
        assert torch.equal(RandomLuminance(RandomLuminanceDefaults(p=0.0), wavelengths_nm=WL3)(x), x)
        with pytest.raises(TypeError, match="params must be a RandomLuminanceDefaults"):
            RandomLuminance(RandomEyeDefaults(), wavelengths_nm=WL3)
        with pytest.raises(dataclasses.FrozenInstanceError):
            RandomLuminanceDefaults().p = 0.5

    def test_random_eye(self, eye3):
        d = RandomEyeDefaults(
            coefficient_clip_sd=1.0,
            defocus_range_diopters=(0.25, 0.25),
            optics=rt.optics.WavefrontOpticsDefaults(padding="zero"),
        )
        tight = RandomEye(d, wavelengths_nm=WL3, pixel_size_deg=2 / 60)
        sd = rt.datasets.zernike.thibos_covariance(3.0).diagonal().sqrt()
        torch.testing.assert_close(tight.clip_hi - tight.mean_um, sd)  # mean + 1 s.d., to round-off
        p = tight.generate_parameters(4, torch.Generator().manual_seed(0))
        assert torch.equal(p["defocus_diopters"], torch.full((4,), 0.25, dtype=torch.float64))
        # the optics defaults travel to the WavefrontOptics
        assert tight.optics.padding == "zero" and eye3.optics.padding == "mean"
        # explicit keywords (the layer's and the optics') win over the dataclasses
        over = RandomEye(
            d, wavelengths_nm=WL3, pixel_size_deg=2 / 60, defocus_range_diopters=(0.0, 0.0), p=0.0, padding="mean"
        )
        assert over.defocus_range == (0.0, 0.0) and over.p == 0.0 and over.params.coefficient_clip_sd == 1.0
        assert over.optics.padding == "mean"
        with pytest.raises(TypeError, match="params must be a RandomEyeDefaults"):
            RandomEye(RandomLuminanceDefaults(), wavelengths_nm=WL3, pixel_size_deg=2 / 60)

    def test_random_display(self):
        aug = RandomDisplay(RandomDisplayDefaults(displays=("LCD-Apple",)), wavelengths_nm=WL3)
        assert aug.displays == ["LCD-Apple"]
        assert RandomDisplay(
            RandomDisplayDefaults(displays=("LCD-Apple",)), wavelengths_nm=WL3, displays=["OLED-Sony"]
        ).displays == ["OLED-Sony"]
        scaled = RandomDisplay(
            RandomDisplayDefaults(displays=("LCD-Apple",), mean_luminance_cd_m2=50.0), wavelengths_nm=WL3
        )
        y = rt.luminance_cd_m2(scaled(torch.rand(2, 3, 4, 4, dtype=torch.float64)), WL3)
        # the display scales its own luminance on its grid: equal to round-off
        torch.testing.assert_close(y.mean(dim=(-2, -1)), torch.full((2,), 50.0, dtype=torch.float64))
        with pytest.raises(TypeError, match="params must be a RandomDisplayDefaults"):
            RandomDisplay(RandomEyeDefaults(), wavelengths_nm=WL3)

    def test_random_fixation(self, sampler3):
        x = rad3(3, 24)
        g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
        small = RandomFixation(sampler3, RandomFixationDefaults(max_offset_deg=0.01))
        _, p = small(x, generator=g(), return_params=True)
        _, q = RandomFixation(sampler3)(x, generator=g(), return_params=True)
        # the offsets scale with the disk's radius: the same uniform draws, 0.01 / 0.1 of the default's
        torch.testing.assert_close(p["offset_deg"], q["offset_deg"] * 0.1, rtol=1e-12, atol=0)
        over = RandomFixation(sampler3, RandomFixationDefaults(max_offset_deg=0.01), max_offset_deg=0.0)
        assert over.max_offset_deg == 0.0 and over.params.max_offset_deg == 0.0
        em = rt.FixationalEyeMovements(stabilization_s=0.05)
        video = RandomFixation(sampler3, RandomFixationDefaults(eye_movements=em, sample_time_s=0.002))
        assert video.eye_movements is em and video.sample_time_s == 0.002
        with pytest.raises(TypeError, match="params must be a RandomFixationDefaults"):
            RandomFixation(sampler3, RandomEyeDefaults())
