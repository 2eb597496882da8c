"""Midget retinal ganglion cells: the ON and OFF mosaics, receptive fields at 0, 5 and 20 deg, and their STFs.

The chapter ends where ISETBio goes next, the retinal ganglion cells (Wandell, Brainard & Cottaris 2022). Here the
midget RGCs are generated from published formulas over retinatorch's cone mosaics: their density from Watson (2014),
one ON and one OFF centre per foveal cone and convergent centres beyond, surrounds from Croner & Kaplan (1995)
(:class:`retinatorch.MidgetRGCMosaic`). The figure shows

* (a) a patch of the ON and OFF mosaics near the fovea over the cones, (b) the generated ON density against Watson's
  formula along the temporal meridian;
* (c-e) the receptive field (centre weights minus surround weights, per cone) of an ON cell at 0, 5 and 20 deg;
* (f) the spatial transfer functions (STFs) of single cells at 2, 5, 10 and 20 deg for gratings along x, with the
  optics (Thibos mean eye, 3 mm pupil, polychromatic: the optical MTF weighted by V(λ)) and the cones' pillbox
  apertures, computed as a linear shift-invariant system (the grating's contrast at each cone is that of the
  retinal image: MTF x aperture MTF), and a difference-of-Gaussians fit to each, whose centre radius Rc is printed
  beside the range of Croner & Kaplan's P cells at that eccentricity (their Fig. 1A).

This is a shortcut of the drifting-grating measurement through the whole front end (a benchmark would do that): it
is exact for a linear, shift-invariant optics and an achromatic grating seen by cones of one spectral sensitivity.

Writes ``outputs/13_mrgc.png``. Runs in about ten seconds on a CPU (cone mosaics are cached on disk after a run).

References:
    Watson, A. B. (2014). A formula for human retinal ganglion cell receptive field density as a function of visual
    field location. J. Vis. 14(7):15. doi:10.1167/14.7.15.
    Croner, L. J. & Kaplan, E. (1995). Receptive fields of P and M ganglion cells across the primate retina.
    Vision Res. 35(1), 7-24. doi:10.1016/0042-6989(94)E0066-T.
    Wandell, B. A., Brainard, D. H., & Cottaris, N. P. (2022). Visual encoding: Principles and software.
    In Progress in Brain Research, vol. 273, pp. 199-229 (Elsevier). doi:10.1016/bs.pbr.2022.04.006.
"""

import functools
import math
import time
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import curve_fit
from scipy.special import j1

import retinatorch as rt
from retinatorch.rgc import ON_CENTER, watson_mrgc_density_at

OUT = Path(__file__).resolve().parents[1] / "outputs"
CAPTION = (
    "Densities: Watson (2014) J. Vis. 14(7):15, doi:10.1167/14.7.15. Surrounds and Rc: Croner & Kaplan (1995) "
    "Vision Res. 35, 7, doi:10.1016/0042-6989(94)E0066-T. Wandell, Brainard & Cottaris (2022) Prog. Brain Res. 273, "
    "199, doi:10.1016/bs.pbr.2022.04.006."
)
#: Croner & Kaplan (1995) Fig. 1A: the range of P cells' centre radii Rc (deg) near each eccentricity, as read from
#: ISETBio's digitisation of the figure (RGCmodels.CronerKaplan.digitizedData)
CK_RC_RANGE = {2.0: (0.020, 0.070), 5.0: (0.024, 0.065), 10.0: (0.034, 0.081), 20.0: (0.064, 0.10)}
#: mosaic sizes (deg) that hold a cell's surround (reach 2 Rs) at each eccentricity
SIZES = {0.0: 0.4, 2.0: 1.3, 5.0: 1.9, 10.0: 2.6, 20.0: 3.6}


@functools.lru_cache(maxsize=1)
def _mtf_table():
    """(frequencies c/deg, MTF) of the Thibos mean eye along x (see :func:`optical_mtf`)."""
    import colour

    wl = rt.wavelengths_nm(400, 700, 10)
    optics = rt.WavefrontOptics.from_thibos(3.0, wavelengths_nm=wl, pixel_size_deg=1 / 240)
    otf = optics.otf()  # (L, K, K), DC at the centre
    k = otf.shape[-1]
    row = otf[:, k // 2, :]
    v = colour.colorimetry.SDS_LEFS_PHOTOPIC["CIE 1924 Photopic Standard Observer"]
    vw = torch.as_tensor([v[float(w)] for w in wl], dtype=torch.float64)
    mtf = (vw[:, None] * row).sum(0).abs() / vw.sum()
    f = (torch.arange(k) - k // 2) / (k * optics.pixel_size_deg)
    return f.numpy(), mtf.numpy()


def optical_mtf(freqs_cpd):
    """The polychromatic MTF of the Thibos mean eye (3 mm) along x, weighted by V(λ), at ``freqs_cpd``."""
    return np.interp(freqs_cpd, *_mtf_table())


def dog(f, kc, rc, ks, rs):
    """Croner & Kaplan's DoG STF: Kc π Rc² exp(-(π Rc f)²) - Ks π Rs² exp(-(π Rs f)²)."""
    return kc * math.pi * rc**2 * np.exp(-((math.pi * rc * f) ** 2)) - ks * math.pi * rs**2 * np.exp(
        -((math.pi * rs * f) ** 2)
    )


def stf(cones, layer, cell, freqs, with_optics):
    """Amplitude of one cell's response to unit-contrast gratings along x (cosine and sine phases)."""
    x = cones.positions_deg[:, 0]
    aperture_deg = (cones.aperture_diameter_um / cones.microns_per_degree()).numpy()
    amp = []
    mtf = optical_mtf(freqs) if with_optics else np.ones_like(freqs)
    for f, m in zip(freqs, mtf):
        a = np.pi * aperture_deg * max(f, 1e-9)
        gain = torch.as_tensor(m * 2 * j1(a) / a if with_optics else np.ones_like(a))
        phase = 2 * math.pi * f * x
        g = torch.stack([torch.cos(phase), torch.sin(phase)]) * gain
        amp.append(float(layer(g)[:, cell].norm()))
    return np.array(amp)


def main():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    OUT.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    built = {}
    for ecc, size in SIZES.items():
        cones = rt.ConeMosaic.generate(size_deg=size, center_deg=(ecc, 0.0))
        mrgc = rt.MidgetRGCMosaic.generate(cones)
        built[ecc] = cones, mrgc, rt.MidgetRGCLayer(mrgc)
        conv = mrgc.center_cone_counts.double().mean()
        print(f"{ecc:4.0f} deg: {cones.n_cones:5d} cones, {mrgc.n_cells:5d} mRGCs, {conv:.2f} cones per centre")
    print(f"mosaics in {time.perf_counter() - t0:.1f} s")

    fig, axes = plt.subplots(2, 3, figsize=(15, 9.5))
    # (a) the ON and OFF mosaics over the cones near the fovea
    ax = axes[0, 0]
    cones, mrgc, _ = built[2.0]
    cpos, rpos = cones.positions_deg.numpy(), mrgc.positions_deg.numpy()
    box = (np.abs(cpos[:, 0] - 2.0) < 0.12) & (np.abs(cpos[:, 1]) < 0.12)
    ax.scatter(cpos[box, 0], cpos[box, 1], s=6, c="0.7", label="cones")
    for pol, marker, colour_name in ((ON_CENTER, "+", "tab:red"), (-ON_CENTER, "x", "tab:blue")):
        sel = (mrgc.polarity.numpy() == pol) & (np.abs(rpos[:, 0] - 2.0) < 0.12) & (np.abs(rpos[:, 1]) < 0.12)
        ax.scatter(
            rpos[sel, 0],
            rpos[sel, 1],
            marker=marker,
            s=40,
            c=colour_name,
            label=f"{'ON' if pol > 0 else 'OFF'} centres",
        )
    ax.set(xlabel="x (deg)", ylabel="y (deg)", title="(a) ON and OFF centres over the cones, 2 deg", aspect="equal")
    ax.legend(loc="upper right", fontsize=8)

    # (b) generated ON density vs Watson along the temporal meridian
    ax = axes[0, 1]
    e = np.linspace(0.05, 22, 200)
    ax.semilogy(e, watson_mrgc_density_at(e, 0 * e, subtype="on"), "k-", label="Watson (2014), ON")
    for ecc, (_, mrgc, _) in built.items():
        half = SIZES[ecc] * 0.3
        p = mrgc.positions_deg.numpy()[mrgc.polarity.numpy() == ON_CENTER]
        n = ((np.abs(p[:, 0] - ecc) < half) & (np.abs(p[:, 1]) < half)).sum()
        ax.semilogy([ecc + (0.05 if ecc == 0 else 0)], [n / (2 * half) ** 2], "o", c="tab:red")
    ax.plot([], [], "o", c="tab:red", label="generated ON mosaics")
    ax.set(xlabel="eccentricity, temporal field (deg)", ylabel="density (RFs/deg²)", title="(b) ON mRGC density")
    ax.legend()

    # (c-e) receptive fields (per cone: centre minus surround weight) of an ON cell at 0, 5, 20 deg
    for ax, ecc, letter in zip(axes[0, 2:].tolist() + axes[1, :2].tolist(), (0.0, 5.0, 20.0), "cde"):
        cones, mrgc, _ = built[ecc]
        on = torch.nonzero(mrgc.polarity == ON_CENTER).flatten()
        cell = int(on[(mrgc.positions_deg[on] - torch.tensor([ecc, 0.0])).norm(dim=1).argmin()])
        c_row = torch.zeros(cones.n_cones, dtype=torch.float64)
        cw = mrgc.center_weights
        lo, hi = int(cw.crow_indices()[cell]), int(cw.crow_indices()[cell + 1])
        c_row[cw.col_indices()[lo:hi]] = cw.values()[lo:hi]
        pool = mrgc.surround_pool_weights.to_dense()[cell]
        s_row = pool @ mrgc.surround_node_weights.to_dense()
        rf = c_row - s_row
        extent = 2.2 * float(mrgc.surround_radius_deg[cell])
        img = cones.to_image(
            rf, (200, 200), pixel_size_deg=2 * extent / 200, center_deg=tuple(mrgc.positions_deg[cell].tolist())
        )
        v = float(rf.abs().max())
        # a symmetric-log colour scale: the centre's cones are 10-1000 times the surround's per-cone weights
        norm = matplotlib.colors.SymLogNorm(linthresh=float(s_row.abs().max()), vmin=-v, vmax=v)
        im = ax.imshow(img[0, 0].numpy(), cmap="RdBu_r", norm=norm, extent=(-extent, extent, -extent, extent))
        n_c = hi - lo
        ax.set(
            xlabel="x from the RF centre (deg)",
            ylabel="y (deg)",
            title=f"({letter}) ON RF at {ecc:g} deg: {n_c} centre cone(s)",
        )
        fig.colorbar(im, ax=ax, label="weight per cone (centre − surround), symlog")

    # (f) STFs at 2, 5, 10, 20 deg with the optics, DoG fits, Rc against Croner & Kaplan
    ax = axes[1, 2]
    freqs = np.geomspace(0.1, 60, 40)
    print(
        "\n| eccentricity (deg) | cones in centre | Rc, no optics (deg) | Rc with optics (deg) | C&K Fig. 1A Rc range |"
    )
    print("|---|---|---|---|---|")
    for ecc, colour_name in zip((2.0, 5.0, 10.0, 20.0), ("tab:purple", "tab:blue", "tab:green", "tab:orange")):
        cones, mrgc, layer = built[ecc]
        on = torch.nonzero(mrgc.polarity == ON_CENTER).flatten()
        cell = int(on[(mrgc.positions_deg[on] - torch.tensor([ecc, 0.0])).norm(dim=1).argmin()])
        rcs = []
        for with_optics in (False, True):
            amp = stf(cones, layer, cell, freqs, with_optics)
            p0 = (amp.max() / (math.pi * 0.03**2), 0.03, 0.1, float(mrgc.surround_radius_deg[cell]))
            try:
                fit, _ = curve_fit(
                    dog, freqs, amp, p0=p0, bounds=([0, 1e-3, 0, 1e-2], [np.inf, 1, np.inf, 5]), maxfev=20000
                )
                rcs.append(fit[1])
            except RuntimeError:
                rcs.append(float("nan"))
            if with_optics:
                ax.loglog(freqs, amp, "-", c=colour_name, label=f"{ecc:g} deg, optics + apertures")
                ax.loglog(freqs, np.clip(dog(freqs, *fit), 1e-4, None), ":", c=colour_name)
            else:
                ax.loglog(freqs, amp, "--", c=colour_name, alpha=0.5)  # no optics, point cones
        lo, hi = CK_RC_RANGE[ecc]
        print(f"| {ecc:g} | {int(mrgc.center_cone_counts[cell])} | {rcs[0]:.4f} | {rcs[1]:.4f} | {lo:.3f}..{hi:.3f} |")
    ax.set(
        xlabel="spatial frequency (c/deg)",
        ylabel="response amplitude (per unit contrast)",
        title="(f) ON-cell STFs (dashed: no optics, dotted: DoG fits)",
        ylim=(1e-3, 2),
    )
    ax.legend(fontsize=8)
    fig.suptitle("Midget RGCs over retinatorch's cone mosaics (retinatorch.MidgetRGCMosaic, MidgetRGCLayer)")
    fig.text(0.5, 0.005, CAPTION, ha="center", fontsize=8)
    fig.tight_layout(rect=(0, 0.02, 1, 0.97))
    fig.savefig(OUT / "13_mrgc.png", dpi=110)
    print(f"\nwrote {OUT / '13_mrgc.png'} ({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
