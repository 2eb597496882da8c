"""FrontEnd: low-rank vs spectral path, stage breakdown, FFT floor, the quantal-efficiency rank's error/time trade,
and eye movements.

Workload (fixed seed): B=8 dead-leaves images, 256×256 over 4 deg, natural display, standard human 3 mm,
31 wavelengths (400:10:700), float32. The rank trade runs on the varied image set (``benchmarks/images``: photos,
faces, text, edges) against the full rank, per image (``rt.excitation_errors``: relative to each image's own mean
excitation per cone type, and in Poisson SDs at it). The optics' configurations by tolerance are measured by
``benchmarks/tolerance.py``.
Writes ``benchmarks/results/frontend.md``. Run: ``.venv/bin/python benchmarks/frontend.py``.
"""

import copy
from pathlib import Path

import torch

import retinatorch as rt
from _timing import best_time
from retinatorch.optics.wavefront_optics import _padded_size, irfft2_cropped
from tolerance import load_images

RESULTS = Path(__file__).resolve().parent / "results"


def rank_trade() -> list:
    """The quantal efficiency's rank against its error and time: for each rank R the budget that selects it (the
    largest type's bound at R) and the default budget (0.1 SD, whose types use different ranks), the bound, and
    the measured error per image (``rt.excitation_errors``: Poisson SDs and relative to the image's own mean
    excitation per cone type, worst image) on the varied image set against the full rank, B=8 (the set's images
    at 256²), float32 time and float64 error."""
    images = load_images(256).double()
    rgb = images[:8] if images.shape[0] >= 8 else images
    exact = rt.FrontEnd.human(image_size=256, field_of_view_deg=4.0, qe_error_budget_sd=0.0)
    with torch.no_grad():
        ref = exact(rgb)
    bounds = exact.qe_rank_choice.bounds_sd
    lines = [
        f"## Quantal-efficiency rank: error against time (B={rgb.shape[0]} varied images, 256² over 4°, "
        "float32 time, float64 error, against the full rank)",
        "",
        "| rank R (each type's: L, M, S) | budget selecting it (SD) | bound (SD) | "
        "measured max error (SD, worst image) | "
        "measured max error (% of the image's mean) | ms/batch |",
        "|---|---|---|---|---|---|",
    ]
    # the budgets that select each uniform rank, and the default (whose types may use different ranks)
    budgets = {max(b[r - 1] for b in bounds) for r in range(1, exact.qe_rank + 1)}
    budgets.add(rt.FrontEndDefaults().qe_error_budget_sd)
    seen = set()
    for budget in sorted(budgets, reverse=True):
        fe = rt.FrontEnd(exact.display, exact.optics, exact.sampler, qe_error_budget_sd=budget)
        r = fe.qe_rank
        if fe.qe_rank_choice.used_ranks in seen:
            continue  # (a budget selecting the same ranks as a larger one)
        seen.add(fe.qe_rank_choice.used_ranks)
        with torch.no_grad():
            err = rt.excitation_errors(fe(rgb), ref, fe.sampler.cone_types)
            f32 = copy.deepcopy(fe).to(torch.float32)
            x = rgb.float()
            t = best_time(lambda f32=f32: f32(x))
        lines.append(
            f"| {r} {fe.qe_rank_choice.used_ranks} | {budget:.3g} | {max(fe.qe_rank_choice.bound_sd):.3g} | "
            f"{float(err.z.max()):.3g} | "
            f"{float(err.relative.max()) * 100:.3g} | {t * 1e3:.0f} |"
        )
    return lines + [""]


def eye_movement_row() -> list:
    """Fixational eye movements through the front end (the default quantal-efficiency budget): B=4 videos x T=50
    frames, 128² over 2°, static frames against the same frames with a fixating eye's path
    (``FixationalEyeMovements``), float32."""
    b, t, n, fov = 4, 50, 128, 2.0
    wl = rt.wavelengths_nm(400, 700, 10)
    pix = fov / n
    display = rt.DisplayToSpectral("LCD-Apple", wavelengths_nm=wl)
    optics = rt.WavefrontOptics.from_thibos(3.0, wavelengths_nm=wl, pixel_size_deg=pix, image_size=(n, n))
    sampler = rt.ConeMosaicSampling(  # a 1.4 deg mosaic: room for the movements (FrontEnd.human fills the image)
        rt.ConeMosaic.generate(size_deg=1.4, seed=0), wavelengths_nm=wl, pixel_size_deg=pix, image_size=(n, n)
    )
    budget = rt.FrontEndDefaults().qe_error_budget_sd
    fe = rt.FrontEnd(display, optics, sampler, qe_error_budget_sd=budget).to(torch.float32)
    frames = rt.scene.dead_leaves(n, batch_size=b * t, n_disks=200, generator=torch.Generator().manual_seed(0))
    video = frames.float().reshape(b, t, 3, n, n)
    paths = rt.FixationalEyeMovements().sample(
        b, duration_s=t * 1e-3, sample_time_s=1e-3, generator=torch.Generator().manual_seed(1)
    )
    paths = paths.float() - paths[:, :1].float()  # start at the mosaic centre
    with torch.no_grad():
        static = best_time(lambda: fe(video, dt_s=1e-3))
        moving = best_time(lambda: fe(video, dt_s=1e-3, eye_positions_deg=paths))
    return [
        f"## Eye movements (B={b} videos x T={t} frames, {n}² over 2°, LCD-Apple, a 1.4° mosaic, rank "
        f"{fe.qe_rank}, float32)",
        "",
        "| path | ms | x static |",
        "|---|---|---|",
        f"| static frames | {static * 1e3:.0f} | 1.00 |",
        f"| fixating eye (drift + microsaccades) | {moving * 1e3:.0f} | {moving / static:.2f} |",
        "",
    ]


def main():
    RESULTS.mkdir(exist_ok=True)
    lines = [f"torch {torch.__version__}, threads {torch.get_num_threads()}", ""]
    rgb = rt.scene.dead_leaves(
        256, batch_size=8, n_disks=300, radius_px=(3, 60), generator=torch.Generator().manual_seed(0)
    ).float()
    lines += [
        "## Low-rank vs spectral path (B=8, 256², 31 λ, float32)",
        "",
        "Rank R: the quantal efficiency's largest rank on the low-rank path, then each type's own (L, M, S: the "
        "static path computes their sum of reduced images); bound: its truncation error bound (`fe.qe_rank_choice`, "
        "Poisson SDs at the mosaic's mean excitation of the display's white).",
        "",
        "| configuration | rank R | bound SD | low-rank ms | spectral ms | speed-up | images/s low-rank | "
        "FFT floor ms |",
        "|---|---|---|---|---|---|---|---|",
    ]
    breakdown = None
    configs = (
        ("per-type quantal efficiency (`eccentricity_varying=False`)", dict(eccentricity_varying=False)),
        ("**default** `FrontEnd.human()` (eccentricity-varying, `qe_error_budget_sd=0.1`)", {}),
        ("eccentricity-varying, full rank (`qe_error_budget_sd=0`, the default before)", dict(qe_error_budget_sd=0.0)),
    )
    for label, kw in configs:
        fe = rt.FrontEnd.human(image_size=256, field_of_view_deg=4.0, **kw).to(torch.float32)
        with torch.no_grad():
            t_low = best_time(lambda: fe(rgb))
            t_spec = best_time(lambda: fe.forward_spectral(rgb))
            k = fe.optics.psf_size_px
            n = _padded_size(256, k)
            x = torch.rand(8, 3, n, n)
            y = torch.rand(8, sum(fe.qe_rank_choice.used_ranks), n, n // 2 + 1, dtype=torch.complex64)
            floor = best_time(lambda: torch.fft.rfft2(x)) + best_time(lambda: irfft2_cropped(y, (n, n), (256, 256)))
            if not kw.get("eccentricity_varying", True):
                rad = fe.display(rgb)
                irr = fe.optics(rad)
                breakdown = (
                    best_time(lambda: fe.display(rgb)),
                    best_time(lambda: fe.optics(rad)),
                    best_time(lambda: fe.sampler(irr)),
                    t_low,
                )
        lines.append(
            f"| {label} | {fe.qe_rank} {fe.qe_rank_choice.used_ranks} | {max(fe.qe_rank_choice.bound_sd):.2g} | "
            f"{t_low * 1e3:.0f} | "
            f"{t_spec * 1e3:.0f} | {t_spec / t_low:.1f}x | {8 / t_low:.0f} | {floor * 1e3:.0f} |"
        )
    lines += [
        "",
        "Stage breakdown of the spectral path (per type): display "
        f"{breakdown[0] * 1e3:.0f} ms, optics {breakdown[1] * 1e3:.0f} ms, sampling {breakdown[2] * 1e3:.0f} ms; "
        f"low-rank path {breakdown[3] * 1e3:.0f} ms.",
        "",
    ]
    lines += rank_trade()
    lines += eye_movement_row()

    lines += [
        "The optics' accuracy per configuration and image (the tolerance table): `benchmarks/tolerance.py`, "
        "`benchmarks/results/tolerance.md`; ISETBio's workload: `benchmarks/isetbio_workload.py`.",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    (RESULTS / "frontend.md").write_text(text + "\n")


if __name__ == "__main__":
    main()
