"""A foveal contrast sensitivity function from the cone excitations, the photocurrents and the mRGCs, timed (#29).

Workload: ISETBioCSFGenerator's ``t_spatialCSF`` defaults where retinatorch has them: a 0.5°×0.5° foveal field of
128×128 pixels, natural display, 40 cd/m² mean luminance, standard human 3 mm pupil (Thibos mean), 31
wavelengths (400:10:700), eccentricity-varying cones, 0.1 s cone integration time; a vertical sine-phase grating
filling the field (``GratingStimulus()``: disk envelope of radius 1°), 8 frequencies. Task: 2AFC detection of the
grating against the uniform background, signal known exactly; observer: ideal, from the Gaussian-limit d′;
criterion d′ = 1 (76% correct) and ISETBioCSFGenerator's 81.606% correct (d′ = 1.2734).

* cone excitations, Poisson photon noise: ``rt.csf(fe, f)``;
* photocurrents (linearised at the background, 0.1 s flash, 0.4 s window at 1 ms), Gaussian photon noise at the
  background plus the transduction noise (Angueyra & Rieke 2013): ``rt.csf(PhotocurrentResponses(fe, grey), f)``;
  also without the transduction noise (equal to the excitations' up to the background-variance approximation);
* the midget RGCs (issue #28, ``FrontEnd.human(..., rgc="midget")``: ON and OFF, linear centre minus surround), on
  a smaller field (0.25°, 64 pixels; alone with ``--mrgc-small``) with the cones' row there for comparison,
  the cones' Poisson noise carried through the layer (``MidgetRGCResponses``, ``LinearPoissonNoise``): without
  added noise (``rt.csf(fe_rgc, f)``: the fovea's map is injective, so this equals the excitations' CSF, the
  data-processing equality), and with additive Gaussian noise of the median background cone's photon-noise
  standard deviation (σ = √μ̃ R*) on every cell.

Each CSF is one batched threshold search (all 8 frequencies per front-end call). Timed once each (a short run);
construction separately. Run: ``.venv/bin/python benchmarks/csf.py``. ISETBioCSFGenerator computes one frequency
at a time with 1280 Monte Carlo trials per QUEST+ threshold (not run here).
"""

import time

import torch

import retinatorch as rt
from retinatorch import psychophysics as ps

FREQUENCIES_CPD = [2.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0]


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def main():
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    fe, t_fe = timed(
        lambda: rt.FrontEnd.human(
            image_size=128, field_of_view_deg=0.5, mean_luminance_cd_m2=40.0, integration_time_s=0.1
        )
    )
    print(f"front end: {fe.sampler.n_cones} cones, built in {t_fe:.2f} s")
    grey = ps.grating(fe, 0.0, 0.0)
    rows = {}
    (c_exc, t_exc) = timed(lambda: rt.csf(fe, FREQUENCIES_CPD))
    rows["cone excitations, Poisson"] = (c_exc, t_exc)
    c81, t81 = timed(lambda: rt.csf(fe, FREQUENCIES_CPD, criterion_percent_correct=81.606))
    rows["cone excitations, Poisson, 81.606% (d'=1.2734)"] = (c81, t81)
    pc, t_pc_build = timed(lambda: rt.PhotocurrentResponses(fe, grey))
    print(f"photocurrent model (impulse responses, noise spectra): built in {t_pc_build:.2f} s")
    c_pc, t_pc = timed(lambda: rt.csf(pc, FREQUENCIES_CPD))
    rows["photocurrents, photon + transduction noise"] = (c_pc, t_pc)
    pc0 = rt.PhotocurrentResponses(fe, grey, additive_noise=False)
    c_pc0, t_pc0 = timed(lambda: rt.csf(pc0, FREQUENCIES_CPD))
    rows["photocurrents, photon noise only"] = (c_pc0, t_pc0)

    print()
    print("Task: 2AFC grating detection, signal known exactly; observer: ideal (Gaussian-limit d'); sensitivity =")
    print("1 / Michelson contrast at threshold. Criterion d' = 1 unless stated.")
    print()
    print("| responses, noise | " + " | ".join(f"{f:g}" for f in FREQUENCIES_CPD) + " | s |")
    print("|---|" + "---|" * len(FREQUENCIES_CPD) + "---|")
    for name, (c, t) in rows.items():
        print(f"| {name} | " + " | ".join(f"{float(s):.1f}" for s in c.sensitivity) + f" | {t:.2f} |")
    ratio = c_pc.sensitivity / c_exc.sensitivity
    print()
    print(
        "photocurrents / excitations (with transduction noise): "
        + ", ".join(f"{float(r):.3f}" for r in ratio)
        + f" (spread {float(ratio.max() / ratio.min()):.3f}x across frequency)"
    )

    # the observers at the excitations' threshold at 8 c/deg (2AFC Monte Carlo, Poisson counts, 1000 test trials)
    i = FREQUENCIES_CPD.index(8.0)
    a, b = grey, ps.grating(fe, 8.0, c_exc.threshold_contrast[i])
    print()
    print("At 8 c/deg, the ideal observer's threshold contrast (d' = 1, 76.0% expected), 2AFC Monte Carlo with exact")
    print("Poisson counts, 1000 test trials, learned observers trained on 500 draws per stimulus:")
    for obs in ps.OBSERVERS:
        (r, t) = timed(
            lambda: ps.percent_correct_2afc(
                fe, a, b, trials=1000, train_trials=500, observer=obs, generator=torch.Generator().manual_seed(0)
            )
        )
        print(f"| {r.observer} | {r.percent_correct:.1f}% ± {r.standard_error:.1f} | {t:.2f} s |")
    print()
    main_mrgc_small()


def main_mrgc_small():
    """The cone and mRGC rows on a 0.25° foveal field of 64 pixels (alone: ``--mrgc-small``): at the full 0.5° field
    (5038 cells over 2598 cones, one 2598² Cholesky and its backward per frequency and Newton step with noise) the
    mRGC rows did not finish within 7 minutes on a 2-core CPU."""
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    print("mRGC rows, on a 0.25 deg foveal field of 64 pixels (otherwise as above)")
    kw = dict(image_size=64, field_of_view_deg=0.25, mean_luminance_cd_m2=40.0, integration_time_s=0.1)
    fe, t_fe = timed(lambda: rt.FrontEnd.human(**kw, rgc="midget"))
    plain = rt.FrontEnd(fe.display, fe.optics, fe.sampler, qe_error_budget_sd=fe.qe_error_budget_sd)  # same cones
    print(f"front end: {fe.rgc.n_cells} midget RGCs over {fe.sampler.n_cones} cones, built in {t_fe:.2f} s")
    grey = ps.grating(fe, 0.0, 0.0)
    sigma = float(fe.mean_excitations(grey)[0].median().sqrt())
    rows = {}
    rows["cone excitations, Poisson"] = timed(lambda: rt.csf(plain, FREQUENCIES_CPD))
    rows["mRGCs, cone Poisson through the layer"] = timed(lambda: rt.csf(fe, FREQUENCIES_CPD))
    noisy = rt.MidgetRGCResponses(fe, noise_sd=sigma)
    rows[f"mRGCs, cone Poisson through the layer + Gaussian sigma {sigma:.1f} R*"] = timed(
        lambda: rt.csf(noisy, FREQUENCIES_CPD)
    )
    print()
    print("| responses, noise | " + " | ".join(f"{f:g}" for f in FREQUENCIES_CPD) + " | s |")
    print("|---|" + "---|" * len(FREQUENCIES_CPD) + "---|")
    for name, (c, t) in rows.items():
        print(f"| {name} | " + " | ".join(f"{float(s):.1f}" for s in c.sensitivity) + f" | {t:.2f} |")
    base = rows["cone excitations, Poisson"][0].sensitivity
    for name, (c, _) in list(rows.items())[1:]:
        print(f"{name} / excitations: " + ", ".join(f"{float(r):.6f}" for r in c.sensitivity / base))


if __name__ == "__main__":
    import sys

    main_mrgc_small() if "--mrgc-small" in sys.argv[1:] else main()
