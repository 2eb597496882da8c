"""Midget retinal ganglion cells: Watson's (2014) density, the ON and OFF mosaics over a cone mosaic, and the
centre-surround layer on cone excitations or photocurrents."""

from .density import MERIDIANS, watson_mrgc_density, watson_mrgc_density_at, watson_mrgc_spacing_deg

__all__ = ["MERIDIANS", "watson_mrgc_density", "watson_mrgc_density_at", "watson_mrgc_spacing_deg"]
from .mosaic import (
    OFF_CENTER,
    ON_CENTER,
    MidgetRGCMosaic,
    MidgetRGCMosaicDefaults,
    croner_kaplan_constants,
    surround_radius_deg,
    surround_to_center_ratio,
)

__all__ += [
    "ON_CENTER",
    "OFF_CENTER",
    "MidgetRGCMosaic",
    "MidgetRGCMosaicDefaults",
    "croner_kaplan_constants",
    "surround_radius_deg",
    "surround_to_center_ratio",
]
from .layer import MidgetRGCLayer, MidgetRGCLayerDefaults, temporal_impulse_response

__all__ += ["MidgetRGCLayer", "MidgetRGCLayerDefaults", "temporal_impulse_response"]
