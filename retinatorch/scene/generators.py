r"""Batched, seeded scene generators: uniform fields, harmonics/Gabors, slanted edges, checkerboards, dead leaves.

Patterns are intensity images ``(B, 1, H, W)`` (or ``(B, 3, H, W)`` for coloured dead leaves) in
[0, 1]. :func:`to_rgb` turns them into digital values for a display (:class:`DisplayToSpectral`),
:func:`to_radiance` into hyperspectral radiance ``(B, L, H, W)`` that enters the pipeline without
a display. Scalar parameters may be given per image as 1-D sequences/tensors of length ``B``.

Image coordinates: ``x`` grows to the right, ``y`` grows *upward*, both in degrees from the image
centre (row 0 is the top of the image); orientation 0° gives vertical bars (the luminance varies
along ``x``), 90° horizontal bars.

References:
    Lee, Mumford & Huang (2001) Int. J. Comput. Vis. 41, 35, doi:10.1023/A:1011109015675 (dead leaves).
    ISO 12233:2017 (slanted-edge resolution target).
"""

from __future__ import annotations

import math

import torch

from .. import _checks
from ..colorimetry import luminance_cd_m2
from ..datasets.cie import d65
from ..grid import pixel_centers_deg
from ..spectral import energy_to_quanta

__all__ = [
    "coordinates_deg",
    "uniform",
    "harmonic",
    "gabor",
    "slanted_edge",
    "checkerboard",
    "dead_leaves",
    "to_rgb",
    "to_radiance",
]


def _size(size) -> tuple:
    if isinstance(size, int):
        size = (size, size)
    h, w = (int(s) for s in size)
    if h < 1 or w < 1:
        raise ValueError(f"size must be positive (H, W), got {size}")
    return h, w


def _per_image(value, name: str, batch_size, dtype) -> torch.Tensor:
    t = torch.as_tensor(value, dtype=dtype).flatten()
    _checks.check_finite(t, name)
    if batch_size is not None and t.numel() == 1:
        t = t.expand(batch_size)
    return t


def _batch(params: dict, batch_size, dtype) -> tuple:
    tensors = {k: torch.as_tensor(v, dtype=dtype).flatten() for k, v in params.items()}
    sizes = {t.numel() for t in tensors.values()} - {1}
    if batch_size is not None:
        sizes.add(int(batch_size))
    if len(sizes) > 1:
        raise ValueError(
            f"per-image parameters must all have the same length B, got lengths "
            f"{ {k: t.numel() for k, t in tensors.items()} } and batch_size={batch_size}"
        )
    b = sizes.pop() if sizes else 1
    out = {}
    for k, t in tensors.items():
        _checks.check_finite(t, k)
        out[k] = t.expand(b).reshape(b, 1, 1, 1)
    return b, out


def coordinates_deg(size, pixel_size_deg: float, dtype=torch.float64) -> tuple:
    """Pixel-centre coordinates ``(x, y)``, each ``(H, W)``, in degrees from the image centre (y up)."""
    h, w = _size(size)
    px = _checks.check_positive_scalar(pixel_size_deg, "pixel_size_deg")
    xs, ys = pixel_centers_deg((h, w), px, dtype=dtype)
    y, x = torch.meshgrid(ys, xs, indexing="ij")
    return x, y


def uniform(size, *, level=0.5, batch_size: int | None = None, dtype=torch.float64) -> torch.Tensor:
    """A uniform field ``(B, 1, H, W)`` at ``level`` (per image allowed)."""
    h, w = _size(size)
    b, p = _batch({"level": level}, batch_size, dtype)
    _checks.check_range(p["level"], "level", 0.0, 1.0)
    return p["level"].expand(b, 1, h, w).clone()


def harmonic(
    size,
    *,
    pixel_size_deg: float,
    cycles_per_deg=4.0,
    orientation_deg=0.0,
    phase_deg=0.0,
    contrast=1.0,
    mean=0.5,
    gaussian_sigma_deg=None,
    batch_size: int | None = None,
    dtype=torch.float64,
) -> torch.Tensor:
    r"""A sinusoidal grating (optionally Gaussian-windowed: a Gabor), ``(B, 1, H, W)``.

    .. math:: I(x, y) = m\,\big(1 + c\,g(x, y)\cos(2\pi f (x\cos\theta + y\sin\theta) + \phi)\big),
              \quad g = \exp(-(x^2 + y^2)/(2\sigma^2))

    Args:
        size: ``(H, W)`` pixels or an int.
        pixel_size_deg: pixel pitch, degrees.
        cycles_per_deg: spatial frequency ``f``.
        orientation_deg: ``θ``; 0 = vertical bars.
        phase_deg: ``φ`` (0 = cosine phase: a bright bar at the centre).
        contrast: Michelson contrast ``c`` in [0, 1].
        mean: mean intensity ``m``; needs ``m (1 + c) <= 1``.
        gaussian_sigma_deg: Gaussian window s.d. in degrees (None: no window).
        batch_size: B when every parameter is a scalar.
    """
    x, y = coordinates_deg(size, pixel_size_deg, dtype)
    params = {
        "cycles_per_deg": cycles_per_deg,
        "orientation_deg": orientation_deg,
        "phase_deg": phase_deg,
        "contrast": contrast,
        "mean": mean,
    }
    if gaussian_sigma_deg is not None:
        params["gaussian_sigma_deg"] = gaussian_sigma_deg
    b, p = _batch(params, batch_size, dtype)
    _checks.check_range(p["contrast"], "contrast", 0.0, 1.0)
    if bool((p["mean"] * (1 + p["contrast"]) > 1 + 1e-12).any()) or bool((p["mean"] < 0).any()):
        raise ValueError(
            "mean * (1 + contrast) must lie in [0, 1] so the pattern stays in [0, 1], got "
            f"mean={p['mean'].flatten().tolist()}, contrast={p['contrast'].flatten().tolist()}"
        )
    th = torch.deg2rad(p["orientation_deg"])
    carrier = torch.cos(
        2 * math.pi * p["cycles_per_deg"] * (x * torch.cos(th) + y * torch.sin(th)) + torch.deg2rad(p["phase_deg"])
    )
    if gaussian_sigma_deg is not None:
        s = p["gaussian_sigma_deg"]
        if bool((s <= 0).any()):
            raise ValueError(f"gaussian_sigma_deg must be > 0, got {s.flatten().tolist()}")
        carrier = carrier * torch.exp(-(x**2 + y**2) / (2 * s**2))
    return (p["mean"] * (1 + p["contrast"] * carrier)).clamp(0.0, 1.0)


def gabor(size, *, pixel_size_deg: float, gaussian_sigma_deg=0.25, **kwargs) -> torch.Tensor:
    """A Gabor patch: :func:`harmonic` with a Gaussian window (``gaussian_sigma_deg`` required)."""
    return harmonic(size, pixel_size_deg=pixel_size_deg, gaussian_sigma_deg=gaussian_sigma_deg, **kwargs)


def slanted_edge(
    size, *, angle_deg=5.0, low=0.2, high=0.8, batch_size: int | None = None, dtype=torch.float64
) -> torch.Tensor:
    """A step edge through the centre, tilted ``angle_deg`` from vertical; ``low`` left, ``high`` right.

    Pixels the edge crosses get their covered fraction (area sampling), so the edge is not aliased.
    """
    h, w = _size(size)
    x, y = coordinates_deg((h, w), 1.0, dtype)  # in pixels
    b, p = _batch({"angle_deg": angle_deg, "low": low, "high": high}, batch_size, dtype)
    _checks.check_range(p["low"], "low", 0.0, 1.0)
    _checks.check_range(p["high"], "high", 0.0, 1.0)
    th = torch.deg2rad(p["angle_deg"])
    # signed distance (pixels) from the edge line through the centre, normal (cos th, -sin th)
    d = x * torch.cos(th) - y * torch.sin(th)
    half = 0.5 * (torch.cos(th).abs() + torch.sin(th).abs())  # half-width of a pixel along the normal
    frac = ((d + half) / (2 * half)).clamp(0.0, 1.0)
    return p["low"] + (p["high"] - p["low"]) * frac


def checkerboard(
    size, *, check_size_px: int = 8, low=0.0, high=1.0, batch_size: int | None = None, dtype=torch.float64
) -> torch.Tensor:
    """A checkerboard of ``check_size_px`` squares, top-left check ``high``."""
    h, w = _size(size)
    n = int(check_size_px)
    if n < 1:
        raise ValueError(f"check_size_px must be >= 1, got {check_size_px}")
    b, p = _batch({"low": low, "high": high}, batch_size, dtype)
    _checks.check_range(p["low"], "low", 0.0, 1.0)
    _checks.check_range(p["high"], "high", 0.0, 1.0)
    rows = torch.arange(h)[:, None] // n
    cols = torch.arange(w)[None, :] // n
    even = ((rows + cols) % 2 == 0).to(dtype)
    return p["low"] + (p["high"] - p["low"]) * even


def dead_leaves(
    size,
    *,
    batch_size: int = 1,
    n_disks: int = 300,
    radius_px=(2.0, 64.0),
    exponent: float = 3.0,
    color: bool = True,
    generator: torch.Generator | None = None,
    dtype=torch.float64,
) -> torch.Tensor:
    """Dead-leaves images: occluding disks with power-law radii ``p(r) ∝ r^-exponent``.

    Disks are dropped front to back order-free (later disks cover earlier ones); the background is
    the first disk's value. Returns ``(B, 3, H, W)`` (``color=True``, uniform random RGB per disk)
    or ``(B, 1, H, W)``, in [0, 1]. Deterministic for a seeded ``generator``.
    """
    h, w = _size(size)
    r0, r1 = (float(r) for r in radius_px)
    if not 0 < r0 < r1:
        raise ValueError(f"radius_px must be (rmin, rmax) with 0 < rmin < rmax, got {radius_px}")
    if exponent == 1.0:
        raise ValueError("exponent must differ from 1")
    g = generator
    c = 3 if color else 1
    u = torch.rand(batch_size, n_disks, generator=g, dtype=dtype)
    # inverse CDF of p(r) ∝ r^-a on [r0, r1]
    a1 = 1.0 - exponent
    radius = (r0**a1 + u * (r1**a1 - r0**a1)) ** (1.0 / a1)
    cy = torch.rand(batch_size, n_disks, generator=g, dtype=dtype) * h
    cx = torch.rand(batch_size, n_disks, generator=g, dtype=dtype) * w
    value = torch.rand(batch_size, n_disks, c, generator=g, dtype=dtype)
    yy = torch.arange(h, dtype=dtype)[:, None] + 0.5
    xx = torch.arange(w, dtype=dtype)[None, :] + 0.5
    img = value[:, 0, :, None, None].expand(batch_size, c, h, w).clone()
    for k in range(1, n_disks):
        inside = (yy - cy[:, k, None, None]) ** 2 + (xx - cx[:, k, None, None]) ** 2 <= radius[
            :, k, None, None
        ] ** 2  # (B, H, W)
        img = torch.where(inside[:, None], value[:, k, :, None, None], img)
    return img


def to_rgb(pattern: torch.Tensor, color=(1.0, 1.0, 1.0)) -> torch.Tensor:
    """Intensity pattern ``(B, 1, H, W)`` -> digital RGB ``(B, 3, H, W)`` = pattern × ``color`` (each in [0, 1])."""
    _checks.check_tensor(pattern, "pattern")
    _checks.check_ndim(pattern, "pattern", 4, "(B, 1, H, W)")
    if pattern.shape[1] != 1:
        raise ValueError(f"pattern must have 1 channel, got shape {tuple(pattern.shape)}")
    col = torch.as_tensor(color, dtype=pattern.dtype, device=pattern.device).flatten()
    if col.numel() not in (1, 3):
        raise ValueError(f"color must have 1 or 3 entries, got {col.numel()}")
    _checks.check_range(col, "color", 0.0, 1.0)
    return pattern * col.expand(3).reshape(1, 3, 1, 1)


def to_radiance(
    pattern: torch.Tensor, wavelengths_nm, *, spectrum_w=None, mean_luminance_cd_m2: float = 100.0
) -> torch.Tensor:
    r"""Intensity pattern ``(B, 1, H, W)`` -> hyperspectral radiance ``(B, L, H, W)``, photons/(s·sr·m²·nm).

    Each pixel's spectrum is ``pattern(x) · s(λ)``, with ``s`` the relative spectral power
    ``spectrum_w`` (energy units, default CIE D65) scaled so that each image's mean luminance is
    ``mean_luminance_cd_m2``.
    """
    _checks.check_tensor(pattern, "pattern")
    _checks.check_ndim(pattern, "pattern", 4, "(B, 1, H, W)")
    if pattern.shape[1] != 1:
        raise ValueError(f"pattern must have 1 channel, got shape {tuple(pattern.shape)}")
    _checks.check_finite(pattern, "pattern")
    _checks.check_nonnegative(pattern, "pattern")
    wl = _checks.as_tensor(wavelengths_nm, "wavelengths_nm", dtype=torch.float64)
    target = _checks.check_positive_scalar(mean_luminance_cd_m2, "mean_luminance_cd_m2")
    s = d65(wl) if spectrum_w is None else _checks.as_tensor(spectrum_w, "spectrum_w", dtype=torch.float64)
    if s.shape != wl.shape:
        raise ValueError(f"spectrum_w must have shape {tuple(wl.shape)}, got {tuple(s.shape)}")
    _checks.check_nonnegative(s, "spectrum_w")
    q = energy_to_quanta(s, wl, dim=0)
    y_unit = float(luminance_cd_m2(q, wl, dim=0))
    if y_unit <= 0:
        raise ValueError("spectrum_w has zero luminance on wavelengths_nm")
    mean_pattern = pattern.mean(dim=(1, 2, 3))
    if bool((mean_pattern <= 0).any()):
        raise ValueError("pattern images with zero mean cannot be scaled to mean_luminance_cd_m2")
    scale = target / (y_unit * mean_pattern)  # (B,)
    qs = q.to(dtype=pattern.dtype, device=pattern.device)
    return pattern * qs.reshape(1, -1, 1, 1) * scale.reshape(-1, 1, 1, 1)
