"""Calibrated displays exported from ISETBio (``data/displays``): primaries, gamma table, geometry.

References:
    Farrell, Catrysse & Wandell (2012) Appl. Opt. 51(4), A80, doi:10.1364/AO.51.000A80 (ISET
    display model); ISETBio ``displayCreate``.
"""

from __future__ import annotations

from ._io import data_dir, read_table


def display_names() -> list:
    """Names of the shipped ISETBio displays, sorted (``LCD-Apple``, ``OLED-Sony``, ...)."""
    return sorted(p.name[: -len("_spd.csv")] for p in (data_dir() / "displays").glob("*_spd.csv"))


def read_display(name: str) -> dict:
    """Raw float64 arrays and metadata of one shipped display (see :class:`retinatorch.Display`)."""
    spd = read_table(f"displays/{name}_spd.csv")
    gamma = read_table(f"displays/{name}_gamma.csv")
    primaries = tuple(spd.header["primaries"].split())
    return {
        "name": name,
        "primaries": primaries,
        "wavelengths_nm": spd["wavelength_nm"],
        "spd_w_sr_m2_nm": spd.matrix(primaries).T,
        "ambient_w_sr_m2_nm": spd["ambient"],
        "gamma": gamma.matrix(primaries),
        "dpi": float(spd.header["dpi"]),
        "viewing_distance_m": float(spd.header["viewing_distance_m"]),
        "source": spd.header.get("source", ""),
    }
