r"""Integrators for the cone model: the exponential scheme (default) and torchdiffeq's methods.

Exponential scheme ("exponential"): over a step of length Δt the input X is constant, so the
linear opsin/PDE pair is integrated *exactly*:

.. math::

    R(t) = R_\infty + (R_0 - R_\infty)e^{-\sigma t}, \qquad
    P(t) = P_\infty + (P_0 - P_\infty)e^{-\phi t} + (R_0 - R_\infty)\frac{e^{-\sigma t} - e^{-\phi t}}{\phi - \sigma}

(:math:`t e^{-\phi t}` when σ = φ, as in the peripheral parameters), with :math:`R_\infty = GX/\sigma`,
:math:`P_\infty = (R_\infty + \eta)/\phi`; :math:`R(\Delta t)`, :math:`P(\Delta t)` and
:math:`\int_0^{\Delta t} P\,dt` are linear in (X, R₀, P₀) with precomputed non-negative coefficients.
Each of the other equations is linear in its own state, :math:`\dot y = a - b y`, and is advanced with

.. math:: y(\Delta t) = y_0 e^{-\bar b \Delta t} + a\,\Delta t\,\frac{1 - e^{-\bar b \Delta t}}{\bar b\,\Delta t}

where for cGMP :math:`\bar b\,\Delta t = \int_0^{\Delta t} P\,dt` is exact and its synthesis :math:`s(C)` is
taken at the half-step calcium :math:`C_{1/2} = C_0 e^{-\beta\Delta t/2} + (qk u_0/\beta)(1 - e^{-\beta\Delta t/2})`;
the slow calcium relaxes towards :math:`C_{1/2}`, and the calcium influx :math:`q k u` is averaged over the
step by the trapezoidal rule (second order overall: 0.005% of the dark current from LSODA at Δt = 1 ms).
One exponential and three divisions per cone and step. Every update is a combination of non-negative
quantities, so the scheme keeps fixed points exactly and never produces NaN: at 10⁸ R*/s the cGMP decay factor
underflows to 0 and g relaxes to s/P as it should. It is not stable at every step, though: the calcium influx is
taken from the step's start, and the loop through calcium and cGMP grows above about 16 ms (the spectral radius
of the step's Jacobian at the fixed point is 0.994 at 16 ms and 1.88 at 33 ms, peripheral parameters at 1000
R*/s; issue #14). So :func:`exponential_integrate` takes an input step as :func:`internal_steps` equal internal
steps of at most ``max_step_s`` (the layer's default 1 ms), the rate held over them.

Host syncs (issue #18). On an accelerator, reading a tensor's value on the host (``bool``, ``item``, ``nonzero``)
waits for every queued step. The torch loop runs blocks of 8 internal steps, each leaving on the device a flag for
"some cone's PDE changed by more than ``max_pde_change`` (relative)", and (off the CPU) reads the flags once at the
end. A flagged block (the onset of a bright step) is redone from its start step by step with per-cone substeps,
which reads one small histogram of the substep counts per step, and the blocks after it are checked in rounds of
1, 2, 4, ... blocks. A steady call thus waits on the device once, whatever its length; the results are those of
checking every block as it ends, to the bit.

References:
    Hochbruck & Ostermann (2010) Exponential integrators. Acta Numer. 19, 209, doi:10.1017/S0962492910000048.
"""

from __future__ import annotations

import math

import torch

from .. import _checks
from .biophys import BiophysicalRHS, _int_pow as _ipow

__all__ = ["exponential_integrate", "internal_steps", "torchdiffeq_integrate", "TORCHDIFFEQ_METHODS"]

TORCHDIFFEQ_METHODS = (
    "dopri5",
    "dopri8",
    "bosh3",
    "fehlberg2",
    "adaptive_heun",
    "euler",
    "midpoint",
    "rk4",
    "explicit_adams",
    "implicit_adams",
)


def _linear_pair_coefficients(sigma: float, phi: float, h: float) -> tuple:
    """Scalars for the exact R/P update over a step h (see module docstring)."""
    es, ef = math.exp(-sigma * h), math.exp(-phi * h)
    if abs(phi - sigma) * h < 1e-6:
        cross = h * ef
        cross_int = (1 - ef * (1 + phi * h)) / phi**2
    else:
        cross = (es - ef) / (phi - sigma)
        cross_int = ((1 - es) / sigma - (1 - ef) / phi) / (phi - sigma)
    return es, ef, cross, (1 - ef) / phi, cross_int


#: The names of the step constants (:func:`_step_constants`); the torch path unpacks them from a tensor in this
#: order, the C++ kernel takes them by name (:class:`retinatorch.photocurrent.native.StepConstants`).
_CONSTANTS = (
    "r_es",
    "r_x",
    "p_ef",
    "p_r",
    "p_x",
    "p_0",
    "i_p",
    "i_r",
    "i_x",
    "i_0",
    "s_max_h",
    "inv_kgc",
    "inv_cd",
    "ca_e_h",
    "ca_u_h",
    "ca_e",
    "ca_u",
    "cs_e",
    "cs_1me",
    "k",
)


def _advance(r, pde, ca, cs, g, u, x, c, h_exp: float, n: float):
    """One exponential step (module docstring); ``u = g^h/(1 + C_s/c_dark)`` is carried along.

    ``c`` is the 1-D tensor of :data:`_CONSTANTS` from :func:`_constants` (a tensor, so a compiled step
    serves every step size); the Hill exponents ``h_exp`` and ``n`` are plain floats. The exact opsin/PDE
    update and ``∫P dt`` are linear in (x, R, P) with precomputed non-negative coefficients; calcium at the
    half step (from the influx at the start) sets the cGMP synthesis; the calcium influx q k u is averaged
    over the step by the trapezoidal rule. Returns the new state.
    """
    (
        r_es,
        r_x,
        p_ef,
        p_r,
        p_x,
        p_0,
        i_p,
        i_r,
        i_x,
        i_0,
        s_max_h,
        inv_kgc,
        inv_cd,
        ca_e_h,
        ca_u_h,
        ca_e,
        ca_u,
        cs_e,
        cs_1me,
        _k,
    ) = c.to(x.dtype).unbind()
    int_p = x * i_x + i_0 + pde * i_p + r * i_r  # exact ∫ P dt over the step
    decay = torch.exp(-int_p)
    # (1 - e^{-z})/z: the quotient (its rounding error eps/z multiplies a term of size ~z, so it stays at
    # eps), and 1 - z/2 below 1e-4 (error < z²/6), where 1 - e^{-z} loses all digits in float32
    phi1 = torch.where(int_p < 1e-4, 1 - 0.5 * int_p, (1 - decay) / int_p.clamp(min=1e-4))
    ca_half = ca * ca_e_h + u * ca_u_h
    g_new = g * decay + s_max_h * phi1 / (1 + _ipow(ca_half * inv_kgc, n))
    cs_new = cs * cs_e + ca_half * cs_1me
    u_new = _ipow(g_new, h_exp) / (1 + cs_new * inv_cd)
    ca_new = ca * ca_e + (u + u_new) * ca_u
    r_new = r * r_es + x * r_x
    p_new = x * p_x + p_0 + pde * p_ef + r * p_r
    return r_new, p_new, ca_new, cs_new, g_new, u_new


def _step(r, pde, ca, cs, g, u, x, c, h_exp: float, n_exp: float):
    """:func:`_advance` plus each cone's relative PDE change over the step, ``|ΔP| / min(P_new, P)`` in float64
    (the kernel's arithmetic: the difference in the state's dtype, the quotient in float64), for the substep
    check."""
    r, p_new, ca, cs, g, u = _advance(r, pde, ca, cs, g, u, x, c, h_exp, n_exp)
    change = (p_new - pde).abs().to(torch.float64) / torch.minimum(p_new, pde).to(torch.float64)
    return r, p_new, ca, cs, g, u, change


def _chunk(r, pde, ca, cs, g, u, xs, c, h_exp: float, n_exp: float, max_change: float | None, out=None):
    """``xs.shape[0]`` consecutive :func:`_advance` s (unrolled when compiled: one call per chunk instead of
    per step); returns the final state, the currents ``-k u`` after each step (stacked) and each cone's
    largest excess of the PDE change over ``max_change``, ``max(|ΔP| - max_change · min(P_new, P))`` over
    the steps (> 0: a step changed P by more than ``max_change``, relative; division-free and pointwise, so
    it fuses into the main loop; the caller reduces it over cones), or None without a threshold."""
    us, worst = [], None
    neg_k = -c[-1].to(xs.dtype)
    for i in range(xs.shape[0]):
        r, p_new, ca, cs, g, u = _advance(r, pde, ca, cs, g, u, xs[i], c, h_exp, n_exp)
        if max_change is not None:
            excess = (p_new - pde).abs() - max_change * torch.minimum(p_new, pde)  # per cone: fused
            worst = excess if worst is None else torch.maximum(worst, excess)
        pde = p_new
        us.append(u * neg_k)
    currents = torch.stack(us)
    if out is not None:  # written in place (no autograd): saves a copy outside the graph
        out.copy_(currents)
        currents = None
    return r, pde, ca, cs, g, u, currents, worst


def _step_constants(rhs: BiophysicalRHS, steps, *, learned: bool, device=None) -> list:
    """The step constants for each step length in ``steps`` (s): one dict per step, name (:data:`_CONSTANTS`) ->
    value; plain floats, or float64 tensors carrying the gradient of the learned parameters (``learned``)."""
    for x in ("sigma", "phi", "beta", "beta_slow", "h", "n"):
        if isinstance(getattr(rhs, x), torch.nn.Parameter):
            raise ValueError(
                "the exponential method precomputes decay factors from sigma, phi, beta and "
                "beta_slow and fixes the exponents h and n: learn those with a torchdiffeq method"
            )
    f64 = torch.empty((), dtype=torch.float64, device=device)
    scalar = (lambda t: t) if learned else float
    val = lambda name: scalar(rhs.p(name, f64))  # noqa: E731
    sigma, phi, beta, beta_slow = (float(getattr(rhs, x)) for x in ("sigma", "phi", "beta", "beta_slow"))
    q, s_max = (scalar(v) for v in rhs.derived(f64))
    gos, eta, k, inv_kgc, inv_cd = val("gain") / sigma, val("eta"), val("k"), 1 / val("k_gc"), 1 / val("c_dark")
    qkb = q * k / beta
    rows = []
    for step in steps:
        es, ef, cross, omf, ci = _linear_pair_coefficients(sigma, phi, step)
        # R(h) = R es + x G/σ (1 - es);  P(h) = P_inf (1 - ef) + P ef + (R - R_inf) cross;
        # ∫P = P_inf (h - omf) + P omf + (R - R_inf) ci,  R_inf = x G/σ, P_inf = (R_inf + η)/φ
        # (every coefficient below is >= 0: (1-ef)/φ >= cross and (h-omf)/φ >= ci)
        eb, eb_h, ebs = math.exp(-beta * step), math.exp(-beta * step / 2), math.exp(-beta_slow * step)
        rows.append(
            {
                "r_es": es,
                "r_x": gos * (1 - es),
                "p_ef": ef,
                "p_r": cross,
                "p_x": gos * ((1 - ef) / phi - cross),
                "p_0": eta * (1 - ef) / phi,
                "i_p": omf,
                "i_r": ci,
                "i_x": gos * ((step - omf) / phi - ci),
                "i_0": eta * (step - omf) / phi,
                "s_max_h": s_max * step,
                "inv_kgc": inv_kgc,
                "inv_cd": inv_cd,
                "ca_e_h": eb_h,
                "ca_u_h": qkb * (1 - eb_h),
                "ca_e": eb,
                "ca_u": qkb * (1 - eb) / 2,
                "cs_e": ebs,
                "cs_1me": 1 - ebs,
                "k": k,
            }
        )
    return rows


def _constants(rhs: BiophysicalRHS, like: torch.Tensor, h) -> torch.Tensor:
    """The step constants as a float64 tensor ``(20,)`` (:data:`_CONSTANTS` order) for a step ``h``, or
    ``(M, 20)`` for a sequence of steps (differentiable in learned parameters except the decay rates; plain
    floats when nothing is learned, so a table of substep constants costs microseconds)."""
    learned = any(p.requires_grad for p in rhs.parameters())
    steps = [h] if isinstance(h, (int, float)) else list(h)
    rows = [
        [row[name] for name in _CONSTANTS] for row in _step_constants(rhs, steps, learned=learned, device=like.device)
    ]
    if learned:
        table = torch.stack(
            [torch.stack([torch.as_tensor(v, dtype=torch.float64, device=like.device) for v in row]) for row in rows]
        )
    else:
        table = torch.tensor(rows, dtype=torch.float64, device=like.device)
    return table[0] if isinstance(h, (int, float)) else table


def internal_steps(dt_s: float, max_step_s: float | None, substeps: int = 1) -> int:
    """The number of equal internal steps an input step of ``dt_s`` is taken as: the fewest whose length is at most
    ``max_step_s`` (a relative slack of 1e-9, so 40 ms at ``max_step_s=1e-3`` is 40 steps, not 41), and at least
    ``substeps``; ``max_step_s=None``: ``substeps``.

    Example:
        >>> internal_steps(0.04, 1e-3), internal_steps(1 / 30, 1e-3), internal_steps(1e-4, 1e-3, substeps=2)
        (40, 34, 2)
    """
    if max_step_s is None:
        return int(substeps)
    return max(int(substeps), int(math.ceil(dt_s / max_step_s * (1 - 1e-9))))


def exponential_integrate(
    rhs: BiophysicalRHS,
    state0: torch.Tensor,
    rate: torch.Tensor,
    dt_s: float,
    substeps: int = 1,
    step_fn=None,
    max_pde_change: float | None = 0.1,
    max_substeps: int = 16,
    time_dim: int = -1,
    chunk_fn=None,
    chunk_size: int = 8,
    native=None,
    check_rates: bool = False,
    max_step_s: float | None = None,
    defer_checks: bool | None = None,
) -> torch.Tensor:
    """Integrate piecewise-constant rates from ``state0 (..., 5)``; returns currents shaped like ``rate``.

    ``rate`` has time along ``time_dim`` (default last); ``out[k]`` along that axis is the current at
    ``k·dt`` (``out[0]`` is the initial state's current). Each input step is taken as
    :func:`internal_steps` ``(dt_s, max_step_s, substeps)`` equal internal steps (the rate held), so a run at
    ``dt_s`` takes exactly the steps of a run at ``dt_s / n`` on the same input repeated ``n`` times. ``step_fn``
    replaces :func:`_step` (e.g. a ``torch.compile`` d version). The cGMP update treats the PDE activity as
    constant over a step; where it changes by more than ``max_pde_change`` (relative) within an internal step
    for a cone, as at the onset of a bright step, that cone's internal step is redone with
    ``min(max_substeps, ceil(change / max_pde_change))`` substeps; each cone's decision is its own, so its
    result does not depend on the other cones (the kernel's rule). ``None`` disables the check. Pass rates
    with time as a leading axis of contiguous slices (as ``(B, T, N)`` with ``time_dim=1``) to avoid any
    transposition. ``chunk_fn`` (a compiled :func:`_chunk`) advances ``chunk_size`` internal steps per call; a
    chunk whose PDE change exceeds the threshold for any cone is redone step by step (without ``chunk_fn``, blocks
    of ``chunk_size`` steps are checked the same way). ``defer_checks``: read those checks on the host once, after
    the last block, instead of after each block (:class:`_Loop`): while no step is redone the loop then never waits
    on the device (one device->host transfer per call); the currents are the same either way, to the bit. None
    (default): deferred except on the CPU, where reading a check costs no wait and deferring would only add the
    speculative blocks run past the first redone one. ``native`` (a
    :class:`~retinatorch.photocurrent.native.ExponentialKernel`) runs the whole integration in C++ where it
    applies: no gradient needed, CPU, float32/float64 (see :mod:`retinatorch.photocurrent.native`).
    ``check_rates``: the rates have not been checked to be finite and non-negative; check them (inside the
    kernel's loop on the native path, which saves a pass over the input, else before integrating) and raise a
    ValueError naming the offending values.
    """
    step = step_fn or _step
    n_int = internal_steps(dt_s, max_step_s, substeps)
    h = dt_s / n_int
    consts = {1: _constants(rhs, state0, h)}
    c = consts[1]
    inv_cd, k_pa = (c[_CONSTANTS.index(x)].to(state0.dtype) for x in ("inv_cd", "k"))
    h_exp, n_exp = float(rhs.h), float(rhs.n)
    lead = state0.shape[:-1]
    # one flat (cones,) vector per state and a (T, cones) rate matrix with standard strides, so each chunk
    # reads contiguous rows and every call sees the same layout (one compiled graph)
    r, pde, ca, cs, g = (v.reshape(-1).contiguous() for v in state0.unbind(-1))
    u = _ipow(g.clamp(min=0), h_exp) / (1 + cs * inv_cd)
    rate_t = rate.movedim(time_dim, 0)
    T = rate_t.shape[0]
    rate_t = rate_t.reshape(T, -1)
    if rate_t.numel() and rate_t.stride() != (rate_t.shape[1], 1):
        rate_t = rate_t.contiguous()
    if T == 0:
        return (
            torch.empty((T,) + u.shape, dtype=u.dtype, device=u.device).reshape((T,) + tuple(lead)).movedim(0, time_dim)
        )
    in_place = not (
        torch.is_grad_enabled()
        and (rate.requires_grad or state0.requires_grad or any(p.requires_grad for p in rhs.parameters()))
    )
    # without autograd: a preallocated time-major output written in place; with it, pieces concatenated at the end
    out = torch.empty((T,) + u.shape, dtype=u.dtype, device=u.device) if in_place else None
    if in_place:
        out[0] = -k_pa * u
    if native is not None and in_place and u.dtype == rate_t.dtype and native.supports(rate_t):
        m = 1 if max_pde_change is None else max(1, int(max_substeps))
        # by name: one dict per substep count 1 .. m of an internal step (no gradient here, so plain floats)
        constants = _step_constants(rhs, [h / j for j in range(1, m + 1)], learned=False)
        state = torch.stack([r, pde, ca, cs, g, u])
        invalid = native.integrate(state, rate_t, out, constants, max_pde_change, inner=n_int)
        if check_rates and (invalid or (T and not _checks._all_finite_within(rate_t[-1], 0.0))):
            _checks.check_finite_within(rate, "rate", 0.0)  # raises, naming the offending values
        return out.reshape((T,) + tuple(lead)).movedim(0, time_dim)
    if check_rates:
        _checks.check_finite_within(rate, "rate", 0.0)
    loop = _Loop(
        step=step,
        chunk_fn=chunk_fn,
        chunk_size=chunk_size,
        rate_t=rate_t,
        n_int=n_int,
        consts=consts,
        rhs=rhs,
        like=state0,
        h=h,
        max_pde_change=max_pde_change,
        max_substeps=max_substeps,
        out=out if in_place else None,
        k_pa=k_pa,
        exponents=(h_exp, n_exp),
    )
    if defer_checks is None:  # on the CPU a check costs no wait, and deferring would only add speculative work
        defer_checks = rate_t.device.type != "cpu"
    pieces = loop.run((r, pde, ca, cs, g, u), defer_checks)
    if not in_place:  # one concatenation (one autograd node, where a slice write per block would chain copies)
        out = torch.cat([(-k_pa * u).unsqueeze(0)] + pieces).to(u.dtype)
    out = out.reshape((T,) + tuple(lead))
    return out.movedim(0, time_dim)


class _Loop:
    """The internal-step loop of :func:`exponential_integrate`'s torch paths, in blocks of ``chunk_size`` steps.

    A block is one ``chunk_fn`` call (a full block with a ``chunk_fn``) or its steps through ``step_fn`` (the eager
    path, and the last, shorter block). Each block is first run as if no cone needed a redone step (the steady case),
    leaving on the device a 0-d flag saying whether one did: the chunk's ``worst`` excess above 0 anywhere, or a step's
    relative PDE change above ``max_pde_change`` for any cone (the test :func:`_one_step` makes). A flagged block is
    redone from its start one internal step at a time with :func:`_one_step`, which reproduces the unflagged steps
    exactly and redoes the cones that need it, so the result is the same whether the flags are read as each block
    ends or later. The flags of a round of blocks are read in one device->host transfer at the round's end; with
    ``defer`` the first round is the whole call (the steady case: one transfer per call), else one block (one per
    block, no speculative work). After a flagged block the rounds restart at one block and, with ``defer``, double
    while they pass (onsets come in runs of a few blocks).

    The price of deferring, paid only where a block is flagged: the blocks of its round run past it are discarded
    (the first round: up to one pass over the call), and with autograd their graph is held until the round ends (up
    to twice the memory of the call's graph). Without autograd the start of the first flagged block is kept by a
    selection on the device per block (one stacked copy of the state), so memory does not grow with the call.
    """

    def __init__(
        self,
        *,
        step,
        chunk_fn,
        chunk_size,
        rate_t,
        n_int,
        consts,
        rhs,
        like,
        h,
        max_pde_change,
        max_substeps,
        out,
        k_pa,
        exponents,
    ):
        self.step, self.chunk_fn, self.chunk_size = step, chunk_fn, int(chunk_size)
        self.rate_t, self.n_int, self.consts, self.c = rate_t, n_int, consts, consts[1]
        self.rhs, self.like, self.h = rhs, like, h
        self.max_pde_change, self.max_substeps = max_pde_change, max_substeps
        self.out, self.k_pa = out, k_pa  # out: the preallocated output (no autograd), else None (pieces returned)
        self.h_exp, self.n_exp = exponents  # the Hill exponents as floats (read once per call)
        total = (rate_t.shape[0] - 1) * n_int  # internal steps; internal step j holds rate_t[j // n_int]
        self.blocks = [(j, min(j + self.chunk_size, total)) for j in range(0, total, self.chunk_size)]
        # the input step of each internal step, on the device (chunks of internal steps that cross input steps)
        self.gather = torch.arange(total, device=rate_t.device) // n_int if chunk_fn is not None and n_int > 1 else None

    def _row(self, j: int, u, pieces: list) -> None:
        """The current after internal step ``j`` (0-based), where it ends an input step."""
        if (j + 1) % self.n_int == 0:
            if self.out is not None:
                self.out[(j + 1) // self.n_int] = -self.k_pa * u
            else:
                pieces.append((-self.k_pa * u).unsqueeze(0))

    def _speculate(self, state: tuple, j0: int, j1: int):
        """Internal steps ``j0 .. j1 - 1`` unchecked: ``(state, flag, pieces)``, the flag a 0-d bool tensor left on
        the device (None without a threshold), the currents written to ``out`` or returned as ``pieces``."""
        pieces, mpc, n_int = [], self.max_pde_change, self.n_int
        if self.chunk_fn is not None and j1 - j0 == self.chunk_size:
            if n_int == 1:
                xs = self.rate_t[j0:j1]
                target = self.out[j0 + 1 : j1 + 1] if self.out is not None else None
            else:
                xs, target = self.rate_t[self.gather[j0:j1]], None
            *state, currents, worst = self.chunk_fn(*state, xs, self.c, self.h_exp, self.n_exp, mpc, target)
            # flagged unless every excess is <= 0 (a NaN excess flags, as the old host check `amax <= 0` did)
            flag = None if mpc is None else (worst.detach() <= 0).all().logical_not()
            if n_int == 1:
                if self.out is None:
                    pieces.append(currents)
            else:  # the currents at the ends of input steps: every n_int-th, from the first that ends one
                first = -(j0 + 1) % n_int
                if first < j1 - j0:
                    row = (j0 + first + 1) // n_int
                    ends = currents[first::n_int]
                    if self.out is not None:
                        self.out[row : row + ends.shape[0]] = ends
                    else:
                        pieces.append(ends)
            return tuple(state), flag, pieces
        most = None  # each cone's largest relative PDE change over the block (fmax: NaN is no change, as in _one_step)
        for j in range(j0, j1):
            *state, change = self.step(*state, self.rate_t[j // n_int], self.c, self.h_exp, self.n_exp)
            if mpc is not None:
                change = change.detach()
                most = change if most is None else torch.fmax(most, change)
            self._row(j, state[5], pieces)
        return tuple(state), None if mpc is None else (most > mpc).any(), pieces

    def _redo(self, state: tuple, j0: int, j1: int, pieces: list) -> tuple:
        """Internal steps ``j0 .. j1 - 1`` one at a time, each checked (:func:`_one_step`; the rare path: it reads
        which cones need substeps, one device->host transfer per step)."""
        for j in range(j0, j1):
            state = _one_step(
                self.step,
                state,
                self.rate_t[j // self.n_int],
                self.consts,
                self.rhs,
                self.like,
                self.h,
                self.max_pde_change,
                self.max_substeps,
                (self.h_exp, self.n_exp),
            )
            self._row(j, state[5], pieces)
        return state

    def run(self, state: tuple, defer: bool) -> list:
        """Every block from ``state``; returns the currents after the initial one (time-major pieces) where there is
        no preallocated ``out``, else an empty list (``out`` filled)."""
        accepted, blocks, keep_on_device = [], self.blocks, self.out is not None
        b, window = 0, len(blocks) if defer else 1
        while b < len(blocks):
            stop = min(len(blocks), b + window)
            if self.max_pde_change is None:  # nothing to check
                for k in range(b, stop):
                    state, _, pieces = self._speculate(state, *blocks[k])
                    accepted += pieces
                b = stop
                continue
            flags, pending, starts, kinds, seen, saved = [], [], [], [], None, None
            for k in range(b, stop):
                # the start of the first flagged block: with autograd a list (the graph keeps those states anyway),
                # else one stacked copy selected on the device (memory independent of the number of blocks)
                if not keep_on_device or stop - b == 1:
                    starts.append(state)
                else:
                    now = torch.stack(state)
                    saved = now if saved is None else torch.where(seen, saved, now)
                    kinds.append(tuple(v.dtype for v in state))  # (stack promotes a state of mixed dtypes)
                state, flag, pieces = self._speculate(state, *blocks[k])
                flags.append(flag)
                if not starts:
                    seen = flag if seen is None else seen | flag
                pending.append(pieces)
            flagged = torch.stack(flags).tolist()  # the round's one device->host transfer
            if True not in flagged:
                accepted += [p for pieces in pending for p in pieces]
                b, window = stop, 2 * window if defer else 1
                continue
            f = flagged.index(True)
            accepted += [p for pieces in pending[:f] for p in pieces]
            state = starts[f] if starts else tuple(v.to(d) for v, d in zip(saved.unbind(0), kinds[f]))
            state = self._redo(state, *blocks[b + f], accepted)
            b, window = b + f + 1, 1
        return accepted


def _one_step(step, start, x, consts, rhs, like, h, max_pde_change, max_substeps, exponents=None):
    """One internal step of length ``h``; a cone whose PDE activity changes by more than ``max_pde_change``
    (relative) has its step redone from ``start`` with ``m = min(max_substeps, ceil(change / max_pde_change))``
    substeps, decided per cone (the kernel's rule), so no cone's result depends on another's.

    The rare path of the loop (:class:`_Loop`): it reads one small histogram of the cones' substep counts on the
    host (one device->host transfer per step); the cones of each count are then the consecutive entries of a stable
    sort by count (ascending indices, as ``nonzero(m == count)``). ``exponents``: the Hill exponents ``(h, n)`` as
    floats (else read from ``rhs``).
    """
    h_exp, n_exp = exponents if exponents is not None else (float(rhs.h), float(rhs.n))
    *state, change = step(*start, x, consts[1], h_exp, n_exp)
    if max_pde_change is None:
        return tuple(state)
    limit = max(1, int(max_substeps))
    over = change > max_pde_change
    m = torch.where(over, torch.ceil(change / max_pde_change).clamp(max=limit), 1.0).to(torch.int64)
    hist = torch.zeros(limit + 1, dtype=torch.int64, device=m.device).scatter_add_(0, m, torch.ones_like(m))
    hist = hist.tolist()  # the one device->host transfer
    if not any(hist[2:]):
        return tuple(state)
    order, first = torch.argsort(m, stable=True), 0
    for count, number in enumerate(hist):
        idx, first = order[first : first + number], first + number
        if count <= 1 or not number:
            continue
        if count not in consts:
            consts[count] = _constants(rhs, like, h / count)
        sub = tuple(v.index_select(0, idx) for v in start)
        xi = x.index_select(0, idx)
        for _ in range(count):
            sub = _advance(*sub, xi, consts[count], h_exp, n_exp)
        state = [v.index_copy(0, idx, w) for v, w in zip(state, sub)]
    return tuple(state)


class _Driven(torch.nn.Module):
    """The RHS with one call's piecewise-constant input attached (a fresh wrapper per call: the layer's
    own modules are not mutated, and torchdiffeq's adjoint still reaches the RHS parameters)."""

    def __init__(self, rhs: BiophysicalRHS, rate: torch.Tensor, dt_s: float):
        super().__init__()
        self.rhs = rhs
        self.rate = rate
        self.grid = torch.arange(rate.shape[-1], dtype=torch.float64, device=rate.device) * dt_s

    def forward(self, t: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        # the grid holds the exact step times; torchdiffeq nudges stage times by one ulp to the side of
        # a jump (PREV at a step's end, NEXT at its start), which searchsorted honours. The step is picked on the
        # device (index_select), so an evaluation reads nothing back to the host
        k = torch.searchsorted(self.grid.to(t.dtype), t.detach().reshape(1), right=True) - 1
        k = k.clamp(min=0, max=self.rate.shape[-1] - 1)
        return self.rhs.derivatives(state, self.rate.index_select(-1, k).squeeze(-1))


def torchdiffeq_integrate(
    rhs: BiophysicalRHS,
    state0: torch.Tensor,
    rate: torch.Tensor,
    dt_s: float,
    *,
    method: str,
    rtol: float,
    atol: float,
    adjoint: bool,
    options: dict | None = None,
):
    """Integrate with a torchdiffeq method; returns currents ``(..., T)`` at ``k·dt``."""
    import torchdiffeq

    T = rate.shape[-1]
    t = torch.arange(T, dtype=torch.float64, device=rate.device) * dt_s
    func = _Driven(rhs, rate, dt_s)
    opts = dict(options or {})
    if method in ("dopri5", "dopri8", "bosh3", "fehlberg2", "adaptive_heun"):
        changes = (
            torch.nonzero((rate[..., 1:] != rate[..., :-1]).reshape(-1, T - 1).any(0)).flatten() + 1
            if T > 1
            else torch.zeros(0, dtype=torch.long)
        )
        if changes.numel():
            opts.setdefault("jump_t", changes.to(torch.float64) * dt_s)
    elif method in ("euler", "midpoint", "rk4"):
        opts.setdefault("step_size", dt_s)
    kwargs = dict(rtol=rtol, atol=atol, method=method, options=opts)
    if adjoint:
        states = torchdiffeq.odeint_adjoint(func, state0, t, adjoint_params=tuple(rhs.parameters()), **kwargs)
    else:
        states = torchdiffeq.odeint(func, state0, t, **kwargs)
    return rhs.current(states).movedim(0, -1)
