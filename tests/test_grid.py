"""retinatorch.grid: the one pixel-centre convention (issue #26 §2).

Reference: the convention written out by hand (centres at c + (j - (W-1)/2) a, rows counted downward from the top),
and its inverse; every consumer is checked to use it.
"""

import numpy as np
import torch

import retinatorch as rt
from retinatorch.grid import pixel_centers_deg, pixel_coordinates


class TestPixelGrid:
    def test_by_hand(self):
        # a 3 x 4 image of 0.1 deg pixels centred on (2, -1): the centres are 0.05 and 0.15 deg either side of it
        xs, ys = pixel_centers_deg((3, 4), 0.1, (2.0, -1.0))
        np.testing.assert_allclose(xs.numpy(), [1.85, 1.95, 2.05, 2.15], rtol=0, atol=1e-15)
        np.testing.assert_allclose(ys.numpy(), [-0.9, -1.0, -1.1], rtol=0, atol=1e-15)

    def test_round_trip_and_edges(self):
        xs, ys = pixel_centers_deg((5, 7), 0.03, (0.4, 0.2))
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        row, col = pixel_coordinates(torch.stack([gx, gy], -1), (5, 7), 0.03, (0.4, 0.2))
        r_expected, c_expected = torch.meshgrid(torch.arange(5.0), torch.arange(7.0), indexing="ij")
        assert torch.allclose(row, r_expected.double(), atol=1e-12) and torch.allclose(
            col, c_expected.double(), atol=1e-12
        )
        # the image's left edge (x = c_x - W a / 2) is column -1/2
        _, c = pixel_coordinates(np.array([[0.4 - 3.5 * 0.03, 0.2]]), (5, 7), 0.03, (0.4, 0.2))
        assert abs(float(c[0]) + 0.5) < 1e-12

    def test_numpy_in_numpy_out(self):
        row, col = pixel_coordinates(np.zeros((3, 2), dtype=np.float32), (4, 4), 0.5)
        assert isinstance(row, np.ndarray) and row.dtype == np.float32 and np.allclose(row, 1.5)

    def test_dtype(self):
        xs, ys = pixel_centers_deg((2, 2), 0.5, dtype=torch.float32)
        assert xs.dtype == ys.dtype == torch.float32

    def test_scene_coordinates_use_it(self):
        x, y = rt.scene.generators.coordinates_deg((3, 5), 0.2)
        xs, ys = pixel_centers_deg((3, 5), 0.2)
        assert torch.equal(x[0], xs) and torch.equal(y[:, 0], ys)
