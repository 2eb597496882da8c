"""Re-measure ``TOLERANCE_TABLE`` per image on a varied image set (issue #18, "the accuracy budget").

Workload: the images of ``benchmarks/images`` (natural photographs, faces, text, high-contrast edges; see its
``SOURCES.md``) at 128x128 over 2 deg (0.94 arcmin pixels, about the 1 arcmin of the original table), the
natural display, the standard human eye (Thibos mean, 3 mm pupil), cones with eccentricity-varying quantal
efficiency at rank tolerance 1e-6 (the optics alone is measured: ``qe_error_budget_sd=0`` where
``FrontEnd.human`` has that keyword). Each candidate optics (wavelength step 1, 5, 10, 20 nm x PSF radius 4, 8,
16, 32, 64 λ/p beyond the geometric blur) runs on the fast (low-rank) path in float64 and float32, on one mosaic.

Error: :func:`retinatorch.excitation_errors` against a reference (float64, 0.5 nm, radius 128 λ/p): for each
image, the largest |Δ| over the cones relative to that image's own mean reference excitation of the cone's type, so
it does not depend on the rest of the batch. The reference runs on the spectral path with its PSFs built a few
wavelengths at a time (one 1 nm / 96 λ/p optics for 301 wavelengths would need about 32 GB); its convergence is
checked against a 0.25 nm grid and radius 160 λ/p, and the 1 nm / 96 λ/p reference of ``benchmarks/optics.py``
(whose own error, about 1e-3 of the mean, is as large as the finest levels) is compared with it.

Writes ``benchmarks/results/tolerance.md``. Run: ``.venv/bin/python benchmarks/tolerance.py`` (about 30 min on
one core; ``--quick`` for a smoke run of the code path with a coarse reference).
"""

import argparse
import copy
import inspect
import time
from pathlib import Path

import torch
import torch.nn.functional as F

import retinatorch as rt

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
IMAGES = HERE / "images"
#: the image set, in order, with its kind (SOURCES.md)
IMAGE_KINDS = (
    ("astronaut", "face"),
    ("hopper", "face"),
    ("chelsea", "natural"),
    ("coffee", "natural"),
    ("rocket", "natural"),
    ("grass", "natural"),
    ("handwriting", "text"),
    ("text_rendered", "text"),
    ("grating", "edges"),
    ("checkerboard", "edges"),
)
IMAGE_NAMES = tuple(n for n, _ in IMAGE_KINDS)
STEPS_NM = (1.0, 5.0, 10.0, 20.0)
RADII = (4.0, 8.0, 16.0, 32.0, 64.0)
LEVELS = (2e-2, 1.2e-2, 7e-3, 5e-3, 1.5e-3, 8e-4)
#: The reference: finer than the 1 nm / 96 λ/p of benchmarks/optics.py, whose own error (about 1e-3 of the mean:
#: 0.5 nm moves it by 8.5e-4, 128 λ/p by 2.8e-4) is as large as the finest levels; the nominal one is compared.
REF_STEP_NM, REF_RADIUS = 0.5, 128.0
NOMINAL_REFERENCE = (1.0, 96.0)
#: the reference's checks: a finer grid, a larger support (each changes one of the two)
CONVERGENCE = (("0.25 nm", 0.25, REF_RADIUS), ("radius 160 λ/p", REF_STEP_NM, 160.0))
#: the standard human of FrontEnd.human: Thibos mean over this pupil (mm)
PUPIL_MM = 3.0


def load_images(size: int = 256) -> torch.Tensor:
    """The image set as ``(N, 3, size, size)`` float64 display values in [0, 1] (the 8-bit PNGs / 255), in
    :data:`IMAGE_NAMES` order; sizes below 256 by area averaging (``size`` must divide 256)."""
    import numpy as np
    from PIL import Image

    arrays = []
    for name in IMAGE_NAMES:
        with Image.open(IMAGES / f"{name}.png") as img:
            arrays.append(np.asarray(img.convert("RGB"), dtype=np.float64) / 255.0)
    x = torch.from_numpy(np.stack(arrays)).permute(0, 3, 1, 2).contiguous()
    if size != x.shape[-1]:
        if x.shape[-1] % size:
            raise ValueError(f"size must divide {x.shape[-1]}, got {size}")
        x = F.avg_pool2d(x, x.shape[-1] // size)
    return x


def human_kwargs(**kw) -> dict:
    """``FrontEnd.human`` keywords for the optics alone: the quantal efficiencies at an exact rank
    (``qe_rank_tolerance=1e-6``, and ``qe_error_budget_sd=0`` where the keyword exists)."""
    kw = dict(kw, qe_rank_tolerance=1e-6)
    if "qe_error_budget_sd" in inspect.signature(rt.FrontEnd.human).parameters:
        kw["qe_error_budget_sd"] = 0.0
    return kw


def qe_budget_of(fe) -> dict:
    """The ``FrontEnd`` keyword that keeps ``fe``'s quantal-efficiency budget on a front end rebuilt from its stages
    (empty where the library has no such budget)."""
    return {"qe_error_budget_sd": fe.qe_error_budget_sd} if hasattr(fe, "qe_error_budget_sd") else {}


def qe_rank_of(fe) -> int:
    """The quantal-efficiency rank ``fe``'s low-rank path uses (its budget's choice where it has one)."""
    choice = getattr(fe, "qe_rank_choice", None)
    return fe.sampler.qe_rank if choice is None else choice.rank


def optics_for(fe, wavelengths_nm, radius_factor, *, psf_size_px=None, max_fine_samples=None):
    """A :class:`~retinatorch.WavefrontOptics` as ``FrontEnd.human`` builds it for ``fe`` (standard human, the
    front end's pixels, image size, centre and display sign), with another wavelength grid and PSF radius."""
    sampler = fe.sampler
    kw = {}
    if max_fine_samples is not None:
        kw["max_fine_samples"] = max_fine_samples
    return rt.WavefrontOptics.from_thibos(
        PUPIL_MM,
        wavelengths_nm=wavelengths_nm,
        pixel_size_deg=sampler.pixel_size_deg,
        image_size=sampler.image_size,
        allow_negative_radiance=fe.optics.allow_negative_radiance,
        psf_radius_factor=radius_factor,
        psf_size_px=psf_size_px,
        image_center_deg=sampler.image_center_deg,
        **kw,
    )


def with_radius(fe, radius_factor):
    """``fe`` with its optics rebuilt at PSF radius ``radius_factor`` λ/p (same display, sampler and mosaic)."""
    return rt.FrontEnd(
        fe.display, optics_for(fe, fe.optics.wavelengths_nm, radius_factor), fe.sampler, **qe_budget_of(fe)
    )


def reference_stages(fe, display, wavelengths_nm):
    """The display and sampler of ``fe`` (same mosaic, pixels, placement, quantal efficiencies at rank
    tolerance 1e-6) on another wavelength grid, built as ``FrontEnd.human`` builds them."""
    s = fe.sampler
    disp = rt.DisplayToSpectral(display, wavelengths_nm=wavelengths_nm)
    sampler = rt.ConeMosaicSampling(
        s.mosaic,
        wavelengths_nm=wavelengths_nm,
        pixel_size_deg=s.pixel_size_deg,
        image_center_deg=s.image_center_deg,
        image_size=s.image_size,
        allow_negative_irradiance=s.allow_negative_irradiance,
        qe_rank_tolerance=1e-6,
    )
    return disp, sampler


def reference_excitations(
    fe, rgb, *, display, step_nm, radius_factor, chunk_bytes=3e9, batch=None, max_fine_samples=None
):
    """Noise-free excitations ``(B, N)`` of ``rgb`` on ``fe``'s mosaic, in float64, with a fine wavelength grid
    (400:step_nm:700) and PSF radius, on the spectral path: display -> optics -> sampler; and the PSF support K.

    The optics are built a few wavelengths at a time (as many as fit ``chunk_bytes`` of PSF planning memory, about
    120 B per fine PSF sample and wavelength), each chunk with the grid's two ends added so that every chunk plans
    the same PSF oversampling as the whole grid would, and all at one PSF support (the largest any chunk plans):
    each band's retinal image is then the one a single optics over the whole grid would give."""
    wl = rt.wavelengths_nm(400, 700, step_nm)
    disp, sampler = reference_stages(fe, display, wl)
    n = wl.numel()
    ends = optics_for(fe, wl[[0, n - 1]], radius_factor, max_fine_samples=max_fine_samples)
    size = max(1, int(chunk_bytes / (120 * ends.num_fine_samples**2)) - 2)
    chunks = [list(range(i, min(i + size, n))) for i in range(0, n, size)]
    with_ends = [sorted({0, n - 1, *c}) for c in chunks]
    k = max(optics_for(fe, wl[idx], radius_factor, max_fine_samples=max_fine_samples).psf_size_px for idx in with_ends)
    rgb = rgb.to(torch.float64)
    batch = rgb.shape[0] if batch is None else batch
    batches = [slice(b0, b0 + batch) for b0 in range(0, rgb.shape[0], batch)]
    h, w = rgb.shape[-2:]
    irradiance = torch.empty(rgb.shape[0], n, h, w, dtype=torch.float64)
    with torch.no_grad():
        # a display whose spectra at a band do not depend on the rest of the grid (measured SPDs, resampled point
        # by point) is built per chunk; the natural display's spectra depend on the grid: it runs on the whole grid
        probe = rgb[:1, :, :2, :2]
        idx = with_ends[len(with_ends) // 2]
        subset_exact = torch.equal(disp(probe)[:, idx], rt.DisplayToSpectral(display, wavelengths_nm=wl[idx])(probe))
        # otherwise the whole radiance is computed once (as large as the irradiance) rather than once a chunk
        whole = None if subset_exact else torch.cat([disp(rgb[sl]) for sl in batches])
        for c, idx in zip(chunks, with_ends):  # each chunk's PSFs once, for every image
            optics = optics_for(fe, wl[idx], radius_factor, psf_size_px=k, max_fine_samples=max_fine_samples)
            chunk_disp = rt.DisplayToSpectral(display, wavelengths_nm=wl[idx]) if subset_exact else None
            keep = [idx.index(i) for i in c]
            for sl in batches:
                radiance = chunk_disp(rgb[sl]) if subset_exact else whole[sl][:, idx]
                irradiance[sl, c] = optics(radiance)[:, keep]
            del optics, radiance
        del whole
        out = torch.cat([sampler.mean_excitations(irradiance[sl]) for sl in batches])
    return out, k


def pooled_relative(excitations, reference):
    """The issue's older per-image measure: max |Δ| over all cones / the image's mean over all cones, ``(B,)``."""
    d = (excitations.double() - reference).abs().amax(dim=1)
    return d / reference.mean(dim=1)


def fmt_pct(x) -> str:
    return f"{100 * float(x):.3f}"


def main():
    ap = argparse.ArgumentParser(description="Re-measure TOLERANCE_TABLE per image (writes results/tolerance.md)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 2 steps x 2 radii, reference 5 nm / 32 λ/p")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    RESULTS.mkdir(exist_ok=True)
    size, fov = 128, 2.0
    steps, radii = ((10.0, 20.0), (4.0, 8.0)) if args.quick else (STEPS_NM, RADII)
    ref_step, ref_radius = (5.0, 32.0) if args.quick else (REF_STEP_NM, REF_RADIUS)
    rgb = load_images(size)
    t_start = time.perf_counter()
    lines = [
        f"torch {torch.__version__}, threads {torch.get_num_threads()}; {len(IMAGE_NAMES)} images "
        f"({', '.join(IMAGE_NAMES)}), {size}x{size} over {fov:g} deg ({60 * fov / size:.3f} arcmin pixels), natural "
        f"display, standard human {PUPIL_MM:g} mm, eccentricity-varying cones at qe rank tolerance 1e-6.",
        "",
        "Error: `rt.excitation_errors(...).relative`, per image: max over cones |Δ| / the image's mean reference "
        "excitation of the cone's type. Reference: float64, "
        f"{ref_step:g} nm, radius {ref_radius:g} λ/p (spectral path, PSFs built in wavelength chunks).",
        "",
    ]

    def log(msg):
        print(f"[{time.perf_counter() - t_start:7.1f} s] {msg}", flush=True)

    base = {}  # step -> the front end of FrontEnd.human at that grid (one mosaic: same seed)
    for step in sorted(set(steps) | {10.0}):
        base[step] = rt.FrontEnd.human(
            **human_kwargs(image_size=size, field_of_view_deg=fov, wavelengths_nm=rt.wavelengths_nm(400, 700, step))
        )
    fe10 = base[10.0]
    n_cones = fe10.sampler.n_cones
    types = fe10.sampler.cone_types
    log(f"{n_cones} cones (L/M/S {[int((types == c).sum()) for c in range(3)]}), qe rank {qe_rank_of(fe10)}")

    # self-checks of the harness: the rebuilt optics and stages are FrontEnd.human's; the chunked spectral
    # reference equals the fast path for the same optics
    x = rgb[:2]
    with torch.no_grad():
        a = fe10.mean_excitations(x)
        same_optics = torch.equal(a, with_radius(fe10, fe10.optics.psf_radius_factor).mean_excitations(x))
        disp, sampler = reference_stages(fe10, "natural", fe10.sampler.wavelengths_nm)
        spectral = fe10.forward_spectral(x)
        stages_diff = float((sampler.mean_excitations(fe10.optics(disp(x))) - spectral).abs().max() / spectral.mean())
        chunked, _ = reference_excitations(
            fe10, x, display="natural", step_nm=10.0, radius_factor=32.0, chunk_bytes=9 * 120 * 405**2
        )  # 7 wavelengths a chunk
        fast = with_radius(fe10, 32.0).mean_excitations(x)
        chunk_diff = float(rt.excitation_errors(chunked, fast, types).relative.max())
    log(f"checks: optics as FrontEnd.human's {same_optics}; stages {stages_diff:.2e}; chunked vs fast {chunk_diff:.2e}")
    if not same_optics or stages_diff > 1e-12 or chunk_diff > 1e-8:
        raise RuntimeError("the harness does not reproduce FrontEnd.human: fix optics_for / reference_stages")
    lines += [
        "Harness checks: the optics rebuilt here equal `FrontEnd.human`'s (bit-identical excitations); the "
        f"reference's display and sampler equal its stages ({stages_diff:.1e}); the chunked spectral reference "
        f"equals the fast path for the same optics (10 nm, 32 λ/p) within {chunk_diff:.1e} of the mean.",
        "",
    ]

    log("reference ...")
    ref, k_ref = reference_excitations(fe10, rgb, display="natural", step_nm=ref_step, radius_factor=ref_radius)
    log(f"reference done (K = {k_ref} px)")

    results = {}  # (step, radius, dtype name) -> (relative (B,), z (B,), pooled (B,), K, padded, build s)
    chunked_configs = []  # configurations whose whole-grid optics do not fit in memory here
    for step in steps:
        fe = base[step]
        for radius in radii:
            t0 = time.perf_counter()
            try:
                fr = with_radius(fe, radius)
                with torch.no_grad():
                    e64 = fr.mean_excitations(rgb)
                    build = time.perf_counter() - t0
                    f32 = copy.deepcopy(fr).to(torch.float32)
                    e32 = f32.mean_excitations(rgb.float())
                k, padded = fr.optics.psf_size_px, fr.optics.fft_shape((size, size))
                del fr, f32
            except rt.MemoryLimitError as exc:  # the same optics band by band on the spectral path (float64)
                log(f"{step:g} nm, {radius:g} λ/p: {str(exc)[:90]}...: measured on the chunked spectral path")
                chunked_configs.append((step, radius))
                e64, k = reference_excitations(fe, rgb, display="natural", step_nm=step, radius_factor=radius)
                e32, build = None, float("nan")
                wl = fe.optics.wavelengths_nm
                padded = optics_for(fe, wl[[0, -1]], radius, psf_size_px=k).fft_shape((size, size))
            for name, e in (("float64", e64), ("float32", e32)):
                if e is not None:
                    err = rt.excitation_errors(e, ref, types)
                    results[(step, radius, name)] = (err.relative, err.z, pooled_relative(e, ref), k, padded, build)
            f32_text = "n/a" if e32 is None else fmt_pct(results[(step, radius, "float32")][0].max()) + "%"
            log(
                f"{step:g} nm, {radius:g} λ/p (K {k}): worst {fmt_pct(results[(step, radius, 'float64')][0].max())}% "
                f"(f64), {f32_text} (f32)"
            )

    smallest = min(float(v[0].max()) for v in results.values())
    conv = []
    checks = () if args.quick else (*CONVERGENCE, ("nominal reference, 1 nm / 96 λ/p", *NOMINAL_REFERENCE))
    for label, step_nm, radius_factor in checks:
        log(f"convergence: {label} ...")
        alt, k_alt = reference_excitations(fe10, rgb, display="natural", step_nm=step_nm, radius_factor=radius_factor)
        err = rt.excitation_errors(alt, ref, types)
        conv.append((label, k_alt, err))
        log(f"convergence: {label} (K {k_alt}): {float(err.relative.max()):.2e}")
    # the reference's uncertainty: the largest change a refinement makes (the nominal reference is coarser)
    u = max([float(e.relative.max()) for label, _, e in conv if not label.startswith("nominal")], default=0.0)
    lines += [
        "## Reference convergence",
        "",
        "| alternative reference | K px | max over images, relative | max z | smallest error reported below |",
        "|---|---|---|---|---|",
        f"| (reference: {ref_step:g} nm, {ref_radius:g} λ/p) | {k_ref} | | | {smallest:.2e} |",
    ]
    for label, k_alt, err in conv:
        lines.append(f"| {label} | {k_alt} | {float(err.relative.max()):.2e} | {float(err.z.max()):.2e} | |")
    lines += [
        "",
        f"Reference uncertainty u = {u:.1e} (the largest change a refinement makes); errors below are resolved "
        f"to about ±u.",
        "",
    ]

    # the per-config table
    lines += [
        "## Worst image per configuration",
        "",
        "Relative error in % of the image's own mean excitation per cone type (max over cones); z in Poisson SDs "
        "at that mean (5 ms integration). K: PSF support (px); FFT: padded grid. Build: construction plus the "
        "first forward, s (noisy machine).",
        "",
        "| step nm | L | radius λ/p | K px | FFT | dtype | worst % | worst image | median image % | worst z | "
        "build s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for step in steps:
        n_wl = rt.wavelengths_nm(400, 700, step).numel()
        for radius in radii:
            for name in ("float64", "float32"):
                if (step, radius, name) not in results:
                    lines.append(
                        f"| {step:g} | {n_wl} | {radius:g} | | | {name} | not measured: its whole-grid optics do not "
                        "fit in memory here (float64 on the chunked spectral path above) | | | | |"
                    )
                    continue
                rel, z, _, k, padded, build = results[(step, radius, name)]
                worst = int(rel.argmax())
                lines.append(
                    f"| {step:g} | {n_wl} | {radius:g} | {k} | {padded[0]}² | {name} | {fmt_pct(rel.max())} | "
                    f"{IMAGE_NAMES[worst]} | {fmt_pct(rel.median())} | {float(z.max()):.3f} | {build:.1f} |"
                )
    if chunked_configs:
        lines += [
            "",
            "Not buildable here as one `WavefrontOptics` (the memory check refused its PSFs for all wavelengths at "
            "once): " + ", ".join(f"{s:g} nm / {r:g} λ/p" for s, r in chunked_configs) + "; their float64 rows "
            "come from the same optics built band by band on the spectral path (the harness check above shows "
            "that path equal to the fast path), their float32 rows are missing.",
        ]
    lines += [""]

    # the old table per image
    old = rt.frontend.TOLERANCE_TABLE
    lines += [
        "## The current TOLERANCE_TABLE per image (float64; float32 within the last digit unless shown)",
        "",
        "Per-type relative error in % (the definition above); in brackets the older pooled measure, max |Δ| over "
        "all cones / the image's mean over all cones.",
        "",
        "| image | kind | " + " | ".join(f"{t:g} ({s:g} nm, {r:g})" for t, s, r in old) + " |",
        "|---|---|" + "---|" * len(old),
    ]
    for i, (img, kind) in enumerate(IMAGE_KINDS):
        cells = []
        for _, s, r in old:
            v = results.get((s, r, "float64"))
            cells.append("—" if v is None else f"{fmt_pct(v[0][i])} ({fmt_pct(v[2][i])})")
        lines.append(f"| {img} | {kind} | " + " | ".join(cells) + " |")
    cells = []
    for t, s, r in old:
        v64, v32 = results.get((s, r, "float64")), results.get((s, r, "float32"))
        if v64 is None:
            cells.append("—")
            continue
        worst = max(float(v[0].max()) for v in (v64, v32) if v is not None)
        cells.append(f"**{100 * worst:.3f}** {'meets' if worst <= t else 'EXCEEDS'} {100 * t:g}%")
    lines.append("| worst (f64/f32) | | " + " | ".join(cells) + " |")
    lines += [""]

    # the proposal: per level, the cheapest config whose worst image (over both dtypes) is within it. Cost: the
    # fast path's forward time grows with the padded FFT grid (set by the radius) and not with the wavelength
    # count, which only costs construction: order by FFT area, then by wavelength count.
    def cost(step, radius):
        padded = results[(step, radius, "float64")][4]
        return (padded[0] * padded[1], rt.wavelengths_nm(400, 700, step).numel())

    configs = sorted({(s, r) for s, r, _ in results}, key=lambda c: cost(*c))

    def worst_rel(c):
        """Per image, the larger of the float64 and float32 errors (float64 alone where float32 is not measured)."""
        return torch.stack([results[(*c, d)][0] for d in ("float64", "float32") if (*c, d) in results]).amax(0)

    worst_of = {c: float(worst_rel(c).max()) for c in configs}

    def cheapest(level, margin):
        ok = [c for c in configs if worst_of[c] + margin <= level]
        return ok[0] if ok else None

    proposal = [(level, cheapest(level, 0.0), cheapest(level, u)) for level in LEVELS]

    def cell(c):
        if c is None:
            return "not met by any candidate | | |"
        rel = worst_rel(c)
        k, padded = results[(*c, "float64")][3], results[(*c, "float64")][4]
        worst = IMAGE_NAMES[int(rel.argmax())]
        return f"{c[0]:g} nm, {c[1]:g} λ/p (K {k}, FFT {padded[0]}²) | {fmt_pct(rel.max())} | {worst} |"

    lines += [
        "## Proposed TOLERANCE_TABLE",
        "",
        "For each level, the cheapest configuration whose worst image (the larger of float32 and float64) is within "
        f"it, and the cheapest within it with the reference's uncertainty u = {100 * u:.3f}% as margin. Cost: the fast "
        "path's forward time follows the padded FFT grid (the radius), not the wavelength count (which only costs "
        "construction), so configurations are ordered by FFT area, then by wavelength count.",
        "",
        "| tolerance | cheapest, worst <= level | worst % | worst image | cheapest, worst + u <= level | worst % | "
        "worst image | current entry |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (level, c, c_u), (_, s_old, r_old) in zip(proposal, old):
        lines.append(f"| {level:g} | {cell(c)} {cell(c_u)} {s_old:g} nm, {r_old:g} λ/p |")
    for title, idx in (("worst <= level", 1), ("worst + u <= level", 2)):
        met = [(p[0], p[idx]) for p in proposal if p[idx] is not None]
        missed = [f"{p[0]:g}" for p in proposal if p[idx] is None]
        lines += [
            "",
            f"{title}:" + (f" (levels {', '.join(missed)} not met)" if missed else ""),
            "",
            "```python",
            "TOLERANCE_TABLE = (",
            *[f"    ({lv:g}, {c[0]:.1f}, {c[1]:.1f}),  # worst image {100 * worst_of[c]:.3f}%" for lv, c in met],
            ")",
            "```",
        ]
    lines += [""]
    best = min(worst_of.values())
    lines.append(f"Smallest worst-image error of any candidate: {100 * best:.4f}%.")
    text = "\n".join(lines)
    print(text)
    if not args.quick:
        (RESULTS / "tolerance.md").write_text(text + "\n")
    log("done")


if __name__ == "__main__":
    main()
