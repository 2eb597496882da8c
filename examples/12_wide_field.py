"""A wide field through shift-variant optics: a 4° × 18° vertical strip at (5.5°, 0) with optics zones 2° apart.

Issue #16's wide-field case, after ISETBio's ``demoPeripheralOpticsRetinalImage`` (isetbio/isetbio): one cone mosaic
over a field far larger than one PSF's region of shift invariance, K optics of Polans et al. (2015) subject 6
(ISETBio's foveal rank 1; 3 mm pupil, right eye) each measured at a zone centre of ISETBio's hexagonal grid 2° apart
(``cMosaic.oiEnsembleGenerate``), each cone's K excitations mixed with the raised-cosine merging weights
(``cMosaic.computeForOIensemble``; here :class:`retinatorch.FieldOptics` through :class:`retinatorch.FrontEnd`):

    E_n = Σ_k w_kn E_n^(k),   Σ_k w_kn = 1,   w̃_kn = ½ (1 + cos(π min(1, d_kn / s))),   s = 2°,

with d_kn the distance of cone n from zone centre k. The strip has ISETBio's demo's orientation
(``cMosaic('sizeDegs', [4 18])``, width × height): 4° wide and 18° tall, centred at (5.5°, 0), so x = 3.5..7.5° and
y = −9..9° (inside the Polans data, horizontal −40..40°, vertical −25..25°). The zones cover ISETBio's region, one
degree smaller than the mosaic, 3° × 16° centred on the strip (``FrontEnd.human`` takes no zone region, so the
:class:`~retinatorch.FieldOptics` is built with ``FieldOptics.from_polans(..., zone_region_deg=(3, 16))`` and the
front end from its parts): K = 20 zones in ten rows of two (x = 4 and 6° or 5 and 7°, y = ±0.87 .. ±7.79°), and
every cone lies within 1.75° of a zone centre, inside at least one raised cosine's 2° support.

The figure, (a)–(f) side by side on the strip's y axis: (a) the stimulus (grey dead leaves on ISETBio's demo
display, CRT-Sony-HorwitzLab, scaled to a mean of 100 cd/m²); (b) the zoned model's retinal irradiance at 540 nm,
the K zone images mixed pixel by pixel with the weights at each pixel centre, Σ_k w_k(x) I_k(x) (the model mixes per
cone; since the weights change over degrees and a cone samples the image over arcminutes, the mosaic sampling this
image gives the per-cone mix to the printed accuracy); (c) the largest merging weight max_k w_k(x) at each point,
with the zone centres (×, numbered as sorted, nearest the fovea first), each zone's support (dashed: the raised
cosine reaches 0 one spacing from its centre) and ISETBio's 3° × 16° zone region; (d) the noise-free excitations of
every cone (R* per integration time; S cones are the dark specks); (e) each cone's difference between the zoned model
and one PSF measured at the strip centre (5.5°, 0), in Poisson standard deviations of the zoned excitation,

    z_n = (E_n^zoned − E_n^one PSF) / √E_n^zoned          (:func:`retinatorch.shift_invariance_z`),

with the region around (5.5°, 0) in which every cone keeps |z| < 1 (:func:`retinatorch.shift_invariant_field_deg`)
outlined; (f) the largest and the 95th-percentile |z| in 0.5° bands of y along the strip (where one PSF fails: where
|z| > 1); below, (g) the zoned retinal image in 1.2° windows around the five zones at x = 5° and (h) their PSFs at
540 nm, each normalised to its peak, at 0.25 arcmin sampling (the model samples them on its 2-arcmin pixels),
±8 arcmin (ISETBio's ``visualizeThePSFs`` shows ±15).

Differences from ISETBio's demo: the stimulus is a grey dead-leaves image (ISETBio's demo uses an fMRI stimulus image
that is not public here), set as display RGB with the image's mean luminance scaled to 100 cd/m² (ISETBio's demo
builds its display for a 100 cd/m² mean, ``meanLuminanceCdPerM2``, and takes the image's luminance from its
settings). The image is the strip itself, and the mosaic fills it less 0.1° on each side (3.8° × 17.8°, room for the
edge cones' apertures) where ISETBio's is the full 4° × 18°; the zone region is ISETBio's all the same. Sampling is
coarse, to run in seconds: 16 wavelengths (400:20:700 nm) instead of 31, 2-arcmin pixels (ISETBio's presentation
display has 0.6, ``stimulusResolutionDegs = 1/100``), so the image does not resolve the optics' cut-off (its Nyquist
pixel is 0.3 arcmin at 550 nm for a 3 mm pupil) and the z measure the PSFs as seen through 2-arcmin pixels
(3-arcmin pixels save no measurable time, which goes to the zones' PSFs and fixed costs, and raise the largest |z| by
6 %). The PSFs come from retinatorch's own pupil sampling (ISETBio: 601 pupil samples). Panel (d) shows excitations,
where ISETBio's demo shows the cone modulations (E − E_b)/E_b against a uniform grey (RGB 0.5) background scene.
The central refraction (the subject's foveal defocus) is subtracted from every zone, ISETBio's per-subject default
(``PolansOptics.constants.subjectRequiresCentralRefractionCorrection``, which :meth:`FrontEnd.human
<retinatorch.FrontEnd.human>` follows); ISETBio's demo script turns it off, which leaves subject 6's foveal defocus of
about 1.4 D (c₄ = 0.81 µm over the 4 mm measurement pupil) in every zone: a blur circle some 14 arcmin across (1.4 D ×
3 mm) over the whole strip. As ISETBio's demo, the piston and tilt terms are zero and the PSFs are not re-centred. The
cone mosaic is retinatorch's (its own lattice and density model, seed 0, right eye; integration time the default
5 ms), not an ISETBio ``cMosaic``; it has no optic disc, which the strip does not need (a right eye's blind spot lies
some 12–18° into the temporal field, beyond x = 7.5°). The off-axis (cos⁴) falloff is on and evaluated at each
pixel's true field position (ISETBio takes the axis at the optical image's own centre); the zoned and the one-PSF
front ends share it, the display and the mosaic.

Writes ``outputs/12_wide_field.png`` and prints K, the cone counts, the times, two checks (the zoned front end
against ISETBio's method, K full spectral retinal images each sampled by the mosaic and mixed per cone: equal to
about 1e-13 Poisson SDs; and panel (b)'s pixel mix against it) and |z| per 2° band of y. Runs in about 13 s (wall
time, import included; peak memory 1.3 GB) on two shared CPU cores with ``OMP_NUM_THREADS=1`` once the mosaic, its
sampling and the 20 zones' PSFs are in the disk cache; the first run (or ``RETINATORCH_DISK_CACHE=0``) computes
them: about 26 s, 1.7 GB. With torch's two threads on cores that other jobs keep busy the same runs took 26-56 s and
about 57 s (every multi-threaded operation waits for the busy core).

References:
    Wandell, B. A., Brainard, D. H., & Cottaris, N. P. (2022). Visual encoding: Principles and software.
    In Progress in Brain Research, vol. 273, pp. 199-229 (Elsevier). doi:10.1016/bs.pbr.2022.04.006.
    Polans, J., Jaeken, B., McNabb, R. P., Artal, P., & Izatt, J. A. (2015). Wide-field optical model of the human
    eye with asymmetrically tilted and decentered lens that reproduces measured ocular aberrations. Optica 2,
    124-134. doi:10.1364/OPTICA.2.000124.
    ISETBio: https://github.com/isetbio/isetbio (``cMosaic.oiEnsembleGenerate``, ``computeForOIensemble``; the demo
    ``demoPeripheralOpticsRetinalImage``).
"""

import math
import textwrap
import time
from pathlib import Path

import torch

import retinatorch as rt
from retinatorch import scene

OUT = Path(__file__).resolve().parents[1] / "outputs"
CAPTION = (
    "Issue #16's wide field (section 3.1.2 of Wandell, Brainard & Cottaris (2022), “Visual encoding: Principles and "
    "software”, Prog. Brain Res. 273, 199–229, doi:10.1016/bs.pbr.2022.04.006, extended across the field as ISETBio's "
    "optics ensemble, demoPeripheralOpticsRetinalImage).  ISETBio: https://github.com/isetbio/isetbio"
)
# the field and its optics (ISETBio's demo: cMosaic('sizeDegs', [4 18]) at (5.5, 0), zones 2 deg apart)
FIELD_CENTER_DEG = (5.5, 0.0)
FIELD_SIZE_DEG = (4.0, 18.0)  # (width, height): a vertical strip, x = 3.5..7.5 deg, y = -9..9 deg
ZONE_SPACING_DEG = 2.0
ZONE_REGION_DEG = (3.0, 16.0)  # ISETBio's zone region: the mosaic less 1 deg, (width, height)
SUBJECT = 6  # Polans et al. (2015) published subject number: ISETBio's foveal rank 1
PUPIL_MM = 3.0
DISPLAY = "CRT-Sony-HorwitzLab"  # the display of ISETBio's demo
MEAN_LUMINANCE_CD_M2 = 100.0
SEED = 0
MOSAIC_MARGIN_DEG = 0.1  # the mosaic fills the image less this on each side (room for the edge cones' apertures)
# this example's sampling (coarse, to run in seconds: the time goes to the 20 zones' PSFs, not to the pixels)
WAVELENGTHS_NM = rt.wavelengths_nm(400, 700, 20)
PIXEL_DEG = 2.0 / 60
IMAGE_SIZE = (round(FIELD_SIZE_DEG[1] / PIXEL_DEG), round(FIELD_SIZE_DEG[0] / PIXEL_DEG))  # (H, W) = (540, 120)
# what the figure shows
SHOWN_NM = 540.0  # on the wavelength grid (in the PSF panels, with the optics' chromatic defocus)
PSF_ZONES_NEAR_DEG = ((5.0, 7.8), (5.0, 4.3), (5.0, 0.9), (5.0, -2.6), (5.0, -6.1))  # the zones of (g), (h)
PSF_SPACING_ARCMIN, PSF_SAMPLES, PSF_HALF_ARCMIN = 0.25, 256, 8.0
WINDOW_HALF_DEG = 0.6  # the windows of panel (g): 1.2 deg across
PROFILE_BIN_DEG, SUMMARY_BAND_DEG = 0.5, 2.0
PROFILE_WIDTH = 1.6  # panel (f)'s width over a strip's
IRRADIANCE_UNIT, IRRADIANCE_LABEL = 1e14, "10¹⁴ photons/(s·m²·nm)"


def build_front_ends():
    """The zoned front end and the one-PSF front end (the optics measured at the strip centre), sharing one display
    and one cone mosaic, and a dict of how long each part took (s)."""
    kw = dict(wavelengths_nm=WAVELENGTHS_NM, pixel_size_deg=PIXEL_DEG, image_size=IMAGE_SIZE)
    times = {}
    t = time.perf_counter()
    mosaic = rt.ConeMosaic.generate(
        size_deg=tuple(s - 2 * MOSAIC_MARGIN_DEG for s in FIELD_SIZE_DEG), center_deg=FIELD_CENTER_DEG, seed=SEED
    )
    times["mosaic"] = time.perf_counter() - t
    t = time.perf_counter()
    sampler = rt.ConeMosaicSampling(mosaic, image_center_deg=FIELD_CENTER_DEG, **kw)
    times["sampler"] = time.perf_counter() - t
    display = rt.DisplayToSpectral(DISPLAY, wavelengths_nm=WAVELENGTHS_NM, mean_luminance_cd_m2=MEAN_LUMINANCE_CD_M2)
    t = time.perf_counter()
    # FrontEnd.human takes no zone region, so the field optics are built here with ISETBio's
    field_optics = rt.FieldOptics.from_polans(
        SUBJECT,
        image_center_deg=FIELD_CENTER_DEG,
        pupil_diameter_mm=PUPIL_MM,
        zone_spacing_deg=ZONE_SPACING_DEG,
        zone_region_deg=ZONE_REGION_DEG,
        **kw,
    )
    times["zone PSFs"] = time.perf_counter() - t
    t = time.perf_counter()
    one = rt.WavefrontOptics.from_polans(
        SUBJECT, FIELD_CENTER_DEG, pupil_diameter_mm=PUPIL_MM, image_center_deg=FIELD_CENTER_DEG, **kw
    )
    times["one PSF"] = time.perf_counter() - t
    return rt.FrontEnd(display, field_optics, sampler), rt.FrontEnd(display, one, sampler), times


def stimulus() -> torch.Tensor:
    """``(1, 3, H, W)`` grey dead leaves (disk radii 1 to 40 pixels, i.e. 2 arcmin to 1.3°) in display RGB."""
    h, w = IMAGE_SIZE
    grey = scene.dead_leaves(
        (h, w), n_disks=3000, radius_px=(1.0, 40.0), color=False, generator=torch.Generator().manual_seed(SEED)
    )
    return grey.expand(1, 3, h, w).contiguous()


def pixel_positions_deg() -> torch.Tensor:
    """``(H·W, 2)`` the visual-field position (x, y) of each pixel centre, degrees, row 0 at the top (as
    :class:`~retinatorch.ConeMosaicSampling` places the image)."""
    h, w = IMAGE_SIZE
    x = FIELD_CENTER_DEG[0] + (torch.arange(w, dtype=torch.float64) - (w - 1) / 2) * PIXEL_DEG
    y = FIELD_CENTER_DEG[1] + ((h - 1) / 2 - torch.arange(h, dtype=torch.float64)) * PIXEL_DEG
    yy, xx = torch.meshgrid(y, x, indexing="ij")
    return torch.stack([xx.reshape(-1), yy.reshape(-1)], dim=1)


def zone_images_mixed(fe, rgb: torch.Tensor, pixel_weights: torch.Tensor):
    """From the K zones' full spectral retinal images I_k: ``(1, L, H, W)`` their pixel-by-pixel mix Σ_k w_k(x) I_k(x)
    (photons/(s·m²·nm)), and ``(1, N)`` ISETBio's per-cone mix (``computeForOIensemble``), Σ_k w_kn E_n(I_k)."""
    radiance = fe.display(rgb)
    cone_weights = fe.merging_weights()  # (K, N)
    h, w = IMAGE_SIZE
    image = per_cone = 0
    for k in range(fe.n_zones):
        zone_image = fe.zone_optics(k)(radiance)
        image = image + pixel_weights[k].reshape(1, 1, h, w) * zone_image
        per_cone = per_cone + cone_weights[k] * fe.sampler.mean_excitations(zone_image)
    return image, per_cone


def fine_psf(optics) -> torch.Tensor:
    """The optics' PSF at ``SHOWN_NM``, finely sampled for display (``(N, N)``, sums to 1)."""
    return rt.wavefront_psf(
        optics.zernike_um,
        wavelengths_nm=[SHOWN_NM],
        measured_pupil_diameter_mm=optics.measured_pupil_diameter_mm,
        pupil_diameter_mm=optics.pupil_diameter_mm,
        measured_wavelength_nm=optics.measured_wavelength_nm,
        lca=optics.lca,
        defocus_diopters=optics.defocus_diopters,
        num_samples=PSF_SAMPLES,
        sample_spacing_arcmin=PSF_SPACING_ARCMIN,
    )[0]


def band_stats(coord: torch.Tensor, az: torch.Tensor, edges: torch.Tensor, ecc: torch.Tensor):
    """Per band of ``coord``: (centre, n, max |z|, 95th percentile |z|, fraction with |z| > 1, min and max
    eccentricity of its cones)."""
    rows = []
    for lo, hi in zip(edges[:-1].tolist(), edges[1:].tolist()):
        sel = (coord >= lo) & (coord < hi)
        if sel.any():
            a = az[sel]
            rows.append(
                (
                    0.5 * (lo + hi),
                    int(sel.sum()),
                    float(a.max()),
                    float(a.quantile(0.95)),
                    float((a > 1).double().mean()),
                    float(ecc[sel].min()),
                    float(ecc[sel].max()),
                )
            )
    return rows


def main():
    OUT.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    fe, fe_one, times = build_front_ends()
    mosaic = fe.sampler.mosaic
    t = time.perf_counter()
    rgb = stimulus()
    t_stimulus = time.perf_counter() - t
    pos = fe.sampler.positions_deg.to(torch.float64)
    types = fe.sampler.cone_types
    counts = [int((types == k).sum()) for k in (rt.mosaic.L_CONE, rt.mosaic.M_CONE, rt.mosaic.S_CONE)]
    centers = fe.optics.zone_centers_deg
    nearest_zone_deg = float(torch.cdist(pos, centers).min(1).values.max())
    t_ms = fe.sampler.integration_time_s * 1e3
    h, w = IMAGE_SIZE
    print(
        f"strip {FIELD_SIZE_DEG[0]:g} x {FIELD_SIZE_DEG[1]:g} deg (width x height) at {FIELD_CENTER_DEG} deg, {h}x{w}"
        f" px of {PIXEL_DEG * 60:g} arcmin, {WAVELENGTHS_NM.numel()} wavelengths; Polans subject {SUBJECT}, "
        f"{PUPIL_MM:g} mm pupil, right eye"
    )
    print(
        f"K = {fe.n_zones} zones at {ZONE_SPACING_DEG:g} deg spacing on ISETBio's hexagonal grid over its "
        f"{ZONE_REGION_DEG[0]:g} x {ZONE_REGION_DEG[1]:g} deg region; every cone lies within {nearest_zone_deg:.2f} "
        "deg of a zone centre"
    )
    print(f"{fe.sampler.n_cones} cones (L, M, S = {counts[0]}, {counts[1]}, {counts[2]}), integration time {t_ms:g} ms")
    print("built in " + ", ".join(f"{k} {v:.1f} s" for k, v in times.items()))
    with torch.no_grad():
        t = time.perf_counter()
        exc = fe.mean_excitations(rgb)[0]  # (N,) R* per integration time
        t_zoned = time.perf_counter() - t
        t = time.perf_counter()
        field = rt.shift_invariant_field_deg(fe_one, fe, rgb, center_deg=FIELD_CENTER_DEG)
        t_field = time.perf_counter() - t
        z = field["z"][0]
        pixel_weights = fe.optics.merging_weights(pixel_positions_deg())  # (K, H·W)
        t = time.perf_counter()
        retina, spectral = zone_images_mixed(fe, rgb, pixel_weights)  # (1, L, H, W), (1, N)
        t_images = time.perf_counter() - t
        spectral = spectral[0]
        # in Poisson SDs: the model (zoned low-rank path) vs ISETBio's method (K full spectral passes mixed per
        # cone), and panel (b)'s check, the mosaic sampling the pixel-mixed image vs the per-cone mix
        exact = (exc - spectral) / spectral.sqrt()
        check = (fe.sampler.mean_excitations(retina)[0] - spectral) / spectral.sqrt()
    print(
        f"front end calls: zoned {t_zoned:.1f} s (first call: builds the zones' windows and kernels), z (zoned again "
        f"+ one PSF) {t_field:.1f} s; the stimulus {t_stimulus:.1f} s; the K full spectral retinal images of (b) "
        f"{t_images:.1f} s"
    )
    print(
        f"the zoned path vs ISETBio's method (K full spectral passes, mixed per cone): max |difference| "
        f"{float(exact.abs().max()):.1e} Poisson SDs"
    )
    print(
        f"mean excitation {float(exc.mean()):.1f} R* per {t_ms:g} ms; pixel-mixed image (b) vs the per-cone mix: "
        f"max |difference| {float(check.abs().max()):.3f} Poisson SDs"
    )
    az = z.abs()
    y = pos[:, 1]
    ecc = pos.norm(dim=1)
    print(
        f"one PSF at {FIELD_CENTER_DEG} deg vs the zones: max |z| {float(az.max()):.2f}, |z| > 1 for "
        f"{float((az > 1).double().mean()) * 100:.1f} % of cones; every cone within {field['radius_deg']:.2f} deg of "
        f"the centre keeps |z| < 1 (diameter {field['diameter_deg']:.2f} deg"
        + ("" if field["limited"] else ", a lower bound")
        + ")"
    )
    lo, hi = FIELD_CENTER_DEG[1] - FIELD_SIZE_DEG[1] / 2, FIELD_CENTER_DEG[1] + FIELD_SIZE_DEG[1] / 2
    n_bands = round((hi - lo) / SUMMARY_BAND_DEG)
    print(f"|z| per {SUMMARY_BAND_DEG:g} deg band of y (vertical position; all cones at x = 3.5..7.5 deg):")
    for c, n, mx, p95, frac, e0, e1 in band_stats(y, az, torch.linspace(lo, hi, n_bands + 1, dtype=torch.float64), ecc):
        print(
            f"  y {c - SUMMARY_BAND_DEG / 2:5.1f} .. {c + SUMMARY_BAND_DEG / 2:5.1f} deg (eccentricity {e0:4.1f} .. "
            f"{e1:4.1f} deg): {n:5d} cones, max |z| {mx:5.2f}, 95th percentile {p95:4.2f}, |z| > 1: {frac * 100:4.1f} %"
        )
    print(f"computed in {time.perf_counter() - t0:.1f} s")

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib import patheffects
    except ImportError:
        print("matplotlib not installed: no figure written")
        return
    li = int(torch.argmin((WAVELENGTHS_NM - SHOWN_NM).abs()))
    x_lo, x_hi = FIELD_CENTER_DEG[0] - FIELD_SIZE_DEG[0] / 2, FIELD_CENTER_DEG[0] + FIELD_SIZE_DEG[0] / 2
    extent = [x_lo, x_hi, lo, hi]
    shown = [
        int(torch.argmin(((centers - torch.tensor(p, dtype=centers.dtype)) ** 2).sum(1))) for p in PSF_ZONES_NEAR_DEG
    ]
    fig = plt.figure(figsize=(17, 20), layout="constrained")
    top, bottom = fig.subfigures(2, 1, height_ratios=[12.9, 6.3], hspace=0.01)
    strips = top.subplots(1, 6, sharey=True, width_ratios=[1, 1, 1, 1, 1, PROFILE_WIDTH])
    ax_profile = strips[5]
    window_axes, psf_axes = bottom.subplots(2, len(shown))
    cbar = dict(location="bottom", pad=0.01, shrink=0.95, aspect=14)
    title = dict(fontsize=10, loc="left")

    def wrap(text, width=31):
        return textwrap.fill(text, width, break_on_hyphens=False, break_long_words=False)

    outline = [patheffects.withStroke(linewidth=2, foreground="k")]

    # (a) the stimulus: display RGB values (grey), shown as they are
    ax = strips[0]
    im = ax.imshow(rgb[0, 0].numpy(), cmap="gray", vmin=0, vmax=1, extent=extent, interpolation="nearest")
    top.colorbar(im, ax=ax, label="display RGB value\n(R = G = B)", **cbar)
    ax.set_title(
        wrap(
            f"(a) stimulus: grey dead leaves on {DISPLAY}, mean {MEAN_LUMINANCE_CD_M2:g} cd/m², {h}×{w} px of "
            f"{PIXEL_DEG * 60:g} arcmin"
        ),
        **title,
    )
    # (b) the zoned retinal image, with the windows of (g)
    ax = strips[1]
    img = retina[0, li] / IRRADIANCE_UNIT  # shown in units of 1e14 photons/(s·m²·nm)
    im = ax.imshow(img.numpy(), cmap="gray", vmin=0, vmax=float(img.max()), extent=extent, interpolation="nearest")
    top.colorbar(im, ax=ax, label=f"irradiance at {float(WAVELENGTHS_NM[li]):.0f} nm\n({IRRADIANCE_LABEL})", **cbar)
    for k in shown:
        cx, cy = centers[k].tolist()
        ax.add_patch(
            plt.Rectangle(
                (cx - WINDOW_HALF_DEG, cy - WINDOW_HALF_DEG),
                2 * WINDOW_HALF_DEG,
                2 * WINDOW_HALF_DEG,
                fill=False,
                color="orange",
                lw=1.2,
            )
        )
        ax.text(cx + WINDOW_HALF_DEG + 0.1, cy, str(k), color="orange", fontsize=9, va="center", path_effects=outline)
    ax.set_title(
        wrap(
            f"(b) retinal irradiance at {float(WAVELENGTHS_NM[li]):.0f} nm: the {fe.n_zones} zone images mixed pixel "
            "by pixel, Σ$_k$w$_k$(x)I$_k$(x) (linear, 0 to max; orange squares: the windows of (g))"
        ),
        **title,
    )
    # (c) the merging weights: the largest weight at each point, zone centres, supports and ISETBio's region
    ax = strips[2]
    wmax = pixel_weights.max(0).values.reshape(h, w)
    im = ax.imshow(wmax.numpy(), cmap="viridis", vmin=0, vmax=1, extent=extent, interpolation="nearest")
    top.colorbar(im, ax=ax, label="largest merging weight\nmax$_k$ w$_k$(x)", **cbar)
    for k, (cx, cy) in enumerate(centers.tolist()):
        ax.add_patch(
            plt.Circle((cx, cy), ZONE_SPACING_DEG, fill=False, ls="--", lw=0.6, color="w", alpha=0.45, clip_on=True)
        )
        ax.plot(cx, cy, "x", color="w", ms=6, mew=1.5)
        ax.text(cx + 0.1, cy + 0.15, str(k), color="w", fontsize=8.5, path_effects=outline, clip_on=True)
    rw, rh = ZONE_REGION_DEG
    ax.add_patch(
        plt.Rectangle(
            (FIELD_CENTER_DEG[0] - rw / 2, FIELD_CENTER_DEG[1] - rh / 2), rw, rh, fill=False, color="c", lw=1.3
        )
    )
    ax.set_title(
        wrap(
            f"(c) the {fe.n_zones} zones (×, numbered nearest the fovea first), {ZONE_SPACING_DEG:g}° apart over "
            f"ISETBio's {rw:g}°×{rh:g}° region (cyan); dashed: each raised cosine's support (radius "
            f"{ZONE_SPACING_DEG:g}°)"
        ),
        **title,
    )
    # (d) the cone excitations
    ax = strips[3]
    mosaic.plot(ax, values=exc, cmap="gray", disc_diameter="spacing", vmin=0, vmax=float(exc.quantile(0.999)))
    top.colorbar(ax.collections[-1], ax=ax, label=f"excitation\n(R* per {t_ms:g} ms, noise-free)", **cbar)
    ax.set_title(
        wrap(
            f"(d) cone excitations, zoned optics: {fe.sampler.n_cones} cones (L, M, S = {counts[0]}, {counts[1]}, "
            f"{counts[2]}; S cones: the dark specks), colour scale clipped at the 99.9th percentile"
        ),
        **title,
    )
    # (e) z of every cone, one PSF at the centre vs the zones
    ax = strips[4]
    zlim = 5.0
    mosaic.plot(ax, values=z, cmap="RdBu_r", disc_diameter="spacing", vmin=-zlim, vmax=zlim)
    top.colorbar(ax.collections[-1], ax=ax, label="z (Poisson SDs),\nclipped at ±5", extend="both", **cbar)
    ax.plot(*FIELD_CENTER_DEG, "*", color="gold", ms=13, mec="k")
    if field["limited"]:
        r = field["radius_deg"]
        ax.add_patch(plt.Circle(FIELD_CENTER_DEG, r, fill=False, color="gold", lw=1.5, clip_on=True))
    ax.set_title(
        "(e) z = (E$_{zoned}$ − E$_{one\\,PSF}$) / √E$_{zoned}$,\n"
        + wrap(
            f"the one PSF measured at ★ ({FIELD_CENTER_DEG[0]:g}°, {FIELD_CENTER_DEG[1]:g}°); circle: every cone "
            f"within {field['radius_deg']:.2f}° of ★ has |z| < 1"
        ),
        **title,
    )
    for ax in strips:
        ax.set_anchor("N")  # every strip's box at the top of its cell: (a)-(f) share their y axis, aligned
    for ax in strips[:5]:
        ax.set_ylabel("")
        ax.set_xlim(x_lo, x_hi)
        ax.set_ylim(lo, hi)
        ax.set_aspect("equal")
        ax.set_xlabel("x (deg)")
        ax.set_xticks([4, 5, 6, 7])
    strips[0].set_ylabel("y (deg; vertical visual field, fovea at 0)")
    # (f) the profile along the strip
    ax = ax_profile
    edges = torch.arange(lo, hi + 1e-9, PROFILE_BIN_DEG, dtype=torch.float64)
    rows = band_stats(y, az, edges, ecc)
    bc = [r[0] for r in rows]
    ax.axvspan(0.01, 1, color="0.85", label="|z| < 1 (within one\nPoisson SD)")
    ax.semilogx(
        [r[2] for r in rows], bc, "o-", color="tab:red", ms=4, label=f"largest |z| per {PROFILE_BIN_DEG:g}° band"
    )
    ax.semilogx([r[3] for r in rows], bc, "s--", color="tab:blue", ms=3.5, label="95th percentile of |z|")
    ax.axhline(FIELD_CENTER_DEG[1], color="gold", lw=1.5, label="where the one PSF\nwas measured (y = 0)")
    for i, k in enumerate(shown):
        ax.axhline(float(centers[k, 1]), color="orange", lw=0.8, ls=":", label="the zones of (g)" if i == 0 else None)
    ax.set_xlim(0.1, 2 * max(r[2] for r in rows))
    ax.set_ylim(lo, hi)
    ax.set_box_aspect(FIELD_SIZE_DEG[1] / FIELD_SIZE_DEG[0] / PROFILE_WIDTH)  # as tall as the strips
    ax.set_xlabel("|z| (Poisson SDs)")
    ax.yaxis.set_tick_params(labelright=True)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8.5, loc="upper left", framealpha=0.9)
    ax.set_title(
        wrap(
            f"(f) where one PSF fails: |z| per {PROFILE_BIN_DEG:g}° band of y, all cones at x = {x_lo:g}–{x_hi:g}° "
            f"(integration time {t_ms:g} ms; z grows as √time)",
            44,
        ),
        **title,
    )
    # (g) the retinal image around five zones, (h) their PSFs
    n_half = round(PSF_HALF_ARCMIN / PSF_SPACING_ARCMIN)
    crop = slice(PSF_SAMPLES // 2 - n_half, PSF_SAMPLES // 2 + n_half + 1)
    ext = [-n_half * PSF_SPACING_ARCMIN, n_half * PSF_SPACING_ARCMIN] * 2
    r_px = round(WINDOW_HALF_DEG / PIXEL_DEG)
    vmax = float(img.max())
    for i, k in enumerate(shown):
        cx, cy = (round(v, 9) + 0.0 for v in centers[k].tolist())  # + 0.0: no "-0.0"
        # the window of the zoned retinal image centred on the zone centre's pixel
        col = round((cx - FIELD_CENTER_DEG[0]) / PIXEL_DEG + (w - 1) / 2)
        row = round((h - 1) / 2 - (cy - FIELD_CENTER_DEG[1]) / PIXEL_DEG)
        x0 = FIELD_CENTER_DEG[0] + (col - r_px - (w - 1) / 2 - 0.5) * PIXEL_DEG
        y1 = FIELD_CENTER_DEG[1] + ((h - 1) / 2 - (row - r_px) + 0.5) * PIXEL_DEG
        side = (2 * r_px + 1) * PIXEL_DEG
        ax = window_axes[i]
        im_w = ax.imshow(
            img[max(row - r_px, 0) : row + r_px + 1, max(col - r_px, 0) : col + r_px + 1].numpy(),
            cmap="gray",
            vmin=0,
            vmax=vmax,
            extent=[x0, x0 + side, y1 - side, y1],
            interpolation="nearest",
        )
        ax.set_title(f"zone {k} at ({cx:.1f}°, {cy:.1f}°),\neccentricity {math.hypot(cx, cy):.1f}°", fontsize=10)
        ax.set_xlabel("x (deg)")
        # its PSF
        p = fine_psf(fe.zone_optics(k))
        q = (p[crop, crop] / p.max()).numpy()
        ax = psf_axes[i]
        im = ax.imshow(q, cmap="magma", vmin=0, vmax=1, extent=ext, origin="lower")
        ax.contour(q, levels=[0.1, 0.5], colors="w", linewidths=0.6, extent=ext, origin="lower")
        ax.set_title(f"zone {k}: peak {float(p.max()) / PSF_SPACING_ARCMIN**2:.2g}/arcmin²", fontsize=10)
        ax.set_xlabel("x (arcmin)")
        half = PIXEL_DEG * 60 / 2
        ax.add_patch(
            plt.Rectangle((ext[1] - 0.6 - 2 * half, ext[2] + 0.6), 2 * half, 2 * half, fill=False, color="c", lw=1.2)
        )
    window_axes[0].set_ylabel("y (deg)")
    psf_axes[0].set_ylabel("y (arcmin)")
    bottom.colorbar(im_w, ax=list(window_axes), label=f"irradiance at {SHOWN_NM:g} nm\n({IRRADIANCE_LABEL})", pad=0.01)
    bottom.colorbar(im, ax=list(psf_axes), label="PSF / its own peak\n(contours 0.1, 0.5)", pad=0.01)
    bottom.suptitle(
        f"(g) the zoned retinal image of (b), same scale, in {2 * WINDOW_HALF_DEG:g}° windows around five zones at "
        f"x = {PSF_ZONES_NEAR_DEG[0][0]:g}° (orange squares in (b), dotted lines in (f));\n(h) those zones' PSFs at "
        f"{SHOWN_NM:g} nm ({PUPIL_MM:g} mm pupil), each normalised to its peak, finely sampled ("
        f"{PSF_SPACING_ARCMIN:g} arcmin) for display;\nthe model samples them on its {PIXEL_DEG * 60:g}-arcmin pixels "
        "(cyan square: one pixel)",
        fontsize=11,
    )
    fig.suptitle(
        f"A {FIELD_SIZE_DEG[0]:g}°×{FIELD_SIZE_DEG[1]:g}° (width × height) strip at {FIELD_CENTER_DEG}° through "
        f"{fe.n_zones} optics zones (Polans et al. 2015 subject {SUBJECT}, ISETBio's foveal rank 1, right eye), as "
        "ISETBio's demoPeripheralOpticsRetinalImage",
        fontsize=13,
    )
    fig.supxlabel(textwrap.fill(CAPTION, 200), fontsize=8)
    path = OUT / "12_wide_field.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    print(f"wrote {path} ({time.perf_counter() - t0:.1f} s in all)")


if __name__ == "__main__":
    main()
