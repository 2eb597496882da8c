"""Batch stimulus evaluation: stream a folder of images (or a ``.npy`` stack) through a front end.

``python -m retinatorch evaluate --images DIR --out FILE.npz --preset human-2deg --batch-size 8``

Presets (the front end is :meth:`~retinatorch.frontend.FrontEnd.human` at that size): ``human-1deg``
64x64 px over 1 deg, ``human-2deg`` 128x128 px over 2 deg (default), ``human-4deg`` 256x256 px over 4 deg.

**Installing.** Image files (PNG, JPEG, ...) are read with Pillow and the progress bar is tqdm's:
``pip install 'retinatorch[evaluate]'`` installs both. ``.npy`` stacks need neither. Without Pillow a folder
holding image files is refused up front, with that command in the message; without tqdm the run says once
on stderr that there is no progress bar (and how to get one) and goes on.

**Inputs.**

- ``--images`` is a folder (its image files and ``.npy`` files in sorted name order; subfolders are not read)
  or one ``.npy`` file. A ``.npy`` file holds one ``(H, W)`` or ``(H, W, C)`` image or a stack
  ``(N, H, W, C)``: one item per image, named ``file.npy[i]``.
- Pixels become RGB in [0, 1], scaled by bit depth, never by the largest value found: 8-bit /255, 16-bit
  /65535 (16-bit grayscale PNGs, Pillow mode ``I;16``, keep all 16 bits), bool as 0/1, other integers by
  their dtype's maximum. Float images must already lie in [0, 1]: a file with values outside (or NaN) is
  reported, with its name and the range found, and skipped.
- Grayscale (``1``, ``L``, ``I;16``) is repeated into R, G and B; palette images (``P``) are converted to RGB
  through their palette. The alpha channel of ``LA`` and ``RGBA`` images is **dropped**: the colour values
  are kept as stored, not composited on a background, as Pillow's ``convert("RGB")`` and torchvision's
  ``ImageFolder`` loader do, so the front end sees the pixels a usual training pipeline sees. Other modes
  (CMYK, YCbCr, ...) go through ``convert("RGB")``. Pillow reads 16-bit *colour* PNGs at 8 bits per channel:
  such files are processed (scaled /255, right in range but with 8-bit steps) with a warning; save 16-bit
  colour images as ``.npy`` to keep their precision.

**Files that are skipped.** A file that cannot be processed is skipped, named with its reason in the
messages and in the output's ``failed`` / ``failed_reasons``, and the run goes on (exit status 0 when at least
one image was processed; a rerun tries the skipped files again). The listing never opens a file, so none of
these stops or hangs a run:

- a symbolic link loop, and a dangling symbolic link (its target named);
- a file whose name is not valid UTF-8 (on Linux a name is bytes): its name is stored as text with each
  undecodable byte written as a ``\\xNN`` escape, ``os.fsencode(name).decode("utf-8", "backslashreplace")``, so
  ``b"bad\\xff\\xfename.png"`` is listed as ``bad\\xff\\xfename.png``. Such a file is not read: rename it
  to process it. (Should the escaped name equal another file's real name, ``(name 2)`` is appended to it.)
- a file that cannot be read (no permission, an I/O error), an empty (0-byte) file, a folder named like an
  image, and a FIFO, socket or device (which are never opened: reading a FIFO would wait forever);
- a file that is not an image of a supported kind or is damaged (Pillow's or NumPy's message is given).

**Resizing** (``--resize``) brings every image to the preset's size:

- ``crop`` (default): the largest centred region with the preset's aspect ratio (square) is cut out and
  resized, so shapes keep their proportions (a disk stays round) and the borders of the longer side are lost;
- ``pad``: the image is extended to the preset's aspect ratio, centred, with its own mean colour (per
  channel; the mean, to which the front end adapts when a mean luminance is set, is unchanged and the new
  edges have the least contrast a constant can give), then resized: nothing is lost, the picture is smaller;
- ``stretch``: resized to the preset's size directly, distorting the proportions (the behaviour of earlier
  versions).

Resampling is bilinear with antialiasing (``torch.nn.functional.interpolate(..., mode="bilinear",
antialias=True)``, in float64): downscaling by a factor s averages over a triangle filter s input pixels
wide, so detail finer than the preset's pixels is averaged away instead of aliasing into false patterns
(a grating of 36 cycles over 256 px downscaled to 32 px keeps 1.1% of its contrast, where plain bilinear
sampling keeps 90% of it as a false 4-cycle grating). An image smaller than the preset along an axis is
**upscaled with a warning**, not refused: upscaling small datasets (e.g. 32 px images to 128 px) is common
practice, but an upscaled image carries less detail than the front end resolves, so the first such image is
named when it is met, the total (and the most enlarged image) is given at the end, and ``source_shape_px``
in the output records every image's original size.

**Output** ``FILE.npz``: ``responses (M, N)`` cone excitations in ``--dtype`` (float32 by default; float64
also computes in float64, float16 is computed in float32 and stored in float16, which holds about 3
significant digits and values up to 65504: a larger value stops the run with an error), ``names (M,)`` in
input order, ``source_shape_px (M, 2)`` (height, width before resizing), ``failed`` / ``failed_reasons``
(files that could not be read), the mosaic (``positions_deg``, ``cone_types``, ``wavelengths_nm``,
``integration_time_s``), ``preset``, ``config``, ``resize``, ``rank`` and ``world_size``. A folder with no
image (or none readable) is an error (exit status 2) and nothing is written; a file that cannot be read is
reported (name and reason) and skipped, the rest are processed.

**Progress, interruption and resuming.**

- Every batch is saved as its own small file ``FILE.npz.parts/batch-NNNNNN.npz`` (append-only: a batch
  writes only its own results, so the bytes written per batch do not grow with the run). Every file (each
  batch, the manifest, the output) is written to a temporary file in the same folder, flushed to disk
  (``fsync``) and renamed over its target (``os.replace``), so a cut write never leaves a half file; a
  leftover temporary file is removed on the next run. At the end the batches are assembled, in input order,
  into ``FILE.npz`` and the ``.parts`` folder is removed.
- Ctrl-C (SIGINT) stops the run at once: the batch in progress is dropped, the saved ones stay (exit status
  130, with the counts). After a SIGKILL or a power cut the saved batches are the same. Rerunning the same
  command resumes: it prints how many items it found done and how many are left, processes only the rest
  (files that failed are tried again), and the output equals that of an uninterrupted run (nothing lost or
  duplicated). Once ``FILE.npz`` is written there is nothing to resume: a rerun computes it again.
- A run resumes only with the same inputs and settings: the same ``--images`` path (resolved), the same list
  of item names, the same preset, ``--resize`` and ``--dtype``, and every file whose result was saved
  unchanged: the same size and the same SHA-256 of its contents (recorded when it was processed). A file
  whose modification time changed but whose contents did not (a copy, a ``touch``) is not redone; one whose
  size and modification time both match is taken as unchanged without being hashed again (as ``make`` and
  ``rsync`` do). Otherwise
  the rerun is **refused** (exit status 2) with a message naming what differs, and the saved progress is
  left alone: ``--restart`` discards it and starts over, or choose another ``--out``. A batch file that
  cannot be read is moved aside (``.corrupt``) with a warning and its items are redone. ``--batch-size``,
  ``--workers`` and ``--device`` may change between runs.
- A second run on the same ``--out`` while one is running is refused (exit status 2, naming the owner's
  PID): the run holds an exclusive ``fcntl.flock`` lock on ``FILE.npz.lock``, which holds its PID. The kernel
  releases the lock when the process ends in any way, so a lock file left by a killed run is taken over (with
  a message naming the dead PID). Where ``fcntl`` does not exist (Windows) a warning says that concurrent
  runs are not detected.

**Exit status**: 0 done (skipped files are listed in ``failed``, see above); 2 the job cannot be done
(nothing readable, no output folder, no such device, another run holds the lock, progress from other inputs,
bad arguments), with a one-line reason on stderr; 1 an operating-system error while reading or writing (e.g.
disk full), also one line; 130 interrupted.

**Scaling out**: the modules run unchanged on CUDA (``--device cuda``). Under ``torchrun`` (``WORLD_SIZE`` > 1,
e.g. ``torchrun --standalone --nproc_per_node 2 -m retinatorch evaluate ...``) the run shards the images:

- It starts the process group from torchrun's environment (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
  ``MASTER_ADDR``, ``MASTER_PORT``): gloo on the CPU, nccl on CUDA, where ``--device cuda`` means
  ``cuda:LOCAL_RANK``. It destroys the group at the end.
- Rank ``r`` of ``w`` takes items ``r, r + w, ...`` and writes them to its shard ``FILE.rank<r>-of-<w>.npz``
  (:func:`shard_path`), with its own ``.parts`` folder and lock. Rank 0 also holds ``FILE.npz.lock``.
- Every rank tells the others how it ended. If one failed, all stop with an error naming it (exit status 2),
  and every rank's progress is kept. Otherwise rank 0 merges the shards into ``FILE.npz`` in input order
  (:func:`merge_shards`). It is the file one process writes (``rank`` 0 of ``world_size`` 1), with the same
  numbers up to float32 rounding. Every rank then removes its shard.
- Rerunning the same command with the same number of processes resumes each rank's shard. Each rank's messages
  start with ``rank r of w:``, and only rank 0 shows a progress bar.

``docs/distributed.md`` gives the multi-node commands.
"""

from __future__ import annotations

import argparse
import datetime
import errno
import hashlib
import io
import json
import os
import re
import shutil
import stat
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from .frontend import FrontEnd

PRESETS = {
    "human-1deg": dict(image_size=64, field_of_view_deg=1.0),
    "human-2deg": dict(image_size=128, field_of_view_deg=2.0),
    "human-4deg": dict(image_size=256, field_of_view_deg=4.0),
}
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".gif", ".webp"}
#: ``--resize`` modes (module docstring); the first is the default.
RESIZE_MODES = ("crop", "pad", "stretch")
#: ``--dtype`` of the stored responses -> the dtype the front end computes in.
DTYPES = {"float32": torch.float32, "float64": torch.float64, "float16": torch.float32}
INSTALL_HINT = "pip install 'retinatorch[evaluate]'"
_FORMAT = 2  # of the .parts folder (1: the single .partial.npz of earlier versions)


def _text(s: str) -> str:
    """``s`` as text that encodes to UTF-8: the bytes of a name that is not UTF-8 (which Python decodes to lone
    surrogates, ``os.fsdecode``'s ``surrogateescape``) become ``\\xNN`` escapes, other text is unchanged.

    Example:
        >>> _text(os.fsdecode(b"bad\\xff\\xfename.png"))
        'bad\\\\xff\\\\xfename.png'
        >>> _text("caf\\u00e9.png")
        'café.png'
    """
    try:
        s.encode("utf-8")
        return s
    except UnicodeEncodeError:
        pass
    try:
        return s.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
    except UnicodeEncodeError:  # a surrogate that no undecodable byte gave
        return s.encode("utf-8", "backslashreplace").decode("utf-8")


def _skip_reason(file: Path) -> str | None:
    """Why ``file`` is skipped without being opened (module docstring, *Files that are skipped*), else None."""
    if _text(file.name) != file.name:
        return "its name is not valid UTF-8 (stored with the undecodable bytes as \\xNN escapes): rename it"
    try:
        st = os.stat(file)
    except OSError as e:
        if e.errno == errno.ELOOP:
            return "is a symbolic link loop"
        if e.errno == errno.ENOENT and os.path.islink(file):
            return f"is a dangling symbolic link (to {_text(os.readlink(file))}, which does not exist)"
        return f"cannot be read ({type(e).__name__}: {_text(e.strerror or str(e))})"
    if stat.S_ISDIR(st.st_mode):
        return "is a folder, not a file (subfolders are not read)"
    if not stat.S_ISREG(st.st_mode):
        return "is not a regular file (a FIFO, socket or device)"
    if st.st_size == 0:
        return "is empty (0 bytes)"
    return None


def _npy_items(file: Path) -> list:
    """One item per image in a ``.npy`` file: ``(N, H, W, C)`` is a stack, anything else one image."""
    if _skip_reason(file) is not None:  # listed once, reported and skipped when loaded (never opened: a FIFO)
        return [(_text(file.name), file, None)]
    try:
        shape = np.load(file, mmap_mode="r").shape
    except Exception:  # unreadable: listed once, reported and skipped when loaded
        return [(file.name, file, None)]
    if len(shape) == 4:
        return [(f"{file.name}[{i}]", file, i) for i in range(shape[0])]
    return [(file.name, file, None)]


def _unique(items: list) -> list:
    """``items`` with each name made unique: an escaped name (:func:`_text`) can equal another file's real name."""
    seen, out = set(), []
    for name, file, index in items:
        unique, k = name, 1
        while unique in seen:
            k += 1
            unique = f"{name} (name {k})"
        seen.add(unique)
        out.append((unique, file, index))
    return out


def list_items(path: Path) -> list:
    """Every image under ``path``, in sorted name order.

    Args:
        path: a folder (its image and ``.npy`` files) or one ``.npy`` file.

    Returns:
        ``(name, file, index)`` per item; ``index`` is the position in a ``.npy`` stack, else None.

    Raises:
        ValueError: ``path`` is neither a folder nor a ``.npy`` file.
    """
    path = Path(path)
    if path.is_file() and path.suffix.lower() == ".npy":
        return _npy_items(path)
    if not path.exists():
        if path.is_symlink():
            raise ValueError(f"--images {_text(str(path))} is a dangling symbolic link or a symbolic link loop")
        raise ValueError(f"--images {_text(str(path))} does not exist")
    if not path.is_dir():
        raise ValueError(f"--images must be a folder of images or a .npy stack, got {path}")
    items = []
    for p in sorted(path.iterdir()):
        suffix = p.suffix.lower()
        if suffix == ".npy":
            items += _npy_items(p)
        elif suffix in IMAGE_SUFFIXES:
            items.append((_text(p.name), p, None))
    return _unique(items)


def _import_pil():
    try:
        from PIL import Image
    except ImportError:
        raise ImportError(f"reading image files (PNG, JPEG, ...) needs Pillow: {INSTALL_HINT}") from None
    return Image


def _to_float_rgb(a: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` float64 in [0, 1] from ``(H, W)``, ``(H, W, 1)``, ``(H, W, 2)`` (gray + alpha),
    ``(H, W, 3)`` or ``(H, W, 4)`` (RGBA): alpha dropped, scaled by dtype (uint8 /255, uint16 /65535, bool as
    0/1, other integers by their dtype's maximum); floats must already lie in [0, 1]."""
    a = np.asarray(a)
    if a.ndim == 3 and a.shape[-1] in (1, 2):  # gray, gray + alpha
        a = a[..., 0]
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=-1)
    if a.ndim != 3 or a.shape[-1] not in (3, 4):
        raise ValueError(f"expected an (H, W), (H, W, 1..4) image, got shape {a.shape}")
    a = a[..., :3]
    if a.dtype == np.bool_:
        return a.astype(np.float64)
    if np.issubdtype(a.dtype, np.integer):
        return a.astype(np.float64) / float(np.iinfo(a.dtype).max)
    if np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float64)
        lo, hi = float(a.min()), float(a.max())
        if not (0.0 <= lo and hi <= 1.0):  # also catches NaN
            raise ValueError(f"float images must lie in [0, 1], got values in [{lo:g}, {hi:g}]")
        return a
    raise ValueError(f"unsupported image dtype {a.dtype}")


def _pil_to_array(im) -> np.ndarray:
    """Pixel array of a Pillow image with its bit depth kept (16-bit modes as uint16; P and other modes as
    8-bit RGB through Pillow's ``convert("RGB")``; LA and RGBA keep their alpha, dropped later)."""
    if im.mode in ("I;16", "I;16L", "I;16B", "I;16N"):
        return np.asarray(im).astype(np.uint16)
    if im.mode == "I" and im.format == "PNG":  # a 16-bit PNG opened as int32 holding 0..65535
        return np.asarray(im).astype(np.uint16)
    if im.mode in ("1", "L", "LA", "I", "F", "RGB", "RGBA"):
        return np.asarray(im)
    return np.asarray(im.convert("RGB"))


def _reads_16bit_colour_as_8bit(im) -> bool:
    """Whether Pillow decodes ``im`` (not yet loaded) from 16-bit colour data into 8-bit channels."""
    if im.mode not in ("RGB", "RGBA") or not getattr(im, "tile", None):
        return False
    raw = im.tile[0][3]
    raw = raw[0] if isinstance(raw, tuple) and raw else raw
    return isinstance(raw, str) and ";16" in raw


def _read(file: Path, index, data: bytes | None = None) -> tuple[np.ndarray, list]:
    """``(H, W, 3)`` float64 RGB in [0, 1] of one item and a list of warnings; ``data``: the file's bytes."""
    if file.suffix.lower() == ".npy":
        if data is not None:
            arr = np.load(io.BytesIO(data), allow_pickle=False)
        else:
            arr = np.load(file, mmap_mode="r", allow_pickle=False)
        return _to_float_rgb(arr[index] if index is not None else arr), []
    Image = _import_pil()
    warnings = []
    with Image.open(io.BytesIO(data) if data is not None else file) as im:
        if _reads_16bit_colour_as_8bit(im):
            warnings.append(
                ("16bit-colour", "is a 16-bit colour image, which Pillow reads at 8 bits per channel (save it as .npy)")
            )
        return _to_float_rgb(_pil_to_array(im)), warnings


def _target(size) -> tuple[int, int]:
    th, tw = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
    if th < 1 or tw < 1:
        raise ValueError(f"size must be >= 1 pixel, got {size!r}")
    return th, tw


def _region(h: int, w: int, th: int, tw: int, resize: str) -> tuple[int, int]:
    """(height, width) of the region that is resized to ``(th, tw)``: the crop, the padded image or the image."""
    if resize == "stretch" or h * tw == w * th:
        return h, w
    wider = w * th > h * tw  # wider than the target's aspect ratio
    if resize == "crop":
        return (h, max(1, round(h * tw / th))) if wider else (max(1, round(w * th / tw)), w)
    if resize == "pad":
        return (max(h, round(w * th / tw)), w) if wider else (h, max(w, round(h * tw / th)))
    raise ValueError(f"resize must be one of {RESIZE_MODES}, got {resize!r}")


def _upscale_factor(h: int, w: int, size: int, resize: str) -> float:
    """How much an ``h x w`` image is enlarged on its way to ``size x size`` (> 1: upscaled)."""
    rh, rw = _region(h, w, size, size, resize)
    return size / min(rh, rw)


def resize_image(rgb: torch.Tensor, size, resize: str = "crop") -> torch.Tensor:
    """An image brought to ``size`` by centre crop, mean padding or stretching, with antialiasing.

    Args:
        rgb: ``(C, H, W)`` float image.
        size: target ``S`` (square) or ``(H', W')`` in pixels.
        resize: ``"crop"`` (centre crop to the target's aspect ratio, then resize), ``"pad"`` (pad to it with
            the per-channel mean, then resize) or ``"stretch"`` (resize, aspect ratio not kept).

    Returns:
        ``(C, H', W')``, resampled bilinearly with ``antialias=True`` (a triangle filter as wide as the
        downscaling factor); unchanged when already of that size.

    Example:
        >>> resize_image(torch.rand(3, 40, 80), 16).shape
        torch.Size([3, 16, 16])
    """
    if resize not in RESIZE_MODES:
        raise ValueError(f"resize must be one of {RESIZE_MODES}, got {resize!r}")
    th, tw = _target(size)
    c, h, w = rgb.shape
    rh, rw = _region(h, w, th, tw, resize)
    if resize == "crop":
        top, left = (h - rh) // 2, (w - rw) // 2
        rgb = rgb[:, top : top + rh, left : left + rw]
    elif resize == "pad" and (rh, rw) != (h, w):
        canvas = rgb.mean(dim=(-2, -1), keepdim=True).expand(c, rh, rw).clone()
        top, left = (rh - h) // 2, (rw - w) // 2
        canvas[:, top : top + h, left : left + w] = rgb
        rgb = canvas
    if rgb.shape[-2:] != (th, tw):
        rgb = torch.nn.functional.interpolate(
            rgb[None], size=(th, tw), mode="bilinear", align_corners=False, antialias=True
        )[0]
    return rgb


def load_image(file: Path, index, size, resize: str = "crop") -> torch.Tensor:
    """One image as RGB in [0, 1] at the front end's size (module docstring: modes, scaling, resizing).

    Args:
        file: an image file or a ``.npy`` file.
        index: the position in a ``.npy`` stack, or None.
        size: target ``S`` (square) or ``(H, W)`` in pixels.
        resize: ``"crop"``, ``"pad"`` or ``"stretch"`` (:func:`resize_image`).

    Returns:
        ``(3, H, W)`` float64 tensor.

    Raises:
        ValueError: float values outside [0, 1], or an unsupported shape or dtype.
        ImportError: an image file without Pillow installed (the message names the extra to install).
    """
    arr, _ = _read(Path(file), index)
    t = torch.as_tensor(arr).permute(2, 0, 1)
    return resize_image(t, size, resize).clamp(0.0, 1.0)


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (a no-op where folders cannot be opened, e.g. Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


_UMASK = os.umask(0o022)  # read once, at import (os.umask can only be read by setting it)
os.umask(_UMASK)


def _plain_file_mode(fd: int) -> None:
    """The mode ``open()`` would give (0666 less the umask): ``mkstemp`` makes 0600, which kept results from the
    other users of a shared machine."""
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)
    except (AttributeError, OSError):  # pragma: no cover - no fchmod (Windows)
        pass


def _write_atomic(path: Path, mode: str, write) -> None:
    """``write(f)`` to a temporary file in ``path``'s folder (opened with ``mode``), ``fsync``, then
    ``os.replace`` onto ``path`` and ``fsync`` the folder: a cut write never leaves a half file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        _plain_file_mode(fd)
        with os.fdopen(fd, mode) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(path.parent)


def _save_npz_atomic(path: Path, **arrays) -> None:
    """``np.savez`` written atomically (:func:`_write_atomic`)."""
    _write_atomic(path, "wb", lambda f: np.savez(f, **arrays))


def _save_json_atomic(path: Path, obj) -> None:
    """JSON written atomically (:func:`_write_atomic`)."""
    _write_atomic(path, "w", lambda f: json.dump(obj, f, sort_keys=True))


class _Lock:
    """Exclusive ``fcntl.flock`` on ``path`` (created, holding the owner's PID); refused when held elsewhere."""

    def __init__(self, path: Path, log):
        self.path, self.fd = Path(path), None
        try:
            import fcntl
        except ImportError:  # Windows
            log(f"warning: no fcntl on this platform: a second run writing {path} at the same time is not detected")
            return
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                owner = self._pid(fd)
                os.close(fd)
                who = f"PID {owner}" if owner is not None else "another process"
                raise ValueError(
                    f"another evaluate ({who}) is writing this output (lock {self.path}): wait for it to end, "
                    "or choose another --out"
                ) from None
            try:  # the previous owner may have removed the file between our open and flock: lock the new one
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        previous = self._pid(fd)
        if previous is not None:
            log(f"taking over the lock {self.path} left by PID {previous}, which no longer holds it")
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        os.fsync(fd)
        self.fd = fd

    @staticmethod
    def _pid(fd):
        try:
            return int(os.pread(fd, 32, 0).decode().strip())
        except (OSError, ValueError):
            return None

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            os.unlink(self.path)  # removed while still held, so no one locks a file about to vanish
        except OSError:
            pass
        os.close(self.fd)
        self.fd = None


class ResumeRefused(ValueError):
    """The saved progress was made for other inputs or settings (the message says which)."""


def _settings(images, items, preset, cfg, resize, dtype, rank, world_size) -> dict:
    names = "\n".join(name for name, _, _ in items)
    return {
        "images": str(Path(images).resolve()),
        "n_items": len(items),
        "names_sha256": hashlib.sha256(names.encode()).hexdigest(),
        "preset": preset,
        "config": cfg,
        "resize": resize,
        "dtype": dtype,
        "rank": rank,
        "world_size": world_size,
    }


_SETTING_LABELS = {
    "images": "--images (resolved path)",
    "n_items": "number of images",
    "names_sha256": "list of image names",
    "config": "preset configuration",
    "resize": "--resize",
    "dtype": "--dtype",
    "preset": "--preset",
}


def _refuse(parts: Path, why: str):
    return ResumeRefused(
        f"cannot resume from {parts}: {why}. Rerun with --restart to discard the saved progress, or choose "
        "another --out"
    )


def _read_shard(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {
            "names": [str(n) for n in z["names"]],
            "responses": np.array(z["responses"]),
            "source_shape_px": np.array(z["source_shape_px"]).reshape(-1, 2),
            "failed": [str(n) for n in z["failed"]],
            "failed_reasons": [str(r) for r in z["failed_reasons"]],
            "files": json.loads(str(z["files"])),
        }


def _shard_index(path: Path) -> int:
    """``k`` of ``batch-k.npz`` (also of ``batch-k.npz.corrupt``)."""
    return int(path.name.split(".")[0].split("-")[1])


def _load_progress(parts: Path, settings: dict, log) -> list:
    """The saved batches in ``parts`` (checked against ``settings`` and the files), oldest first."""
    for tmp in parts.glob(".*.tmp"):  # cut writes of a killed run
        tmp.unlink()
    try:
        manifest = json.loads((parts / "manifest.json").read_text())
    except (OSError, ValueError) as e:
        raise _refuse(parts, f"its manifest.json cannot be read ({type(e).__name__}: {e})") from None
    if manifest.get("format") != _FORMAT:
        raise _refuse(parts, f"it has format {manifest.get('format')!r}, this version writes {_FORMAT}")
    saved = manifest.get("settings", {})
    diffs = []
    for key in settings:
        if saved.get(key) != settings[key]:
            label = _SETTING_LABELS.get(key, key)
            if key == "names_sha256":
                diffs.append(f"the {label} differs")
            else:
                diffs.append(f"{label} was {saved.get(key)!r}, now {settings[key]!r}")
    if diffs:
        raise _refuse(parts, "it was made for other inputs or settings: " + "; ".join(diffs))
    shards = []
    for path in sorted(parts.glob("batch-*.npz"), key=_shard_index):
        try:
            shards.append(_read_shard(path))
        except Exception as e:  # written atomically, so only outside damage gets here: redo its items
            aside = path.with_name(path.name + ".corrupt")
            os.replace(path, aside)
            log(
                f"warning: unreadable batch file {path} ({type(e).__name__}: {e}): moved to {aside}, "
                "its items are redone"
            )
    files = {}
    for shard in shards:
        files.update(shard["files"])
    touched = 0
    for key, (size, mtime_ns, digest) in files.items():
        try:
            st = os.stat(key)
        except OSError:
            raise _refuse(parts, f"{key} was processed but cannot be found now") from None
        if st.st_size != size:
            raise _refuse(parts, f"{key} changed since it was processed (size {size} then, {st.st_size} bytes now)")
        if st.st_mtime_ns != mtime_ns:
            if digest is not None and _sha256_file(Path(key)) != digest:
                raise _refuse(parts, f"{key} changed since it was processed (its SHA-256 differs)")
            touched += 1
    if touched:
        log(f"{touched} processed file(s) have a new modification time but the same contents: not redone")
    return shards


class _Images(torch.utils.data.Dataset):
    """Items read (and hashed from the same bytes) in the DataLoader's workers."""

    def __init__(self, items, size, resize):
        self.items, self.size, self.resize = items, size, resize

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        name, file, index = self.items[i]
        rec = {"name": name, "file": str(file), "x": None, "err": "", "shape": None, "warn": []}
        rec["stat"] = rec["sha256"] = None
        why = _skip_reason(Path(file))
        if why is not None:  # a link loop, a dangling link, a name that is not UTF-8, a FIFO, an empty file...
            rec["err"] = why
            return rec
        try:
            rec["file"] = str(Path(file).resolve())
            st = os.stat(file)
            rec["stat"] = (st.st_size, st.st_mtime_ns)
            data = None
            if index is None:  # one image per file: hash the bytes that are decoded
                data = Path(file).read_bytes()
                rec["sha256"] = hashlib.sha256(data).hexdigest()
            arr, rec["warn"] = _read(Path(file), index, data)
            rec["shape"] = arr.shape[:2]
            rgb = torch.as_tensor(arr).permute(2, 0, 1)
            rec["x"] = resize_image(rgb, self.size, self.resize).clamp(0.0, 1.0)
        except Exception as e:  # a corrupt file is reported, not fatal
            # without the in-memory buffer's address Pillow puts in its message (reruns give the same output)
            if isinstance(e, OSError) and e.strerror:  # (its message repeats the path, which is the item's name)
                message = f"cannot be read ({type(e).__name__}: {e.strerror})"
            else:
                message = f"{type(e).__name__}: {re.sub(r'<_io.BytesIO object at 0x[0-9a-f]+>', name, str(e))}"
            rec["x"], rec["err"] = None, _text(message)
        return rec


def _collate(batch):
    return batch


def _run_batch(fe, batch, device, dtype: str):
    """One batch: (names done, their responses (B, N) as ``dtype``, names failed, their reasons)."""
    good = [r for r in batch if r["x"] is not None]
    bad = [r for r in batch if r["x"] is None]
    exc = np.zeros((0, fe.sampler.n_cones), dtype=dtype)
    if good:
        rgb = torch.stack([r["x"] for r in good]).to(device=device, dtype=DTYPES[dtype])
        with torch.no_grad():
            y = fe(rgb).cpu().numpy()
        with np.errstate(over="ignore"):
            exc = y.astype(dtype)
        if not np.isfinite(exc).all() and np.isfinite(y).all():
            raise ValueError(
                f"--dtype {dtype} cannot hold these responses (largest {float(np.abs(y).max()):g}; "
                f"float16 holds up to {float(np.finfo(np.float16).max):g}): use --dtype float32"
            )
    return [r["name"] for r in good], exc, [r["name"] for r in bad], [r["err"] for r in bad]


class EvaluationInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`evaluate`: ``done`` of ``total`` items are saved in the folder ``partial``."""

    def __init__(self, done: int, total: int, partial: Path):
        super().__init__(f"{done} of {total} images done, progress saved in {partial}")
        self.done, self.total, self.partial = done, total, partial


def _check_out_and_device(out: Path, device) -> None:
    if not out.parent.is_dir():
        raise ValueError(f"output folder {out.parent} does not exist (create it first), for --out {out}")
    if out.is_dir():
        raise ValueError(f"--out {out} is a folder; give a file name, e.g. {out / 'responses.npz'}")
    if not os.access(out.parent, os.W_OK | os.X_OK):
        raise ValueError(f"output folder {out.parent} is not writable, for --out {out}")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"invalid --device {device!r}: {e}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {device}: CUDA is not available on this machine (use --device cpu)")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"--device {device}: only {torch.cuda.device_count()} CUDA device(s) here")


def _build_front_end(cfg: dict, device) -> FrontEnd:
    """The preset's front end, in evaluation mode, on ``device``."""
    return FrontEnd.human(**cfg).to(device).eval()


def _progress_bar(total: int, initial: int):
    try:
        from tqdm import tqdm
    except ImportError:
        print(f"note: no progress bar: tqdm is not installed ({INSTALL_HINT} adds it)", file=sys.stderr)
        return None
    return tqdm(total=total, initial=initial, unit="img", file=sys.stderr)


def _text_log(log):
    """``log`` given each message as text that encodes to UTF-8 (:func:`_text`): a path or name that is not UTF-8
    would otherwise make ``print`` raise ``UnicodeEncodeError`` on a UTF-8 stdout."""
    return lambda message: log(_text(str(message)))


def evaluate(
    images,
    out,
    *,
    preset: str = "human-2deg",
    batch_size: int = 8,
    device: str = "cpu",
    workers: int = 0,
    resize: str = "crop",
    dtype: str = "float32",
    restart: bool = False,
    progress: bool = True,
    rank: int | None = None,
    world_size: int | None = None,
    log=print,
) -> dict:
    """Cone excitations of a preset front end for every image in a folder or ``.npy`` stack (module docstring).

    Args:
        images: a folder of images or a ``.npy`` file.
        out: the output ``.npz`` file; its folder must exist.
        preset: a key of :data:`PRESETS`.
        batch_size: images per batch (and per saved progress file).
        device: torch device.
        workers: DataLoader worker processes reading the images.
        resize: ``"crop"``, ``"pad"`` or ``"stretch"`` (:func:`resize_image`).
        dtype: ``"float32"``, ``"float64"`` or ``"float16"``: the stored responses' dtype.
        restart: discard saved progress (otherwise it is resumed, or refused when made for other inputs).
        progress: show a tqdm progress bar on stderr.
        rank, world_size: this process's share, items ``rank::world_size``, written to
            :func:`shard_path` (``FILE.rankR-of-W.npz``) and not merged. By default they come from the process
            group: the caller's (when ``torch.distributed`` is initialized), else one that this call starts from
            ``torchrun``'s environment when ``WORLD_SIZE > 1`` (gloo on the CPU, nccl on CUDA, where ``--device
            cuda`` means ``cuda:LOCAL_RANK``) and destroys at the end. In a group every rank must call
            ``evaluate`` (a collective): each writes its shard, and rank 0 merges them into ``out``
            (:func:`merge_shards`), then every rank removes its own shard. Else 0 of 1.
        log: receives the messages (skipped files, warnings, resume counts, the summary).

    Returns:
        ``{"processed", "new", "resumed", "failed", "upscaled", "images_per_s", "out"}``; in a group, every rank
        returns the totals over the ranks and the merged ``out`` (``images_per_s``: the ranks' rates summed).

    Raises:
        ValueError: bad arguments, no output folder, no such device, no (readable) image, no Pillow for image
            files, the output locked by another run, or saved progress from other inputs
            (:class:`ResumeRefused`); in a group, also on every rank when another rank failed (naming it and
            why), the rank's progress kept for a rerun.
        EvaluationInterrupted: Ctrl-C; the batches done so far are saved.
    """
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    for name, value, least in (("batch_size", batch_size, 1), ("workers", workers, 0)):
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
        if value < least:
            raise ValueError(f"{name} must be an integer >= {least}, got {value}")
    if resize not in RESIZE_MODES:
        raise ValueError(f"resize must be one of {RESIZE_MODES}, got {resize!r}")
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {tuple(DTYPES)}, got {dtype!r}")
    log = _text_log(log)
    out = Path(out)
    dist = torch.distributed
    started = False  # whether this call started the process group (and so destroys it)
    if rank is None and world_size is None:
        if dist.is_available() and dist.is_initialized():
            rank, world_size = dist.get_rank(), dist.get_world_size()
            grouped = world_size > 1
        else:
            rank, world_size, local_rank = _ranks_from_env()
            grouped = started = world_size > 1
            if started:
                device = _rank_device(device, local_rank)
    else:
        rank, world_size, grouped = (0 if rank is None else rank), (1 if world_size is None else world_size), False
    for name, value, least in (("rank", rank, 0), ("world_size", world_size, 1)):
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
        if value < least:
            raise ValueError(f"{name} must be an integer >= {least}, got {value}")
    if rank >= world_size:
        raise ValueError(f"rank must be < world_size, got rank {rank} of world_size {world_size}")
    _check_out_and_device(out, device)
    if started:
        backend = "nccl" if torch.device(device).type == "cuda" else "gloo"
        if backend == "nccl":
            torch.cuda.set_device(torch.device(device))
        try:
            dist.init_process_group(
                backend, init_method="env://", rank=rank, world_size=world_size, timeout=DIST_TIMEOUT
            )
        except ValueError as e:  # e.g. no MASTER_ADDR / MASTER_PORT
            raise ValueError(f"cannot start the process group (WORLD_SIZE={world_size}, {backend}): {e}") from None
    run = dict(
        preset=preset,
        batch_size=batch_size,
        device=device,
        workers=workers,
        resize=resize,
        dtype=dtype,
        restart=restart,
        progress=progress,
        log=log,
    )
    try:
        if not grouped:
            return _evaluate_share(images, out, rank, world_size, keep_parts=False, **run)
        return _evaluate_grouped(images, out, rank, world_size, **run)
    finally:
        if started:
            dist.destroy_process_group()


#: How long a rank that has finished waits for the others (the collectives' timeout) when :func:`evaluate` starts
#: the process group: a resumed run can leave one rank hours of work behind another.
DIST_TIMEOUT = datetime.timedelta(days=7)


def _ranks_from_env() -> tuple[int, int, int]:
    """``(RANK, WORLD_SIZE, LOCAL_RANK)`` set by ``torchrun`` (``(0, 1, 0)`` where ``WORLD_SIZE`` is not set)."""
    env = {}
    for key, default in (("WORLD_SIZE", "1"), ("RANK", None), ("LOCAL_RANK", "0")):
        text = os.environ.get(key, default)
        if text is None:
            text = "0" if env["WORLD_SIZE"] == 1 else None
        if text is None:
            raise ValueError(f"WORLD_SIZE={env['WORLD_SIZE']} is set but RANK is not (start the ranks with torchrun)")
        try:
            env[key] = int(text)
        except ValueError:
            raise ValueError(f"environment variable {key} must be an integer, got {text!r}") from None
    if env["WORLD_SIZE"] > 1 and not torch.distributed.is_available():
        raise ValueError(f"WORLD_SIZE={env['WORLD_SIZE']}, but this PyTorch has no torch.distributed")
    return env["RANK"], env["WORLD_SIZE"], env["LOCAL_RANK"]


def _rank_device(device: str, local_rank: int) -> str:
    """``--device cuda`` (no index) under torchrun: this rank's GPU on its node, ``cuda:LOCAL_RANK``."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        return device  # refused by _check_out_and_device
    return f"cuda:{local_rank}" if dev.type == "cuda" and dev.index is None else device


def shard_path(out, rank: int, world_size: int) -> Path:
    """Rank ``rank``'s share of the output ``out`` when ``world_size`` processes evaluate: ``FILE.rankR-of-W.npz``.

    Its progress folder and lock are this path with ``.parts`` and ``.lock`` appended.

    Example:
        >>> shard_path("res/out.npz", 1, 4).name
        'out.rank1-of-4.npz'
    """
    out = Path(out)
    return out.with_name(f"{out.stem}.rank{rank}-of-{world_size}{out.suffix}")


def _list_checked(images) -> list:
    """:func:`list_items`, refusing an empty list and image files without Pillow."""
    all_items = list_items(Path(images))
    if not all_items:
        looked = ", ".join(sorted(IMAGE_SUFFIXES | {".npy"}))
        raise ValueError(f"no images found in {_text(str(images))} (looked for {looked})")
    if any(Path(f).suffix.lower() != ".npy" for _, f, _ in all_items):
        try:
            _import_pil()
        except ImportError as e:
            raise ValueError(f"{_text(str(images))} holds image files: {e}") from None
    return all_items


def _evaluate_share(images, out, rank, world_size, *, keep_parts, all_items=None, lock=True, **run):
    """Items ``rank::world_size`` of the listing into ``out``, or for ``world_size > 1`` into its
    :func:`shard_path`; with ``lock``, under the output's lock (else the caller holds it)."""
    if all_items is None:
        all_items = _list_checked(images)
    if world_size > 1:
        out = shard_path(out, rank, world_size)
    items = all_items[rank::world_size]
    cfg = PRESETS[run["preset"]]
    settings = _settings(images, items, run["preset"], cfg, run["resize"], run["dtype"], rank, world_size)
    held = _Lock(out.with_name(out.name + ".lock"), run["log"]) if lock else None
    try:
        return _evaluate_locked(
            items,
            images,
            out,
            out.with_name(out.name + ".parts"),
            settings,
            cfg,
            cfg["image_size"],
            run["batch_size"],
            run["device"],
            run["workers"],
            run["restart"],
            run["progress"],
            run["log"],
            keep_parts,
        )
    finally:
        if held is not None:
            held.release()


def _evaluate_grouped(images, out, rank, world_size, *, log, progress, **run):
    """One rank of a process group: its shard (:func:`shard_path`), then, on rank 0, the shards merged into ``out``.

    Every rank calls it (a collective): each learns the others' outcome (``all_gather_object``), so an error on
    one rank ends every rank with an error instead of leaving them waiting.
    """
    dist = torch.distributed
    prefix = f"rank {rank} of {world_size}: "

    def ranked(message):
        log(prefix + message)

    shard = shard_path(out, rank, world_size)
    shard_lock = out_lock = None
    summary, error, names = None, None, None
    try:
        if rank == 0:  # the merged output's lock, against a second job (or a single process) on the same --out
            out_lock = _Lock(out.with_name(out.name + ".lock"), ranked)
        all_items = _list_checked(images)
        names = [name for name, _, _ in all_items]
        shard_lock = _Lock(shard.with_name(shard.name + ".lock"), ranked)
        summary = _evaluate_share(
            images,
            out,
            rank,
            world_size,
            keep_parts=True,
            all_items=all_items,
            lock=False,
            log=ranked,
            progress=progress and rank == 0,
            **run,
        )
    except Exception as e:  # told to the other ranks below, then raised
        error = e
    digest = None if names is None else hashlib.sha256("\n".join(names).encode()).hexdigest()
    outcomes = [None] * world_size
    try:
        dist.all_gather_object(
            outcomes, (None if error is None else f"{type(error).__name__}: {error}", digest, summary)
        )
        failed = [(r, why) for r, (why, _, _) in enumerate(outcomes) if why is not None]
        if error is not None:
            raise error
        if failed:
            r, why = failed[0]
            raise ValueError(f"rank {r} of {world_size} failed ({why}); this rank's progress is kept")
        if len({d for _, d, _ in outcomes}) > 1:
            raise ValueError(
                f"the ranks listed different images in {_text(str(images))} (was the folder changed while they "
                "started?); their progress is kept: rerun the same command"
            )
        merged, why = None, None
        if rank == 0:
            try:
                merged = merge_shards(out, world_size, names, log=ranked)
            except (ValueError, OSError) as e:
                why = e
        box = [(None if why is None else str(why), merged, isinstance(why, _NothingReadable))]
        dist.broadcast_object_list(box, src=0)
        why_text, merged, nothing = box[0]
        if why_text is None or nothing:  # merged (or nothing to merge): this rank's shard is no longer needed
            shutil.rmtree(shard.with_name(shard.name + ".parts"), ignore_errors=True)
            shard.unlink(missing_ok=True)
        if why is not None:
            raise why
        if why_text is not None:
            raise ValueError(f"rank 0 could not merge the shards into {_text(str(out))} ({why_text})")
    finally:
        for lock in (shard_lock, out_lock):
            if lock is not None:
                lock.release()
    rates = [s["images_per_s"] for _, _, s in outcomes]
    total = {k: sum(s[k] for _, _, s in outcomes) for k in ("new", "resumed", "upscaled")}
    return {**merged, **total, "images_per_s": sum(rates), "out": str(out)}


def _evaluate_locked(
    items, images, out, parts, settings, cfg, size, batch_size, device, workers, restart, progress, log, keep_parts
):
    resize, dtype, preset = settings["resize"], settings["dtype"], settings["preset"]
    if restart and parts.exists():
        shutil.rmtree(parts)
        log(f"--restart: discarded the saved progress in {parts}")
    shards = []
    if parts.exists() and ((parts / "manifest.json").exists() or any(parts.glob("batch-*"))):
        shards = _load_progress(parts, settings, log)
    else:  # (a folder without manifest nor batches: a run killed before it saved anything)
        parts.mkdir(exist_ok=True)
        _save_json_atomic(parts / "manifest.json", {"format": _FORMAT, "settings": settings})
    fe = _build_front_end(cfg, device)
    n_cones = fe.sampler.n_cones
    order = {name: i for i, (name, _, _) in enumerate(items)}
    saved = {}  # name -> (response, source shape), or (None, reason) for a failure of this run
    for shard in shards:  # failures of earlier runs are retried (the file may have been fixed since)
        for n, r, s in zip(shard["names"], shard["responses"], shard["source_shape_px"]):
            if n in order:
                saved[n] = (r, s)
    resumed = len(saved)
    next_shard = 1 + max((_shard_index(p) for p in parts.glob("batch-*.npz*")), default=-1)
    todo = [it for it in items if it[0] not in saved]
    if shards:
        retried = len({n for shard in shards for n in shard["failed"] if n in order and n not in saved})
        log(
            f"resuming from {parts}: {resumed} of {len(items)} images done in {len(shards)} saved batch(es); "
            f"{len(todo)} to do ({retried} of them failed before and {'is' if retried == 1 else 'are'} retried)"
        )
    loader = torch.utils.data.DataLoader(
        _Images(todo, size, resize), batch_size=batch_size, num_workers=workers, collate_fn=_collate
    )
    stack_hashes = {}  # .npy stacks are hashed once per run, in this process
    warned = {}  # warning kind -> count
    upscaled_seen = False
    bar = _progress_bar(len(items), resumed) if progress else None
    t0, n_new = time.perf_counter(), 0
    try:
        for batch in loader:
            names, exc, bad, why = _run_batch(fe, batch, device, dtype)
            for n, err in zip(bad, why):
                log(f"skipped {n}: {err}")
            files, shapes = {}, {}
            for r in batch:
                if r["x"] is not None:  # the files of saved results, checked on resume
                    digest = r["sha256"]
                    if digest is None and r["file"] not in stack_hashes:
                        stack_hashes[r["file"]] = _sha256_file(Path(r["file"]))
                    files[r["file"]] = [*r["stat"], digest or stack_hashes[r["file"]]]
                for kind, text in r["warn"]:
                    warned[kind] = warned.get(kind, 0) + 1
                    if warned[kind] == 1:
                        log(f"warning: {r['name']} {text} (further such files are counted, not named)")
                if r["x"] is not None:
                    h, w = shapes[r["name"]] = r["shape"]
                    if not upscaled_seen and _upscale_factor(h, w, size, resize) > 1:
                        upscaled_seen = True
                        log(
                            f"warning: {r['name']} ({h}x{w} px) is upscaled to {size}x{size} px: it has less "
                            "detail than the front end resolves (further upscaled images are counted)"
                        )
            shape_arr = np.array([shapes[n] for n in names], dtype=np.int64).reshape(len(names), 2)
            _save_npz_atomic(
                parts / f"batch-{next_shard:06d}.npz",
                names=np.array(names, dtype=str),
                responses=exc.reshape(len(names), n_cones),
                source_shape_px=shape_arr,
                failed=np.array(bad, dtype=str),
                failed_reasons=np.array(why, dtype=str),
                files=np.array(json.dumps(files, sort_keys=True)),
            )
            next_shard += 1
            for n, r, s in zip(names, exc, shape_arr):
                saved[n] = (r, s)
            for n, err in zip(bad, why):
                saved[n] = (None, err)
            n_new += len(names)
            if bar is not None:
                bar.update(len(batch))
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        raise EvaluationInterrupted(len(saved), len(items), parts) from None
    if bar is not None:
        bar.close()
    missing = [name for name, _, _ in items if name not in saved]
    extra = [name for name in saved if name not in order]
    if missing or extra:  # cannot happen: the saved names are checked against the item list
        raise RuntimeError(f"internal error: {len(missing)} image(s) missing, {len(extra)} unexpected in {parts}")
    ranked = sorted(saved, key=order.__getitem__)
    done = [n for n in ranked if saved[n][0] is not None]
    failed = [n for n in ranked if saved[n][0] is None]
    if not done and settings["world_size"] == 1:  # every file failed: an error, not an empty result
        shutil.rmtree(parts, ignore_errors=True)
        raise _NothingReadable(
            f"no readable image in {_text(str(images))} ({len(failed)} file(s) failed, see the messages above)"
        )
    rate = n_new / max(time.perf_counter() - t0, 1e-9)
    s = fe.sampler
    _save_npz_atomic(
        out,
        names=np.array(done, dtype=str),
        responses=np.array([saved[n][0] for n in done], dtype=dtype).reshape(len(done), n_cones),
        source_shape_px=np.array([saved[n][1] for n in done], dtype=np.int64).reshape(len(done), 2),
        failed=np.array(failed, dtype=str),
        failed_reasons=np.array([saved[n][1] for n in failed], dtype=str),
        preset=np.array(preset),
        config=np.array(json.dumps(cfg)),
        resize=np.array(resize),
        positions_deg=s.positions_deg.cpu().numpy(),
        cone_types=s.cone_types.cpu().numpy(),
        wavelengths_nm=s.wavelengths_nm.cpu().numpy(),
        integration_time_s=np.array(s.integration_time_s),
        rank=np.array(settings["rank"]),
        world_size=np.array(settings["world_size"]),
    )
    if not keep_parts:  # (a rank of a group keeps them until its shard is merged)
        shutil.rmtree(parts, ignore_errors=True)
    for kind, count in warned.items():
        if count > 1:
            log(f"warning: {count} files had the warning of kind {kind!r} above")
    factors = [(_upscale_factor(*saved[n][1], size, resize), n) for n in done]
    upscaled = sum(f > 1 for f, _ in factors)
    if upscaled:
        factor, name = max(factors)
        h, w = saved[name][1]
        log(f"warning: {upscaled} of {len(done)} images were upscaled (most: {name}, {h}x{w} px, x{factor:.3g})")
    log(
        f"saved {len(done)} images ({len(failed)} failed) to {out}: {n_new} new, {resumed} resumed; {rate:.1f} images/s"
    )
    return {
        "processed": len(done),
        "new": n_new,
        "resumed": resumed,
        "failed": len(failed),
        "upscaled": upscaled,
        "images_per_s": rate,
        "out": str(out),
    }


class _NothingReadable(ValueError):
    """Every item failed: an error, and nothing is written."""


#: The keys of an output file that every shard of one run holds equal (the mosaic, the settings).
_SHARED_KEYS = ("preset", "config", "resize", "positions_deg", "cone_types", "wavelengths_nm", "integration_time_s")


def merge_shards(out, world_size: int, names, *, log=print) -> dict:
    """The ``world_size`` shards of ``out`` (:func:`shard_path`) merged into ``out``, in input order.

    :func:`evaluate` calls it on rank 0 of a process group once every rank has written its shard. The merged file
    is what one process writes: the same keys, items in the order of ``names``, ``rank`` 0 of ``world_size`` 1.
    The shards are read, not removed.

    Args:
        out: the output ``.npz`` file.
        world_size: how many shards there are.
        names: every item's name in input order (``[n for n, _, _ in list_items(images)]``).
        log: receives the summary line.

    Returns:
        ``{"processed", "failed", "out"}``.

    Raises:
        ValueError: a shard is missing or unreadable, the shards were made with other settings or mosaics, their
            items are not exactly ``names``, or no item was processed (nothing is written then).
    """
    out = Path(out)
    shards = []
    for r in range(world_size):
        path = shard_path(out, r, world_size)
        try:
            with np.load(path, allow_pickle=False) as z:
                shards.append({k: z[k] for k in z.files})
        except FileNotFoundError:
            raise ValueError(f"shard {_text(str(path))} of rank {r} is missing") from None
        except Exception as e:
            raise ValueError(f"shard {_text(str(path))} of rank {r} cannot be read ({type(e).__name__}: {e})") from None
        if (int(shards[-1]["rank"]), int(shards[-1]["world_size"])) != (r, world_size):
            raise ValueError(f"{_text(str(path))} is not rank {r} of {world_size}")
    for key in _SHARED_KEYS:
        for r, shard in enumerate(shards[1:], start=1):
            if shard[key].shape != shards[0][key].shape or not np.array_equal(shard[key], shards[0][key]):
                raise ValueError(f"the shards of {_text(str(out))} differ: rank {r}'s {key} is not rank 0's")
    order = {name: i for i, name in enumerate(names)}
    done = [(str(n), sh["responses"][i], sh["source_shape_px"][i]) for sh in shards for i, n in enumerate(sh["names"])]
    failed = [(str(n), str(why)) for sh in shards for n, why in zip(sh["failed"], sh["failed_reasons"])]
    found = [n for n, _, _ in done] + [n for n, _ in failed]
    if len(found) != len(order) or set(found) != set(order):
        raise ValueError(
            f"the shards of {_text(str(out))} hold {len(found)} items, not the {len(order)} listed "
            f"({len(set(found) - set(order))} unknown, {len(set(order) - set(found))} missing)"
        )
    if not done:
        raise _NothingReadable(f"no readable image ({len(failed)} file(s) failed, see the messages above)")
    done.sort(key=lambda d: order[d[0]])
    failed.sort(key=lambda f: order[f[0]])
    n_cones = shards[0]["positions_deg"].shape[0]
    _save_npz_atomic(
        out,
        names=np.array([n for n, _, _ in done], dtype=str),
        responses=np.stack([r for _, r, _ in done]).reshape(len(done), n_cones),
        source_shape_px=np.stack([s for _, _, s in done]).astype(np.int64).reshape(len(done), 2),
        failed=np.array([n for n, _ in failed], dtype=str),
        failed_reasons=np.array([why for _, why in failed], dtype=str),
        **{key: shards[0][key] for key in _SHARED_KEYS},
        rank=np.array(0),
        world_size=np.array(1),
    )
    log(f"merged the {world_size} shards into {out}: {len(done)} images ({len(failed)} failed)")
    return {"processed": len(done), "failed": len(failed), "out": str(out)}


def _preset_lines() -> str:
    return "; ".join(
        f"{name}: {c['image_size']}x{c['image_size']} px, {c['field_of_view_deg']:g} deg field of view"
        for name, c in PRESETS.items()
    )


def main(argv=None) -> int:
    """``python -m retinatorch evaluate ...``; returns the exit status (module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m retinatorch")
    sub = parser.add_subparsers(dest="command", required=True)
    ev = sub.add_parser(
        "evaluate",
        help="cone excitations for a folder of images or a .npy stack",
        description="Cone excitations of a human front end for every image in a folder (or a .npy stack), "
        "written to one .npz file. Each batch is saved as it is done in OUT.parts/; rerunning the same "
        "command resumes (refused when the inputs changed; see --restart). Presets: " + _preset_lines() + ". "
        f"Image files need Pillow, the progress bar tqdm: {INSTALL_HINT}.",
    )
    ev.add_argument("--images", required=True, help="folder of images (PNG, JPEG, ..., .npy) or one .npy stack")
    ev.add_argument("--out", required=True, help="output .npz file; its folder must exist")
    ev.add_argument(
        "--preset",
        default="human-2deg",
        choices=sorted(PRESETS),
        help="front-end size; images are resized to it (" + _preset_lines() + ") (default: %(default)s)",
    )
    ev.add_argument(
        "--resize",
        default=RESIZE_MODES[0],
        choices=RESIZE_MODES,
        help="how images reach the preset's size: crop = centre crop to its aspect ratio, then resize; "
        "pad = pad to it with the image's mean colour, then resize; stretch = resize, aspect ratio not kept. "
        "Antialiased; smaller images are upscaled with a warning (default: %(default)s)",
    )
    ev.add_argument(
        "--dtype",
        default="float32",
        choices=tuple(DTYPES),
        help="dtype of the stored responses (float64 also computes in float64) (default: %(default)s)",
    )
    ev.add_argument("--batch-size", type=int, default=8, help="images per batch (default: %(default)s)")
    ev.add_argument("--device", default="cpu", help="torch device, e.g. cpu, cuda, cuda:1 (default: %(default)s)")
    ev.add_argument(
        "--workers", type=int, default=0, help="DataLoader worker processes reading images (default: %(default)s)"
    )
    ev.add_argument(
        "--restart",
        action="store_true",
        help="discard the progress saved in OUT.parts/ and start over (default: resume it; a resume from other "
        "inputs is refused)",
    )
    ev.add_argument("--no-progress", action="store_true", help="no progress bar on stderr (default: show one)")
    args = parser.parse_args(argv)
    try:
        evaluate(
            args.images,
            args.out,
            preset=args.preset,
            batch_size=args.batch_size,
            device=args.device,
            workers=args.workers,
            resize=args.resize,
            dtype=args.dtype,
            restart=args.restart,
            progress=not args.no_progress,
        )
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except EvaluationInterrupted as e:
        print(f"interrupted: {e}; run the same command to resume", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("interrupted (nothing saved beyond the last batch); run the same command to resume", file=sys.stderr)
        return 130
    return 0
