"""Pre-receptoral and photopigment spectra from the ISETBio/PTB tables in ``data/pigments``.

Each loader returns float64 tensors on the requested grid (linear interpolation; a grid outside
the table raises ``ValueError``).

References:
    Stockman, Sharpe & Fach (1999) Vision Res. 39, 2901, doi:10.1016/S0042-6989(98)00225-9 (lens).
    Bone, Landrum & Cains (1992) Vision Res. 32, 105, doi:10.1016/0042-6989(92)90118-3 (macular).
    Stockman & Sharpe (2000) Vision Res. 40, 1711, doi:10.1016/S0042-6989(00)00021-3 (absorbance).
"""

from __future__ import annotations

import torch

from ..spectral import resample_spectra
from ._io import read_table

#: Peak of the tabulated macular pigment density; ISETBio divides by it for unit peak density.
MACULAR_TABLE_PEAK = 0.3521


def _on_grid(table, columns, wavelengths_nm) -> torch.Tensor:
    wl = torch.as_tensor(table["wavelength_nm"])
    values = torch.as_tensor(table.matrix(columns))
    out = resample_spectra(values, wl, torch.as_tensor(wavelengths_nm, dtype=torch.float64), dim=0)
    return out[:, 0] if len(columns) == 1 else out


def lens_unit_density(wavelengths_nm) -> torch.Tensor:
    """Unit lens optical density (ISETBio ``lensDensity.mat``), ``(L,)``, 390–830 nm."""
    return _on_grid(read_table("pigments/lens_density_stockman1999.csv"), ["density"], wavelengths_nm)


def macular_unit_density(wavelengths_nm) -> torch.Tensor:
    """Macular pigment density normalised to a peak of 1 (table / 0.3521), ``(L,)``, 390–830 nm."""
    t = read_table("pigments/macular_density_bone1992.csv")
    return _on_grid(t, ["density"], wavelengths_nm) / MACULAR_TABLE_PEAK


def cone_absorbance(wavelengths_nm) -> torch.Tensor:
    """Normalised L, M, S photopigment absorbance (peak 1, from log10 values), ``(L, 3)``, 390–830 nm.

    Interpolation is linear in log10 absorbance (ISETBio uses a spline onto 1 nm then linear; the
    table is at 1 nm, so both agree on integer grids).
    """
    log10 = _on_grid(read_table("pigments/cone_log10_absorbance_stockman2000.csv"), ["L", "M", "S"], wavelengths_nm)
    return 10.0**log10
