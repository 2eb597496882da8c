"""Batch stimulus evaluation: stream a folder of images (or a ``.npy`` stack) through a front end.

``python -m retinatorch evaluate --images DIR --out FILE.npz --preset human-2deg --batch-size 8``

- Images are read with Pillow (PNG, JPEG, ...; ``.npy`` files hold one ``(H, W, 3)`` image or a stack
  ``(N, H, W, 3)``, in a folder too: one item per image, named ``file.npy[i]``), converted to RGB in [0, 1] and
  resized to the preset's size. Pixels are scaled by dtype: uint8 /255, uint16 (16-bit PNGs included) /65535,
  bool as 0/1, other integers by their dtype's maximum; float images must already lie in [0, 1].
- A folder with no image (or none readable) is an error (exit status 2), and nothing is written.
- A file that cannot be read is reported (name and reason) and skipped; the rest are processed.
- After every batch the results so far go to ``FILE.partial.npz``; a rerun with the same arguments
  resumes from it, and the final ``FILE.npz`` replaces it: ``responses (M, N)`` excitations,
  ``names (M,)``, ``failed``/``failed_reasons``, the mosaic (positions, types) and the preset.
  Every file is written to a temporary file in the same folder and then renamed over the target, so a cut
  write never leaves a half file. The partial file records a fingerprint of the inputs (resolved path, size
  and mtime of each file, the preset and its config); it is reused only when that matches, otherwise (or when
  it cannot be read: it is then moved aside as ``FILE.partial.npz.corrupt``) a warning is printed and the
  run starts over. Ctrl-C saves the progress and exits with status 130; rerun the same command to resume.
- Scaling out: the modules run unchanged on CUDA (``--device cuda``); under ``torch.distributed``
  (e.g. ``torchrun --nproc_per_node 2 -m retinatorch evaluate ...``) each rank takes every
  ``world_size``-th image and writes ``FILE.rankK.npz``.
"""

from __future__ import annotations

import argparse
import json
import os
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


def _npy_items(file: Path) -> list:
    """One item per image in a ``.npy`` file: ``(N, H, W, C)`` is a stack, anything else one image."""
    try:
        shape = np.load(file, mmap_mode="r").shape
    except Exception:  # unreadable: listed once, reported and skipped when loaded
        return [(file.name, file, None)]
    if len(shape) == 4:
        return [(f"{file.name}[{i}]", file, i) for i in range(shape[0])]
    return [(file.name, file, None)]


def list_items(path: Path) -> list:
    """(name, file, index-in-stack or None) for every image under ``path``."""
    if path.is_file() and path.suffix.lower() == ".npy":
        return _npy_items(path)
    if not path.is_dir():
        raise ValueError(f"--images must be a folder of images or a .npy stack, got {path}")
    items = []
    for p in sorted(path.iterdir()):
        suffix = p.suffix.lower()
        if suffix == ".npy":
            items += _npy_items(p)
        elif suffix in IMAGE_SUFFIXES:
            items.append((p.name, p, None))
    return items


def _to_float_rgb(a: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` float64 in [0, 1], scaled by dtype: uint8 /255, uint16 /65535, bool as 0/1, other integers
    by their dtype's maximum; floats must already lie in [0, 1]."""
    a = np.asarray(a)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=-1)
    if a.ndim != 3 or a.shape[-1] not in (3, 4):
        raise ValueError(f"expected an (H, W, 3) image, got shape {a.shape}")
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
    """Pixel array of a Pillow image with its bit depth kept (16-bit modes as uint16)."""
    if im.mode in ("I;16", "I;16L", "I;16B", "I;16N"):
        return np.asarray(im).astype(np.uint16)
    if im.mode == "I" and im.format == "PNG":  # a 16-bit PNG opened as int32 holding 0..65535
        return np.asarray(im).astype(np.uint16)
    if im.mode in ("1", "L", "I", "F", "RGB", "RGBA"):
        return np.asarray(im)
    return np.asarray(im.convert("RGB"))


def load_image(file: Path, index, size: int) -> torch.Tensor:
    """``(3, size, size)`` RGB in [0, 1] (bilinear resize)."""
    if file.suffix.lower() == ".npy":
        arr = np.load(file, mmap_mode="r")
        arr = _to_float_rgb(arr[index] if index is not None else arr)
        t = torch.as_tensor(arr).permute(2, 0, 1)[None]
    else:
        try:
            from PIL import Image
        except ImportError as e:  # pragma: no cover - Pillow comes with matplotlib
            raise RuntimeError("reading image files needs Pillow (pip install pillow)") from e
        with Image.open(file) as im:
            t = torch.as_tensor(_to_float_rgb(_pil_to_array(im))).permute(2, 0, 1)[None]
    if t.shape[-2:] != (size, size):
        t = torch.nn.functional.interpolate(t, size=(size, size), mode="bilinear", align_corners=False)
    return t[0].clamp(0.0, 1.0)


def _fingerprint(items, preset: str, cfg: dict, rank: int, world_size: int) -> str:
    """JSON identifying the inputs: each file's resolved path, size and mtime, the item names, the settings."""
    files = {}
    for _, file, _ in items:
        key = str(Path(file).resolve())
        if key not in files:
            try:
                st = os.stat(key)
                files[key] = [st.st_size, st.st_mtime_ns]
            except OSError:
                files[key] = None
    names = [name for name, _, _ in items]
    settings = {"preset": preset, "config": cfg, "rank": rank, "world_size": world_size}
    return json.dumps({"settings": settings, "files": files, "names": names}, sort_keys=True)


def _save_npz_atomic(path: Path, **arrays) -> None:
    """``np.savez`` to a temporary file in ``path``'s folder, then ``os.replace`` it onto ``path``."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _load_partial(partial: Path, fingerprint: str, log):
    """(names, responses, failed, reasons) from a matching progress file, else empty lists (with a warning)."""
    empty = [], [], [], []
    if not partial.exists():
        return empty
    try:
        with np.load(partial, allow_pickle=False) as z:
            fp = str(z["fingerprint"]) if "fingerprint" in z.files else None
            state = list(z["names"]), list(z["responses"]), list(z["failed"]), list(z["failed_reasons"])
    except Exception as e:  # cut mid-write, or not an npz at all
        aside = partial.with_name(partial.name + ".corrupt")
        os.replace(partial, aside)
        log(
            f"warning: ignoring unreadable progress file {partial} ({type(e).__name__}: {e}): "
            f"starting over (moved to {aside})"
        )
        return empty
    if fp != fingerprint:
        log(
            f"warning: ignoring progress file {partial}: it was made for other inputs or settings "
            "(paths, sizes, modification times or preset differ): starting over"
        )
        return empty
    return state


def _run_batch(fe, batch, device):
    """One batch: (names done, their excitations (B, N), names failed, their reasons)."""
    good = [(n, x) for n, x, err in batch if x is not None]
    bad = [(n, err) for n, x, err in batch if x is None]
    exc = np.zeros((0, fe.sampler.n_cones))
    if good:
        rgb = torch.stack([x for _, x in good]).to(device=device, dtype=torch.float32)
        with torch.no_grad():
            exc = fe(rgb).double().cpu().numpy()
    return [n for n, _ in good], exc, [n for n, _ in bad], [err for _, err in bad]


class EvaluationInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`evaluate`, after the progress was saved: ``done`` of ``total`` items, ``partial``."""

    def __init__(self, done: int, total: int, partial: Path):
        super().__init__(f"{done} of {total} images done, progress saved to {partial}")
        self.done, self.total, self.partial = done, total, partial


def _check_out_and_device(out: Path, device) -> None:
    if not out.parent.is_dir():
        raise ValueError(f"output folder {out.parent} does not exist (create it first), for --out {out}")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"invalid --device {device!r}: {e}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {device}: CUDA is not available on this machine (use --device cpu)")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"--device {device}: only {torch.cuda.device_count()} CUDA device(s) here")


class _Images(torch.utils.data.Dataset):
    def __init__(self, items, size):
        self.items, self.size = items, size

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        name, file, index = self.items[i]
        try:
            return name, load_image(file, index, self.size), ""
        except Exception as e:  # a corrupt file is reported, not fatal
            return name, None, f"{type(e).__name__}: {e}"


def _collate(batch):
    return batch


def evaluate(
    images,
    out,
    *,
    preset: str = "human-2deg",
    batch_size: int = 8,
    device: str = "cpu",
    workers: int = 0,
    progress: bool = True,
    rank: int | None = None,
    world_size: int | None = None,
    log=print,
) -> dict:
    """Run the evaluation (module docstring); returns a summary dict."""
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if rank is None and torch.distributed.is_available() and torch.distributed.is_initialized():
        rank, world_size = torch.distributed.get_rank(), torch.distributed.get_world_size()
    rank, world_size = (rank or 0), (world_size or 1)
    out = Path(out)
    _check_out_and_device(out, device)
    if world_size > 1:
        out = out.with_name(f"{out.stem}.rank{rank}{out.suffix}")
    partial = out.with_name(out.stem + ".partial.npz")
    all_items = list_items(Path(images))
    if not all_items:
        looked = ", ".join(sorted(IMAGE_SUFFIXES | {".npy"}))
        raise ValueError(f"no images found in {images} (looked for {looked})")
    items = all_items[rank::world_size]
    cfg = PRESETS[preset]
    fingerprint = _fingerprint(items, preset, cfg, rank, world_size)
    fe = FrontEnd.human(**cfg).to(device)
    done_names, responses, failed, reasons = _load_partial(partial, fingerprint, log)
    skip = set(done_names) | set(failed)
    todo = [it for it in items if it[0] not in skip]
    loader = torch.utils.data.DataLoader(
        _Images(todo, cfg["image_size"]), batch_size=batch_size, num_workers=workers, collate_fn=_collate
    )

    def save_progress():
        _save_npz_atomic(
            partial,
            names=np.array(done_names, dtype=str),
            responses=np.array(responses).reshape(len(done_names), fe.sampler.n_cones),
            failed=np.array(failed, dtype=str),
            failed_reasons=np.array(reasons, dtype=str),
            preset=np.array(preset),
            fingerprint=np.array(fingerprint),
        )

    bar = None
    if progress:
        try:
            from tqdm import tqdm

            bar = tqdm(total=len(items), initial=len(items) - len(todo), unit="img", file=sys.stderr)
        except ImportError:
            bar = None
    t0, n_new = time.perf_counter(), 0
    try:
        for batch in loader:
            names, exc, bad, why = _run_batch(fe, batch, device)
            for n, err in zip(bad, why):
                log(f"skipped {n}: {err}")
            done_names += names
            responses += list(exc)
            failed += bad
            reasons += why
            n_new += len(names)
            save_progress()
            if bar is not None:
                bar.update(len(batch))
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        save_progress()
        raise EvaluationInterrupted(len(done_names) + len(failed), len(items), partial) from None
    if bar is not None:
        bar.close()
    if not done_names and world_size == 1:  # every file failed: an error, not an empty result
        if partial.exists():
            partial.unlink()
        raise ValueError(f"no readable image in {images} ({len(failed)} file(s) failed, see the messages above)")
    rate = n_new / max(time.perf_counter() - t0, 1e-9)
    s = fe.sampler
    n = s.n_cones
    _save_npz_atomic(
        out,
        names=np.array(done_names, dtype=str),
        responses=np.array(responses).reshape(len(done_names), n),
        failed=np.array(failed, dtype=str),
        failed_reasons=np.array(reasons, dtype=str),
        preset=np.array(preset),
        config=np.array(json.dumps(cfg)),
        positions_deg=s.positions_deg.cpu().numpy(),
        cone_types=s.cone_types.cpu().numpy(),
        wavelengths_nm=s.wavelengths_nm.cpu().numpy(),
        integration_time_s=np.array(s.integration_time_s),
        rank=np.array(rank),
        world_size=np.array(world_size),
    )
    if partial.exists():
        partial.unlink()
    summary = {"processed": len(done_names), "new": n_new, "failed": len(failed), "images_per_s": rate, "out": str(out)}
    log(f"{len(done_names)} images -> {out} ({len(failed)} failed), {rate:.1f} images/s")
    return summary


def _preset_lines() -> str:
    return "; ".join(
        f"{name}: {c['image_size']}x{c['image_size']} px, {c['field_of_view_deg']:g} deg field of view"
        for name, c in PRESETS.items()
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m retinatorch")
    sub = parser.add_subparsers(dest="command", required=True)
    ev = sub.add_parser(
        "evaluate",
        help="cone excitations for a folder of images or a .npy stack",
        description="Cone excitations of a human front end for every image in a folder (or a .npy stack), "
        "written to one .npz file. Progress is saved after every batch to OUT's .partial.npz; rerunning the "
        "same command resumes. Presets: " + _preset_lines() + ".",
    )
    ev.add_argument("--images", required=True, help="folder of images (PNG, JPEG, ..., .npy) or one .npy stack")
    ev.add_argument("--out", required=True, help="output .npz file; its folder must exist")
    ev.add_argument(
        "--preset",
        default="human-2deg",
        choices=sorted(PRESETS),
        help="front-end size; images are resized to it (" + _preset_lines() + ") (default: %(default)s)",
    )
    ev.add_argument("--batch-size", type=int, default=8, help="images per batch (default: %(default)s)")
    ev.add_argument("--device", default="cpu", help="torch device, e.g. cpu, cuda, cuda:1 (default: %(default)s)")
    ev.add_argument(
        "--workers", type=int, default=0, help="DataLoader worker processes reading images (default: %(default)s)"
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
            progress=not args.no_progress,
        )
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except EvaluationInterrupted as e:
        print(f"interrupted: {e}; run the same command to resume", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("interrupted (nothing saved beyond the last batch); run the same command to resume", file=sys.stderr)
        return 130
    return 0
