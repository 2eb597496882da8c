"""Cone mosaic: generation time vs size, sampling time vs cone count and batch (prints tables).

Run: ``.venv/bin/python benchmarks/mosaic.py`` (about a minute). The machine is noisy: compare rows of one run.
"""

import math
import time

import torch

import retinatorch as rt
from _timing import best_time


def main():
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    print("\n| mosaic | centre (deg) | cones | generation s |")
    print("|---|---|---|---|")
    mosaics = {}
    for size, centre in (
        (1.0, (0.0, 0.0)),
        (2.0, (0.0, 0.0)),
        ((6.0, 1.0), (3.0, 0.0)),
        (5.0, (0.0, 0.0)),
        (10.0, (0.0, 0.0)),
        (10.0, (20.0, 0.0)),
    ):
        t = time.perf_counter()
        m = rt.ConeMosaic.generate(size_deg=size, center_deg=centre)
        dt = time.perf_counter() - t
        mosaics[(str(size), centre)] = m
        print(f"| {size} deg | {centre} | {m.n_cones} | {dt:.2f} |")

    print("\n| cones | image | L | B | path | build s | ms/batch | cones·B/µs |")
    print("|---|---|---|---|---|---|---|---|")
    wl = rt.wavelengths_nm(400, 700, 10)
    for key in (("1.0", (0.0, 0.0)), ("2.0", (0.0, 0.0)), ("5.0", (0.0, 0.0))):
        m = mosaics[key]
        side = float(key[0]) + 0.1
        pix = 1.0 / 60 if side < 3 else 2.0 / 60
        n = int(math.ceil(side / pix)) + 2
        t = time.perf_counter()
        s = rt.ConeMosaicSampling(m, wavelengths_nm=wl, pixel_size_deg=pix, image_size=(n, n))
        build = time.perf_counter() - t
        for b in (1, 8):
            x = torch.rand(b, wl.numel(), n, n) * 1e16
            s32 = s.to(torch.float32)
            with torch.no_grad():
                t_static = best_time(lambda: s32(x))
                eye = torch.zeros(b, 2)
                t_moving = best_time(lambda: s32(x, eye_positions_deg=eye))
            for path, t in (("CSR (static)", t_static), ("grid_sample (eye movements)", t_moving)):
                print(
                    f"| {m.n_cones} | {n}x{n} | {wl.numel()} | {b} | {path} | {build:.2f} | {t * 1e3:.1f} | "
                    f"{m.n_cones * b / t / 1e6:.1f} |"
                )


if __name__ == "__main__":
    main()
