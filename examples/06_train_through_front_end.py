"""Train a small CNN through the differentiable front end: Gabor orientation discrimination.

Each training image is a low-contrast Gabor tilted left or right of vertical, at a random phase. The
front-end model sees it through the human eye: the natural display -> a random virtual eye per sample
(``RandomEye``: Thibos eyes, pupils 2-3 mm, defocus ±0.25 D) -> a foveal L/M/S mosaic with Poisson photon
noise -> ``MosaicToImage`` -> CNN. A learnable defocus (starting 0.6 D out of focus) sits in the eye and
is trained with the CNN: the gradient reaches it through the photon noise (straight-through) and the PSFs.
The baseline CNN sees the RGB image itself. The script prints both test accuracies, the learned defocus and
the time per step, and writes ``outputs/06_train_through_front_end.png`` (the training loss) and
``outputs/06_train_through_front_end_inputs.png`` (one input and its cone-contrast planes). Runs in about a
minute on a CPU.

This example has no direct counterpart among the figures of the chapter (Wandell, Brainard & Cottaris
2022): it trains a classifier through the encoding that the chapter describes.

References:
    Wandell, B. A., Brainard, D. H., & Cottaris, N. P. (2022). Visual encoding: Principles and software.
    In Progress in Brain Research, vol. 273, pp. 199-229 (Elsevier). doi:10.1016/bs.pbr.2022.04.006.
    ISETBio: https://github.com/isetbio/isetbio
"""

from __future__ import annotations

import math
import textwrap
import time
from pathlib import Path

import torch
from torch import nn

import retinatorch as rt
from retinatorch import scene
from retinatorch.augmentation import RandomEye

OUT = Path(__file__).resolve().parents[1] / "outputs"
CAPTION = (
    "No direct counterpart among the figures of Wandell, Brainard & Cottaris (2022), “Visual encoding: Principles and "
    "software”, Prog. Brain Res. 273, 199–229, doi:10.1016/bs.pbr.2022.04.006: a classifier trained through the "
    "encoding it describes.  ISETBio: https://github.com/isetbio/isetbio"
)

IMAGE_PX = 32
PIXEL_DEG = 2 / 60  # 32 px over 1.07 deg
CYCLES_PER_DEG = 6.0
TILT_DEG = 10.0  # class 0: -10 deg, class 1: +10 deg from vertical
WAVELENGTHS_NM = (430.0, 470.0, 510.0, 550.0, 590.0, 630.0, 670.0)
MEAN_LUMINANCE_CD_M2 = 50.0
# the random eyes: psf_radius_factor=4 keeps the PSF support small (speed); the sampling plan holds the drawn
# defocus plus a learnable offset of up to 1 D
EYE_KWARGS = dict(
    pupil_diameter_mm=3.0,
    pupil_range_mm=(2.0, 3.0),
    defocus_range_diopters=(-0.25, 0.25),
    astigmatism_range_um=(-0.03, 0.03),
    coefficient_clip_sd=1.5,
    max_defocus_diopters=1.25,
    psf_radius_factor=4.0,
    allow_negative_radiance=True,
)
INTEGRATION_TIME_S = 0.05  # ~500 R* per L cone: photon noise limits the lowest contrasts


def gabor_batch(batch_size: int, generator: torch.Generator, *, contrast=(0.01, 0.2)):
    """RGB Gabors ``(B, 3, H, W)`` in [0, 1] and their labels ``(B,)`` (0 = tilted left, 1 = right)."""
    labels = torch.randint(2, (batch_size,), generator=generator)
    phase = 360 * torch.rand(batch_size, generator=generator, dtype=torch.float64)
    c = contrast[0] + (contrast[1] - contrast[0]) * torch.rand(batch_size, generator=generator, dtype=torch.float64)
    pattern = scene.gabor(
        IMAGE_PX,
        pixel_size_deg=PIXEL_DEG,
        cycles_per_deg=CYCLES_PER_DEG,
        orientation_deg=(2 * labels - 1).to(torch.float64) * TILT_DEG,
        phase_deg=phase,
        contrast=c,
        gaussian_sigma_deg=0.2,
    )
    return scene.to_rgb(pattern), labels


class EyeFrontEnd(nn.Module):
    """Natural display -> RandomEye (+ learnable defocus) -> Poisson cone mosaic -> (B, 3, h, w) L/M/S contrast
    planes (each cone's excitation relative to its response to the uniform grey field)."""

    def __init__(self, *, initial_defocus_diopters: float = 0.6, seed: int = 0):
        super().__init__()
        wl = torch.tensor(WAVELENGTHS_NM, dtype=torch.float64)
        self.display = rt.DisplayToSpectral("natural", wavelengths_nm=wl, mean_luminance_cd_m2=MEAN_LUMINANCE_CD_M2)
        self.eye = RandomEye(wavelengths_nm=wl, pixel_size_deg=PIXEL_DEG, **EYE_KWARGS)
        size_deg = 0.85 * IMAGE_PX * PIXEL_DEG
        mosaic = rt.ConeMosaic.generate(size_deg=size_deg, seed=seed)
        self.sampler = rt.ConeMosaicSampling(
            mosaic,
            wavelengths_nm=wl,
            pixel_size_deg=PIXEL_DEG,
            noise="poisson",
            integration_time_s=INTEGRATION_TIME_S,
            image_size=(IMAGE_PX, IMAGE_PX),
            allow_negative_irradiance=True,
        )
        self.to_image = rt.MosaicToImage(mosaic, 24, mode="lms")
        self.defocus_diopters = nn.Parameter(torch.tensor(float(initial_defocus_diopters)))
        # each cone's mean excitation for the uniform grey field (apertures grow with eccentricity, S cones
        # are absent from the central 0.3 deg): responses are divided by it to give cone contrasts
        with torch.no_grad():
            grey = torch.full((1, 3, IMAGE_PX, IMAGE_PX), 0.5, dtype=torch.float64)
            ident = {
                "zernike_um": self.eye.mean_um[None],
                "defocus_diopters": torch.zeros(1, dtype=torch.float64),
                "pupil_diameter_mm": torch.full((1,), self.eye.optics.pupil_diameter_mm, dtype=torch.float64),
                "batch_prob": torch.zeros(1, dtype=torch.bool),
            }
            background = self.sampler.mean_excitations(self.eye(self.display(grey), params=ident))[0]
        self.register_buffer("background", background)

    def forward(self, rgb: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        radiance = self.display(rgb)
        params = self.eye.generate_parameters(rgb.shape[0], generator)
        params["defocus_diopters"] = params["defocus_diopters"].to(rgb.dtype) + self.defocus_diopters
        retina = self.eye(radiance, params=params)
        relative = self.sampler(retina, generator=generator) / self.background.to(rgb.dtype)
        # each image's mean level (pupil area and luminance vary per sample) divided out: cone contrasts
        relative = relative / relative.mean(-1, keepdim=True).detach().clamp(min=1e-6)
        return self.to_image(relative - 1.0)


def small_cnn(in_channels: int) -> nn.Module:
    return nn.Sequential(
        nn.Conv2d(in_channels, 16, 5, padding=2),
        nn.ReLU(),
        nn.MaxPool2d(2),
        nn.Conv2d(16, 16, 3, padding=1),
        nn.ReLU(),
        nn.AdaptiveAvgPool2d(4),
        nn.Flatten(),
        nn.Linear(256, 2),
    )


class Observer(nn.Module):
    """A CNN behind an optional front end (None: the RGB baseline, centred at 0.5)."""

    def __init__(self, front_end: EyeFrontEnd | None):
        super().__init__()
        self.front_end = front_end
        self.cnn = small_cnn(3)

    def forward(self, rgb, generator=None):
        x = self.front_end(rgb, generator) if self.front_end is not None else (rgb - 0.5) * 4
        return self.cnn(x)


def train(
    model: Observer,
    *,
    steps: int,
    batch_size: int,
    seed: int = 0,
    lr: float = 3e-3,
    fixed_batch: bool = False,
    log_every: int = 0,
    contrast=(0.01, 0.2),
):
    """Adam on cross-entropy; returns the per-step losses (``fixed_batch``: the same images every step)."""
    data_gen = torch.Generator().manual_seed(seed)
    noise_gen = torch.Generator().manual_seed(seed + 1)
    opt = torch.optim.Adam(
        [{"params": model.cnn.parameters()}]
        + ([{"params": [model.front_end.defocus_diopters], "lr": 0.05}] if model.front_end is not None else []),
        lr=lr,
    )
    batch = gabor_batch(batch_size, data_gen, contrast=contrast) if fixed_batch else None
    losses = []
    for step in range(steps):
        rgb, labels = batch if fixed_batch else gabor_batch(batch_size, data_gen, contrast=contrast)
        loss = nn.functional.cross_entropy(model(rgb.to(torch.float32), noise_gen), labels)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if log_every and (step + 1) % log_every == 0:
            extra = (
                f", defocus {float(model.front_end.defocus_diopters.detach()):+.2f} D"
                if model.front_end is not None
                else ""
            )
            print(f"  step {step + 1:3d}: loss {sum(losses[-log_every:]) / log_every:.3f}{extra}")
    return losses


@torch.no_grad()
def accuracy(model: Observer, *, n: int = 256, seed: int = 123) -> float:
    rgb, labels = gabor_batch(n, torch.Generator().manual_seed(seed))
    pred = model(rgb.to(torch.float32), torch.Generator().manual_seed(seed + 1)).argmax(-1)
    return float((pred == labels).to(torch.float64).mean())


def main(steps: int = 60, batch_size: int = 16):
    OUT.mkdir(exist_ok=True)
    torch.manual_seed(0)
    t = time.perf_counter()
    eye_model = Observer(EyeFrontEnd())
    print(
        f"front end: {eye_model.front_end.sampler.n_cones} cones, {len(WAVELENGTHS_NM)} wavelengths, PSF "
        f"{eye_model.front_end.eye.optics.psf_size_px} px; built in {time.perf_counter() - t:.1f} s"
    )
    # RandomEye's fast PSF path (issue #18): each wavelength's fine grid, integrated over pixels exactly
    # (RandomEyeDefaults.psf_spacing_ratio; None gives the one 315-sample grid of WavefrontOptics.psf_for)
    print(f"fine PSF grids per wavelength (samples per side): {eye_model.front_end.eye.psf_fine_samples()}")
    print("training through the front end (RandomEye + Poisson noise):")
    t = time.perf_counter()
    eye_losses = train(eye_model, steps=steps, batch_size=batch_size, log_every=10)
    t_eye = (time.perf_counter() - t) / steps
    rgb_model = Observer(None)
    t = time.perf_counter()
    rgb_losses = train(rgb_model, steps=steps, batch_size=batch_size)
    t_rgb = (time.perf_counter() - t) / steps
    acc_eye, acc_rgb = accuracy(eye_model), accuracy(rgb_model)
    print(
        f"test accuracy (256 Gabors, ±{TILT_DEG:g} deg, contrast 0.01-0.2, {MEAN_LUMINANCE_CD_M2:g} cd/m2, "
        f"{INTEGRATION_TIME_S * 1e3:g} ms): "
        f"through the eye {acc_eye:.1%}, RGB baseline {acc_rgb:.1%}"
    )
    print(f"learned defocus: {float(eye_model.front_end.defocus_diopters.detach()):+.2f} D (started at +0.60 D)")
    print(f"time per step (batch {batch_size}): front end + CNN {t_eye * 1e3:.0f} ms, RGB CNN {t_rgb * 1e3:.0f} ms")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no figure written")
        return
    rgb, labels = gabor_batch(2, torch.Generator().manual_seed(7))
    front_end = eye_model.front_end
    with torch.no_grad():
        planes = front_end(rgb.to(torch.float32), torch.Generator().manual_seed(8))
    fig, axes = plt.subplots(1, 4, figsize=(16, 4.6), layout="constrained")
    half_in = IMAGE_PX * PIXEL_DEG / 2
    grey = rgb[0, 0]  # the Gabor is achromatic: R = G = B
    michelson = float((grey.max() - grey.min()) / (grey.max() + grey.min()))
    im = axes[0].imshow(grey.numpy(), cmap="gray", vmin=0, vmax=1, extent=[-half_in, half_in, -half_in, half_in])
    tilt = f"{'+' if int(labels[0]) else '−'}{TILT_DEG:g}°"
    axes[0].set_title(f"input: class {int(labels[0])} ({tilt} from vertical),\ncontrast {michelson:.2f}", fontsize=10)
    fig.colorbar(im, ax=axes[0], label="display RGB value (R = G = B)")
    half_out = front_end.sampler.mosaic.size_deg[0] / 2
    # one symmetric scale for the three planes, set by the L and M planes (the sparser S cones are noisier)
    vlim = float(planes[0, :2].abs().max())
    for k, name in enumerate("LMS"):
        im = axes[k + 1].imshow(
            planes[0, k].numpy(),
            cmap="RdBu_r",
            vmin=-vlim,
            vmax=vlim,
            extent=[-half_out, half_out, -half_out, half_out],
        )
        axes[k + 1].set_title(f"{name}-cone contrast", fontsize=10)
    fig.colorbar(im, ax=axes[1:], extend="both", label="cone contrast (excitation / grey-field excitation − 1)")
    for a in axes:
        a.set_xlabel("x (deg)")
    axes[0].set_ylabel("y (deg)")
    fig.suptitle(
        f"One training input through a random eye (Poisson noise, {INTEGRATION_TIME_S * 1e3:g} ms, "
        f"{MEAN_LUMINANCE_CD_M2:g} cd/m²): the CNN's L, M and S input planes\n"
        "(one shared colour scale, set by the largest L or M contrast; S values beyond it are clipped)"
    )
    fig.supxlabel(textwrap.fill(CAPTION, 180), fontsize=8)
    fig.savefig(OUT / "06_train_through_front_end_inputs.png", dpi=80)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7.5, 5), layout="constrained")
    smooth = lambda v: torch.tensor(v).unfold(0, 5, 1).mean(-1).numpy()  # noqa: E731
    steps_axis = torch.arange(5, len(eye_losses) + 1).numpy()  # each mean ends at this step
    ax.plot(steps_axis, smooth(eye_losses), label=f"through the eye (test accuracy {acc_eye:.0%})")
    ax.plot(steps_axis, smooth(rgb_losses), label=f"RGB baseline (test accuracy {acc_rgb:.0%})")
    ax.axhline(math.log(2), color="0.5", ls="--", lw=1, label="chance (ln 2)")
    ax.set_xlabel(f"training step (batch of {batch_size})")
    ax.set_ylabel("cross-entropy loss (nats; 5-step running mean)")
    ax.set_title(f"Gabor orientation (±{TILT_DEG:g}°, contrast 0.01–0.2): training loss", fontsize=11)
    ax.legend(fontsize=9)
    fig.supxlabel(textwrap.fill(CAPTION, 110), fontsize=7)
    fig.savefig(OUT / "06_train_through_front_end.png", dpi=100)
    print(f"wrote {OUT / '06_train_through_front_end.png'}")


if __name__ == "__main__":
    main()
