r"""``MosaicToImage``: per-cone values ``(B, N)`` -> images a CNN can take, ``(B, 3, H, W)`` or ``(B, 1, H, W)``.

Each output pixel is the linear (barycentric) interpolation of the values at the three corners of the
Delaunay triangle of cones that contains it (of one type for the L, M, S planes, of all cones for the
single plane); pixels outside the cones' convex hull take their nearest cone's value:

.. math:: I_c(p) = \sum_{j=1}^{3} \beta_j(p)\, v_{t_j(p)}, \qquad \sum_j \beta_j = 1

The corner indices and weights are computed once (scipy Delaunay) and stored as buffers, so the map is
a fixed sparse linear operator: differentiable, batched, on any device. Linear interpolation reproduces
a smooth field to second order in the cone spacing (tested).
"""

from __future__ import annotations

import operator
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from .. import _checks, diskcache
from .._cache import DerivedStateMixin
from ..grid import pixel_centers_deg
from .lattice import ConeMosaic

__all__ = ["MosaicToImage", "MosaicToImageDefaults", "TO_IMAGE_ALGORITHM_VERSION"]

#: The version of the interpolation tables, part of the on-disk cache key (:mod:`retinatorch.diskcache`): bumped,
#: and the release version with it, when the tables change, so cached tables are rebuilt.
TO_IMAGE_ALGORITHM_VERSION = 1


@dataclass(frozen=True)
class MosaicToImageDefaults:
    """Every default of :class:`MosaicToImage`, in one place."""

    mode: str = "lms"


def _image_size(value) -> tuple:
    """``(H, W)`` positive integers from one integer or a pair (numpy integers too); no silent truncation."""
    if np.ndim(value) == 0 and not isinstance(value, (bool, np.bool_, float, np.floating)):
        try:
            value = (operator.index(value),) * 2
        except TypeError:
            pass  # check_size2 names it
    return _checks.check_size2(value, "image_size")


def _interpolation_tables(pos: np.ndarray, types: np.ndarray, mode: str, image_size, center_deg, pixel_size_deg):
    """Corner indices ``(C, HW, 3)`` and barycentric weights ``(C, HW, 3)`` of each pixel (module docstring)."""
    from scipy.spatial import Delaunay, cKDTree

    xs, ys = pixel_centers_deg(image_size, pixel_size_deg, center_deg)
    gx, gy = np.meshgrid(xs.numpy(), ys.numpy())
    grid = np.stack([gx.ravel(), gy.ravel()], 1)
    groups = [np.nonzero(types == c)[0] for c in range(3)] if mode == "lms" else [np.arange(len(pos))]
    idx_planes, w_planes = [], []
    for members in groups:
        pts = pos[members]
        idx = np.zeros((len(grid), 3), dtype=np.int64)
        wgt = np.zeros((len(grid), 3))
        _, nearest = cKDTree(pts).query(grid)
        idx[:, 0] = nearest
        wgt[:, 0] = 1.0
        if members.size >= 3:
            tri = Delaunay(pts)
            simplex = tri.find_simplex(grid)
            inside = simplex >= 0
            trans = tri.transform[simplex[inside]]  # (M, 3, 2)
            b = np.einsum("mij,mj->mi", trans[:, :2], grid[inside] - trans[:, 2])
            idx[inside] = tri.simplices[simplex[inside]]
            wgt[inside] = np.concatenate([b, 1 - b.sum(1, keepdims=True)], 1)
        idx_planes.append(members[idx])
        w_planes.append(wgt)
    return np.stack(idx_planes), np.stack(w_planes)


class MosaicToImage(DerivedStateMixin, nn.Module):
    """Render cone values on a pixel grid.

    Args:
        mosaic: the :class:`ConeMosaic` whose values are rendered.
        image_size: ``(H, W)`` positive integers, or one integer (a square); floats and bools are refused.
        params: a :class:`MosaicToImageDefaults` (the default ``mode``).
        mode: ``"lms"`` (three planes, one per cone type, each interpolated from that type's cones) or
            ``"single"`` (one plane from all cones).
        pixel_size_deg: output pixel pitch, degrees, finite > 0 (default: the mosaic's extent over the image size).
        center_deg: output image centre ``(x, y)``, degrees, finite (default: the mosaic centre).

    Shape:
        ``(B, N)`` -> ``(B, 3, H, W)`` (``"lms"``) or ``(B, 1, H, W)`` (``"single"``).

    Raises:
        TypeError: a mosaic that is not a :class:`ConeMosaic`, an image size that is not integers, a pixel size
            that is not a number; in ``forward``, values that are not a floating-point tensor.
        ValueError: a bad mode, an image size < 1, a pixel size that is not finite and > 0, a centre that is not two
            finite numbers; in ``forward``, values whose shape is not ``(B, N)`` with this mosaic's N.
    """

    def __init__(
        self,
        mosaic: ConeMosaic,
        image_size,
        params: MosaicToImageDefaults | None = None,
        *,
        mode: str | None = None,
        pixel_size_deg: float | None = None,
        center_deg=None,
    ):
        super().__init__()
        if params is None:
            params = MosaicToImageDefaults()
        if not isinstance(params, MosaicToImageDefaults):
            raise TypeError(f"params must be a MosaicToImageDefaults or None, got {type(params).__name__}")
        self.params = params
        mode = params.mode if mode is None else mode
        if not isinstance(mosaic, ConeMosaic):
            raise TypeError(f"mosaic must be a ConeMosaic, got {type(mosaic).__name__}")
        self.mode = _checks.check_choice(mode, "mode", ("lms", "single"))
        h, w = self.image_size = _image_size(image_size)
        center = mosaic.center_deg if center_deg is None else _checks.check_point2(center_deg, "center_deg")
        pix = (
            _checks.check_positive_scalar(pixel_size_deg, "pixel_size_deg")
            if pixel_size_deg is not None
            else max(mosaic.size_deg[0] / w, mosaic.size_deg[1] / h)
        )
        types = mosaic.cone_types.numpy()
        if self.mode == "lms" and any(not (types == c).any() for c in range(3)):
            raise ValueError("mode='lms' needs cones of every type; this mosaic lacks one (use mode='single')")
        inputs = dict(
            algorithm=TO_IMAGE_ALGORITHM_VERSION,
            positions_deg=mosaic.positions_deg,
            cone_types=mosaic.cone_types,
            mode=self.mode,
            image_size=(h, w),
            center_deg=tuple(float(c) for c in center),
            pixel_size_deg=float(pix),
        )

        def build():
            idx, wgt = _interpolation_tables(
                mosaic.positions_deg.numpy(), types, self.mode, (h, w), tuple(center), float(pix)
            )
            return {"index": torch.as_tensor(idx), "weight": torch.as_tensor(wgt)}

        tables = diskcache.cached("mosaic_to_image", inputs, build)  # Delaunay of 170k cones: ~5 s
        idx_planes, w_planes = tables["index"], tables["weight"]
        self.register_buffer("neighbour_index", idx_planes, persistent=False)  # (C, HW, k)
        self.register_buffer("neighbour_weight", w_planes, persistent=False)
        self.n_cones = mosaic.n_cones

    def forward(self, values: torch.Tensor) -> torch.Tensor:
        _checks.check_tensor(values, "values")
        _checks.check_ndim(values, "values", 2, "(B, N)")
        if values.shape[1] != self.n_cones:
            raise ValueError(f"values must hold {self.n_cones} cones per row, got shape {tuple(values.shape)}")
        c, hw, k = self.neighbour_index.shape
        gathered = values[:, self.neighbour_index.reshape(-1)].reshape(values.shape[0], c, hw, k)
        out = (gathered * self.neighbour_weight.to(values.dtype)).sum(-1)
        return out.reshape(values.shape[0], c, *self.image_size)
