"""Zones over no cone (#27 §5): what ``FrontEnd.human`` builds for a zone region far larger than its image, with and
without pruning (prints a table).

Workload: the issue's case, ``zone_region_deg=(20, 20)`` at 1° spacing over a 2° image (128×128 px at the
fovea), Polans et al. (2015) subject 6, the default display, wavelengths and PSF support. "zones" is
``fe.n_zones``, "PSF builds" the zone optics constructed (``WavefrontOptics.__init__`` calls), "build s" the wall
time of ``FrontEnd.human`` with the on-disk cache off (one run each, not a best-of: the unpruned build takes
minutes), "max |ΔE|" the largest difference between the two front ends' excitations of two dead-leaves images
(float64).

Run: ``RETINATORCH_DISK_CACHE=0 .venv/bin/python benchmarks/zone_pruning.py [--no-unpruned]``. The unpruned build
is the slow part: 71 s in the issue's report, 42 min on a shared 2-CPU machine (``benchmarks/results/zone_pruning.md``).
"""

import argparse
import time

import torch

import retinatorch as rt

CASE = dict(
    image_size=(128, 128),
    field_of_view_deg=2.0,
    subject=("polans", 6),
    zone_spacing_deg=1.0,
    zone_region_deg=(20, 20),
)


def build(prune_zones):
    calls = []
    init = rt.WavefrontOptics.__init__

    def counting(self, *args, **kwargs):
        calls.append(1)
        init(self, *args, **kwargs)

    rt.WavefrontOptics.__init__ = counting
    try:
        t = time.perf_counter()
        fe = rt.FrontEnd.human(prune_zones=prune_zones, **CASE)
        return fe, len(calls), time.perf_counter() - t
    finally:
        rt.WavefrontOptics.__init__ = init


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-unpruned", action="store_true", help="skip the (slow) unpruned build")
    args = parser.parse_args()
    cache = rt.diskcache.disk_cache_enabled()
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, disk cache {cache}")
    rt.FrontEnd.human(image_size=(16, 16), field_of_view_deg=0.5)  # imports and tables that are not the zones'
    rgb = rt.scene.dead_leaves(128, batch_size=2, generator=torch.Generator().manual_seed(0)).double()
    out = {}
    print("| prune_zones | zones | PSF builds | build s | cones |")
    print("|---|---|---|---|---|", flush=True)
    for prune in (True,) if args.no_unpruned else (True, False):
        fe, builds, seconds = build(prune)
        print(f"| {prune} | {fe.n_zones} | {builds} | {seconds:.1f} | {fe.sampler.n_cones} |", flush=True)
        with torch.no_grad():
            out[prune] = fe(rgb)
    if len(out) == 2:
        print(f"max |ΔE| between the two: {float((out[True] - out[False]).abs().max()):.3g}")


if __name__ == "__main__":
    main()
