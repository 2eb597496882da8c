r"""Zernike polynomials in the OSA/ANSI standard (single index ``j`` from 0, unit RMS over the unit disk).

.. math::

    Z_j(\rho, \theta) = N_n^m\, R_n^{|m|}(\rho) \times
        \begin{cases} \cos(m\theta) & m \ge 0 \\ \sin(|m|\theta) & m < 0 \end{cases},
    \qquad N_n^m = \sqrt{\frac{2(n+1)}{1 + \delta_{m0}}}

    R_n^{m}(\rho) = \sum_{k=0}^{(n-m)/2} \frac{(-1)^k (n-k)!}{k!\,(\tfrac{n+m}{2}-k)!\,(\tfrac{n-m}{2}-k)!}\,\rho^{n-2k}

with :math:`j = (n(n+2) + m)/2`. So ``j = 4`` is defocus :math:`\sqrt3(2\rho^2-1)`, ``j = 3`` oblique
astigmatism :math:`\sqrt6\rho^2\sin2\theta`, ``j = 5`` vertical astigmatism :math:`\sqrt6\rho^2\cos2\theta`.

References:
    Thibos, Applegate, Schwiegerling & Webb (2002) Standards for reporting the optical aberrations
    of eyes. J. Refract. Surg. 18, S652, doi:10.3928/1081-597X-20020901-30 (ANSI Z80.28).
"""

from __future__ import annotations

import math

import torch

from .. import _checks

__all__ = ["osa_to_nm", "nm_to_osa", "zernike_osa", "zernike_radial"]


def osa_to_nm(j: int) -> tuple:
    """OSA/ANSI single index ``j`` -> (radial order ``n``, azimuthal frequency ``m``)."""
    if isinstance(j, bool) or not float(j).is_integer() or int(j) < 0:
        raise ValueError(f"j must be a non-negative integer, got {j!r}")
    j = int(j)
    n = int(math.ceil((-3 + math.sqrt(9 + 8 * j)) / 2))
    m = 2 * j - n * (n + 2)
    return n, m


def nm_to_osa(n: int, m: int) -> int:
    """(``n``, ``m``) -> OSA/ANSI index ``j = (n(n+2) + m)/2``; needs ``|m| <= n`` and ``n - m`` even."""
    n, m = int(n), int(m)
    if n < 0 or abs(m) > n or (n - m) % 2:
        raise ValueError(f"(n, m) must satisfy n >= 0, |m| <= n, n - m even; got ({n}, {m})")
    return (n * (n + 2) + m) // 2


def zernike_radial(n: int, m: int, rho: torch.Tensor) -> torch.Tensor:
    """Radial polynomial :math:`R_n^{|m|}(\\rho)` (unnormalised), same dtype as ``rho``."""
    m = abs(int(m))
    out = torch.zeros_like(rho)
    for k in range((n - m) // 2 + 1):
        c = (
            (-1) ** k
            * math.factorial(n - k)
            / (math.factorial(k) * math.factorial((n + m) // 2 - k) * math.factorial((n - m) // 2 - k))
        )
        out = out + c * rho ** (n - 2 * k)
    return out


def zernike_osa(j, rho, theta) -> torch.Tensor:
    """OSA/ANSI Zernike polynomial ``Z_j`` (unit RMS on the unit disk) at polar coordinates.

    Args:
        j: single index (int).
        rho: normalised radius (tensor; values beyond 1 are evaluated, not masked).
        theta: azimuth in radians, counter-clockwise from the +x axis.

    Returns:
        Tensor of ``rho``'s broadcast shape and floating dtype.
    """
    n, m = osa_to_nm(j)
    rho = _checks.as_tensor(rho, "rho")
    theta = _checks.as_tensor(theta, "theta")
    if not rho.is_floating_point():
        rho = rho.to(torch.float64)
    theta = theta.to(rho.dtype)
    norm = math.sqrt(2 * (n + 1) / (1 + (m == 0)))
    radial = zernike_radial(n, m, rho)
    if m > 0:
        ang = torch.cos(m * theta)
    elif m < 0:
        ang = torch.sin(-m * theta)
    else:
        ang = torch.ones_like(theta)
    return norm * radial * ang
