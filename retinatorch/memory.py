"""Memory bounds: every generator and layer estimates its peak memory from its arguments and refuses, before
allocating, what exceeds a limit (issue #14).

What is estimated (each estimate is an upper bound measured on this project's machine, in bytes):

=====================================  ===================================================================
where                                   estimate
=====================================  ===================================================================
:meth:`ConeMosaic.generate`             the hexagonal lattice at the region's peak density (150 B per lattice
                                        point) plus the relaxation of the kept points (1,300 B per cone)
:class:`ConeMosaicSampling`             the aperture sample points and their sparse sampling matrices
                                        (600 B per point; 16..256 points per cone)
:class:`WavefrontOptics` (its plan)     the pupil grid and Zernike basis, ``L · N² · (100 + J)`` for ``L``
                                        wavelengths, ``N`` fine samples per side and ``J`` coefficients, plus
                                        the fine PSFs of a block, ``B · N² · 100`` for ``B`` eyes
:meth:`WavefrontOptics.forward`         the padded FFT convolution, ``6 · B · L · Hp · Wp`` elements
=====================================  ===================================================================

The limit. A request is refused where its estimate exceeds the least of these bounds (each read when the check
runs, so only what would fail is refused):

=====================================  ===================================================================
bound                                   what is read
=====================================  ===================================================================
80% of the memory available             ``MemAvailable`` of ``/proc/meminfo`` (else the physical memory);
                                        on a CUDA device, 80% of its free memory (and only this and the
                                        user's limit bound a CUDA allocation)
RLIMIT_AS (``ulimit -v``)               the address-space headroom: the soft limit of
                                        ``resource.getrlimit(resource.RLIMIT_AS)`` minus ``VmSize`` of
                                        ``/proc/self/status``
RLIMIT_DATA (``ulimit -d``)             the same for the data segment: the soft limit minus ``VmData``
the cgroup's ``memory.max`` (v2)        ``memory.max − (memory.current − inactive_file)`` of the process's
                                        cgroup and of each cgroup above it, the least of them (``max``:
                                        no limit); the cgroup from ``/proc/self/cgroup``, where its
                                        hierarchy is mounted from ``/proc/self/mountinfo``
``memory.limit_in_bytes`` (v1)          ``memory.limit_in_bytes − (memory.usage_in_bytes −
                                        total_inactive_file)``, likewise (a value of 2⁶⁰ bytes or more is
                                        the kernel's "no limit")
the user's limit                        :func:`set_memory_limit_bytes`, :func:`memory_limit` (a ``with``
                                        block) or ``RETINATORCH_MEMORY_LIMIT_BYTES`` (read at import)
=====================================  ===================================================================

A cgroup's inactive file cache (``inactive_file`` of its ``memory.stat``) is taken off its usage: the kernel
reclaims it before the cgroup runs out, so a job that has read many files is not refused for its page cache
(the working set that Kubernetes and cAdvisor report). Containers (Docker, Kubernetes, Podman) and Slurm jobs
set ``memory.max``; Slurm may also set ``ulimit -v`` (its ``VSizeFactor``). A bound that cannot be read
(another operating system, an unreadable file) is left out.

The user's limit can only lower the bound: ``set_memory_limit_bytes(None)`` (or ``memory_limit(None)``) turns
the guard off altogether, the process's own limits included, at the caller's risk; :func:`reset_memory_limit`
restores the default. :func:`memory_limit_bytes` returns the bound in force. A request over it raises
:class:`MemoryLimitError` (a ``MemoryError`` and a ``ValueError``) naming the estimate, the bound, which limit set
it and how to change that limit, what drives the size and how to make it smaller. A result read from the
on-disk cache (:mod:`retinatorch.diskcache`) allocates only itself and is not estimated again.

Example:
    >>> import torch, retinatorch as rt
    >>> optics = rt.WavefrontOptics(wavelengths_nm=torch.tensor([550.0]), pixel_size_deg=1 / 60)
    >>> with rt.memory_limit(10**6):  # doctest: +ELLIPSIS
    ...     optics(torch.ones(64, 1, 64, 64))
    Traceback (most recent call last):
    ...
    retinatorch.memory.MemoryLimitError: WavefrontOptics.forward (64 images x 1 wavelengths x ...) would need about ...
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
from pathlib import Path

import torch

try:  # POSIX only; elsewhere the rlimits are not read
    import resource
except ImportError:  # pragma: no cover - Windows
    resource = None

__all__ = [
    "MemoryLimitError",
    "set_memory_limit_bytes",
    "reset_memory_limit",
    "memory_limit_bytes",
    "memory_limit",
    "check_memory",
]

#: The fraction of the available memory allowed when no limit is set.
AVAILABLE_FRACTION = 0.8
#: A cgroup v1 limit of this many bytes or more is the kernel's "no limit" (it writes 2⁶³ rounded down to a page).
CGROUP_V1_UNLIMITED_BYTES = 2**60
#: Where the files the bounds are read from live (``/proc``, ``/sys/fs/cgroup``); tests point it at a fake root.
_ROOT = "/"


class MemoryLimitError(MemoryError, ValueError):
    """A request whose estimated peak memory exceeds the limit (module docstring), raised before allocating."""


@dataclasses.dataclass(frozen=True)
class _Bound:
    """One bound on what a request may allocate: ``bytes``, the limit that sets it, and how to change that."""

    bytes: int
    source: str
    change: str


def _from_environment() -> int | None:
    value = os.environ.get("RETINATORCH_MEMORY_LIMIT_BYTES")
    if value is None or value.strip() == "":
        return None
    try:
        limit = int(float(value))
    except ValueError as e:
        raise ValueError(f"RETINATORCH_MEMORY_LIMIT_BYTES must be a number of bytes, got {value!r}") from e
    if limit <= 0:
        raise ValueError(f"RETINATORCH_MEMORY_LIMIT_BYTES must be > 0, got {value!r}")
    return limit


_limit = _from_environment()
_limit_set = _limit is not None


def _check_limit(limit) -> int | None:
    if limit is None:
        return None
    if isinstance(limit, bool) or not isinstance(limit, (int, float)):
        raise TypeError(f"limit must be a number of bytes or None, got {type(limit).__name__}")
    if not (limit >= 1 and limit < float("inf")):
        raise ValueError(f"limit must be a finite number of bytes >= 1 or None, got {limit!r}")
    return int(limit)


def set_memory_limit_bytes(limit) -> None:
    """Set the process's own memory limit in bytes, which lowers the bound where it is the least (module docstring);
    None: no limit at all, the guard is off. :func:`reset_memory_limit` restores the default.

    Example:
        >>> import retinatorch as rt
        >>> rt.set_memory_limit_bytes(2 * 2**20)
        >>> rt.memory_limit_bytes()
        2097152
        >>> rt.reset_memory_limit()
    """
    global _limit, _limit_set
    _limit, _limit_set = _check_limit(limit), True


def reset_memory_limit() -> None:
    """Back to the default: ``RETINATORCH_MEMORY_LIMIT_BYTES`` where set, with the process's limits (module
    docstring)."""
    global _limit, _limit_set
    _limit = _from_environment()
    _limit_set = _limit is not None


# ---------------------------------------------------------------------------------------------- reading the limits
def _read(path: Path) -> str | None:
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError):
        return None


def _proc_fields(path: Path) -> dict[str, int]:
    """``Name: value kB`` lines (``/proc/meminfo``, ``/proc/self/status``) as bytes; {} where unreadable."""
    out = {}
    for line in (_read(path) or "").splitlines():
        name, _, rest = line.partition(":")
        parts = rest.split()
        if len(parts) == 2 and parts[1] == "kB" and parts[0].isdigit():
            out[name.strip()] = int(parts[0]) * 1024
    return out


def _available_bytes(device=None, root: str | os.PathLike = "/") -> int | None:
    """The memory available now: on a CUDA device its free memory; on the CPU ``MemAvailable`` of
    ``<root>/proc/meminfo``, else (at the real root) the physical memory; None where neither can be read."""
    device = torch.device("cpu") if device is None else torch.device(device)
    if device.type == "cuda" and torch.cuda.is_available():
        free, _ = torch.cuda.mem_get_info(device)
        return int(free)
    available = _proc_fields(Path(root) / "proc/meminfo").get("MemAvailable")
    if available is not None:
        return available
    if Path(root) != Path("/"):
        return None
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


#: The rlimits read, with the ``/proc/self/status`` field each one bounds and the shell command that sets it.
_RLIMITS = (("RLIMIT_AS", "VmSize", "ulimit -v"), ("RLIMIT_DATA", "VmData", "ulimit -d"))


def _getrlimits() -> dict[str, tuple[int, int]]:
    """The soft and hard limits of :data:`_RLIMITS` (bytes; -1 for none), from :func:`resource.getrlimit`."""
    if resource is None:
        return {}
    out = {}
    for name, _, _ in _RLIMITS:
        if hasattr(resource, name):
            soft, hard = resource.getrlimit(getattr(resource, name))
            out[name] = (
                -1 if soft == resource.RLIM_INFINITY else int(soft),
                -1 if hard == resource.RLIM_INFINITY else int(hard),
            )
    return out


def _rlimit_bounds(root: str | os.PathLike = "/", rlimits: dict[str, tuple[int, int]] | None = None) -> list[_Bound]:
    """The headroom under RLIMIT_AS (``ulimit -v``) and RLIMIT_DATA (``ulimit -d``): each soft limit minus what the
    process holds (``VmSize``, ``VmData`` of ``<root>/proc/self/status``).

    Args:
        root: where ``proc/self/status`` is read.
        rlimits: ``{"RLIMIT_AS": (soft, hard), ...}`` in bytes, -1 for none; default :func:`resource.getrlimit`'s.
    """
    rlimits = _getrlimits() if rlimits is None else rlimits
    status = None
    bounds = []
    for name, field, command in _RLIMITS:
        soft, hard = rlimits.get(name, (-1, -1))
        if soft < 0:
            continue
        status = _proc_fields(Path(root) / "proc/self/status") if status is None else status
        held = status.get(field)
        if held is None:
            continue
        cap = "" if hard < 0 else f" (its hard limit, {_format(hard)}, caps what the process may set)"
        bounds.append(
            _Bound(
                max(soft - held, 0),
                f"{name} ({command}) of {_format(soft)}, of which the process holds {_format(held)} ({field})",
                f"raise {name} with `{command}` in the shell that starts Python or with "
                f"resource.setrlimit(resource.{name}, ...){cap}; a batch system may set it (Slurm's VSizeFactor)",
            )
        )
    return bounds


def _unescape_mount(path: str) -> str:
    """A path of ``/proc/self/mountinfo`` with its octal escapes (``\\040`` for a space) decoded."""
    out, i = [], 0
    while i < len(path):
        if path[i] == "\\" and len(path[i + 1 : i + 4]) == 3 and path[i + 1 : i + 4].isdigit():
            out.append(chr(int(path[i + 1 : i + 4], 8)))
            i += 4
        else:
            out.append(path[i])
            i += 1
    return "".join(out)


def _cgroup_mounts(root: Path) -> dict[str, tuple[str, str]]:
    """``{"v2": (mount root, mount point), "v1": (...)}`` of the cgroup2 hierarchy and of cgroup v1's memory
    controller, from ``<root>/proc/self/mountinfo``; the usual ``/sys/fs/cgroup`` places where it is unreadable."""
    text = _read(root / "proc/self/mountinfo")
    if text is None:
        return {"v2": ("/", "/sys/fs/cgroup"), "v1": ("/", "/sys/fs/cgroup/memory")}
    mounts = {}
    for line in text.splitlines():
        fields = line.split()
        if "-" not in fields or len(fields) < 5:
            continue
        sep = fields.index("-")
        if sep + 3 > len(fields):
            continue
        fstype, options = fields[sep + 1], fields[sep + 3].split(",")
        where = (_unescape_mount(fields[3]), _unescape_mount(fields[4]))
        if fstype == "cgroup2":
            mounts.setdefault("v2", where)
        elif fstype == "cgroup" and "memory" in options:
            mounts.setdefault("v1", where)
    return mounts


def _cgroup_dirs(root: Path, cgroup: str, mount_root: str, mount_point: str) -> list[Path]:
    """The directories of the cgroup ``cgroup`` and of each cgroup above it, up to the mount point, under ``root``."""
    base = root / mount_point.lstrip("/")
    rel = os.path.relpath(cgroup, mount_root) if cgroup.startswith("/") else "."
    parts = [] if rel == "." or rel.startswith("..") else [p for p in rel.split("/") if p]
    # a cgroup outside the mount's root (a container without its own cgroup namespace): the mount is its own cgroup
    return [base.joinpath(*parts[:n]) for n in range(len(parts), -1, -1)]


def _int_file(path: Path) -> int | None:
    text = _read(path)
    if text is None:
        return None
    text = text.strip()
    return int(text) if text.isdigit() else None


def _stat_field(path: Path, *names: str) -> int:
    """The first of ``names`` in a ``memory.stat`` (``name value`` lines, bytes); 0 where absent."""
    fields = {}
    for line in (_read(path) or "").splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[1].isdigit():
            fields[parts[0]] = int(parts[1])
    return next((fields[n] for n in names if n in fields), 0)


@functools.lru_cache(maxsize=8)
def _cgroup_hierarchies(root: Path, cgroup_text: str) -> tuple:
    """``((kind, limit file, usage file, inactive fields, dirs), ...)`` for the cgroup v1 memory controller and the
    cgroup2 hierarchy the process is in (``cgroup_text``, the content of ``/proc/self/cgroup``), with the mounts
    of ``<root>/proc/self/mountinfo``. Kept per ``/proc/self/cgroup`` content (the mounts are read again when the
    process moves to another cgroup); the limits themselves are read on every check."""
    v1 = v2 = None
    for line in cgroup_text.splitlines():
        hierarchy, _, rest = line.partition(":")
        controllers, _, path = rest.partition(":")
        if hierarchy == "0" and controllers == "":
            v2 = path.strip()
        elif "memory" in controllers.split(","):
            v1 = path.strip()
    mounts = _cgroup_mounts(root)
    kinds = (
        ("v1", v1, "memory.limit_in_bytes", "memory.usage_in_bytes", ("total_inactive_file", "inactive_file")),
        ("v2", v2, "memory.max", "memory.current", ("inactive_file",)),
    )
    return tuple(
        (kind, limit_file, usage_file, inactive, tuple(_cgroup_dirs(root, cgroup, *mounts[kind])))
        for kind, cgroup, limit_file, usage_file, inactive in kinds
        if cgroup is not None and kind in mounts
    )


def _cgroup_bounds(root: str | os.PathLike = "/") -> list[_Bound]:
    """The headroom under the memory limit of the process's cgroup and of each cgroup above it, the tightest one:
    ``memory.max − (memory.current − inactive_file)`` (v2) or ``memory.limit_in_bytes − (memory.usage_in_bytes −
    total_inactive_file)`` (v1), read from ``<root>/proc/self/cgroup``, ``<root>/proc/self/mountinfo`` and the
    cgroup files under ``root``. [] where no limit is set or nothing can be read."""
    root = Path(root)
    text = _read(root / "proc/self/cgroup")
    if text is None:
        return []
    best = None
    for kind, limit_file, usage_file, inactive, dirs in _cgroup_hierarchies(root, text):
        for d in dirs:
            limit = _int_file(d / limit_file)  # None for "max" (v2's no limit) or no file (the root cgroup)
            if limit is None or (kind == "v1" and limit >= CGROUP_V1_UNLIMITED_BYTES):
                continue
            usage = _int_file(d / usage_file) or 0
            working = max(usage - _stat_field(d / "memory.stat", *inactive), 0)
            headroom = max(limit - working, 0)
            if best is None or headroom < best.bytes:
                shown = "/" / d.relative_to(root)
                best = _Bound(
                    headroom,
                    f"the cgroup's {limit_file} of {_format(limit)} ({shown}), of which its processes hold "
                    f"{_format(working)}",
                    "ask the container or job for more memory (docker run --memory, Kubernetes "
                    "resources.limits.memory, Slurm --mem), or free memory in that cgroup",
                )
    return [] if best is None else [best]


def _bounds(device=None, root: str | os.PathLike | None = None) -> list[_Bound] | None:
    """Every bound in force for allocations on ``device`` (module docstring); None where the guard is off."""
    if _limit_set and _limit is None:
        return None
    root = _ROOT if root is None else root
    bounds = []
    available = _available_bytes(device, root)
    if available is not None:
        cuda = torch.device("cpu" if device is None else device).type == "cuda" and torch.cuda.is_available()
        bounds.append(
            _Bound(
                int(AVAILABLE_FRACTION * available),
                f"{AVAILABLE_FRACTION:.0%} of the {_format(available)} "
                + ("free on the CUDA device" if cuda else "available (MemAvailable of /proc/meminfo)"),
                "free memory (other processes hold the rest), or set retinatorch.set_memory_limit_bytes(None) "
                "to turn the guard off at your own risk",
            )
        )
        if not cuda:
            bounds += _rlimit_bounds(root) + _cgroup_bounds(root)
    if _limit is not None:
        bounds.append(
            _Bound(
                _limit,
                "set by set_memory_limit_bytes/memory_limit/RETINATORCH_MEMORY_LIMIT_BYTES",
                "raise the limit with retinatorch.set_memory_limit_bytes(...)",
            )
        )
    return bounds


def _least(bounds: list[_Bound] | None) -> _Bound | None:
    return None if not bounds else min(bounds, key=lambda b: b.bytes)


def memory_limit_bytes(device=None) -> int | None:
    """The limit in force (bytes) for allocations on ``device`` (default the CPU): the least of the bounds of the
    module docstring (the user's limit, 80% of the memory available, the rlimits' and the cgroup's headroom);
    None where the guard is off or no bound can be read."""
    least = _least(_bounds(device))
    return None if least is None else least.bytes


@contextlib.contextmanager
def memory_limit(limit):
    """``with memory_limit(bytes):`` the user's limit for the block (None: the guard off), restored afterwards."""
    global _limit, _limit_set
    saved = (_limit, _limit_set)
    _limit, _limit_set = _check_limit(limit), True
    try:
        yield
    finally:
        _limit, _limit_set = saved


def _format(n: float) -> str:
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n:.0f} B"


def check_memory(estimate_bytes: float, what: str, fix: str, *, device=None) -> None:
    """Raise :class:`MemoryLimitError` where ``estimate_bytes`` exceeds the limit for ``device``.

    The message names the estimate, the limit, which bound set it (the user's limit, the memory available,
    RLIMIT_AS or RLIMIT_DATA, the cgroup's) and how to change that bound, and ``fix``.

    Args:
        estimate_bytes: the estimated peak memory of the request.
        what: the request, as the message's subject (``"ConeMosaic.generate"``).
        fix: what makes it smaller (the message's advice).
        device: where the memory would be allocated (default the CPU).
    """
    if torch.compiler.is_compiling():  # reads /proc: checked in eager calls, not traced
        return
    least = _least(_bounds(device))
    if least is None or estimate_bytes <= least.bytes:
        return
    raise MemoryLimitError(
        f"{what} would need about {_format(estimate_bytes)}, more than the memory limit of {_format(least.bytes)} "
        f"({least.source}): {fix}; or {least.change}"
    )
