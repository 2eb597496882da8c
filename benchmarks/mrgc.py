"""Midget RGCs (issue #28 §6): generation time of 10x10 deg mosaics, the layer's forward cost against the cone front
end it sits on, and a training step of a small CNN on mRGC outputs (prints tables).

Run: ``.venv/bin/python benchmarks/mrgc.py`` (about a minute; the cone mosaics are kept in the disk cache after a
first run, whose generation time is reported separately). The machine is noisy: compare rows of one run.

1. Generation: :meth:`retinatorch.MidgetRGCMosaic.generate` over 10x10 deg cone mosaics centred at 0, 10 and 20 deg
   (temporal field): cells, surround nodes, stored weights, seconds.
2. Forward: ``FrontEnd.human(image_size=128, field_of_view_deg=2, mosaic_center_deg=(5, 0))`` on a batch of 8 images
   (float32, no grad): the cone front end's ``forward`` against the ``MidgetRGCLayer`` on its excitations.
3. Training step: the same front end with ``rgc="midget"``, its ON and OFF responses drawn on a 32x32 grid (each pixel
   the nearest cell of each polarity, a gather) -> a two-layer CNN -> cross-entropy; Adam; forward + backward + step,
   with the mRGC layer's weights learnable.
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


def main():
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    generation()
    forward_and_training()


if __name__ == "__main__":
    main()
