"""ISETBio's own workload (issue #18): accuracy and speed of the fast path next to ISETBio's measured time.

Workload: one 256x256 RGB image over 1 deg (0.234 arcmin pixels), display "LCD-Apple", 31 wavelengths 400:10:700,
the standard human eye ("wvf human": Thibos mean, 3 mm pupil), to cone excitations through
``FrontEnd.human(display="LCD-Apple", image_size=256, field_of_view_deg=1.0, pupil_diameter_mm=3.0, ...)``.
ISETBio's ``sceneFromFile`` plus ``oiCompute`` took 1.97 s a frame under Octave on this host in a quiet run
(1.83-2.63 s in others; issue #18): the anchor of the speed-up column.

Accuracy (default mode): each image of ``benchmarks/images`` at 256² against a fine reference (float64, 1 nm,
PSF radius 96 λ/p, spectral path with its PSFs built in wavelength chunks; its convergence is checked), with
:func:`retinatorch.excitation_errors` (per image, relative to the image's own mean excitation per cone type, and
in Poisson SDs at that mean), for PSF radius factors at 10 nm (and 5 nm), float32 and float64, the quantal
efficiencies at an exact rank, and the same with ``FrontEnd.human``'s default quantal-efficiency setting. The
"ISETBio-like support" is a PSF of 99 px (23 arcmin across at these pixels, as ISETBio's): the accuracy ISETBio's
own computation has from its PSF support, the anchor of "matched accuracy".

Timing (``--timing``, run it on a quiet machine): time per image of the fast path, ``fe(rgb)`` under
``torch.no_grad``, B=1 and B=8, best of 3 (``_timing.best_time``), for the same configurations.

Each mode rewrites its own section of ``benchmarks/results/isetbio_workload.md``. Run:
``.venv/bin/python benchmarks/isetbio_workload.py`` (accuracy, about 20 min on one core) and
``.venv/bin/python benchmarks/isetbio_workload.py --timing [--threads N]``.
"""

import argparse
import copy
import functools
import re
import time
from pathlib import Path

import torch

import retinatorch as rt
from _timing import best_time
from tolerance import (
    IMAGE_NAMES,
    RESULTS,
    human_kwargs,
    load_images,
    optics_for,
    qe_budget_of,
    qe_rank_of,
    reference_excitations,
)

DISPLAY = "LCD-Apple"
SIZE, FOV_DEG, PUPIL_MM = 256, 1.0, 3.0
#: ISETBio's measured time a frame (s), sceneFromFile + oiCompute under Octave on this host (issue #18)
ISETBIO_S, ISETBIO_RANGE_S = 1.97, (1.83, 2.63)
#: ISETBio's PSF support at these pixels: 23 arcmin across (issue #18)
ISETBIO_PSF_ARCMIN = 23.0
RADII = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0)
STEPS_NM = (10.0, 5.0)
REF_STEP_NM, REF_RADIUS = 1.0, 96.0
MAX_FINE = 4096  # the fine references need more PSF samples per side than WavefrontOptics' default 2048


def isetbio_like_size_px() -> int:
    """The odd PSF support (px) nearest to ISETBio's 23 arcmin at these pixels."""
    k = ISETBIO_PSF_ARCMIN / (60 * FOV_DEG / SIZE)
    return 2 * round((k - 1) / 2) + 1


def base_front_end(step_nm: float, *, exact_qe: bool = True):
    kw = dict(
        display=DISPLAY,
        image_size=SIZE,
        field_of_view_deg=FOV_DEG,
        pupil_diameter_mm=PUPIL_MM,
        wavelengths_nm=rt.wavelengths_nm(400, 700, step_nm),
    )
    return rt.FrontEnd.human(**(human_kwargs(**kw) if exact_qe else kw))


def configs():
    """(label, step nm, radius factor or None, fixed PSF size or None): the configurations measured."""
    out = [(f"{s:g} nm, {r:g} λ/p", s, r, None) for s in STEPS_NM for r in RADII]
    k = isetbio_like_size_px()
    out.append((f"10 nm, ISETBio-like support ({k} px)", 10.0, None, k))
    return out


def build(base, radius, psf_size_px):
    optics = optics_for(
        base,
        base.optics.wavelengths_nm,
        base.optics.psf_radius_factor if radius is None else radius,
        psf_size_px=psf_size_px,
    )
    return rt.FrontEnd(base.display, optics, base.sampler, **qe_budget_of(base))


def radius_for_size(base, size_px: int):
    """The smallest radius factor (0.05 λ/p steps) whose planned support reaches ``size_px``, and that support."""
    wl = base.optics.wavelengths_nm
    for i in range(0, 400):
        r = 0.05 * i
        k = optics_for(base, wl, r).psf_size_px
        if k >= size_px:
            return r, k
    return None, None


def _within(err, relative, z) -> bool:
    """Whether every image's errors are within ``relative`` and ``z``."""
    return float(err.relative.max()) <= relative and float(err.z.max()) <= z


def write_section(name: str, text: str) -> None:
    """Replace the ``name`` section (between its markers) of results/isetbio_workload.md, keeping the rest."""
    path = RESULTS / "isetbio_workload.md"
    old = path.read_text() if path.exists() else "# ISETBio's workload (issue #18)\n\n"
    start, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    block = f"{start}\n{text}\n{end}"
    pattern = re.compile(re.escape(start) + ".*?" + re.escape(end), re.S)
    new = pattern.sub(lambda _: block, old) if pattern.search(old) else old.rstrip("\n") + "\n\n" + block + "\n"
    path.write_text(new)


def accuracy(args):
    t0 = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t0:7.1f} s] {msg}", flush=True)

    rgb = load_images(SIZE)
    bases = {s: base_front_end(s) for s in STEPS_NM}
    fe10 = bases[10.0]
    types = fe10.sampler.cone_types
    n_types = [int((types == c).sum()) for c in range(3)]
    log(f"{fe10.sampler.n_cones} cones (L/M/S {n_types}), qe rank {qe_rank_of(fe10)}")
    k_like = isetbio_like_size_px()
    r_like, k_r = radius_for_size(fe10, k_like)
    log(f"ISETBio-like support {k_like} px; the smallest radius factor planning >= {k_like} px: {r_like} ({k_r} px)")

    # spectral-path excitations by (step, radius), each computed once (and kept in --reference-cache if given)
    cache = Path(args.reference_cache) if args.reference_cache else None
    tag = (DISPLAY, SIZE, FOV_DEG, PUPIL_MM, fe10.sampler.n_cones, float(fe10.sampler.positions_deg.sum()))
    computed = {}
    if cache is not None and cache.exists():
        saved = torch.load(cache, weights_only=False)
        computed = saved["computed"] if saved.get("tag") == tag else {}

    def ref_at(step_nm, radius_factor):
        """The spectral-path excitations and K at a wavelength step and radius."""
        key = (float(step_nm), float(radius_factor))
        if key not in computed:
            log(f"spectral path {step_nm:g} nm, {radius_factor:g} λ/p ...")
            computed[key] = reference_excitations(
                fe10,
                rgb,
                display=DISPLAY,
                step_nm=step_nm,
                radius_factor=radius_factor,
                batch=2,
                max_fine_samples=MAX_FINE,
            )
            if cache is not None:
                torch.save({"tag": tag, "computed": computed}, cache)
        return computed[key]

    ref, k_ref = ref_at(REF_STEP_NM, REF_RADIUS)
    log(f"reference done (K {k_ref})")
    mean_by_type = [float(ref[:, types == c].mean()) for c in range(3) if n_types[c]]

    # the PSF support's share of the error: each step against its own grid at the reference's radius
    support_ref = {step: ref_at(step, REF_RADIUS)[0] for step in STEPS_NM}
    log("support references done")

    rows = []  # (label, dtype, K, padded, error vs the reference, error vs the step's own support reference)
    for label, step, radius, fixed in configs():
        base = bases[step]
        try:
            fr = build(base, radius, fixed)
            with torch.no_grad():
                e64 = fr.mean_excitations(rgb)
                e32 = copy.deepcopy(fr).to(torch.float32).mean_excitations(rgb.float())
            k, padded = fr.optics.psf_size_px, fr.optics.fft_shape((SIZE, SIZE))
            del fr
        except rt.MemoryLimitError:  # the same optics band by band on the spectral path, float64 only
            log(f"{label}: the whole-grid optics do not fit in memory here: chunked spectral path, float64 only")
            r = base.optics.psf_radius_factor if radius is None else radius
            e64, k = reference_excitations(fe10, rgb, display=DISPLAY, step_nm=step, radius_factor=r, batch=2)
            e32 = None
            wl = base.optics.wavelengths_nm
            padded = optics_for(base, wl[[0, -1]], r, psf_size_px=k).fft_shape((SIZE, SIZE))
        for name, e in (("float64", e64), ("float32", e32)):
            if e is not None:
                err = rt.excitation_errors(e, ref, types)
                rows.append((label, name, k, padded, err, rt.excitation_errors(e, support_ref[step], types)))
        worst = next(r for r in rows if r[0] == label)[4]
        log(f"{label}: K {k}, worst {100 * float(worst.relative.max()):.3f}% / z {float(worst.z.max()):.3f}")

    # FrontEnd.human's default quantal-efficiency setting (whatever the library's default is now)
    default_rows = []
    fe_default = base_front_end(10.0, exact_qe=False)
    for radius in (4.0, 8.0, 32.0):
        fr = build(fe_default, radius, None)
        with torch.no_grad():
            for name, e in (
                ("float64", fr.mean_excitations(rgb)),
                ("float32", copy.deepcopy(fr).to(torch.float32).mean_excitations(rgb.float())),
            ):
                err = rt.excitation_errors(e, ref, types)
                default_rows.append((f"10 nm, {radius:g} λ/p", name, qe_rank_of(fr), err))
        del fr
    log("default-qe rows done")

    conv = []
    if not args.skip_convergence:
        # radius: 128 vs 96 λ/p at 5 nm; wavelength step: 0.5 vs 1 nm at 32 λ/p (the two truncations are of
        # different kinds, checked each where the other is cheap)
        for label, a, b in (
            (
                "radius 128 vs 96 λ/p (5 nm)",
                dict(step_nm=5.0, radius_factor=128.0),
                dict(step_nm=5.0, radius_factor=96.0),
            ),
            ("0.5 vs 1 nm (32 λ/p)", dict(step_nm=0.5, radius_factor=32.0), dict(step_nm=1.0, radius_factor=32.0)),
        ):
            log(f"convergence: {label} ...")
            ea, ka = ref_at(**a)
            eb, kb = ref_at(**b)
            err = rt.excitation_errors(eb, ea, types)
            conv.append((label, ka, kb, err))
            log(f"convergence: {label}: {float(err.relative.max()):.2e} (z {float(err.z.max()):.2e})")

    like = [r for r in rows if "ISETBio-like" in r[0]]
    like_z = max(float(r[4].z.max()) for r in like)
    like_sup_rel = max(float(r[5].relative.max()) for r in like)
    like_sup_z = max(float(r[5].z.max()) for r in like)

    def _matches(err, sup) -> bool:
        """Within the ISETBio-like support's worst errors: z against the reference, and relative and z in the
        support alone (the relative error against the reference is stated, not compared: the S cones' spectral
        sampling error, which ISETBio's 10 nm grid shares, dominates it and moves it up or down with the support)."""
        return float(err.z.max()) <= like_z and _within(sup, like_sup_rel, like_sup_z)

    smallest = min(float(r[4].relative.max()) for r in rows)
    lines = [
        f"torch {torch.__version__}, threads {torch.get_num_threads()}; {len(IMAGE_NAMES)} images "
        f"({', '.join(IMAGE_NAMES)}) at {SIZE}x{SIZE} over {FOV_DEG:g} deg ({60 * FOV_DEG / SIZE:.3f} arcmin pixels), "
        f"display {DISPLAY}, standard human {PUPIL_MM:g} mm, {fe10.sampler.n_cones} cones (L/M/S {n_types}), 5 ms "
        "integration; mean reference excitation per type over the images "
        f"{', '.join(f'{m:.0f}' for m in mean_by_type)} R*.",
        "",
        "Error: `rt.excitation_errors` per image against the reference (float64, "
        f"{REF_STEP_NM:g} nm, {REF_RADIUS:g} λ/p, K = {k_ref} px): relative = max over cones |Δ| / the image's mean "
        "reference excitation of the cone's type; z = the same |Δ| in Poisson SDs at that mean. Quantal "
        "efficiencies at an exact rank (tolerance 1e-6) unless stated.",
        "",
        "### Reference convergence",
        "",
        "| check | K px (a / b) | max relative | max z | smallest error reported below |",
        "|---|---|---|---|---|",
        f"| (reference) | {k_ref} | | | {smallest:.2e} |",
        *[
            f"| {label} | {ka} / {kb} | {float(e.relative.max()):.2e} | {float(e.z.max()):.2e} | |"
            for label, ka, kb, e in conv
        ],
        "",
        "### Errors per configuration (worst image)",
        "",
        "Support only: the error against the same wavelength grid at the reference's radius (10 nm or 5 nm, "
        f"{REF_RADIUS:g} λ/p): the PSF support's share, without the wavelength sampling's. "
        "A configuration matches when, in both dtypes, its worst z against the reference and its worst support-only "
        "relative error and z are within the ISETBio-like support's. The relative error against the reference is "
        "stated but not compared: it is the S cones' (mean 3 R*), set by the wavelength sampling of the display's "
        "spectra (which ISETBio's 10 nm grid shares; 5 nm samples LCD-Apple's peaks worse), and it moves up or down "
        "with the support as the two errors add or cancel.",
        "",
        f"ISETBio-like support: a {k_like} px PSF ({ISETBIO_PSF_ARCMIN:g} arcmin across), set as `psf_size_px`; "
        + (
            f"even radius factor 0 (1.25 × the geometric blur alone) plans {k_r} px, more than ISETBio's."
            if r_like == 0
            else f"the smallest radius factor whose planned support reaches it is {r_like:g} λ/p ({k_r} px)."
        ),
        "",
        "| configuration | dtype | K px | FFT | worst relative % | worst image | worst z | median image z | "
        "support only: worst % / z | vs ISETBio-like |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, name, k, padded, err, sup in rows:
        rel, z = err.relative, err.z
        verdict = "matched or better" if _matches(err, sup) else "worse"
        lines.append(
            f"| {label} | {name} | {k} | {padded[0]}² | {100 * float(rel.max()):.3f} | "
            f"{IMAGE_NAMES[int(rel.argmax())]} | {float(z.max()):.3f} | {float(z.median()):.3f} | "
            f"{100 * float(sup.relative.max()):.3f} / {float(sup.z.max()):.3f} | {verdict} |"
        )
    lines += [
        "",
        "Per image, z (Poisson SDs), 10 nm, float64:",
        "",
        "| image | " + " | ".join(lbl for lbl, s, _, _ in configs() if s == 10.0) + " |",
        "|---|" + "---|" * sum(1 for c in configs() if c[1] == 10.0),
    ]
    r10 = [r for r in rows if r[1] == "float64" and r[0].startswith("10 nm")]
    for i, img in enumerate(IMAGE_NAMES):
        lines.append(f"| {img} | " + " | ".join(f"{float(r[4].z[i]):.3f}" for r in r10) + " |")
    lines += [
        "",
        "### With FrontEnd.human's default quantal-efficiency setting (10 nm)",
        "",
        "| configuration | dtype | qe rank | worst relative % | worst z |",
        "|---|---|---|---|---|",
        *[
            f"| {label} | {name} | {rank} | {100 * float(e.relative.max()):.3f} | {float(e.z.max()):.3f} |"
            for label, name, rank, e in default_rows
        ],
        "",
    ]
    # a configuration matches when both its dtypes are within the ISETBio-like support's worst errors
    labels = [lbl for lbl, *_ in configs() if "ISETBio-like" not in lbl]
    matched = []
    for lbl in labels:
        mine = [r for r in rows if r[0] == lbl]
        if all(_matches(r[4], r[5]) for r in mine):
            worst_z = max(float(r[4].z.max()) for r in mine)
            step = next(c[1] for c in configs() if c[0] == lbl)
            n_wl = rt.wavelengths_nm(400, 700, step).numel()  # fewer wavelengths: a cheaper construction
            matched.append((mine[0][3][0] * mine[0][3][1], round(worst_z, 3), n_wl, mine[0][2], mine[0][3][0], lbl))
    if matched:
        _, worst_z, _, k, fft, label = min(matched)
        lines.append(
            "Cheapest configuration at matched or better accuracy than the ISETBio-like support (z "
            f"{like_z:.3f} against the reference; support alone {100 * like_sup_rel:.3f}%, z {like_sup_z:.3f}), by "
            f"FFT grid, then z, then wavelength count: **{label}** (K {k} px, FFT {fft}², worst z {worst_z:.3f}), "
            "in float32 and float64; its time is in the timing section. Matching, cheapest first: "
            + "; ".join(m[-1] for m in sorted(matched))
            + "."
        )
    else:
        lines.append("No configuration here reaches the ISETBio-like support's accuracy.")
    text = "\n".join(lines)
    print(text)
    if not args.quick:
        write_section("accuracy", "## Accuracy\n\n" + text)
    log("done")


def timing(args):
    rgb = load_images(SIZE)
    lines = [
        f"torch {torch.__version__}, threads {torch.get_num_threads()}; `fe(rgb)` under `torch.no_grad`, best of 3 "
        f"after a warm-up; ISETBio {ISETBIO_S:g} s a frame ({ISETBIO_RANGE_S[0]:g}-{ISETBIO_RANGE_S[1]:g} s in other "
        "runs; sceneFromFile + oiCompute under Octave on this host, issue #18). Quantal efficiencies at an exact "
        "rank (1e-6) unless stated.",
        "",
        "| configuration | dtype | qe rank | B | ms / image | speed-up vs 1.97 s (range) |",
        "|---|---|---|---|---|---|",
    ]
    bases = {s: base_front_end(s) for s in STEPS_NM}
    todo = [(label, bases[s], r, k) for label, s, r, k in configs() if s == 10.0]
    fe_default = base_front_end(10.0, exact_qe=False)
    todo += [(f"10 nm, {r:g} λ/p, default qe", fe_default, r, None) for r in (4.0, 8.0, 32.0)]
    for label, base, radius, fixed in todo:
        fr = build(base, radius, fixed)
        for name in ("float32", "float64"):
            fe = copy.deepcopy(fr).to(getattr(torch, name))
            for b in (1, 8):
                x = rgb[:b].to(getattr(torch, name))
                with torch.no_grad():
                    t = best_time(functools.partial(fe, x)) / b
                lo, hi = ISETBIO_RANGE_S[0] / t, ISETBIO_RANGE_S[1] / t
                lines.append(
                    f"| {label} | {name} | {qe_rank_of(fe)} | {b} | {t * 1e3:.1f} | "
                    f"{ISETBIO_S / t:.0f}x ({lo:.0f}-{hi:.0f}x) |"
                )
                print(lines[-1], flush=True)
    # the stage-by-stage spectral path in the same run, as a baseline
    fr = build(bases[10.0], 32.0, None)
    x = rgb[:1]
    with torch.no_grad():
        t = best_time(lambda: fr.forward_spectral(x))
    lines.append(
        f"| 10 nm, 32 λ/p, spectral path (stage by stage) | float64 | — | 1 | {t * 1e3:.1f} | {ISETBIO_S / t:.0f}x |"
    )
    text = "\n".join(lines)
    print(text)
    if not args.quick:
        write_section("timing", "## Timing\n\n" + text)


def main():
    ap = argparse.ArgumentParser(description="ISETBio's workload: accuracy (default) or --timing")
    ap.add_argument("--timing", action="store_true", help="time the fast path (run on a quiet machine)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--skip-convergence", action="store_true", help="accuracy without the reference's checks")
    ap.add_argument("--reference-cache", default=None, help="a file to keep the spectral-path references in")
    ap.add_argument("--quick", action="store_true", help="smoke run: coarse reference, few configurations, no file")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.quick:
        global RADII, REF_STEP_NM, REF_RADIUS
        RADII, REF_STEP_NM, REF_RADIUS = (4.0, 8.0), 5.0, 16.0
        args.skip_convergence = True
    RESULTS.mkdir(exist_ok=True)
    (timing if args.timing else accuracy)(args)


if __name__ == "__main__":
    main()
