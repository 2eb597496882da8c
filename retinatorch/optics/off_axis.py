r"""Off-axis irradiance falloff (relative illumination) of shift-invariant optics: ISETBio's ``cos4th``.

A uniform radiance field gives an irradiance that falls off away from the optical axis. ISETBio's
shift-invariant ``oiCompute`` applies it to every optics by default (``opticsCreate`` sets
``offAxisMethod = 'cos4th'``; ``opticsSICompute`` calls ``opticsCos4th`` after ``oiCalculateIrradiance`` and
*before* the OTF, so the factor multiplies the irradiance per pixel and is then blurred with it). The factor
for a pixel whose chief ray makes the angle :math:`\varphi` with the axis is ISETCam/ISETBio ``cos4th.m``:

* a distant image (image distance :math:`d > 10\times` the image diagonal):

  .. math:: R(\varphi) = \left(\frac{d}{\sqrt{d^2 + r^2}}\right)^4 = \cos^4\varphi, \qquad r = d\tan\varphi;

* otherwise (a large image), with :math:`\sin\theta = 1/(1 + 4 N^2 (1 + |m|)^2)` (``fNumber``
  :math:`N` = focal length / pupil, magnification :math:`m`; ISETBio writes ``1 - m`` with its negative
  magnification) and :math:`p = \tan\varphi`, :math:`t = \tan\theta`:

  .. math:: R(\varphi) = \frac{1}{2\sin^2\theta}\left(1 - \frac{1 - t^2 + p^2}
            {\sqrt{p^4 + 2p^2(1 - t^2) + 1/\cos^4\theta}}\right)
            = \frac{2}{\cos^2\theta\,\sqrt{B}\,(\sqrt{B} + A)},

  :math:`A = 1 - t^2 + p^2`, :math:`B = p^4 + 2p^2(1 - t^2) + 1/\cos^4\theta`. The right-hand form is the
  same expression without its cancellation (:math:`B - A^2 = 4t^2`): exact in float64 where the left-hand
  one loses ~1e-12. Both branches give 1 on the axis and agree to < 1e-4 for human pupils (< 8 mm) out to 40°.

Here the image distance is the focal length (ISETBio's ``opticsGet(optics, 'image distance')`` for a
source at infinity), the image diagonal is ISETBio's ``oiGet(oi, 'diagonal')`` (width
:math:`2d\tan(W a/2)`, height the width times ``H/W``), and pixel ``(i, j)`` of an image centred on
``image_center_deg`` with pitch ``a``, at the visual-field position

.. math:: (x_j, y_i) = \texttt{image\_center\_deg} + \big((j - \tfrac{W-1}{2})\,a,\ (\tfrac{H-1}{2} - i)\,a\big)

(degrees from the fovea, the optical axis; row 0 at the top, as :class:`~retinatorch.mosaic.ConeMosaicSampling`
places pixels), sits at :math:`(d\tan x_j, d\tan y_i)` on the image plane:
:math:`\tan^2\varphi_{ij} = \tan^2 x_j + \tan^2 y_i`. On a meridian :math:`\varphi` is the eccentricity:
:math:`R \approx 0.94` at 10° and :math:`0.78` at 20°.

Port notes (where this differs from ISETBio):

* ISETBio takes the axis at the optical image's own centre (its ``oiGet(oi, 'spatialsupport')`` is centred
  on the image), so an ISETBio image of a mosaic at 10° has no falloff at its centre; here the image's true
  field position counts. With ``image_center_deg = (0, 0)`` the two agree.
* ISETBio spaces its pixels uniformly on the image plane (positions linear in ``j``, reaching
  :math:`d\tan(\mathrm{fov}/2)` at the edges), where the images here are sampled uniformly in angle
  (:math:`d\tan x_j`). For a centred image the two agree at the centre, the edges and the corners, and in
  between to :math:`O(\mathrm{fov}^4)`: the factors differ by < 1e-7 on a 2° image, < 2e-6 on a 4° one and
  < 1e-2 on a 40° one.

References:
    ISETCam ``opticalimage/optics/cos4th.m``, ``opticsCos4th.m``, ``opticsSICompute.m``
    (github.com/ISET/isetcam; in isetbio/isetbio before May 2023, ``isettools/opticalimage/optics/``,
    commit 7e1e176f8c097bd113f1d866a57f22b04d4670f9).
    Slater (1951) Photographic Systems for Engineers; Kingslake (1965) Applied Optics and Optical
    Engineering, vol. 2 (the cos⁴ law of relative illumination).
"""

from __future__ import annotations

import math

import torch

from .. import _checks
from ..grid import pixel_centers_deg

__all__ = ["cos4th_falloff"]

#: ISETBio's switch between the two expressions: the distant one when the image distance exceeds this many image
#: diagonals (``cos4th.m``).
DISTANT_IMAGE_DIAGONALS = 10.0


def cos4th_falloff(
    image_size,
    *,
    pixel_size_deg: float,
    focal_length_mm: float,
    pupil_diameter_mm,
    image_center_deg=(0.0, 0.0),
    magnification: float = 0.0,
    dtype: torch.dtype = torch.float64,
    device=None,
) -> torch.Tensor:
    r"""The off-axis irradiance factor of every pixel of an image (module docstring): ISETBio's ``cos4th``.

    Args:
        image_size: ``(H, W)`` pixels.
        pixel_size_deg: pixel pitch, degrees.
        focal_length_mm: the optics' focal length (the image distance for a distant source), mm.
        pupil_diameter_mm: pupil diameter, mm (the f-number is focal length / pupil): a number, or a ``(B,)``
            tensor for one factor per image (it enters the large-image expression only).
        image_center_deg: ``(x, y)`` visual-field position of the image centre, degrees from the fovea.
        magnification: ``|m|`` (0 for a distant scene).
        dtype, device: of the result (computed in float64).

    Returns:
        ``(H, W)`` (or ``(B, H, W)`` for a tensor of pupils) factors in (0, 1], 1 on the axis.

    Raises:
        ValueError: a bad size, pitch, focal length or pupil, or a pixel at 90° or more from the axis.

    Example:
        >>> f = cos4th_falloff((1, 3), pixel_size_deg=10.0, focal_length_mm=17.1883, pupil_diameter_mm=3.0)
        >>> [round(v, 4) for v in f[0].tolist()]  # at -10, 0, 10 deg
        [0.9406, 1.0, 0.9406]
    """
    h, w = _checks.check_size2(image_size, "image_size")
    a = _checks.check_positive_scalar(pixel_size_deg, "pixel_size_deg")
    f = _checks.check_positive_scalar(focal_length_mm, "focal_length_mm")
    cx, cy = _checks.check_point2(image_center_deg, "image_center_deg")
    m = float(magnification)
    if not (math.isfinite(m) and m >= 0):
        raise ValueError(f"magnification must be a finite |m| >= 0, got {magnification!r}")
    if (torch.is_tensor(pupil_diameter_mm) and pupil_diameter_mm.numel() != 1) or (
        not torch.is_tensor(pupil_diameter_mm) and not isinstance(pupil_diameter_mm, (int, float))
    ):
        pupils = _checks.as_tensor(pupil_diameter_mm, "pupil_diameter_mm", dtype=torch.float64).reshape(-1)
        batched = True
    else:
        pupils = torch.tensor([float(pupil_diameter_mm)], dtype=torch.float64)
        batched = False
    pupils = pupils.to(device="cpu", dtype=torch.float64)
    if not bool((torch.isfinite(pupils) & (pupils > 0)).all()):
        raise ValueError(f"pupil_diameter_mm must be finite and > 0 (mm), got {pupils.tolist()}")
    x, y = pixel_centers_deg((h, w), a, (cx, cy))
    reach = max(float(x.abs().max()), float(y.abs().max()))
    if reach >= 90.0:
        raise ValueError(
            f"the image reaches {reach:.4g} deg from the optical axis (image_center_deg={image_center_deg}, "
            f"{h}x{w} pixels of {a:g} deg): the off-axis falloff needs every pixel within 90 deg"
        )
    # tan² of the field angle: r² / d² with the pixel at (d tan x, d tan y) on the image plane
    p2 = torch.tan(torch.deg2rad(x))[None, :] ** 2 + torch.tan(torch.deg2rad(y))[:, None] ** 2  # (H, W)
    width = 2 * f * math.tan(math.radians(w * a / 2))  # ISETBio oiGet(oi, 'width') at the image distance f
    diagonal = width * math.hypot(1.0, h / w)  # oiGet(oi, 'diagonal'): height = width / W · H
    if f > DISTANT_IMAGE_DIAGONALS * diagonal:
        out = (1.0 / (1.0 + p2)) ** 2  # (d / sqrt(d² + r²))⁴, r = d tan φ
        out = out.expand(pupils.numel(), h, w)
    else:
        n = f / pupils  # f-number per pupil
        s = 1.0 / (1.0 + 4.0 * (n * (1.0 + m)) ** 2)  # ISETBio's "sin_theta"
        c2 = 1.0 - s**2  # cos²θ
        t2 = s**2 / c2  # tan²θ
        c2, t2 = c2[:, None, None], t2[:, None, None]
        big_a = 1.0 - t2 + p2
        root_b = torch.sqrt(p2**2 + 2.0 * p2 * (1.0 - t2) + 1.0 / c2**2)
        out = 2.0 / (c2 * root_b * (root_b + big_a))
    out = out if batched else out[0]
    return out.to(dtype=dtype, device=device)
