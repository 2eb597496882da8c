r"""The pixel grid's convention, written once: where a pixel's centre lies in degrees of visual field, and back.

An image of :math:`H \times W` pixels of side :math:`a` degrees, centred on :math:`(c_x, c_y)` in the visual field
(x to the right, y up), has column :math:`j` and row :math:`i` (row 0 at the top) at

.. math::

    x_j = c_x + \big(j - \tfrac{W - 1}{2}\big)\,a, \qquad y_i = c_y + \big(\tfrac{H - 1}{2} - i\big)\,a,

and a point :math:`(x, y)` at the fractional indices

.. math::

    j(x) = \frac{x - c_x}{a} + \frac{W - 1}{2}, \qquad i(y) = \frac{c_y - y}{a} + \frac{H - 1}{2}.

Pixel :math:`(i, j)` covers :math:`[j - \tfrac12, j + \tfrac12] \times [i - \tfrac12, i + \tfrac12]` in index units,
so the image spans :math:`[-\tfrac12, W - \tfrac12]` columns. Scenes, optics, mosaics and samplers all use these two
functions, so they cannot disagree on it.

Example:
    >>> import torch
    >>> from retinatorch.grid import pixel_centers_deg, pixel_coordinates
    >>> xs, ys = pixel_centers_deg((2, 3), 0.5)
    >>> xs.tolist(), ys.tolist()
    ([-0.5, 0.0, 0.5], [0.25, -0.25])
    >>> row, col = pixel_coordinates(torch.tensor([[0.5, -0.25]]), (2, 3), 0.5)
    >>> float(row[0]), float(col[0])
    (1.0, 2.0)
"""

from __future__ import annotations

import torch

__all__ = ["pixel_centers_deg", "pixel_coordinates"]


def pixel_centers_deg(image_size, pixel_size_deg: float, center_deg=(0.0, 0.0), *, dtype=torch.float64) -> tuple:
    """The pixel centres' coordinates along each axis, in degrees (module docstring).

    Args:
        image_size: ``(H, W)`` pixels.
        pixel_size_deg: the pixel's side, degrees.
        center_deg: ``(c_x, c_y)``, the image centre in the visual field, degrees.
        dtype: the coordinates' floating dtype (they are computed in it).

    Returns:
        ``(xs, ys)``: ``xs`` of shape ``(W,)`` (left to right) and ``ys`` of shape ``(H,)`` (top to bottom), degrees.
    """
    h, w = image_size
    cx, cy = center_deg
    xs = cx + (torch.arange(w, dtype=dtype) - (w - 1) / 2) * pixel_size_deg
    ys = cy + ((h - 1) / 2 - torch.arange(h, dtype=dtype)) * pixel_size_deg
    return xs, ys


def pixel_coordinates(points_deg, image_size, pixel_size_deg: float, center_deg=(0.0, 0.0)) -> tuple:
    """Fractional ``(row, col)`` pixel indices of points given in degrees (module docstring).

    Args:
        points_deg: ``(..., 2)`` visual-field positions ``(x, y)``, degrees: a tensor or a NumPy array (the result
            has the same type and dtype).
        image_size: ``(H, W)`` pixels.
        pixel_size_deg: the pixel's side, degrees.
        center_deg: ``(c_x, c_y)``, the image centre, degrees.

    Returns:
        ``(row, col)``, each of shape ``(...)``: 0 at the first pixel's centre, in pixels.
    """
    h, w = image_size
    cx, cy = center_deg
    col = (points_deg[..., 0] - cx) / pixel_size_deg + (w - 1) / 2
    row = (cy - points_deg[..., 1]) / pixel_size_deg + (h - 1) / 2
    return row, col
