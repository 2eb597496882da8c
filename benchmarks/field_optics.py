"""Field optics (ISETBio's optics ensemble): time against the number of zones K, and the zoning error against the
zone spacing (prints tables).

Workload: B=2 dead-leaves images, 96×384 px over a 2°×8° field centred at (5.5°, 0) (1.25 arcmin pixels), the
natural display's LCD-Apple, 16 wavelengths (400:20:700 nm), float32, Polans et al. (2015) subject 6 (ISETBio's
rank 1), 3 mm pupil, raised-cosine weights, the optics' default PSF support (63 px here). Paths, all in one run:

- "K spectral passes": ISETBio's method (``computeForOIensemble``: K full spectral retinal images, each sampled
  by the whole mosaic, mixed per cone: ``FrontEnd.forward_spectral``);
- "K low-rank passes": one exact low-rank pass per zone over the whole image (the public per-zone tables,
  ``lowrank_tables(..., zone=k)``), mixed per cone;
- "zoned": retinatorch's path (``FrontEnd.mean_excitations``): each zone convolved over its window alone (its
  cones' pixels plus the PSF's half-width), the windows stacked in one FFT, one sparse sampling;
- "one zone": the single-PSF low-rank front end at the same image size.

"zones/cone" is the mean number of zones whose weight reaches a cone, and "window area" the zones' windows' total
area over the image's: the zoned path's work is about that area ratio times a single zone's, which bounds how
close it can come to one zone. Both quantal-efficiency models are timed: the eccentricity-varying cones (the
default, rank R=6 here) and per-type (R=1). Times: best of 3 after a warm-up. Zoning error: the largest |z| =
|E_ref − E|/√E_ref over cones (Poisson SDs, ``rt.shift_invariance_z``) against a dense reference (0.5° spacing).

Run: ``.venv/bin/python benchmarks/field_optics.py`` (a few minutes; the zones' PSFs go to the on-disk cache).
"""

import copy

import torch

import retinatorch as rt
from _timing import best_time

CENTER, FIELD, SIZE = (5.5, 0.0), (8.0, 2.0), (96, 384)


def build(spacing, sampler=None, wl=None, eccentricity_varying=True):
    pix = FIELD[0] / SIZE[1]
    display = rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=wl)
    if spacing is None:
        optics = rt.WavefrontOptics.from_polans(
            6,
            CENTER,
            wavelengths_nm=wl,
            pixel_size_deg=pix,
            pupil_diameter_mm=3.0,
            image_size=SIZE,
            image_center_deg=CENTER,
        )
    else:
        optics = rt.FieldOptics.from_polans(
            6,
            wavelengths_nm=wl,
            pixel_size_deg=pix,
            image_size=SIZE,
            image_center_deg=CENTER,
            zone_spacing_deg=spacing,
        )
    if sampler is None:
        mosaic = rt.ConeMosaic.generate(size_deg=(FIELD[0] - 0.3, FIELD[1] - 0.3), center_deg=CENTER, seed=0)
        sampler = rt.ConeMosaicSampling(
            mosaic, wavelengths_nm=wl, pixel_size_deg=pix, image_size=SIZE, eccentricity_varying=eccentricity_varying
        )
    return rt.FrontEnd(display, optics, sampler)


def k_lowrank_passes(fe, x):
    """K exact low-rank passes over the whole image, one per zone, mixed per cone with the merging weights."""
    weights = fe.merging_weights().to(x.dtype)
    out = 0
    for k in range(fe.n_zones):
        t = fe.lowrank_tables(*SIZE, x.dtype, x.device, zone=k)
        out = out + weights[k] * fe.sampler.excitations_from_reduced(
            fe.reduced_images_lowrank(x, tables=t), tables=t.sampling
        )
    return out


def main():
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    wl = rt.wavelengths_nm(400, 700, 20)
    rgb = rt.scene.dead_leaves(SIZE[1], batch_size=2, n_disks=400, generator=torch.Generator().manual_seed(0))
    rgb = rgb[..., : SIZE[0], :].contiguous()
    for varying in (True, False):
        one = build(None, wl=wl, eccentricity_varying=varying)
        sampler = one.sampler
        print(
            f"\n## Time against K (B=2, {SIZE[0]}x{SIZE[1]} px, {wl.numel()} wavelengths, {sampler.n_cones} cones, "
            f"{'eccentricity-varying' if varying else 'per-type'} cone qe, rank R={sampler.qe_rank})"
        )
        print(
            "| spacing deg | K | K spectral passes ms | K low-rank passes ms | zoned ms | vs spectral | vs low-rank | "
            "x one zone | zones/cone | window area |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|")
        fe32 = copy.deepcopy(one).to(torch.float32)
        x = rgb.float()
        with torch.no_grad():
            t_one = best_time(lambda: fe32(x))
            t_spec1 = best_time(lambda: fe32.forward_spectral(x))
            print(f"| one zone | 1 | {t_spec1 * 1e3:.0f} | {t_one * 1e3:.0f} | {t_one * 1e3:.0f} | | | 1.00 | 1 | 1 |")
            for spacing in (4.0, 2.0, 1.0):
                fe = copy.deepcopy(build(spacing, sampler, wl)).to(torch.float32)
                t_low = best_time(lambda fe=fe: fe(x))
                t_pass = best_time(lambda fe=fe: k_lowrank_passes(fe, x))
                t_spec = best_time(lambda fe=fe: fe.forward_spectral(x), repeats=1)
                windows = fe.zone_windows(*SIZE)
                per_cone = sum(win.cones.numel() for win in windows) / sampler.n_cones
                area = sum((i1 - i0) * (j1 - j0) for (i0, i1, j0, j1) in (w.input_box for w in windows))
                print(
                    f"| {spacing:g} | {fe.n_zones} | {t_spec * 1e3:.0f} | {t_pass * 1e3:.0f} | {t_low * 1e3:.0f} | "
                    f"{t_spec / t_low:.1f}x | {t_pass / t_low:.1f}x | {t_low / t_one:.1f} | {per_cone:.2f} | "
                    f"{area / (SIZE[0] * SIZE[1]):.1f} |"
                )
    one = build(None, wl=wl)
    sampler = one.sampler
    print("\n## Zoning error against the zone spacing (float64; reference: 0.5 deg spacing)")
    print("| spacing deg | K | max abs z (Poisson SDs) | 99th percentile abs z |")
    print("|---|---|---|---|")
    x64 = rgb.double()
    with torch.no_grad():
        ref = build(0.5, sampler, wl)
        for spacing in (None, 4.0, 2.0, 1.0):
            fe = one if spacing is None else build(spacing, sampler, wl)
            z = rt.shift_invariance_z(ref, fe, x64).abs()
            print(
                f"| {'one PSF' if spacing is None else f'{spacing:g}'} | {fe.n_zones} | {float(z.max()):.2f} | "
                f"{float(z.flatten().quantile(0.99)):.2f} |"
            )
        print(f"(reference: K = {ref.n_zones})")


if __name__ == "__main__":
    main()
