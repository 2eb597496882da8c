"""One RGB image on three displays (LCD-Apple, OLED-Sony, natural): the chapter's Fig. 3.

The same digital values give different spectra on each display; rendered back to sRGB (for a
viewer with an sRGB monitor) the images differ in colour, and the mean spectrum of a small region
shows why. Writes ``outputs/01_display_variation.png`` and prints the mean luminance per display.
Runs in a few seconds on a CPU.
"""

from pathlib import Path

import torch

import retinatorch as rt
from retinatorch import scene

OUT = Path(__file__).resolve().parents[1] / "outputs"


def main():
    OUT.mkdir(exist_ok=True)
    wl = rt.wavelengths_nm(400, 700, 5)
    gen = torch.Generator().manual_seed(0)
    rgb = scene.dead_leaves(128, batch_size=1, n_disks=150, radius_px=(4, 48), generator=gen)
    displays = ["LCD-Apple", "OLED-Sony", "natural"]
    renders, spectra = [], []
    region = (slice(56, 72), slice(56, 72))
    for name in displays:
        rad = rt.DisplayToSpectral(name, wavelengths_nm=wl)(rgb)
        y = rt.luminance_cd_m2(rad, wl)
        print(
            f"{name:12s} mean luminance {float(y.mean()):7.2f} cd/m^2, "
            f"pixel {rt.Display.load(name).pixel_size_deg:.4f} deg"
        )
        renders.append(rt.radiance_to_srgb(rad, wl, white_luminance_cd_m2=float(y.max()))[0])
        spectra.append(rad[0, :, region[0], region[1]].mean(dim=(1, 2)))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no figure written")
        return
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.8))
    for ax, name, img in zip(axes, displays, renders):
        ax.imshow(img.permute(1, 2, 0).clamp(0, 1).numpy())
        ax.add_patch(plt.Rectangle((56, 56), 16, 16, fill=False, color="w", lw=1.5))
        ax.set_title(name)
        ax.axis("off")
    for name, s in zip(displays, spectra):
        axes[3].plot(wl.numpy(), s.numpy(), label=name)
    axes[3].set_xlabel("wavelength (nm)")
    axes[3].set_ylabel("radiance (photons/s/sr/m²/nm)")
    axes[3].set_title("mean spectrum of the boxed region")
    axes[3].legend(fontsize=8)
    fig.tight_layout()
    path = OUT / "01_display_variation.png"
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
