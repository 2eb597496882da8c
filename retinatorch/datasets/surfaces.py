"""Natural-surface reflectance basis (ISETBio ``reflectanceBasis.mat``), ``data/surfaces``."""

from __future__ import annotations

import torch

from ..spectral import resample_spectra
from ._io import read_table


def natural_reflectance_basis(wavelengths_nm, n_basis: int = 3) -> torch.Tensor:
    """First ``n_basis`` (<= 8) basis functions of natural reflectances, ``(L, n_basis)`` float64, 400–700 nm."""
    if not 1 <= int(n_basis) <= 8:
        raise ValueError(f"n_basis must be in 1..8, got {n_basis}")
    t = read_table("surfaces/reflectance_basis_natural.csv")
    cols = [f"basis{i + 1}" for i in range(int(n_basis))]
    return resample_spectra(
        torch.as_tensor(t.matrix(cols)),
        torch.as_tensor(t["wavelength_nm"]),
        torch.as_tensor(wavelengths_nm, dtype=torch.float64),
        dim=0,
    )
