"""WavefrontOptics: time and error vs wavelength step, PSF support, padding and dtype (prints a table).

Reference configuration: float64, 1 nm bands, PSF radius 96 λ/p beyond the geometric blur, mean padding.
Error: the L/M/S-weighted retinal images (Stockman & Sharpe 2° fundamentals as spectral weights,
summed over λ) compared with the reference, max |Δ| / mean, in percent.

Run: ``.venv/bin/python benchmarks/optics.py`` (about a minute). The machine is noisy: compare rows
of one run.
"""

import time

import torch

import retinatorch as rt
from _timing import best_time
from retinatorch.datasets.cie import stockman_sharpe_2deg_fundamentals

B, SIZE, PIX = 4, 128, 1.0 / 60


def cone_images(irr, wl):
    w = stockman_sharpe_2deg_fundamentals(wl).to(irr.dtype) * rt.wavelength_weights_nm(wl).to(irr.dtype)[:, None]
    return torch.einsum("blhw,lc->bchw", irr, w).double()


def run(step, radius, dtype, padding, rgb, ref=None):
    wl = rt.wavelengths_nm(400, 700, step)
    t0 = time.perf_counter()
    optics = rt.WavefrontOptics(
        wavelengths_nm=wl, pixel_size_deg=PIX, psf_radius_factor=radius, padding=padding, image_size=(SIZE, SIZE)
    ).to(dtype)
    build = time.perf_counter() - t0
    rad = rt.DisplayToSpectral("natural", wavelengths_nm=wl, clip_negative=True)(rgb).to(dtype)
    with torch.no_grad():
        t = best_time(lambda: optics(rad))
        out = cone_images(optics(rad), wl)
    err = float("nan") if ref is None else float(((out - ref).abs().amax() / ref.mean()) * 100)
    return out, t, build, optics.psf_size_px, err


def main():
    torch.manual_seed(0)
    rgb = rt.scene.dead_leaves(
        SIZE, batch_size=B, n_disks=200, radius_px=(2, 40), generator=torch.Generator().manual_seed(0)
    )
    print(
        f"torch {torch.__version__}, threads {torch.get_num_threads()}; B={B}, {SIZE}x{SIZE}, pixel 1 arcmin, "
        "standard human 3 mm"
    )
    ref, t_ref, b_ref, k_ref, _ = run(1, 96.0, torch.float64, "mean", rgb)
    print(f"reference: 1 nm, radius 96 λ/p (K={k_ref} px), float64: {t_ref * 1e3:.0f} ms/batch, built in {b_ref:.1f} s")
    print("| step nm | L | radius λ/p | K px | padding | dtype | ms/batch | build s | max err % |")
    print("|---|---|---|---|---|---|---|---|---|")
    for step in (1, 5, 10, 20):
        for radius in (8.0, 16.0, 32.0, 64.0):
            for dtype in (torch.float64, torch.float32):
                for padding in ("mean", "zero") if (step, radius) == (10, 32.0) else ("mean",):
                    _, t, b, k, err = run(step, radius, dtype, padding, rgb, ref)
                    L = rt.wavelengths_nm(400, 700, step).numel()
                    print(
                        f"| {step} | {L} | {radius:g} | {k} | {padding} | {str(dtype)[6:]} | {t * 1e3:.1f} | "
                        f"{b:.2f} | {err:.3f} |"
                    )


if __name__ == "__main__":
    main()
