"""Fit the rods' pigment and the lens of V′'s observers to CIE 1951 V′(λ), and print the residual table (#27 §7).

The rods' corneal sensitivity, energy units, normalised to a peak of 1 on the grid (as V′):

    S(λ) ∝ λ · 10^(−D_ocul(λ, A) − M μ(λ)) · (1 − 10^(−D a(λ; λmax)))

with ``a`` the Govardovskii et al. (2000) A1 template (:func:`retinatorch.mosaic.govardovskii_a1_absorbance`),
``D_ocul`` the CIE 170-1 ocular media density at age A (:func:`retinatorch.observer.lens_density_cie2006`; age 32 is
the optics' Stockman, Sharpe & Fach 1999 lens), ``μ`` the unit-peak macular pigment spectrum and M its peak density
(0 in the fit: V′ is a peripheral function). The reference is colour-science's CIE 1951 scotopic V′(λ) at 1 nm.

The fit minimises the largest |S − V′| over 420–620 nm (the issue's measure; a Chebyshev fit, SLSQP on the epigraph
form) over the physiological box of :data:`retinatorch.mosaic.rod_sampling.SCOTOPIC_FIT_BOUNDS`:
λmax 493–507 nm, axial density D 0.2–0.5, age A 20–30 years (V′'s observers were under 30; the CIE 170-1 formula
starts at 20). By default D is held at Psychtoolbox's 0.333 (``--axial-density``) and λmax and A are fitted: the
shipped defaults (:class:`retinatorch.mosaic.RodPigmentDefaults`) are this fit (λmax to 0.01 nm), and the script
checks that they are. Fitting D too (``--fit-density``; always printed as the alternative) gives a smaller residual
with D at the box's lower edge, at the cost of a third of the rods' excitations (the table of rod excitations printed
at the end). Least-squares fits over the same range are printed beside them, and fits with D held behind other
lenses (the optics' 32-year lens, outside the box).

The other rows say why no physiological choice reaches 0.03: fits at fixed D, with the macular pigment of V′'s
conditions (Wald's small target at 8°: 0.019; Crawford's 20° field weighted by the rods in it: 0.030, both from
:func:`retinatorch.mosaic.macular_density`), with the Lamb (1995) template, and outside the box (D down to 0, a
lens scale f free in the CIE 170-1 form D_1 f + D_2).

Run (about 20 s), from the repository root:
``PYTHONPATH=. .venv/bin/python tools/fit_rod_scotopic.py [--axial-density 0.333 | --fit-density]``.

References:
    CIE (1951) scotopic luminous efficiency V′(λ); CIE 15:2018, doi:10.25039/TR.015.2018.
    Govardovskii, Fyhrquist, Reuter, Kuzmin & Donner (2000) Vis. Neurosci. 17, 509, doi:10.1017/S0952523800174036.
    Lamb (1995) Vision Res. 35, 3083, doi:10.1016/0042-6989(95)00114-F.
    CIE 170-1:2006 (ocular media density with age); Stockman, Sharpe & Fach (1999) Vision Res. 39, 2901,
    doi:10.1016/S0042-6989(98)00225-9.
"""

from __future__ import annotations

import argparse

import colour
import numpy as np
import torch
from scipy.optimize import least_squares, minimize

from retinatorch.datasets.pigments import macular_unit_density
from retinatorch.mosaic import govardovskii_a1_absorbance, macular_density
from retinatorch.mosaic.rod_sampling import (
    ROD_PIGMENT,
    SCOTOPIC_FIT_BOUNDS,
    SCOTOPIC_FIT_RANGE_NM,
    RodPigmentDefaults,
    rod_quantal_efficiency,
)
from retinatorch.observer import lens_age_factor, ocular_density_components
from retinatorch.optics import lens_transmittance

#: The axial density held by the default fit: Psychtoolbox's ``LivingHumanRod`` value, the one the rods' absolute
#: calibration rests on (#27 §7).
HELD_AXIAL_DENSITY = 0.333

WL = np.arange(400.0, 701.0)
VP = colour.colorimetry.SDS_LEFS_SCOTOPIC["CIE 1951 Scotopic Standard Observer"][WL]
INNER = (WL >= SCOTOPIC_FIT_RANGE_NM[0]) & (WL <= SCOTOPIC_FIT_RANGE_NM[1])
D1, D2 = (x.numpy() for x in ocular_density_components(torch.as_tensor(WL)))
MU = macular_unit_density(torch.as_tensor(WL)).numpy()


def lamb_absorbance(lambda_max_nm: float) -> np.ndarray:
    """Lamb (1995) template (α band only)."""
    x = lambda_max_nm / WL
    return 1 / (np.exp(70 * (0.880 - x)) + np.exp(28.5 * (0.924 - x)) + np.exp(-14.1 * (1.104 - x)) + 0.655)


def sensitivity(lambda_max_nm, density, lens_factor, macular=0.0, template="govardovskii") -> np.ndarray:
    if template == "govardovskii":
        a = govardovskii_a1_absorbance(torch.as_tensor(WL), float(lambda_max_nm)).numpy()
    else:
        a = lamb_absorbance(lambda_max_nm)
    s = WL * 10.0 ** (-(D1 * lens_factor + D2) - macular * MU) * (1 - 10.0 ** (-density * a))
    return s / s.max()


def age_factor(age_years: float) -> float:
    return float(lens_age_factor(float(age_years)))


def fit(bounds, *, use_age=True, macular=0.0, template="govardovskii", chebyshev=True):
    """Best (λmax, D, A or f) in ``bounds`` ((lo, hi) each; equal ends fix a parameter)."""
    free = [i for i, (lo, hi) in enumerate(bounds) if hi > lo]

    def full(z):
        p = np.array([lo for lo, _ in bounds], dtype=float)
        p[free] = z[: len(free)]
        return p

    def residual(z):
        lm, d, lens = full(z)
        return (sensitivity(lm, d, age_factor(lens) if use_age else lens, macular, template) - VP)[INNER]

    x0 = np.array([0.5 * (bounds[i][0] + bounds[i][1]) for i in free])
    box = [bounds[i] for i in free]
    x = least_squares(residual, x0, bounds=tuple(zip(*box))).x
    if chebyshev:
        # epigraph form: minimise t subject to -t <= r_i <= t; started from the least-squares fit
        cons = [
            {"type": "ineq", "fun": lambda z: z[-1] - residual(z[:-1])},
            {"type": "ineq", "fun": lambda z: z[-1] + residual(z[:-1])},
        ]
        z0 = np.r_[x, np.abs(residual(x)).max()]
        res = minimize(
            lambda z: z[-1], z0, method="SLSQP", bounds=box + [(0.0, 1.0)], constraints=cons,
            options={"maxiter": 500, "ftol": 1e-12},
        )  # fmt: skip
        x = res.x[:-1]
    return full(x)


def row(label, lm, d, lens, *, use_age=True, macular=0.0, template="govardovskii"):
    f = age_factor(lens) if use_age else lens
    diff = sensitivity(lm, d, f, macular, template) - VP
    i = int(np.abs(diff[INNER]).argmax())
    lens_txt = f"A={lens:5.1f} y" if use_age else f"f={lens:5.3f}  "
    print(
        f"{label:<46s} {lm:6.2f} {d:5.3f} {lens_txt} {macular:5.3f}  {np.abs(diff[INNER]).max():.4f} "
        f"({WL[INNER][i]:.0f} nm, {diff[INNER][i]:+.4f})  {np.abs(diff).max():.4f}  "
        f"{np.sqrt((diff[INNER] ** 2).mean()):.4f}"
    )
    return float(np.abs(diff[INNER]).max())


def excitation_change(lambda_max_nm: float, density: float) -> None:
    """Print how rod excitations change from 495 nm / D 0.333 (before #27) to (λmax, D), behind the optics' lens at
    10° (the macular pigment there included): the range over 420–700 nm and for D65 and illuminant A."""
    wl = torch.as_tensor(WL)
    ecc = torch.tensor([10.0], dtype=torch.float64)
    before = rod_quantal_efficiency(wl, ecc, defaults=RodPigmentDefaults(lambda_max_nm=495.0, axial_density=0.333))
    after = rod_quantal_efficiency(
        wl, ecc, defaults=RodPigmentDefaults(lambda_max_nm=lambda_max_nm, axial_density=density)
    )
    ratio = (after[0] / before[0]).numpy()[WL >= 420] - 1
    lens = lens_transmittance(wl).numpy()
    parts = []
    for name in ("D65", "A"):
        quanta = colour.SDS_ILLUMINANTS[name].copy().align(colour.SpectralShape(400, 700, 1)).values * WL
        change = (quanta * lens * after[0].numpy()).sum() / (quanta * lens * before[0].numpy()).sum() - 1
        parts.append(f"{name} {100 * change:+.2f}%")
    print(
        f"  rod excitations, {lambda_max_nm:.2f} nm / D {density:.3f} against 495 nm / D 0.333: "
        f"{100 * ratio.min():+.1f}% to {100 * ratio.max():+.1f}% over 420-700 nm; " + ", ".join(parts)
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--axial-density", type=float, default=HELD_AXIAL_DENSITY, help="D held by the fit")
    parser.add_argument("--fit-density", action="store_true", help="fit D too, within the box")
    args = parser.parse_args(argv)
    lm_b, d_b, a_b = SCOTOPIC_FIT_BOUNDS
    held = (args.axial_density, args.axial_density)
    print("rods' corneal sensitivity (energy, peak 1) against colour-science's CIE 1951 V'(lambda), 1 nm")
    print(f"{'':<46s} {'lmax':>6s} {'D':>5s} {'lens':>9s} {'M':>5s}  max|d| 420-620 (where)      400-700  RMS")
    row("before #27 (495 nm, D 0.333, optics' lens)", 495.0, 0.333, 32.0)
    print(f"-- D held at {args.axial_density} (the default mode: lmax and age fitted)")
    held_fit = fit((lm_b, held, a_b))
    row("Chebyshev fit, age in the box", *held_fit)
    row("least-squares fit, age in the box", *fit((lm_b, held, a_b), chebyshev=False))
    row("Chebyshev fit, the optics' 32-year lens", *fit((lm_b, held, (32.0, 32.0))))
    print("-- D fitted too (the alternative: --fit-density)")
    full_fit = fit(SCOTOPIC_FIT_BOUNDS)
    row("Chebyshev fit in the box", *full_fit)
    row("least-squares fit in the box", *fit(SCOTOPIC_FIT_BOUNDS, chebyshev=False))
    row("its pigment behind the optics' 32-year lens", full_fit[0], full_fit[1], 32.0)
    best = full_fit if args.fit_density else held_fit
    shipped = (ROD_PIGMENT.lambda_max_nm, ROD_PIGMENT.axial_density, ROD_PIGMENT.scotopic_observer_age_years)
    row("shipped defaults", *shipped)
    row("shipped pigment, optics' 32-year lens", shipped[0], shipped[1], 32.0)
    print("-- fixed axial density (Chebyshev over lmax, age)")
    for d in (0.2, 0.25, 0.3, 0.333, 0.4, 0.5):
        row(f"D = {d}", *fit((lm_b, (d, d), a_b)))
    print("-- the macular pigment of V'(lambda)'s conditions (Chebyshev in the box)")
    wald = float(macular_density(8.0))
    e = np.linspace(0.0, 10.0, 2001)
    from retinatorch.mosaic.rods import rod_density_per_deg2

    theta = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    rho = np.mean([rod_density_per_deg2(e * np.cos(t), e * np.sin(t)) for t in theta], axis=0) * e
    crawford = float((rho * macular_density(torch.as_tensor(e)).numpy()).sum() / rho.sum())
    row("Wald's target at 8 deg", *fit(SCOTOPIC_FIT_BOUNDS, macular=wald), macular=wald)
    row("Crawford's 20 deg field (rod-weighted)", *fit(SCOTOPIC_FIT_BOUNDS, macular=crawford), macular=crawford)
    print("-- another template (Lamb 1995), Chebyshev in the box")
    row("Lamb 1995", *fit(SCOTOPIC_FIT_BOUNDS, template="lamb"), template="lamb")
    print("-- outside physiology: D >= 0.001, lens scale f >= 0 (f = 0.76 at 20 y, 1 at 32 y)")
    loose = ((480.0, 520.0), (1e-3, 0.5), (0.0, 1.0))
    row("D and f free", *fit(loose, use_age=False), use_age=False)
    for m in (0.05, 0.08):
        row(f"D and f free, macular {m}", *fit(loose, use_age=False, macular=m), use_age=False, macular=m)
    print("-- the cost in rod excitations")
    excitation_change(held_fit[0], held_fit[1])
    excitation_change(full_fit[0], full_fit[1])
    print(f"fitted: lambda_max {best[0]:.3f} nm, D {best[1]:.4f}, age {best[2]:.3f} y (box {SCOTOPIC_FIT_BOUNDS})")
    matches = (
        abs(best[0] - shipped[0]) <= 0.005 and abs(best[1] - shipped[1]) < 1e-9 and abs(best[2] - shipped[2]) < 1e-3
    )
    print("the shipped defaults are this fit" if matches else f"the shipped defaults {shipped} are NOT this fit")


if __name__ == "__main__":
    main()
