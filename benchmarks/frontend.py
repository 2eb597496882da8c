"""FrontEnd: low-rank vs spectral path, stage breakdown, FFT floor, and the speed/accuracy front.

Workload (fixed seed): B=8 dead-leaves images, 256×256 over 4 deg, natural display, standard human 3 mm,
31 wavelengths (400:10:700), float32. Accuracy: excitations against the reference configuration
(float64, 1 nm, PSF radius 96 λ/p) on a 128×128 / 2 deg version of the same workload (same mosaic seed).
Writes ``benchmarks/results/frontend.md`` and ``frontend.png``. Run: ``.venv/bin/python benchmarks/frontend.py``.
"""

from pathlib import Path

import torch

import retinatorch as rt
from _timing import best_time
from retinatorch.optics.wavefront_optics import _padded_size

RESULTS = Path(__file__).resolve().parent / "results"


def main():
    RESULTS.mkdir(exist_ok=True)
    lines = [f"torch {torch.__version__}, threads {torch.get_num_threads()}", ""]
    rgb = rt.scene.dead_leaves(
        256, batch_size=8, n_disks=300, radius_px=(3, 60), generator=torch.Generator().manual_seed(0)
    ).float()
    lines += [
        "## Low-rank vs spectral path (B=8, 256², 31 λ, float32)",
        "",
        "| qe per cone | rank R | low-rank ms | spectral ms | speed-up | images/s low-rank | FFT floor ms |",
        "|---|---|---|---|---|---|---|",
    ]
    breakdown = None
    for varying in (False, True):
        fe = rt.FrontEnd.human(image_size=256, field_of_view_deg=4.0, eccentricity_varying=varying).to(torch.float32)
        with torch.no_grad():
            t_low = best_time(lambda: fe(rgb))
            t_spec = best_time(lambda: fe.forward_spectral(rgb))
            k = fe.optics.psf_size_px
            n = _padded_size(256, k)
            x = torch.rand(8, 3, n, n)
            y = torch.rand(8, 3 * fe.sampler.qe_rank, n, n // 2 + 1, dtype=torch.complex64)
            floor = best_time(lambda: torch.fft.rfft2(x)) + best_time(lambda: torch.fft.irfft2(y, s=(n, n)))
            if not varying:
                rad = fe.display(rgb)
                irr = fe.optics(rad)
                breakdown = (
                    best_time(lambda: fe.display(rgb)),
                    best_time(lambda: fe.optics(rad)),
                    best_time(lambda: fe.sampler(irr)),
                    t_low,
                )
        lines.append(
            f"| {'eccentricity-varying' if varying else 'per type'} | {fe.sampler.qe_rank} | "
            f"{t_low * 1e3:.0f} | {t_spec * 1e3:.0f} | {t_spec / t_low:.1f}x | {8 / t_low:.0f} | "
            f"{floor * 1e3:.0f} |"
        )
    lines += [
        "",
        "Stage breakdown of the spectral path (per type): display "
        f"{breakdown[0] * 1e3:.0f} ms, optics {breakdown[1] * 1e3:.0f} ms, sampling {breakdown[2] * 1e3:.0f} ms; "
        f"low-rank path {breakdown[3] * 1e3:.0f} ms.",
        "",
    ]

    small = rt.scene.dead_leaves(
        128, batch_size=4, n_disks=150, radius_px=(3, 40), generator=torch.Generator().manual_seed(1)
    ).double()
    ref_fe = rt.FrontEnd.human(image_size=128, field_of_view_deg=2.0, wavelengths_nm=rt.wavelengths_nm(400, 700, 1))
    ref_fe.optics = rt.WavefrontOptics(
        wavelengths_nm=rt.wavelengths_nm(400, 700, 1),
        pixel_size_deg=2.0 / 128,
        psf_radius_factor=96.0,
        image_size=(128, 128),
        allow_negative_radiance=True,
    )
    with torch.no_grad():
        ref = ref_fe(small)
    lines += [
        "## Speed/accuracy front (B=4, 128² over 2 deg; error = max |Δ| / mean excitation vs float64, 1 nm, "
        "radius 96 λ/p)",
        "",
        "| tolerance | step nm | radius λ/p | dtype | ms/batch | max error % |",
        "|---|---|---|---|---|---|",
    ]
    points = []
    for tol, step, radius in rt.frontend.TOLERANCE_TABLE:
        for dtype in (torch.float64, torch.float32):
            fe = rt.FrontEnd.human(image_size=128, field_of_view_deg=2.0, tolerance=tol).to(dtype)
            x = small.to(dtype)
            with torch.no_grad():
                t = best_time(lambda: fe(x))
                err = float(((fe(x).double() - ref).abs().amax() / ref.mean()) * 100)
            points.append((t * 1e3, err, f"{step:g} nm/{radius:g}, {str(dtype)[6:]}"))
            lines.append(f"| {tol:g} | {step:g} | {radius:g} | {str(dtype)[6:]} | {t * 1e3:.1f} | {err:.3f} |")
    text = "\n".join(lines)
    print(text)
    (RESULTS / "frontend.md").write_text(text + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 5))
        for t, e, label in points:
            ax.scatter(t, e)
            ax.annotate(label, (t, e), fontsize=7)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("ms per batch (B=4, 128²)")
        ax.set_ylabel("max error (% of mean excitation)")
        ax.set_title("FrontEnd speed/accuracy trade")
        fig.tight_layout()
        fig.savefig(RESULTS / "frontend.png", dpi=100)
    except ImportError:
        pass


if __name__ == "__main__":
    main()
