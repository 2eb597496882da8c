"""Time per batch of DisplayToSpectral vs image size and wavelength count (prints a table).

Run: ``.venv/bin/python benchmarks/display.py``. The machine is noisy: compare rows of one run.
"""

import torch

import retinatorch as rt
from _timing import best_time


def main():
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    print("| display | B | H=W | L | dtype | ms/batch | Mpix·band/s |")
    print("|---|---|---|---|---|---|---|")
    for name in ("LCD-Apple", "natural"):
        for size in (64, 128, 256):
            for step in (10, 5, 1):
                wl = rt.wavelengths_nm(400, 700, step)
                for dtype in (torch.float32, torch.float64):
                    layer = rt.DisplayToSpectral(name, wavelengths_nm=wl).to(dtype)
                    x = torch.rand(8, 3, size, size, dtype=dtype)
                    with torch.no_grad():
                        t = best_time(lambda: layer(x))
                    rate = 8 * size * size * wl.numel() / t / 1e6
                    print(f"| {name} | 8 | {size} | {wl.numel()} | {str(dtype)[6:]} | {t * 1e3:.2f} | {rate:.0f} |")


if __name__ == "__main__":
    main()
