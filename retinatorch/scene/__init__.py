"""Displays, the natural display and scene generators."""

from .display import (
    Display,
    DisplayToSpectral,
    DisplayToSpectralDefaults,
    display_to_spectral,
    gamma_lookup,
    natural_display_negativity,
)

__all__ = [
    "Display",
    "DisplayToSpectral",
    "DisplayToSpectralDefaults",
    "display_to_spectral",
    "gamma_lookup",
    "natural_display_negativity",
]
from . import generators
from .generators import (
    checkerboard,
    coordinates_deg,
    dead_leaves,
    gabor,
    harmonic,
    slanted_edge,
    to_radiance,
    to_rgb,
    uniform,
)

__all__ += [
    "generators",
    "checkerboard",
    "coordinates_deg",
    "dead_leaves",
    "gabor",
    "harmonic",
    "slanted_edge",
    "to_radiance",
    "to_rgb",
    "uniform",
]
