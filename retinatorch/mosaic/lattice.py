r"""Cone mosaic generation: a near-hexagonal lattice whose local density follows Curcio et al. (1990).

Algorithm (ISETBio's ``coneMosaicHex`` idea, made fast):

1. a hexagonal lattice at the highest density in the region;
2. each point kept where a quasi-random threshold (the R2 low-discrepancy sequence over lattice
   indices, offset by the seed) lies below :math:`\rho(x)/\rho_\max` (density in cones/deg², see
   :mod:`retinatorch.mosaic.density`): counts follow the density surface, with fewer clumps than
   independent coin flips;
3. a few relaxation steps: every cone is pushed away from each of its 6 nearest neighbours closer
   than the local hexagonal spacing :math:`s = \sqrt{2/(\sqrt3\rho)}` (the repulsive half of
   distmesh's spring force), which restores a near-hexagonal packing in seconds instead of hours.
   All of this runs on a region padded by 3 spacings, then cropped, so the borders are not denser;
4. types: S cones semi-regular (a hard-core selection with exclusion radius 1.4 s, then thinned to
   the requested fraction), none within ``tritanopic_radius_deg`` of the fovea; the rest L or M at
   random in the requested ratio.

Per cone: ``spacing_um`` is the hexagonal spacing of the local density in retinal µm (the Watson
map's radial magnification), and ``aperture_diameter_um = 0.79 × spacing_um`` (ISETBio's
cone-aperture-to-spacing ratio). Positions are visual-field degrees (x right, y up); eccentricity
is measured from the fovea at (0, 0).

References:
    Curcio et al. (1990) doi:10.1002/cne.902920402; Persson & Strang (2004) A simple mesh generator
    in MATLAB, SIAM Rev. 46, 329, doi:10.1137/S0036144503429121 (distmesh); Cottaris et al. (2019)
    A computational-observer model of spatial contrast sensitivity, J. Vis. 19(4):8, doi:10.1167/19.4.8.
"""

from __future__ import annotations

import json
import math
import numbers
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from .. import _checks, diskcache
from ..datasets._io import open_saved_npz
from ..grid import pixel_centers_deg
from ..memory import check_memory
from .density import cone_density_per_deg2, hex_spacing, mm_per_deg

__all__ = ["ConeMosaic", "ConeMosaicDefaults", "L_CONE", "M_CONE", "S_CONE"]

L_CONE, M_CONE, S_CONE = 0, 1, 2


@dataclass(frozen=True)
class ConeMosaicDefaults:
    """Every default of :meth:`ConeMosaic.generate`, in one place."""

    center_deg: tuple = (0.0, 0.0)
    eye: str = "right"
    lms_density: tuple = (0.6, 0.3, 0.1)
    tritanopic_radius_deg: float = 0.15
    seed: int = 0
    relaxation_iterations: int | None = None  # None: 20, fewer (down to 8) above 100k cones
    aperture_to_spacing: float = 0.79
    s_exclusion_factor: float = 1.4
    max_cones: int = 2_000_000


DEFAULTS = ConeMosaicDefaults()
#: Peak memory of :meth:`ConeMosaic.generate` per lattice point and per kept cone (bytes; upper bounds of
#: tracemalloc peaks on 2x2..20x4 deg mosaics at 0..15 deg, whose measured costs were <= 84 and <= 373 B).
LATTICE_BYTES_PER_POINT = 150
#: The version of the generation algorithm, part of the on-disk cache key (:mod:`retinatorch.diskcache`): bump it,
#: and the release version with it, when a seed's mosaic changes.
MOSAIC_ALGORITHM_VERSION = 1
#: The largest eccentricity of a mosaic centre (deg): the density model's range (Curcio et al. 1990 to ~100 deg).
MAX_ECCENTRICITY_DEG = 100.0
RELAXATION_BYTES_PER_CONE = 1300


_R2 = 1.32471795724474602596  # plastic number: R2 sequence α = (1/g, 1/g²)


def _hex_lattice(x0, x1, y0, y1, s, offset):
    """Hexagonal lattice points covering the box, and an R2 quasi-random threshold in [0, 1) for each."""
    dy = s * math.sqrt(3) / 2
    ys = np.arange(y0 - dy, y1 + dy, dy)
    xs = np.arange(x0 - s, x1 + s, s)
    rows, cols = np.meshgrid(np.arange(ys.size), np.arange(xs.size), indexing="ij")
    X = xs[None, :] + (rows % 2) * (s / 2)
    Y = np.broadcast_to(ys[:, None], X.shape)
    threshold = np.mod(rows / _R2 + cols / _R2**2 + offset, 1.0)
    return np.stack([X.ravel(), Y.ravel()], 1), threshold.ravel()


def _check_count(value, name: str, alternative: str = "") -> int:
    """An integer >= 0 (Python or NumPy; not a bool): TypeError or ValueError naming ``name`` otherwise."""
    expected = f"an integer >= 0{' ' + alternative if alternative else ''}"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be {expected}, got {value!r} ({type(value).__name__})")
    if value < 0:
        raise ValueError(f"{name} must be {expected}, got {value!r}")
    return int(value)


def _relax(pos, spacing_fn, bounds, iterations, step=0.5):
    from scipy.spatial import cKDTree

    x0, x1, y0, y1 = bounds
    for _ in range(int(iterations)):
        if pos.shape[0] < 8:
            break
        tree = cKDTree(pos)
        d, idx = tree.query(pos, k=7)
        d, idx = d[:, 1:], idx[:, 1:]
        s = spacing_fn(pos)
        h = 0.5 * (s[:, None] + s[idx])
        push = np.clip(h - d, 0.0, None) / np.maximum(d, 1e-12)
        move = (push[..., None] * (pos[:, None, :] - pos[idx])).sum(1) * (step / 2)
        pos = pos + move
        pos[:, 0] = np.clip(pos[:, 0], x0, x1)
        pos[:, 1] = np.clip(pos[:, 1], y0, y1)
    return pos


@dataclass(frozen=True, eq=False)
class ConeMosaic:
    """A cone mosaic: per-cone tensors (float64 / int64) plus its generation metadata.

    Attributes:
        positions_deg: ``(N, 2)`` visual-field positions (x right, y up), degrees.
        cone_types: ``(N,)`` int64, 0 = L, 1 = M, 2 = S.
        aperture_diameter_um: ``(N,)`` inner-segment aperture diameter, µm.
        spacing_um: ``(N,)`` local cone spacing, µm.
        eccentricity_deg: ``(N,)`` distance from the fovea, degrees.
        size_deg, center_deg, eye, seed, lms_density, tritanopic_radius_deg: how it was made.
    """

    positions_deg: torch.Tensor
    cone_types: torch.Tensor
    aperture_diameter_um: torch.Tensor
    spacing_um: torch.Tensor
    eccentricity_deg: torch.Tensor
    size_deg: tuple = (1.0, 1.0)
    center_deg: tuple = (0.0, 0.0)
    eye: str = "right"
    seed: int = 0
    lms_density: tuple = (0.6, 0.3, 0.1)
    tritanopic_radius_deg: float = 0.15
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        n = self.positions_deg.shape[0]
        if self.positions_deg.shape != (n, 2):
            raise ValueError(f"positions_deg must have shape (N, 2), got {tuple(self.positions_deg.shape)}")
        for name in ("cone_types", "aperture_diameter_um", "spacing_um", "eccentricity_deg"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"{name} must have shape ({n},), got {tuple(getattr(self, name).shape)}")
        if n and (int(self.cone_types.min()) < 0 or int(self.cone_types.max()) > 2):
            raise ValueError("cone_types must hold 0 (L), 1 (M) or 2 (S)")
        for name in ("positions_deg", "eccentricity_deg", "spacing_um", "aperture_diameter_um"):
            t = getattr(self, name)
            if n and not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} must be finite, got {int((~torch.isfinite(t)).sum())} non-finite values")
        for name in ("spacing_um", "aperture_diameter_um"):
            if n and float(getattr(self, name).min()) <= 0:
                raise ValueError(f"{name} must be > 0, got minimum {float(getattr(self, name).min()):.6g}")

    def __len__(self):
        return self.positions_deg.shape[0]

    @property
    def n_cones(self) -> int:
        return len(self)

    def type_counts(self) -> tuple:
        return tuple(int((self.cone_types == k).sum()) for k in range(3))

    # ------------------------------------------------------------------ generation
    @classmethod
    def generate(
        cls,
        *,
        size_deg,
        center_deg=DEFAULTS.center_deg,
        eye: str = DEFAULTS.eye,
        lms_density=DEFAULTS.lms_density,
        tritanopic_radius_deg: float = DEFAULTS.tritanopic_radius_deg,
        seed: int = DEFAULTS.seed,
        relaxation_iterations: int = DEFAULTS.relaxation_iterations,
        aperture_to_spacing: float = DEFAULTS.aperture_to_spacing,
        max_cones: int = DEFAULTS.max_cones,
    ) -> ConeMosaic:
        """Generate a mosaic (module docstring). Deterministic for a ``seed``.

        Args:
            size_deg: width and height (or one number), degrees; finite and > 0.
            center_deg: visual-field centre (x, y), degrees.
            eye: ``"right"`` or ``"left"``.
            lms_density: relative L, M, S proportions: three finite numbers >= 0 with a sum > 0 (normalised).
            tritanopic_radius_deg: no S cones within this distance of the fovea.
            seed: random seed, an integer >= 0.
            relaxation_iterations: relaxation steps, an integer >= 0 (0 keeps the thinned lattice) or None
                (20, fewer down to 8 above 100k cones).
            aperture_to_spacing: aperture diameter / spacing, finite and > 0.
            max_cones: refuse larger mosaics (memory guard).
        """
        _checks.check_choice(eye, "eye", ("right", "left"))
        if np.ndim(size_deg) == 0:
            size_deg = (size_deg, size_deg)
        if np.ndim(size_deg) != 1 or len(size_deg) != 2:
            raise ValueError(f"size_deg must be one number or (width, height), got {size_deg!r}")
        w, h = (float(v) for v in size_deg)
        if not all(math.isfinite(v) and v > 0 for v in (w, h)):
            raise ValueError(f"size_deg must be finite and > 0 (degrees), got {size_deg!r}")
        cx, cy = _checks.check_point2(center_deg, "center_deg")
        if math.hypot(cx, cy) > MAX_ECCENTRICITY_DEG:
            raise ValueError(
                f"center_deg must lie within {MAX_ECCENTRICITY_DEG} deg of the fovea (the density model's range), "
                f"got {center_deg!r}"
            )
        tritanopic_radius_deg = float(tritanopic_radius_deg)
        if not (math.isfinite(tritanopic_radius_deg) and tritanopic_radius_deg >= 0):
            raise ValueError(f"tritanopic_radius_deg must be finite and >= 0, got {tritanopic_radius_deg!r}")
        max_cones = _check_count(max_cones, "max_cones")
        lms = np.asarray(lms_density, dtype=np.float64)
        if lms.shape != (3,) or not np.all(np.isfinite(lms)) or np.any(lms < 0) or lms.sum() <= 0:
            raise ValueError(
                f"lms_density must be three finite non-negative proportions with a sum > 0, got {lms_density!r}"
            )
        lms = lms / lms.sum()
        seed = _check_count(seed, "seed")
        if relaxation_iterations is not None:
            relaxation_iterations = _check_count(relaxation_iterations, "relaxation_iterations", "or None")
        aperture_to_spacing = _checks.check_positive_scalar(aperture_to_spacing, "aperture_to_spacing")
        inputs = dict(
            algorithm=MOSAIC_ALGORITHM_VERSION,
            size_deg=(w, h),
            center_deg=(cx, cy),
            eye=eye,
            lms_density=lms.tolist(),
            tritanopic_radius_deg=float(tritanopic_radius_deg),
            seed=seed,
            relaxation_iterations=relaxation_iterations,
            aperture_to_spacing=aperture_to_spacing,
            max_cones=int(max_cones),
        )

        def build():
            rng = np.random.default_rng(seed)
            x0, x1, y0, y1 = cx - w / 2, cx + w / 2, cy - h / 2, cy + h / 2

            def density(p):
                return cone_density_per_deg2(p[:, 0], p[:, 1], eye)

            def spacing(p):
                return hex_spacing(density(p))

            gx, gy = np.meshgrid(np.linspace(x0, x1, 65), np.linspace(y0, y1, 65))
            probe = np.stack([gx.ravel(), gy.ravel()], 1)
            pad = 3 * float(spacing(probe).max())
            px0, px1, py0, py1 = x0 - pad, x1 + pad, y0 - pad, y1 + pad
            gx, gy = np.meshgrid(np.linspace(px0, px1, 65), np.linspace(py0, py1, 65))
            probe = np.stack([gx.ravel(), gy.ravel()], 1)
            probe = np.concatenate([probe, [[min(max(0.0, px0), px1), min(max(0.0, py0), py1)]]])
            rho = density(probe)
            rho_max = float(rho.max())
            expected = float(rho.mean()) * (px1 - px0) * (py1 - py0)
            if expected > max_cones:
                raise ValueError(f"the mosaic would hold about {expected:.3g} cones > max_cones={max_cones}")
            s_min = float(hex_spacing(rho_max))
            # the lattice is built at the region's peak density and thinned: its size, not the cones', bounds the
            # memory (a 60x60 deg request at (20, 0) deg under max_cones built 65 million points, issue #14)
            dy = s_min * math.sqrt(3) / 2
            n_lattice = ((px1 - px0) / s_min + 3) * ((py1 - py0) / dy + 3)
            check_memory(
                LATTICE_BYTES_PER_POINT * n_lattice + RELAXATION_BYTES_PER_CONE * expected,
                f"ConeMosaic.generate (a lattice of {n_lattice:.3g} points at the peak density "
                f"{rho_max:.3g} cones/deg², thinned to about {expected:.3g} cones)",
                "generate a smaller region, or one farther from the fovea, or split it into tiles",
            )
            lattice, threshold = _hex_lattice(px0, px1, py0, py1, s_min, rng.random())
            keep = threshold < density(lattice) / rho_max
            pos = lattice[keep] + rng.normal(scale=0.05 * s_min, size=(int(keep.sum()), 2))
            iterations = relaxation_iterations
            if iterations is None:
                iterations = int(min(20, max(8, 2e6 / max(pos.shape[0], 1))))
            pos = _relax(pos, spacing, (px0, px1, py0, py1), iterations)
            inside = (pos[:, 0] >= x0) & (pos[:, 0] <= x1) & (pos[:, 1] >= y0) & (pos[:, 1] <= y1)
            pos = pos[inside]
            # sort by position (row-major) so sparse sampling touches memory in order
            order = np.lexsort((pos[:, 0], -np.round(pos[:, 1] / s_min)))
            pos = pos[order]
            types = cls._assign_types(pos, spacing(pos), lms, tritanopic_radius_deg, rng)
            ecc = np.hypot(pos[:, 0], pos[:, 1])
            spacing_um = spacing(pos) * mm_per_deg(ecc) * 1e3
            return {
                "positions_deg": torch.as_tensor(pos),
                "cone_types": torch.as_tensor(types, dtype=torch.int64),
                "aperture_diameter_um": torch.as_tensor(aperture_to_spacing * spacing_um),
                "spacing_um": torch.as_tensor(spacing_um),
                "eccentricity_deg": torch.as_tensor(ecc),
            }

        # deterministic for its arguments: kept on disk (retinatorch.diskcache), so a second build is fast
        v = diskcache.cached("mosaic", inputs, build)
        return cls(
            positions_deg=v["positions_deg"],
            cone_types=v["cone_types"],
            aperture_diameter_um=v["aperture_diameter_um"],
            spacing_um=v["spacing_um"],
            eccentricity_deg=v["eccentricity_deg"],
            size_deg=(w, h),
            center_deg=(cx, cy),
            eye=eye,
            seed=seed,
            lms_density=tuple(lms.tolist()),
            tritanopic_radius_deg=float(tritanopic_radius_deg),
        )

    @staticmethod
    def _assign_types(pos, s, lms, tritanopic_radius_deg, rng, exclusion=DEFAULTS.s_exclusion_factor):
        from scipy.spatial import cKDTree

        n = pos.shape[0]
        types = np.where(rng.random(n) < lms[0] / max(lms[0] + lms[1], 1e-300), L_CONE, M_CONE)
        eligible = np.hypot(pos[:, 0], pos[:, 1]) > tritanopic_radius_deg
        n_s = int(round(lms[2] * n))
        if n_s == 0 or not eligible.any():
            return types
        # hard-core (Matérn II) candidates: a cone is a candidate if no cone within 1.4 s has a lower mark
        marks = rng.random(n)
        marks[~eligible] = np.inf
        tree = cKDTree(pos)
        radius = exclusion * s
        pairs = tree.query_pairs(float(radius.max()), output_type="ndarray")
        if pairs.size:
            d = np.hypot(*(pos[pairs[:, 0]] - pos[pairs[:, 1]]).T)
            close = d < 0.5 * (radius[pairs[:, 0]] + radius[pairs[:, 1]])
            pairs = pairs[close]
        beaten = np.zeros(n, dtype=bool)
        if pairs.size:
            a, b = pairs[:, 0], pairs[:, 1]
            beaten[a[marks[b] < marks[a]]] = True
            beaten[b[marks[a] < marks[b]]] = True
        candidates = np.nonzero(eligible & ~beaten)[0]
        if candidates.size >= n_s:
            chosen = rng.choice(candidates, size=n_s, replace=False)
        else:  # a sparse region: fill the rest at random among eligible cones
            rest = np.setdiff1d(np.nonzero(eligible)[0], candidates)
            extra = rng.choice(rest, size=min(n_s - candidates.size, rest.size), replace=False)
            chosen = np.concatenate([candidates, extra])
        types[chosen] = S_CONE
        return types

    # ------------------------------------------------------------------ I/O
    def save(self, path) -> Path:
        """Write the mosaic to a ``.npz`` file (tensors, metadata and ``extra``); returns the path written.

        NumPy appends ``.npz`` to a path without it (``"m"`` writes ``m.npz``); :meth:`load` accepts either.
        ``extra`` is stored as JSON (no pickles in the file): it must hold JSON-serialisable values, and tuples
        in it come back as lists.
        """
        try:
            extra_json = json.dumps(self.extra, allow_nan=True)
        except (TypeError, ValueError) as e:
            raise TypeError(
                f"extra must hold JSON-serialisable values (numbers, strings, lists, dicts), got {e}"
            ) from e
        path = Path(path)
        if not str(path).endswith(".npz"):
            path = Path(str(path) + ".npz")
        tensors = {
            f.name: getattr(self, f.name).numpy()
            for f in fields(self)
            if isinstance(getattr(self, f.name), torch.Tensor)
        }
        np.savez_compressed(
            path,
            **tensors,
            size_deg=np.asarray(self.size_deg),
            center_deg=np.asarray(self.center_deg),
            eye=np.asarray(self.eye),
            seed=np.asarray(self.seed),
            lms_density=np.asarray(self.lms_density),
            tritanopic_radius_deg=np.asarray(self.tritanopic_radius_deg),
            extra_json=np.asarray(extra_json),
        )
        return path

    @classmethod
    def load(cls, path) -> ConeMosaic:
        """Read a mosaic written by :meth:`save`, from its path with or without the ``.npz`` suffix."""
        path, archive = open_saved_npz(path, "ConeMosaic.save")
        with archive as z:
            missing = [k for k in ("positions_deg", "cone_types", "aperture_diameter_um") if k not in z.files]
            if missing:
                raise ValueError(f"{path} is not a mosaic written by ConeMosaic.save: it lacks {missing}")
            return cls(
                positions_deg=torch.as_tensor(z["positions_deg"]),
                cone_types=torch.as_tensor(z["cone_types"]),
                aperture_diameter_um=torch.as_tensor(z["aperture_diameter_um"]),
                spacing_um=torch.as_tensor(z["spacing_um"]),
                eccentricity_deg=torch.as_tensor(z["eccentricity_deg"]),
                size_deg=tuple(z["size_deg"].tolist()),
                center_deg=tuple(z["center_deg"].tolist()),
                eye=str(z["eye"]),
                seed=int(z["seed"]),
                lms_density=tuple(z["lms_density"].tolist()),
                tritanopic_radius_deg=float(z["tritanopic_radius_deg"]),
                # files written before extra was saved have no extra_json
                extra=json.loads(str(z["extra_json"])) if "extra_json" in z.files else {},
            )

    # ------------------------------------------------------------------ views
    def microns_per_degree(self) -> torch.Tensor:
        """Local radial magnification at each cone, µm per degree (Watson 2014)."""
        return torch.as_tensor(mm_per_deg(self.eccentricity_deg.numpy()) * 1e3)

    def to_image(self, values, image_size, *, pixel_size_deg: float | None = None, center_deg=None) -> torch.Tensor:
        """Render per-cone values ``(N,)`` / ``(B, N)`` / ``(B, C, N)`` on a pixel grid ``(B, C, H, W)``.

        Each pixel takes the value of its nearest cone (a Voronoi map: cones drawn as their tiles).
        By default the grid covers the mosaic's extent. Differentiable in ``values`` (a gather).
        """
        from scipy.spatial import cKDTree

        v = values if isinstance(values, torch.Tensor) else torch.as_tensor(values)
        if v.shape[-1] != self.n_cones:
            raise ValueError(
                f"values must have {self.n_cones} entries (one per cone) on the last axis, got shape {tuple(v.shape)}"
            )
        if v.ndim == 1:
            v = v[None, None]
        elif v.ndim == 2:
            v = v[:, None]
        elif v.ndim != 3:
            raise ValueError(f"values must be (N,), (B, N) or (B, C, N), got shape {tuple(v.shape)}")
        h, w = _checks.check_size2(image_size, "image_size")
        cx, cy = self.center_deg if center_deg is None else _checks.check_point2(center_deg, "center_deg")
        pix = (
            max(self.size_deg[0] / w, self.size_deg[1] / h)
            if pixel_size_deg is None
            else _checks.check_positive_scalar(pixel_size_deg, "pixel_size_deg")
        )
        xs, ys = pixel_centers_deg((h, w), pix, (cx, cy))
        gx, gy = np.meshgrid(xs.numpy(), ys.numpy())
        _, nearest = cKDTree(self.positions_deg.numpy()).query(np.stack([gx.ravel(), gy.ravel()], 1))
        idx = torch.as_tensor(nearest, dtype=torch.long, device=v.device)
        return v[..., idx].reshape(v.shape[0], v.shape[1], h, w)

    def plot(
        self,
        ax=None,
        *,
        values=None,
        cmap="viridis",
        show_apertures=True,
        disc_diameter="aperture",
        vmin=None,
        vmax=None,
    ):
        """Plot the mosaic: cones coloured by type (L red, M green, S blue) or by ``values``.

        Each cone is a disc sized in data units (degrees), so it keeps its size on the retina when the axes
        are zoomed, and the whole mosaic is one collection (fast at any cone count).

        Args:
            ax: matplotlib axes; default the current axes.
            values: ``(N,)`` per-cone values to colour the cones by (e.g. excitations); default the cone types.
            cmap: colour map for ``values``.
            show_apertures: draw each cone as a disc; False draws a 2-point dot per cone.
            disc_diameter: ``"aperture"``: the inner-segment aperture, to scale (gaps between cones);
                ``"spacing"``: the local cone spacing, so that neighbouring discs just touch, on a dark grey
                background (the few gaps left stay dark). Use ``"spacing"`` for a full view in which cones are
                smaller than a screen pixel: there white gaps between apertures beat with the pixel grid (moiré).
            vmin, vmax: range of the colour map for ``values``; default the values' range.

        Returns:
            the axes. With ``values``, ``ax.collections[-1]`` is a colour-mapped collection, so
            ``ax.figure.colorbar(ax.collections[-1], ax=ax)`` draws its colour bar.
        """
        import matplotlib.pyplot as plt
        from matplotlib.collections import EllipseCollection

        if disc_diameter not in ("aperture", "spacing"):
            raise ValueError(f"disc_diameter must be 'aperture' or 'spacing', got {disc_diameter!r}")
        ax = ax or plt.gca()
        pos = self.positions_deg.detach().cpu().numpy()
        size_um = self.aperture_diameter_um if disc_diameter == "aperture" else self.spacing_um
        diameter_deg = (size_um.detach().cpu() / self.microns_per_degree()).numpy()
        if values is None:
            palette = np.array([[0.9, 0.2, 0.2], [0.2, 0.75, 0.2], [0.25, 0.35, 0.95]])
            colors, norm = palette[self.cone_types.detach().cpu().numpy()], None
        else:
            vals = np.asarray(values.detach().cpu() if isinstance(values, torch.Tensor) else values, dtype=float)
            norm = plt.Normalize(vals.min() if vmin is None else vmin, vals.max() if vmax is None else vmax)
        if show_apertures:
            discs = EllipseCollection(
                diameter_deg,
                diameter_deg,
                np.zeros_like(diameter_deg),
                units="xy",
                offsets=pos,
                offset_transform=ax.transData,
                edgecolors="none",
            )
            if values is None:
                discs.set_facecolor(colors)
            else:
                discs.set_array(vals)
                discs.set_cmap(cmap)
                discs.set_norm(norm)
            ax.add_collection(discs)
            if disc_diameter == "spacing":
                ax.set_facecolor("0.15")
        elif values is None:
            ax.scatter(pos[:, 0], pos[:, 1], c=colors, s=2)
        else:
            ax.scatter(pos[:, 0], pos[:, 1], c=vals, cmap=cmap, norm=norm, s=2)
        ax.set_xlim(self.center_deg[0] - self.size_deg[0] / 2, self.center_deg[0] + self.size_deg[0] / 2)
        ax.set_ylim(self.center_deg[1] - self.size_deg[1] / 2, self.center_deg[1] + self.size_deg[1] / 2)
        ax.set_aspect("equal")
        ax.set_xlabel("x (deg)")
        ax.set_ylabel("y (deg)")
        return ax
