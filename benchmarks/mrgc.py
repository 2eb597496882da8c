"""Midget RGCs (issue #28 §6): generation time of 10x10 deg mosaics, the layer's forward cost against the cone front
end it sits on, a training step of a small CNN on mRGC outputs, and the STF through the whole front end.

Run: ``.venv/bin/python benchmarks/mrgc.py [--no-stf]`` (a few minutes; about one with ``--no-stf``). The cone
mosaics are kept in the disk cache after a first run, whose generation time is reported separately. The machine is
noisy: compare rows of one run.

1. Generation: :meth:`retinatorch.MidgetRGCMosaic.generate` over 10x10 deg cone mosaics centred at 0, 10 and 20 deg
   (temporal field): cells, surround nodes, stored weights, seconds.
2. Forward: ``FrontEnd.human(image_size=128, field_of_view_deg=2, mosaic_center_deg=(5, 0))`` on a batch of 8 images
   (float32, no grad): the cone front end's ``forward`` against the ``MidgetRGCLayer`` on its excitations.
3. Training step: the same front end with ``rgc="midget"``, its ON and OFF responses drawn on a 32x32 grid (each pixel
   the nearest cell of each polarity, a gather) -> a two-layer CNN -> cross-entropy; Adam; forward + backward + step,
   with the mRGC layer's weights learnable.
4. The STF through the whole front end (issue #28 §5): static gratings along x in four phases (the Fourier
   components of a drifting grating), contrast 0.2 on the default display, through the display, the optics (Thibos
   mean eye, 3 mm) and the cones of ``FrontEnd.human(rgc="midget")`` at 2, 5, 10 and 20 deg, the cones' contrasts
   about their responses to the mean field (ISETBio's cone modulations) through its mRGC layer; the amplitude of the
   ON cell nearest the mosaic centre per unit contrast, and Croner & Kaplan's DoG fitted to it (its centre radius Rc
   against their Fig. 1A range for P cells).
"""

import time

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

import retinatorch as rt
from _timing import best_time


def generation():
    print("\n| cone mosaic | cones | cone gen. s | mRGCs (ON+OFF) | surround nodes | stored weights | mRGC gen. s |")
    print("|---|---|---|---|---|---|---|")
    for center in ((0.0, 0.0), (10.0, 0.0), (20.0, 0.0)):
        t = time.perf_counter()
        cones = rt.ConeMosaic.generate(size_deg=10.0, center_deg=center)
        t_cones = time.perf_counter() - t
        t = time.perf_counter()
        m = rt.MidgetRGCMosaic.generate(cones)
        t_rgc = time.perf_counter() - t
        nnz = sum(getattr(m, k).values().numel() for k in ("center_weights", "surround_pool_weights"))
        nnz += m.surround_node_weights.values().numel()
        print(
            f"| 10x10 deg at {center} | {cones.n_cones} | {t_cones:.2f} | {m.n_cells} | "
            f"{m.surround_node_positions_deg.shape[0]} | {nnz} | {t_rgc:.2f} |"
        )


class GridCNN(nn.Module):
    """ON and OFF responses on a grid (nearest cell per pixel) -> two convolutions -> 10 logits."""

    def __init__(self, mosaic: rt.MidgetRGCMosaic, size=32):
        super().__init__()
        pos = mosaic.positions_deg.numpy()
        c = pos.mean(0)
        half = 0.45 * (pos.max(0) - pos.min(0)).min()
        g = np.linspace(-half, half, size)
        gx, gy = np.meshgrid(c[0] + g, c[1] + g)
        grid = np.stack([gx.ravel(), gy.ravel()], 1)
        index = []
        for pol in (rt.rgc.ON_CENTER, rt.rgc.OFF_CENTER):
            cells = np.nonzero(mosaic.polarity.numpy() == pol)[0]
            index.append(cells[cKDTree(pos[cells]).query(grid)[1]])
        self.register_buffer("index", torch.as_tensor(np.stack(index)))  # (2, size²)
        self.size = size
        self.net = nn.Sequential(
            nn.Conv2d(2, 16, 5, stride=2, padding=2),
            nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.AdaptiveAvgPool2d(1),
            nn.Flatten(),
            nn.Linear(32, 10),
        )

    def forward(self, r):  # (B, M)
        img = r[:, self.index].reshape(r.shape[0], 2, self.size, self.size)
        return self.net(img / (img.detach().abs().mean() + 1e-12))


def forward_and_training():
    kw = dict(image_size=128, field_of_view_deg=2.0, mosaic_center_deg=(5.0, 0.0))
    t = time.perf_counter()
    fe = rt.FrontEnd.human(**kw, rgc="midget")
    print(
        f"\nFrontEnd.human(..., rgc='midget') built in {time.perf_counter() - t:.1f} s: "
        f"{fe.rgc.n_cones} cones, {fe.rgc.n_cells} mRGCs"
    )
    cones_only = rt.FrontEnd(fe.display, fe.optics, fe.sampler, qe_error_budget_sd=fe.qe_error_budget_sd)
    x = torch.rand(8, 3, 128, 128, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        exc = cones_only(x)
        t_cones = best_time(lambda: cones_only(x), repeats=5)
        t_rgc = best_time(lambda: fe.rgc(exc), repeats=20)
    print("\n| stage (B = 8, float32, no grad) | ms | share of the cone front end |")
    print("|---|---|---|")
    print(f"| cone front end (display -> optics -> {fe.rgc.n_cones} cones) | {t_cones * 1e3:.1f} | 100 % |")
    print(f"| MidgetRGCLayer ({fe.rgc.n_cells} cells) | {t_rgc * 1e3:.2f} | {100 * t_rgc / t_cones:.1f} % |")

    fe_train = rt.FrontEnd(
        fe.display,
        fe.optics,
        fe.sampler,
        qe_error_budget_sd=fe.qe_error_budget_sd,
        rgc=rt.MidgetRGCLayer(fe.rgc.mosaic, learnable=("center_weights", "surround_weights")),
    )
    model = GridCNN(fe.rgc.mosaic)
    params = list(model.parameters()) + list(fe_train.rgc.parameters())
    opt = torch.optim.Adam(params, lr=1e-3)
    labels = torch.randint(0, 10, (8,), generator=torch.Generator().manual_seed(1))

    def step():
        opt.zero_grad()
        loss = nn.functional.cross_entropy(model(fe_train(x)), labels)
        loss.backward()
        opt.step()
        return loss

    def front_only():
        with torch.no_grad():
            fe_train(x)

    t_step = best_time(step)
    t_fwd = best_time(front_only)
    print("\n| training step (B = 8, 128x128 images -> mRGCs -> 32x32 ON/OFF grid -> CNN) | ms |")
    print("|---|---|")
    print(f"| forward through the front end and the mRGCs (no grad) | {t_fwd * 1e3:.1f} |")
    print(f"| forward + backward + Adam step (learnable mRGC weights) | {t_step * 1e3:.1f} |")


#: Croner & Kaplan (1995) Fig. 1A: the range of P cells' Rc (deg) near each eccentricity (ISETBio's digitisation)
CK_RC_RANGE = {2.0: (0.020, 0.070), 5.0: (0.024, 0.065), 10.0: (0.034, 0.081), 20.0: (0.064, 0.10)}
#: (image width deg, pixels) per eccentricity: the surround's reach (2 Rs) inside, pixels fine enough for the STF
STF_GRID = {2.0: (1.4, 224), 5.0: (2.0, 200), 10.0: (2.7, 216), 20.0: (3.7, 200)}


def dog(f, kc, rc, ks, rs):
    """Croner & Kaplan's DoG STF: Kc π Rc² exp(-(π Rc f)²) - Ks π Rs² exp(-(π Rs f)²)."""
    return kc * np.pi * rc**2 * np.exp(-((np.pi * rc * f) ** 2)) - ks * np.pi * rs**2 * np.exp(-((np.pi * rs * f) ** 2))


def stf_through_front_end():
    from scipy.optimize import curve_fit

    print(
        "\n| eccentricity (deg) | image | cones | centre cones | STF peak (c/deg) | low/peak | Rc fit (deg) | "
        "C&K Fig. 1A Rc |"
    )
    print("|---|---|---|---|---|---|---|---|")
    contrast = 0.2
    for ecc, (width, n) in STF_GRID.items():
        t = time.perf_counter()
        fe = rt.FrontEnd.human(image_size=n, field_of_view_deg=width, mosaic_center_deg=(ecc, 0.0), rgc="midget")
        m = fe.rgc.mosaic
        on = torch.nonzero(m.polarity == rt.rgc.ON_CENTER).flatten()
        cell = int(on[(m.positions_deg[on] - torch.tensor([ecc, 0.0], dtype=torch.float64)).norm(dim=1).argmin()])
        x_deg = ecc + (torch.arange(n, dtype=torch.float64) - (n - 1) / 2) * (width / n)
        nyquist = n / width / 2
        freqs = np.geomspace(0.25, 0.8 * nyquist, 14)
        # the cones' contrasts about their responses to the mean field (ISETBio's cone modulations), through the layer:
        # on raw excitations the cone types' different sensitivities would mix into the response
        cones_only = rt.FrontEnd(fe.display, fe.optics, fe.sampler, qe_error_budget_sd=fe.qe_error_budget_sd)
        amp = []
        with torch.no_grad():
            background = cones_only(torch.full((1, 3, n, n), 0.5)).double()
            for f in freqs:
                phases = torch.tensor([0.0, 0.5, 1.0, 1.5], dtype=torch.float64) * np.pi
                g = 0.5 * (1 + contrast * torch.cos(2 * np.pi * f * x_deg[None, :] + phases[:, None]))  # (4, W)
                rgb = g[:, None, None, :].expand(4, 3, n, n).float()
                r = fe.rgc(cones_only(rgb).double() / background - 1)[:, cell]
                amp.append(float(torch.hypot(r[0] - r[2], r[1] - r[3]) / 2 / contrast))
        amp_rel = amp = np.array(amp)
        p0 = (amp_rel.max() / (np.pi * 0.03**2), 0.03, 0.1, float(m.surround_radius_deg[cell]))
        try:
            fit, _ = curve_fit(
                dog, freqs, amp_rel, p0=p0, bounds=([0, 1e-3, 0, 1e-2], [np.inf, 1, np.inf, 5]), maxfev=20000
            )
            rc = fit[1]
        except RuntimeError:
            rc = float("nan")
        lo, hi = CK_RC_RANGE[ecc]
        print(
            f"| {ecc:g} | {n} px over {width} deg | {fe.rgc.n_cones} | {int(m.center_cone_counts[cell])} | "
            f"{freqs[amp.argmax()]:.2g} | {amp[0] / amp.max():.2f} | {rc:.4f} | {lo:.3f}..{hi:.3f} | "
            f"({time.perf_counter() - t:.0f} s)"
        )


def main():
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-stf", action="store_true", help="skip the STF through the front end (the slowest part)")
    args = parser.parse_args()
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    generation()
    forward_and_training()
    if not args.no_stf:
        stf_through_front_end()


if __name__ == "__main__":
    main()
