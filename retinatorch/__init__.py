"""retinatorch: differentiable, batched layers for the initial visual encoding (display -> photocurrent).

The public names, in data-flow order: spectral core, scenes and displays, units, optics, cone mosaic,
photocurrent, the composed front end and the training-time augmentations. ``retinatorch.evaluate`` (the
batch-evaluation CLI, ``python -m retinatorch evaluate``) is imported on demand.

To export a new name: import it in its stage's block below and add it to that stage's part of ``__all__``.
"""

from ._version import __version__

# Input checks: the package-wide switch for the data-dependent checks
from ._checks import input_checks, input_checks_enabled, set_input_checks

# Derived state: the explicit refresh for edits the version counters cannot see
from ._cache import clear_derived_state

# Memory bounds: estimated before allocating, refused past a settable limit
from . import memory

# The on-disk cache of deterministic derived tables (mosaics, PSFs, sampling matrices)
from . import diskcache
from .diskcache import CacheIntegrityWarning
from .memory import MemoryLimitError, memory_limit, memory_limit_bytes, reset_memory_limit, set_memory_limit_bytes

# Spectral core and colorimetry
from . import constants, spectral
from .spectral import (
    energy_to_quanta,
    quanta_to_energy,
    resample_spectra,
    srgb_decode,
    srgb_encode,
    wavelength_weights_nm,
    wavelengths_nm,
)
from . import colorimetry, datasets
from .colorimetry import luminance_cd_m2, radiance_to_srgb, radiance_to_xyz, xyz_to_linear_srgb
from .colorimetry import scotopic_luminance_cd_m2
from . import alpha_opic
from .alpha_opic import alpha_opic_edi_lux, alpha_opic_irradiance

# Scenes and displays
from . import scene
from .scene import Display, DisplayToSpectral, natural_display_negativity

# Units
from . import units
from .units import deg_to_mm, defocus_diopters_to_um, defocus_um_to_diopters, mm_to_deg

# Optics
from . import optics
from .optics import (
    FieldOptics,
    WavefrontOptics,
    cos4th_falloff,
    lca_diopters,
    lens_transmittance,
    macular_transmittance,
    nm_to_osa,
    osa_to_nm,
    sample_thibos_zernike,
    wavefront_psf,
    zernike_osa,
)

# Cone mosaic
from . import mosaic
from .mosaic import ConeMosaic, ConeMosaicSampling, FixationalEyeMovements, MosaicToImage, cone_density_per_mm2
from .mosaic import RodMosaic, RodSampling, rod_density_per_mm2
from .mosaic import MelanopsinSampling

# Midget retinal ganglion cells (Watson 2014; Croner & Kaplan 1995)
from . import rgc
from .rgc import MidgetRGCLayer, MidgetRGCLayerDefaults, MidgetRGCMosaic, watson_mrgc_density, watson_mrgc_spacing_deg

# The individual observer (CIE 170-1:2006; Asano et al. 2016)
from . import observer
from .observer import Observer, ObserverDefaults, cie2006_fundamentals

# Photocurrent
from . import photocurrent
from .photocurrent import PhotocurrentLinear, PhotocurrentODE, PhotocurrentParams

# Front end and augmentations
from . import frontend
from .frontend import FrontEnd, FrontEndDefaults, QERankChoice
from .shift_invariance import ZoneSpacingChoice, auto_zone_spacing, shift_invariance_z, shift_invariant_field_deg
from .accuracy import ExcitationErrors, excitation_errors
from . import augmentation

# The computational observer: d', 2AFC, thresholds, contrast sensitivity (#29)
from . import psychophysics
from .psychophysics import (
    GaussianNoise,
    GratingStimulus,
    LinearPoissonNoise,
    MidgetRGCResponses,
    PhotocurrentResponses,
    PoissonNoise,
    ResponseModel,
    csf,
    dprime,
    percent_correct_2afc,
    threshold,
)

__all__ = [
    "__version__",
    # input checks
    "input_checks",
    "input_checks_enabled",
    "set_input_checks",
    "clear_derived_state",
    "memory",
    "diskcache",
    "CacheIntegrityWarning",
    "MemoryLimitError",
    "memory_limit",
    "memory_limit_bytes",
    "reset_memory_limit",
    "set_memory_limit_bytes",
    # spectral core
    "constants",
    "datasets",
    "spectral",
    "colorimetry",
    "alpha_opic",
    "alpha_opic_edi_lux",
    "alpha_opic_irradiance",
    "energy_to_quanta",
    "luminance_cd_m2",
    "scotopic_luminance_cd_m2",
    "quanta_to_energy",
    "radiance_to_srgb",
    "radiance_to_xyz",
    "resample_spectra",
    "srgb_decode",
    "srgb_encode",
    "wavelength_weights_nm",
    "wavelengths_nm",
    "xyz_to_linear_srgb",
    # scenes and displays
    "scene",
    "Display",
    "DisplayToSpectral",
    "natural_display_negativity",
    # units
    "units",
    "deg_to_mm",
    "defocus_diopters_to_um",
    "defocus_um_to_diopters",
    "mm_to_deg",
    # optics
    "optics",
    "FieldOptics",
    "WavefrontOptics",
    "cos4th_falloff",
    "lca_diopters",
    "lens_transmittance",
    "macular_transmittance",
    "nm_to_osa",
    "osa_to_nm",
    "sample_thibos_zernike",
    "wavefront_psf",
    "zernike_osa",
    # cone mosaic
    "mosaic",
    "ConeMosaic",
    "ConeMosaicSampling",
    "FixationalEyeMovements",
    "MosaicToImage",
    "cone_density_per_mm2",
    "RodMosaic",
    "RodSampling",
    "rod_density_per_mm2",
    "MelanopsinSampling",
    # midget retinal ganglion cells
    "rgc",
    "watson_mrgc_density",
    "watson_mrgc_spacing_deg",
    "MidgetRGCMosaic",
    "MidgetRGCLayer",
    "MidgetRGCLayerDefaults",
    # the individual observer
    "observer",
    "Observer",
    "ObserverDefaults",
    "cie2006_fundamentals",
    # photocurrent
    "photocurrent",
    "PhotocurrentLinear",
    "PhotocurrentODE",
    "PhotocurrentParams",
    # front end and augmentations
    "frontend",
    "FrontEnd",
    "FrontEndDefaults",
    "QERankChoice",
    "shift_invariance_z",
    "auto_zone_spacing",
    "ZoneSpacingChoice",
    "shift_invariant_field_deg",
    "excitation_errors",
    "ExcitationErrors",
    "augmentation",
    # the computational observer
    "psychophysics",
    "GaussianNoise",
    "GratingStimulus",
    "LinearPoissonNoise",
    "MidgetRGCResponses",
    "PhotocurrentResponses",
    "PoissonNoise",
    "ResponseModel",
    "csf",
    "dprime",
    "percent_correct_2afc",
    "threshold",
]
