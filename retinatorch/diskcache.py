"""A versioned, verified on-disk cache of deterministic derived tensors, so construction is fast the second time
(issues #15, #27 §1).

What is cached, each keyed on every input it depends on (hashed, tensor values included):

- :meth:`ConeMosaic.generate` and :meth:`RodMosaic.generate` results (positions, types, apertures), by all their
  arguments and the seed;
- :class:`WavefrontOptics` pixel-grid PSFs, by its configuration, wavelengths and coefficients;
- :class:`ConeMosaicSampling` and :class:`RodSampling` aperture points and sparse sampling matrices, and the cones'
  low-rank quantal efficiencies, by the mosaic's tensors, the pixel grid and the sampling settings;
- :class:`MosaicToImage` interpolation tables, and colour-science's tables (by colour-science's version).

The key. An entry's key is the SHA-256 of its kind, its inputs and :func:`key_environment`: the entry format
(:data:`ENTRY_FORMAT`), retinatorch's ``__version__`` (defined once, in ``retinatorch/_version.py``) and the
versions of torch, NumPy and SciPy, whose random generators, Delaunay triangulations and linear algebra enter the
cached results (all three are in every key, whichever a kind uses). The inputs of each kind hold its algorithm's
version, a public constant of the module that computes it (``MOSAIC_ALGORITHM_VERSION``, ``ROD_ALGORITHM_VERSION``,
``PSF_ALGORITHM_VERSION``, ``SAMPLING_ALGORITHM_VERSION``, ``ROD_SAMPLING_ALGORITHM_VERSION``,
``TO_IMAGE_ALGORITHM_VERSION``): a change to a cached computation bumps that constant (so development checkouts
between releases miss the old entries) and the release version is bumped with it; a release whose cached
algorithms changed always carries a new ``__version__``, so no entry outlives the code that computed it.

The entries. Each file ``<kind>-<key>.pt`` is a 64-byte header (a magic string, the SHA-256 of the rest of the
file and its length) followed by what ``torch.save`` wrote: the tensors, the kind and key the entry was stored
under, its entry names and a content digest, the SHA-256 over the format, kind, key and, per entry name, the
dtype, shape and bytes of each tensor. On load, in this order: the file must be a regular file of this user, not a
symbolic link (opened with ``O_NOFOLLOW``) and writable by nobody else; its length and checksum must match its
header (so every damaged, missing or added byte is caught before anything is parsed); it is read with
``torch.load(weights_only=True)`` (tensors only, no code); and its kind, key, names and content digest must match,
the digest recomputed from the tensors just read. A file failing any of these (damaged bytes, truncated, another
entry's file under this name, tensors re-saved with other values, a plain ``torch.save``, another user's file) is
not used: it is moved aside into the ``corrupt/`` subfolder (as ``<name>.corrupt``), one
:class:`CacheIntegrityWarning` names it and says why, and the entry is recomputed and stored afresh. The checksums
detect damage and stale or mixed-up files; they are not a signature: the folder's owner is trusted, and the folder
itself is refused where another user could write into it.

Where: ``$RETINATORCH_CACHE_DIR/derived``, else ``$XDG_CACHE_HOME/retinatorch/derived``, else
``~/.cache/retinatorch/derived`` (:func:`retinatorch.photocurrent.native.kernel_cache_dir`), created with mode
0700; a folder that is a symbolic link, another user's, or group- or world-writable is not used. Files are written
to a temporary name, fsynced and renamed, so several processes can fill the cache at once (the last writer wins,
with identical contents, and a reader sees a whole file, old or new). The folder is pruned to :data:`MAX_BYTES`
(files moved aside first, then the oldest entries). Switch the cache off with ``RETINATORCH_DISK_CACHE=0`` or
:func:`set_disk_cache_enabled`; nothing changes but the time.

Example:
    >>> import torch
    >>> from retinatorch import diskcache
    >>> key = diskcache.key_of("demo", {"a": 1})
    >>> key == diskcache.key_of("demo", {"a": 1}) != diskcache.key_of("demo", {"a": 2})
    True
    >>> sorted(diskcache.key_environment())
    ['format', 'numpy', 'retinatorch', 'scipy', 'torch']
    >>> diskcache.cached("demo", {"a": 1}, lambda: {"x": torch.arange(3.0)})["x"]  # built, or read and verified
    tensor([0., 1., 2.])
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.metadata
import io
import json
import os
import stat
import tempfile
import time
import warnings
from pathlib import Path

import torch

from ._version import __version__

__all__ = [
    "set_disk_cache_enabled",
    "disk_cache_enabled",
    "disk_cache_folder",
    "cached",
    "key_of",
    "key_environment",
    "CacheIntegrityWarning",
    "ENTRY_FORMAT",
    "MAX_BYTES",
]

#: The largest size of the folder (bytes); files moved aside, then the oldest entries, are removed past it.
MAX_BYTES = 2 * 2**30

#: The version of the entry layout (the records stored beside the tensors and the digest over them), part of every
#: key. 2: the content digest, kind and format records, and the library versions in the key (#27 §1).
ENTRY_FORMAT = 2

#: The file header: this magic, the SHA-256 of the payload (the ``torch.save`` bytes that follow), the payload's
#: length (8 bytes, little-endian) and 8 zero bytes, 64 in all (so the payload keeps torch's 64-byte alignment).
_MAGIC = b"RETINATORCH-DC2\n"
_HEADER_BYTES = 64
#: The subfolder files that failed verification are moved to.
_CORRUPT = "corrupt"
#: The records stored beside an entry's tensors.
_RECORDS = ("__format__", "__kind__", "__key__", "__names__", "__digest__", "__environment__")
#: Temporary files older than this (s) are left by a writer that died: removed when the folder is pruned.
_STALE_TMP_S = 24 * 3600

_enabled_process = os.environ.get("RETINATORCH_DISK_CACHE", "1").strip().lower() not in ("0", "false", "no", "off")


class CacheIntegrityWarning(UserWarning):
    """A file of the on-disk cache failed verification (damaged, truncated, not the entry its name says, rewritten,
    another user's, or writable by others): it was moved aside and its entry recomputed. The message names it."""


def set_disk_cache_enabled(enabled: bool) -> None:
    """Switch the on-disk cache on or off for the process."""
    global _enabled_process
    if not isinstance(enabled, bool):
        raise TypeError(f"enabled must be a bool, got {type(enabled).__name__}")
    _enabled_process = enabled


def disk_cache_enabled() -> bool:
    """Whether the on-disk cache is used."""
    return _enabled_process


def _uid() -> int | None:
    return os.getuid() if hasattr(os, "getuid") else None


def _private_folder(folder: Path) -> bool:
    """Whether ``folder`` is a folder (not a symbolic link) of this user that no one else can write to."""
    try:
        st = os.lstat(folder)
    except OSError:
        return False
    if stat.S_ISLNK(st.st_mode) or not stat.S_ISDIR(st.st_mode):
        return False
    uid = _uid()
    if uid is not None and st.st_uid != uid:
        return False
    return not st.st_mode & (stat.S_IWGRP | stat.S_IWOTH)


def disk_cache_folder() -> Path | None:
    """The cache folder (created, mode 0700), or None where there is none or it is unsafe to use."""
    from .photocurrent.native import kernel_cache_dir

    base = kernel_cache_dir()
    if base is None:
        return None
    folder = base / "derived"
    try:
        folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError:
        return None
    return folder if _private_folder(folder) else None


def _tensor_sha256(t: torch.Tensor) -> str:
    """The SHA-256 of a tensor's values in memory order (row-major), any dtype."""
    t = t.detach().cpu().resolve_conj().resolve_neg().contiguous()
    h = hashlib.sha256()
    if t.numel():
        h.update(memoryview(t.reshape(-1).view(torch.uint8).numpy()))
    return h.hexdigest()


def _digest(value) -> object:
    """A JSON-able stand-in for ``value``: tensors and arrays by dtype, shape and the sha256 of their bytes."""
    if isinstance(value, torch.Tensor):
        return {"tensor": str(value.dtype), "shape": list(value.shape), "sha256": _tensor_sha256(value)}
    if hasattr(value, "__array__") and not isinstance(value, (str, bytes)):
        import numpy as np

        a = np.ascontiguousarray(value)
        return {"array": str(a.dtype), "shape": list(a.shape), "sha256": hashlib.sha256(a.tobytes()).hexdigest()}
    if isinstance(value, dict):
        return {str(k): _digest(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [_digest(v) for v in value]
    if isinstance(value, float):
        return repr(value)  # exact
    if value is None or isinstance(value, (bool, int, str)):
        return value
    return repr(value)


@functools.cache
def _library_versions() -> tuple:
    import numpy

    try:  # from the installed metadata: `import scipy` is not needed for this
        scipy = importlib.metadata.version("scipy")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - scipy is a dependency
        scipy = "absent"
    return (("numpy", str(numpy.__version__)), ("scipy", scipy), ("torch", str(torch.__version__)))


def key_environment() -> dict:
    """What every key holds beside its kind and inputs: the entry format and the versions of retinatorch, NumPy,
    SciPy and torch (strings).

    Example:
        >>> import torch, retinatorch as rt
        >>> env = rt.diskcache.key_environment()
        >>> env["retinatorch"] == rt.__version__ and env["torch"] == str(torch.__version__)
        True
    """
    return {"format": ENTRY_FORMAT, "retinatorch": __version__, **dict(_library_versions())}


def key_of(kind: str, inputs: dict) -> str:
    """The cache key (hex sha256) of ``inputs`` for ``kind``, with :func:`key_environment` in it."""
    text = json.dumps({"kind": kind, "environment": key_environment(), "inputs": _digest(inputs)}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _content_digest(kind: str, key: str, values: dict) -> str:
    """The SHA-256 over an entry's format, kind, key and, per name, the dtype, shape and bytes of its tensors."""
    text = json.dumps({"format": ENTRY_FORMAT, "kind": kind, "key": key, "values": _digest(values)}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _untrusted(st: os.stat_result) -> str | None:
    """Why an opened file must not be read (not a regular file, another user's, writable by others), or None."""
    if not stat.S_ISREG(st.st_mode):
        return "is not a regular file"
    uid = _uid()
    if uid is not None and st.st_uid != uid:
        return f"is owned by uid {st.st_uid}, not by this user (uid {uid})"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return f"is group- or world-writable (mode {stat.S_IMODE(st.st_mode):o})"
    return None


def _check_entry(value, kind: str, key: str):
    """``(tensors, None)`` where ``value`` (a loaded file) is the sound entry ``kind``/``key``, else ``(None, why)``."""
    if not isinstance(value, dict):
        return None, "does not hold a cache entry"
    if value.get("__format__") != ENTRY_FORMAT or not isinstance(value.get("__digest__"), str):
        return None, "holds no content digest of this cache's format (not written by it, or rewritten)"
    if value.get("__kind__") != kind or value.get("__key__") != key:
        return None, f"holds another entry ({value.get('__kind__')!r}, key {str(value.get('__key__'))[:12]}...)"
    names = value.get("__names__")
    if not isinstance(names, list) or set(names) != set(value) - set(_RECORDS):
        return None, "holds other entry names than it records"
    tensors = {k: value[k] for k in names}
    if any(isinstance(v, torch.Tensor) and (type(v) is not torch.Tensor or v.requires_grad) for v in tensors.values()):
        return None, "holds tensors that are not plain (a subclass, or requiring grad)"
    if _content_digest(kind, key, tensors) != value["__digest__"]:
        return None, "holds contents that do not match their digest (damaged, or rewritten with other values)"
    return tensors, None


def _read(path: Path, kind: str, key: str):
    """``(tensors, None, st)`` for a sound entry, ``(None, why, st)`` for a file that must not be used, and
    ``(None, None, None)`` where there is none. ``st`` identifies the file that was judged."""
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    flags |= getattr(os, "O_BINARY", 0)
    try:
        fd = os.open(path, flags)  # O_NOFOLLOW: a symbolic link is refused; O_NONBLOCK: a FIFO does not block
    except FileNotFoundError:
        return None, None, None
    except OSError as e:
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            return None, None, None
        except OSError:
            st = None
        link = st is not None and stat.S_ISLNK(st.st_mode)
        return None, ("is a symbolic link" if link else f"cannot be opened ({e.strerror})"), st
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        why = _untrusted(st)
        if why is not None:
            return None, why, st
        why = _check_payload(f, st.st_size)
        if why is not None:
            return None, why, st
        try:
            value = torch.load(_Payload(f), map_location="cpu", weights_only=True)
        except Exception as e:  # an intact file that this torch cannot read
            return None, f"cannot be read ({type(e).__name__}: {str(e)[:200]})", st
    tensors, why = _check_entry(value, kind, key)
    return tensors, why, st


def _check_payload(f, size: int) -> str | None:
    """Why the file ``f`` (at its start, ``size`` bytes) fails its header's checksum, or None; reads it through."""
    head = f.read(_HEADER_BYTES)
    if len(head) < _HEADER_BYTES:
        return f"is truncated ({len(head)} bytes, less than the cache's {_HEADER_BYTES}-byte header)"
    if head[: len(_MAGIC)] != _MAGIC:
        return "is not a file of this cache (no retinatorch header: a plain torch.save, or another format)"
    if head[56:] != bytes(_HEADER_BYTES - 56):
        return "has a damaged header"
    length = int.from_bytes(head[48:56], "little")
    if size != _HEADER_BYTES + length:
        return f"is {size} bytes long, not the {_HEADER_BYTES + length} its header records (truncated or appended to)"
    h = hashlib.sha256()
    for block in iter(lambda: f.read(1 << 20), b""):
        h.update(block)
    if h.digest() != head[16:48]:
        return "does not match its checksum (damaged bytes)"
    f.seek(_HEADER_BYTES)
    return None


class _Payload(io.RawIOBase):
    """The part of a file after its header, as a file of its own (what ``torch.load`` reads)."""

    def __init__(self, f):
        super().__init__()
        self._f = f
        f.seek(_HEADER_BYTES)

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, pos: int, whence: int = os.SEEK_SET) -> int:
        if whence == os.SEEK_SET:
            pos += _HEADER_BYTES
        return self._f.seek(pos, whence) - _HEADER_BYTES

    def tell(self) -> int:
        return self._f.tell() - _HEADER_BYTES

    def readinto(self, b) -> int:
        return self._f.readinto(b)


class _HashingWriter:
    """Writes through to ``f``, hashing and counting what it writes (the payload, as ``torch.save`` writes it)."""

    def __init__(self, f):
        self.f, self.sha256, self.length = f, hashlib.sha256(), 0

    def write(self, b) -> int:
        self.sha256.update(b)
        self.length += memoryview(b).nbytes
        return self.f.write(b)

    def flush(self) -> None:
        self.f.flush()


def _move_aside(folder: Path, path: Path, st: os.stat_result | None, why: str) -> None:
    """Move the untrusted ``path`` into ``folder/corrupt`` (or beside itself where that folder cannot be used), and
    warn once, naming it."""
    aside = folder / _CORRUPT
    with contextlib.suppress(OSError):
        aside.mkdir(mode=0o700, exist_ok=True)
    if not _private_folder(aside):
        aside = folder
    dest = aside / f"{path.name}.corrupt"
    try:
        now = os.lstat(path)
        if st is not None and (now.st_dev, now.st_ino) != (st.st_dev, st.st_ino):
            where = "it has since been replaced (by another process), and is read again next time"
        else:
            os.replace(path, dest)
            where = f"moved to {dest}"
    except FileNotFoundError:
        where = "another process has moved it aside"
    except OSError as e:
        where = f"it could not be moved aside ({e.strerror}), and the recomputed entry replaces it"
    warnings.warn(
        f"retinatorch disk cache: {path} {why}; not used: {where}; the entry is recomputed",
        CacheIntegrityWarning,
        stacklevel=3,
    )


def _prune(folder: Path) -> None:
    """Keep the folder within :data:`MAX_BYTES`: files moved aside go first, then the oldest entries; temporary
    files a writer left more than a day ago are removed."""
    now = time.time()
    files = []
    for pattern, rank in ((f"{_CORRUPT}/*.corrupt", 0), ("*.corrupt", 0), ("*.pt", 1), (".*.tmp", -1)):
        for p in folder.glob(pattern):
            try:
                st = os.lstat(p)
            except OSError:
                continue
            if rank == -1:
                if now - st.st_mtime > _STALE_TMP_S:
                    with contextlib.suppress(OSError):
                        p.unlink()
                continue
            files.append((rank, st.st_mtime, st.st_size, p))
    total = sum(size for _, _, size, _ in files)
    for _, _, size, path in sorted(files, key=lambda f: f[:2]):
        if total <= MAX_BYTES:
            break
        with contextlib.suppress(OSError):
            path.unlink()
            total -= size


def _write(folder: Path, path: Path, kind: str, key: str, value: dict) -> None:
    """Store ``value`` with its records, atomically (a temporary file in the folder, fsynced, then renamed)."""
    stored = {k: (v.detach().cpu() if isinstance(v, torch.Tensor) else v) for k, v in value.items()}
    records = dict(
        __format__=ENTRY_FORMAT,
        __kind__=kind,
        __key__=key,
        __names__=sorted(stored),
        __digest__=_content_digest(kind, key, stored),
        __environment__={k: str(v) for k, v in key_environment().items()},
    )
    clash = set(stored) & set(records)
    if clash:
        raise ValueError(f"cached: the entry names {sorted(clash)} are reserved for the cache's records")
    stored.update(records)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{kind}-", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(bytes(_HEADER_BYTES))
            payload = _HashingWriter(f)
            torch.save(stored, payload)
            f.seek(0)
            f.write(_MAGIC + payload.sha256.digest() + payload.length.to_bytes(8, "little"))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)


def cached(kind: str, inputs: dict, build):
    """``build()`` (a dict of tensors), or its result stored earlier for the same ``kind`` and ``inputs``.

    A stored file is used only where it verifies (module docstring: this user's regular file, readable, holding the
    kind, key and names it was stored under and tensors matching its digest); anything else is moved aside with a
    :class:`CacheIntegrityWarning` and recomputed.

    Args:
        kind: the entry's kind (a short name, the start of its file name).
        inputs: everything the result depends on (tensors, arrays, numbers, strings, nested dicts and lists).
        build: computes the result: a dict from names to tensors.

    Returns:
        The dict of tensors (on the CPU where read from the cache).
    """
    folder = disk_cache_folder() if _enabled_process else None
    if folder is None:
        return build()
    key = key_of(kind, inputs)
    path = folder / f"{kind}-{key}.pt"
    tensors, why, st = _read(path, kind, key)
    if tensors is not None:
        return tensors
    if why is not None:
        _move_aside(folder, path, st, why)
    value = build()
    try:
        _write(folder, path, kind, key, value)
        _prune(folder)
    except OSError:  # a full or read-only disk: the result stands, uncached
        pass
    return value
