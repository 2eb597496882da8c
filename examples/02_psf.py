"""PSFs of the human eye (the chapter's Fig. 5).

Top: the standard human eye (Thibos 3 mm mean, ISETBio's "wvf human") at 450/550/650 nm, with
longitudinal chromatic aberration (in focus at 550 nm). Bottom: one Jaeken & Artal (2012) subject
at 0/10/20/30 deg temporal eccentricity (550 nm, 4 mm pupil), and 1-D horizontal profiles.
Writes ``outputs/02_psf.png``. Runs in a few seconds on a CPU.
"""

from pathlib import Path

import torch

import retinatorch as rt

OUT = Path(__file__).resolve().parents[1] / "outputs"


def main():
    OUT.mkdir(exist_ok=True)
    spacing, n = 0.2, 512  # arcmin per sample, samples: a 102 arcmin field
    waves = torch.tensor([450.0, 550.0, 650.0], dtype=torch.float64)
    human = rt.wavefront_psf(
        rt.datasets.zernike.thibos_mean(3.0),
        wavelengths_nm=waves,
        measured_pupil_diameter_mm=3.0,
        pupil_diameter_mm=3.0,
        num_samples=n,
        sample_spacing_arcmin=spacing,
    )
    eccs = [0.0, 10.0, 20.0, 30.0]
    subj = torch.stack([rt.WavefrontOptics.jaeken_artal_zernike(1, "right", e) for e in eccs])
    ecc_psf = rt.wavefront_psf(
        subj,
        wavelengths_nm=[550.0],
        measured_pupil_diameter_mm=4.0,
        pupil_diameter_mm=4.0,
        num_samples=n,
        sample_spacing_arcmin=spacing,
    )[:, 0]
    for w, p in zip(waves.tolist(), human):
        print(f"standard human {w:.0f} nm: peak {float(p.max()):.4f} of unit energy")
    for e, p in zip(eccs, ecc_psf):
        print(f"Jaeken & Artal subject 1, {e:4.0f} deg: peak {float(p.max()):.4f}")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no figure written")
        return
    crop = slice(n // 2 - 40, n // 2 + 40)
    fig, axes = plt.subplots(2, 5, figsize=(17, 6.5))
    for ax, w, p in zip(axes[0], waves.tolist(), human):
        ax.imshow(
            p[crop, crop].numpy(), cmap="magma", extent=[-40 * spacing, 40 * spacing, -40 * spacing, 40 * spacing]
        )
        ax.set_title(f"standard human, {w:.0f} nm")
        ax.set_xlabel("arcmin")
    x = (torch.arange(n) - n // 2) * spacing
    for w, p in zip(waves.tolist(), human):
        axes[0, 3].plot(x, p[n // 2].numpy(), label=f"{w:.0f} nm")
    axes[0, 3].set_xlim(-6, 6)
    axes[0, 3].legend()
    axes[0, 3].set_title("horizontal profiles")
    axes[0, 4].axis("off")
    for ax, e, p in zip(axes[1], eccs, ecc_psf):
        ax.imshow(
            p[crop, crop].numpy(), cmap="magma", extent=[-40 * spacing, 40 * spacing, -40 * spacing, 40 * spacing]
        )
        ax.set_title(f"Jaeken & Artal #1, {e:.0f} deg")
        ax.set_xlabel("arcmin")
    for e, p in zip(eccs, ecc_psf):
        axes[1, 4].plot(x, p[n // 2].numpy(), label=f"{e:.0f} deg")
    axes[1, 4].set_xlim(-8, 8)
    axes[1, 4].legend()
    axes[1, 4].set_title("horizontal profiles, 550 nm")
    fig.tight_layout()
    path = OUT / "02_psf.png"
    fig.savefig(path, dpi=100)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
