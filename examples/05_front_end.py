"""The README demo: an RGB image through ``FrontEnd.human(...)`` (display -> optics -> cone mosaic).

Shows the input, the retinal image (rendered back to sRGB), the cone excitation map and the mosaic,
and prints the time per stage and of the exact low-rank path. Writes ``outputs/05_front_end.png``.
Runs in about ten seconds on a CPU.
"""

import time
from pathlib import Path

import torch

import retinatorch as rt
from retinatorch import scene

OUT = Path(__file__).resolve().parents[1] / "outputs"


def timed(fn):
    fn()
    t = time.perf_counter()
    out = fn()
    return out, (time.perf_counter() - t) * 1e3


def main():
    OUT.mkdir(exist_ok=True)
    size, fov = 128, 2.0
    t = time.perf_counter()
    fe = rt.FrontEnd.human(image_size=size, field_of_view_deg=fov, display="natural", mean_luminance_cd_m2=100.0)
    print(
        f"FrontEnd.human: {fe.sampler.n_cones} cones over {fov} deg, {fe.display.wavelengths_nm.numel()} "
        f"wavelengths, PSF {fe.optics.psf_size_px} px, built in {time.perf_counter() - t:.1f} s"
    )
    gen = torch.Generator().manual_seed(0)
    rgb = scene.dead_leaves(size, batch_size=1, n_disks=120, radius_px=(3, 40), generator=gen)
    pix = fov / size
    gabor = scene.to_rgb(
        scene.gabor(
            size, pixel_size_deg=pix, cycles_per_deg=6.0, contrast=0.9, gaussian_sigma_deg=0.35, orientation_deg=30.0
        )
    )
    rgb = torch.cat([rgb, gabor])  # a batch of two images
    with torch.no_grad():
        radiance, t_display = timed(lambda: fe.display(rgb))
        retina, t_optics = timed(lambda: fe.optics(radiance))
        exc_spectral, t_sampling = timed(lambda: fe.sampler(retina))
        exc, t_lowrank = timed(lambda: fe(rgb))
    print(
        f"stages (B=2, {size}x{size}): display {t_display:.1f} ms, optics {t_optics:.1f} ms, "
        f"sampling {t_sampling:.1f} ms; exact low-rank path {t_lowrank:.1f} ms"
    )
    rel = float(((exc - exc_spectral).abs() / exc_spectral.abs()).max())
    print(f"low-rank vs spectral path: max relative difference {rel:.2e}")
    for k, name in enumerate("LMS"):
        sel = fe.sampler.cone_types == k
        print(f"  mean {name} excitation (image 0): {float(exc[0, sel].mean()):.1f} R* per 5 ms")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no figure written")
        return
    wl = fe.display.wavelengths_nm
    retina_srgb = rt.radiance_to_srgb(retina.clamp(min=0), wl)
    fig, axes = plt.subplots(2, 4, figsize=(16, 8))
    for row in range(2):
        axes[row, 0].imshow(rgb[row].permute(1, 2, 0).numpy())
        axes[row, 0].set_title("input (sRGB on the natural display)")
        axes[row, 1].imshow(retina_srgb[row].permute(1, 2, 0).clamp(0, 1).numpy())
        axes[row, 1].set_title("retinal image (3 mm pupil, LCA)")
        img = fe.sampler.mosaic.to_image(exc[row], (size, size), pixel_size_deg=pix)[0, 0]
        axes[row, 2].imshow(img.numpy(), cmap="gray")
        axes[row, 2].set_title("cone excitations (each pixel: nearest cone)")
        for ax in axes[row, :3]:
            ax.axis("off")
    fe.sampler.mosaic.plot(axes[0, 3])
    axes[0, 3].set_title(f"mosaic: {fe.sampler.n_cones} cones")
    axes[1, 3].bar(
        ["display", "optics", "sampling", "low-rank\n(all stages)"],
        [t_display, t_optics, t_sampling, t_lowrank],
        color=["C0", "C1", "C2", "C3"],
    )
    axes[1, 3].set_ylabel("ms per batch of 2")
    axes[1, 3].set_title("time per stage")
    fig.tight_layout()
    path = OUT / "05_front_end.png"
    fig.savefig(path, dpi=90)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
