"""A 6°×1° cone mosaic strip from the fovea and its excitations to a harmonic (the chapter's Fig. 11).

A 4 c/deg achromatic grating of constant contrast on the natural display goes through the standard
human optics (3 mm pupil) to a mosaic spanning 0-6 deg of the horizontal meridian. Cone density
falls and apertures grow with eccentricity, so excitations per cone rise while the optics and the
sparser sampling lower the modulation. Writes ``outputs/03_mosaic.png``; prints the mean excitation per
cone type. Runs in a few seconds on a CPU.
"""

import time
from pathlib import Path

import torch

import retinatorch as rt
from retinatorch import scene

OUT = Path(__file__).resolve().parents[1] / "outputs"


def main():
    OUT.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    mosaic = rt.ConeMosaic.generate(size_deg=(6.0, 1.0), center_deg=(3.0, 0.0), seed=0)
    print(f"mosaic: {mosaic.n_cones} cones (L, M, S = {mosaic.type_counts()}) in {time.perf_counter() - t0:.2f} s")
    wl = rt.wavelengths_nm(400, 700, 10)
    pix = 1.0 / 60
    h, w = 72, 372  # 1.2 x 6.2 deg at 1 arcmin: covers the strip
    x, _ = scene.coordinates_deg((h, w), pix)
    pattern = scene.harmonic((h, w), pixel_size_deg=pix, cycles_per_deg=4.0, contrast=0.8, mean=0.5)
    display = rt.DisplayToSpectral("natural", wavelengths_nm=wl, mean_luminance_cd_m2=100.0, clip_negative=True)
    optics = rt.WavefrontOptics(wavelengths_nm=wl, pixel_size_deg=pix, image_size=(h, w))
    sampler = rt.ConeMosaicSampling(
        mosaic, wavelengths_nm=wl, pixel_size_deg=pix, image_center_deg=(3.0, 0.0), image_size=(h, w)
    )
    t0 = time.perf_counter()
    with torch.no_grad():
        excitations = sampler(optics(display(scene.to_rgb(pattern))))[0]
    print(f"display -> optics -> {mosaic.n_cones} cones: {(time.perf_counter() - t0) * 1e3:.0f} ms")
    for k, name in enumerate("LMS"):
        sel = mosaic.cone_types == k
        print(f"  {name} cones: mean {float(excitations[sel].mean()):9.1f} R* per 5 ms")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no figure written")
        return
    fig, axes = plt.subplots(3, 1, figsize=(14, 8.5))
    mosaic.plot(axes[0])
    axes[0].set_title("cone mosaic (L red, M green, S blue; apertures to scale)")
    mosaic.plot(axes[1], values=excitations, cmap="gray")
    axes[1].set_title("excitations to a 4 c/deg, 80% contrast grating (natural display, 100 cd/m², 3 mm pupil)")
    ecc = mosaic.positions_deg[:, 0]
    bins = torch.linspace(0, 6, 25)
    centre = 0.5 * (bins[1:] + bins[:-1])
    for k, (name, color) in enumerate(zip("LMS", ("tab:red", "tab:green", "tab:blue"))):
        sel = mosaic.cone_types == k
        idx = torch.bucketize(ecc[sel], bins) - 1
        means = torch.stack(
            [
                excitations[sel][idx == i].mean() if (idx == i).any() else torch.tensor(float("nan"))
                for i in range(centre.numel())
            ]
        )
        axes[2].plot(centre, means, "o-", color=color, label=f"{name} mean")
    axes[2].set_xlabel("eccentricity (deg)")
    axes[2].set_ylabel("R* per 5 ms")
    axes[2].legend()
    axes[2].set_title("mean excitation per type vs eccentricity")
    fig.tight_layout()
    path = OUT / "03_mosaic.png"
    fig.savefig(path, dpi=100)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
