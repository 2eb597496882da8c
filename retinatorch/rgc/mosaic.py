r"""The ON and OFF midget RGC mosaics over a cone mosaic: positions from Watson's (2014) density, centres wired to
cones by proximity, Gaussian surrounds from Croner & Kaplan (1995).

Algorithm (:meth:`MidgetRGCMosaic.generate`):

1. **How many cells where.** At each cone :math:`j` the mosaic's cone density :math:`\rho_c` (from its
   ``spacing_um``, the hexagonal relation) and Watson's per-polarity density :math:`d_{mf}/2`
   (:func:`~retinatorch.rgc.watson_mrgc_density_at`, the cone mosaic's eye) give the probability that the cone seeds
   a centre, :math:`p_j = \min(1, k(r)\,d_{mf}/(2\rho_c))`. :math:`k(r)` is ISETBio's foveal correction
   (``WatsonRGCModel``'s ``adjustForISETBioConeDensity``): Watson's formula assumes a peak cone density
   :math:`d_c(0) = 14804.6` deg⁻², Curcio et al.'s cones (the cone mosaic's) peak higher, so within
   ``foveal_correction_radius_deg`` (0.18°) the cone density Watson's ratio refers to is ramped linearly from
   :math:`d_c(0)` at the fovea to the mosaic's at 0.18°, :math:`k = \rho_c/(\rho_c - (\rho_c(0) - d_c(0))(1 - r/0.18))`.
   At the fovea :math:`p = 1`: one ON and one OFF centre per cone (the midget private line); beyond 0.18° the
   density is Watson's.
2. **Seeds**: systematic sampling of the cones in row-major order (a centre each time the running sum of
   :math:`p_j` passes an integer, from a random offset): counts follow :math:`\sum_j p_j` to within one per row.
   ON and OFF get independent offsets, so they are two interleaved mosaics.
3. **Relaxation**: a few Lloyd iterations over the cones (each cone joins its nearest centre; each centre moves to
   the mean of its cones), which spreads the seeds into a near-regular mosaic. A centre whose cones all left is
   dropped. Where :math:`p = 1` each centre stays on its own cone.
4. **Centres**: each cone feeds its nearest centre of each polarity (the final assignment), so every cone feeds
   exactly one ON and one OFF centre; a centre's weights are :math:`1/n` over its :math:`n` cones (rows sum to 1:
   the centre response is the mean of its cones'). Its position is the mean of its cones' positions.
5. **Surrounds** (Croner & Kaplan 1995, P cells, ``data/rgc/pcell_receptive_fields_croner_kaplan1995.csv``): a
   Gaussian :math:`\exp(-d^2/R_s^2)` over the retina with the characteristic radius
   :math:`R_s(E) = \max(0.1°, 0.203\,E^{0.472})` (their Fig. 4 fit; the 0.1° floor is ISETBio's) at the cell's
   eccentricity :math:`E`, truncated at ``surround_truncation`` :math:`R_s` and scaled so that its integrated
   sensitivity relative to the centre's is :math:`0.466 + 0.007E` (their Fig. 11 fit). Each cone is weighted by
   the area it covers (:math:`1/\rho_c`), so the surround's sensitivity per unit area, not per cone, is Gaussian.
   To keep the cost of a surround of thousands of cones low it is factored: the cones are pooled into *surround
   nodes* (a second clustering of the cones, at a spacing of ``surround_node_spacing`` :math:`R_s`; each node
   the area-weighted mean of its cones), and each cell weights the nodes within reach. ``surround_weights`` is
   their product, ``surround_pool_weights @ surround_node_weights``, exactly.
   **Cone-type selectivity: none by default**: ``surround_cone_types`` names the types that feed the surround
   (default L, M and S).

Not modelled (documented choices): no cone-type selectivity of the centre (it takes whichever cones are nearest);
no RF displacement (Watson's RF density is already that of the receptive fields in the visual field); the centre
cones are weighted equally, with no Gaussian fall-off within the centre (ISETBio's mRGC centres also weight their
cones by 1); the surround includes the centre's cones.

References:
    Watson (2014) J. Vis. 14(7):15, doi:10.1167/14.7.15. Croner & Kaplan (1995) Receptive fields of P and M
    ganglion cells across the primate retina. Vision Res. 35(1), 7-24, doi:10.1016/0042-6989(94)E0066-T.
    Lloyd (1982) Least squares quantization in PCM. IEEE Trans. Inf. Theory 28, 129, doi:10.1109/TIT.1982.1056489.
"""

from __future__ import annotations

import json
import math
import numbers
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .. import _checks
from ..datasets._io import open_saved_npz, read_table
from ..memory import check_memory
from ..mosaic import ConeMosaic, cone_density_per_deg2
from .density import watson_constants, watson_mrgc_density_at

__all__ = [
    "ON_CENTER",
    "OFF_CENTER",
    "MidgetRGCMosaic",
    "MidgetRGCMosaicDefaults",
    "croner_kaplan_constants",
    "surround_radius_deg",
    "surround_to_center_ratio",
]

#: ``polarity`` values: ON-centre cells respond to increments (+1), OFF-centre to decrements (-1).
ON_CENTER, OFF_CENTER = 1, -1


@dataclass(frozen=True)
class MidgetRGCMosaicDefaults:
    """Every default of :meth:`MidgetRGCMosaic.generate`, in one place (module docstring)."""

    seed: int = 0
    #: Lloyd iterations of the relaxation (0 keeps the systematic seeds)
    lloyd_iterations: int = 4
    #: ISETBio's foveal cone-density correction radius (``WatsonRGCModel``), degrees
    foveal_correction_radius_deg: float = 0.18
    #: the cone types (0 L, 1 M, 2 S) that feed the surround: all (no selectivity)
    surround_cone_types: tuple = (0, 1, 2)
    #: the surround Gaussian is cut at this many characteristic radii (exp(-4): 1.8 % of its volume, renormalised)
    surround_truncation: float = 2.0
    #: the surround nodes' spacing, in surround characteristic radii
    surround_node_spacing: float = 0.5
    #: refuse mosaics with more cells (memory guard)
    max_cells: int = 4_000_000


DEFAULTS = MidgetRGCMosaicDefaults()


def croner_kaplan_constants() -> dict:
    """The P-cell fits of Croner & Kaplan (1995), ``{name: value}``, from
    ``data/rgc/pcell_receptive_fields_croner_kaplan1995.csv`` (read on each call)."""
    t = read_table("rgc/pcell_receptive_fields_croner_kaplan1995.csv")
    return {str(n): float(v) for n, v in zip(t["name"], t["value"])}


def surround_radius_deg(eccentricity_deg) -> np.ndarray:
    r"""The surround's characteristic (1/e) radius, degrees: :math:`\max(0.1, 0.203\,E^{0.472})` (Croner & Kaplan
    1995, Fig. 4; ISETBio's floor), float64 NumPy."""
    c = croner_kaplan_constants()
    e = np.abs(np.asarray(eccentricity_deg, dtype=np.float64))
    fit = c["surround_radius_coefficient_deg"] * e ** c["surround_radius_exponent"]
    return np.maximum(c["surround_radius_floor_deg"], fit)


def surround_to_center_ratio(eccentricity_deg) -> np.ndarray:
    r"""The surround's integrated sensitivity relative to the centre's, :math:`0.466 + 0.007E` (Croner & Kaplan 1995,
    Fig. 11, P cells), float64 NumPy."""
    c = croner_kaplan_constants()
    e = np.abs(np.asarray(eccentricity_deg, dtype=np.float64))
    return c["integrated_sensitivity_ratio_intercept"] + c["integrated_sensitivity_ratio_slope_per_deg"] * e


def _csr(crow, col, val, shape) -> torch.Tensor:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        return torch.sparse_csr_tensor(
            torch.as_tensor(np.asarray(crow), dtype=torch.int64),
            torch.as_tensor(np.asarray(col), dtype=torch.int64),
            torch.as_tensor(np.asarray(val), dtype=torch.float64),
            size=tuple(int(s) for s in shape),
            check_invariants=False,
        )


def _scipy(t: torch.Tensor):
    from scipy.sparse import csr_matrix

    return csr_matrix((t.values().numpy(), t.col_indices().numpy(), t.crow_indices().numpy()), shape=tuple(t.shape))


def _row_major(pos: np.ndarray, spacing: float) -> np.ndarray:
    return np.lexsort((pos[:, 0], -np.round(pos[:, 1] / max(spacing, 1e-12))))


def _cluster(pos: np.ndarray, p: np.ndarray, order: np.ndarray, offset: float, iterations: int):
    """Cones grouped into clusters: systematic seeds (probability ``p``, in ``order``) relaxed by Lloyd iterations.
    Returns each cone's cluster label ``(N,)`` (0..K-1, every cluster non-empty) and K."""
    from scipy.spatial import cKDTree

    cum = np.cumsum(p[order]) + offset
    prev = np.concatenate([[offset], cum[:-1]])
    seeds = order[np.floor(cum) > np.floor(prev)]
    if seeds.size == 0:
        seeds = order[:1]
    centers = pos[seeds]
    label = None
    for it in range(iterations + 1):
        _, label = cKDTree(centers).query(pos, workers=-1)
        k = centers.shape[0]
        counts = np.bincount(label, minlength=k)
        used = counts > 0
        if it == iterations:
            break
        sx = np.bincount(label, weights=pos[:, 0], minlength=k)
        sy = np.bincount(label, weights=pos[:, 1], minlength=k)
        centers = np.stack([sx[used] / counts[used], sy[used] / counts[used]], 1)
    remap = np.cumsum(used) - 1
    return remap[label], int(used.sum())


def _membership(label: np.ndarray, k: int, weights: np.ndarray):
    """CSR ``(K, N)`` of clusters over cones: row ``i`` holds cluster ``i``'s cones with ``weights`` normalised to
    sum 1 (a row whose weights are all 0 stays empty)."""
    keep = weights > 0
    cones = np.nonzero(keep)[0]
    lab = label[cones]
    order = np.argsort(lab, kind="stable")
    cones, lab = cones[order], lab[order]
    counts = np.bincount(lab, minlength=k)
    totals = np.bincount(lab, weights=weights[cones], minlength=k)
    crow = np.concatenate([[0], np.cumsum(counts)])
    val = weights[cones] / totals[lab]
    return crow, cones, val, totals


@dataclass(frozen=True, eq=False)
class MidgetRGCMosaic:
    """The ON and OFF midget RGC mosaics over one cone mosaic (module docstring): per-cell tensors and sparse weights.

    Attributes:
        positions_deg: ``(M, 2)`` receptive-field centres, visual-field degrees (x right, y up), float64.
        polarity: ``(M,)`` int64, :data:`ON_CENTER` (+1) or :data:`OFF_CENTER` (-1); ON cells first.
        center_weights: ``(M, N)`` sparse CSR float64: each cell's centre cones, weights ``1/n`` (rows sum to 1).
        surround_pool_weights: ``(M, P)`` sparse CSR float64: each cell's Gaussian weights on the surround nodes
            (rows sum to its :attr:`surround_to_center_ratio`).
        surround_node_weights: ``(P, N)`` sparse CSR float64: each node's cones, area weights summing to 1.
        surround_node_positions_deg: ``(P, 2)`` the nodes' positions, degrees.
        surround_radius_deg: ``(M,)`` each surround's characteristic radius, degrees (Croner & Kaplan 1995).
        surround_to_center_ratio: ``(M,)`` each surround's integrated sensitivity relative to its centre's.
        n_cones: N, the cone mosaic's size.
        cone_types: ``(N,)`` int64, the cone mosaic's types (0 L, 1 M, 2 S), or None (unknown).
        eye, seed, cone_mosaic_center_deg, cone_mosaic_size_deg, surround_cone_types: how it was made.
    """

    positions_deg: torch.Tensor
    polarity: torch.Tensor
    center_weights: torch.Tensor
    surround_pool_weights: torch.Tensor
    surround_node_weights: torch.Tensor
    surround_node_positions_deg: torch.Tensor
    surround_radius_deg: torch.Tensor
    surround_to_center_ratio: torch.Tensor
    n_cones: int
    eye: str = "right"
    seed: int = 0
    cone_mosaic_center_deg: tuple = (0.0, 0.0)
    cone_mosaic_size_deg: tuple = (1.0, 1.0)
    surround_cone_types: tuple = (0, 1, 2)
    cone_types: torch.Tensor | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        m = self.positions_deg.shape[0]
        if self.positions_deg.shape != (m, 2):
            raise ValueError(f"positions_deg must have shape (M, 2), got {tuple(self.positions_deg.shape)}")
        for name in ("polarity", "surround_radius_deg", "surround_to_center_ratio"):
            if tuple(getattr(self, name).shape) != (m,):
                raise ValueError(f"{name} must have shape ({m},), got {tuple(getattr(self, name).shape)}")
        if self.cone_types is not None and tuple(self.cone_types.shape) != (self.n_cones,):
            raise ValueError(f"cone_types must have shape ({self.n_cones},), got {tuple(self.cone_types.shape)}")
        if m and not bool(((self.polarity == ON_CENTER) | (self.polarity == OFF_CENTER)).all()):
            raise ValueError("polarity must hold ON_CENTER (+1) or OFF_CENTER (-1)")
        p = self.surround_node_positions_deg.shape[0]
        for name, shape in (
            ("center_weights", (m, self.n_cones)),
            ("surround_pool_weights", (m, p)),
            ("surround_node_weights", (p, self.n_cones)),
        ):
            t = getattr(self, name)
            if t.layout != torch.sparse_csr or tuple(t.shape) != shape:
                raise ValueError(
                    f"{name} must be a sparse CSR tensor of shape {shape}, got {t.layout} {tuple(t.shape)}"
                )

    def __len__(self):
        return self.positions_deg.shape[0]

    @property
    def n_cells(self) -> int:
        """M, the number of cells (ON and OFF)."""
        return len(self)

    @property
    def eccentricity_deg(self) -> torch.Tensor:
        """``(M,)`` each cell's distance from the fovea, degrees."""
        return torch.linalg.vector_norm(self.positions_deg, dim=1)

    @property
    def center_cone_counts(self) -> torch.Tensor:
        """``(M,)`` int64: how many cones feed each centre (the convergence)."""
        return torch.diff(self.center_weights.crow_indices())

    @property
    def surround_weights(self) -> torch.Tensor:
        """``(M, N)`` sparse CSR float64: each cell's surround weights over the cones, the exact product
        ``surround_pool_weights @ surround_node_weights`` (built on each call; it can hold thousands of cones per
        cell: the layer uses the two factors)."""
        pool, node = _scipy(self.surround_pool_weights), _scipy(self.surround_node_weights)
        node_nnz = np.diff(node.indptr).astype(np.float64)
        bound = float((pool.copy().astype(bool).astype(np.float64) @ node_nnz).sum())
        check_memory(
            24 * bound,
            f"MidgetRGCMosaic.surround_weights (up to {bound:.3g} stored weights)",
            "use surround_pool_weights and surround_node_weights (its two factors), or a smaller mosaic",
        )
        s = (pool @ node).tocsr()
        s.sort_indices()
        return _csr(s.indptr, s.indices, s.data, s.shape)

    # ------------------------------------------------------------------ generation
    @classmethod
    def generate(
        cls,
        cone_mosaic: ConeMosaic,
        *,
        seed: int = DEFAULTS.seed,
        lloyd_iterations: int = DEFAULTS.lloyd_iterations,
        foveal_correction_radius_deg: float = DEFAULTS.foveal_correction_radius_deg,
        surround_cone_types=DEFAULTS.surround_cone_types,
        surround_truncation: float = DEFAULTS.surround_truncation,
        surround_node_spacing: float = DEFAULTS.surround_node_spacing,
        max_cells: int = DEFAULTS.max_cells,
    ) -> MidgetRGCMosaic:
        """The ON and OFF mosaics over ``cone_mosaic`` (module docstring). Deterministic for a ``seed``.

        Args:
            cone_mosaic: a :class:`~retinatorch.ConeMosaic` (its positions, spacing, types and eye are read).
            seed: random seed, an integer >= 0.
            lloyd_iterations: relaxation steps, an integer >= 0.
            foveal_correction_radius_deg: ISETBio's foveal correction radius, degrees, >= 0 (0: none).
            surround_cone_types: the cone types (0 L, 1 M, 2 S) feeding the surround, a non-empty subset.
            surround_truncation: the surround's extent in characteristic radii, > 0.
            surround_node_spacing: the surround nodes' spacing in characteristic radii, > 0.
            max_cells: refuse larger mosaics.

        Returns:
            The mosaic.

        Example:
            >>> import retinatorch as rt
            >>> cones = rt.ConeMosaic.generate(size_deg=0.3, center_deg=(5.0, 0.0))
            >>> mrgc = rt.MidgetRGCMosaic.generate(cones)
            >>> mrgc.center_weights.shape == (mrgc.n_cells, cones.n_cones)
            True
            >>> bool((mrgc.center_weights.to_dense().sum(0) == 0).any())  # every cone feeds a centre
            False
        """
        if not isinstance(cone_mosaic, ConeMosaic):
            raise TypeError(f"cone_mosaic must be a retinatorch.ConeMosaic, got {type(cone_mosaic).__name__}")
        seed = _count(seed, "seed")
        lloyd_iterations = _count(lloyd_iterations, "lloyd_iterations")
        max_cells = _count(max_cells, "max_cells")
        radius0 = _checks.check_nonnegative_scalar(foveal_correction_radius_deg, "foveal_correction_radius_deg")
        truncation = _checks.check_positive_scalar(surround_truncation, "surround_truncation")
        node_spacing = _checks.check_positive_scalar(surround_node_spacing, "surround_node_spacing")
        types = tuple(int(t) for t in surround_cone_types) if not isinstance(surround_cone_types, str) else ()
        if not types or any(t not in (0, 1, 2) for t in types) or len(set(types)) != len(types):
            raise ValueError(
                f"surround_cone_types must be a non-empty subset of (0, 1, 2) (L, M, S), got {surround_cone_types!r}"
            )
        n = cone_mosaic.n_cones
        if n == 0:
            raise ValueError("cone_mosaic holds no cones")
        eye = cone_mosaic.eye
        pos = cone_mosaic.positions_deg.detach().cpu().to(torch.float64).numpy()
        spacing_deg = (cone_mosaic.spacing_um / cone_mosaic.microns_per_degree()).detach().cpu().numpy()
        rho_c = 2.0 / (math.sqrt(3.0) * spacing_deg**2)  # cones/deg²
        ecc = np.hypot(pos[:, 0], pos[:, 1])
        d_pol = watson_mrgc_density_at(pos[:, 0], pos[:, 1], eye, subtype="on")
        if radius0 > 0:
            rho_c0 = float(cone_density_per_deg2(np.zeros(1), np.zeros(1), eye)[0])
            excess = (rho_c0 - watson_constants()["peak_cone_density_per_deg2"]) * np.clip(1 - ecc / radius0, 0, None)
            d_pol = d_pol * rho_c / np.maximum(rho_c - np.maximum(excess, 0.0), 1e-12)
        p_cell = np.minimum(1.0, d_pol / rho_c)
        expected = 2.0 * float(p_cell.sum())
        if expected > max_cells:
            raise ValueError(f"the mosaic would hold about {expected:.3g} cells > max_cells={max_cells}")
        rng = np.random.default_rng(seed)
        order = _row_major(pos, float(np.median(spacing_deg)))
        labels, counts = [], []
        for _ in (ON_CENTER, OFF_CENTER):
            lab, k = _cluster(pos, p_cell, order, rng.random(), lloyd_iterations)
            labels.append(lab)
            counts.append(k)
        m = sum(counts)
        label = np.concatenate([labels[0], labels[1] + counts[0]])  # (2N,): each cone's ON cell and OFF cell
        cones2 = np.concatenate([np.arange(n), np.arange(n)])
        order_c = np.argsort(label, kind="stable")
        per_cell = np.bincount(label, minlength=m)
        crow_c = np.concatenate([[0], np.cumsum(per_cell)])
        col_c = cones2[order_c]
        val_c = 1.0 / per_cell[label[order_c]]
        cx = np.bincount(label, weights=pos[cones2, 0], minlength=m) / per_cell
        cy = np.bincount(label, weights=pos[cones2, 1], minlength=m) / per_cell
        cell_pos = np.stack([cx, cy], 1)
        polarity = np.concatenate([np.full(counts[0], ON_CENTER), np.full(counts[1], OFF_CENTER)])
        cell_ecc = np.hypot(cx, cy)
        rs = surround_radius_deg(cell_ecc)
        ratio = surround_to_center_ratio(cell_ecc)

        # surround nodes: a clustering of the cones at a spacing of node_spacing x R_s(E), area-weighted over the
        # surround's cone types
        h = node_spacing * surround_radius_deg(ecc)
        p_node = np.minimum(1.0, 2.0 / (math.sqrt(3.0) * h**2) / rho_c)
        node_label, n_nodes = _cluster(pos, p_node, order, rng.random(), lloyd_iterations)
        area = np.where(np.isin(cone_mosaic.cone_types.cpu().numpy(), types), 1.0 / rho_c, 0.0)
        crow_n, col_n, val_n, node_area = _membership(node_label, n_nodes, area)
        nx = np.bincount(node_label, weights=pos[:, 0] * area, minlength=n_nodes)
        ny = np.bincount(node_label, weights=pos[:, 1] * area, minlength=n_nodes)
        live = node_area > 0
        node_pos = np.stack([nx, ny], 1) / np.where(live, node_area, 1.0)[:, None]
        # drop nodes without surround cones
        keep_nodes = np.nonzero(live)[0]
        crow_n = np.concatenate([[0], np.cumsum(np.diff(crow_n)[keep_nodes])])
        node_pos, node_area = node_pos[keep_nodes], node_area[keep_nodes]
        if keep_nodes.size == 0:
            raise ValueError(f"the cone mosaic holds no cones of the surround's types {types}")

        from scipy.sparse import csr_matrix
        from scipy.spatial import cKDTree

        # each cell's nodes within truncation x R_s: pairs from a kd-tree per group of cells of similar R_s (within
        # a factor 1.25, so few pairs beyond reach are listed), assembled as a CSR matrix
        node_tree = cKDTree(node_pos)
        group = np.floor(np.log(rs / rs.min()) / math.log(1.25)).astype(np.int64)
        rows, cols, dists = [], [], []
        for g in np.unique(group):
            members = np.nonzero(group == g)[0]
            reach = truncation * float(rs[members].max())
            pairs = cKDTree(cell_pos[members]).sparse_distance_matrix(node_tree, reach, output_type="ndarray")
            i = members[pairs["i"]]
            ok = pairs["v"] <= truncation * rs[i]
            rows.append(i[ok])
            cols.append(pairs["j"][ok])
            dists.append(pairs["v"][ok])
        row_p, col_p, dist = (np.concatenate(a) for a in (rows, cols, dists))
        lonely = np.nonzero(np.bincount(row_p, minlength=m) == 0)[0]  # reaching no node (tiny mosaics): the nearest
        if lonely.size:
            d_near, j_near = node_tree.query(cell_pos[lonely])
            row_p = np.concatenate([row_p, lonely])
            col_p = np.concatenate([col_p, np.atleast_1d(j_near)])
            dist = np.concatenate([dist, np.atleast_1d(d_near)])
        check_memory(
            24.0 * row_p.size,
            f"MidgetRGCMosaic.generate ({m} cells pooling {row_p.size} surround nodes)",
            "generate over a smaller cone mosaic, or with a larger surround_node_spacing",
        )
        w = np.exp(-(dist**2) / rs[row_p] ** 2) * node_area[col_p]
        totals = np.bincount(row_p, weights=w, minlength=m)
        pool = csr_matrix((w * (ratio[row_p] / totals[row_p]), (row_p, col_p)), shape=(m, node_pos.shape[0]))
        pool.sort_indices()
        crow_p, col_p, val_p = pool.indptr, pool.indices, pool.data
        return cls(
            positions_deg=torch.as_tensor(cell_pos),
            polarity=torch.as_tensor(polarity, dtype=torch.int64),
            center_weights=_csr(crow_c, col_c, val_c, (m, n)),
            surround_pool_weights=_csr(crow_p, col_p, val_p, (m, node_pos.shape[0])),
            surround_node_weights=_csr(crow_n, col_n, val_n, (node_pos.shape[0], n)),
            surround_node_positions_deg=torch.as_tensor(node_pos),
            surround_radius_deg=torch.as_tensor(rs),
            surround_to_center_ratio=torch.as_tensor(ratio),
            n_cones=n,
            eye=eye,
            seed=seed,
            cone_mosaic_center_deg=tuple(float(v) for v in cone_mosaic.center_deg),
            cone_mosaic_size_deg=tuple(float(v) for v in cone_mosaic.size_deg),
            surround_cone_types=types,
            cone_types=cone_mosaic.cone_types.detach().cpu().to(torch.int64).clone(),
        )

    # ------------------------------------------------------------------ I/O
    _SPARSE = ("center_weights", "surround_pool_weights", "surround_node_weights")
    _DENSE = (
        "positions_deg",
        "polarity",
        "surround_node_positions_deg",
        "surround_radius_deg",
        "surround_to_center_ratio",
    )

    def save(self, path) -> Path:
        """Write the mosaic to a ``.npz`` file (tensors, sparse weights as CSR arrays, metadata, ``extra`` as JSON);
        returns the path written (``.npz`` appended where missing). :meth:`load` reads it back."""
        try:
            extra_json = json.dumps(self.extra, allow_nan=True)
        except (TypeError, ValueError) as e:
            raise TypeError(f"extra must hold JSON-serialisable values, got {e}") from e
        path = Path(path)
        if not str(path).endswith(".npz"):
            path = Path(str(path) + ".npz")
        arrays = {k: getattr(self, k).numpy() for k in self._DENSE}
        if self.cone_types is not None:
            arrays["cone_types"] = self.cone_types.numpy()
        for k in self._SPARSE:
            t = getattr(self, k)
            arrays[f"{k}_crow"] = t.crow_indices().numpy()
            arrays[f"{k}_col"] = t.col_indices().numpy()
            arrays[f"{k}_val"] = t.values().numpy()
            arrays[f"{k}_shape"] = np.asarray(t.shape)
        meta = dict(
            n_cones=self.n_cones,
            eye=self.eye,
            seed=self.seed,
            cone_mosaic_center_deg=list(self.cone_mosaic_center_deg),
            cone_mosaic_size_deg=list(self.cone_mosaic_size_deg),
            surround_cone_types=list(self.surround_cone_types),
        )
        np.savez_compressed(path, **arrays, meta_json=np.asarray(json.dumps(meta)), extra_json=np.asarray(extra_json))
        return path

    @classmethod
    def load(cls, path) -> MidgetRGCMosaic:
        """Read a mosaic written by :meth:`save`, from its path with or without the ``.npz`` suffix."""
        path, archive = open_saved_npz(path, "MidgetRGCMosaic.save")
        with archive as z:
            missing = [k for k in (*cls._DENSE, "meta_json") if k not in z.files]
            if missing:
                raise ValueError(f"{path} is not a mosaic written by MidgetRGCMosaic.save: it lacks {missing}")
            meta = json.loads(str(z["meta_json"]))
            sparse = {
                k: _csr(z[f"{k}_crow"], z[f"{k}_col"], z[f"{k}_val"], tuple(z[f"{k}_shape"].tolist()))
                for k in cls._SPARSE
            }
            return cls(
                **{k: torch.as_tensor(z[k]) for k in cls._DENSE},
                **sparse,
                n_cones=int(meta["n_cones"]),
                eye=str(meta["eye"]),
                seed=int(meta["seed"]),
                cone_mosaic_center_deg=tuple(meta["cone_mosaic_center_deg"]),
                cone_mosaic_size_deg=tuple(meta["cone_mosaic_size_deg"]),
                surround_cone_types=tuple(meta["surround_cone_types"]),
                cone_types=torch.as_tensor(z["cone_types"]) if "cone_types" in z.files else None,
                extra=json.loads(str(z["extra_json"])),
            )


def _count(value, name: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer >= 0, got {value!r} ({type(value).__name__})")
    if value < 0:
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    return int(value)
