"""Contrast sensitivity of the ideal observer of the cone excitations: 2, 3 and 4 mm pupils, fovea and 5°.

The chapter (Wandell, Brainard & Cottaris 2022) points to ideal-observer calculations of contrast sensitivity
(Geisler 1984; Banks, Geisler & Bennett 1987; Cottaris et al. 2019, 2020), which ISETBio's ISETBioCSFGenerator runs
one stimulus at a time. Here ``rt.csf`` computes each CSF as one batched, differentiable threshold search.

Task: 2AFC detection of a vertical sine-phase grating filling a 0.5°×0.5° field (``rt.GratingStimulus()``,
ISETBioCSFGenerator's defaults) against the uniform 40 cd/m² background, signal known exactly.
Responses: cone excitations over 0.1 s, Poisson photon noise. Observer: ideal (Gaussian-limit d′), criterion
d′ = 1 (76% correct). (a) CSFs for 2, 3 and 4 mm pupils (Thibos mean optics) at the fovea (solid) and at 5° on
the horizontal meridian (dashed). (b) The 2AFC psychometric function at 8 c/deg (fovea, 3 mm): Monte Carlo percent
correct with exact Poisson counts (400 trials per point) for the ideal observer and for a linear SVM trained on
200 noisy draws per stimulus, against Φ(d′/√2) from the computed d′. Differences from ISETBioCSFGenerator's
``t_spatialCSF``: 48 pixels instead of 128 (0.625 arcmin, Nyquist 48 c/deg), 16 wavelengths (20 nm) instead of 31,
the natural display instead of LCD-Apple. Writes ``outputs/14_csf.png``; runs in
about a minute on a CPU (most of it building the six front ends).

References:
    Wandell, B. A., Brainard, D. H., & Cottaris, N. P. (2022). Visual encoding: Principles and software.
    In Progress in Brain Research, vol. 273, pp. 199-229 (Elsevier). doi:10.1016/bs.pbr.2022.04.006.
    Geisler (1984) doi:10.1364/JOSAA.1.000775; Banks, Geisler & Bennett (1987) Vision Res. 27, 1915-1924;
    Cottaris et al. (2019) doi:10.1167/19.4.8; Cottaris et al. (2020) doi:10.1167/jov.20.7.17.
    ISETBioCSFGenerator: https://github.com/isetbio/ISETBioCSFGenerator
"""

import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

import retinatorch as rt
from retinatorch import psychophysics as ps

OUT = Path(__file__).resolve().parents[1] / "outputs"
CAPTION = (
    "Wandell, Brainard & Cottaris (2022), “Visual encoding: Principles and software”, Prog. Brain Res. 273, 199–229, "
    "doi:10.1016/bs.pbr.2022.04.006;\nBanks, Geisler & Bennett (1987); Cottaris et al. (2019, 2020).  "
    "ISETBioCSFGenerator: https://github.com/isetbio/ISETBioCSFGenerator"
)
FREQUENCIES_CPD = [1.0, 2.0, 4.0, 8.0, 12.0, 16.0, 24.0, 30.0]
PUPILS_MM = (2.0, 3.0, 4.0)
ECCENTRICITIES_DEG = ((0.0, 0.0), (5.0, 0.0))


def front_end(pupil_mm, center_deg):
    return rt.FrontEnd.human(
        image_size=48,
        field_of_view_deg=0.5,
        wavelengths_nm=rt.wavelengths_nm(400, 700, 20),
        mean_luminance_cd_m2=40.0,
        integration_time_s=0.1,
        pupil_diameter_mm=pupil_mm,
        mosaic_center_deg=center_deg,
    )


def main():
    OUT.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.6))
    colors = {2.0: "tab:blue", 3.0: "tab:green", 4.0: "tab:red"}
    fovea_3mm = None
    for center in ECCENTRICITIES_DEG:
        for pupil in PUPILS_MM:
            t = time.perf_counter()
            fe = front_end(pupil, center)
            t_build = time.perf_counter() - t
            c = rt.csf(fe, FREQUENCIES_CPD)
            style = "-" if center == (0.0, 0.0) else "--"
            ax.loglog(
                FREQUENCIES_CPD,
                c.sensitivity.numpy(),
                style,
                marker="o",
                ms=3,
                color=colors[pupil],
                label=f"{pupil:g} mm, {center[0]:g}° ({fe.sampler.n_cones} cones)",
            )
            print(
                f"{pupil:g} mm at {center[0]:g} deg: sensitivity "
                + ", ".join(f"{f:g}: {float(s):.0f}" for f, s in zip(FREQUENCIES_CPD, c.sensitivity))
                + f" (task: {c.task}; noise: {c.noise}; observer: {c.observer}, d' = {c.criterion_dprime}); front end "
                f"built in {t_build:.1f} s, CSF in {time.perf_counter() - t - t_build:.1f} s"
            )
            if pupil == 3.0 and center == (0.0, 0.0):
                fovea_3mm = fe
    ax.set_xlabel("spatial frequency (cycles/deg)")
    ax.set_ylabel("contrast sensitivity (1 / Michelson contrast at d′ = 1)")
    ax.set_title("(a) ideal observer of the cone excitations\n2AFC, 0.1 s, 40 cd/m², Poisson noise", fontsize=10)
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)

    fe = fovea_3mm
    null = ps.grating(fe, 8.0, 0.0)
    thr = float(rt.threshold(fe, lambda c: ps.grating(fe, 8.0, c.expand(1))).value[0])
    contrasts = torch.tensor([0.25, 0.5, 1.0, 1.5, 2.0, 3.0], dtype=torch.float64) * thr
    d = rt.dprime(fe, null, ps.grating(fe, torch.full((6,), 8.0, dtype=torch.float64), contrasts))
    fine = torch.linspace(0, float(contrasts[-1]), 100, dtype=torch.float64)
    d_fine = rt.dprime(fe, null, ps.grating(fe, torch.full((100,), 8.0, dtype=torch.float64), fine))
    bx.plot(fine.numpy() * 100, ps.dprime_to_percent_correct_2afc(d_fine).numpy(), "k-", label="Φ(d′/√2), computed d′")
    for observer, marker in (("ideal", "o"), ("svm", "s")):
        pcs, ses = [], []
        for i, c in enumerate(contrasts):
            r = rt.percent_correct_2afc(
                fe,
                null,
                ps.grating(fe, 8.0, c),
                trials=400,
                train_trials=200,
                observer=observer,
                generator=torch.Generator().manual_seed(i),
            )
            pcs.append(r.percent_correct)
            ses.append(r.standard_error)
        bx.errorbar(
            contrasts.numpy() * 100, pcs, yerr=ses, fmt=marker, ms=4, capsize=2, label=f"Monte Carlo: {r.observer}"
        )
        print(f"8 c/deg, {observer}: " + ", ".join(f"{p:.1f}%" for p in pcs) + f" at d' {d.numpy().round(2)}")
    bx.axhline(76.02, color="grey", lw=0.5)
    bx.set_xlabel("Michelson contrast (%)")
    bx.set_ylabel("percent correct (2AFC)")
    bx.set_title("(b) 8 c/deg, fovea, 3 mm: exact Poisson counts, 400 trials per point", fontsize=10)
    bx.legend(fontsize=7, loc="upper left")
    bx.grid(True, alpha=0.3)
    fig.text(0.5, 0.005, CAPTION, ha="center", fontsize=7)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(OUT / "14_csf.png", dpi=130)
    print(f"wrote {OUT / '14_csf.png'} in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
