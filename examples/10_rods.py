"""Rods among the cones, their spectral sensitivity against V′(λ), and their single-photon response.

The chapter (Wandell, Brainard & Cottaris 2022, section 4.1) notes that ISETBio neither places rods nor computes
their excitations. Here: (a) a 0.4°×0.4° patch at 10° on the horizontal meridian, cones (L red, M green, S blue)
drawn as the rod-intrusion-adjusted discs the rods keep out of, with the rods (grey) generated in their gaps at the
Curcio et al. (1990) density, and a 0.08° zoomed inset, all apertures to scale; (b) the rods' corneal sensitivity
(30-year lens × Govardovskii rhodopsin, λmax 494.86 nm fitted to V′(λ) (#27 §7), density 0.333) against the CIE
1951 V′(λ), and the Stockman-Sharpe L and M cone fundamentals' sum against V(λ) for comparison, each normalised to its
peak; (c) the rod photocurrent (``PhotocurrentODE("rod")``) to one isomerisation against the foveal cone's, with
Baylor, Nunn & Schnapf (1984)'s macaque rod values marked. Writes ``outputs/10_rods.png``. Runs in a few seconds on
a CPU.

References:
    Wandell, B. A., Brainard, D. H., & Cottaris, N. P. (2022). Visual encoding: Principles and software.
    In Progress in Brain Research, vol. 273, pp. 199-229 (Elsevier). doi:10.1016/bs.pbr.2022.04.006.
    Curcio et al. (1990) doi:10.1002/cne.902920402; Baylor, Nunn & Schnapf (1984) doi:10.1113/jphysiol.1984.sp015518.
    ISETBio: https://github.com/isetbio/isetbio
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

import retinatorch as rt
from retinatorch.datasets import cie
from retinatorch.datasets.rods import scotopic_luminosity
from retinatorch.photocurrent import ROD_SINGLE_PHOTON

OUT = Path(__file__).resolve().parents[1] / "outputs"
CAPTION = (
    "Beyond Wandell, Brainard & Cottaris (2022), “Visual encoding: Principles and software”, Prog. Brain Res. 273, "
    "199–229, doi:10.1016/bs.pbr.2022.04.006, section 4.1 (rods).  ISETBio: https://github.com/isetbio/isetbio"
)


def draw(ax, cones, rods):
    """Cones as their rod-intrusion-adjusted discs (what the rods keep out of), rods as their apertures."""
    from matplotlib.collections import EllipseCollection

    from retinatorch.mosaic.rods import cone_disc_diameter_um

    d = cone_disc_diameter_um(cones) / cones.microns_per_degree().numpy()
    colors = [("tab:red", "tab:green", "tab:blue")[int(k)] for k in cones.cone_types]
    ax.add_collection(
        EllipseCollection(
            d,
            d,
            0 * d,
            units="xy",
            offsets=cones.positions_deg.numpy(),
            offset_transform=ax.transData,
            facecolors=colors,
            edgecolors="none",
        )
    )
    rods.plot(ax)


def single_photon(params, dt=1e-3, duration=1.0):
    ode = rt.PhotocurrentODE(params, backend="eager")
    x = torch.zeros(1, int(duration / dt), 1, dtype=torch.float64)
    x[0, 1, 0] = 1 / dt  # one isomerisation within the step after t = 0 (rate[:, 0] sets the initial state)
    i = ode(x, dt_s=dt, initial="dark")[0, :, 0]
    return torch.arange(i.numel()) * dt, (i - i[0]).numpy()


def main():
    OUT.mkdir(exist_ok=True)
    cones = rt.ConeMosaic.generate(size_deg=0.4, center_deg=(10.0, 0.0))
    rods = rt.RodMosaic.generate(cones)
    fig, axes = plt.subplots(1, 3, figsize=(16, 5.2))
    ax = axes[0]
    draw(ax, cones, rods)
    ax.set_title(f"(a) {cones.n_cones} cones and {rods.n_rods} rods, 0.4° at (10°, 0)")
    inset = ax.inset_axes([0.62, 0.62, 0.36, 0.36])
    draw(inset, cones, rods)
    inset.set_xlim(9.96, 10.04)
    inset.set_ylim(-0.04, 0.04)
    inset.set_xticks([])
    inset.set_yticks([])
    inset.set_xlabel("")
    inset.set_ylabel("")
    ax.indicate_inset_zoom(inset, edgecolor="k")

    wl = torch.arange(400.0, 701.0, dtype=torch.float64)
    ax = axes[1]
    ax.semilogy(wl, rt.mosaic.rod_corneal_sensitivity(wl), "k-", label="rods: lens × rhodopsin (energy)")
    ax.semilogy(wl, scotopic_luminosity(wl), "k--", label="CIE 1951 V′(λ)")
    lm = cie.stockman_sharpe_2deg_fundamentals(wl)
    vlm = 1.98 * lm[:, 0] + lm[:, 1]  # Sharpe et al. (2005) V*(λ) proportions of the L and M fundamentals
    ax.semilogy(wl, vlm / vlm.max(), "-", color="tab:orange", label="cones: 1.98 L + M")
    ax.semilogy(wl, cie.photopic_luminosity(wl), "--", color="tab:orange", label="CIE 1924 V(λ)")
    ax.set_ylim(1e-3, 1.5)
    ax.set_xlabel("wavelength (nm)")
    ax.set_ylabel("relative sensitivity (energy units, peak 1)")
    ax.set_title("(b) rod sensitivity vs V′(λ), cones vs V(λ)")
    ax.legend(fontsize=8)

    ax = axes[2]
    t, rod = single_photon("rod")
    tc, cone = single_photon("foveal", dt=1e-4, duration=0.3)
    ax.plot(t, rod, "k-", label="rod (PhotocurrentODE('rod'))")
    ax.plot(tc, cone, "-", color="tab:red", label="foveal cone")
    ax.plot(
        [ROD_SINGLE_PHOTON["baylor1984_time_to_peak_s"]],
        [ROD_SINGLE_PHOTON["baylor1984_peak_pa"]],
        "ks",
        mfc="none",
        label="macaque rod, Baylor et al. 1984",
    )
    ax.set_xlabel("time after the isomerisation (s)")
    ax.set_ylabel("photocurrent change (pA, outward positive)")
    ax.set_title("(c) response to one isomerisation, from darkness")
    ax.legend(fontsize=8)
    fig.text(0.5, 0.005, CAPTION, ha="center", fontsize=7)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(OUT / "10_rods.png", dpi=130)
    peak = rod.max()
    print(f"{cones.n_cones} cones, {rods.n_rods} rods; rod single photon {peak:.2f} pA at {t[rod.argmax()]:.2f} s")


if __name__ == "__main__":
    main()
